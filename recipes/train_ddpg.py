"""DDPG fine-tuning of the pre-trained DNN-CPG in the MePed simulation (SPEC §6, report ch. 5).

    .venv/bin/python recipes/pretrain.py                        # outputs/default/pretrain/checkpoint.pt
    .venv/bin/python recipes/calibrate.py                       # outputs/default/calibrate/checkpoint.pt
    .venv/bin/python recipes/train_ddpg.py                      # fine-tune it (config: configs/train_ddpg.yaml)
    .venv/bin/python recipes/train_ddpg.py run=test collector.total_frames=16000 critic.kind=mlp
    .venv/bin/python recipes/train_ddpg.py run=test resume=true # continue from the last checkpoint

The loop is the package's off-policy loop (``meped_rl.training.loop``, driven by ``meped_rl.training.ddpg_run``),
the one the behaviour recipes run too.

Writes outputs/<run>/ddpg/: logs/ (CSV scalars), checkpoint/ (everything to resume), actor_final.pt and
actor_best.pt (the DNN-CPG core, loadable like a pre-training checkpoint), eval.jsonl (the periodic
deterministic evaluations at the commands paired from ``logger.eval_speeds`` and ``eval_yaw_rates``; the first, at
iteration 0, is the initial actor, and ``criterion_met`` marks an actor that walks at every evaluation
command — speed within 20 %, no falls — with a better mean stability reward and COT than it),
summary.json (``criterion_wall_time_s``: wall time to the first such evaluation), config.json.

Resuming (``resume=true``) takes the newest complete checkpoint (``checkpoint.tmp``, ``checkpoint``, then
``checkpoint.old``: see :mod:`meped_rl.training.checkpoint`) and refuses a config that differs from the
checkpoint's in any key but those of ``checkpoint.RESUMABLE_KEYS`` (run, threads, collector.total_frames,
logger.progress, logger.eval_every, logger.checkpoint_every); rows of eval.jsonl and of the CSV logs written
after that checkpoint (by a run killed later) are removed first, so that the resumed run does not
duplicate them (TensorBoard / W&B logs are not rewound).

Exit status: 0 done; 2 a bad config or an unreadable, incomplete or mismatched checkpoint (one-line
message); 3 the training diverged (a NaN/inf loss, gradient or parameter, or a NaN/inf the actor or env
refuses): the last good checkpoint is kept and no actor_final.pt is written.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from meped_rl.training.checkpoint import CheckpointError
from meped_rl.training.config import ConfigError, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.ddpg import SCHEMA, check_consistency
from meped_rl.training.ddpg_run import train

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "train_ddpg.yaml"


def _first_line(err: Exception) -> str:
    """The first line of ``err``'s message (torch's load errors add paragraphs of advice)."""
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. optim.actor_lr=1.0e-4")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_consistency(cfg)
    except (ConfigError, ValueError) as err:
        print(f"train_ddpg: {_first_line(err)}", file=sys.stderr)
        return 2
    try:
        result = train(cfg, Path(args.out) / cfg.run / "ddpg")
    except (CheckpointError, FileNotFoundError) as err:
        print(f"train_ddpg: {_first_line(err)}", file=sys.stderr)
        return 2
    print(json.dumps({k: result[k] for k in ("status", "iteration", "frames", "updates", "wall_time_s")}))
    return 0 if result["status"] == "done" else 3


if __name__ == "__main__":
    raise SystemExit(main())
