"""The DDPG / TD3 fine-tuning of the DNN-CPG (SPEC §6): :func:`train` runs it for a config of
:data:`meped_rl.training.ddpg.SCHEMA`; ``recipes/train_ddpg.py`` is its command line.

:func:`train` builds the pieces (:mod:`meped_rl.training.ddpg`'s builders) and drives the off-policy loop,
:func:`meped_rl.training.loop.train_off_policy`: one episode per robot an iteration
(:func:`meped_rl.training.ddpg.make_collector`), ``optim.utd_ratio`` updates a frame once
``collector.warmup_frames`` are in, the deterministic actor evaluated every ``logger.eval_every`` iterations on
model-selection seeds (``seed +`` :data:`meped_rl.envs.seeds.SELECTION_SEEDS` ``+ k``), a checkpoint every
``logger.checkpoint_every`` updates and at the end. Under its output folder it writes logs/ (CSV scalars),
checkpoint/ (everything to resume), actor_best.pt and actor_final.pt (the DNN-CPG core in the pre-training
checkpoint format), eval.jsonl, summary.json and config.json.

``resume=true`` continues from the newest complete checkpoint (:func:`open_resume`); a checkpoint that cannot be
resumed is a :class:`meped_rl.training.checkpoint.CheckpointError`. A divergence (:func:`diverged`) ends the loop
with a ``status`` that says so, the last good checkpoint kept and no actor_final.pt written.
"""

from __future__ import annotations

import functools
import random
import shutil
from pathlib import Path
from typing import Any

import torch

from meped_rl.envs.seeds import SELECTION_SEEDS
from meped_rl.training.checkpoint import DDPG_RUN, CheckpointError
from meped_rl.training.config import Config
from meped_rl.training.ddpg import (
    BehaviourCloning,
    NonFiniteLossError,
    add_policy_transforms,
    export_actor,
    frames_per_batch,
    freeze_actor_parts,
    make_actor,
    make_base_env,
    make_collector,
    make_ddpg_critic,
    make_exploration,
    make_logger,
    make_loss,
    make_optimizers,
    make_replay_buffer,
    make_target_smoothing,
    make_train_env,
    reward_options,
    reward_weights,
)
from meped_rl.training.evaluation import EvalEpisodes, evaluate_commands
from meped_rl.training.loop import (
    Learner,
    RunSpec,
    Schedule,
    Selection,
    check_update,
    diverged,
    prepare_output,
    rewind_logs,
    train_off_policy,
)
from meped_rl.training.loop import open_resume as _open_resume

__all__ = ["NonFiniteLossError", "batch_scalars", "check_update", "diverged", "open_resume", "rewind_logs", "train"]


def batch_scalars(batch: Any) -> dict[str, float]:
    """Training scalars of one collected batch: mean reward and terms, falls, episodes."""
    nxt = batch["next"]
    out = {"train/reward": float(nxt["reward"].mean()), "train/falls": float(nxt["terminated"].sum())}
    if "reward_terms" in nxt.keys():
        for name in nxt["reward_terms"].keys():
            out[f"train/{name}"] = float(nxt["reward_terms", name].mean())
    return out


def open_resume(cfg: Config, out: Path) -> Path:
    """The checkpoint directory to resume ``cfg`` from, checked against ``cfg``; logs rewound to it
    (:func:`meped_rl.training.loop.open_resume`)."""
    return _open_resume(cfg.to_dict(), out, DDPG_RUN)


def train(cfg: Config, out: Path) -> dict[str, Any]:
    """The training run; returns the summary written to ``out/summary.json``."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    resume_from = prepare_output(out, cfg.to_dict(), DDPG_RUN, cfg.resume)

    # ---- env, actor, critic, exploration, loss, optimisers, replay buffer ----
    env = make_base_env(cfg.env, cfg.seed)
    try:
        actor = make_actor(cfg.actor, env)
    except (FileNotFoundError, ValueError) as err:
        if cfg.actor.init != "pretrained":  # a scratch actor reads no checkpoint: the error is about something else
            raise
        raise CheckpointError(f"actor.checkpoint: {err}") from err
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    policy = make_exploration(cfg.exploration, actor, env.action_spec)
    behaviour_cloning = BehaviourCloning(actor, cfg.optim.bc_weight)
    freeze_actor_parts(actor, cfg.actor.trainable)
    loss, target_net_updater = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    smoothing = make_target_smoothing(cfg.optim, env.action_spec)
    shutil.rmtree(out / "replay_scratch", ignore_errors=True)  # an earlier process's memmap files (resume reloads)
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size, out / "replay_scratch")
    slices = cfg.replay_buffer.slice_len if cfg.replay_buffer.sampler == "slice" else None
    learner = Learner(loss, target_net_updater, optimizers, replay, cfg.optim, behaviour_cloning, smoothing, slices)

    # the collector is built after the checkpoint is loaded, so that its warm-up counts the frames already collected
    # picklable, for worker processes
    env_factory = functools.partial(make_train_env, cfg.env, cfg.seed, cfg.critic.history, actor)
    fpb = frames_per_batch(cfg)

    def collector(frames_done: int) -> Any:
        return make_collector(cfg.collector, fpb, env_factory, policy, env=env, warmup_done=frames_done)

    # the env's RNG states are checkpointed only when it is the one that collects: Ray or worker processes
    # step envs of their own, which a resumed run re-seeds instead
    in_process = cfg.collector.backend == "local" and cfg.collector.num_workers == 1
    weights, options = reward_weights(cfg.env), reward_options(cfg.env)  # selection scores the training reward
    commands = list(zip(cfg.logger.eval_speeds, cfg.logger.eval_yaw_rates, strict=True))

    def evaluate() -> dict[str, Any]:
        """Deterministic episodes of the current actor at each evaluation command."""
        episodes = EvalEpisodes(cfg.env.task, 0.0, cfg.logger.eval_episodes, cfg.logger.eval_seconds,
                                seed=cfg.seed + SELECTION_SEEDS, variant=cfg.env.variant, reward_weights=weights,
                                reward_options=options)
        return evaluate_commands(actor, episodes, commands, primer=actor.make_tensordict_primer())

    def judge(row: dict[str, Any], counters: dict[str, Any]) -> None:
        """The training objective on the evaluation episodes as the ``score``: the per-step mean of the reward,
        whose sum includes the logged gait-averaged terms (``("reward_terms", "mean_velocity"/"yaw_rate"/
        "gait_cot")``); ``criterion_met`` against the first evaluation (iteration 0, the initial actor)."""
        row["score"] = row["reward"]
        base = counters.setdefault("baseline", {k: row[k] for k in ("stability", "cot")})
        row["criterion_met"] = bool(row["walks"] and row["stability"] > base["stability"]
                                    and row["cot"] < base["cot"] and counters["iteration"] > 0)
        if row["criterion_met"]:
            counters.setdefault("criterion_wall_time_s", row["wall_time_s"])

    def score(row: dict[str, Any]) -> float:
        """Actors meeting the criterion first, then those that walk, then by the training objective; the initial
        actor competes too, so fine-tuning that only made the evaluations worse leaves its starting point as the
        best."""
        return row["score"] + 1000.0 * (row["walks"] + row["criterion_met"])

    selection = Selection(
        evaluate, score, lambda row: export_actor(out / "actor_best.pt", actor, row), judge=judge,
        scalars=lambda row: {f"eval/{key}": float(row[key]) for key in (
            "speed_error", "yaw_rate_error_abs", "falls", "cot", "stability", "reward", "lateral_drift")},
        postfix=lambda row: {"v_err": f"{row['speed_error']:.2f}", "falls": row["falls"],
                             "stab": f"{row['stability']:.3f}", "cot": f"{row['cot']:.1f}"})
    schedule = Schedule(cfg.collector.total_frames, cfg.collector.warmup_frames, cfg.logger.eval_every,
                        cfg.logger.checkpoint_every)
    run = RunSpec(out, cfg, DDPG_RUN, schedule, resume_from=resume_from, seed=cfg.seed,
                  progress=cfg.logger.progress, desc="ddpg")
    return train_off_policy(run, make_collector=collector, env=env if in_process else None, actor=actor,
                            noise=policy[-1], learner=learner, selection=selection,
                            logger=make_logger(cfg.logger.backend, out / "logs"), batch_scalars=batch_scalars,
                            save_final=lambda counters: export_actor(out / "actor_final.pt", actor))
