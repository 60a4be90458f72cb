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
import time
from pathlib import Path
from typing import Any

import torch

from meped_rl.training.calibration import (
    CalibrationConfig,
    calibrate,
    grid_summary,
    plot_command_map,
    save_calibrated,
)
from meped_rl.training.config import Config, ConfigError, Field, build, dataclass_section, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.pretrain import load_pretrained_core

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "calibrate.yaml"
CALIBRATION_KEYS = ("speeds", "yaw_rates", "episodes", "seconds", "settle", "rounds", "gain", "smoothing",
                    "samples", "iterations", "lr", "seed", "task", "variant", "envelope",
                    "past_peak")
SCHEMA: dict[str, Any] = {
    "run": Field(str, help="outputs go to outputs/<run>/calibrate"),
    "checkpoint": Field(str, help="the pre-training checkpoint to calibrate"),
    "threads": Field(int, low=1, high=256),
    "figures": Field(bool),
    "calibration": dataclass_section(CalibrationConfig, CALIBRATION_KEYS),
}


def calibration_config(cfg: Config) -> CalibrationConfig:
    """The :class:`CalibrationConfig` of the validated recipe config."""
    return build(CalibrationConfig, cfg.calibration, CALIBRATION_KEYS, "calibration.")


def run_calibration(cfg: Config, out: Path) -> dict[str, Any]:
    """Calibrate ``cfg.checkpoint`` into ``out``; the metrics written to ``out/metrics.json``."""
    torch.set_num_threads(cfg.threads)
    config = calibration_config(cfg)
    core = load_pretrained_core(cfg.checkpoint)
    start = time.perf_counter()
    calibrated, history = calibrate(core, config)
    metrics = {"source": cfg.checkpoint, "wall_time_s": time.perf_counter() - start, "rounds": history}
    out.mkdir(parents=True, exist_ok=True)
    save_calibrated(cfg.checkpoint, calibrated, history, config, out / "checkpoint.pt")
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    if cfg.figures:
        plot_command_map(history, config, out / "command_map.png")
    return metrics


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
