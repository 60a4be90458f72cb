"""The evaluation grid's batching (``meped_rl.training.grid``, run by recipes/evaluate.py): every cell's episodes as
robots of one batched env, against one env per cell, same commands, seeds and policy, measured in the same run.

    .venv/bin/python benchmarks/eval_grid.py [--cells 6] [--episodes 4] [--seconds 2.0]

Prints one JSON line: wall seconds of both ways (each after a warm-up of the reward's compilation), robot-steps
per second, and the speed-up ratio; the per-cell forward speeds of both ways agree exactly (checked).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from meped_rl.training.evaluation import episode_metrics
from meped_rl.training.grid import load_evaluate_config, rollout

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cells", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=2.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_evaluate_config(ROOT / "recipes" / "configs" / "evaluate.yaml",
                               ["preset=quick", "policies=[scripted]", "video.enabled=false"])
    cells = [(0.02 + 0.2 * k / max(1, args.cells - 1), 0.4 * (k % 3 - 1)) for k in range(args.cells)]
    robots = [c for c in cells for _ in range(args.episodes)]
    for n in (len(robots), args.episodes):  # the reward's compilation at both batch sizes, before timing
        rollout("scripted", cfg, "walk", "simplified", False, robots[:n], cfg.seed, 0.1)

    tick = time.perf_counter()
    td, _ = rollout("scripted", cfg, "walk", "simplified", False, robots, cfg.seed, args.seconds)
    batched = time.perf_counter() - tick
    grid_speed = episode_metrics(td)["forward_speed"]

    tick = time.perf_counter()
    speeds = []
    for c, cell in enumerate(cells):
        td, _ = rollout("scripted", cfg, "walk", "simplified", False, [cell] * args.episodes,
                                 cfg.seed + c * args.episodes, args.seconds)
        speeds.append(episode_metrics(td)["forward_speed"])
    per_cell = time.perf_counter() - tick
    if not torch.equal(torch.cat(speeds), grid_speed):
        raise SystemExit("batched and per-cell rollouts disagree")
    steps = len(robots) * int(round(args.seconds / 0.02))
    print(json.dumps({"cells": args.cells, "episodes": args.episodes, "seconds": args.seconds,
                      "batched_s": round(batched, 3), "per_cell_s": round(per_cell, 3),
                      "batched_robot_steps_per_s": round(steps / batched), "per_cell_robot_steps_per_s":
                      round(steps / per_cell), "speedup": round(per_cell / batched, 2)}))


if __name__ == "__main__":
    main()
