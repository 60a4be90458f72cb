"""What the behaviour trainings share (``recipes/train_behaviour.py``, the obstacle behaviour, and
``recipes/train_search.py``, the camera search): their config checks, their checkpoints' :class:`RunKind`, the model
selection's deterministic episodes, and :func:`train_behaviour`, which builds the learner from the config's
sections with :mod:`meped_rl.training.ddpg`'s builders and drives the off-policy loop
(:func:`meped_rl.training.loop.train_off_policy`, the locomotion recipe's loop: DDPG by default, TD3's options in the
``critic`` / ``optim`` sections, behaviour cloning, checkpoints and ``resume``), and the run's exit status.

The model selection runs on the seeds ``seed +`` :data:`meped_rl.envs.seeds.SELECTION_SEEDS` ``+ k``: training
seeds, apart from the training robots' (:mod:`meped_rl.envs.seeds`).
"""

from __future__ import annotations

import json
import random
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from meped_rl.envs import CONTROL_TIMESTEP
from meped_rl.training.checkpoint import CheckpointError, RunKind
from meped_rl.training.config import Config, Field
from meped_rl.training.ddpg import (
    BehaviourCloning,
    make_collector,
    make_exploration,
    make_logger,
    make_loss,
    make_optimizers,
    make_replay_buffer,
    make_target_smoothing,
)
from meped_rl.training.loop import Learner, RunSpec, Schedule, Selection, prepare_output, train_off_policy

#: Schema entries of the update options every behaviour recipe has besides its own (TD3's, behaviour cloning,
#: checkpoints, resume); their defaults in the recipes' configs are DDPG's.
TD3_CRITIC = {"twin": Field(bool, help="two critics, TD target from the smaller target value (TD3)")}
TD3_OPTIM = {
    "policy_delay": Field(int, low=1, high=100, help="TD3: the actor and the target networks step every "
                                                     "policy_delay-th update (1: every update, DDPG)"),
    "target_noise": Field(float, low=0.0, high=1.0, help="TD3: std of the Gaussian noise (action units) added to "
                                                         "the target actor's action in the TD target (0: none)"),
    "noise_clip": Field(float, low=0.0, high=1.0, help="TD3: that noise clipped to +-noise_clip"),
}
RESUME = Field(bool, help="continue from the newest complete checkpoint under the run's folder")
CHECKPOINT_EVERY = Field(int, low=1, help="gradient updates between checkpoints (and one at the end)")


def episode_steps(env_cfg: Mapping[str, Any]) -> int:
    """Behaviour steps of one episode of the ``env`` section (``seconds`` of ``hold_steps`` control steps each), as
    the behaviour env counts them."""
    return int(round(env_cfg["seconds"] / CONTROL_TIMESTEP)) // env_cfg["hold_steps"]


def frames_per_batch(config: Mapping[str, Any]) -> int:
    """Frames of one collector iteration of a behaviour config: one episode of each of ``env.num_envs`` robots."""
    return config["env"]["num_envs"] * episode_steps(config["env"])


def run_kind(name: str, schema: Mapping[str, Any]) -> RunKind:
    """The :class:`~meped_rl.training.checkpoint.RunKind` of the checkpoints of behaviour recipe ``name``."""
    return RunKind(name, schema, frames_per_batch)


def check_sections(cfg: Config) -> None:
    """The cross-key checks the behaviour configs share (``ValueError`` naming the keys)."""
    if cfg.exploration.sigma_end > cfg.exploration.sigma_init:
        raise ValueError("config key 'exploration.sigma_end' must be <= exploration.sigma_init")
    if cfg.replay_buffer.size < cfg.optim.batch_size:
        raise ValueError("config key 'replay_buffer.size' must be >= optim.batch_size")
    if cfg.optim.target_noise > 0 and cfg.optim.noise_clip <= 0:
        raise ValueError(f"config key 'optim.noise_clip' must be > 0 when optim.target_noise > 0 (got "
                         f"{cfg.optim.noise_clip}: the clipped noise would be 0)")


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


def start_run(cfg: Config, out: Path, kind: RunKind) -> Path | None:
    """Seed torch and Python with ``seed``, set the threads and make ``out`` ready
    (:func:`meped_rl.training.loop.prepare_output`): the checkpoint to resume from with ``resume=true``, else
    ``None``."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    return prepare_output(out, cfg.to_dict(), kind, cfg.resume)


def train_behaviour(cfg: Config, out: Path, kind: RunKind, *, env: EnvBase, eval_env: EnvBase,
                    actor: torch.nn.Module, critic: torch.nn.Module, resume_from: Path | None,
                    score: Callable[[dict[str, Any]], tuple[float, ...]], save: Callable[[Path, dict[str, Any]], Any],
                    best_name: str, final_name: str, batch_scalars: Callable[[Any], dict[str, float]],
                    exp_name: str, start: float, transitions: Callable[[Any], Any] | None = None,
                    after_iteration: Callable[[dict[str, Any]], None] | None = None,
                    timings: dict[str, float] | None = None) -> dict[str, Any]:
    """Train the behaviour ``actor`` with ``critic`` on the training ``env`` (stepped in this process), selecting
    on ``eval_env`` (:func:`evaluate` on ``seed + SELECTION_SEEDS``, the best by ``score(row)``), with the
    exploration, loss, target update, optimisers, behaviour cloning (``optim.bc_weight``, 0 where the config has
    none), TD3's options, replay buffer and collector of ``cfg``'s sections; ``save(path, metrics)`` writes a
    behaviour file, ``out/best_name`` and ``out/final_name``. Returns the loop's summary
    (:func:`meped_rl.training.loop.train_off_policy`)."""
    from meped_rl.envs.seeds import SELECTION_SEEDS

    policy = make_exploration(cfg.exploration, actor, env.action_spec)
    loss, target_updater = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    cloning = BehaviourCloning(actor, cfg.optim.get("bc_weight", 0.0))  # the untrained actor's (the prior's) actions
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size)
    learner = Learner(loss, target_updater, optimizers, replay, cfg.optim, cloning,
                      make_target_smoothing(cfg.optim, env.action_spec))
    fpb = frames_per_batch(cfg)
    if fpb != env.batch_size[0] * env.episode_steps:
        raise ValueError(f"{kind.name}: the env's episodes of {env.episode_steps} steps are not the config's "
                         f"({episode_steps(cfg.env)})")

    # is_init marks each episode's first step: the OU noise restarts there instead of running on from the last
    # iteration's episode (which a resumed run could not repeat)
    collect_env = TransformedEnv(env, InitTracker())

    def collector(frames_done: int) -> Any:
        return make_collector(cfg.collector, fpb, lambda worker: collect_env, policy, env=collect_env,
                              warmup_done=frames_done)

    def report(row: dict[str, Any]) -> None:
        if cfg.logger.progress:
            print(json.dumps(row), flush=True)

    counts = ("iteration", "frames", "updates")
    selection = Selection(lambda: evaluate(eval_env, actor, cfg.seed + SELECTION_SEEDS), score,
                          lambda row: save(out / best_name, row), report=report)
    schedule = Schedule(cfg.collector.total_frames, cfg.collector.warmup_frames, cfg.logger.eval_every,
                        cfg.logger.checkpoint_every)
    run = RunSpec(out, cfg, kind, schedule, resume_from=resume_from, seed=cfg.seed, timings=dict(timings or {}),
                  start=start)
    try:
        return train_off_policy(run, make_collector=collector, env=collect_env, actor=actor, noise=policy[-1],
                                learner=learner, selection=selection,
                                logger=make_logger("csv", out / "logs", exp_name=exp_name),
                                batch_scalars=batch_scalars, transitions=transitions, after_iteration=after_iteration,
                                save_final=lambda c: save(out / final_name, {k: c[k] for k in counts}))
    finally:
        eval_env.close()


def run_training(name: str, train_fn: Any, cfg: Config, out: Path) -> int:
    """Run ``train_fn(cfg, out)`` as the main of recipe ``name``: exit status 0 done, 2 a missing file, bad value or
    checkpoint that cannot be resumed (its first line on stderr), 3 a divergence (a NaN or inf, or a stopped run);
    the summary's counters printed as one JSON line."""
    try:
        result = train_fn(cfg, out)
    except (FileNotFoundError, ValueError) as err:
        if "NaN or inf" in str(err) and not isinstance(err, CheckpointError):
            print(f"{name}: diverged: {err}", file=sys.stderr)
            return 3
        print(f"{name}: {(str(err).strip().splitlines() or [type(err).__name__])[0]}", file=sys.stderr)
        return 2
    print(json.dumps({k: result[k] for k in ("status", "iteration", "frames", "updates", "wall_time_s")}))
    return 0 if result["status"] == "done" else 3
