"""The off-policy training loop every training recipe drives (the locomotion DDPG / TD3 fine-tuning,
``recipes/train_ddpg.py``; the obstacle behaviour, ``recipes/train_behaviour.py``; the camera search,
``recipes/train_search.py``).

:func:`train_off_policy` takes small explicit pieces a recipe builds with :mod:`meped_rl.training.ddpg`'s builders:
the collector (a factory of the frames already collected, for the random warm-up), the exploration noise, the
:class:`Learner` (loss, target update, optimisers, replay buffer and the update options: DDPG, or TD3's twin critics,
target smoothing and policy delay, a critic-only warm-up, behaviour cloning), the :class:`Selection` (an
evaluation returning a score dict, the selection rule, the save of the best actor), the logger, and the
:class:`RunSpec` (output folder, config, :class:`~meped_rl.training.checkpoint.RunKind`, :class:`Schedule`).

One iteration: collect one episode per robot, add its transitions to the replay buffer, run ``utd_ratio``
updates a frame once ``warmup_frames`` are in (:meth:`Learner.update_round`), check the updated networks
(:func:`check_update`), anneal the noise, evaluate every ``eval_every`` iterations and at the end (the first
evaluation, at iteration 0, is the initial actor's), keep the best actor by the selection rule, log the scalars,
and checkpoint every ``checkpoint_every`` updates and at the end (:mod:`meped_rl.training.checkpoint`: weights,
optimisers, targets, replay buffer, counters, RNG states). Under ``out`` it writes config.json, eval.jsonl (one
row per evaluation), logs/, checkpoint/ and summary.json.

A resumed run (:func:`prepare_output` with ``resume``) continues from the newest complete checkpoint, with the
logs rewound to it: the same updates in the same order and the same RNG draws as the uninterrupted run, so the
same final weights and evaluation rows (the training env in this process; worker envs are re-seeded).

Statuses: ``done``; ``stopped: <why>; <checkpoint kept or none>`` when the training diverged (:func:`diverged`:
a non-finite loss, gradient, parameter or action), the last good checkpoint kept and no final actor saved.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from meped_rl.training.checkpoint import (
    CheckpointError,
    RunKind,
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
    TargetSmoothing,
    as_slices,
    update,
    update_schedule,
)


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


def open_resume(config: dict[str, Any], out: Path, kind: RunKind) -> Path:
    """The checkpoint directory under ``out`` to resume the ``kind`` run of ``config`` (a plain dict) from,
    checked against ``config`` (only ``kind.resumable_keys`` may differ); logs rewound to it.
    :class:`~meped_rl.training.checkpoint.CheckpointError` when there is none to resume or nothing is left to do."""
    path = find_checkpoint(out / "checkpoint")
    if path.name != "checkpoint":
        print(f"{kind.name}: resuming from {path} (the newest complete checkpoint)", file=sys.stderr)
    payload = read_checkpoint(path, kind)
    check_resumable(payload["config"], config, str(path), kind.resumable_keys)
    frames, total = payload["counters"]["frames"], config["collector"]["total_frames"]
    if frames >= total:
        raise CheckpointError(f"checkpoint {str(path)!r} has already collected {frames} frames: nothing left to do "
                              f"with collector.total_frames={total}")
    rewind_logs(out, payload["counters"]["iteration"], frames)
    return path


def prepare_output(out: Path, config: dict[str, Any], kind: RunKind, resume: bool) -> Path | None:
    """Make ``out`` ready for a run of ``config``: with ``resume``, the checkpoint to resume from
    (:func:`open_resume`); else ``None``, and the logs of an earlier run in ``out`` removed (a fresh run starts
    them afresh instead of appending). Writes ``out/config.json``."""
    resume_from = open_resume(config, out, kind) if resume else None
    if resume_from is None:
        (out / "eval.jsonl").unlink(missing_ok=True)
        shutil.rmtree(out / "logs", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(config, indent=2))
    return resume_from


@dataclasses.dataclass(frozen=True)
class Schedule:
    """The run's counts: ``total_frames`` collected in all (warm-up included), ``warmup_frames`` before the first
    update, an evaluation every ``eval_every`` collector iterations (and at the end), a checkpoint every
    ``checkpoint_every`` updates (and at the end)."""

    total_frames: int
    warmup_frames: int
    eval_every: int
    checkpoint_every: int


@dataclasses.dataclass
class Learner:
    """What the updates change and how: ``loss`` (a ``DDPGLoss`` of the actor and the critic, one or twin),
    its soft ``target_updater``, the ``optimizers`` (``actor``, ``critic``), the ``replay`` buffer, and the
    update options of the ``optim`` section (``utd_ratio``, ``max_grad_norm``, ``critic_warmup_updates``,
    ``policy_delay``, ``compile``), ``behaviour_cloning`` (its reference is checkpointed; weight 0: off),
    TD3's target ``smoothing`` (``None``: DDPG's target) and ``slice_len`` (replay samples of trajectory slices
    of that length; ``None``: transitions)."""

    loss: Any
    target_updater: Any
    optimizers: dict[str, torch.optim.Optimizer]
    replay: Any
    optim: Any
    behaviour_cloning: BehaviourCloning
    smoothing: TargetSmoothing | None = None
    slice_len: int | None = None

    def update_round(self, frames: int, counters: dict[str, Any]) -> list[dict[str, float]]:
        """The ``max(1, round(frames x utd_ratio))`` updates after an iteration of ``frames`` frames, in the order of
        :func:`~meped_rl.training.ddpg.update_schedule` (the actor after the critic's warm-up and, like the target
        update, every ``policy_delay``-th update); ``counters["updates"]`` counts them. Each update's losses."""
        losses = []
        for _ in range(max(1, round(frames * self.optim.utd_ratio))):
            sample = self.replay.sample()
            if self.slice_len is not None:
                sample = as_slices(sample, self.slice_len)
            train_actor, step_targets = update_schedule(counters["updates"], self.optim)
            losses.append(update(self.loss, sample, self.optimizers, self.optim.max_grad_norm, train_actor,
                                 self.behaviour_cloning, compile=self.optim.compile, smoothing=self.smoothing))
            if step_targets:
                self.target_updater.step()
            counters["updates"] += 1
        return losses


@dataclasses.dataclass
class Selection:
    """The model selection: ``evaluate()`` the current (deterministic) actor's score dict; ``judge(row,
    counters)`` adds fields derived from it to the evaluation row (and may keep values in ``counters``, which
    are checkpointed); ``score(row)`` the selection rule (a number or a tuple, larger is better);
    ``save_best(row)`` saves the actor that improved it; ``scalars(row)`` the logged ``eval/`` scalars,
    ``postfix(row)`` the progress bar's, ``report(row)`` anything else (a printed line)."""

    evaluate: Callable[[], dict[str, Any]]
    score: Callable[[dict[str, Any]], float | tuple[float, ...]]
    save_best: Callable[[dict[str, Any]], Any]
    judge: Callable[[dict[str, Any], dict[str, Any]], None] | None = None
    scalars: Callable[[dict[str, Any]], dict[str, float]] | None = None
    postfix: Callable[[dict[str, Any]], dict[str, Any]] | None = None
    report: Callable[[dict[str, Any]], None] | None = None


@dataclasses.dataclass
class RunSpec:
    """The run: its ``out`` folder, its validated ``config`` (a :class:`~meped_rl.training.config.Config`, stored
    in checkpoints and compared on resume), the checkpoints' ``kind``, the :class:`Schedule`, the checkpoint to
    resume from (``resume_from``: :func:`prepare_output`), the training seed (``seed``: worker envs of a resumed
    multi-process run are re-seeded ``seed + iteration``), the progress bar (``progress``, ``desc``), the
    starting ``timings`` and the ``start`` of the wall-time clock."""

    out: Path
    config: Config
    kind: RunKind
    schedule: Schedule
    resume_from: Path | None = None
    seed: int = 0
    progress: bool = False
    desc: str = "train"
    timings: dict[str, float] = dataclasses.field(default_factory=dict)
    start: float = dataclasses.field(default_factory=time.perf_counter)


def _noise_scale(noise: torch.nn.Module) -> float:
    """The exploration noise's current scale: the Gaussian's sigma, or the OU process's eps."""
    return float(getattr(noise, "sigma", getattr(noise, "eps", torch.zeros(()))))


def _better(score: Any, best: Any) -> bool:
    if isinstance(score, tuple | list):
        return tuple(score) > tuple(best)
    return score > best


def _initial_best(score: Any) -> Any:
    return [-math.inf] * len(score) if isinstance(score, tuple | list) else -math.inf


def train_off_policy(run: RunSpec, *, make_collector: Callable[[int], Any], env: Any, actor: torch.nn.Module,
                     noise: torch.nn.Module, learner: Learner, selection: Selection, logger: Any,
                     batch_scalars: Callable[[TensorDictBase], dict[str, float]],
                     save_final: Callable[[dict[str, Any]], Any],
                     transitions: Callable[[TensorDictBase], TensorDictBase] | None = None,
                     after_iteration: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the loop (module docstring); returns the summary written to ``run.out/summary.json``.

    ``make_collector(frames_done)`` builds the collector once the checkpoint is loaded (its random warm-up
    counts the frames already collected); ``env`` is the training env stepped in this process (its RNG states
    are checkpointed), ``None`` when workers step their own; ``noise`` the exploration module (``step()`` once an
    iteration); ``batch_scalars(batch)`` an iteration's ``train/`` scalars; ``transitions(batch)`` the flat
    transitions the replay buffer keeps (default: all of ``batch``); ``after_iteration(counters)`` runs after
    each iteration's updates and once after a checkpoint is restored (state that follows from the counters,
    e.g. a curriculum); ``save_final(counters)`` saves the final actor of a run that did not diverge.
    """
    out, kind, sched = run.out, run.kind, run.schedule
    ckpt_dir = out / "checkpoint"
    modules = {"loss": learner.loss, "noise": noise, "bc_reference": learner.behaviour_cloning.reference}
    counters: dict[str, Any] = {"iteration": 0, "frames": 0, "updates": 0, "best_score": None}
    payload = None
    if run.resume_from is not None:
        payload = load_checkpoint(run.resume_from, modules=modules, optimizers=learner.optimizers,
                                  replay_buffer=learner.replay, kind=kind)
        counters.update(payload["counters"])
        print(f"resumed from {run.resume_from} at iteration {counters['iteration']}, {counters['updates']} updates")
    collector = make_collector(counters["frames"])
    if payload is not None:
        restore_rng(payload["rng"], env)
        if env is None:
            collector.set_seed(run.seed + counters["iteration"])
        if after_iteration is not None:
            after_iteration(counters)
    flatten = transitions or (lambda batch: batch.reshape(-1))
    pbar = tqdm(total=sched.total_frames, initial=counters["frames"], disable=not run.progress, dynamic_ncols=True,
                desc=run.desc)
    timings = {**run.timings, "collect": 0.0, "update": 0.0, "eval": 0.0}
    status = "done"
    start = run.start
    payload_wall = counters.get("wall_time_s", 0.0)  # wall time before this (resumed) process

    def evaluate() -> dict[str, Any]:
        """One evaluation row (also appended to eval.jsonl); the actor saved when it is the best so far."""
        row = selection.evaluate()
        row.update(iteration=counters["iteration"], frames=counters["frames"], updates=counters["updates"],
                   wall_time_s=time.perf_counter() - start + payload_wall)
        if selection.judge is not None:
            selection.judge(row, counters)
        with open(out / "eval.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        score = selection.score(row)
        if counters["best_score"] is None:
            counters["best_score"] = _initial_best(score)
        if _better(score, counters["best_score"]):
            counters["best_score"] = list(score) if isinstance(score, tuple | list) else score
            selection.save_best(row)
        if selection.report is not None:
            selection.report(row)
        return row

    if payload is None:
        evaluate()
    tick = time.perf_counter()

    checkpointed = run.resume_from is not None
    batches = iter(collector)
    while True:
        try:
            batch = next(batches)
            timings["collect"] += time.perf_counter() - tick
            counters["iteration"] += 1
            counters["frames"] += batch.numel()
            flat = flatten(batch)
            if payload is not None and counters["iteration"] == payload["counters"]["iteration"] + 1:
                check_replay_columns(payload["replay"], flat, str(run.resume_from))
            learner.replay.extend(flat)
            scalars = batch_scalars(batch)

            tick = time.perf_counter()
            losses: list[dict[str, float]] = []
            if counters["frames"] >= sched.warmup_frames:
                losses = learner.update_round(batch.numel(), counters)
                check_update(learner.loss, actor, flat[:16])
                collector.update_policy_weights_()
            timings["update"] += time.perf_counter() - tick
            noise.step()
            if after_iteration is not None:
                after_iteration(counters)
            for key in losses[0] if losses else ():
                scalars[f"train/{key}"] = float(np.mean([x[key] for x in losses]))
            scalars["train/sigma"] = _noise_scale(noise)

            tick = time.perf_counter()
            if counters["iteration"] % sched.eval_every == 0 or counters["frames"] >= sched.total_frames:
                row = evaluate()
                if selection.scalars is not None:
                    scalars.update(selection.scalars(row))
                if selection.postfix is not None:
                    pbar.set_postfix(**selection.postfix(row))
            timings["eval"] += time.perf_counter() - tick
        except (NonFiniteLossError, ValueError) as err:
            if not diverged(err):
                raise
            kept = f"last good checkpoint kept at {ckpt_dir}" if checkpointed else "no checkpoint was written"
            status = f"stopped: {err}; {kept}"
            print(f"{kind.name}: {status}", file=sys.stderr)
            break
        for key, value in scalars.items():
            logger.log_scalar(key, value, step=counters["frames"])
        pbar.update(batch.numel())

        finished = counters["frames"] >= sched.total_frames
        last_ckpt = counters.get("checkpoint_updates", 0)
        if finished or counters["updates"] - last_ckpt >= sched.checkpoint_every:
            counters["checkpoint_updates"] = counters["updates"]
            counters["wall_time_s"] = time.perf_counter() - start + payload_wall
            save_checkpoint(ckpt_dir, config=run.config, modules=modules, optimizers=learner.optimizers,
                            replay_buffer=learner.replay, counters=counters, rng=capture_rng(env))
            checkpointed = True
        if finished:
            break
        tick = time.perf_counter()
    collector.shutdown()
    pbar.close()
    if status == "done":
        save_final(counters)
    wall = time.perf_counter() - start
    result = {"status": status, **{k: v for k, v in counters.items() if k != "best_score"},
              "best_score": counters["best_score"], "wall_time_s": wall,
              "frames_per_s": counters["frames"] / max(timings["collect"], 1e-9),
              "updates_per_s": counters["updates"] / max(timings["update"], 1e-9), "timings_s": timings,
              "frames_per_batch": kind.frames_per_batch(run.config)}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    return result
