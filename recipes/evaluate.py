"""Deterministic evaluation of MePed policies on `walk` and `rough` (issue: DDPG fine-tuning, report ch. 5).

    .venv/bin/python recipes/evaluate.py run=demo                       # all policies of configs/evaluate.yaml
    .venv/bin/python recipes/evaluate.py policies=[scripted] tasks=[walk] speeds=[0.05,0.1]

For each policy (scripted drive-function gait, pre-trained DNN-CPG, DDPG-fine-tuned DNN-CPG), task and
commanded speed, runs `episodes` deterministic episodes and writes outputs/<run>/eval/: results.json,
table.md (also printed), plots/<policy>_<task>/ (joints, velocity, ZMP, reward terms) and video.mp4.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

from meped_rl.training.config import Config, ConfigError, Field, load_config
from meped_rl.training.evaluation import (
    ScriptedGait,
    evaluate_policy,
    make_eval_env,
    plot_rollout,
    schedule_gait_for_speed,
    write_video,
)
from meped_rl.training.report import markdown_table, text_table

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "evaluate.yaml"
POLICIES = ("scripted", "pretrained", "ddpg")

SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "seed": Field(int, low=0),
    "threads": Field(int, low=1, high=256),
    "variant": Field(str, choices=("simplified", "meped")),
    "policies": Field(list, item=str, choices=POLICIES, min_length=1),
    "pretrained_checkpoint": Field(str),
    "ddpg_checkpoint": Field(str),
    "tasks": Field(list, item=str, choices=("walk", "rough"), min_length=1),
    "speeds": Field(list, item=float, gt=0.0, high=1.0, min_length=1),
    "episodes": Field(int, low=1, high=1024),
    "seconds": Field(float, gt=0.0),
    "reward_weights": {"stability": Field(float), "energy": Field(float), "velocity": Field(float),
                       "task": Field(float)},
    "scripted": {
        "source": Field(str, choices=("schedule", "fixed")),
        "t_stance": Field(float, gt=0.0), "t_swing": Field(float, gt=0.0),
        "theta_hip": Field(float, low=0.0, high=0.7854), "theta_knee": Field(float, low=0.0, high=1.0472),
    },
    "plots": Field(bool),
    "video": {
        "enabled": Field(bool), "policy": Field(str, choices=POLICIES),
        "height": Field(int, low=16, high=2160), "width": Field(int, low=16, high=3840),
        "seconds": Field(float, gt=0.0),
    },
}


def make_policy(name: str, cfg: Config, speed: float) -> tuple[Any, Any]:
    """(policy module, primer or None) of ``name`` at commanded ``speed``."""
    from meped_rl.modules.actor import make_dnn_cpg_actor
    from meped_rl.training.pretrain import load_pretrained_core

    if name == "scripted":
        sc = cfg.scripted
        params = schedule_gait_for_speed(speed) if sc.source == "schedule" else (
            sc.t_stance, sc.t_swing, sc.theta_hip, sc.theta_knee)
        return ScriptedGait(*params, variant=cfg.variant), None
    path = cfg.pretrained_checkpoint if name == "pretrained" else cfg.ddpg_checkpoint
    core = load_pretrained_core(path)
    probe = make_eval_env("walk", speed, 1, 0.1, 0, cfg.variant)
    actor = make_dnn_cpg_actor(probe, core=core)
    probe.close()
    return actor, actor.make_tensordict_primer()


def run_evaluation(cfg: Config, out: Path) -> list[dict[str, Any]]:
    """Evaluate every policy x task x speed of ``cfg``; write results, table, plots and video under ``out``."""
    torch.set_num_threads(cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    weights = dict(cfg.reward_weights)
    results: list[dict[str, Any]] = []
    video_path = None
    for name in cfg.policies:
        for task in cfg.tasks:
            for k, speed in enumerate(cfg.speeds):
                policy, primer = make_policy(name, cfg, speed)
                film = cfg.video.enabled and name == cfg.video.policy and task == cfg.tasks[0] and k == 0
                start = time.perf_counter()
                summary, td, frames = evaluate_policy(
                    policy, task, speed, cfg.episodes, cfg.seconds, cfg.seed, cfg.variant, primer, weights,
                    render=(cfg.video.height, cfg.video.width) if film else None,
                    render_seconds=cfg.video.seconds)
                summary.update(policy=name, task=task, wall_time_s=time.perf_counter() - start)
                results.append(summary)
                if cfg.plots and k == 0:
                    summary["plots"] = [str(p) for p in plot_rollout(td, out / "plots" / f"{name}_{task}",
                                                                     f"{name} on {task} at {speed:.2f} m/s")]
                if film:
                    video_path = write_video(frames, out / "video.mp4")
                    summary["video"] = str(video_path)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "table.md").write_text(markdown_table(results))
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. episodes=4")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        if cfg.video.enabled and cfg.video.policy not in cfg.policies:
            raise ConfigError(f"config key 'video.policy': {cfg.video.policy!r} is not in policies {cfg.policies}")
    except ConfigError as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    try:
        results = run_evaluation(cfg, Path(args.out) / cfg.run / "eval")
    except (FileNotFoundError, ValueError) as err:
        print(f"evaluate: {err}", file=sys.stderr)
        return 2
    print(text_table(results))
    print(f"outputs in {Path(args.out) / cfg.run / 'eval'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
