"""Throughput of the DDPG recipe's loop and its wall time to the walking criterion (DDPG fine-tuning).

Runs the DDPG recipe's loop (`meped_rl.training.ddpg_run.train` on `recipes/configs/train_ddpg.yaml` plus `--set`
overrides) from a pre-training checkpoint (`--pretrained`, or a shortened Experiment 9 pre-training made here) and
prints one JSON line:
env frames/s while collecting, gradient updates/s while learning, and the wall time from the start of
training to the first periodic evaluation meeting the criterion (speed within 20 % of the command, no
falls, stability reward and COT better than the pre-trained actor's on the same episodes; null if never).

    .venv/bin/python benchmarks/train_throughput.py                   # the recipe's default run (~10 min)
    .venv/bin/python benchmarks/train_throughput.py --set collector.total_frames=8000   # throughput only
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
#: The figures of the first (the initial actor's) and the last periodic evaluation rows printed
#: (``meped_rl.training.evaluation.evaluate_commands``: mean |speed error| over the moving commands, mean
#: |yaw-rate error|, falls, COT, stability reward).
EVAL_KEYS = ("speed_error", "yaw_rate_error_abs", "falls", "cot", "stability")


def _pretrain(out: Path) -> Path:
    from meped_rl.assets import actuator_ranges
    from meped_rl.training.config import load_config
    from meped_rl.training.pretrain_run import SCHEMA, run_pretraining

    cfg = load_config(ROOT / "recipes" / "configs" / "pretrain.yaml", SCHEMA,
                      ["run=bench", "full.iterations=400", "full.encoder_iterations=150", "progress=false",
                       "figures=false"])
    run_pretraining(cfg, [cfg.experiment], out, torch.as_tensor(actuator_ranges(), dtype=torch.float32))
    return out / "checkpoint.pt"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pretrained", help="pre-training checkpoint (default: pre-train one here)")
    parser.add_argument("--set", nargs="*", default=[], help="train_ddpg overrides, e.g. collector.total_frames=8000")
    args = parser.parse_args(argv)
    from meped_rl.training.config import load_config
    from meped_rl.training.console import quiet_libraries
    from meped_rl.training.ddpg import SCHEMA, check_consistency

    quiet_libraries()  # the JSON line alone on stdout
    from meped_rl.training.ddpg_run import train

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        pretrained = Path(args.pretrained) if args.pretrained else _pretrain(tmp / "pretrain")
        cfg = load_config(ROOT / "recipes" / "configs" / "train_ddpg.yaml", SCHEMA,
                          ["run=bench", f"actor.checkpoint={pretrained}", "logger.progress=false", *args.set])
        check_consistency(cfg)
        load_before = os.getloadavg()[0]
        result = train(cfg, tmp / "ddpg")
        evals = [json.loads(x) for x in (tmp / "ddpg" / "eval.jsonl").read_text().splitlines() if x.strip()]
    print(json.dumps({
        "env_frames_per_s": round(result["frames_per_s"], 1),
        "updates_per_s": round(result["updates_per_s"], 2),
        "wall_time_to_criterion_s": result.get("criterion_wall_time_s"),
        "criterion_reached": "criterion_wall_time_s" in result,
        "frames": result["frames"], "updates": result["updates"], "wall_time_s": round(result["wall_time_s"], 1),
        "final_eval": {k: evals[-1][k] for k in EVAL_KEYS},
        "baseline_eval": {k: evals[0][k] for k in EVAL_KEYS},
        "torch_threads": cfg.threads, "cpu_count": os.cpu_count(),
        "load_average_1min": {"start": round(load_before, 2), "end": round(os.getloadavg()[0], 2)},
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
