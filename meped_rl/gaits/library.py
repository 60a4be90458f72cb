"""A gait library measured in the simulator: walk, trot, turning and turning in place.

Eq. 3.12 labels a drive-function gait with a speed the simulated MePed does not reach (about half of it
at small hip amplitudes, more than it at large ones): pre-training on those labels teaches wrong
command -> gait pairs. Here every gait of the library is run open loop in MuJoCo, on the same
dm-control task the env is checked against, and labelled with what it *does*: its mean forward and
lateral velocity and its yaw rate in the body's heading frame, its cost of transport (SPEC §5) and its
falls.

The library is a two-parameter family, so that a measured command picks one gait:

- a speed position ``s`` in [0, 1] along the schedule of each pattern (:data:`SCHEDULES`: period,
  duty factor and amplitudes linear in ``s``, as :func:`meped_rl.gaits.gait_schedule`);
- a steering value in [-1, 1] (:func:`meped_rl.gaits.drive.steering_hip_scale`: differential stride,
  1 = turn left in place);
- the pattern: the report's walk (beta 0.75, legs a quarter period apart) and a trot (beta 0.5, the
  diagonal pairs in phase), plus ``stand`` (all targets 0: the command "stand still").

What the simulator shows (the committed files, 3 episodes x 6 s a gait): the trot's speed rises monotonically
along its schedule, 0.024 -> 0.24 m/s, at a lower cost of transport than the walk at every speed both reach;
the walk plateaus near 0.02 m/s for periods between about 1.0 and 0.85 s before it speeds up to about 0.1 m/s
at T = 0.6 s, so the walk's schedule position does not follow from its measured speed there. Steering turns
both gaits, the trot in place at 0.4 rad/s at the slow end of its schedule up to 1.3–1.5 rad/s at the fast
end, with the sign of ``steer``; the trot's yaw rate rises monotonically with ``steer`` at every position,
while the fastest walk drifts by up to 0.07 rad/s straight ahead, more than a quarter steer turns it.

:func:`measure_gait` runs one gait; ``tools/measure_gait_library.py`` measures the whole library and
writes ``gait_library_<variant>.json`` beside this module, which :func:`load_gait_library` reads.

**The command envelope**: which commands the gaits can serve at all. Steering by differential
stride costs speed, and at the fast end of the trot it is not smooth: a quarter steer at the fastest position
loses 30 % of the speed, and neighbouring steering values of the fastest trots differ by up to 0.05 m/s
(at positions 0.94-1 the episodes themselves differ by up to 0.03 m/s and 0.08 rad/s). A finer grid of those
trots (:data:`ENVELOPE_POSITIONS` x :data:`ENVELOPE_STEERS`, ``gait_envelope_<variant>.json``, the same
measurement settings) resolves it, and :func:`command_envelope` reads the fastest forward speed at each yaw
rate off the union (:func:`fastest_forward_speed`). Measured (both variants, both turning directions): 0.240 /
0.244 m/s straight ahead, 0.19-0.23 m/s at 0.2 rad/s, 0.199-0.203 m/s at 0.4 rad/s, 0.189-0.195 m/s at 0.5 rad/s,
the fastest turns coming from position 0.94 rather than the fastest one (``docs/command_envelope.png``);
``meped_rl.envs.command.SUPPORTED_ENVELOPE`` is its conservative, monotone version.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np
import torch

from meped_rl.gaits.dataset import gait_schedule
from meped_rl.gaits.drive import PHASE_PATTERNS, drive_function, steering_hip_scale

LIBRARY_FORMAT = "meped_rl.gait_library/1"
LIBRARY_DIR = Path(__file__).resolve().parent
PATTERNS = ("walk", "trot", "stand")

#: **[choose]** the speed schedule of each pattern, slowest to fastest: ``gait_schedule`` keywords.
#: Walk: the pre-training schedule's (``recipes/configs/pretrain.yaml``: T 1.6 -> 0.6 s, theta_h
#: 0.15 -> 0.49 rad, theta_k 0.3 -> 0.47 rad). Trot: T 1.2 -> 0.35 s, theta_h 0.3 -> 0.55 rad, theta_k
#: 0.4 -> 0.55 rad. At the fast ends the peak joint speeds pi theta / T_sw are 10.3 rad/s (walk hip)
#: and 9.9 rad/s (trot hip and knee), inside the SG90's 10.47 rad/s.
SCHEDULES: dict[str, dict[str, tuple[float, float] | float]] = {
    "walk": {"period": (1.6, 0.6), "duty_factor": 0.75, "theta_hip": (0.15, 0.49), "theta_knee": (0.3, 0.47)},
    "trot": {"period": (1.2, 0.35), "duty_factor": 0.5, "theta_hip": (0.3, 0.55), "theta_knee": (0.4, 0.55)},
}
DEFAULT_POSITIONS = (0.0, 0.125, 0.25, 0.375, 0.5, 0.625, 0.75, 0.875, 1.0)
DEFAULT_STEERS = (-1.0, -0.5, -0.25, 0.0, 0.25, 0.5, 1.0)
#: **[choose]** the finer grid of the command envelope (:func:`envelope_gaits`): the fast end of the trot, where
#: the library's steering values 0 and +-0.25 are too far apart (at the fastest position a quarter steer already
#: costs 30 % of the speed), steered in steps of 1/16.
ENVELOPE_POSITIONS = (0.75, 0.8125, 0.875, 0.9375, 1.0)
ENVELOPE_STEERS = (-0.375, -0.25, -0.1875, -0.125, -0.0625, 0.0, 0.0625, 0.125, 0.1875, 0.25, 0.375)


@dataclass(frozen=True)
class Gait:
    """One drive-function gait (SPEC §3) of the library: a pattern, a schedule position, a steering."""

    pattern: str
    position: float = 0.0
    steer: float = 0.0

    def __post_init__(self) -> None:
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown gait pattern {self.pattern!r}; valid patterns: {', '.join(PATTERNS)}")
        if not 0.0 <= self.position <= 1.0:
            raise ValueError(f"gait position must lie in [0, 1], got {self.position}")
        if not -1.0 <= self.steer <= 1.0:
            raise ValueError(f"gait steer must lie in [-1, 1], got {self.steer}")

    @property
    def name(self) -> str:
        if self.pattern == "stand":
            return "stand"
        return f"{self.pattern}_s{self.position:.2f}_steer{self.steer:+.2f}"

    def parameters(self) -> dict[str, float]:
        """(t_stance, t_swing, theta_hip, theta_knee) of the gait, s and rad (zero amplitudes to stand)."""
        if self.pattern == "stand":
            return {"t_stance": 0.75, "t_swing": 0.25, "theta_hip": 0.0, "theta_knee": 0.0}
        p = gait_schedule([self.position], **SCHEDULES[self.pattern])
        return {"t_stance": float(p.t_stance), "t_swing": float(p.t_swing),
                "theta_hip": float(p.theta_hip), "theta_knee": float(p.theta_knee)}

    def joint_targets(self, t: torch.Tensor) -> torch.Tensor:
        """Joint targets ``[T, 8]`` (rad, actuator order) at times ``t [T]`` (s)."""
        offsets = PHASE_PATTERNS["walk" if self.pattern == "stand" else self.pattern]
        return drive_function(t, **self.parameters(), phase_offsets=offsets,
                              hip_scale=steering_hip_scale(self.steer))


@dataclass(frozen=True)
class GaitMeasurement:
    """What a gait did in the simulator, averaged over episodes (``*_std``: across episodes).

    Velocities are in the heading frame (the base's yaw only), m/s; the yaw rate in rad/s, positive
    counter-clockwise seen from above; ``cot`` is mean servo power / (m g |forward speed|), eq. 4.37,
    with the speed floored at 1 cm/s (SPEC §5 [fix]).
    """

    gait: Gait
    forward_speed: float
    forward_speed_std: float
    lateral_speed: float
    yaw_rate: float
    yaw_rate_std: float
    cot: float
    falls: int
    episodes: int

    def to_dict(self) -> dict:
        out = asdict(self)
        out["gait"] = asdict(self.gait) | {"name": self.gait.name, **self.gait.parameters()}
        return out

    @classmethod
    def from_dict(cls, row: dict) -> GaitMeasurement:
        gait = Gait(**{f.name: row["gait"][f.name] for f in fields(Gait)})
        return cls(gait=gait, **{f.name: row[f.name] for f in fields(cls) if f.name != "gait"})


def default_gait_library(positions: tuple[float, ...] = DEFAULT_POSITIONS,
                         steers: tuple[float, ...] = DEFAULT_STEERS) -> list[Gait]:
    """Stand, then walk and trot at each schedule position and steering value."""
    gaits = [Gait("stand")]
    for pattern in ("walk", "trot"):
        gaits += [Gait(pattern, p, s) for p in positions for s in steers]
    return gaits


def envelope_gaits(positions: tuple[float, ...] = ENVELOPE_POSITIONS,
                   steers: tuple[float, ...] = ENVELOPE_STEERS) -> list[Gait]:
    """The trots of the envelope's finer grid that the default library does not already hold."""
    library = set(default_gait_library())
    return [g for g in (Gait("trot", p, s) for p in positions for s in steers) if g not in library]


def measure_gait(gait: Gait, variant: str = "simplified", task: str = "walk", episodes: int = 3,
                 seconds: float = 6.0, warmup: float = 1.5, seed: int = 0, **task_kwargs) -> GaitMeasurement:
    """Run ``gait`` open loop for ``episodes`` episodes of ``seconds`` on ``task`` and measure it.

    Episode ``k`` uses the task seeded ``seed + k`` (its initial joint noise, terrain, randomisation);
    the first ``warmup`` seconds (the start from the zero pose, about one slow gait cycle) are left
    out of every average. An episode that ends in a fall counts in ``falls`` and its steps up to the
    fall still count.
    """
    from meped_rl.assets import total_mass
    from meped_rl.envs import load
    from meped_rl.envs.suite import CONTROL_TIMESTEP
    from meped_rl.kinematics import model_gravity
    from meped_rl.kinematics import yaw as base_yaw
    from meped_rl.rewards.energy import servo_power

    if episodes < 1 or not 0.0 <= warmup < seconds:
        raise ValueError(f"need episodes >= 1 and 0 <= warmup < seconds, got {episodes}, {warmup}, {seconds}")
    steps = int(round(seconds / CONTROL_TIMESTEP))
    start = int(round(warmup / CONTROL_TIMESTEP))
    targets = gait.joint_targets(torch.arange(1, steps + 1, dtype=torch.float64) * CONTROL_TIMESTEP).numpy()
    mass, gravity = total_mass(variant), float(np.linalg.norm(model_gravity(variant)))
    forward, lateral, yaw_rates, cots, falls = [], [], [], [], 0
    for k in range(episodes):
        env = load(task, variant, random=seed + k, time_limit=seconds + 1.0, **task_kwargs)
        env.reset()
        physics = env.physics
        pos, quat, power = [physics.base_pos().copy()], [physics.base_quat().copy()], []
        for action in targets:
            step_type, _, discount, _ = env.step_vector(action)
            pos.append(physics.base_pos().copy())
            quat.append(physics.base_quat().copy())
            p_mech, p_elec = servo_power(torch.as_tensor(physics.actuator_force()),
                                         torch.as_tensor(physics.joint_vel()))
            power.append(float(p_mech + p_elec))
            if step_type.last():
                falls += int(discount == 0.0)
                break
        pos, yaw = np.asarray(pos)[start:], np.unwrap(base_yaw(torch.as_tensor(np.asarray(quat))).numpy())[start:]
        if len(pos) < 2:
            continue
        step = np.diff(pos[:, :2], axis=0)
        mid = yaw[:-1] + 0.5 * np.diff(yaw)  # heading halfway through each control step
        duration = CONTROL_TIMESTEP * len(step)
        fwd = float(np.sum(step[:, 0] * np.cos(mid) + step[:, 1] * np.sin(mid)) / duration)
        lat = float(np.sum(-step[:, 0] * np.sin(mid) + step[:, 1] * np.cos(mid)) / duration)
        forward.append(fwd)
        lateral.append(lat)
        yaw_rates.append(float((yaw[-1] - yaw[0]) / duration))
        cots.append(float(np.mean(power[start:])) / (mass * gravity * max(abs(fwd), 0.01)))
    if not forward:
        raise RuntimeError(f"gait {gait.name} fell within the warm-up in every episode")
    return GaitMeasurement(
        gait=gait, forward_speed=float(np.mean(forward)), forward_speed_std=float(np.std(forward)),
        lateral_speed=float(np.mean(lateral)), yaw_rate=float(np.mean(yaw_rates)),
        yaw_rate_std=float(np.std(yaw_rates)), cot=float(np.mean(cots)), falls=falls, episodes=episodes,
    )


def library_path(variant: str) -> Path:
    """Where the measured library of ``variant`` is stored."""
    return LIBRARY_DIR / f"gait_library_{variant}.json"


def envelope_path(variant: str) -> Path:
    """Where the envelope's extra measured gaits (:func:`envelope_gaits`) of ``variant`` are stored."""
    return LIBRARY_DIR / f"gait_envelope_{variant}.json"


def fastest_forward_speed(measurements: list[GaitMeasurement], yaw_rate: float,
                          drift: float = math.radians(5.0)) -> tuple[float, tuple[Gait, Gait]]:
    """The fastest forward speed (m/s) that the measured gaits reach while turning at ``yaw_rate`` (rad/s), and
    the two neighbouring gaits it lies between (the command envelope).

    Each pattern at each schedule position is a curve over its steering values: ordered by ``steer``, every
    pair of neighbouring fall-free gaits whose measured yaw rates bracket ``yaw_rate`` gives, by linear
    interpolation along the segment between them, one forward speed at exactly that yaw rate; and a gait whose
    own yaw rate is within ``drift`` (rad/m, default 5 deg/m: the evaluation's heading-drift target) times its speed
    of ``yaw_rate`` counts as turning at it (the fastest straight trot of the simplified model drifts by
    -0.020 rad/s at 0.240 m/s, 4.8 deg/m). **[choose]** The envelope is the largest of those speeds: a gait
    between two measured neighbours is taken to do what the straight line between their measurements says
    (steering is continuous), and nothing is extrapolated beyond the measured gaits. ``ValueError`` when no
    measured gait reaches ``yaw_rate``.
    """
    if not math.isfinite(yaw_rate):
        raise ValueError(f"yaw_rate must be finite, got {yaw_rate}")
    curves: dict[tuple[str, float], list[GaitMeasurement]] = {}
    for m in measurements:
        if m.gait.pattern != "stand" and m.falls == 0:
            curves.setdefault((m.gait.pattern, m.gait.position), []).append(m)
    best: tuple[float, tuple[Gait, Gait]] | None = None
    for curve in curves.values():
        curve = sorted(curve, key=lambda m: m.gait.steer)
        for m in curve:
            close = abs(m.yaw_rate - yaw_rate) <= drift * abs(m.forward_speed)
            if close and (best is None or m.forward_speed > best[0]):
                best = (m.forward_speed, (m.gait, m.gait))
        for a, b in zip(curve[:-1], curve[1:], strict=True):
            lo, hi = sorted((a.yaw_rate, b.yaw_rate))
            if not lo <= yaw_rate <= hi:
                continue
            f = 0.0 if hi == lo else (yaw_rate - a.yaw_rate) / (b.yaw_rate - a.yaw_rate)
            speed = a.forward_speed + f * (b.forward_speed - a.forward_speed)
            if best is None or speed > best[0]:
                best = (speed, (a.gait, b.gait))
    if best is None:
        raise ValueError(f"no measured gait turns at {yaw_rate} rad/s")
    return best


def command_envelope(variant: str = "simplified",
                     yaw_rates: tuple[float, ...] = (-0.5, -0.4, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.4, 0.5),
                     ) -> list[tuple[float, float]]:
    """``(yaw_rate, fastest forward speed)`` pairs of ``variant``: :func:`fastest_forward_speed` over its
    committed library and the envelope's finer grid of fast trots (:func:`envelope_path`)."""
    rows = load_gait_library(variant)[0] + load_gait_library(variant, envelope_path(variant))[0]
    return [(float(w), fastest_forward_speed(rows, float(w))[0]) for w in yaw_rates]


def save_gait_library(measurements: list[GaitMeasurement], path: str | Path, settings: dict) -> Path:
    """Write ``measurements`` and the ``settings`` they were measured with as JSON."""
    path = Path(path)
    payload = {"format": LIBRARY_FORMAT, "settings": settings, "gaits": [m.to_dict() for m in measurements]}
    path.write_text(json.dumps(payload, indent=1) + "\n")
    return path


def load_gait_library(variant: str = "simplified", path: str | Path | None = None) -> tuple[list[GaitMeasurement],
                                                                                              dict]:
    """The measured library (and its measurement settings) of ``variant``; ``ValueError`` if foreign."""
    path = library_path(variant) if path is None else Path(path)
    try:
        payload = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot read the gait library {str(path)!r}: {err}") from err
    if not isinstance(payload, dict) or payload.get("format") != LIBRARY_FORMAT:
        raise ValueError(f"{str(path)!r} is not a gait library (format {LIBRARY_FORMAT!r})")
    rows = [GaitMeasurement.from_dict(row) for row in payload["gaits"]]
    for m in rows:
        if not all(math.isfinite(v) for v in (m.forward_speed, m.yaw_rate, m.cot)):
            raise ValueError(f"{str(path)!r}: gait {m.gait.name} has non-finite measurements")
    return rows, payload["settings"]
