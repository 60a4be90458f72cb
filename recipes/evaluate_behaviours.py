"""Evaluate the behaviours (obstacles, search) on unseen seeded layouts: the scripted baselines, the learned
obstacle behaviour and the learned search.

    .venv/bin/python recipes/evaluate_behaviours.py                          # 50 layouts per behaviour
    .venv/bin/python recipes/evaluate_behaviours.py run=demo episodes=6 behaviours=[obstacles]
    .venv/bin/python recipes/evaluate_behaviours.py behaviours=[obstacles] \
        learned_obstacles=outputs/default/behaviour/obstacles/behaviour_best.pt
    .venv/bin/python recipes/evaluate_behaviours.py behaviours=[search] \
        learned_search=outputs/default/behaviour/search/search_best.pt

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
With ``learned_search`` (a ``recipes/train_search.py`` checkpoint) the learned search
(``meped_rl.behaviours.search.LearnedSearchBehaviour``: its detector CNN on the camera, its DDPG actor) runs
the search layouts as ``search_learned``, its prior alone (the same detector, the MLP's output zero) as
``search_prior``, both walked by the frozen DNN-CPG it was trained over (or ``locomotion``); with
``learned_obstacles`` as well, the combined controller with the learned search as its search layer runs
as ``search_combined_learned``.
``arena_family`` picks the search layouts' family (``meped_rl.envs.arena``: ``open``, the default, or
``occluded``: a wall hides the ball in most layouts, distractors of other colours and shapes stand around);
the obstacles layouts have only ``open``.
With ``learned_explorer`` (a ``recipes/train_search.py learner=explorer`` checkpoint) the search with learned
exploration (``meped_rl.behaviours.search.ExplorerSearch``: scan, the learned pick of where to walk, homing on
the detector) runs as ``search_explorer``, with ``explorer_longest`` the same cycle walking the longest range
(``search_explorer_longest``), and with ``search_prior`` the search prior alone on its detector.
Writes outputs/<run>/behaviours/: results.json (per entry the summary and every episode's metrics),
<entry>_paths.png (top-down paths with the obstacles) and, for the search entries, <entry>_camera.png (robot
0's camera every ``strip_every`` s) and, with ``video``, <entry>_camera.mp4 (robot 0's camera at every 5 Hz
decision, real time); prints one JSON line of the summaries.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

import meped_rl.behaviours  # noqa: F401 -- first: it selects headless EGL rendering before mujoco is imported
from meped_rl.behaviours.baselines import DECISION_DT, RandomWalkSearch
from meped_rl.behaviours.combined import SubsumptionSearch
from meped_rl.behaviours.evaluation import plot_paths, run_layouts, save_strip, summarize
from meped_rl.behaviours.evaluation_config import BASELINES, SCHEMA
from meped_rl.behaviours.policy import LearnedObstacleBehaviour, load_behaviour
from meped_rl.behaviours.search import (
    ExplorerSearch,
    LearnedSearchBehaviour,
    load_detector,
    load_explorer,
    load_search,
    make_search_actor,
)
from meped_rl.envs.seeds import EVALUATION_SEEDS
from meped_rl.training.config import Config, ConfigError, load_config
from meped_rl.training.console import quiet_libraries
from meped_rl.training.evaluation import write_video

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "evaluate_behaviours.yaml"


def _combined(num_envs: int, search_actor: Any, search_meta: dict, detector: Any, obstacle_actor: Any,
              obstacle_meta: dict, seed: int) -> SubsumptionSearch:
    """The combined controller with the learned search as its search layer."""
    search = LearnedSearchBehaviour(num_envs, search_actor, search_meta, detector)
    return SubsumptionSearch(num_envs, obstacle_actor, obstacle_meta, seed=seed, search=search)


def _strip_every(cfg: Config) -> float:
    """Seconds between the camera frames a search run keeps: every decision for the video, else the strip's."""
    return DECISION_DT if cfg.video else cfg.strip_every


def _evaluate_searches(entries: list[tuple[str, str, Any]], behaviour: str, seed: int, locomotion: str, cfg: Config,
                       out: Path, results: dict[str, Any]) -> None:
    """Each ``(name, title, make)`` of ``entries`` on the search layouts from ``seed``, recorded in ``results[name]``
    (``behaviour``: the checkpoint the summary names)."""
    for name, title, make in entries:
        start = time.perf_counter()
        run = run_layouts("search", make, cfg.episodes, seed, cfg.seconds, cfg.variant, cfg.threads,
                          strip_every=_strip_every(cfg), locomotion=locomotion, family=cfg.arena_family)
        summary = summarize(run["metrics"]) | {"behaviour": behaviour, "actor": name, "locomotion": locomotion,
                                               "seed": seed, "seconds": cfg.seconds, "arena_family": cfg.arena_family,
                                               "wall_time_s": time.perf_counter() - start}
        results[name] = _record(out, name, title, run, summary, cfg)


def _record(out: Path, name: str, title: str, run: dict[str, Any], summary: dict[str, Any], cfg: Config) -> dict:
    files = []
    if cfg.plot_episodes:
        files.append(str(plot_paths(run, out / f"{name}_paths.png", title, cfg.plot_episodes)))
    frames = run["strip"]
    if frames and cfg.strip_every > 0:
        every = max(1, round(cfg.strip_every / DECISION_DT)) if cfg.video else 1
        files.append(str(save_strip(frames[::every], out / f"{name}_camera.png")))
    if frames and cfg.video:  # robot 0's camera at 5 Hz, in real time, 4x enlarged
        big = [np.kron(frame, np.ones((4, 4, 1), dtype=np.uint8)) for frame in frames]
        files.append(str(write_video(big, out / f"{name}_camera.mp4", fps=round(1.0 / DECISION_DT))))
    return {"summary": summary, "episodes": run["metrics"], "files": files}


def evaluate(cfg: Config, out: Path) -> dict[str, Any]:
    """Run every behaviour of ``cfg``; write the results and plots under ``out``; the summaries."""
    out.mkdir(parents=True, exist_ok=True)
    seed = EVALUATION_SEEDS.start + cfg.seed_offset
    results: dict[str, Any] = {}

    def family(task: str) -> str:
        return cfg.arena_family if task == "search" else "open"

    for task in cfg.behaviours:
        baseline = BASELINES[task]
        make = partial(RandomWalkSearch, seed=seed) if task == "search" else baseline  # its walk seeded too
        if cfg.baselines:
            start = time.perf_counter()
            run = run_layouts(task, make, cfg.episodes, seed, cfg.seconds, cfg.variant, cfg.threads,
                              strip_every=_strip_every(cfg) if task == "search" else 0.0, family=family(task))
            summary = summarize(run["metrics"]) | {"baseline": baseline.__name__, "seed": seed,
                                                   "seconds": cfg.seconds, "arena_family": family(task),
                                                   "wall_time_s": time.perf_counter() - start}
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
        if task == "search" and cfg.learned_obstacles and cfg.random_walk_combined:
            actor, meta = load_behaviour(cfg.learned_obstacles)
            locomotion = cfg.locomotion or meta["locomotion"]
            start = time.perf_counter()
            run = run_layouts(task, partial(SubsumptionSearch, actor=actor, meta=meta, seed=seed), cfg.episodes,
                              seed, cfg.seconds, cfg.variant, cfg.threads, locomotion=locomotion,
                              family=cfg.arena_family)
            summary = summarize(run["metrics"]) | {"behaviour": "SubsumptionSearch", "obstacle_layer":
                                                   str(cfg.learned_obstacles), "locomotion": locomotion, "seed": seed,
                                                   "seconds": cfg.seconds, "wall_time_s": time.perf_counter() - start}
            results["search_combined"] = _record(out, "search_combined", "random-walk search subsumed by the "
                                                 "learned obstacle behaviour", run, summary, cfg)
        if task == "search" and cfg.learned_search:
            actor, meta = load_search(cfg.learned_search)
            detector = load_detector(meta["detector"])
            locomotion = cfg.locomotion or meta["locomotion"]
            entries = [("search_learned", "learned search (detector CNN + DDPG actor)",
                        partial(LearnedSearchBehaviour, actor=actor, meta=meta, detector=detector))]
            if cfg.search_prior:
                entries.append(("search_prior", "the search prior alone (detector CNN)",
                                partial(LearnedSearchBehaviour, actor=make_search_actor(), meta=meta,
                                        detector=detector)))
            _evaluate_searches(entries, str(cfg.learned_search), seed, locomotion, cfg, out, results)
            if cfg.learned_obstacles:
                obstacle_actor, obstacle_meta = load_behaviour(cfg.learned_obstacles)
                combined = partial(_combined, search_actor=actor, search_meta=meta, detector=detector,
                                   obstacle_actor=obstacle_actor, obstacle_meta=obstacle_meta, seed=seed)
                start = time.perf_counter()
                run = run_layouts(task, combined, cfg.episodes, seed, cfg.seconds, cfg.variant, cfg.threads,
                                  strip_every=_strip_every(cfg), locomotion=locomotion, family=cfg.arena_family)
                summary = summarize(run["metrics"]) | {"behaviour": "SubsumptionSearch", "search_layer":
                                                       str(cfg.learned_search), "obstacle_layer":
                                                       str(cfg.learned_obstacles), "locomotion": locomotion,
                                                       "seed": seed, "seconds": cfg.seconds,
                                                       "wall_time_s": time.perf_counter() - start}
                results["search_combined_learned"] = _record(out, "search_combined_learned", "learned search "
                                                             "subsumed by the learned obstacle behaviour", run,
                                                             summary, cfg)
        if task == "search" and cfg.learned_explorer:
            net, meta = load_explorer(cfg.learned_explorer)
            detector = load_detector(meta["detector"])
            locomotion = cfg.locomotion or meta["locomotion"]
            entries = [("search_explorer", "search with learned exploration (detector CNN + ExplorerNet)",
                        partial(ExplorerSearch, net=net, meta=meta, detector=detector))]
            if cfg.explorer_longest:
                entries.append(("search_explorer_longest", "the same cycle walking the longest range (nothing "
                                "learned)", partial(ExplorerSearch, net=None, meta=meta, detector=detector)))
            if cfg.search_prior and "search_prior" not in results:
                entries.append(("search_prior", "the search prior alone (detector CNN)",
                                partial(LearnedSearchBehaviour, actor=make_search_actor(), meta=meta,
                                        detector=detector)))
            _evaluate_searches(entries, str(cfg.learned_explorer), seed, locomotion, cfg, out, results)
    (out / "results.json").write_text(json.dumps(results, indent=1) + "\n")
    return {task: r["summary"] for task, r in results.items()}


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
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
