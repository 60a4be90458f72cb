"""Task configuration: the command (``meped_rl.envs.command``), termination thresholds and domain randomisation.

Plain dataclasses, validated on construction so that a bad value fails at start-up naming the field.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np

from meped_rl.envs.command import CommandConfig


def is_integer(value: object) -> bool:
    """True for Python and numpy integers, False for bools and everything else."""
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


#: The seeds numpy's ``RandomState`` takes: ``0 .. 2**32 - 1``.
MAX_SEED = 2**32 - 1


def check_seed(name: str, seed: object, count: int = 1) -> int:
    """``seed`` as an int, or ``ValueError`` naming ``name``, the value and the allowed range unless it is an
    integer (bools refused) with ``seed .. seed + count - 1`` (the seeds of ``count`` robots) all in ``0 ..
    MAX_SEED``, the range numpy's ``RandomState`` takes."""
    top = MAX_SEED - (count - 1)
    if not is_integer(seed) or not 0 <= seed <= top:
        robots = "" if count == 1 else f" (robots seeded {name} + 0 .. {count - 1} must stay <= {MAX_SEED})"
        raise ValueError(f"{name} must be an integer in [0, {top}]{robots}, got {seed!r}")
    return int(seed)


def check_random(random: object) -> None:
    """``ValueError`` naming ``random`` unless it is ``None``, a ``numpy.random.RandomState`` or a seed
    (:func:`check_seed`): what a dm-control task draws from."""
    if random is None or isinstance(random, np.random.RandomState):
        return
    if not is_integer(random):
        raise ValueError(f"random must be None, a numpy.random.RandomState or an integer seed in [0, {MAX_SEED}], "
                         f"got {random!r} ({type(random).__name__})")
    check_seed("random", random)


def _check_real(name: str, value: object) -> None:
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be a number, got {value!r}")


def _check_interval(name: str, interval: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    if (not isinstance(interval, (tuple, list, np.ndarray)) or len(interval) != 2
            or not all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in interval)
            or not all(np.isfinite(interval))):
        raise ValueError(f"{name} must be a finite (low, high) pair, got {interval!r}")
    a, b = float(interval[0]), float(interval[1])
    if a > b or a < lo or b > hi:  # the pair printed as Python floats: every digit the comparison saw
        raise ValueError(f"{name} must satisfy {lo!r} <= low <= high <= {hi!r}, got ({a!r}, {b!r})")


@dataclass(frozen=True)
class TerminationConfig:
    """When an episode ends as a fall.

    ``max_tilt`` (rad): the angle between the body's up axis and the world's; 1.0 rad (57°) is past
    where the MePed's wide stance can recover. ``min_height`` (m): base height above the ground under
    it; the standing base is at ~0.10 m, and below 0.045 m the bottom plate is within 3 cm of the
    ground, i.e. the legs have folded.
    """

    max_tilt: float = 1.0
    min_height: float = 0.045

    def __post_init__(self) -> None:
        _check_real("termination.max_tilt", self.max_tilt)
        _check_real("termination.min_height", self.min_height)
        if not 0.0 < self.max_tilt <= math.pi:
            raise ValueError(f"termination.max_tilt must be in (0, pi], got {float(self.max_tilt)!r}")
        if not 0.0 <= self.min_height < 0.1:
            raise ValueError(f"termination.min_height must be in [0, 0.1), got {float(self.min_height)!r}")


#: What the observation's joint keys hold (:attr:`TaskConfig.joint_feedback`).
JOINT_FEEDBACK: tuple[str, ...] = ("measured", "targets")
#: The :class:`DomainRandomization` fields the recipes' ``randomization`` sections expose (the others stay nominal).
RANDOMIZATION_KEYS: tuple[str, ...] = ("friction", "mass_scale", "payload", "servo_gain_scale", "action_delay")


@dataclass(frozen=True)
class DomainRandomization:
    """Sim-to-real randomisation, drawn per episode from the task's seeded RNG. Off by default.

    Scales are multiplicative ``(low, high)`` ranges; ``None`` leaves a quantity at its nominal value.
    ``obs_noise_std`` adds Gaussian noise (in each key's units) to the proprioceptive and IMU
    observations only, never to the physics keys the rewards read. ``action_delay`` is the number of
    control steps between the policy's action and the servo receiving it, sampled uniformly from the
    inclusive range (a real servo bus answers one or more frames late). ``payload`` adds a load of that
    fraction of the robot's nominal total mass to the base body (its mass and inertia scaled by one
    factor: a load of the base's own shape, CoM unchanged), after ``mass_scale``.
    """

    friction: tuple[float, float] | None = None
    mass_scale: tuple[float, float] | None = None
    servo_gain_scale: tuple[float, float] | None = None
    torque_limit_scale: tuple[float, float] | None = None
    payload: tuple[float, float] | None = None
    obs_noise_std: float = 0.0
    action_delay: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        for name in ("friction", "mass_scale", "servo_gain_scale", "torque_limit_scale"):
            value = getattr(self, name)
            if value is not None:
                _check_interval(f"domain_randomization.{name}", value, 1e-3, 100.0)
        if self.payload is not None:
            _check_interval("domain_randomization.payload", self.payload, 0.0, 10.0)
        _check_real("domain_randomization.obs_noise_std", self.obs_noise_std)
        if not (np.isfinite(self.obs_noise_std) and self.obs_noise_std >= 0.0):
            raise ValueError(f"domain_randomization.obs_noise_std must be >= 0, got {float(self.obs_noise_std)!r}")
        delay = self.action_delay
        if not (isinstance(delay, (tuple, list, np.ndarray)) and len(delay) == 2 and all(map(is_integer, delay))
                and 0 <= delay[0] <= delay[1] <= 10):
            raise ValueError(
                f"domain_randomization.action_delay must be ints 0 <= low <= high <= 10, got {self.action_delay}"
            )


@dataclass(frozen=True)
class TaskConfig:
    """Everything a MePed task takes besides its RNG."""

    command: CommandConfig = field(default_factory=CommandConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    randomization: DomainRandomization = field(default_factory=DomainRandomization)
    init_joint_noise: float = 0.1  # rad, uniform around the zero pose, clipped to the joint ranges
    roughness: float = 0.01  # m, peak-to-peak terrain height of `rough`
    #: what ``joint_pos`` / ``joint_pos_delta`` observe: ``"measured"`` (MuJoCo's joint angles and their change)
    #: or ``"targets"`` (what the robot has: its SG90 servos give no position feedback, so the Mega's
    #: ``joint_pos`` is the last joint target sent, the reset pose at an episode's start, and ``joint_pos_delta``
    #: that target's change; firmware/meped_dnn_cpg). ``joint_vel`` and the physics keys stay measured.
    joint_feedback: str = "measured"

    def __post_init__(self) -> None:
        for name, cls in (("command", CommandConfig), ("termination", TerminationConfig),
                          ("randomization", DomainRandomization)):
            value = getattr(self, name)
            if not isinstance(value, cls):
                raise ValueError(f"task option {name!r} must be a {cls.__name__} or a dict of its fields, "
                                 f"got {value!r}")
        _check_real("init_joint_noise", self.init_joint_noise)
        _check_real("roughness", self.roughness)
        if not 0.0 <= self.init_joint_noise <= 0.5:
            raise ValueError(f"init_joint_noise must be in [0, 0.5] rad, got {float(self.init_joint_noise)!r}")
        if not 0.0 <= self.roughness <= 0.05:
            raise ValueError(f"roughness must be in [0, 0.05] m, got {float(self.roughness)!r}")
        if self.joint_feedback not in JOINT_FEEDBACK:
            raise ValueError(f"joint_feedback must be one of {', '.join(JOINT_FEEDBACK)}, got {self.joint_feedback!r}")
