"""The speed-estimator job (:mod:`meped_rl.training.speed_estimation`) as a config: its schema and one run that
leaves its files on disk; ``recipes/train_speed_estimator.py`` is its command line.

:func:`run_speed_estimation` writes under its output folder ``estimator.pt`` (the weights format, kind
"SpeedEstimator": ``recipes/evaluate.py speed_loop.checkpoint=...`` loads it) and ``metrics.json`` (the fit's
report and the config).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import torch

from meped_rl.envs.config import RANDOMIZATION_KEYS, DomainRandomization
from meped_rl.training.config import Config, Field, build, dataclass_section
from meped_rl.training.pretrain import load_pretrained_core
from meped_rl.training.speed_estimation import (
    SpeedEstimationConfig,
    collect_windows,
    fit_speed_estimator,
    save_speed_estimator,
)

ESTIMATION_KEYS = tuple(f.name for f in dataclasses.fields(SpeedEstimationConfig) if f.name != "randomization")
#: The randomised robots' ranges, and the observation noise of their sensors.
ESTIMATION_RANDOMIZATION_KEYS = (*RANDOMIZATION_KEYS, "obs_noise_std")
SCHEMA: dict[str, Any] = {
    "run": Field(str, help="outputs go to outputs/<run>/speed_estimator"),
    "checkpoint": Field(str, help="the DNN-CPG the speed loop will drive (calibrate.py's checkpoint)"),
    "threads": Field(int, low=1, high=256),
    "estimation": dataclass_section(SpeedEstimationConfig, ESTIMATION_KEYS),
    "randomization": dataclass_section(DomainRandomization, ESTIMATION_RANDOMIZATION_KEYS),
}


def estimation_config(cfg: Config) -> SpeedEstimationConfig:
    """The :class:`SpeedEstimationConfig` of the validated recipe config."""
    randomization = build(DomainRandomization, cfg.randomization, ESTIMATION_RANDOMIZATION_KEYS, "randomization.")
    return build(SpeedEstimationConfig, cfg.estimation, ESTIMATION_KEYS, "estimation.", randomization=randomization)


def run_speed_estimation(cfg: Config, out: Path) -> dict[str, Any]:
    """Collect windows with ``cfg.checkpoint``'s network, fit the estimator, write it and its metrics to ``out``."""
    torch.set_num_threads(cfg.threads)
    config = estimation_config(cfg)
    core = load_pretrained_core(cfg.checkpoint)
    start = time.perf_counter()
    data = collect_windows(core, config)
    collected = time.perf_counter() - start
    estimator, report = fit_speed_estimator(data, config)
    out.mkdir(parents=True, exist_ok=True)
    save_speed_estimator(out / "estimator.pt", estimator, report, config)
    metrics = {"source": cfg.checkpoint, "collect_s": collected, "wall_time_s": time.perf_counter() - start, **report}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics
