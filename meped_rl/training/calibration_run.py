"""The command-calibration job (:mod:`meped_rl.training.calibration`) as a config: its schema and one run that
leaves its files on disk; ``recipes/calibrate.py`` is its command line.

:func:`run_calibration` writes under its output folder: ``checkpoint.pt`` (a pre-training checkpoint: DDPG, the
evaluation and the export load it), ``metrics.json`` (every round's measured grid errors and achieved commands)
and, with ``figures``, ``command_map.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import torch

from meped_rl.envs.config import RANDOMIZATION_KEYS, DomainRandomization
from meped_rl.training.calibration import (
    CalibrationConfig,
    calibrate,
    plot_command_map,
    save_calibrated,
)
from meped_rl.training.config import Config, Field, build, dataclass_section
from meped_rl.training.pretrain import load_pretrained_core

CALIBRATION_KEYS = ("speeds", "yaw_rates", "episodes", "seconds", "settle", "rounds", "gain", "smoothing",
                    "samples", "iterations", "lr", "seed", "task", "variant", "envelope",
                    "past_peak", "joint_feedback")
SCHEMA: dict[str, Any] = {
    "run": Field(str, help="outputs go to outputs/<run>/calibrate"),
    "checkpoint": Field(str, help="the pre-training checkpoint to calibrate"),
    "threads": Field(int, low=1, high=256),
    "figures": Field(bool),
    "calibration": dataclass_section(CalibrationConfig, CALIBRATION_KEYS),
    "randomization": dataclass_section(
        DomainRandomization, RANDOMIZATION_KEYS, {"enabled": Field(bool, help="measure the command map on randomised "
                                                                   "robots (false: the nominal robot)")}),
}


def calibration_config(cfg: Config) -> CalibrationConfig:
    """The :class:`CalibrationConfig` of the validated recipe config, its ``randomization`` section's ranges when
    enabled."""
    randomization = (build(DomainRandomization, cfg.randomization, RANDOMIZATION_KEYS, "randomization.")
                     if cfg.randomization.enabled else DomainRandomization())
    return build(CalibrationConfig, cfg.calibration, CALIBRATION_KEYS, "calibration.", randomization=randomization)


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
