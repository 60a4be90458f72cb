"""The evaluation grid of commandable locomotion: policies x tasks x variants x domain
randomisation x commands [v_forward, yaw_rate], deterministic episodes on evaluation seeds.

    .venv/bin/python recipes/evaluate.py run=default                     # the full grid of configs/evaluate.yaml
    .venv/bin/python recipes/evaluate.py preset=quick policies=[scripted] # a few seconds
    .venv/bin/python recipes/evaluate.py policies=[scripted] variants=[simplified] episodes=5

Policies: ``scripted`` (the gait controller of ``meped_rl.gaits.controller`` on the measured gait library),
``pretrained``, ``calibrated`` and ``ddpg`` (DNN-CPG checkpoints of ``pretrain.py``, ``calibrate.py`` and
``train_ddpg.py``), each DNN-CPG open loop and/or behind the heading hold (``heading_hold.enabled``;
``meped_rl.modules.heading_hold``, gains ``heading_hold.k_p`` / ``k_i``; the scripted controller runs open loop
only). Cells: every forward speed of ``speeds`` x every yaw rate of ``yaw_rates`` (plus, with
``fastest: true``, one cell per yaw rate at the fastest supported speed: the variant's fastest straight gait, capped
by the command envelope), on each task of ``tasks`` and variant of ``variants``, with randomisation off and/or on
(``randomization``; the ranges of ``randomization_ranges``, those of ``train_ddpg.yaml``). All episodes of all cells
of one policy x task x variant x randomisation run as robots of one batched env (at most ``max_robots`` a env):
episode ``k`` of cell ``c`` is robot seed ``seed + c * episodes + k``, the same for every policy, and ``seed`` must
lie in the evaluation seeds (``meped_rl.envs.seeds.EVALUATION_SEEDS``), which no training run draws.

The tracking figures (speed, yaw rate, their errors, COT) leave out the first ``settle`` seconds of each
episode (2 s: the start from the zero pose, the window the calibration measures after; the gait library's
labels leave out 1.5 s); each is also in the row over the whole episode as ``<key>_episode``. The heading drift
is over the whole episode (``meped_rl.training.evaluation``).

Writes outputs/<run>/eval/: ``results.json`` (one row per cell: ``policy``, ``task``, ``variant``,
``randomization``, ``heading_hold``, ``command``, ``forward_speed``, ``yaw_rate``, ``speed_error``, ``yaw_rate_error``,
``falls``, ``episodes``, ``cot`` and the other figures of ``meped_rl.training.evaluation.summarize``;
errors of a zero command are null), ``table.md`` (also printed) and plots/: commanded against achieved
speed and yaw rate, COT against speed per gait (the library's walk-only and trot-only curves and each
policy's straight cells), a footfall diagram per policy, the top-down path of the ``path``
command sequence (straight, left turn, right turn, stop), the rollout plots of each group's first cell,
and a video. ``preset=quick`` (or ``preset=demo``) sets a small grid first; later overrides still apply.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from meped_rl.training.config import ConfigError
from meped_rl.training.console import quiet_libraries
from meped_rl.training.grid import (
    SCHEMA,  # noqa: F401 -- the recipe's config keys, a recipe attribute like every recipe's
    grid_table,
    load_evaluate_config,
    run_evaluation,
)

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "evaluate.yaml"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. episodes=4 or preset=quick")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_evaluate_config(args.config, args.overrides)
    except ConfigError as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    try:
        results = run_evaluation(cfg, Path(args.out) / cfg.run / "eval")
    except (FileNotFoundError, ValueError) as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    print(grid_table(results))
    print(f"outputs in {Path(args.out) / cfg.run / 'eval'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
