"""The evaluation grid of commandable locomotion: policies x tasks x variants x domain randomisation x commands
``[v_forward, yaw_rate]``, deterministic episodes on evaluation seeds; ``recipes/evaluate.py`` runs it.

Policies (:data:`POLICIES`): ``scripted`` (the gait controller of :mod:`meped_rl.gaits.controller` on the measured
gait library, open loop only), ``pretrained``, ``calibrated`` and ``ddpg`` (DNN-CPG checkpoints named by the keys
of :data:`CHECKPOINT_KEYS`), each DNN-CPG open loop and/or behind the heading hold (``heading_hold.enabled``), and
through the stance gate with ``stance.enabled`` (it changes only commands that stand: none of the default cells).
Cells (:func:`grid_commands`): every speed of ``speeds`` x every yaw rate of ``yaw_rates``, plus with ``fastest``
one cell per yaw rate at the fastest supported speed. All episodes of all cells of one policy x task x variant x
randomisation group run as robots of batched envs of at most ``max_robots`` robots (:func:`evaluate_group`):
episode ``k`` of cell ``c`` is robot seed ``seed + c * episodes + k``, the same for every policy, and ``seed``
lies in :data:`meped_rl.envs.seeds.EVALUATION_SEEDS` (:data:`SCHEMA`).

The tracking figures of a row leave out the first ``settle`` seconds of each episode; each is also in the row over
the whole episode as ``<key>_episode`` (:data:`EPISODE_KEYS`). :func:`run_evaluation` writes ``results.json``
(one row per cell, NaN as null), ``table.md`` (:func:`grid_table`), the plots (:func:`grid_plots`,
:func:`plot_path`, each group's rollout and footfall plots) and the video under its output folder.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from meped_rl.assets import VARIANTS
from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.command import (
    FORWARD_LIMITS,
    SUPPORTED_ENVELOPE,
    YAW_RATE_LIMITS,
    CommandConfig,
    envelope_speed,
)
from meped_rl.envs.config import JOINT_FEEDBACK, RANDOMIZATION_KEYS, DomainRandomization
from meped_rl.envs.seeds import EVALUATION_SEEDS
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.gaits.library import load_gait_library
from meped_rl.modules.speed_loop import SpeedLoop, load_speed_estimator
from meped_rl.modules.stance import StanceGate
from meped_rl.training.config import (
    Config,
    ConfigError,
    Field,
    Section,
    build,
    dataclass_fields,
    dataclass_section,
    load_config,
)
from meped_rl.training.evaluation import (
    Filming,
    episode_metrics,
    plot_rollout,
    run_episodes,
    set_fixed_commands,
    summarize,
    write_video,
)
from meped_rl.training.gait_analysis import library_cot_curves, plot_cot_curves, plot_footfall

POLICIES = ("scripted", "pretrained", "calibrated", "ddpg")
#: The config key of each DNN-CPG policy's checkpoint.
CHECKPOINT_KEYS = {"pretrained": "pretrained_checkpoint", "calibrated": "calibrated_checkpoint",
                   "ddpg": "ddpg_checkpoint"}
#: ``randomization_ranges`` keys: the env's ``DomainRandomization`` fields of the same names
#: Overrides applied before the command line's (``preset=NAME``).
PRESETS: dict[str, list[str]] = {
    "full": [],
    "quick": ["variants=[simplified]", "speeds=[0.1]", "fastest=false", "yaw_rates=[0.0]", "randomization=[false]",
              "heading_hold.enabled=[false]", "episodes=2", "seconds=1.0", "settle=0.4",
              "path.durations=[0.4,0.4,0.4,0.4]", "path.ramp_duration=0.2", "video.seconds=0.4", "video.height=48",
              "video.width=64"],
    "demo": ["variants=[simplified]", "speeds=[0.05,0.1]", "fastest=true", "yaw_rates=[-0.4,0.0,0.4]",
             "randomization=[false]", "heading_hold.enabled=[false,true]", "episodes=5", "seconds=8.0"],
}
#: Figures also reported over the whole episode (``<key>_episode``), start from the zero pose included.
EPISODE_KEYS = ("forward_speed", "speed_error", "yaw_rate", "yaw_rate_error", "cot")
RESULT_KEYS = ("policy", "task", "variant", "randomization", "heading_hold", "command", "forward_speed", "yaw_rate",
               "speed_error", "yaw_rate_error", "falls", "episodes", "cot")

SCHEMA: dict[str, Any] = {
    "run": Field(str),
    "seed": Field(int, low=EVALUATION_SEEDS.start, high=EVALUATION_SEEDS.stop - 1_000_000,
                  help="first robot seed; evaluation seeds only"),
    "threads": Field(int, low=1, high=256),
    "variants": Field(list, item=str, choices=VARIANTS, min_length=1),
    "policies": Field(list, item=str, choices=POLICIES, min_length=1),
    "pretrained_checkpoint": Field(str),
    "calibrated_checkpoint": Field(str, help="recipes/calibrate.py's checkpoint of the pre-trained network"),
    "ddpg_checkpoint": Field(str),
    "tasks": Field(list, item=str, choices=LOCOMOTION_TASKS, min_length=1),
    "speeds": Field(list, item=float, low=0.0, high=FORWARD_LIMITS[1], min_length=0),
    "fastest": Field(bool, help="add a cell per yaw rate at the fastest supported speed (library, envelope)"),
    "yaw_rates": Field(list, item=float, low=YAW_RATE_LIMITS[0], high=YAW_RATE_LIMITS[1], min_length=1),
    "randomization": Field(list, item=bool, min_length=1),
    "joint_feedback": Field(str, choices=JOINT_FEEDBACK, help="what joint_pos observes: measured (MuJoCo) or targets "
                            "(the last target sent, what the robot has)"),
    "randomization_ranges": dataclass_section(DomainRandomization, RANDOMIZATION_KEYS),
    "heading_hold": {"enabled": Field(list, item=bool, min_length=1,
                                      help="each DNN-CPG policy open loop (false) and/or behind the heading hold"),
                     "k_p": Field(float, low=0.0, high=10.0), "k_i": Field(float, low=0.0, high=10.0)},
    "speed_loop": {"enabled": Field(list, item=bool, min_length=1, help="each DNN-CPG policy behind the heading "
                                    "hold without (false) and/or with the speed loop in front of it"),
                   "checkpoint": Field(str, nullable=True, help="recipes/train_speed_estimator.py's estimator.pt"),
                   "tau": Field(float, gt=0.0, high=100.0), "gain_range": Field(list, item=float, min_length=2),
                   "v_floor": Field(float, gt=0.0, high=1.0), "v_min": Field(float, low=0.0, high=1.0)},
    "stance": {"enabled": Field(bool, help="each DNN-CPG policy behind the stance gate (stands at a standing "
                                "command)"),
               "blend_time": Field(float, gt=0.0, high=10.0, help="s from the gait to the stand pose and back")},
    "episodes": Field(int, low=1, high=1024),
    "seconds": Field(float, gt=0.0),
    "settle": Field(float, low=0.0, help="seconds after the start left out of the tracking figures"),
    "max_robots": Field(int, low=1, high=4096, help="robots of one batched env"),
    "reward_weights": {"stability": Field(float), "energy": Field(float), "velocity": Field(float),
                       "task": Field(float)},
    "plots": Field(bool),
    # the scripted segments (duration, v_forward, yaw_rate) of a CommandConfig sequence, checked by it
    "path": Section({**{key: Field(list, item=float, min_length=1) for key in ("durations", "speeds", "yaw_rates")},
                     **dataclass_fields(CommandConfig, ["ramp_duration"])}, lambda path, _: path_command(path)),
    "video": {
        "enabled": Field(bool), "policy": Field(str, choices=POLICIES),
        "height": Field(int, low=16, high=2160), "width": Field(int, low=16, high=3840),
        "seconds": Field(float, gt=0.0),
    },
}


def load_evaluate_config(path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The evaluation config at ``path`` (:data:`SCHEMA`'s keys, ``recipes/configs/evaluate.yaml``) with a
    ``preset=NAME`` override's :data:`PRESETS` applied first, then the other overrides; ``ConfigError`` naming
    what is wrong."""
    presets = [o.split("=", 1)[1].strip() for o in overrides if o.split("=", 1)[0].strip() == "preset"]
    rest = [o for o in overrides if o.split("=", 1)[0].strip() != "preset"]
    expanded: list[str] = []
    for name in presets:
        if name not in PRESETS:
            raise ConfigError(f"unknown preset {name!r}; valid presets: {', '.join(PRESETS)}")
        expanded += PRESETS[name]
    cfg = load_config(path, SCHEMA, [*expanded, *rest])
    check_config(cfg)
    return cfg


def check_config(cfg: Config) -> None:
    """Cross-key checks: the video's policy is evaluated, there is at least one commanded speed, the settle
    leaves a tracking window."""
    if cfg.video.enabled and cfg.video.policy not in cfg.policies:
        raise ConfigError(f"config key 'video.policy': {cfg.video.policy!r} is not in policies {cfg.policies}")
    if cfg.settle >= cfg.seconds:
        raise ConfigError(f"config key 'settle': {cfg.settle} s leaves nothing of the {cfg.seconds} s episodes to "
                          "measure; it must be below 'seconds'")
    if not cfg.speeds and not cfg.fastest:
        raise ConfigError("config key 'speeds': empty and fastest is false: no commanded speed to evaluate")
    if any(cfg.speed_loop.enabled) and cfg.speed_loop.checkpoint is None:
        raise ConfigError("config key 'speed_loop.checkpoint': null, but speed_loop.enabled asks for the speed loop: "
                          "name recipes/train_speed_estimator.py's estimator.pt")
    if any(cfg.speed_loop.enabled) and True not in cfg.heading_hold.enabled:
        raise ConfigError("config key 'speed_loop.enabled': the speed loop sits in front of the heading hold, and "
                          "heading_hold.enabled has no true")
    speed_loop_settings(cfg)  # its gains checked at start-up, not when the first group is evaluated


def speed_loop_settings(cfg: Config) -> SpeedLoop:
    """The :class:`~meped_rl.modules.speed_loop.SpeedLoop` of ``cfg.speed_loop`` (capped at the command envelope);
    ``ConfigError`` naming ``speed_loop`` for settings it refuses."""
    sl = cfg.speed_loop
    try:
        return SpeedLoop(CONTROL_TIMESTEP, sl.tau, tuple(sl.gain_range), sl.v_floor, sl.v_min, SUPPORTED_ENVELOPE)
    except ValueError as err:
        raise ConfigError(f"config section 'speed_loop': {err}") from None


def path_command(path: Config) -> CommandConfig:
    """The ``path`` section's segments as the env's scripted command (the full command ranges); ``ConfigError``
    naming ``path`` for segments it refuses."""
    lengths = {key: len(path[key]) for key in ("durations", "speeds", "yaw_rates")}
    if len(set(lengths.values())) != 1:
        raise ConfigError(f"config keys 'path.durations', 'path.speeds', 'path.yaw_rates' must have one length "
                          f"(one segment each), got {lengths}")
    try:
        return CommandConfig(forward_range=FORWARD_LIMITS, yaw_rate_range=YAW_RATE_LIMITS,
                             sequence=tuple(zip(path.durations, path.speeds, path.yaw_rates, strict=True)),
                             ramp_duration=path.ramp_duration)
    except ValueError as err:
        raise ConfigError(f"config key 'path': {err}") from None


def fastest_speed(variant: str) -> float:
    """The fastest measured forward speed of a straight (steer 0), fall-free gait of ``variant``'s library."""
    rows, _ = load_gait_library(variant)
    return max(m.forward_speed for m in rows if m.gait.steer == 0.0 and m.falls == 0)


def grid_commands(cfg: Config, variant: str) -> list[tuple[float, float]]:
    """The commands ``(v_forward, yaw_rate)`` of ``variant``'s cells: speeds x yaw rates, plus with ``fastest``
    one cell per yaw rate at the fastest *supported* speed there, the smaller of the variant's fastest straight
    gait and the command envelope's cap at that yaw rate (:func:`meped_rl.envs.command.envelope_speed`: no gait
    turns at 0.4 rad/s faster than 0.20 m/s, so a [0.24, 0.4] cell would measure an impossible command)."""
    straight = fastest_speed(variant)
    cells = {(float(v), float(w)) for v in cfg.speeds for w in cfg.yaw_rates}
    if cfg.fastest:
        cells |= {(round(min(straight, float(envelope_speed(w))), 4), float(w)) for w in cfg.yaw_rates}
    return sorted(cells)


def randomization(cfg: Config, on: bool) -> DomainRandomization:
    """The env's randomisation: the configured ranges when ``on``, nothing randomised otherwise."""
    if not on:
        return DomainRandomization()
    return build(DomainRandomization, cfg.randomization_ranges, RANDOMIZATION_KEYS, "randomization_ranges.")


def make_grid_env(cfg: Config, task: str, variant: str, randomized: bool, commands: list[tuple[float, float]],
                  seed: int, seconds: float, primer: Any = None, sequence: list | None = None) -> Any:
    """One batched env with robot ``i`` seeded ``seed + i`` holding the fixed command ``commands[i]`` (or all
    the scripted ``sequence``), locomotion reward terms on, ``primer`` appended."""
    command: dict[str, Any] = {"forward_range": FORWARD_LIMITS, "yaw_rate_range": YAW_RATE_LIMITS}
    if sequence is None:
        command["fixed"] = commands[0]
    else:
        command.update(sequence=tuple(map(tuple, sequence)), ramp_duration=cfg.path.ramp_duration)
    env = make_env(task, variant, seed=seed, num_envs=len(commands), time_limit=seconds, reward="locomotion",
                   reward_weights=dict(cfg.reward_weights), command=command,
                   randomization=randomization(cfg, randomized), joint_feedback=cfg.joint_feedback)
    if sequence is None:
        set_fixed_commands(env, commands)  # each robot's own fixed command
    if primer is not None:
        env.append_transform(primer)
    return env


def make_policy(name: str, cfg: Config, variant: str, num_envs: int, hold: bool = False,
                speed: bool = False) -> tuple[Any, Any]:
    """(policy module, primer factory or None) of ``name`` for ``num_envs`` robots of ``variant``; with ``hold``
    the DNN-CPG behind the heading hold of ``cfg.heading_hold``'s gains; with ``speed`` also behind the speed loop
    of ``cfg.speed_loop`` in front of the hold (:func:`meped_rl.modules.actor.with_speed_loop`); with
    ``cfg.stance.enabled`` the DNN-CPG's targets go through the stance gate (:func:`meped_rl.modules.actor.with_stance`;
    the scripted controller stands on its own)."""
    if name == "scripted":
        if hold:
            raise ValueError("the scripted gait controller has no heading hold (it reads the env's command)")
        from meped_rl.gaits.controller import GaitController

        return GaitController(num_envs, variant, CONTROL_TIMESTEP), None
    from meped_rl.modules.actor import make_dnn_cpg_actor
    from meped_rl.training.pretrain import load_pretrained_core

    core = load_pretrained_core(cfg[CHECKPOINT_KEYS[name]])
    if hold:
        from meped_rl.modules.actor import with_heading_hold
        from meped_rl.modules.heading_hold import HeadingHold

        hold_loop = HeadingHold(CONTROL_TIMESTEP, cfg.heading_hold.k_p, cfg.heading_hold.k_i)
        if speed:
            from meped_rl.modules.actor import with_speed_loop

            estimator = load_speed_estimator(cfg.speed_loop.checkpoint)
            policy = with_speed_loop(core, estimator, speed_loop_settings(cfg), hold_loop)
        else:
            policy = with_heading_hold(core, hold_loop)
    else:
        probe = make_env("walk", variant, num_envs=1, time_limit=0.1, command={"fixed": (0.0, 0.0)})
        policy = make_dnn_cpg_actor(probe, core=core)
        probe.close()
    if cfg.stance.enabled:
        from meped_rl.modules.actor import with_stance

        policy = with_stance(policy, StanceGate(CONTROL_TIMESTEP, cfg.stance.blend_time, action_dim=core.action_dim))
    return policy, policy.make_tensordict_primer


def rollout(name: str, cfg: Config, task: str, variant: str, randomized: bool, commands: list[tuple[float, float]],
            seed: int, seconds: float, sequence: list | None = None, film: Filming | None = None,
            hold: bool = False, speed: bool = False) -> tuple[Any, list[np.ndarray]]:
    """Deterministic rollout ``[robots, steps]`` of policy ``name`` (behind the heading hold with ``hold``, and the
    speed loop with ``speed``) on one grid env (see :func:`make_grid_env`), filmed as ``film`` says."""
    policy, primer = make_policy(name, cfg, variant, len(commands), hold, speed)
    env = make_grid_env(cfg, task, variant, randomized, commands, seed, seconds, primer() if primer else None,
                        sequence)
    steps = int(round(seconds / CONTROL_TIMESTEP))
    td, frames = run_episodes(env, policy, steps, film)
    env.close()
    return td, frames


def evaluate_group(name: str, cfg: Config, task: str, variant: str, randomized: bool,
                   film: bool, hold: bool = False, speed: bool = False) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Every cell of one policy (open loop, behind the heading hold, or behind the speed loop and the hold) x task
    x variant x randomisation:
    (rows, extras) -- extras holds the first chunk's rollout (``td``), the robots' commands and the video
    frames."""
    cells = grid_commands(cfg, variant)
    robots = [c for c in cells for _ in range(cfg.episodes)]
    metrics: dict[str, list[torch.Tensor]] = {}
    whole: dict[str, list[torch.Tensor]] = {}
    extras: dict[str, Any] = {"frames": []}
    for start in range(0, len(robots), cfg.max_robots):
        chunk = robots[start:start + cfg.max_robots]
        video = Filming((cfg.video.height, cfg.video.width), seconds=cfg.video.seconds) if film and start == 0 else None
        td, frames = rollout(name, cfg, task, variant, randomized, chunk, cfg.seed + start, cfg.seconds, film=video,
                             hold=hold, speed=speed)
        if start == 0:
            extras.update(td=td, commands=chunk, frames=frames)
        for key, value in episode_metrics(td, variant, cfg.settle).items():
            metrics.setdefault(key, []).append(value)
        for key, value in episode_metrics(td, variant).items():
            whole.setdefault(key, []).append(value)
    per_robot = {key: torch.cat(values) for key, values in metrics.items()}
    per_robot_whole = {key: torch.cat(values) for key, values in whole.items()}
    rows = []
    for c, command in enumerate(cells):
        cell = slice(c * cfg.episodes, (c + 1) * cfg.episodes)
        summary = summarize({key: value[cell] for key, value in per_robot.items()})
        episode = summarize({key: value[cell] for key, value in per_robot_whole.items()})
        summary.update({f"{key}_episode": episode[key] for key in EPISODE_KEYS})
        summary.update(policy=name, task=task, variant=variant, randomization=bool(randomized),
                       heading_hold=bool(hold), speed_loop=bool(speed),
                       command=[command[0], command[1]])
        rows.append(summary)
    return rows, extras


def run_evaluation(cfg: Config, out: Path) -> list[dict[str, Any]]:
    """Evaluate the grid of ``cfg``; write results, table, plots and video under ``out``; return the rows."""
    torch.set_num_threads(cfg.threads)
    out.mkdir(parents=True, exist_ok=True)
    results: list[dict[str, Any]] = []
    video_done = False
    groups = [(name, hold, speed, variant, task, randomized) for name in cfg.policies
              for hold in holds(cfg, name) for speed in speed_loops(cfg, name, hold) for variant in cfg.variants
              for task in cfg.tasks for randomized in cfg.randomization]
    for name, hold, speed, variant, task, randomized in groups:
        film = cfg.video.enabled and name == cfg.video.policy and not video_done
        tick = time.perf_counter()
        rows, extras = evaluate_group(name, cfg, task, variant, randomized, film, hold, speed)
        wall = time.perf_counter() - tick
        for row in rows:
            row["wall_time_s"] = wall / len(rows)
        if cfg.plots:
            tag = f"{name}{'_hold' if hold else ''}_{variant}_{task}_{'dr' if randomized else 'nodr'}"
            v, w = extras["commands"][0]
            label = f"{name}{' + heading hold' if hold else ''}"
            rows[0]["plots"] = [str(p) for p in plot_rollout(
                extras["td"], out / "plots" / tag, f"{label} ({variant}) on {task} at [{v:.3g}, {w:.3g}]")]
            rows[0]["plots"].append(str(_footfall(extras, out / "plots" / tag / "footfall.png",
                                                  f"{label} ({variant}, {task})")))
        if film and extras["frames"]:
            rows[0]["video"] = str(write_video(extras["frames"], out / "video.mp4"))
            video_done = True
        results += rows
    if cfg.plots:
        figures = grid_plots(cfg, results, out / "plots")
        for name, paths in figures.items():
            first = next(r for r in results if r["policy"] == name)
            first.setdefault("plots", []).extend(str(p) for p in paths)
    (out / "results.json").write_text(json.dumps(_json_rows(results), indent=2))
    (out / "table.md").write_text(grid_table(results))
    return results


def holds(cfg: Config, name: str) -> list[bool]:
    """The heading-hold settings policy ``name`` is evaluated with: ``heading_hold.enabled``, open loop only for
    the scripted controller."""
    return [False] if name == "scripted" else list(dict.fromkeys(cfg.heading_hold.enabled))


def speed_loops(cfg: Config, name: str, hold: bool) -> list[bool]:
    """The speed-loop settings policy ``name`` is evaluated with behind the heading hold setting ``hold``:
    ``speed_loop.enabled`` behind the hold, none open loop or for the scripted controller."""
    return list(dict.fromkeys(cfg.speed_loop.enabled)) if hold and name != "scripted" else [False]


def _footfall(extras: dict[str, Any], path: Path, title: str) -> Path:
    """Footfall diagram of the group's robot whose command is nearest 0.1 m/s straight ahead."""
    commands = np.asarray(extras["commands"])
    k = int(np.argmin(np.abs(commands[:, 0] - 0.1) + np.abs(commands[:, 1])))
    td = extras["td"]
    done = td["next", "done"][k].reshape(-1).numpy()
    n = int(np.argmax(done)) + 1 if done.any() else len(done)
    v, w = commands[k]
    return plot_footfall(td["next", "foot_contact"][k, :n].numpy(), CONTROL_TIMESTEP, path,
                         f"{title} at [{v:.3g} m/s, {w:.3g} rad/s]", td["next", "command"][k, :n].numpy())


def grid_plots(cfg: Config, results: list[dict[str, Any]], out: Path) -> dict[str, list[Path]]:
    """Per policy: commanded vs achieved speed and yaw rate, and the top-down path of the ``path`` segments;
    one COT-vs-speed figure (library gaits and every policy) -- keyed by policy (the COT one by the first)."""
    from meped_rl.training.plotting import pyplot, save_figure

    plt = pyplot()
    out.mkdir(parents=True, exist_ok=True)
    figures: dict[str, list[Path]] = {name: [] for name in cfg.policies}
    for name in cfg.policies:
        rows = [r for r in results if r["policy"] == name]
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        keys = ("variant", "task", "randomization", "heading_hold", "speed_loop")
        groups = sorted({tuple(r[k] for k in keys) for r in rows})
        for k, group in enumerate(groups):
            sel = [r for r in rows if tuple(r[k] for k in keys) == group]
            variant, task, dr, hold, speed = group
            label = f"{variant} {task}{' DR' if dr else ''}{' hold' if hold else ''}{' speed loop' if speed else ''}"
            axes[0].plot([r["command"][0] for r in sel], [r["forward_speed"] for r in sel], f"C{k}o", alpha=0.7,
                         label=label)
            axes[1].plot([r["command"][1] for r in sel], [r["yaw_rate"] for r in sel], f"C{k}o", alpha=0.7,
                         label=label)
        for ax, what, unit in ((axes[0], "forward speed", "m/s"), (axes[1], "yaw rate", "rad/s")):
            lo, hi = ax.get_xlim()
            ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="achieved = commanded")
            ax.set_xlabel(f"commanded {what} ({unit})")
            ax.set_ylabel(f"achieved {what} ({unit})")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.suptitle(f"{name}: commanded vs achieved (mean over episodes, every cell)")
        figures[name].append(save_figure(fig, out / f"{name}_command_tracking.png"))
        figures[name].append(plot_path(cfg, name, out / f"{name}_path.png"))
    variant = cfg.variants[0]
    def label(r: dict[str, Any]) -> str:
        return (f"{r['policy']}{' + hold' if r['heading_hold'] else ''}{' + speed loop' if r['speed_loop'] else ''} "
                f"({r['task']}{', DR' if r['randomization'] else ''})")

    straight: dict[str, list[tuple[float, float]]] = {label(r): [] for r in results if r["variant"] == variant}
    for r in results:
        if r["variant"] == variant and r["command"][1] == 0.0 and r["command"][0] > 0.0:
            straight[label(r)].append((r["forward_speed"], r["cot"]))
    cot = plot_cot_curves(library_cot_curves(variant), {k: v for k, v in straight.items() if v},
                          out / "cot_vs_speed.png", f"COT against speed ({variant})")
    figures[cfg.policies[0]].append(cot)
    return figures


def plot_path(cfg: Config, name: str, path: Path) -> Path:
    """Top-down path of one episode of the ``path`` segments (first variant, flat, randomisation off, behind
    the heading hold where ``heading_hold.enabled`` has it)."""
    from meped_rl.training.plotting import pyplot, save_figure

    plt = pyplot()
    sequence = [list(row) for row in zip(cfg.path.durations, cfg.path.speeds, cfg.path.yaw_rates, strict=True)]
    seconds = sum(row[0] for row in sequence) + cfg.path.ramp_duration
    hold = holds(cfg, name)[-1]
    td, _ = rollout(name, cfg, "walk", cfg.variants[0], False, [(0.0, 0.0)], cfg.seed, seconds, sequence=sequence,
                    hold=hold)
    pos = torch.cat([td["base_pos"][0, :1], td["next", "base_pos"][0]])[:, :2].numpy()
    cmd = td["next", "command"][0].numpy()
    fig, ax = plt.subplots(figsize=(6, 6))
    kinds = np.where(cmd[:, 0] < 1e-3, np.where(np.abs(cmd[:, 1]) < 1e-3, 0, 3), np.sign(cmd[:, 1]).astype(int) % 3)
    labels = {0: "stop", 1: "left turn (yaw > 0)", 2: "right turn (yaw < 0)", 3: "turn in place"}
    straight = (cmd[:, 0] >= 1e-3) & (np.abs(cmd[:, 1]) < 1e-3)
    ax.plot(pos[:, 0], pos[:, 1], "k-", lw=0.8)
    ax.plot(*pos[1:][straight].T, "C0.", ms=3, label="straight")
    for kind, colour in ((1, "C1"), (2, "C2"), (0, "C3"), (3, "C4")):
        sel = ~straight & (kinds == kind)
        if sel.any():
            ax.plot(*pos[1:][sel].T, f"{colour}.", ms=3, label=labels[kind])
    ax.plot(*pos[0], "ks", label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{name}{' + heading hold' if hold else ''}: path of the command sequence {sequence}", fontsize=8)
    return save_figure(fig, path)


def _json_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows with NaN (the relative error of a zero command) as null, so results.json is strict JSON."""
    def clean(v: Any) -> Any:
        return None if isinstance(v, float) and not math.isfinite(v) else v

    return [{k: clean(v) for k, v in r.items()} for r in results]


def grid_table(results: list[dict[str, Any]]) -> str:
    """The grid as a markdown table: one row per cell."""
    def pct(v: float) -> str:
        return "–" if not math.isfinite(v) else f"{100 * v:+.0f} %"

    lines = ["| policy | heading hold | speed loop | task | variant | DR | v cmd (m/s) | yaw cmd (rad/s) | v (m/s) "
             "| v error | yaw rate (rad/s) | yaw error | drift (°/m) | falls | COT |", "|" + "---|" * 15]
    for r in results:
        lines.append(f"| {r['policy']} | {'on' if r['heading_hold'] else 'off'} "
                     f"| {'on' if r.get('speed_loop') else 'off'} | {r['task']} | {r['variant']} "
                     f"| {'on' if r['randomization'] else 'off'} "
                     f"| {r['command'][0]:.3f} | {r['command'][1]:+.2f} | {r['forward_speed']:.3f} "
                     f"| {pct(r['speed_error'])} | {r['yaw_rate']:+.3f} | {pct(r['yaw_rate_error'])} "
                     f"| {r['heading_drift']:.1f} | {r['falls']}/{r['episodes']} | {r['cot']:.1f} |")
    return "\n".join(lines) + "\n"
