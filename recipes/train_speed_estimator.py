"""Fit the speed loop's estimator for a DNN-CPG network (``meped_rl.training.speed_estimation``).

    .venv/bin/python recipes/train_speed_estimator.py                       # outputs/default/speed_estimator/
    .venv/bin/python recipes/train_speed_estimator.py run=test estimation.robots=64 estimation.seed=100000

Rolls the network out on nominal and randomised robots (training seeds) under random fixed commands, fits an MLP
from what the robot senses over 0.6 s to its forward speed, and writes outputs/<run>/speed_estimator/:
estimator.pt and metrics.json. ``recipes/evaluate.py speed_loop.checkpoint=<estimator.pt>`` puts the DNN-CPG
behind the speed loop.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.speed_estimation_run import SCHEMA, run_speed_estimation

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "train_speed_estimator.yaml"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. estimation.robots=64")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
    except (ConfigError, ValueError) as err:
        print(f"train_speed_estimator: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) / cfg.run / "speed_estimator"
    try:
        metrics = run_speed_estimation(cfg, out)
    except (FileNotFoundError, ValueError) as err:
        print(f"train_speed_estimator: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: v for k, v in metrics.items() if k != "source"}))
    print(f"outputs in {out} ({metrics['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
