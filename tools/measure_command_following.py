"""Does a pre-trained DNN-CPG alone follow commands? A small grid of fixed commands in MuJoCo.

    .venv/bin/python tools/measure_command_following.py outputs/<run>/pretrain/checkpoint.pt --out grid.json
    .venv/bin/python tools/measure_command_following.py gait_controller --out scripted.json  # the baseline

``gait_controller`` instead of a checkpoint runs the scripted library gait controller
(``meped_rl.gaits.controller.GaitController``: the nearest interpolated library trot, open loop).

Forward speeds x yaw rates (defaults 0.03, 0.05, 0.1, 0.15 m/s x -0.4, 0, 0.4 rad/s), ``episodes`` episodes a
cell on flat ground, seeds from ``--seed`` (default 900001, used nowhere else in the project). Prints one JSON
line per cell (``meped_rl.training.evaluation.summarize``'s figures) and writes them all to ``--out``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.training.evaluation import EvalEpisodes, evaluate_policy, make_eval_env
from meped_rl.training.pretrain import load_pretrained_core

KEYS = ("command", "forward_speed", "speed_error", "yaw_rate", "yaw_rate_error", "yaw_rate_error_abs",
        "heading_drift", "falls", "episodes", "cot")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a pre-training checkpoint, or gait_controller")
    parser.add_argument("--speeds", type=float, nargs="+", default=[0.03, 0.05, 0.1, 0.15])
    parser.add_argument("--yaw-rates", type=float, nargs="+", default=[-0.4, 0.0, 0.4])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=900001)
    parser.add_argument("--task", default="walk")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.checkpoint == "gait_controller":
        from meped_rl.gaits.controller import GaitController

        def policy():
            return GaitController(args.episodes), None
    else:
        core = load_pretrained_core(args.checkpoint)
        probe = make_eval_env(EvalEpisodes(args.task, 0.05, 1, 0.1, seed=0))
        actor = make_dnn_cpg_actor(probe, core=core)
        probe.close()

        def policy():
            return actor, actor.make_tensordict_primer()
    rows = []
    for speed in args.speeds:
        for rate in args.yaw_rates:
            module, primer = policy()
            episodes = EvalEpisodes(args.task, speed, args.episodes, args.seconds, args.seed, yaw_rate=rate)
            summary, _, _ = evaluate_policy(module, episodes, primer=primer)
            row = {k: summary[k] for k in KEYS}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")


if __name__ == "__main__":
    main()
