"""Standing at a zero command, and a clean stop and start: the DNN-CPG with and without the stance gate.

Two measurements on evaluation seeds, behind the heading hold, flat ground, both model variants, nominal and under
the evaluation grid's ranges of domain randomisation (``recipes/configs/evaluate.yaml``):

- **zero command**: episodes commanded ``[0, 0]`` from the start; after 1 s, the base's mean speed (its
  displacement over the rest of the episode), the mean |yaw rate| and the joints' RMS motion about their mean;
- **stop and start**: walk 3 s at ``[0.1, 0]`` (or ``[0.1, 0.4]``), stop 4 s, walk 3 s again (at ``[0.1, 0]`` or
  ``[0.14, -0.4]``; the path's 0.5 s ramps between segments): the same three figures over the stop from 1 s after
  it was commanded, the speed over the last 1.5 s of the first and the second walk, and the fastest joint-target
  rate (the SG90 turns at most 10.47 rad/s).

    .venv/bin/python benchmarks/standing.py --checkpoint outputs/demo/calibrate/checkpoint.pt

Prints one JSON line: per case (``zero`` / ``stop_straight`` / ``stop_turn``) x variant x randomisation x gate
(``gate`` / ``network``) the figures above, means over ``--robots`` robots.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from meped_rl.envs import CONTROL_TIMESTEP
from meped_rl.modules.heading_hold import heading
from meped_rl.training.grid import load_evaluate_config, rollout

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "evaluate.yaml"
CASES = {
    "zero": None,
    "stop_straight": [(3.0, 0.1, 0.0), (4.0, 0.0, 0.0), (3.0, 0.1, 0.0)],
    "stop_turn": [(3.0, 0.1, 0.4), (4.0, 0.0, 0.0), (3.0, 0.14, -0.4)],
}


def window(td, t0: float, t1: float) -> dict[str, float]:
    """Mean base speed (mm/s), |yaw rate| (rad/s) and joint RMS motion (rad) between ``t0`` and ``t1`` s."""
    i0, i1 = int(round(t0 / CONTROL_TIMESTEP)), int(round(t1 / CONTROL_TIMESTEP))
    pos = td["next", "base_pos"][..., :2].double()
    yaw = heading(td["next", "orientation"].double())
    turn = yaw[:, i1 - 1] - yaw[:, i0]
    turn = torch.atan2(torch.sin(turn), torch.cos(turn))
    q = td["next", "joint_pos"][:, i0:i1].double()
    seconds = t1 - t0
    return {"speed_mm_s": 1000 * float((pos[:, i1 - 1] - pos[:, i0]).norm(dim=-1).mean()) / seconds,
            "yaw_rate": float(turn.abs().mean()) / seconds,
            "joint_rms": float((q - q.mean(1, keepdim=True)).pow(2).mean((1, 2)).sqrt().mean())}


def measure(cfg, case: str, variant: str, randomized: bool, robots: int, seed: int) -> dict[str, float]:
    sequence = CASES[case]
    seconds = 6.0 if sequence is None else sum(s[0] for s in sequence)
    td, _ = rollout("calibrated", cfg, "walk", variant, randomized, [(0.0, 0.0)] * robots, seed, seconds,
                    sequence=sequence, hold=True)
    falls = int(td["next", "terminated"].any(-1).sum())
    if sequence is None:
        return {**window(td, 1.0, seconds), "falls": falls}
    stop = window(td, 4.0, 7.0)
    action = td["action"].double()
    rate = (action[:, 1:] - action[:, :-1]).abs() / CONTROL_TIMESTEP
    return {**{f"stop_{k}": v for k, v in stop.items()}, "walk_before_mm_s": window(td, 1.5, 3.0)["speed_mm_s"],
            "walk_after_mm_s": window(td, 8.5, 10.0)["speed_mm_s"], "max_target_rate": float(rate.max()),
            "falls": falls}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default="outputs/demo/calibrate/checkpoint.pt")
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--seed", type=int, default=1_300_000_000)
    parser.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    out: dict[str, dict[str, float]] = {}
    for gate in (True, False):
        cfg = load_evaluate_config(CONFIG, [f"calibrated_checkpoint={args.checkpoint}",
                                            f"stance.enabled={str(gate).lower()}"])
        for case in args.cases:
            for variant in ("simplified", "meped"):
                for randomized in (False, True):
                    name = f"{case}/{variant}/{'dr' if randomized else 'nominal'}/{'gate' if gate else 'network'}"
                    figures = measure(cfg, case, variant, randomized, args.robots, args.seed)
                    out[name] = {k: round(v, 5) if isinstance(v, float) else v for k, v in figures.items()}
    print(json.dumps({"benchmark": "standing", "checkpoint": args.checkpoint, "robots": args.robots,
                      "seed": args.seed, "results": out, "seconds": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
