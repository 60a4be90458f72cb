"""The DDPG / TD3 fine-tuning loop of the DNN-CPG (SPEC §6): :func:`train` runs it for a config of
:data:`meped_rl.training.ddpg.SCHEMA`; ``recipes/train_ddpg.py`` is its command line.

:func:`train` collects one episode per robot an iteration (:func:`meped_rl.training.ddpg.make_collector`), adds it
to the replay buffer, runs ``optim.utd_ratio`` updates a frame once ``collector.warmup_frames`` are in, evaluates
the deterministic actor every ``logger.eval_every`` iterations on model-selection seeds (``seed +``
:data:`meped_rl.envs.seeds.SELECTION_SEEDS` ``+ k``), and checkpoints every ``logger.checkpoint_every`` updates
and at the end. Under its output folder it writes logs/ (CSV scalars), checkpoint/ (everything to resume),
actor_best.pt and actor_final.pt (the DNN-CPG core in the pre-training checkpoint format), eval.jsonl,
summary.json and config.json.

``resume=true`` continues from the newest complete checkpoint (:func:`open_resume`); a checkpoint that cannot be
resumed is a :class:`meped_rl.training.checkpoint.CheckpointError`. A divergence (:func:`diverged`) ends the loop
with a ``status`` that says so, the last good checkpoint kept and no actor_final.pt written.
"""

from __future__ import annotations

import functools
import json
import math
import random
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from meped_rl.envs.seeds import SELECTION_SEEDS
from meped_rl.training.checkpoint import (
    CheckpointError,
    capture_rng,
    check_replay_columns,
    check_resumable,
    find_checkpoint,
    load_checkpoint,
    read_checkpoint,
    restore_rng,
    save_checkpoint,
)
from meped_rl.training.config import Config
from meped_rl.training.ddpg import (
    BehaviourCloning,
    NonFiniteLossError,
    add_policy_transforms,
    as_slices,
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
    update,
    update_schedule,
)
from meped_rl.training.evaluation import EvalEpisodes, evaluate_commands


def batch_scalars(batch: Any) -> dict[str, float]:
    """Training scalars of one collected batch: mean reward and terms, falls, episodes."""
    nxt = batch["next"]
    out = {"train/reward": float(nxt["reward"].mean()), "train/falls": float(nxt["terminated"].sum())}
    if "reward_terms" in nxt.keys():
        for name in nxt["reward_terms"].keys():
            out[f"train/{name}"] = float(nxt["reward_terms", name].mean())
    return out


def diverged(err: Exception) -> bool:
    """Whether ``err`` means the training diverged: the update's NaN guard, or a finite-value check of the
    actor or env (their ``ValueError`` messages say "NaN or inf", e.g. ``omega0 contains non-finite values (NaN
    or inf)`` from an actor whose exploded weights overflow)."""
    return isinstance(err, NonFiniteLossError) or (isinstance(err, ValueError) and "NaN or inf" in str(err))


def check_update(loss: torch.nn.Module, actor: torch.nn.Module, transitions: Any) -> None:
    """:class:`NonFiniteLossError` if the updates left a parameter of ``loss`` (actor, critic, targets)
    holding NaN or inf, or left finite actor weights whose actions on ``transitions`` (states collected
    this iteration) are not finite; the actor's own checks raise the ``ValueError`` :func:`diverged`
    recognises when its oscillator inputs overflow."""
    for name, p in loss.named_parameters():
        if not bool(torch.isfinite(p).all()):
            raise NonFiniteLossError(f"parameter {name} holds NaN or inf after the update")
    with torch.no_grad():
        action = actor(transitions.select(*actor.in_keys, strict=False).clone(False))["action"]
    if not bool(torch.isfinite(action).all()):
        raise NonFiniteLossError("the updated actor's actions hold NaN or inf")


def rewind_logs(out: Path, iteration: int, frames: int) -> None:
    """Drop the rows of ``out/eval.jsonl`` after ``iteration`` and of the CSV logs under ``out/logs`` after
    step ``frames`` (and any partly written last row), so that a resumed run does not duplicate them."""
    def keep_eval(line: str) -> bool:
        try:
            return json.loads(line)["iteration"] <= iteration
        except (ValueError, KeyError, TypeError):
            return False

    def keep_csv(line: str) -> bool:
        step, _, value = line.partition(",")
        try:
            float(value)
            return int(step) <= frames
        except ValueError:
            return False

    files = [(out / "eval.jsonl", keep_eval)] + [(f, keep_csv) for f in sorted((out / "logs").rglob("*.csv"))]
    for file, keep in files:
        if not file.is_file():
            continue
        lines = file.read_text().splitlines(keepends=True)
        kept = [line for line in lines if line.endswith("\n") and keep(line)]
        if kept != lines:
            tmp = file.with_name(file.name + ".tmp")
            tmp.write_text("".join(kept))
            tmp.replace(file)


def open_resume(cfg: Config, out: Path) -> Path:
    """The checkpoint directory to resume ``cfg`` from, checked against ``cfg``; logs rewound to it."""
    path = find_checkpoint(out / "checkpoint")
    if path.name != "checkpoint":
        print(f"train_ddpg: resuming from {path} (the newest complete checkpoint)", file=sys.stderr)
    payload = read_checkpoint(path)
    check_resumable(payload["config"], cfg.to_dict(), str(path))
    frames = payload["counters"]["frames"]
    if frames >= cfg.collector.total_frames:
        raise CheckpointError(f"checkpoint {str(path)!r} has already collected {frames} frames: nothing left to do "
                              f"with collector.total_frames={cfg.collector.total_frames}")
    rewind_logs(out, payload["counters"]["iteration"], frames)
    return path


def train(cfg: Config, out: Path) -> dict[str, Any]:
    """The training loop; returns the summary written to ``out/summary.json``."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    random.seed(cfg.seed)
    ckpt_dir = out / "checkpoint"
    resume_from = open_resume(cfg, out) if cfg.resume else None
    if resume_from is None:  # a fresh run into a used folder starts its logs afresh instead of appending
        (out / "eval.jsonl").unlink(missing_ok=True)
        shutil.rmtree(out / "logs", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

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
    noise = policy[-1]
    behaviour_cloning = BehaviourCloning(actor, cfg.optim.bc_weight)
    freeze_actor_parts(actor, cfg.actor.trainable)
    loss, target_net_updater = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    smoothing = make_target_smoothing(cfg.optim, env.action_spec)
    shutil.rmtree(out / "replay_scratch", ignore_errors=True)  # an earlier process's memmap files (resume reloads)
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size, out / "replay_scratch")
    modules = {"loss": loss, "noise": noise, "bc_reference": behaviour_cloning.reference}
    counters: dict[str, Any] = {"iteration": 0, "frames": 0, "updates": 0, "best_score": -math.inf}
    payload = None
    if resume_from is not None:
        payload = load_checkpoint(resume_from, modules=modules, optimizers=optimizers, replay_buffer=replay)
        counters.update(payload["counters"])
        print(f"resumed from {resume_from} at iteration {counters['iteration']}, {counters['updates']} updates")

    # ---- collector (built after the checkpoint so its warm-up counts the frames already collected) ----
    env_factory = functools.partial(make_train_env, cfg, actor)  # picklable, for worker processes
    collector = make_collector(cfg, env_factory, policy, env=env, warmup_done=counters["frames"])
    # the env's RNG states are checkpointed only when it is the one that collects: Ray or worker processes
    # step envs of their own, which a resumed run re-seeds instead
    in_process = cfg.collector.backend == "local" and cfg.collector.num_workers == 1
    if payload is not None:
        restore_rng(payload["rng"], env if in_process else None)
        if not in_process:
            collector.set_seed(cfg.seed + counters["iteration"])
    logger = make_logger(cfg.logger.backend, out / "logs")
    fpb = frames_per_batch(cfg)
    pbar = tqdm(total=cfg.collector.total_frames, initial=counters["frames"], disable=not cfg.logger.progress,
                dynamic_ncols=True, desc="ddpg")
    weights, options = reward_weights(cfg.env), reward_options(cfg.env)  # selection scores the training reward
    timings = {"collect": 0.0, "update": 0.0, "eval": 0.0}
    status = "done"
    start = time.perf_counter()

    def evaluate() -> dict[str, Any]:
        """Deterministic episodes of the current actor at each evaluation command, logged to eval.jsonl (the
        first, at iteration 0, is the initial actor: the baseline of ``criterion_met``)."""
        episodes = EvalEpisodes(cfg.env.task, 0.0, cfg.logger.eval_episodes, cfg.logger.eval_seconds,
                                seed=cfg.seed + SELECTION_SEEDS, variant=cfg.env.variant, reward_weights=weights,
                                reward_options=options)
        commands = list(zip(cfg.logger.eval_speeds, cfg.logger.eval_yaw_rates, strict=True))
        summary = evaluate_commands(actor, episodes, commands, primer=actor.make_tensordict_primer())
        summary.update(iteration=counters["iteration"], frames=counters["frames"], updates=counters["updates"],
                       wall_time_s=time.perf_counter() - start + payload_wall)
        # the training objective on the evaluation episodes: the per-step mean of the reward, whose sum
        # includes the logged gait-averaged terms ("reward_terms", "mean_velocity"/"yaw_rate"/"gait_cot")
        summary["score"] = summary["reward"]
        base = counters.setdefault("baseline", {k: summary[k] for k in ("stability", "cot")})
        summary["criterion_met"] = bool(summary["walks"] and summary["stability"] > base["stability"]
                                        and summary["cot"] < base["cot"] and counters["iteration"] > 0)
        if summary["criterion_met"]:
            counters.setdefault("criterion_wall_time_s", summary["wall_time_s"])
        with open(out / "eval.jsonl", "a") as f:
            f.write(json.dumps(summary) + "\n")
        return summary

    def select(summary: dict[str, Any]) -> None:
        """Keep the best evaluated actor as actor_best.pt: actors meeting the criterion first, then those that
        walk, then by the training objective; the initial actor competes too, so fine-tuning that only made
        the evaluations worse leaves its starting point as the best."""
        score = summary["score"] + 1000.0 * (summary["walks"] + summary["criterion_met"])
        if score > counters["best_score"]:
            counters["best_score"] = score
            export_actor(out / "actor_best.pt", actor, summary)

    payload_wall = counters.get("wall_time_s", 0.0)  # wall time before this (resumed) process
    if payload is None:
        select(evaluate())
    tick = time.perf_counter()

    # ---- the loop: collect one episode per env, learn, evaluate, checkpoint ----
    checkpointed = resume_from is not None
    batches = iter(collector)
    while True:
        try:
            batch = next(batches)
            timings["collect"] += time.perf_counter() - tick
            counters["iteration"] += 1
            counters["frames"] += batch.numel()
            if payload is not None and counters["iteration"] == payload["counters"]["iteration"] + 1:
                check_replay_columns(payload["replay"], batch.reshape(-1), str(resume_from))
            replay.extend(batch.reshape(-1))
            scalars = batch_scalars(batch)

            tick = time.perf_counter()
            losses: list[dict[str, float]] = []
            if counters["frames"] >= cfg.collector.warmup_frames:
                for _ in range(max(1, round(batch.numel() * cfg.optim.utd_ratio))):
                    sample = replay.sample()
                    if cfg.replay_buffer.sampler == "slice":
                        sample = as_slices(sample, cfg.replay_buffer.slice_len)
                    train_actor, step_targets = update_schedule(counters["updates"], cfg.optim)
                    losses.append(update(loss, sample, optimizers, cfg.optim.max_grad_norm, train_actor,
                                         behaviour_cloning, compile=cfg.optim.compile, smoothing=smoothing))
                    if step_targets:
                        target_net_updater.step()
                    counters["updates"] += 1
                check_update(loss, actor, batch.reshape(-1)[:16])
                collector.update_policy_weights_()
            timings["update"] += time.perf_counter() - tick
            noise.step()
            for key in losses[0] if losses else ():
                scalars[f"train/{key}"] = float(np.mean([x[key] for x in losses]))
            scalars["train/sigma"] = float(getattr(noise, "sigma", getattr(noise, "eps", torch.zeros(()))))

            tick = time.perf_counter()
            if counters["iteration"] % cfg.logger.eval_every == 0 or counters["frames"] >= cfg.collector.total_frames:
                summary = evaluate()
                for key in ("speed_error", "yaw_rate_error_abs", "falls", "cot", "stability", "reward",
                            "lateral_drift"):
                    scalars[f"eval/{key}"] = float(summary[key])
                select(summary)
                pbar.set_postfix(v_err=f"{summary['speed_error']:.2f}", falls=summary["falls"],
                                 stab=f"{summary['stability']:.3f}", cot=f"{summary['cot']:.1f}")
            timings["eval"] += time.perf_counter() - tick
        except (NonFiniteLossError, ValueError) as err:
            if not diverged(err):
                raise
            kept = f"last good checkpoint kept at {ckpt_dir}" if checkpointed else "no checkpoint was written"
            status = f"stopped: {err}; {kept}"
            print(f"train_ddpg: {status}", file=sys.stderr)
            break
        for key, value in scalars.items():
            logger.log_scalar(key, value, step=counters["frames"])
        pbar.update(batch.numel())

        finished = counters["frames"] >= cfg.collector.total_frames
        last_ckpt = counters.get("checkpoint_updates", 0)
        if finished or counters["updates"] - last_ckpt >= cfg.logger.checkpoint_every:
            counters["checkpoint_updates"] = counters["updates"]
            counters["wall_time_s"] = time.perf_counter() - start + payload_wall
            save_checkpoint(ckpt_dir, config=cfg.to_dict(), modules=modules, optimizers=optimizers,
                            replay_buffer=replay, counters=counters,
                            rng=capture_rng(env if in_process else None))
            checkpointed = True
        if finished:
            break
        tick = time.perf_counter()
    collector.shutdown()
    pbar.close()
    if status == "done":
        export_actor(out / "actor_final.pt", actor)
    wall = time.perf_counter() - start
    result = {"status": status, **{k: v for k, v in counters.items() if k != "best_score"},
              "best_score": counters["best_score"], "wall_time_s": wall,
              "frames_per_s": counters["frames"] / max(timings["collect"], 1e-9),
              "updates_per_s": counters["updates"] / max(timings["update"], 1e-9), "timings_s": timings,
              "frames_per_batch": fpb}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    return result
