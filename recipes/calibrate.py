"""Closed-loop command calibration of a pre-trained DNN-CPG (``meped_rl.training.calibration``).

    .venv/bin/python recipes/calibrate.py                                  # outputs/default/calibrate/
    .venv/bin/python recipes/calibrate.py run=test checkpoint=outputs/test/pretrain/checkpoint.pt

Measures what the network achieves on a grid of commands in MuJoCo, corrects the commands by the error they
leave and re-trains the motion encoder alone, ``calibration.rounds`` times. Writes outputs/<run>/calibrate/:
checkpoint.pt (a pre-training checkpoint: DDPG, the evaluation and the export load it), metrics.json (every
round's measured grid errors and achieved commands), command_map.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from meped_rl.training.calibration import grid_summary
from meped_rl.training.calibration_run import SCHEMA, run_calibration
from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.console import quiet_libraries

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "calibrate.yaml"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. calibration.rounds=1")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
    except (ConfigError, ValueError) as err:
        print(f"calibrate: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) / cfg.run / "calibrate"
    try:
        metrics = run_calibration(cfg, out)
    except (FileNotFoundError, ValueError) as err:
        print(f"calibrate: checkpoint: {err}", file=sys.stderr)
        return 2
    for row in grid_summary(metrics["rounds"]):
        print(json.dumps(row))
    print(f"outputs in {out} ({metrics['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
