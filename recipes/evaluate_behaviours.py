"""Evaluate the behaviours of issue 11 on unseen seeded layouts: the scripted baselines and the learned
obstacle behaviour.

    .venv/bin/python recipes/evaluate_behaviours.py                          # 50 layouts per behaviour
    .venv/bin/python recipes/evaluate_behaviours.py run=demo episodes=6 behaviours=[obstacles]
    .venv/bin/python recipes/evaluate_behaviours.py behaviours=[obstacles] \
        learned_obstacles=outputs/default/behaviour/obstacles/behaviour_best.pt

Each baseline (``obstacles``: ``BraitenbergAvoidance``; ``search``: ``RandomWalkSearch``, both of
``meped_rl.behaviours.baselines``) writes the command of the scripted gait controller
(``meped_rl.gaits.controller``) at 5 Hz, on ``episodes`` layouts from ``EVALUATION_SEEDS`` (which
training never uses). With ``learned_obstacles`` (a ``recipes/train_behaviour.py`` checkpoint) the
learned behaviour (``meped_rl.behaviours.policy.LearnedObstacleBehaviour``) runs the same obstacles
layouts as ``obstacles_learned``, walked by the frozen DNN-CPG it was trained over (or ``locomotion``),
and so does the Braitenberg baseline over that DNN-CPG (``obstacles_baseline_dnn_cpg``: its 0.2 m/s cruise
command is beyond the DNN-CPG's 0.1 m/s box, which the learned behaviour's actions cannot leave); on the
search layouts the combined controller (``meped_rl.behaviours.combined.SubsumptionSearch``: the random-walk
search suppressed by the learned obstacle behaviour near obstacles) runs as ``search_combined``.
Writes outputs/<run>/behaviours/: results.json (per entry the summary and every episode's metrics),
<entry>_paths.png (top-down paths with the obstacles) and, for search, search_camera.png (robot 0's
camera every ``strip_every`` s); prints one JSON line of the summaries.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import meped_rl.behaviours  # noqa: F401 -- first: it selects headless EGL rendering before mujoco is imported
from meped_rl.assets import VARIANTS
from meped_rl.behaviours.baselines import BraitenbergAvoidance, RandomWalkSearch
from meped_rl.behaviours.combined import SubsumptionSearch
from meped_rl.behaviours.evaluation import plot_paths, run_layouts, save_strip, summarize
from meped_rl.behaviours.policy import LearnedObstacleBehaviour, load_behaviour
from meped_rl.envs.arena import EVALUATION_SEEDS
from meped_rl.training.config import Config, ConfigError, Field, load_config

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "evaluate_behaviours.yaml"
BASELINES = {"obstacles": BraitenbergAvoidance, "search": RandomWalkSearch}

SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "seed_offset": Field(int, low=0, high=1_000_000),
    "threads": Field(int, low=1, high=256),
    "variant": Field(str, choices=VARIANTS),
    "behaviours": Field(list, item=str, choices=tuple(BASELINES), min_length=1),
    "episodes": Field(int, low=1, high=1024),
    "seconds": Field(float, gt=0.0),
    "plot_episodes": Field(int, low=0, high=64),
    "strip_every": Field(float, low=0.0),
    "baselines": Field(bool, help="run the scripted baselines on the gait controller (false: only the learned)"),
    "learned_obstacles": Field(str, nullable=True, help="behaviour checkpoint of recipes/train_behaviour.py"),
    "locomotion": Field(str, nullable=True, help="DNN-CPG checkpoint under the learned behaviour (null: its own)"),
}


def _record(out: Path, name: str, title: str, run: dict[str, Any], summary: dict[str, Any], cfg: Config) -> dict:
    files = []
    if cfg.plot_episodes:
        files.append(str(plot_paths(run, out / f"{name}_paths.png", title, cfg.plot_episodes)))
    if run["strip"]:
        files.append(str(save_strip(run["strip"], out / f"{name}_camera.png")))
    return {"summary": summary, "episodes": run["metrics"], "files": files}


def evaluate(cfg: Config, out: Path) -> dict[str, Any]:
    """Run every behaviour of ``cfg``; write the results and plots under ``out``; the summaries."""
    out.mkdir(parents=True, exist_ok=True)
    seed = EVALUATION_SEEDS.start + cfg.seed_offset
    results: dict[str, Any] = {}
    for task in cfg.behaviours:
        baseline = BASELINES[task]
        make = partial(RandomWalkSearch, seed=seed) if task == "search" else baseline  # its walk seeded too
        if cfg.baselines:
            start = time.perf_counter()
            run = run_layouts(task, make, cfg.episodes, seed, cfg.seconds, cfg.variant, cfg.threads,
                              strip_every=cfg.strip_every if task == "search" else 0.0)
            summary = summarize(run["metrics"]) | {"baseline": baseline.__name__, "seed": seed,
                                                   "seconds": cfg.seconds, "wall_time_s": time.perf_counter() - start}
            results[task] = _record(out, task, f"{baseline.__name__} on {task}", run, summary, cfg)
        if task == "obstacles" and cfg.learned_obstacles:
            actor, meta = load_behaviour(cfg.learned_obstacles)
            locomotion = cfg.locomotion or meta["locomotion"]
            start = time.perf_counter()
            run = run_layouts(task, partial(LearnedObstacleBehaviour, actor=actor, meta=meta), cfg.episodes, seed,
                              cfg.seconds, cfg.variant, cfg.threads, locomotion=locomotion)
            summary = summarize(run["metrics"]) | {"behaviour": str(cfg.learned_obstacles), "locomotion": locomotion,
                                                   "seed": seed, "seconds": cfg.seconds,
                                                   "wall_time_s": time.perf_counter() - start}
            results["obstacles_learned"] = _record(out, "obstacles_learned", "learned behaviour on obstacles",
                                                   run, summary, cfg)
            start = time.perf_counter()  # the baseline over the same DNN-CPG: the locomotion's share of the gap
            run = run_layouts(task, baseline, cfg.episodes, seed, cfg.seconds, cfg.variant, cfg.threads,
                              locomotion=locomotion)
            summary = summarize(run["metrics"]) | {"baseline": baseline.__name__, "locomotion": locomotion,
                                                   "seed": seed, "seconds": cfg.seconds,
                                                   "wall_time_s": time.perf_counter() - start}
            results["obstacles_baseline_dnn_cpg"] = _record(out, "obstacles_baseline_dnn_cpg",
                                                            f"{baseline.__name__} over the DNN-CPG", run, summary, cfg)
        if task == "search" and cfg.learned_obstacles:
            actor, meta = load_behaviour(cfg.learned_obstacles)
            locomotion = cfg.locomotion or meta["locomotion"]
            start = time.perf_counter()
            run = run_layouts(task, partial(SubsumptionSearch, actor=actor, meta=meta, seed=seed), cfg.episodes,
                              seed, cfg.seconds, cfg.variant, cfg.threads, locomotion=locomotion)
            summary = summarize(run["metrics"]) | {"behaviour": "SubsumptionSearch", "obstacle_layer":
                                                   str(cfg.learned_obstacles), "locomotion": locomotion, "seed": seed,
                                                   "seconds": cfg.seconds, "wall_time_s": time.perf_counter() - start}
            results["search_combined"] = _record(out, "search_combined", "random-walk search subsumed by the "
                                                 "learned obstacle behaviour", run, summary, cfg)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    return {task: r["summary"] for task, r in results.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), help="YAML config file")
    parser.add_argument("--out", default="outputs", help="root of the outputs folder")
    parser.add_argument("overrides", nargs="*", help="key=value overrides, e.g. episodes=6")
    args = parser.parse_intermixed_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
    except ConfigError as err:
        print(f"evaluate_behaviours: {err}", file=sys.stderr)
        return 2
    try:
        summaries = evaluate(cfg, Path(args.out) / cfg.run / "behaviours")
    except (FileNotFoundError, ValueError) as err:  # an unreadable behaviour or locomotion checkpoint
        print(f"evaluate_behaviours: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    print(json.dumps(summaries))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
