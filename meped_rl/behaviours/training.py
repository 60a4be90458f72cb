"""What the behaviour trainings share (``recipes/train_behaviour.py``, the obstacle behaviour, and
``recipes/train_search.py``, the camera search): the config sections :mod:`meped_rl.training.ddpg`'s builders
read, the model selection's deterministic episodes, one iteration's gradient updates and its logged losses, and
the run's exit status.

The model selection runs on the seeds ``seed +`` :data:`meped_rl.envs.seeds.SELECTION_SEEDS` ``+ k``: training
seeds, apart from the training robots' (:mod:`meped_rl.envs.seeds`).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase

from meped_rl.training.config import Config
from meped_rl.training.ddpg import BehaviourCloning, update


def builder_config(cfg: Config, episode_steps: int) -> Config:
    """The sections ``meped_rl.training.ddpg``'s builders read, from ``cfg`` (one local collector, random
    transitions)."""
    return Config(
        env=Config(num_envs=cfg.env.num_envs, episode_steps=episode_steps),
        collector=Config(**cfg.collector, backend="local", num_workers=1, ray_address=None),
        replay_buffer=Config(size=cfg.replay_buffer.size, memmap=False, sampler="random", slice_len=2),
    )


def evaluate(env: EnvBase, actor: torch.nn.Module, seed: int) -> dict[str, float]:
    """One deterministic episode per robot of the behaviour env ``env`` (a
    :class:`~meped_rl.behaviours.env.BehaviourEnv` or :class:`~meped_rl.behaviours.search.SearchEnv`, re-seeded
    ``seed``: the same layouts every time) under ``actor``: success rate, collisions per episode (behaviour steps
    in contact), falls, mean return."""
    env.set_seed(seed)
    n = env.batch_size[0]
    td = env.reset()
    ended = np.zeros(n, dtype=bool)
    success, fall = ended.copy(), ended.copy()
    collisions, ret = np.zeros(n), np.zeros(n)
    with torch.no_grad():
        for _ in range(env.episode_steps):
            td = actor(td)
            td, root = env.step_and_maybe_reset(td)
            nxt, live = td["next"], ~ended
            ret += nxt["reward"][:, 0].numpy() * live
            collisions += nxt["collision"][:, 0].numpy() * live
            success |= nxt["success"][:, 0].numpy() & live
            fall |= nxt["reward_terms", "fall"][:, 0].numpy().astype(bool) & live
            ended |= nxt["done"][:, 0].numpy()
            td = root
            if ended.all():
                break
    return {"success_rate": float(success.mean()), "collision_steps_per_episode": float(collisions.mean()),
            "falls": int(fall.sum()), "return": float(ret.mean())}


def update_round(cfg: Config, loss: Any, replay: Any, optimizers: dict[str, torch.optim.Optimizer],
                 target_updater: Any, counters: dict[str, int], frames: int,
                 behaviour_cloning: BehaviourCloning | None = None) -> list[dict[str, float]]:
    """The gradient updates after a collector iteration of ``frames`` frames: none before
    ``collector.warmup_frames`` frames are in, else ``optim.utd_ratio`` per frame (at least one), the actor only
    after ``optim.critic_warmup_updates``, each followed by the soft target update; ``counters["updates"]`` counts
    them. Each update's losses; ``NonFiniteLossError`` from ``ddpg.update`` passes through."""
    losses: list[dict[str, float]] = []
    if counters["frames"] < cfg.collector.warmup_frames:
        return losses
    for _ in range(max(1, round(frames * cfg.optim.utd_ratio))):
        train_actor = counters["updates"] >= cfg.optim.critic_warmup_updates
        losses.append(update(loss, replay.sample(), optimizers, cfg.optim.max_grad_norm, train_actor,
                             behaviour_cloning=behaviour_cloning, compile=cfg.optim.compile))
        target_updater.step()
        counters["updates"] += 1
    return losses


def loss_scalars(losses: list[dict[str, float]]) -> dict[str, float]:
    """The iteration's mean of each logged loss value, as ``train/<name>`` scalars (none without updates)."""
    return {f"train/{key}": float(np.mean([x[key] for x in losses])) for key in (losses[0] if losses else ())}


def run_training(name: str, train_fn: Any, cfg: Config, out: Path) -> int:
    """Run ``train_fn(cfg, out)`` as the main of recipe ``name``: exit status 0 done, 2 a missing file or bad
    value (its first line on stderr), 3 a divergence (a NaN or inf, or a stopped run); the summary's counters
    printed as one JSON line."""
    try:
        result = train_fn(cfg, out)
    except (FileNotFoundError, ValueError) as err:
        if "NaN or inf" in str(err):
            print(f"{name}: diverged: {err}", file=sys.stderr)
            return 3
        print(f"{name}: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    print(json.dumps({k: result[k] for k in ("status", "iteration", "frames", "updates", "wall_time_s")}))
    return 0 if result["status"] == "done" else 3
