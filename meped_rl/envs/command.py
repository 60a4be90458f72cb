"""The motion command of the MePed tasks: its fields, units, ranges, validation, schedules and frames.

The command is 2 numbers, ``[v_forward, yaw_rate]`` (:data:`COMMAND_FIELDS`), in the body's *heading
frame*: ``v_forward`` (m/s) is the base velocity along the heading, the base's x axis projected on the
ground (:func:`heading_yaw`); ``yaw_rate`` (rad/s) is the base's angular velocity about world z, positive
counter-clockwise seen from above. There is no lateral velocity: no gait of the gait library
(``meped_rl.gaits.library``) strafes. Standing still is ``[0, 0]``, turning in place ``[0, w]``.

Ranges (:class:`CommandConfig`): forward ``0 .. 0.235`` m/s by default (the fastest trot of the measured gait
library of the simplified model measures 0.240 m/s, the four-bar model's 0.244 m/s), yaw rate ``±0.5`` rad/s.
A command outside the configured ranges is an error at construction (``ValueError`` naming the field); nothing
is clipped silently.

The command envelope (commands outside the supported range get a clear error): steering the
library's gaits costs forward speed (differential stride shortens one side's stride), so the box's fast
corners are out of reach: no measured gait turns at 0.4 rad/s faster than 0.20 m/s, against 0.24 m/s
straight ahead. :data:`SUPPORTED_ENVELOPE` is the measured cap, the fastest forward speed at each |yaw rate|
(``tools/measure_gait_library.py --envelope``, :func:`meped_rl.gaits.library.command_envelope`). With
``envelope=True`` a :class:`CommandConfig` serves exactly ``forward_range x yaw_rate_range`` below that cap:
a ``fixed`` or ``sequence`` command above it is a ``ValueError`` naming the cap, and sampled segments draw
their speed below it. **[choose]** an error, not a clip-and-flag: a clipped command would leave the reward,
the evaluation and the caller disagreeing about what was asked, where a refused one says it at once, as the
box already does. ``envelope`` is ``False`` by default (the box alone, as before) because the evaluation
grid and the calibration probe commands beyond the envelope on purpose;
:meth:`CommandConfig.nearest_supported` is the supported command a caller should send instead.

Schedules (SPEC-free: commands change within an episode): an episode's command is a
piecewise-linear function of time, drawn at the episode's start from the robot's own RNG and stored as
knots (:class:`CommandSchedule`). **[choose]** Sampled schedules are segments of ``segment_duration``
seconds (uniform in the range, default 2-4 s), each holding one command, with a linear ramp of
``ramp_duration`` seconds (default 0.5 s, about one gait period) from the previous segment's command at
its start. A segment stands still with probability ``p_stand`` (0.1), turns in place with
``p_turn_in_place`` (0.1, yaw rate uniform in the range), walks straight (yaw rate 0) with ``p_straight``
(0.2), and otherwise draws both numbers uniformly in their ranges. Standing and turning in place are
drawn only when the forward range includes 0, straight walking only when the yaw range includes 0 (so a
drawn command is always inside the ranges). ``fixed`` holds one command for the whole episode;
``sequence`` is a scripted list of ``(duration, v_forward, yaw_rate)`` segments with ``ramp_duration``
ramps between them (the last one held), for evaluation: e.g. straight, left turn, right turn, stop.

Evaluating a schedule (:func:`schedule_command`) is one array expression over a batch of robots, so the
batched env advances every robot's command without per-robot Python, bit-identically to the dm-control
task (which evaluates the same function for its one robot).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from meped_rl.command_limits import FORWARD_LIMITS, YAW_RATE_LIMITS  # the hard bounds of any range

#: The command's fields in order, with units.
COMMAND_FIELDS: tuple[str, ...] = ("v_forward", "yaw_rate")
COMMAND_UNITS: tuple[str, ...] = ("m/s", "rad/s")
COMMAND_SIZE = len(COMMAND_FIELDS)
#: **[choose]** The supported command envelope ``((|yaw_rate| rad/s, fastest v_forward m/s), ...)``, linear
#: between its knots every 0.05 rad/s: at each knot the lowest of the two turning directions and the two model
#: variants of :func:`meped_rl.gaits.library.command_envelope` (the committed measurements, 3 episodes x 6 s a
#: gait, flat ground), made non-increasing in |yaw rate| (a running minimum: the measured caps dip to 0.1885 m/s
#: at 0.15 rad/s and come back to 0.19-0.22 m/s between 0.2 and 0.5 rad/s, between measured steering values of
#: the chaotic fastest trots) and rounded down to the mm/s; ``tests/test_command.py`` checks it against those
#: measurements. The knots from 0.15 to 0.5 rad/s are equal and merged.
SUPPORTED_ENVELOPE: tuple[tuple[float, float], ...] = (
    (0.0, 0.240), (0.05, 0.215), (0.1, 0.201), (0.15, 0.188), (0.5, 0.188))
#: Segments drawn for an episode without a time limit (then the last command is held).
MAX_SEGMENTS = 256
_TOL = 1e-9


def _num(value: float) -> str:
    """``value`` as the shortest decimal that reads back as the same float: an error message shows the numbers
    the comparison made (``0.2350001``, not ``%g``'s ``0.235``)."""
    return repr(float(value))


def _pair(name: str, value: object, lo: float, hi: float, positive: bool = False) -> tuple[float, float]:
    if (not isinstance(value, (tuple, list, np.ndarray)) or len(value) != 2
            or not all(isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_)) for x in value)
            or not all(math.isfinite(float(x)) for x in value)):
        raise ValueError(f"{name} must be a finite (low, high) pair, got {value!r}")
    a, b = float(value[0]), float(value[1])
    if a > b or a < lo or b > hi or (positive and a <= 0.0):
        raise ValueError(f"{name} must satisfy {lo} {'<' if positive else '<='} low <= high <= {hi}, got {value!r}")
    return a, b


def envelope_speed(yaw_rate: np.ndarray | float,
                   envelope: Sequence[tuple[float, float]] = SUPPORTED_ENVELOPE) -> np.ndarray:
    """The envelope's fastest forward speed (m/s) at each ``yaw_rate`` (rad/s): linear in ``|yaw_rate|`` between
    the knots; ``ValueError`` beyond the last knot (no gait measured there)."""
    knots = np.asarray(envelope, dtype=np.float64)
    w = np.abs(np.asarray(yaw_rate, dtype=np.float64))
    outside = ~np.isfinite(w) | (w > knots[-1, 0] + _TOL)
    if np.any(outside):
        bad = np.asarray(yaw_rate, dtype=np.float64)[outside].tolist()  # Python floats: printed exactly
        raise ValueError(f"yaw_rate {bad[0] if np.ndim(yaw_rate) == 0 else bad} rad/s: the command envelope covers "
                         f"|yaw_rate| <= {_num(knots[-1, 0])} rad/s")
    return np.interp(w, knots[:, 0], knots[:, 1])


def _probability(name: str, value: object) -> float:
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}")
    return float(value)


@dataclass(frozen=True)
class CommandSchedule:
    """One episode's command as knots of a piecewise-linear function: ``times [K]`` (s, non-decreasing,
    ``times[0] = 0``) and ``values [K, 2]``; after the last knot the last value holds."""

    times: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.times)

    def padded(self, knots: int) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) repeated at the last knot up to ``knots`` knots (same function)."""
        extra = knots - len(self.times)
        if extra < 0:
            raise ValueError(f"schedule has {len(self.times)} knots, more than {knots}")
        times = np.concatenate([self.times, np.repeat(self.times[-1:], extra)])
        values = np.concatenate([self.values, np.repeat(self.values[-1:], extra, axis=0)])
        return times, values


def schedule_command(times: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The commands ``[B, 2]`` of ``B`` schedules (knots ``times [B, K]``, ``values [B, K, 2]``, K >= 2) at
    times ``t [B]`` (s): linear between the knots around ``t``, the last value after the last knot."""
    k = times.shape[1]
    hi = np.clip((times <= t[:, None]).sum(axis=1), 1, k - 1)
    rows = np.arange(times.shape[0])
    t0, t1 = times[rows, hi - 1], times[rows, hi]
    span = t1 - t0
    # a zero span only at the end (t past the last knot): the last value
    frac = np.where(span > 0.0, np.clip((t - t0) / np.where(span > 0.0, span, 1.0), 0.0, 1.0), 1.0)[:, None]
    return values[rows, hi - 1] * (1.0 - frac) + values[rows, hi] * frac  # exact at both knots


@dataclass(frozen=True)
class CommandConfig:
    """Command ranges and the episode's schedule (see the module docstring for every choice).

    ``forward_range`` (m/s) and ``yaw_rate_range`` (rad/s): what the env accepts and samples from.
    ``segment_duration`` (s, a (low, high) range) and ``ramp_duration`` (s, >= 0): the sampled segments
    and the ramps between segments (also those of ``sequence``). ``p_stand``, ``p_turn_in_place``,
    ``p_straight``: segment kinds (their sum at most 1). ``fixed``: one ``(v_forward, yaw_rate)`` for the
    episode. ``sequence``: ``((duration, v_forward, yaw_rate), ...)`` scripted segments. ``envelope``: also
    cap the forward speed at :data:`SUPPORTED_ENVELOPE` (module docstring): commands above it are refused, and
    sampled segments draw their speed below it.
    """

    forward_range: tuple[float, float] = (0.0, 0.235)
    yaw_rate_range: tuple[float, float] = (-0.5, 0.5)
    segment_duration: tuple[float, float] = (2.0, 4.0)
    ramp_duration: float = 0.5
    p_stand: float = 0.1
    p_turn_in_place: float = 0.1
    p_straight: float = 0.2
    fixed: tuple[float, float] | None = None
    sequence: tuple[tuple[float, float, float], ...] | None = None
    envelope: bool = False

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "forward_range", _pair("command.forward_range", self.forward_range, *FORWARD_LIMITS))
        set_(self, "yaw_rate_range", _pair("command.yaw_rate_range", self.yaw_rate_range, *YAW_RATE_LIMITS))
        set_(self, "segment_duration", _pair("command.segment_duration", self.segment_duration, 0.0, 3600.0,
                                             positive=True))
        ramp = self.ramp_duration
        if not isinstance(ramp, numbers.Real) or isinstance(ramp, bool) or not 0.0 <= ramp <= 60.0:
            raise ValueError(f"command.ramp_duration must be in [0, 60] s, got {ramp!r}")
        p = [_probability(f"command.{n}", getattr(self, n)) for n in ("p_stand", "p_turn_in_place", "p_straight")]
        if sum(p) > 1.0 + _TOL:
            raise ValueError(f"command.p_stand + p_turn_in_place + p_straight must be <= 1, got {sum(p)}")
        if not isinstance(self.envelope, (bool, np.bool_)):
            raise ValueError(f"command.envelope must be true or false, got {self.envelope!r}")
        if self.envelope:
            (v_lo, _), (w_lo, w_hi) = self.forward_range, self.yaw_rate_range
            reach = max(abs(w_lo), abs(w_hi))
            if reach > SUPPORTED_ENVELOPE[-1][0] + _TOL:
                raise ValueError(f"command.yaw_rate_range {self.yaw_rate_range} reaches beyond the command envelope's "
                                 f"|yaw_rate| <= {_num(SUPPORTED_ENVELOPE[-1][0])} rad/s")
            # the cap is piecewise linear: its least value over the yaw range is at a knot or an end
            inside = [w for w, _ in SUPPORTED_ENVELOPE if (w_lo <= w <= w_hi) or (w_lo <= -w <= w_hi)]
            slowest = float(np.min(envelope_speed(np.array([w_lo, w_hi, *inside]))))
            if v_lo > slowest + _TOL:
                raise ValueError(f"command.forward_range low {_num(v_lo)} m/s is above the command envelope's "
                                 f"{_num(slowest)} m/s somewhere in yaw_rate_range {self.yaw_rate_range}")
        if self.fixed is not None and self.sequence is not None:
            raise ValueError("command.fixed and command.sequence are exclusive: give one of them")
        if self.fixed is not None:
            set_(self, "fixed", tuple(float(x) for x in self.validate(self.fixed, "command.fixed")))
        if self.sequence is not None:
            set_(self, "sequence", self._check_sequence(self.sequence))
        # a segment's ramp (at its start) must end before the next segment begins
        ramped = [d for d, *_ in self.sequence[1:-1]] if self.sequence is not None else [self.segment_duration[0]]
        shortest = min(ramped, default=math.inf)
        if ramp > shortest + _TOL:
            source = "sequence" if self.sequence is not None else "segment_duration"
            raise ValueError(f"command.ramp_duration ({_num(ramp)} s) must not exceed the shortest segment "
                             f"({_num(shortest)} s of command.{source})")

    # ---- validation -------------------------------------------------------------------------------
    def validate(self, command: Sequence[float] | np.ndarray, name: str = "command") -> np.ndarray:
        """``command`` as float64 ``[2]``, or ``ValueError`` naming the field outside its range."""
        try:
            array = np.asarray(command, dtype=np.float64)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{name} must be 2 numbers [v_forward, yaw_rate], got {command!r}") from err
        if array.shape != (COMMAND_SIZE,) or not np.all(np.isfinite(array)):
            raise ValueError(f"{name} must be 2 finite numbers [v_forward (m/s), yaw_rate (rad/s)], got {command!r}")
        for value, field, unit, (lo, hi) in zip(array, COMMAND_FIELDS, COMMAND_UNITS,
                                                 (self.forward_range, self.yaw_rate_range), strict=True):
            if not lo - _TOL <= value <= hi + _TOL:
                range_name = "forward_range" if field == "v_forward" else "yaw_rate_range"
                raise ValueError(f"{name}: {field} {_num(value)} {unit} is outside command.{range_name} "
                                 f"[{_num(lo)}, {_num(hi)}] {unit}")
        if self.envelope:
            cap = float(envelope_speed(array[1]))
            if array[0] > cap + _TOL:
                raise ValueError(f"{name}: v_forward {_num(array[0])} m/s is above the command envelope's {_num(cap)} "
                                 f"m/s at yaw_rate {_num(array[1])} rad/s (the fastest measured gait turning at that "
                                 "rate; command.envelope)")
        return array

    def max_forward_speed(self, yaw_rate: np.ndarray | float) -> np.ndarray:
        """The fastest commandable forward speed (m/s) at ``yaw_rate`` (rad/s, inside ``yaw_rate_range``): the
        top of ``forward_range``, capped by the envelope when ``envelope``."""
        top = np.full(np.shape(yaw_rate), self.forward_range[1])
        return np.minimum(top, envelope_speed(yaw_rate)) if self.envelope else top

    def nearest_supported(self, commands: np.ndarray) -> np.ndarray:
        """The supported command ``[..., 2]`` nearest each of ``commands [..., 2]``. **[choose]** the yaw rate is
        kept (clipped to ``yaw_rate_range``) and the forward speed clipped to ``forward_range`` and lowered to
        :meth:`max_forward_speed` at that yaw rate: asked for more than the gaits can, the robot turns as
        commanded as fast as it can turn so (an obstacle layer's turn matters more than its speed)."""
        commands = np.asarray(commands, dtype=np.float64)
        if commands.shape[-1:] != (COMMAND_SIZE,) or not np.all(np.isfinite(commands)):
            raise ValueError(f"commands must be finite [..., 2], got shape {commands.shape}")
        w = np.clip(commands[..., 1], *self.yaw_rate_range)
        v = np.clip(commands[..., 0], self.forward_range[0], self.max_forward_speed(w))
        return np.stack([v, w], axis=-1)

    def _check_sequence(self, sequence: object) -> tuple[tuple[float, float, float], ...]:
        if not isinstance(sequence, (tuple, list)) or not sequence:
            raise ValueError(f"command.sequence must be a non-empty list of (duration, v_forward, yaw_rate), "
                             f"got {sequence!r}")
        rows = []
        for i, row in enumerate(sequence):
            if not isinstance(row, (tuple, list, np.ndarray)) or len(row) != 3:
                raise ValueError(f"command.sequence[{i}] must be (duration s, v_forward m/s, yaw_rate rad/s), "
                                 f"got {row!r}")
            duration = row[0]
            if (not isinstance(duration, numbers.Real) or isinstance(duration, bool)
                    or not 0.0 < float(duration) < math.inf):
                raise ValueError(f"command.sequence[{i}] duration must be a number of seconds > 0, got {duration!r}")
            v, w = self.validate(row[1:], f"command.sequence[{i}]")
            rows.append((float(duration), float(v), float(w)))
        return tuple(rows)

    # ---- schedules --------------------------------------------------------------------------------
    def schedule(self, random: np.random.RandomState, duration: float) -> CommandSchedule:
        """The command schedule of an episode of ``duration`` seconds (``inf``: :data:`MAX_SEGMENTS`
        sampled segments), drawn from ``random`` (nothing is drawn for ``fixed`` and ``sequence``)."""
        if self.fixed is not None:
            value = np.asarray(self.fixed)
            return CommandSchedule(np.zeros(2), np.stack([value, value]))
        if self.sequence is not None:
            segments = [(d, np.array([v, w])) for d, v, w in self.sequence]
        else:
            segments, elapsed = [], 0.0
            while elapsed < duration and len(segments) < MAX_SEGMENTS:
                length = float(random.uniform(*self.segment_duration))
                segments.append((length, self._sample_command(random)))
                elapsed += length
        times, values, start = [0.0], [segments[0][1]], 0.0
        for (length, _), (_, command) in zip(segments[:-1], segments[1:], strict=True):
            start += length
            times += [start, start + self.ramp_duration]
            values += [values[-1], command]
        if len(times) == 1:
            times.append(0.0)
            values.append(values[0])
        return CommandSchedule(np.asarray(times), np.stack(values))

    def max_knots(self, duration: float) -> int:
        """An upper bound of the knots of :meth:`schedule` for an episode of ``duration`` seconds."""
        if self.fixed is not None:
            return 2
        if self.sequence is not None:
            return max(2, 2 * len(self.sequence) - 1)
        segments = MAX_SEGMENTS if math.isinf(duration) else min(MAX_SEGMENTS,
                                                                  math.ceil(duration / self.segment_duration[0]) + 1)
        return max(2, 2 * segments - 1)

    def _sample_command(self, random: np.random.RandomState) -> np.ndarray:
        (v_lo, v_hi), (w_lo, w_hi) = self.forward_range, self.yaw_rate_range
        u = random.uniform()
        v, w = random.uniform(v_lo, v_hi), random.uniform(w_lo, w_hi)
        zero_speed, zero_yaw = v_lo == 0.0, w_lo <= 0.0 <= w_hi

        def below_cap(rate: float) -> float:  # the same draw, rescaled into [v_lo, the envelope's cap at rate]
            if not self.envelope or v_hi == v_lo:
                return v
            return v_lo + (v - v_lo) * (float(self.max_forward_speed(rate)) - v_lo) / (v_hi - v_lo)

        if zero_speed and u < self.p_stand:
            return np.array([0.0, 0.0]) if zero_yaw else np.array([0.0, w])
        u -= self.p_stand
        if zero_speed and u < self.p_turn_in_place:
            return np.array([0.0, w])
        u -= self.p_turn_in_place
        if zero_yaw and u < self.p_straight:
            return np.array([below_cap(0.0), 0.0])
        return np.array([below_cap(w), w])


# ---- frames: one implementation of the heading-frame quantities (numpy, any leading shape) ---------
# written with +, *, / and sqrt only (correctly rounded everywhere), so that a batch and one robot give
# bit-identical numbers
def heading_vector(quat: np.ndarray) -> np.ndarray:
    """Unit heading ``[..., 2]``: the base x axis projected on the ground, from w-first quaternions
    ``[..., 4]`` (body to world); (1, 0) where the x axis is vertical."""
    w, x, y, z = np.moveaxis(np.asarray(quat), -1, 0)
    hx, hy = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)
    norm = np.sqrt(hx * hx + hy * hy)
    flat = norm == 0.0
    norm = np.where(flat, 1.0, norm)
    return np.stack([np.where(flat, 1.0, hx / norm), hy / norm], axis=-1)


def heading_yaw(quat: np.ndarray) -> np.ndarray:
    """Yaw ψ (rad) of the heading (:func:`heading_vector`); the numpy twin of
    ``meped_rl.kinematics.frames.yaw``."""
    h = heading_vector(quat)
    return np.arctan2(h[..., 1], h[..., 0])


def forward_speed(lin_vel: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Velocity along the heading ``[...]`` (m/s) of world-frame base velocities ``lin_vel [..., >=2]``."""
    h = heading_vector(quat)
    return lin_vel[..., 0] * h[..., 0] + lin_vel[..., 1] * h[..., 1]


def yaw_rate(body_ang_vel: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """Angular velocity about world z ``[...]`` (rad/s) of body-frame angular velocities ``[..., 3]``
    (MuJoCo's free-joint ``qvel[3:6]``): the third row of the body-to-world rotation times them."""
    w, x, y, z = np.moveaxis(np.asarray(quat), -1, 0)
    wx, wy, wz = np.moveaxis(np.asarray(body_ang_vel), -1, 0)
    return 2.0 * (x * z - w * y) * wx + 2.0 * (y * z + w * x) * wy + (1.0 - 2.0 * (x * x + y * y)) * wz

