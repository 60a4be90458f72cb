"""The learned object search (report §3.2.3, §4.4 behaviour 4): the camera's object detector,
then DDPG of the search behaviour over the frozen locomotion DNN-CPG.

    .venv/bin/python recipes/train_search.py locomotion.checkpoint=outputs/demo/calibrate/checkpoint.pt
    .venv/bin/python recipes/evaluate_behaviours.py behaviours=[search] \
        learned_search=outputs/default/behaviour/search/search_best.pt

1. **Detector** (``meped_rl.behaviours.search.ObjectDetector``: the DNN-CPG's ``VisionEncoder`` with spatial
   softmax and a linear head), unless ``detector.checkpoint`` names one: ``detector.robots`` robots walk
   ``detector.steps`` behaviour steps of ``search`` episodes (``collect_frames``: half homing on the ball's
   true bearing with noise, half at random), and the frames with the simulator's labels (visible, bearing,
   distance) fit it (``train_detector``); a second set on other seeds measures it (``detector.json``, with
   the fraction of frames showing a distractor and no ball that it calls the ball).

``env.arena_family`` picks the layouts' family (``meped_rl.envs.arena.ARENA_FAMILIES``) for the detector's
frames, the training and the model selection alike: ``open`` (the default) or ``occluded`` (a wall hides the
ball in most layouts; distractors of other colours and shapes).
2. **DDPG**: ``meped_rl.behaviours.search.SearchEnv`` (camera frame and the detector's output at every
   behaviour step), the actor ``SearchMLP`` (the search prior plus an MLP on the detector's history, the
   time since the last sighting, the range and action histories and the gyro), the critic an MLP on the
   same keys, the privileged ``object_privileged`` (the ball's bearing, distance, visibility) and the
   action. Exploration, collector, ``DDPGLoss``, soft target update, optimisers and the update step are the
   locomotion recipe's builders (``meped_rl.training.ddpg``) and the loop its off-policy loop
   (``meped_rl.training.loop``), through ``meped_rl.behaviours.training.train_behaviour`` and its model-selection
   ``evaluate``: DDPG by default, TD3 with ``critic.twin``, ``optim.policy_delay``, ``optim.target_noise``; the
   replay buffer keeps no pixels (the detector is frozen: its output is what the actor reads). The prior alone
   is the model selection's iteration 0.

**[choose] An anchor to the prior** (``optim.bc_weight``, the locomotion recipe's behaviour-cloning term:
``weight x`` the mean squared difference between the actor's actions and the untrained actor's -- the prior's
-- on the same states): without it (``bc_weight=0``) the first actor updates after the critic's warm-up
took the model selection's success from 8/8 (the prior) to 1/8 within one iteration (a critic fitted on
4800 transitions does not yet rank actions far from the data), and the training reward from 0.17 to 0.00.

**The explorer** (``learner=explorer``, instead of DDPG; ``meped_rl.behaviours.search.ExplorerSearch``): after the
detector stage, ``explorer.layouts`` layouts of the arena family (seeds ``seed + EXPLORER_SEEDS + i``, held-out
``+ 100 000``) give range maps (the least range per 22.5 deg sector of a turn in place) at ``explorer.poses``
poses each, from MuJoCo's ``mj_ray`` -- the start and free places within 1.5 m --, labelled with a privileged
teacher's cost of walking into each sector (turning, then a straight leg until the camera sees the ball, then
straight to it) and the side the ball then lies on; ``ExplorerNet`` (an MLP, ``explorer.hidden``) learns the
teacher's soft choice (``softmax(-cost / explorer.temperature)``) by cross-entropy and the side by binary
cross-entropy. Writes explorer.pt
(``meped_rl.behaviours.search.load_explorer``) and explorer.json (the held-out mean cost of its picks against
the best sector's, a random one's and the longest range's).

Every seed is a training seed (``meped_rl.envs.seeds.TRAINING_SEEDS``): the robots ``seed + i``, the
detector's frames ``seed + DETECTOR_SEEDS + i`` (validation ``+ 1000``), the model selection ``seed +
SELECTION_SEEDS + k``; the 50 evaluation layouts stay unseen.

Writes outputs/<run>/behaviour/search/: detector.pt, detector.json, logs/ (CSV scalars), eval.jsonl,
search_best.pt, search_final.pt (``meped_rl.behaviours.search.load_search``) or explorer.pt, checkpoint/
(everything to resume, every ``logger.checkpoint_every`` updates and at the end), summary.json, config.json.
``resume=true`` continues the DDPG stage from the newest complete checkpoint with the same config (as
``recipes/train_behaviour.py``), with the detector this run trained (``detector.pt``; or ``detector.checkpoint``),
the same numbers as an uninterrupted run.
Exit status 0 done; 2 a bad config or checkpoint; 3 the training diverged (NaN/inf).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import meped_rl.behaviours  # noqa: F401 -- first: it selects headless EGL rendering before mujoco is imported
from meped_rl.behaviours.search import (
    ACTOR_KEYS,
    EXPLORER_SEEDS,
    PRIVILEGED_KEYS,
    SearchEnv,
    collect_frames,
    detector_metrics,
    explorer_metrics,
    explorer_samples,
    load_detector,
    make_search_actor,
    save_detector,
    save_explorer,
    save_search,
    train_detector,
    train_explorer,
)
from meped_rl.behaviours.training import run_kind, run_training, start_run, train_behaviour
from meped_rl.behaviours.training_config import SEARCH_SCHEMA
from meped_rl.behaviours.training_config import check_search_config as check_config
from meped_rl.envs.arena import ARENA_FAMILIES, REWARD_TERMS
from meped_rl.envs.seeds import (
    DETECTOR_SEEDS,
    DETECTOR_VALIDATION_OFFSET,
    SELECTION_SEEDS,
    check_training_seeds,
)
from meped_rl.modules.critic import CriticConfig, make_critic
from meped_rl.training.config import Config, ConfigError, Field, load_config
from meped_rl.training.console import quiet_libraries

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "train_search.yaml"
#: The search training's schema with the arena family of its layouts (``env.arena_family``), the learner
#: (``learner``) and the explorer's section (``explorer``).
SCHEMA = {**SEARCH_SCHEMA, "env": {**SEARCH_SCHEMA["env"], "arena_family": Field(
    str, choices=ARENA_FAMILIES, help="the search layouts' arena family (meped_rl.envs.arena)")},
    "learner": Field(str, choices=("ddpg", "explorer"), help="ddpg: the search actor by DDPG; explorer: the "
                     "exploration network by supervision from the privileged teacher (no DDPG)"),
    "explorer": {
        "layouts": Field(int, low=1, high=100_000), "validation_layouts": Field(int, low=1, high=100_000),
        "poses": Field(int, low=1, high=100), "hidden": Field(list, item=int, low=1, min_length=1),
        "epochs": Field(int, low=1), "batch_size": Field(int, low=1), "lr": Field(float, gt=0.0),
        "temperature": Field(float, gt=0.0, help="m: the teacher's soft choice softmax(-cost / temperature)"),
    }}
RUN = run_kind("train_search", SCHEMA)
EXPLORER_VALIDATION_OFFSET = 100_000  # the explorer's held-out layouts: seed + EXPLORER_SEEDS + this + i


def make_search_env(cfg: Config, detector: Any, seed: int, num_envs: int) -> SearchEnv:
    """A ``SearchEnv`` of ``cfg``, robots seeded ``seed + i`` (checked to be training seeds)."""
    check_training_seeds(seed, num_envs)
    e = cfg.env
    return SearchEnv(cfg.locomotion.checkpoint, detector, num_envs=num_envs, seed=seed, variant=e.variant,
                     hold_steps=e.hold_steps, time_limit=e.seconds, command_low=e.command_low,
                     command_high=e.command_high, weights=dict(e.reward_weights.items()),
                     collision_ends_episode=e.collision_ends_episode, threads=1, family=e.arena_family)


def fit_detector(cfg: Config, out: Path, resume: bool = False) -> Path:
    """Stage 1 (module docstring): the detector's checkpoint path (``detector.checkpoint``, the one this run
    trained when it ``resume``-s, or a new one)."""
    d = cfg.detector
    if d.checkpoint or resume:
        path = Path(d.checkpoint or out / "detector.pt")
        load_detector(path)  # fails early, naming the file
        return path
    tick = time.perf_counter()
    seed = cfg.seed + DETECTOR_SEEDS
    family = cfg.env.arena_family
    pixels, labels, lures = collect_frames(cfg.locomotion.checkpoint, d.robots, d.steps, seed, cfg.env.variant,
                                           d.episode_seconds, family)
    held_pixels, held_labels, held_lures = collect_frames(cfg.locomotion.checkpoint, d.robots, d.validation_steps,
                                                          seed + DETECTOR_VALIDATION_OFFSET, cfg.env.variant,
                                                          d.episode_seconds, family)
    collect_s = time.perf_counter() - tick
    tick = time.perf_counter()
    detector, history = train_detector(pixels, labels, d.epochs, d.batch_size, d.lr, cfg.seed, d.embedding)
    metrics = {"train": detector_metrics(detector, pixels, labels, distractors=lures),
               "validation": detector_metrics(detector, held_pixels, held_labels, distractors=held_lures),
               "epochs": history, "collect_s": collect_s, "fit_s": time.perf_counter() - tick}
    (out / "detector.json").write_text(json.dumps(metrics, indent=1))
    if cfg.logger.progress:
        print(json.dumps({"detector": metrics["validation"], "collect_s": collect_s}), flush=True)
    return save_detector(out / "detector.pt", detector, metrics["validation"])


def fit_explorer(cfg: Config, out: Path, detector_path: Path, start: float) -> dict[str, Any]:
    """The explorer stage (module docstring): ``explorer.pt`` and ``explorer.json``; returns the summary written to
    ``out/summary.json``."""
    x = cfg.explorer
    tick = time.perf_counter()
    train_set = explorer_samples(x.layouts, cfg.seed, cfg.env.arena_family, x.poses, cfg.env.variant)
    held = explorer_samples(x.validation_layouts, cfg.seed + EXPLORER_VALIDATION_OFFSET, cfg.env.arena_family,
                            x.poses, cfg.env.variant)
    samples_s = time.perf_counter() - tick
    tick = time.perf_counter()
    net, history = train_explorer(*train_set, x.hidden, x.epochs, x.batch_size, x.lr, x.temperature, cfg.seed)
    metrics = {"validation": explorer_metrics(net, *held), "validation_longest_range": explorer_metrics(None, *held),
               "train": explorer_metrics(net, *train_set), "loss": history, "samples_s": samples_s,
               "fit_s": time.perf_counter() - tick}
    (out / "explorer.json").write_text(json.dumps(metrics, indent=1))
    if cfg.logger.progress:
        print(json.dumps({"explorer": metrics["validation"], "longest_range": metrics["validation_longest_range"]}),
              flush=True)
    save_explorer(out / "explorer.pt", net, detector_path, cfg.env.hold_steps, cfg.env.command_low,
                  cfg.env.command_high, cfg.locomotion.checkpoint, metrics["validation"])
    summary = {"status": "done", "iteration": 0, "frames": 0, "updates": x.epochs, "learner": "explorer",
               "wall_time_s": time.perf_counter() - start, "explorer": metrics["validation"]}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def train(cfg: Config, out: Path) -> dict[str, Any]:
    """Both stages (the second: :func:`meped_rl.behaviours.training.train_behaviour`, or :func:`fit_explorer` with
    ``learner=explorer``); returns the summary written to ``out/summary.json``."""
    resume_from = start_run(cfg, out, RUN)
    start = time.perf_counter()
    detector_path = fit_detector(cfg, out, resume=resume_from is not None)
    detector_s = time.perf_counter() - start
    if cfg.learner == "explorer":
        return fit_explorer(cfg, out, detector_path, start)
    detector = load_detector(detector_path)
    env = make_search_env(cfg, detector, cfg.seed, cfg.env.num_envs)
    eval_env = make_search_env(cfg, detector, cfg.seed + SELECTION_SEEDS, cfg.logger.eval_episodes)
    actor = make_search_actor(cfg.actor.hidden, prior=cfg.actor.prior == "search")
    critic = make_critic(env, CriticConfig(kind="mlp", mlp_hidden=tuple(cfg.critic.mlp_hidden), twin=cfg.critic.twin),
                         state_keys=[*ACTOR_KEYS, *PRIVILEGED_KEYS])
    meta = {"detector": str(detector_path), "hold_steps": cfg.env.hold_steps, "command_low": cfg.env.command_low,
            "command_high": cfg.env.command_high, "locomotion": cfg.locomotion.checkpoint}

    def transitions(batch: Any) -> Any:
        return batch.reshape(-1).exclude("pixels", ("next", "pixels"))  # the actor reads the detector's output

    def batch_scalars(batch: Any) -> dict[str, float]:
        nxt = batch.reshape(-1)["next"]
        scalars = {"train/reward": float(nxt["reward"].mean()), "train/success": float(nxt["success"].sum()),
                   "train/collision_steps": float(nxt["collision"].sum())}
        return scalars | {f"train/{k}": float(nxt["reward_terms", k].mean()) for k in REWARD_TERMS}

    return train_behaviour(
        cfg, out, RUN, env=env, eval_env=eval_env, actor=actor, critic=critic, resume_from=resume_from,
        score=lambda row: (row["success_rate"], -row["collision_steps_per_episode"], row["return"]),
        save=lambda path, metrics: save_search(path, actor, metrics=metrics, **meta),
        best_name="search_best.pt", final_name="search_final.pt", batch_scalars=batch_scalars, exp_name="search",
        start=start, transitions=transitions, timings={"detector": detector_s})


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. collector.total_frames=4800")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_config(cfg)
        check_training_seeds(cfg.seed + EXPLORER_SEEDS, cfg.explorer.layouts)
        check_training_seeds(cfg.seed + EXPLORER_SEEDS + EXPLORER_VALIDATION_OFFSET, cfg.explorer.validation_layouts)
    except (ConfigError, ValueError) as err:
        print(f"train_search: {err}", file=sys.stderr)
        return 2
    return run_training("train_search", train, cfg, Path(args.out) / cfg.run / "behaviour" / "search")


if __name__ == "__main__":
    raise SystemExit(main())
