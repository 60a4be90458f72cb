"""Supervised pre-training of the DNN-CPG (report sec. 3.3): Table 3.2 runs and Experiments 5-10.

    .venv/bin/python recipes/pretrain.py                       # Experiment 9 -> the DDPG checkpoint
    .venv/bin/python recipes/pretrain.py experiment=id1        # one Table 3.2 run
    .venv/bin/python recipes/pretrain.py --all                 # every run + comparison table
    .venv/bin/python recipes/pretrain.py --config my.yaml run=test full.iterations=200

Writes outputs/<run>/pretrain/: checkpoint.pt (the DNN-CPG core DDPG loads: the experiment run, or
`select`; exp9 with --all), <name>/
(checkpoint, loss.png, trajectories.png), metrics.json, logs/ (CSV scalars), comparison.md with --all.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from meped_rl.assets import actuator_ranges
from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.pretrain import RUNS
from meped_rl.training.pretrain_run import (
    SCHEMA,
    check_consistency,
    ddpg_checkpoint_note,
    run_pretraining,
    write_comparison,
)

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "pretrain.yaml"


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--all", action="store_true", help="run every Table 3.2 run and Experiment 5-10")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. full.iterations=500")
    args = parser.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_consistency(cfg)
    except (ConfigError, ValueError) as err:
        print(f"pretrain: {err}", file=sys.stderr)
        return 2
    out = Path(args.out) / cfg.run / "pretrain"
    names = list(RUNS) if args.all else [cfg.experiment]
    ranges = torch.as_tensor(actuator_ranges(), dtype=torch.float32)
    metrics = run_pretraining(cfg, names, out, ranges)
    for name, m in metrics.items():
        summary = {"run": name, "final": m["final"], "wall_time_s": round(m["wall_time_s"], 1)}
        if "heldout" in m:
            summary["heldout"] = m["heldout"]
        print(json.dumps(summary))
    if args.all:
        print(write_comparison(metrics, out))
    print(f"outputs in {out}")
    print(ddpg_checkpoint_note(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
