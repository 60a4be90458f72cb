"""Wall time and quality of the default pre-training (Experiment 9) on 2 CPU threads; one JSON line.

Also trains Experiment 9 with each complex activation (the [choose] of meped_rl.modules.complex).

    .venv/bin/python benchmarks/pretrain_speed.py [--threads 2] [--skip-activations]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path

import torch

from meped_rl.assets import actuator_ranges
from meped_rl.training.config import load_config
from meped_rl.training.pretrain import train_full
from meped_rl.training.pretrain_run import SCHEMA

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "pretrain.yaml"


def run(activation: str, threads: int) -> dict:
    cfg = load_config(CONFIG, SCHEMA, [f"threads={threads}", "progress=false", f"full.model.activation={activation}"])
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    ranges = torch.as_tensor(actuator_ranges(), dtype=torch.float32)
    m = train_full("exp9", cfg, ranges, progress=False).metrics
    return {
        "wall_time_s": round(m["wall_time_s"], 2),
        "iterations": m["iterations"],
        "heldout_traj_nmse": m["heldout"]["trajectory_nmse"],
        "heldout_omega_max_rel_error": m["heldout"]["omega_max_rel_error"],
        "train_traj_nmse": m["final"]["trajectory_nmse"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--skip-activations", action="store_true")
    args = parser.parse_args()
    result = {
        "benchmark": "pretrain_speed",
        "experiment": "exp9",
        "threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "default": run("split_tanh", args.threads),
    }
    if not args.skip_activations:
        result["activations"] = {a: run(a, args.threads) for a in ("split_relu", "modrelu")}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
