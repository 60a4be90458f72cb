"""Deterministic evaluation of MePed policies: episodes, metrics, plots and a rollout video.

Policies: the DNN-CPG actor (pre-trained or fine-tuned) and the scripted gait controller on the measured
gait library (:class:`meped_rl.gaits.controller.GaitController`), all as TensorDict modules run under
deterministic exploration.

Per episode (up to and including its first ``done`` step), from MuJoCo's own quantities, for the
command ``[v_forward, yaw_rate]`` of ``meped_rl.envs.command`` (fixed or a scripted sequence). The rates
(``forward_speed``, ``yaw_rate``, the mean command, ``cot``) are measured over the steps after the first
``settle`` seconds (:func:`episode_metrics`; 0 by default: the whole episode), the window the gait library's
labels (1.5 s warm-up) and the calibration (2 s) measure after the start from the zero pose; the others over
the whole episode. **[choose]** ``heading_drift`` too: it is how far the heading ends from where it started,
and behind a heading hold (``meped_rl.modules.heading_hold``) a window after the start would measure the
loop's correction of the start's deviation instead (e.g. 7.6 deg/m at 0.03 m/s, against 2.8 over the episode):


- ``forward_speed``: the base's displacement along its heading, step by step (each step's displacement
  projected on the heading halfway through it), over the elapsed time (m/s); ``yaw_rate``: the change
  of the unwrapped heading angle over the elapsed time (rad/s); ``speed_command`` / ``yaw_rate_command``:
  the episode's mean command; ``heading_drift``: |heading change| per metre walked (deg/m, the figure
  of merit of a zero yaw-rate command); ``lateral_drift``: the displacement across the initial
  heading (m, signed, left positive);
- ``fell``: the episode terminated (a fall or a physics divergence) before the time limit;
- ``cot``: cost of transport over the episode, E / (m g d) (eq. 4.37 integrated: E = Σ P dt with P
  the servo power of eq. 4.34–4.35, d the forward distance clipped from below at 2 cm/s x time as
  the reward does);
- ``stability``: mean of the stability reward term ``("reward_terms", "stability")`` (eq. 4.29);
- ``zmp_inside``: fraction of the steps with three or more feet down whose ZMP lies inside the
  support polygon (the convex hull of the feet down).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.assets import total_mass
from meped_rl.envs import CONTROL_TIMESTEP, get_physics, make_env
from meped_rl.kinematics import model_gravity
from meped_rl.kinematics import yaw as base_yaw
from meped_rl.rewards.energy import servo_power
from meped_rl.rewards.transforms import RewardOptions
from meped_rl.training.plotting import pyplot, save_figure

#: m/s: the episode's COT divides by at least this mean speed, the floor of the reward's gait-averaged COT
V_MIN = RewardOptions().gait_cot_v_min


# ------------------------------------------------------------------------------------------------
# Episodes
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EvalEpisodes:
    """Deterministic evaluation episodes: ``episodes`` robots of one batched env on ``task`` (``variant``) for
    ``seconds``, robot i seeded ``seed + i``, under the fixed command ``[speed, yaw_rate]`` or the scripted
    ``sequence`` of ``(duration, v_forward, yaw_rate)`` segments (``speed`` and ``yaw_rate`` then unused),
    scored by the locomotion reward with ``reward_weights`` and ``reward_options`` (None: their defaults; a
    training run's model selection passes its own, so that selection and training score the same reward)."""

    task: str
    speed: float
    episodes: int
    seconds: float
    seed: int = 12345
    variant: str = "simplified"
    yaw_rate: float = 0.0
    sequence: Sequence[tuple[float, float, float]] | None = None
    reward_weights: Mapping[str, float] | None = None
    reward_options: Mapping[str, Any] | None = None

    @property
    def steps(self) -> int:
        """Control steps of an episode."""
        return int(round(self.seconds / CONTROL_TIMESTEP))


@dataclass(frozen=True)
class Filming:
    """Film robot 0 with the ``track`` camera: ``size`` = (height, width) pixels, every ``every`` control
    steps, over the first ``seconds`` (None: the whole rollout)."""

    size: tuple[int, int]
    every: int = 2
    seconds: float | None = None


def make_eval_env(spec: EvalEpisodes, primer: Any = None) -> EnvBase:
    """The batched env of ``spec`` with the locomotion reward terms on and ``primer`` (an actor's) appended."""
    command = ({"fixed": (spec.speed, spec.yaw_rate)} if spec.sequence is None
               else {"sequence": tuple(map(tuple, spec.sequence))})
    weights = None if spec.reward_weights is None else dict(spec.reward_weights)
    env = make_env(spec.task, spec.variant, seed=spec.seed, num_envs=spec.episodes, time_limit=spec.seconds,
                   reward="locomotion", reward_weights=weights, reward_options=spec.reward_options, command=command)
    if primer is not None:
        env.append_transform(primer)
    return env


def run_episodes(env: EnvBase, policy: Callable[[TensorDictBase], TensorDictBase], steps: int,
                 film: Filming | None = None) -> tuple[TensorDictBase, list[np.ndarray]]:
    """Roll ``policy`` deterministically for ``steps`` steps (``[envs, steps]``), filming as ``film`` says
    (no frames: None)."""
    frames: list[np.ndarray] = []
    count = [0]
    last = None if film is None or film.seconds is None else int(round(film.seconds / CONTROL_TIMESTEP))

    def shoot(*_: Any) -> None:
        k = count[0]
        count[0] += 1
        if k % film.every == 0 and (last is None or k < last):
            frames.append(get_physics(env, 0).render(height=film.size[0], width=film.size[1], camera_id="track"))

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, policy, callback=shoot if film is not None else None, break_when_any_done=False,
                         break_when_all_done=True)
    return td, frames


def _first_episode_mask(td: TensorDictBase) -> torch.Tensor:
    """``[E, T]`` True up to and including each env's first done step."""
    done = td["next", "done"].reshape(td.shape).to(torch.int64)
    before = torch.cumsum(done, dim=-1) - done
    return before == 0


def zmp_inside_support(zmp_xy: torch.Tensor, foot_xy: torch.Tensor,
                       contact: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Whether ``zmp_xy [..., 2]`` is inside the convex hull of the feet down (``foot_xy [..., 4, 2]``,
    ``contact [..., 4]`` bool), and whether that hull is a polygon (>= 3 feet down).

    The hull of up to four points is the union of the triangles of any three of them, so the test is a
    sign test against each of the four triangles whose three feet are down.
    """
    tris = torch.tensor([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    p = foot_xy[..., tris, :]  # [..., 4, 3, 2]
    down = contact[..., tris].all(-1)  # [..., 4]
    q = zmp_xy[..., None, None, :]
    a, b = p, torch.roll(p, -1, dims=-2)
    cross = (b[..., 0] - a[..., 0]) * (q[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (q[..., 0] - a[..., 0])
    inside = (cross >= 0).all(-1) | (cross <= 0).all(-1)
    return (inside & down).any(-1), contact.sum(-1) >= 3


def heading_steps(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Each step's motion of a rollout ``[E, T]`` from MuJoCo's base pose: (displacement along the heading
    halfway through the step (m), heading change wrapped to (−π, π] (rad), horizontal displacement ``[E, T, 2]``
    (m), yaw before the step (rad)), float64."""
    before, after = base_yaw(td["base_quat"].double()), base_yaw(td["next", "base_quat"].double())
    turn = torch.remainder(after - before + math.pi, 2 * math.pi) - math.pi
    mid = before + 0.5 * turn
    step = td["next", "base_pos"][..., :2].double() - td["base_pos"][..., :2].double()  # exact differences
    along = step[..., 0] * torch.cos(mid) + step[..., 1] * torch.sin(mid)
    return along, turn, step, before


def set_fixed_commands(env: EnvBase, commands: Sequence[Sequence[float]]) -> None:
    """Give robot ``i`` of the batched ``env`` (``make_env``'s, before its first reset) the fixed command
    ``commands[i]`` ``(v_forward, yaw_rate)``, checked against the env's command ranges at reset."""
    robots = env.base_env.robots
    if len(commands) != len(robots):
        raise ValueError(f"{len(commands)} commands for {len(robots)} robots")
    for robot, command in zip(robots, commands, strict=True):
        config = robot.task.config
        robot.task.config = replace(config, command=replace(config.command, fixed=tuple(map(float, command))))


def episode_metrics(td: TensorDictBase, variant: str = "simplified", settle: float = 0.0) -> dict[str, torch.Tensor]:
    """Per-episode metrics ``[E]`` of a rollout ``[E, T]`` (see the module docstring); the tracking figures
    leave out the first ``settle`` seconds (an episode that ends within them measures its last step)."""
    if not (math.isfinite(settle) and settle >= 0):
        raise ValueError(f"settle must be a finite number of seconds >= 0, got {settle}")
    mask = _first_episode_mask(td)
    nxt = td["next"]
    length = mask.sum(-1)
    last = (length - 1).clamp_min(0)
    idx = torch.arange(td.shape[0])
    first = torch.minimum(torch.full_like(last, int(round(settle / CONTROL_TIMESTEP))), last)
    steps = torch.arange(td.shape[1])
    m_all = mask.double()
    m = (mask & (steps >= first[:, None])).double()  # the tracking window
    start, end = td["base_pos"][:, 0, :2].double(), nxt["base_pos"][idx, last, :2].double()
    along, turn, step, yaw_before = heading_steps(td)
    yaw0 = yaw_before[:, 0]
    left = torch.stack([-torch.sin(yaw0), torch.cos(yaw0)], -1)
    disp = end - start
    seconds = m.sum(-1) * CONTROL_TIMESTEP
    forward = (along * m).sum(-1)
    heading_change = (turn * m).sum(-1)
    episode_turn = (turn * m_all).sum(-1)
    command = (td["command"].double() * m[..., None]).sum(-2) / m.sum(-1, keepdim=True).clamp_min(1.0)
    fell = (nxt["terminated"].reshape(td.shape) & mask).any(-1)
    p_mech, p_elec = servo_power(nxt["actuator_force"].double(), nxt["joint_vel"].double())
    energy = ((p_mech + p_elec) * m).sum(-1) * CONTROL_TIMESTEP
    mass = total_mass(variant)
    gravity = math.sqrt(sum(g * g for g in model_gravity(variant)))
    cot = energy / (mass * gravity * torch.maximum(forward, V_MIN * seconds))
    stability = (nxt["reward_terms", "stability"].reshape(td.shape).double() * m_all).sum(-1) / m_all.sum(-1)
    inside, polygon = zmp_inside_support(nxt["reward_info", "zmp"][..., :2].double(),
                                         nxt["foot_pos"][..., :2].double(), nxt["foot_contact"] > 0.5)
    counted = polygon & mask
    zmp_inside = (inside & counted).sum(-1).double() / counted.sum(-1).clamp_min(1).double()
    path = (step.norm(dim=-1) * m_all).sum(-1)
    return {"forward_speed": forward / seconds, "yaw_rate": heading_change / seconds,
            "heading_drift": torch.rad2deg(episode_turn.abs()) / path.clamp_min(1e-6),
            "lateral_drift": (disp * left).sum(-1), "fell": fell,
            "cot": cot, "stability": stability, "zmp_inside": zmp_inside,
            "seconds": length.double() * CONTROL_TIMESTEP,
            "speed_command": command[:, 0], "yaw_rate_command": command[:, 1]}


def summarize(metrics: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Means over episodes. ``command`` is the mean ``[v_forward, yaw_rate]``; ``speed_error`` and
    ``yaw_rate_error`` are the relative errors (measured − command) / |command| (fractions) of the mean
    forward speed and yaw rate (NaN for a zero command), ``*_error_abs`` the differences in m/s and rad/s."""
    cmd, cmd_yaw = float(metrics["speed_command"].mean()), float(metrics["yaw_rate_command"].mean())
    speed, rate = float(metrics["forward_speed"].mean()), float(metrics["yaw_rate"].mean())
    return {
        "command": [cmd, cmd_yaw], "episodes": int(metrics["fell"].numel()),
        "forward_speed": speed, "forward_speed_std": float(metrics["forward_speed"].std(unbiased=False)),
        "speed_error": (speed - cmd) / cmd if cmd > 0 else float("nan"), "speed_error_abs": speed - cmd,
        "yaw_rate": rate, "yaw_rate_std": float(metrics["yaw_rate"].std(unbiased=False)),
        "yaw_rate_error": (rate - cmd_yaw) / abs(cmd_yaw) if cmd_yaw != 0 else float("nan"),
        "yaw_rate_error_abs": rate - cmd_yaw, "heading_drift": float(metrics["heading_drift"].mean()),
        "falls": int(metrics["fell"].sum()), "cot": float(metrics["cot"].mean()),
        "stability": float(metrics["stability"].mean()),
        "lateral_drift": float(metrics["lateral_drift"].abs().mean()),
        "zmp_inside": float(metrics["zmp_inside"].mean()), "seconds": float(metrics["seconds"].mean()),
    }


def walks(summary: dict[str, float], tolerance: float = 0.2) -> bool:
    """The walking criterion: mean forward speed within ``tolerance`` of the command and no falls."""
    return abs(summary["speed_error"]) <= tolerance and summary["falls"] == 0


def evaluate_policy(policy: TensorDictModuleBase, spec: EvalEpisodes, primer: Any = None,
                    film: Filming | None = None) -> tuple[dict[str, Any], TensorDictBase, list[np.ndarray]]:
    """Run the deterministic episodes of ``spec`` (:func:`make_eval_env`, ``primer`` appended) filmed as
    ``film`` says; (summary, rollout, frames).

    The summary holds :func:`summarize`'s figures, the per-step mean of the locomotion reward (``reward``)
    and of each of its terms (``term_<name>``).
    """
    env = make_eval_env(spec, primer)
    td, frames = run_episodes(env, policy, spec.steps, film)
    env.close()
    summary = summarize(episode_metrics(td, spec.variant))
    mask = _first_episode_mask(td)
    summary["reward"] = float((td["next", "reward"].reshape(td.shape) * mask).sum() / mask.sum())
    for name in td["next", "reward_terms"].keys():
        term = td["next", "reward_terms", name].reshape(td.shape)
        summary[f"term_{name}"] = float((term * mask).sum() / mask.sum())
    return summary, td, frames


def evaluate_commands(policy: TensorDictModuleBase, spec: EvalEpisodes, commands: Sequence[tuple[float, float]],
                      primer: Any = None, tolerance: float = 0.2) -> dict[str, Any]:
    """:func:`evaluate_policy` of ``spec`` at each fixed command ``(v_forward, yaw_rate)`` of ``commands`` (robot
    seeds ``spec.seed + k * spec.episodes + i`` for command k), summarised over the set.

    ``commands`` holds each command's own summary (a few figures); the set's figures are the means over
    commands of ``reward``, ``stability``, ``cot`` and ``lateral_drift``, of the absolute relative speed error
    ``speed_error`` (commands with v_forward > 0) and of ``yaw_rate_error_abs`` (rad/s); ``falls`` and
    ``episodes`` are totals, ``walks`` whether every command :func:`walks` (``tolerance``; a command to stand
    still: without a fall).
    """
    if not commands:
        raise ValueError("evaluate_commands needs at least one command")
    rows = []
    for k, (speed, rate) in enumerate(commands):
        cell = replace(spec, speed=float(speed), yaw_rate=float(rate), sequence=None,
                       seed=spec.seed + k * spec.episodes)
        summary, _, _ = evaluate_policy(policy, cell, primer=primer)
        rows.append(summary)
    moving = [r for r in rows if r["command"][0] > 0]
    return {
        "commands": [{k: r[k] for k in ("command", "forward_speed", "speed_error", "yaw_rate", "yaw_rate_error_abs",
                                         "falls", "cot", "reward")} for r in rows],
        **{k: float(np.mean([r[k] for r in rows])) for k in ("reward", "stability", "cot", "lateral_drift")},
        "speed_error": float(np.mean([abs(r["speed_error"]) for r in moving])) if moving else float("nan"),
        "yaw_rate_error_abs": float(np.mean([abs(r["yaw_rate_error_abs"]) for r in rows])),
        "falls": sum(r["falls"] for r in rows), "episodes": sum(r["episodes"] for r in rows),
        "walks": all(walks(r, tolerance) if r["command"][0] > 0 else r["falls"] == 0 for r in rows),
    }


# ------------------------------------------------------------------------------------------------
# Plots and video
# ------------------------------------------------------------------------------------------------
def gait_period(td: TensorDictBase) -> float:
    """Gait period (s) of robot 0 from the FFT of its FR hip angle (``meped_rl.gaits.fundamental_frequency``)."""
    from meped_rl.gaits import fundamental_frequency

    hip = td["next", "joint_pos"][0, :, 0].double()
    omega = float(fundamental_frequency(hip, CONTROL_TIMESTEP))
    return 2 * math.pi / omega if omega > 0 else float("nan")


def plot_rollout(td: TensorDictBase, out_dir: str | Path, title: str) -> list[Path]:
    """Joint trajectories, body velocity, ZMP path in the support polygon and reward terms over a gait
    cycle (as the report's Fig. 4.7/4.8) of robot 0; returns the PNG paths."""
    from meped_rl.assets import ACTUATOR_NAMES

    plt = pyplot()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mask = _first_episode_mask(td)[0]
    n = int(mask.sum())
    t = (np.arange(n) + 1) * CONTROL_TIMESTEP
    nxt = td["next"][0, :n]
    paths = []

    fig, axes = plt.subplots(4, 2, figsize=(9, 8), sharex=True)
    window = t <= min(t[-1], 3.0)
    for j, name in enumerate(ACTUATOR_NAMES):
        ax = axes[j // 2, j % 2]
        ax.plot(t[window], td["action"][0, :n, j].numpy()[window], "k--", lw=1.0, label="target")
        ax.plot(t[window], nxt["joint_pos"][:, j].numpy()[window], "C0", lw=1.0, label="joint")
        ax.set_ylabel(f"{name} (rad)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    fig.suptitle(f"{title}: joint trajectories")
    paths.append(save_figure(fig, out_dir / "joints.png"))

    yaw = base_yaw(nxt["base_quat"].double()).numpy()
    vel = nxt["base_lin_vel"][:, :2].double().numpy()
    v_fwd = vel[:, 0] * np.cos(yaw) + vel[:, 1] * np.sin(yaw)  # heading frame
    v_lat = -vel[:, 0] * np.sin(yaw) + vel[:, 1] * np.cos(yaw)
    k = max(1, int(round((gait_period(td) if n > 8 else 1.0) / CONTROL_TIMESTEP)))
    smooth = np.convolve(v_fwd, np.ones(k) / k, mode="valid") if n >= k else v_fwd
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.plot(t, v_fwd, "C0", lw=0.6, alpha=0.6, label="forward (instant)")
    ax.plot(t[k - 1:] if n >= k else t, smooth, "C0", lw=2, label="forward (gait-cycle mean)")
    ax.plot(t, v_lat, "C1", lw=0.6, alpha=0.6, label="lateral")
    ax.plot(t, nxt["command"][:, 0].numpy(), "k--", label="command")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m/s")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: body velocity")
    paths.append(save_figure(fig, out_dir / "velocity.png"))

    zmp = nxt["reward_info", "zmp"][:, :2].double().numpy()
    feet = nxt["foot_pos"][:, :, :2].double().numpy()
    contact = (nxt["foot_contact"] > 0.5).numpy()
    start = min(n - 1, int(1.0 / CONTROL_TIMESTEP))
    stop = min(n, start + k)
    fig, ax = plt.subplots(figsize=(6, 6))
    for i in range(start, stop, max(1, (stop - start) // 6)):
        pts = feet[i][contact[i]]
        if len(pts) >= 3:
            hull = _convex_hull(pts)
            ax.fill(hull[:, 0], hull[:, 1], alpha=0.12, color="C2")
            ax.plot(*np.vstack([hull, hull[:1]]).T, color="C2", lw=0.8)
    ax.plot(zmp[start:stop, 0], zmp[start:stop, 1], "C3.-", lw=1, ms=3, label="ZMP (one gait cycle)")
    ax.plot(nxt["com_pos"][start:stop, 0].numpy(), nxt["com_pos"][start:stop, 1].numpy(), "k-", lw=1, label="CoM")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{title}: ZMP and support polygons (green)")
    paths.append(save_figure(fig, out_dir / "zmp.png"))

    fig, axes = plt.subplots(3, 1, figsize=(7, 6), sharex=True)
    tc = t[start:stop] - t[start]
    for ax, name in zip(axes, ("stability", "energy", "velocity"), strict=True):
        ax.plot(tc, nxt["reward_terms", name][start:stop, 0].numpy(), "C0.-", ms=3)
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t within the gait cycle (s)")
    fig.suptitle(f"{title}: reward terms over one gait cycle")
    paths.append(save_figure(fig, out_dir / "reward_terms.png"))
    return paths


def _convex_hull(points: np.ndarray) -> np.ndarray:
    """Convex hull (counter-clockwise) of a few 2-D points (monotone chain)."""
    pts = sorted(map(tuple, points))

    def turn(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    def half(seq: Sequence[tuple[float, float]]) -> list[tuple[float, float]]:
        h: list[tuple[float, float]] = []
        for p in seq:
            while len(h) >= 2 and turn(h[-2], h[-1], p) <= 0:
                h.pop()
            h.append(p)
        return h

    lower, upper = half(pts), half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])


def write_video(frames: list[np.ndarray], path: str | Path, fps: int = int(round(0.5 / CONTROL_TIMESTEP))) -> Path:
    """Write ``frames`` (H, W, 3 uint8) as an H.264 mp4 (imageio + imageio-ffmpeg); the default fps is real
    time for frames filmed every second control step."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("no frames to write")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
    return path
