"""Binary frames between the policy computer and the MePed's Arduino Mega (the serial bridge).

Only the standard library and numpy are imported here: the runner on the robot imports this module
with nothing but torch and numpy installed. The joint ranges are passed in (the deploy artefact
carries them in its metadata; ``meped_rl.assets.actuator_ranges`` is their source), never read from
the MJCF here.

Wire format, protocol version 2 (``PROTOCOL_VERSION``; all multi-byte fields little-endian; the
firmware in ``firmware/meped_servo_bridge/bridge_core.c`` implements the same, byte for byte):

Command frame, host -> Arduino, ``COMMAND_LEN`` = 24 bytes::

    offset size field
    0      1    start byte 0xA5 (COMMAND_START)
    1      1    protocol version, 2
    2      2    sequence number, uint16, +1 per frame, wraps 65535 -> 0
    4      16   8 joint angles, int16 fixed point in units of 1e-4 rad (ANGLE_SCALE = 10000
                counts per rad, so +-3.2767 rad is representable), in ACTUATOR_NAMES order:
                FR_hip, FR_knee, BR_hip, BR_knee, FL_hip, FL_knee, BL_hip, BL_knee
    20     4    CRC-32 (ISO-HDLC, as zlib.crc32: reflected poly 0xEDB88320, init and final xor
                0xFFFFFFFF) over bytes 1..19

Acknowledgement frame, Arduino -> host, ``ACK_LEN`` = 12 bytes::

    0      1    start byte 0x5A (ACK_START)
    1      1    protocol version, 2
    2      2    sequence number of the command frame answered
    4      1    status (AckStatus): 0 accepted, 1 accepted and servos (re)started, 2 rejected as stale
    5      1    clamp mask: bit j set when angle j was outside its joint range and was clamped
    6      2    reference: sequence number of the last frame the Arduino accepted (after this one)
    8      4    CRC-32 over bytes 1..7

Receiving (both ends, ``FrameParser``): bytes are scanned for the start byte; a start byte not
followed by the version byte is dropped at once; once a whole frame is buffered its CRC is checked.
A bad CRC (corrupt data, a truncated frame completed by the bytes of the next one, a stray start
byte) discards only the start byte and the scan resumes one byte later, so a good frame that follows
garbage is never lost. Frames with a bad CRC are never acknowledged (their sequence number cannot be
trusted).

False accepts. A run of line noise is taken for a frame only when a start byte is followed by the
version byte and a matching CRC-32: for noise bytes that are uniform (or rich in 0xA5, which makes
the version byte rarer still) that is at most 2^-8 * 2^-32 = 2^-40 (9.1e-13) per start byte: even
if each of the 11520 bytes/s of a 115200-baud line began a candidate frame, one false frame in
3.0 years (version 1, with
a CRC-16 and no version byte, accepted one per 2^16 start bytes: every 6 s). ``tests/test_protocol.py``
measures the parts on simulated noise and ``benchmarks/serial_false_accept.py`` prints the figures.

The motion link of the DNN-CPG firmware (``encode_motion``, ``encode_motion_ack``) is at its own version 3
(``MOTION_PROTOCOL_VERSION``): its ack carries the HC-SR04's echo.

Protocol version 1 (21-byte command and 7-byte ack frames with a CRC-16) is not spoken: the firmware
never acts on a v1 frame (its second byte is not the version byte, so it is discarded), and
``decode_command`` / ``decode_ack`` and ``SerialBridge`` recognise a v1 frame and raise
``ProtocolVersionError`` saying that host and firmware speak different versions.

Sequence numbers are compared in 16-bit serial-number arithmetic (RFC 1982): ``seq`` is newer than
``last`` when ``(seq - last) mod 65536`` lies in 1..32767. A frame that is not newer than the last
accepted one (duplicate, reordered, replayed) is acknowledged with ``AckStatus.STALE`` and ignored,
also while the watchdog holds position (see ``firmware_model``); only after power-up is any
sequence number accepted. A restarted host learns the Arduino's reference from the ``STALE`` ack and
continues after it (``SerialBridge``).

Angles: the host refuses non-finite angles and angles that do not fit the fixed-point range
(``ValueError``); with ``ranges`` given (finite, low <= high, else ``ValueError``) it clamps to them
before encoding. The Arduino clamps every received angle to its own compiled-in joint ranges and
reports which it clamped in the ack.
"""

from __future__ import annotations

import binascii
import enum
import math
import numbers
import struct
import zlib
from dataclasses import dataclass

import numpy as np

PROTOCOL_VERSION = 2
COMMAND_START = 0xA5
ACK_START = 0x5A
N_JOINTS = 8
ANGLE_SCALE = 10_000  # fixed-point counts per radian (1e-4 rad resolution, below the SG90's ~2e-3 rad)
INT16_MIN, INT16_MAX = -32768, 32767
SEQ_MODULUS = 1 << 16

_COMMAND_BODY = struct.Struct("<BH8h")  # version, seq, 8 angles
_ACK_BODY = struct.Struct("<BHBBH")  # version, seq, status, clamp mask, reference seq
_CRC = struct.Struct("<I")
COMMAND_LEN = 1 + _COMMAND_BODY.size + _CRC.size  # 24
ACK_LEN = 1 + _ACK_BODY.size + _CRC.size  # 12
V1_COMMAND_LEN, V1_ACK_LEN = 21, 7  # protocol version 1: no version byte, CRC-16/CCITT-FALSE


class AckStatus(enum.IntEnum):
    """Status byte of an acknowledgement frame."""

    ACCEPTED = 0  # applied (possibly clamped, see the mask)
    RESYNC = 1  # applied, and the servos (re)started: the first frame after boot or after the watchdog
    STALE = 2  # not newer than the last accepted frame (the ack's reference): ignored


class FrameError(ValueError):
    """A byte string is not a valid frame; the message says which check failed."""


class ProtocolVersionError(FrameError):
    """A valid frame of another protocol version: host and firmware must be updated together."""


@dataclass(frozen=True)
class CommandFrame:
    """A decoded command frame: sequence number and the 8 angles in fixed-point counts."""

    seq: int
    angles_q: tuple[int, ...]

    @property
    def angles(self) -> np.ndarray:
        """The angles in radians, float64 ``[8]``."""
        return fixed_to_angles(np.asarray(self.angles_q))


@dataclass(frozen=True)
class AckFrame:
    """A decoded acknowledgement frame; ``reference`` is the Arduino's last accepted sequence number."""

    seq: int
    status: AckStatus
    clamped_mask: int
    reference: int = 0
    echo_us: int | None = None  # a motion ack's HC-SR04 echo (``encode_motion_ack``); None in a command ack

    @property
    def range_m(self) -> float | None:
        """A motion ack's ultrasonic range (m) from its echo (``echo_to_range``); None without an echo."""
        return None if self.echo_us is None else echo_to_range(self.echo_us)

    @property
    def clamped_joints(self) -> tuple[int, ...]:
        """Indices of the joints whose angle the Arduino clamped."""
        return tuple(j for j in range(N_JOINTS) if self.clamped_mask >> j & 1)


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (``zlib.crc32``); check value of ``b"123456789"`` is 0xCBF43926. The firmware
    computes the same bit by bit (``bridge_crc32``)."""
    return zlib.crc32(data)


def angles_to_fixed(angles: np.ndarray) -> np.ndarray:
    """Radians ``[8]`` -> int16 fixed-point counts (round to nearest).

    Raises ``ValueError`` for a wrong shape, non-finite values or values outside +-3.2767 rad.
    """
    a = np.asarray(angles, dtype=np.float64)
    if a.shape != (N_JOINTS,):
        raise ValueError(f"expected {N_JOINTS} joint angles (ACTUATOR_NAMES order), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"joint angles must be finite, got {a.tolist()}")
    q = np.rint(a * ANGLE_SCALE)
    if np.any(q < INT16_MIN) | np.any(q > INT16_MAX):
        bad = [j for j in range(N_JOINTS) if not INT16_MIN <= q[j] <= INT16_MAX]
        raise ValueError(
            f"joint angles {bad} = {a[bad].tolist()} rad do not fit the frame's fixed-point range "
            f"[{INT16_MIN / ANGLE_SCALE}, {INT16_MAX / ANGLE_SCALE}] rad"
        )
    return q.astype(np.int16)


def fixed_to_angles(q: np.ndarray) -> np.ndarray:
    """int16 fixed-point counts -> radians (float64)."""
    return np.asarray(q, dtype=np.float64) / ANGLE_SCALE


def check_ranges(ranges: np.ndarray) -> np.ndarray:
    """Joint ranges ``[8, 2]`` rad as float64; ``ValueError`` unless real numbers, finite with low <= high."""
    try:
        r = np.asarray(ranges, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"joint ranges must be numbers, shape ({N_JOINTS}, 2) [low, high] rad: {err}") from None
    if r.shape != (N_JOINTS, 2):
        raise ValueError(f"joint ranges must have shape ({N_JOINTS}, 2) [low, high] rad, got {r.shape}")
    bad = [j for j in range(N_JOINTS) if not (np.all(np.isfinite(r[j])) and r[j, 0] <= r[j, 1])]
    if bad:
        raise ValueError(f"joint ranges must be finite with low <= high; joints {bad} have {r[bad].tolist()}")
    return r


def ranges_to_fixed(ranges: np.ndarray) -> np.ndarray:
    """Joint ranges ``[8, 2]`` rad -> int16 counts ``[8, 2]``, rounded inwards so that a clamped
    angle lies inside the true range. ``ValueError`` as ``check_ranges``, or when a range is too
    narrow to hold a fixed-point value."""
    r = check_ranges(ranges)
    lo = np.ceil(r[:, 0] * ANGLE_SCALE - 1e-9)
    hi = np.floor(r[:, 1] * ANGLE_SCALE + 1e-9)
    q = np.clip(np.stack([lo, hi], axis=1), INT16_MIN, INT16_MAX)
    empty = [j for j in range(N_JOINTS) if q[j, 0] > q[j, 1]]
    if empty:
        raise ValueError(f"joint ranges {empty} = {r[empty].tolist()} rad hold no multiple of 1/{ANGLE_SCALE} rad")
    return q.astype(np.int16)


def clamp_fixed(angles_q: np.ndarray, ranges_q: np.ndarray) -> tuple[np.ndarray, int]:
    """Clamp fixed-point angles to fixed-point ranges; return (clamped, bit mask of clamped joints)."""
    q = np.asarray(angles_q, dtype=np.int32)
    clamped = np.clip(q, ranges_q[:, 0], ranges_q[:, 1])
    changed = clamped != q
    mask = int(np.sum(changed.astype(np.int64) << np.arange(N_JOINTS)))
    return clamped.astype(np.int16), mask


def seq_newer(seq: int, last: int) -> bool:
    """RFC 1982 serial-number order on 16 bits: True when ``seq`` comes after ``last``."""
    d = (seq - last) % SEQ_MODULUS
    return 0 < d < SEQ_MODULUS // 2


def _check_seq(seq: int, what: str = "sequence number") -> int:
    """``seq`` as an int; ``ValueError`` naming ``what`` unless it is an integer (bools and floats refused: 1.5
    would be sent as 1) in ``0 .. SEQ_MODULUS - 1``."""
    if not isinstance(seq, numbers.Integral) or isinstance(seq, bool | np.bool_) or not 0 <= seq < SEQ_MODULUS:
        raise ValueError(f"{what} must be an integer in [0, {SEQ_MODULUS - 1}], got {seq!r}")
    return int(seq)


def _framed(start: int, body: bytes) -> bytes:
    return bytes([start]) + body + _CRC.pack(crc32(body))


def encode_command(seq: int, angles: np.ndarray, ranges: np.ndarray | None = None) -> bytes:
    """Command frame for joint targets ``angles`` (rad, ``[8]``), clamped to ``ranges`` ``[8, 2]``
    first when given (``ValueError`` for ranges that are not finite with low <= high)."""
    a = np.asarray(angles, dtype=np.float64)
    if ranges is not None:
        r = check_ranges(ranges)
        if a.shape == (N_JOINTS,) and np.all(np.isfinite(a)):
            a = np.clip(a, r[:, 0], r[:, 1])
    q = angles_to_fixed(a)
    return _framed(COMMAND_START, _COMMAND_BODY.pack(PROTOCOL_VERSION, _check_seq(seq), *(int(v) for v in q)))


def is_v1_frame(frame: bytes, start: int, length: int) -> bool:
    """Whether ``frame`` is a valid protocol-version-1 frame of ``length`` bytes (start byte, body,
    CRC-16/CCITT-FALSE)."""
    if len(frame) != length or frame[0] != start:
        return False
    return int.from_bytes(frame[-2:], "little") == binascii.crc_hqx(bytes(frame[1:-2]), 0xFFFF)


def _v1_message(kind: str) -> str:
    return (
        f"{kind} frame is protocol version 1 (CRC-16, no version byte); this side speaks version "
        f"{PROTOCOL_VERSION}: flash firmware/meped_servo_bridge and update meped_rl on the host together"
    )


def _split(frame: bytes, start: int, length: int, v1_length: int, kind: str,
           version: int = PROTOCOL_VERSION) -> bytes:  # fmt: skip
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise FrameError(f"{kind} frame must be bytes (as read from the serial port), got {type(frame).__name__}")
    if is_v1_frame(frame, start, v1_length):
        raise ProtocolVersionError(_v1_message(kind))
    if len(frame) != length:
        raise FrameError(f"{kind} frame must be {length} bytes, got {len(frame)} (truncated or overlong)")
    if frame[0] != start:
        raise FrameError(f"{kind} frame must begin with start byte 0x{start:02X}, got 0x{frame[0]:02X}")
    body = bytes(frame[1 : -_CRC.size])
    (crc,) = _CRC.unpack(frame[-_CRC.size :])
    expected = crc32(body)
    if crc != expected:
        raise FrameError(f"{kind} frame CRC mismatch: frame says 0x{crc:08X}, body gives 0x{expected:08X}")
    if body[0] != version:
        raise ProtocolVersionError(
            f"{kind} frame has protocol version {body[0]}; this side speaks version {version}: host and firmware "
            "must be updated together"
        )
    return body


def decode_command(frame: bytes) -> CommandFrame:
    """Parse one command frame; ``FrameError`` on a wrong length, start byte or CRC,
    ``ProtocolVersionError`` for a frame of another protocol version."""
    _, seq, *angles = _COMMAND_BODY.unpack(_split(frame, COMMAND_START, COMMAND_LEN, V1_COMMAND_LEN, "command"))
    return CommandFrame(seq=seq, angles_q=tuple(angles))


def encode_ack(seq: int, status: AckStatus, clamped_mask: int = 0, reference: int = 0) -> bytes:
    """Acknowledgement frame (what the Arduino sends back)."""
    if not 0 <= clamped_mask < 1 << N_JOINTS:
        raise ValueError(f"clamp mask must fit {N_JOINTS} bits, got {clamped_mask}")
    body = _ACK_BODY.pack(
        PROTOCOL_VERSION, _check_seq(seq), int(AckStatus(status)), clamped_mask, _check_seq(reference, "reference")
    )
    return _framed(ACK_START, body)


def decode_ack(frame: bytes) -> AckFrame:
    """Parse one acknowledgement frame; ``FrameError`` on a wrong length, start byte, CRC or status,
    ``ProtocolVersionError`` for a frame of another protocol version."""
    _, seq, status, mask, ref = _ACK_BODY.unpack(_split(frame, ACK_START, ACK_LEN, V1_ACK_LEN, "ack"))
    try:
        st = AckStatus(status)
    except ValueError as e:
        raise FrameError(f"ack frame has unknown status {status}") from e
    return AckFrame(seq=seq, status=st, clamped_mask=mask, reference=ref)


def find_v1_ack(data: bytes, seq: int) -> bool:
    """Whether ``data`` (bytes received from the Arduino) holds a protocol-version-1 ack of ``seq``:
    the firmware on the board is the old one."""
    i = data.find(ACK_START)
    while 0 <= i <= len(data) - V1_ACK_LEN:
        cand = data[i : i + V1_ACK_LEN]
        if is_v1_frame(cand, ACK_START, V1_ACK_LEN) and int.from_bytes(cand[1:3], "little") == seq:
            return True
        i = data.find(ACK_START, i + 1)
    return False


class FrameParser:
    """Incremental byte-stream parser with resynchronisation (see the module docstring).

    ``feed(data)`` returns the complete frames (raw bytes, version byte and CRC checked) found so
    far; ``discarded`` counts the bytes thrown away while hunting for a valid frame.
    """

    def __init__(self, start: int, length: int, version: int = PROTOCOL_VERSION) -> None:
        self.start, self.length, self.version = start, length, version
        self._buf = bytearray()
        self.discarded = 0

    def feed(self, data: bytes) -> list[bytes]:
        self._buf.extend(data)
        frames: list[bytes] = []
        while True:
            i = self._buf.find(self.start)
            if i < 0:
                self.discarded += len(self._buf)
                self._buf.clear()
                return frames
            if i:
                self.discarded += i
                del self._buf[:i]
            if len(self._buf) < 2:
                return frames
            if self._buf[1] == self.version:
                if len(self._buf) < self.length:
                    return frames
                cand = bytes(self._buf[: self.length])
                (crc,) = _CRC.unpack(cand[-_CRC.size :])
                if crc == crc32(cand[1 : -_CRC.size]):
                    frames.append(cand)
                    del self._buf[: self.length]
                    continue
            self.discarded += 1
            del self._buf[:1]

    @property
    def pending(self) -> int:
        """Bytes buffered towards a frame not yet complete."""
        return len(self._buf)


# -- the motion-command frame (firmware/meped_dnn_cpg: the Mega runs the DNN-CPG itself) ------------------
MOTION_START = 0xA6
#: The motion link's protocol version (motion frames and their acks; the joint-target link stays at
#: ``PROTOCOL_VERSION``). Version 3 added the HC-SR04's echo to the ack (``encode_motion_ack``): a version-2
#: motion frame or ack is refused by a version-3 peer (no ack; ``ProtocolVersionError`` when decoded).
MOTION_PROTOCOL_VERSION = 3
_MOTION_ACK_BODY = struct.Struct("<BHBBHH")  # version, seq, status, 0, reference, echo (us)
MOTION_ACK_LEN = 1 + _MOTION_ACK_BODY.size + _CRC.size  # 14
#: The echo field when the HC-SR04 gave none (no reading yet, or no echo within ``ECHO_TIMEOUT_US``).
ECHO_NONE = 0xFFFF
ECHO_TIMEOUT_US = 30_000  # the firmware's wait for an echo: 5.1 m there and back, beyond the sensor's 4 m
#: The speed of sound the range is computed with (m/s, dry air at 20 degrees C): the HC-SR04's echo lasts
#: the sound's way there and back, 5831 us a metre.
SPEED_OF_SOUND = 343.0
#: The HC-SR04's resolution (its datasheet: 0.3 cm); the firmware times the echo to micros()'s 4 us (0.7 mm).
ECHO_RESOLUTION_M = 0.003


def echo_to_range(echo_us: int) -> float | None:
    """The range (m) an HC-SR04 echo of ``echo_us`` microseconds stands for; None for ``ECHO_NONE``."""
    if isinstance(echo_us, bool) or not isinstance(echo_us, numbers.Integral) or not 0 <= echo_us <= ECHO_NONE:
        raise ValueError(f"echo_us must be an integer in [0, {ECHO_NONE}], got {echo_us!r}")
    return None if echo_us == ECHO_NONE else echo_us * 1e-6 * SPEED_OF_SOUND / 2.0


def range_to_echo(range_m: float) -> int:
    """The HC-SR04 echo (us, rounded) of a target ``range_m`` metres away (the inverse of ``echo_to_range``);
    ``ValueError`` unless finite with 0 <= range_m and the echo within ``ECHO_TIMEOUT_US``."""
    r = float(range_m)
    us = r * 2.0 / SPEED_OF_SOUND * 1e6 if math.isfinite(r) else math.inf
    if not 0.0 <= us <= ECHO_TIMEOUT_US:
        raise ValueError(f"range_m must be finite in [0, {ECHO_TIMEOUT_US * 1e-6 * SPEED_OF_SOUND / 2:.3f}] m (an "
                         f"echo within {ECHO_TIMEOUT_US} us), got {range_m!r}")  # fmt: skip
    return int(round(us))


def encode_motion_ack(seq: int, status: AckStatus, reference: int = 0, echo_us: int = ECHO_NONE) -> bytes:
    """Acknowledgement of a motion frame (what the DNN-CPG firmware sends back), protocol version 3::

        offset size field
        0      1    start byte 0x5A (ACK_START)
        1      1    protocol version, 3 (MOTION_PROTOCOL_VERSION)
        2      2    sequence number of the motion frame answered
        4      1    status (AckStatus)
        5      1    0 (the command ack's clamp mask: the Mega clamps its own targets)
        6      2    reference: the last accepted sequence number
        8      2    the HC-SR04's last echo (us, uint16; ECHO_NONE: none), ``echo_to_range`` gives metres
        10     4    CRC-32 over bytes 1..9
    """
    echo_to_range(echo_us)
    body = _MOTION_ACK_BODY.pack(MOTION_PROTOCOL_VERSION, _check_seq(seq), int(AckStatus(status)), 0,
                                 _check_seq(reference, "reference"), int(echo_us))  # fmt: skip
    return _framed(ACK_START, body)


def decode_motion_ack(frame: bytes) -> AckFrame:
    """Parse one motion acknowledgement (``encode_motion_ack``); ``FrameError`` on a wrong length, start byte, CRC
    or status, ``ProtocolVersionError`` for a frame of another protocol version."""
    body = _split(frame, ACK_START, MOTION_ACK_LEN, -1, "motion ack", MOTION_PROTOCOL_VERSION)
    _, seq, status, mask, ref, echo = _MOTION_ACK_BODY.unpack(body)
    try:
        st = AckStatus(status)
    except ValueError as e:
        raise FrameError(f"motion ack frame has unknown status {status}") from e
    return AckFrame(seq=seq, status=st, clamped_mask=mask, reference=ref, echo_us=echo)
#: Observation fields the Mega computes itself from the joint targets it drives (the SG90s have no
#: position feedback): ``joint_pos`` = its current targets, ``joint_pos_delta`` = their change over the
#: last control step. Every other field of the policy's observation layout comes from the host.
MEGA_FIELDS: tuple[str, ...] = ("joint_pos", "joint_pos_delta")
MAX_MOTION_VALUES = 61  # the whole frame fits the firmware's 255-byte buffer
#: **[choose]** The largest magnitude of any value a motion frame may carry, and of any observation value
#: the C policy is given (``meped_rl.export.c.host``): above every reading of the MePed's sensors (joint
#: angles within +-3.2767 rad, a unit quaternion, +-2000 deg/s = 35 rad/s gyros, even a +-200 g = 1962 m/s^2
#: accelerometer, and the simulator's contact spikes), and far below float32 overflow; the C runtime's
#: fixed-point inputs saturate long before it. A value beyond is a fault or a forgery, not a reading. Command
#: values are held to their export's ranges (``check_motion_values``); this bound applies where none is known.
MOTION_VALUE_MAX = 1e4


def sensor_layout(obs_layout: list[dict]) -> list[dict]:
    """The observation fields the host sends in a motion frame, in layout order (all but ``MEGA_FIELDS``)."""
    return [f for f in obs_layout if f["name"] not in MEGA_FIELDS]


def motion_frame_len(motion_dim: int, sensor_dim: int) -> int:
    """Length of a motion frame: start, version, sequence number, the floats, CRC-32."""
    if motion_dim < 1 or sensor_dim < 0 or motion_dim + sensor_dim > MAX_MOTION_VALUES:
        raise ValueError(f"a motion frame carries 1..{MAX_MOTION_VALUES} values: command {motion_dim} + "
                         f"sensors {sensor_dim}")  # fmt: skip
    return 4 + 4 * (motion_dim + sensor_dim) + _CRC.size


@dataclass(frozen=True)
class MotionFrame:
    """A decoded motion frame: sequence number, the motion command and the host's sensor readings."""

    seq: int
    command: np.ndarray  # float32 [M]
    sensors: np.ndarray  # float32 [K]


def encode_motion(seq: int, command: np.ndarray, sensors: np.ndarray,
                  command_limits: np.ndarray | None = None) -> bytes:  # fmt: skip
    """Motion frame, host -> Arduino (protocol version 3, ``MOTION_PROTOCOL_VERSION``, firmware/meped_dnn_cpg)::

        offset   size  field
        0        1     start byte 0xA6 (MOTION_START)
        1        1     protocol version, 3
        2        2     sequence number, uint16 (as the command frame)
        4        4 M   the motion command, float32 little-endian, the policy's command layout
        4 + 4 M  4 K   the host's readings of the observation fields the Mega lacks (``sensor_layout``:
                       orientation, angular velocity, linear acceleration), float32
        end - 4  4     CRC-32 over bytes 1 .. end - 5

    M and K are the policy's (the firmware compiles them from the export's metadata); acks are
    ``encode_motion_ack``'s. ``ValueError`` (``check_motion_values``) for values the firmware would drop: not
    real numbers (booleans and complex numbers are refused, not cast), not finite, beyond
    ``MOTION_VALUE_MAX``, a command outside ``command_limits`` (``[M, 2]``, low and high of each
    value, when given), or more than ``MAX_MOTION_VALUES`` values.
    """
    cmd, sen = real_values(command, "command"), real_values(sensors, "sensors")
    motion_frame_len(len(cmd), len(sen))
    problem = check_motion_values(cmd, sen, command_limits)
    if problem:
        raise ValueError(f"motion frame refused: {problem}")
    values = np.concatenate([cmd, sen])
    body = struct.pack("<BH", MOTION_PROTOCOL_VERSION, _check_seq(seq)) + values.astype("<f4").tobytes()
    return _framed(MOTION_START, body)


def decode_motion(frame: bytes, motion_dim: int, sensor_dim: int) -> MotionFrame:
    """Parse one motion frame of a policy with ``motion_dim`` command and ``sensor_dim`` sensor values;
    ``FrameError`` on a wrong length, start byte or CRC, ``ProtocolVersionError`` for another version.
    The values are not judged here: ``check_motion_values`` says whether the firmware may act on them."""
    n = motion_frame_len(motion_dim, sensor_dim)
    body = _split(frame, MOTION_START, n, -1, "motion", MOTION_PROTOCOL_VERSION)
    _, seq = struct.unpack_from("<BH", body)
    values = np.frombuffer(body[3:], dtype="<f4").astype(np.float32)
    return MotionFrame(seq=seq, command=values[:motion_dim].copy(), sensors=values[motion_dim:].copy())


def real_values(values: object, name: str) -> np.ndarray:
    """``values`` flattened to float64, or ``ValueError`` naming ``name``: real numbers only (integer or
    floating dtypes; booleans, complex numbers, strings and objects are refused, not cast, also as
    elements of a list)."""
    if isinstance(values, (list, tuple)):
        flat = np.asarray(values, dtype=object).reshape(-1)
        odd = [i for i, v in enumerate(flat) if isinstance(v, (bool, np.bool_, complex, np.complexfloating))]
        if odd:
            raise ValueError(f"{name}[{odd[0]}] must be a real number, got {flat[odd[0]]!r}")
    try:
        a = np.asarray(values)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{name} must be real numbers, got {values!r}") from e
    if a.dtype.kind not in "fiu":
        raise ValueError(f"{name} must be real numbers (integer or floating), got dtype {a.dtype}")
    return a.astype(np.float64).reshape(-1)


def check_command_limits(limits: np.ndarray, motion_dim: int) -> np.ndarray:
    """Command limits ``[motion_dim, 2]`` (low, high of each command value) as float64; ``ValueError``
    unless finite, with low <= high and within ``MOTION_VALUE_MAX``."""
    r = real_values(limits, "command_limits")
    if r.size != 2 * motion_dim:
        raise ValueError(f"command_limits must be [{motion_dim}, 2] (low, high of each command value), "
                         f"got {np.shape(limits)}")  # fmt: skip
    r = r.reshape(motion_dim, 2)
    ok = np.all(np.isfinite(r), axis=1) & (-MOTION_VALUE_MAX <= r[:, 0]) & (r[:, 0] <= r[:, 1])
    bad = np.flatnonzero(~(ok & (r[:, 1] <= MOTION_VALUE_MAX))).tolist()
    if bad:
        raise ValueError(f"command_limits must be finite with -{MOTION_VALUE_MAX!r} <= low <= high <= "
                         f"{MOTION_VALUE_MAX!r}; command values {bad} have {r[bad].tolist()}")  # fmt: skip
    return r


def check_motion_values(command: np.ndarray, sensors: np.ndarray, command_limits: np.ndarray | None = None,
                        sensor_names: list[str] | None = None) -> str | None:  # fmt: skip
    """Why a motion frame's values must not reach the policy, or ``None`` when they may: the first value
    that is not finite, beyond ``MOTION_VALUE_MAX`` in magnitude, or (a command value) outside its
    ``command_limits`` row, compared as the float32 the frame carries (a limit is met exactly). The
    message names the value (``command[j]``, ``sensors[k]`` or ``sensor_names[k]``) and the bound,
    printed with ``repr``."""
    cmd = np.asarray(command, dtype=np.float64).reshape(-1)
    sen = np.asarray(sensors, dtype=np.float64).reshape(-1)
    named = [(f"command[{j}]", v) for j, v in enumerate(cmd)]
    named += [(sensor_names[k] if sensor_names else f"sensors[{k}]", v) for k, v in enumerate(sen)]
    for name, v in named:
        if not np.isfinite(v):
            return f"{name} = {float(v)!r} is not finite"
        if abs(v) > MOTION_VALUE_MAX:
            return f"{name} = {float(v)!r} is beyond +-{MOTION_VALUE_MAX!r} (MOTION_VALUE_MAX)"
    if command_limits is not None:
        r = check_command_limits(command_limits, len(cmd))
        c32, lo32, hi32 = cmd.astype(np.float32), r[:, 0].astype(np.float32), r[:, 1].astype(np.float32)
        for j in range(len(cmd)):
            if not lo32[j] <= c32[j] <= hi32[j]:
                return (f"command[{j}] = {float(cmd[j])!r} is outside its range [{float(r[j, 0])!r}, "
                        f"{float(r[j, 1])!r}]")  # fmt: skip
    return None
