"""Python model of the Arduino firmware (``firmware/meped_servo_bridge``): the specification of its
behaviour, tested here and checked byte for byte against the compiled C core.

States (``BridgeState``):

- ``BOOT``: after power-up, no valid frame yet. The servo outputs are off (no pulses: the servos
  are limp rather than jumping to an arbitrary pose).
- ``RUN``: a valid command frame was accepted less than ``WATCHDOG_MS`` = 200 ms ago. Each accepted
  frame's angles, clamped to the joint ranges, become the servo targets.
- ``HOLD``: no frame was accepted for ``WATCHDOG_MS`` (link lost, host stalled, only stale or
  corrupt frames). The servos keep the last targets (hold position): the robot stops moving
  instead of acting on old commands. Entered when ``now - last_accept >= WATCHDOG_MS``.

Transitions on a frame with a valid version byte and CRC (see ``protocol`` for the wire format):

- in ``BOOT``: accepted whatever its sequence number, which becomes the reference; ack ``RESYNC``;
  state -> ``RUN`` (the servo pulses start).
- in ``HOLD``: accepted (ack ``RESYNC``, state -> ``RUN``) only when its sequence number is newer
  than the last accepted one; an older or repeated one is ignored (ack ``STALE``): a frame that
  was delayed or replayed never becomes the target after the hold. A restarted host, whose
  numbering began again, reads the reference in the ``STALE`` ack and continues after it.
- in ``RUN``: accepted (ack ``ACCEPTED``) when its sequence number is newer than the last accepted
  one, otherwise ignored (ack ``STALE``; it does not feed the watchdog).

Every ack carries the reference (the last accepted sequence number). Frames with a bad version
byte or CRC (including protocol-version-1 frames) are discarded without an ack. Time is the
Arduino's ``millis()``: an unsigned 32-bit millisecond counter, compared by unsigned subtraction so
that its wrap after 49.7 days is harmless.

What ordering cannot catch: frames the host wrote but that reached the Arduino late (held in a USB
buffer while the host stalled) are newer than the last accepted one and are applied; the watchdog
bounds how long the robot acts on the last accepted frame, not the age of the next one.
"""

from __future__ import annotations

import enum
import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from meped_rl.bridge.protocol import (
    ANGLE_SCALE,
    COMMAND_LEN,
    COMMAND_START,
    ECHO_NONE,
    MEGA_FIELDS,
    MOTION_PROTOCOL_VERSION,
    MOTION_START,
    AckStatus,
    FrameParser,
    check_command_limits,
    check_motion_values,
    clamp_fixed,
    decode_command,
    decode_motion,
    encode_ack,
    encode_motion_ack,
    fixed_to_angles,
    motion_frame_len,
    ranges_to_fixed,
    sensor_layout,
    seq_newer,
)
from meped_rl.command_limits import STAND_SPEED, STAND_YAW_RATE

WATCHDOG_MS = 200
STEP_MIN_MS = 15  # the DNN-CPG firmware's step schedule (motion_core.h: MOTION_STEP_MIN_MS, MOTION_STEP_MAX_MS)
STEP_MAX_MS = 25
_U32 = 0xFFFFFFFF


#: The stance gate's weights of the network's targets: Q16 (``STANCE_WEIGHT_ONE`` is 1).
STANCE_WEIGHT_BITS = 16
STANCE_WEIGHT_ONE = 1 << STANCE_WEIGHT_BITS


@dataclass(frozen=True)
class StanceGateSpec:
    """The DNN-CPG firmware's stance gate (``motion_core.c``, ``motion_apply``): ``meped_rl.modules.stance.StanceGate``
    in integer arithmetic, on the policy's targets in 1e-4 rad counts, with the stand pose every target 0.

    The blend ``b`` moves by ``dt / T_blend = 1 / steps`` a step, so it is ``k / steps`` with an integer ``k`` in
    ``[0, steps]`` (the gate's state): up while the command stands, down otherwise, and at a (re)start's step ``steps``
    if the command stands, else 0. With ``s = 3 b^2 - 2 b^3 = k^2 (3 N - 2 k) / N^3`` (N = ``steps``) a target ``a``
    becomes ``(a w_k + 2^15) >> 16``, ``w_k = round((1 - s) 2^16)`` (:meth:`weights`; round half up, floor shift):
    within 0.75 count of ``(1 - s) a`` (the weight's rounding 0.25 at ``|a| <= 2^15``, the result's 0.5), exactly
    ``a`` at ``k = 0`` (the network's targets untouched) and exactly 0 at ``k = N`` (the pose). A command stands when
    ``|v| < stand_speed`` and ``|w| < stand_yaw_rate``, compared in float32 as the torch gate compares its float32
    command.

    Args:
        v_at, w_at: the indices of ``v_forward`` and ``yaw_rate`` in the command.
        stand_speed, stand_yaw_rate: the thresholds (m/s, rad/s), held as float32.
        steps: N, control steps of a full blend (``T_blend / dt``).
    """

    v_at: int
    w_at: int
    stand_speed: float
    stand_yaw_rate: float
    steps: int

    def __post_init__(self) -> None:
        if not (_is_int(self.steps) and 1 <= self.steps <= 255):
            raise ValueError(f"steps must be an integer in [1, 255] (the firmware holds k in a byte), got "
                             f"{self.steps!r}")  # fmt: skip
        indices = _is_int(self.v_at) and _is_int(self.w_at) and min(self.v_at, self.w_at) >= 0
        if not indices or self.v_at == self.w_at:
            raise ValueError(f"v_at and w_at must be two different command indices, got {self.v_at!r}, {self.w_at!r}")
        for name in ("stand_speed", "stand_yaw_rate"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and not isinstance(value, bool) and 0 < float(value) < 1e4):
                raise ValueError(f"{name} must be a number in (0, 1e4), got {value!r}")
            object.__setattr__(self, name, float(np.float32(value)))

    @classmethod
    def for_command(cls, command_layout: Sequence[dict[str, Any]], dt: float, blend_time: float,
                    stand_speed: float = STAND_SPEED, stand_yaw_rate: float = STAND_YAW_RATE) -> StanceGateSpec | None:
        """The gate of a policy whose command has the layout ``command_layout`` (fields ``name``, ``size``) at the
        control period ``dt`` (s), blending over ``blend_time`` (s); None when the layout has no one-value
        ``v_forward`` and ``yaw_rate`` fields (nothing to tell a standing command by: the firmware has no gate).
        ``ValueError`` unless ``blend_time`` is a whole number of control steps (within 1e-6 of one)."""
        at, offsets = 0, {}
        for f in command_layout:
            offsets[f["name"]] = (at, int(f["size"]))
            at += int(f["size"])
        if offsets.get("v_forward", (0, 0))[1] != 1 or offsets.get("yaw_rate", (0, 0))[1] != 1:
            return None
        steps = round(blend_time / dt)
        if steps < 1 or abs(steps * dt - blend_time) > 1e-6 * blend_time:
            raise ValueError(f"the stance gate's blend time {blend_time!r} s is not a whole number of control steps "
                             f"of {dt!r} s")  # fmt: skip
        return cls(offsets["v_forward"][0], offsets["yaw_rate"][0], stand_speed, stand_yaw_rate, int(steps))

    def weights(self) -> np.ndarray:
        """``[steps + 1]`` int64: ``w_k = round((1 - s_k) 2^16)`` for ``k = 0 .. steps`` (``w_0 = 2^16``), in exact
        integer arithmetic (half up)."""
        n = self.steps
        k = np.arange(n + 1, dtype=np.int64)
        num = n**3 - k * k * (3 * n - 2 * k)  # (1 - s_k) n^3
        return (2 * STANCE_WEIGHT_ONE * num + n**3) // (2 * n**3)

    def standing(self, command: np.ndarray) -> bool:
        """Whether ``command`` stands (its float32 ``|v|`` and ``|w|`` below the float32 thresholds)."""
        c = np.asarray(command, dtype=np.float32)
        return bool(abs(c[self.v_at]) < np.float32(self.stand_speed)
                    and abs(c[self.w_at]) < np.float32(self.stand_yaw_rate))  # fmt: skip

    def next_k(self, k: int, command: np.ndarray, restart: bool) -> int:
        """The blend's ``k`` at a step on ``command`` after ``k``; at a (re)start's step ``steps`` or 0."""
        up = self.standing(command)
        if restart:
            return self.steps if up else 0
        return min(k + 1, self.steps) if up else max(k - 1, 0)

    def gate(self, targets_q: np.ndarray, k: int) -> np.ndarray:
        """``targets_q`` (1e-4 rad counts) blended at ``k`` into the pose (class docstring), int16."""
        a = np.asarray(targets_q, dtype=np.int64)
        if k == 0:
            return a.astype(np.int16)
        w = int(self.weights()[k])
        return ((a * w + STANCE_WEIGHT_ONE // 2) >> STANCE_WEIGHT_BITS).astype(np.int16)


class BridgeState(enum.IntEnum):
    """Firmware state (same numbering as ``bridge_core.h``)."""

    BOOT = 0
    RUN = 1
    HOLD = 2


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)


class FirmwareModel:
    """The firmware's state machine. ``feed(data, now_ms)`` processes received bytes at time
    ``now_ms`` and returns the ack frames to send; ``tick(now_ms)`` only runs the watchdog.

    Args:
        ranges: joint ranges ``[8, 2]`` (rad, ``ACTUATOR_NAMES`` order) compiled into the firmware.
        watchdog_ms: the watchdog period (200 ms on the robot).
    """

    def __init__(self, ranges: np.ndarray, watchdog_ms: int = WATCHDOG_MS) -> None:
        if not _is_int(watchdog_ms) or watchdog_ms <= 0:
            raise ValueError(f"watchdog_ms must be a positive integer (ms), got {watchdog_ms!r}")
        self.ranges_q = ranges_to_fixed(ranges)
        self.watchdog_ms = int(watchdog_ms)
        self.parser = FrameParser(COMMAND_START, COMMAND_LEN)
        self.state = BridgeState.BOOT
        self.targets_q = np.zeros(8, dtype=np.int16)
        self.last_seq = 0
        self.last_accept_ms = 0
        self.accepted = 0
        self.stale = 0

    @property
    def targets(self) -> np.ndarray:
        """Current servo targets in radians (meaningful once ``servos_enabled``)."""
        return fixed_to_angles(self.targets_q)

    @property
    def servos_enabled(self) -> bool:
        """Whether servo pulses are being generated (False only before the first valid frame)."""
        return self.state != BridgeState.BOOT

    def feed(self, data: bytes, now_ms: int) -> list[bytes]:
        """Process ``data`` received at ``now_ms``; return the ack frames, in order. ``ValueError`` unless
        ``data`` is bytes and ``now_ms`` an integer (the firmware's ``millis()``)."""
        if not isinstance(data, bytes | bytearray | memoryview):
            raise ValueError(f"feed: data must be the bytes received, got {type(data).__name__}")
        if not _is_int(now_ms):
            raise ValueError(f"feed: now_ms must be an integer (millis()), got {now_ms!r}")
        now_ms &= _U32
        acks = [self._on_frame(frame, now_ms) for frame in self.parser.feed(data)]
        self.tick(now_ms)
        return [a for a in acks if a is not None]

    def tick(self, now_ms: int) -> None:
        """Watchdog: RUN -> HOLD once no frame was accepted for ``watchdog_ms``."""
        if self.state == BridgeState.RUN and ((now_ms - self.last_accept_ms) & _U32) >= self.watchdog_ms:
            self.state = BridgeState.HOLD

    def _sequence(self, seq: int, now_ms: int) -> AckStatus:
        """The state rules for a valid frame (module docstring): its ack status, the state updated."""
        # The watchdog is checked before each frame too, as the firmware's loop() does per byte.
        self.tick(now_ms)
        if self.state != BridgeState.BOOT and not seq_newer(seq, self.last_seq):
            self.stale += 1
            return AckStatus.STALE
        status = AckStatus.ACCEPTED if self.state == BridgeState.RUN else AckStatus.RESYNC
        self.last_seq = seq
        self.last_accept_ms = now_ms
        self.state = BridgeState.RUN
        self.accepted += 1
        return status

    def _on_frame(self, raw: bytes, now_ms: int) -> bytes | None:
        """The ack of a frame whose version byte and CRC are valid (None: dropped without an ack)."""
        frame = decode_command(raw)
        status = self._sequence(frame.seq, now_ms)
        if status == AckStatus.STALE:
            return encode_ack(frame.seq, status, 0, self.last_seq)
        self.targets_q, mask = clamp_fixed(np.asarray(frame.angles_q), self.ranges_q)
        return encode_ack(frame.seq, status, mask, self.last_seq)


class MotionFirmwareModel(FirmwareModel):
    """The firmware of ``firmware/meped_dnn_cpg``: the host sends only motion frames (the command and
    its sensor readings, ``protocol.encode_motion``) and the Mega runs the DNN-CPG at the control
    period and drives the servos. Same states, sequence rules, acks and watchdog as the joint-target
    bridge; what changes:

    - an accepted frame's command and sensors become the policy's inputs (ack clamp mask 0);
    - a RESYNC (the first frame after boot or after a hold) restarts the policy: ``restarts`` counts
      them, the oscillators start again and ``joint_pos_delta`` is 0 at the first step;
    - in RUN, the host's frames pace the policy: a step is due (``step_due``) at the first ``tick`` after a
      (re)start; when a frame was accepted since the last step and ``step_min_ms`` have passed since that step
      (a frame's step follows it at once when the host sends one every control period, whatever the phase of
      the two clocks); and ``step_max_ms`` after the last step when no frame came (on the last frame's values,
      until the watchdog holds). The step reads ``observation()`` (``joint_pos`` = the current targets,
      ``joint_pos_delta`` = their change over the last step, the other fields from the last frame, in
      the policy's observation layout) and its targets go through ``apply``: the stance gate (``stance``, a
      :class:`StanceGateSpec`: on the step's command, the last accepted frame's, blended into the stand pose while
      it stands), then clamped to the ranges;
    - in HOLD no step runs: the servos keep the last targets, as with the joint-target bridge. Before
      the first frame the targets are 0 (the neutral pose) and the outputs off;
    - the link is the motion link's protocol version 3 (``protocol.MOTION_PROTOCOL_VERSION``): frames of
      another version are discarded as corrupt ones are; every ack is ``encode_motion_ack`` with the last
      HC-SR04 echo (``echo_us``: the Mega's last measurement, ``ECHO_NONE`` before the first or after one that
      timed out; set it as the sensor would, ``measure_echo``);
    - a frame whose version byte and CRC are valid but whose values must not reach the policy
      (``protocol.check_motion_values``: a value not finite or beyond ``MOTION_VALUE_MAX``, a command
      value outside ``command_limits``) is dropped as a corrupt frame is: no ack, its sequence number
      not taken as the reference, the watchdog not fed, the command and sensors unchanged.
      ``rejected`` counts them, ``last_rejection`` says why the last one was. A host that keeps
      sending such frames gets no acks and the robot holds after the watchdog period.

    Args:
        ranges: joint ranges ``[8, 2]`` (rad) compiled into the firmware.
        obs_layout: the policy's observation layout (with ``joint_pos`` and ``joint_pos_delta``).
        motion_dim: the command's width M.
        watchdog_ms: the watchdog (ms).
        step_min_ms, step_max_ms: the step schedule's bounds (ms; ``motion_core.h``'s ``MOTION_STEP_MIN_MS`` and
            ``MOTION_STEP_MAX_MS``: a quarter of the 20 ms control period either side of it).
        command_limits: ``[M, 2]`` low and high of each command value, the export's command ranges
            (``dnn_cpg_model.h``: ``DNN_CPG_CMD_LOW_INIT`` / ``DNN_CPG_CMD_HIGH_INIT``); None: each
            value within +-``MOTION_VALUE_MAX``.
        stance: the stance gate the firmware was built with (its export's ``dnn_cpg_model.h``:
            ``meped_rl.export.c.host.HostPolicy.stance``); None: none (a command without ``v_forward`` and
            ``yaw_rate``), the policy's targets go to the servos as they are.
    """

    def __init__(self, ranges: np.ndarray, obs_layout: list[dict], motion_dim: int,
                 watchdog_ms: int = WATCHDOG_MS, step_min_ms: int = STEP_MIN_MS, step_max_ms: int = STEP_MAX_MS,
                 command_limits: np.ndarray | None = None, stance: StanceGateSpec | None = None) -> None:  # fmt: skip
        super().__init__(ranges, watchdog_ms)
        if not (_is_int(step_min_ms) and _is_int(step_max_ms) and 0 < step_min_ms <= step_max_ms):
            raise ValueError(f"step_min_ms and step_max_ms must be integers (ms) with 0 < step_min_ms <= step_max_ms, "
                             f"got {step_min_ms!r}, {step_max_ms!r}")
        names = [f["name"] for f in obs_layout]
        missing = [n for n in MEGA_FIELDS if n not in names]
        if missing:
            raise ValueError(f"the observation layout lacks {missing}: the Mega computes them from its targets")
        self.obs_layout, self.motion_dim = obs_layout, int(motion_dim)
        self.step_min_ms, self.step_max_ms = int(step_min_ms), int(step_max_ms)
        self.sensor_dim = sum(int(f["size"]) for f in sensor_layout(obs_layout))
        self.sensor_names = [f["name"] if int(f["size"]) == 1 else f"{f['name']}[{i}]"
                             for f in sensor_layout(obs_layout) for i in range(int(f["size"]))]  # fmt: skip
        self.command_limits = None if command_limits is None else check_command_limits(command_limits, self.motion_dim)
        if stance is not None and not (isinstance(stance, StanceGateSpec) and max(stance.v_at, stance.w_at)
                                       < self.motion_dim):  # fmt: skip
            raise ValueError(f"stance must be None or a StanceGateSpec within the command's {self.motion_dim} values, "
                             f"got {stance!r}")  # fmt: skip
        self.stance = stance
        self.stance_k = 0  # the gate's blend, k / stance.steps
        self.rejected = 0
        self.last_rejection: str | None = None
        self.parser = FrameParser(MOTION_START, motion_frame_len(self.motion_dim, self.sensor_dim),
                                  MOTION_PROTOCOL_VERSION)  # fmt: skip
        self.echo_us = ECHO_NONE
        self.command = np.zeros(self.motion_dim, dtype=np.float32)
        self.sensors = np.zeros(self.sensor_dim, dtype=np.float32)
        self.prev_targets_q = self.targets_q.copy()
        self.last_step_ms = 0
        self.fresh = False  # a (re)start happened: the next step restarts the policy
        self.pending = False  # a frame was accepted since the last step
        self.restarts = 0
        self.steps = 0

    def _on_frame(self, raw: bytes, now_ms: int) -> bytes | None:
        frame = decode_motion(raw, self.motion_dim, self.sensor_dim)
        problem = check_motion_values(frame.command, frame.sensors, self.command_limits, self.sensor_names)
        if problem:
            self.rejected += 1
            self.last_rejection = f"motion frame {frame.seq} dropped: {problem}"
            return None
        status = self._sequence(frame.seq, now_ms)
        if status != AckStatus.STALE:
            self.command, self.sensors = frame.command, frame.sensors
            self.pending = True
            if status == AckStatus.RESYNC:
                self.fresh = True
                self.restarts += 1
        return encode_motion_ack(frame.seq, status, self.last_seq, self.echo_us)

    def measure_echo(self, echo_us: int | None) -> None:
        """The HC-SR04 measured an echo of ``echo_us`` microseconds (None: none within
        ``protocol.ECHO_TIMEOUT_US``): the acks from now on carry it."""
        if echo_us is None:
            self.echo_us = ECHO_NONE
            return
        if isinstance(echo_us, bool) or not isinstance(echo_us, numbers.Integral) or not 0 <= echo_us < ECHO_NONE:
            raise ValueError(f"echo_us must be None or an integer in [0, {ECHO_NONE - 1}] (us), got {echo_us!r}")
        self.echo_us = int(echo_us)

    def step_due(self, now_ms: int) -> bool:
        """Whether the policy steps now (call after ``tick``): RUN, and a (re)start, a frame accepted since the last
        step and ``step_min_ms`` since it, or ``step_max_ms`` since it."""
        if self.state != BridgeState.RUN:
            return False
        since = ((now_ms & _U32) - self.last_step_ms) & _U32
        return self.fresh or (self.pending and since >= self.step_min_ms) or since >= self.step_max_ms

    @property
    def restart_next(self) -> bool:
        """Whether the next step restarts the policy: a RESYNC frame came since the last step, or no step can run
        before one does (BOOT, HOLD)."""
        return self.fresh or self.state != BridgeState.RUN

    def observation(self) -> np.ndarray:
        """The policy's observation vector (float32, layout order) for the next step: ``joint_pos_delta`` is 0
        when it restarts the policy (:attr:`restart_next`)."""
        # float32 counts times float32 1e-4, as motion_core.c computes them (a multiply: the AVR divides 4x slower)
        scale = np.float32(1.0 / ANGLE_SCALE)
        joint = self.targets_q.astype(np.float32) * scale
        delta = np.zeros_like(joint) if self.restart_next else joint - self.prev_targets_q.astype(np.float32) * scale
        parts, k = [], 0
        for f in self.obs_layout:
            n = int(f["size"])
            if f["name"] == "joint_pos":
                parts.append(joint)
            elif f["name"] == "joint_pos_delta":
                parts.append(delta)
            else:
                parts.append(self.sensors[k : k + n])
                k += n
        return np.concatenate(parts).astype(np.float32)

    def apply(self, targets_q: np.ndarray, now_ms: int) -> int:
        """The policy's targets of the step (1e-4 rad counts) through the stance gate (``stance``: its blend
        stepped on the step's command, restarted where the step restarts the policy) become the servo targets,
        clamped; returns the clamp mask."""
        self.prev_targets_q = self.targets_q.copy()
        targets_q = np.asarray(targets_q)
        if self.stance is not None:
            self.stance_k = self.stance.next_k(self.stance_k, self.command, self.restart_next)
            targets_q = self.stance.gate(targets_q, self.stance_k)
        self.targets_q, mask = clamp_fixed(targets_q, self.ranges_q)
        self.last_step_ms = now_ms & _U32
        self.fresh = False
        self.pending = False
        self.steps += 1
        return mask
