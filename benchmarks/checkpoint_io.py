"""Replay-buffer checkpoint cost: the checked format 2 (weights-only tensors + SHA-256 manifest) against
TorchRL's ``dumps`` / ``loads`` (the memmap format of checkpoint format 1), on the same buffer.

    .venv/bin/python benchmarks/checkpoint_io.py [--rows 96000]

The buffer holds ``--rows`` transitions with the default train_ddpg config's keys and shapes (one real
rollout of the training env, repeated); the default is the default run's 96 000 frames. Prints one JSON
line: seconds to save and to load, bytes on disk, and the ratios format 2 / TorchRL.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import torch

from meped_rl.training.checkpoint import capture_rng, load_checkpoint, save_checkpoint
from meped_rl.training.config import load_config
from meped_rl.training.ddpg import (
    SCHEMA,
    frames_per_batch,
    make_actor,
    make_base_env,
    make_replay_buffer,
    make_train_env,
)

ROOT = Path(__file__).resolve().parents[1]

def _size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=96_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "recipes" / "configs" / "train_ddpg.yaml", SCHEMA,
                      ["actor.init=scratch", f"collector.total_frames={args.rows}", "logger.progress=false"])
    fpb = frames_per_batch(cfg)
    if args.rows % fpb:
        raise SystemExit(f"--rows must be a multiple of the {fpb} frames per collector iteration")
    actor = make_actor(cfg.actor, make_base_env(cfg.env, cfg.seed))
    env = make_train_env(cfg.env, cfg.seed, cfg.critic.history, actor)
    with torch.no_grad():
        rollout = env.rollout(10, actor, break_when_any_done=False).reshape(-1)
    rollout.set(("collector", "traj_ids"), torch.zeros(rollout.shape, dtype=torch.int64))
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size)
    while len(replay) < args.rows:
        replay.extend(rollout[: args.rows - len(replay)])
    linear = torch.nn.Linear(4, 4)
    modules = {"loss": linear, "noise": torch.nn.Linear(1, 1), "bc_reference": torch.nn.Linear(1, 1)}
    optimizers = {"actor": torch.optim.Adam(linear.parameters()), "critic": torch.optim.Adam(linear.parameters())}
    counters = {"iteration": args.rows // fpb, "frames": args.rows, "updates": 0, "checkpoint_updates": 0,
                "wall_time_s": 0.0, "best_score": -float("inf"),
                "baseline": {"stability": 0.0, "cot": 1.0, "forward_speed": 0.0}}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        save_checkpoint(tmp / "ckpt", config=cfg.to_dict(), modules=modules, optimizers=optimizers,
                        replay_buffer=replay, counters=counters, rng=capture_rng(env))
        t1 = time.perf_counter()
        load_checkpoint(tmp / "ckpt", modules=modules, optimizers=optimizers,
                        replay_buffer=make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size))
        t2 = time.perf_counter()
        (tmp / "old").mkdir()
        replay.dumps(tmp / "old" / "replay")
        t3 = time.perf_counter()
        make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size).loads(tmp / "old" / "replay")
        t4 = time.perf_counter()
        new_bytes, old_bytes = _size(tmp / "ckpt"), _size(tmp / "old")
        shutil.rmtree(tmp / "old")
    print(json.dumps({
        "rows": args.rows, "columns": len(list(rollout.keys(include_nested=True, leaves_only=True))),
        "format2_save_s": round(t1 - t0, 3), "format2_load_s": round(t2 - t1, 3), "format2_bytes": new_bytes,
        "torchrl_dumps_s": round(t3 - t2, 3), "torchrl_loads_s": round(t4 - t3, 3), "torchrl_bytes": old_bytes,
        "save_ratio": round((t1 - t0) / (t3 - t2), 2), "load_ratio": round((t2 - t1) / (t4 - t3), 2),
        "bytes_ratio": round(new_bytes / old_bytes, 3),
    }))


if __name__ == "__main__":
    main()
