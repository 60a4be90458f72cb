"""Binary frames between the policy computer and the MePed's Arduino Mega (the serial bridge).

Only the standard library and numpy are imported here: the runner on the robot imports this module
with nothing but torch and numpy installed. The joint ranges are passed in (the deploy artefact
carries them in its metadata; ``meped_rl.assets.actuator_ranges`` is their source), never read from
the MJCF here.

Wire format (all multi-byte fields little-endian; the firmware in
``firmware/meped_servo_bridge/bridge_core.c`` implements the same, byte for byte):

Command frame, host -> Arduino, ``COMMAND_LEN`` = 21 bytes::

    offset size field
    0      1    start byte 0xA5 (COMMAND_START)
    1      2    sequence number, uint16, +1 per frame, wraps 65535 -> 0
    3      16   8 joint angles, int16 fixed point in units of 1e-4 rad (ANGLE_SCALE = 10000
                counts per rad, so +-3.2767 rad is representable), in ACTUATOR_NAMES order:
                FR_hip, FR_knee, BR_hip, BR_knee, FL_hip, FL_knee, BL_hip, BL_knee
    19     2    CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over bytes 1..18

Acknowledgement frame, Arduino -> host, ``ACK_LEN`` = 7 bytes::

    0      1    start byte 0x5A (ACK_START)
    1      2    sequence number of the command frame answered
    3      1    status (AckStatus): 0 accepted, 1 accepted and sequence re-based, 2 rejected as stale
    4      1    clamp mask: bit j set when angle j was outside its joint range and was clamped
    5      2    CRC-16/CCITT-FALSE over bytes 1..4

Receiving (both ends, ``FrameParser``): bytes are scanned for the start byte; once a whole frame is
buffered its CRC is checked. A bad CRC (corrupt data, a truncated frame completed by the bytes of
the next one, a stray start byte) discards only the start byte and the scan resumes one byte later,
so a good frame that follows garbage is never lost. Frames with a bad CRC are never acknowledged
(their sequence number cannot be trusted).

Sequence numbers are compared in 16-bit serial-number arithmetic (RFC 1982): ``seq`` is newer than
``last`` when ``(seq - last) mod 65536`` lies in 1..32767. A frame that is not newer than the last
accepted one (duplicate, reordered, replayed) is acknowledged with ``AckStatus.STALE`` and ignored.
After power-up and after the watchdog fired (see ``firmware_model``) any sequence number is
accepted and becomes the new reference (``AckStatus.RESYNC``), so a restarted host can take over.

Angles: the host refuses non-finite angles and angles that do not fit the fixed-point range
(``ValueError``); with ``ranges`` given it clamps to them before encoding. The Arduino clamps every
received angle to its own compiled-in joint ranges and reports which it clamped in the ack.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np

COMMAND_START = 0xA5
ACK_START = 0x5A
N_JOINTS = 8
ANGLE_SCALE = 10_000  # fixed-point counts per radian (1e-4 rad resolution, below the SG90's ~2e-3 rad)
INT16_MIN, INT16_MAX = -32768, 32767
SEQ_MODULUS = 1 << 16

_COMMAND_BODY = struct.Struct("<H8h")  # seq, 8 angles
_ACK_BODY = struct.Struct("<HBB")  # seq, status, clamp mask
_CRC = struct.Struct("<H")
COMMAND_LEN = 1 + _COMMAND_BODY.size + _CRC.size  # 21
ACK_LEN = 1 + _ACK_BODY.size + _CRC.size  # 7


class AckStatus(enum.IntEnum):
    """Status byte of an acknowledgement frame."""

    ACCEPTED = 0  # applied (possibly clamped, see the mask)
    RESYNC = 1  # applied, and its sequence number became the new reference (after boot / watchdog)
    STALE = 2  # not newer than the last accepted frame: ignored


class FrameError(ValueError):
    """A byte string is not a valid frame; the message says which check failed."""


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
    """A decoded acknowledgement frame."""

    seq: int
    status: AckStatus
    clamped_mask: int

    @property
    def clamped_joints(self) -> tuple[int, ...]:
        """Indices of the joints whose angle the Arduino clamped."""
        return tuple(j for j in range(N_JOINTS) if self.clamped_mask >> j & 1)


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor); check value of
    ``b"123456789"`` is 0x29B1. Written bit by bit, exactly as the firmware computes it."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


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


def ranges_to_fixed(ranges: np.ndarray) -> np.ndarray:
    """Joint ranges ``[8, 2]`` rad -> int16 counts ``[8, 2]``, rounded inwards so that a clamped
    angle lies inside the true range. Raises ``ValueError`` on a bad shape or ``lo > hi``."""
    r = np.asarray(ranges, dtype=np.float64)
    if r.shape != (N_JOINTS, 2):
        raise ValueError(f"joint ranges must have shape ({N_JOINTS}, 2) [lo, hi] rad, got {r.shape}")
    if not np.all(np.isfinite(r)) or np.any(r[:, 0] > r[:, 1]):
        raise ValueError(f"joint ranges must be finite with lo <= hi, got {r.tolist()}")
    lo = np.ceil(r[:, 0] * ANGLE_SCALE - 1e-9)
    hi = np.floor(r[:, 1] * ANGLE_SCALE + 1e-9)
    return np.clip(np.stack([lo, hi], axis=1), INT16_MIN, INT16_MAX).astype(np.int16)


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


def _check_seq(seq: int) -> int:
    if not 0 <= int(seq) < SEQ_MODULUS:
        raise ValueError(f"sequence number must be in [0, {SEQ_MODULUS - 1}], got {seq}")
    return int(seq)


def encode_command(seq: int, angles: np.ndarray, ranges: np.ndarray | None = None) -> bytes:
    """Command frame for joint targets ``angles`` (rad, ``[8]``), clamped to ``ranges`` ``[8, 2]``
    first when given."""
    a = np.asarray(angles, dtype=np.float64)
    if ranges is not None:
        r = np.asarray(ranges, dtype=np.float64)
        if r.shape != (N_JOINTS, 2):
            raise ValueError(f"joint ranges must have shape ({N_JOINTS}, 2), got {r.shape}")
        if a.shape == (N_JOINTS,) and np.all(np.isfinite(a)):
            a = np.clip(a, r[:, 0], r[:, 1])
    q = angles_to_fixed(a)
    body = _COMMAND_BODY.pack(_check_seq(seq), *(int(v) for v in q))
    return bytes([COMMAND_START]) + body + _CRC.pack(crc16_ccitt(body))


def _split(frame: bytes, start: int, length: int, kind: str) -> bytes:
    if len(frame) != length:
        raise FrameError(f"{kind} frame must be {length} bytes, got {len(frame)} (truncated or overlong)")
    if frame[0] != start:
        raise FrameError(f"{kind} frame must begin with start byte 0x{start:02X}, got 0x{frame[0]:02X}")
    body = bytes(frame[1:-2])
    (crc,) = _CRC.unpack(frame[-2:])
    expected = crc16_ccitt(body)
    if crc != expected:
        raise FrameError(f"{kind} frame CRC mismatch: frame says 0x{crc:04X}, body gives 0x{expected:04X}")
    return body


def decode_command(frame: bytes) -> CommandFrame:
    """Parse one command frame; ``FrameError`` on a wrong length, start byte or CRC."""
    seq, *angles = _COMMAND_BODY.unpack(_split(frame, COMMAND_START, COMMAND_LEN, "command"))
    return CommandFrame(seq=seq, angles_q=tuple(angles))


def encode_ack(seq: int, status: AckStatus, clamped_mask: int = 0) -> bytes:
    """Acknowledgement frame (what the Arduino sends back)."""
    if not 0 <= clamped_mask < 1 << N_JOINTS:
        raise ValueError(f"clamp mask must fit {N_JOINTS} bits, got {clamped_mask}")
    body = _ACK_BODY.pack(_check_seq(seq), int(AckStatus(status)), clamped_mask)
    return bytes([ACK_START]) + body + _CRC.pack(crc16_ccitt(body))


def decode_ack(frame: bytes) -> AckFrame:
    """Parse one acknowledgement frame; ``FrameError`` on a wrong length, start byte, CRC or status."""
    seq, status, mask = _ACK_BODY.unpack(_split(frame, ACK_START, ACK_LEN, "ack"))
    try:
        st = AckStatus(status)
    except ValueError as e:
        raise FrameError(f"ack frame has unknown status {status}") from e
    return AckFrame(seq=seq, status=st, clamped_mask=mask)


class FrameParser:
    """Incremental byte-stream parser with resynchronisation (see the module docstring).

    ``feed(data)`` returns the complete frames (raw bytes, CRC checked) found so far;
    ``discarded`` counts the bytes thrown away while hunting for a valid frame.
    """

    def __init__(self, start: int, length: int) -> None:
        self.start, self.length = start, length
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
            if len(self._buf) < self.length:
                return frames
            cand = bytes(self._buf[: self.length])
            (crc,) = _CRC.unpack(cand[-2:])
            if crc == crc16_ccitt(cand[1:-2]):
                frames.append(cand)
                del self._buf[: self.length]
            else:
                self.discarded += 1
                del self._buf[:1]

    @property
    def pending(self) -> int:
        """Bytes buffered towards a frame not yet complete."""
        return len(self._buf)
