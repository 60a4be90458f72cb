"""Evaluation of a behaviour on seeded arena layouts: one robot per layout, all in one
batched env, the behaviour writing the command of the scripted gait controller or of the frozen
locomotion DNN-CPG (``locomotion``: its checkpoint).

Per episode (layout): success (``success`` first set, ``meped_rl.envs.arena``), time to the goal /
object (s), collisions (``collision`` set after at least ``COLLISION_GAP`` steps, 0.5 s, without it:
a scrape whose contacts flicker with the gait counts once), a fall (the
env's termination), and for successes the path length (the base's xy path up to the success) over
the straight-line distance from the start to the goal / object. An episode ends at its first success,
fall or the time limit; the batch runs until every episode has ended.

**What a collision count is.** Contact *onsets*, not control steps in contact: a control step whose
``collision`` flag (any non-foot robot geom touching the arena) is set after at least ``COLLISION_GAP``
control steps (0.5 s) without it. Episodes run on after a contact. A robot pressed against an obstacle whose
leg touches it once a stride (0.6 s) therefore counts about once per stride: on 50 unseen layouts, 285 of
the Braitenberg baseline's 325 counted collisions over the calibrated DNN-CPG came within 3 s of the end of
a contact with the same obstacle (the robot could not get away: no reverse gait). So two more per-episode
figures: ``collision_free`` (no contact at all) and ``contact_s`` (seconds in contact), which do not depend
on the gap.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import torch

from meped_rl.behaviours.baselines import EVERY
from meped_rl.behaviours.camera import HeadCameras
from meped_rl.behaviours.locomotion import load_locomotion
from meped_rl.envs import make_env
from meped_rl.envs.arena import (
    DISTRACTORS,
    OBSTACLE_POOL,
    SUCCESS_RADIUS,
    Layout,
    check_family,
    footprint_nearest,
    obstacle_shapes,
    set_arena_family,
)
from meped_rl.envs.command import heading_yaw
from meped_rl.envs.tasks import CONTROL_TIMESTEP
from meped_rl.gaits.controller import GaitController

COLLISION_GAP = int(round(0.5 / CONTROL_TIMESTEP))  # control steps


class CollisionCounter:
    """Per robot: collisions (contact onsets after ``gap`` clear control steps, module docstring) and control
    steps in contact, of the control steps passed to :meth:`update` while ``live``."""

    def __init__(self, num_envs: int, gap: int = COLLISION_GAP) -> None:
        self.gap = int(gap)
        self.onsets = np.zeros(num_envs, dtype=int)
        self.steps = np.zeros(num_envs, dtype=int)
        self._clear = np.full(num_envs, self.gap)  # control steps since the last contact

    def restart(self, rows: np.ndarray) -> None:
        """New episodes for robots ``rows``: nothing counted, clear of contacts."""
        self.onsets[rows], self.steps[rows], self._clear[rows] = 0, 0, self.gap

    def update(self, hit: np.ndarray, live: np.ndarray) -> None:
        """One control step's ``collision`` flags ``hit [B]`` of the robots whose episode runs (``live [B]``)."""
        self.onsets += hit & (self._clear >= self.gap) & live
        self.steps += hit & live
        self._clear = np.where(hit, 0, self._clear + 1)


#: The classes of :func:`collision_classes`: the obstacle's bearing (deg) from the heading up to which it is
#: ``ahead``, then ``side`` (beyond: ``rear``); a command below ``TURN_SPEED`` m/s turning faster than
#: ``TURN_RATE`` rad/s is ``turning`` in place; ``seen`` if the range read below ``SEEN_RANGE`` m (the
#: baseline's avoidance distance) in the last ``SEEN_WINDOW`` s; ``repeat`` if the collision came within
#: ``REPEAT_WINDOW`` s of the end of a contact with the same obstacle (the end: 0.5 s clear).
AHEAD_DEG, SIDE_DEG = 30.0, 120.0
TURN_SPEED, TURN_RATE = 0.02, 0.1
SEEN_RANGE, SEEN_WINDOW, REPEAT_WINDOW = 0.45, 1.0, 3.0


class ContactLog:
    """A record per counted collision of every robot of a batched arena env (the contact diagnosis): the time,
    the command, the arena geom touched and the robot geoms touching it (MuJoCo's contact
    list), the bearing of the obstacle's nearest footprint point from the heading (deg), the least range of
    the last ``SEEN_WINDOW`` s, and whether it repeats a contact with the same obstacle."""

    def __init__(self, base_env: Any, layouts: list[Layout]) -> None:
        self.base = base_env
        self.models = [robot.physics.model.ptr for robot in base_env.robots]
        self.datas = [mujoco.MjData(model) for model in self.models]
        self.shapes = [obstacle_shapes(layout) for layout in layouts]
        n = len(layouts)
        self.window = int(round(SEEN_WINDOW / CONTROL_TIMESTEP))
        self.ranges = np.full((n, self.window), np.inf)
        self.last_end: dict[int, tuple[int, str]] = {}  # robot -> (control step, geom) of its last contact's end
        self.open: dict[int, dict[str, Any]] = {}  # robot -> the record of its ongoing contact
        self.clear = np.full(n, COLLISION_GAP)
        self.events: list[dict[str, Any]] = []

    def _touched(self, i: int) -> tuple[str, list[str]]:
        model, data = self.models[i], self.datas[i]
        self.base.batch.get_data(i, data)
        arena, parts = set(), set()
        for contact in data.contact[:data.ncon]:
            names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
                     for g in (contact.geom1, contact.geom2)]
            for ours, theirs in (names, names[::-1]):
                if theirs in self.shapes[i] and ours.endswith("_collision") and not ours.endswith("foot_collision"):
                    arena.add(theirs)
                    parts.add(ours)
        return (sorted(arena)[0] if arena else ""), sorted(parts)

    def update(self, step: int, onset: np.ndarray, hit: np.ndarray, range_: np.ndarray, command: np.ndarray,
               pos: np.ndarray, quat: np.ndarray) -> None:
        """One control step ``step``: the counted collisions ``onset [B]``, contacts ``hit [B]``, the range
        ``[B]`` (m), the commands ``[B, 2]`` and the base poses (``pos [B, 3]``, ``quat [B, 4]``) after it."""
        self.ranges[:, :-1], self.ranges[:, -1] = self.ranges[:, 1:], range_
        for i in np.flatnonzero(onset):
            geom, parts = self._touched(int(i))
            yaw = float(heading_yaw(np.asarray(quat[i], dtype=np.float64)))
            bearing = math.nan
            if geom:
                gap = footprint_nearest(self.shapes[i][geom], pos[i, :2]) - pos[i, :2]
                bearing = (math.degrees(math.atan2(gap[1], gap[0]) - yaw) + 180.0) % 360.0 - 180.0
            last = self.last_end.get(int(i))
            repeat = last is not None and last[1] == geom and (step - last[0]) * CONTROL_TIMESTEP <= REPEAT_WINDOW
            self.events.append(record := {
                "robot": int(i), "time_s": step * CONTROL_TIMESTEP, "command": [float(c) for c in command[i]],
                "obstacle": geom, "parts": parts, "bearing_deg": bearing,
                "min_range_m": float(self.ranges[i].min()), "repeat": bool(repeat), "duration_s": 0.0})
            self.open[int(i)] = record
        for i in list(self.open):
            if hit[i]:
                self.open[i]["duration_s"] = step * CONTROL_TIMESTEP - self.open[i]["time_s"] + CONTROL_TIMESTEP
            elif self.clear[i] + 1 >= COLLISION_GAP:
                self.last_end[i] = (step, self.open.pop(i)["obstacle"])
        self.clear = np.where(hit, 0, self.clear + 1)


def collision_classes(events: list[dict[str, Any]]) -> dict[str, int]:
    """Counts of ``events`` (:class:`ContactLog`) by ``first`` / ``repeat``, then ``ahead`` / ``side`` / ``rear``,
    ``walking`` / ``turning`` (in place) and ``seen`` / ``unseen`` (thresholds above), keys joined by ``:``,
    plus ``all`` and the totals per first key."""
    counts: collections.Counter[str] = collections.Counter()
    for e in events:
        b = abs(e["bearing_deg"])
        where = "ahead" if b <= AHEAD_DEG else "side" if b <= SIDE_DEG else "rear"
        v, w = e["command"]
        motion = "turning" if v < TURN_SPEED and abs(w) > TURN_RATE else "walking"
        seen = "seen" if e["min_range_m"] < SEEN_RANGE else "unseen"
        first = "repeat" if e["repeat"] else "first"
        counts[f"{first}:{where}:{motion}:{seen}"] += 1
        counts[first] += 1
        counts["all"] += 1
    return dict(sorted(counts.items()))


def run_layouts(task: str, make_behaviour: Callable[[int], Any], episodes: int, seed: int, seconds: float,
                variant: str = "simplified", threads: int = 1, strip_every: float = 0.0,
                locomotion: str | Path | None = None, record_contacts: bool = False,
                family: str = "open") -> dict[str, Any]:
    """Run ``episodes`` layouts of ``task`` in the arena ``family`` (``meped_rl.envs.arena.ARENA_FAMILIES``;
    robot ``i`` seeded ``seed + i``) under ``make_behaviour(num_envs)``, walked by the scripted gait controller
    (``locomotion=None``) or the frozen DNN-CPG of the checkpoint ``locomotion``.

    Returns per-episode ``metrics`` (lists), the ``layouts`` and ``paths`` (xy ``[T_i, 2]``) for plots and,
    when ``strip_every`` > 0, robot 0's camera frames every ``strip_every`` seconds (``strip``); with
    ``record_contacts`` also ``contacts``, a :class:`ContactLog` record per counted collision."""
    check_family(task, family)
    env = make_env(task, variant=variant, seed=seed, num_envs=episodes, time_limit=seconds, threads=threads)
    if task == "search":
        set_arena_family(env, family, seed)
    behaviour = make_behaviour(episodes)
    if locomotion is None:
        controller = GaitController(episodes, variant, CONTROL_TIMESTEP)
    else:
        controller = load_locomotion(env, locomotion)
        env.append_transform(controller.make_tensordict_primer())
    cameras = HeadCameras(env) if task == "search" else None
    td = env.reset()
    base = env.base_env
    layouts = [robot.task.layout for robot in base.robots]
    steps = int(round(seconds / CONTROL_TIMESTEP)) - 1  # the last step truncates every episode
    ended = np.zeros(episodes, dtype=bool)
    success, fall = np.zeros(episodes, dtype=bool), np.zeros(episodes, dtype=bool)
    time_to = np.full(episodes, math.nan)
    counter = CollisionCounter(episodes)
    log = ContactLog(base, layouts) if record_contacts else None
    paths = [[row] for row in td["base_pos"][:, :2].double().numpy()]
    strip: list[np.ndarray] = []
    strip_steps = int(round(strip_every / CONTROL_TIMESTEP)) if strip_every > 0 else 0
    for step in range(steps):
        if cameras is not None and behaviour.calls % EVERY == 0:
            td.set("pixels", cameras.render())
            if strip_steps and step % strip_steps == 0:
                strip.append(td["pixels"][0].numpy())
        with torch.no_grad():
            td = controller(behaviour(td))
        command = td["command"].double().numpy()
        td, td_root = env.step_and_maybe_reset(td)
        nxt = td["next"]
        live = ~ended
        xy = nxt["base_pos"][:, :2].double().numpy()
        for i in np.flatnonzero(live):
            paths[i].append(xy[i])
        onsets = counter.onsets.copy()
        hit = nxt["collision"][:, 0].numpy()
        counter.update(hit, live)
        if log is not None:
            log.update(step, counter.onsets > onsets, hit & live, nxt["range"][:, 0].double().numpy(), command,
                       nxt["base_pos"].double().numpy(), nxt["base_quat"].double().numpy())
        won = nxt["success"][:, 0].numpy() & live
        success |= won
        time_to[won] = (step + 1) * CONTROL_TIMESTEP
        fell = nxt["terminated"][:, 0].numpy() & live & ~won
        fall |= fell
        ended |= won | fell | nxt["done"][:, 0].numpy()
        td = td_root
        if ended.all():
            break
    if cameras is not None:
        cameras.close()
    env.close()
    targets = np.stack([layout.target for layout in layouts])
    paths_np = [np.asarray(p) for p in paths]
    length = np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in paths_np])
    straight = np.linalg.norm(targets - np.stack([p[0] for p in paths_np]), axis=1)
    metrics = {"success": success.tolist(), "time_to_target_s": [None if math.isnan(t) else float(t) for t in time_to],
               "collisions": counter.onsets.tolist(), "fall": fall.tolist(),
               "collision_free": (counter.steps == 0).tolist(),
               "contact_s": (counter.steps * CONTROL_TIMESTEP).tolist(),
               "path_ratio": [float(r) if s else None for r, s in zip(length / straight, success, strict=True)]}
    out = {"metrics": metrics, "layouts": layouts, "paths": paths_np, "strip": strip}
    if log is not None:
        out["contacts"] = log.events
    return out


def summarize(metrics: dict[str, list]) -> dict[str, float]:
    """Success rate, mean time to target over successes, collisions per episode, falls, mean path ratio, and
    (where ``metrics`` has them) the collision-free rate and the seconds in contact per episode."""
    n = len(metrics["success"])
    times = [t for t in metrics["time_to_target_s"] if t is not None]
    ratios = [r for r in metrics["path_ratio"] if r is not None]
    out = {"episodes": n, "success_rate": sum(metrics["success"]) / n,
           "mean_time_to_target_s": float(np.mean(times)) if times else None,
           "collisions_per_episode": sum(metrics["collisions"]) / n, "falls": int(sum(metrics["fall"])),
           "mean_path_ratio": float(np.mean(ratios)) if ratios else None}
    if "collision_free" in metrics:
        out["collision_free_rate"] = sum(metrics["collision_free"]) / n
        out["contact_s_per_episode"] = float(sum(metrics["contact_s"]) / n)
    return out


def _draw_layout(ax, layout: Layout) -> None:
    import matplotlib.patches as patches
    import matplotlib.transforms as mtransforms

    for k, (name, kind, size) in enumerate(OBSTACLE_POOL):
        if not layout.active[k]:
            continue
        x, y, yaw = layout.obstacles[k]
        colour = DISTRACTORS[name][:3] if layout.family == "occluded" and name in DISTRACTORS else "0.45"
        if kind == "box":
            patch = patches.Rectangle((-size[0], -size[1]), 2 * size[0], 2 * size[1], color=colour)
            patch.set_transform(mtransforms.Affine2D().rotate(yaw).translate(x, y) + ax.transData)
        else:
            patch = patches.Circle((x, y), size[0], color=colour)
        ax.add_patch(patch)


def plot_paths(result: dict[str, Any], path: str | Path, title: str, count: int = 6) -> Path:
    """Top-down plot of the first ``count`` episodes: obstacles, start, goal / object and the base's path."""
    import matplotlib.patches as patches

    from meped_rl.training.plotting import pyplot, save_figure

    plt = pyplot()
    count = min(count, len(result["paths"]))
    cols = min(count, 3)
    rows = math.ceil(count / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        if i >= count:
            ax.axis("off")
            continue
        layout, xy = result["layouts"][i], result["paths"][i]
        ok = result["metrics"]["success"][i]
        _draw_layout(ax, layout)
        ax.add_patch(patches.Circle(tuple(layout.target), SUCCESS_RADIUS, color="tab:red", alpha=0.5))
        ax.plot(xy[:, 0], xy[:, 1], color="tab:green" if ok else "tab:blue", lw=1.5)
        ax.plot(*xy[0], "ko", ms=4)
        reach = max(3.0, float(np.abs(np.concatenate([xy, layout.target[None]])).max()) + 0.3)
        ax.set_xlim(-reach, reach)
        ax.set_ylim(-reach, reach)
        ax.set_aspect("equal")
        ax.set_title(f"episode {i}: {'success' if ok else 'no success'}, "
                     f"{result['metrics']['collisions'][i]} collisions", fontsize=9)
    fig.suptitle(title)
    return save_figure(fig, path, dpi=90)


def save_strip(frames: list[np.ndarray], path: str | Path) -> Path:
    """The camera frames side by side as one PNG."""
    from meped_rl.training.plotting import pyplot

    plt = pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    plt.imsave(path, np.concatenate(frames, axis=1))
    return path

