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

import numpy as np

from meped_rl.bridge.protocol import (
    COMMAND_LEN,
    COMMAND_START,
    AckStatus,
    FrameParser,
    clamp_fixed,
    decode_command,
    encode_ack,
    fixed_to_angles,
    ranges_to_fixed,
    seq_newer,
)

WATCHDOG_MS = 200
_U32 = 0xFFFFFFFF


class BridgeState(enum.IntEnum):
    """Firmware state (same numbering as ``bridge_core.h``)."""

    BOOT = 0
    RUN = 1
    HOLD = 2


class FirmwareModel:
    """The firmware's state machine. ``feed(data, now_ms)`` processes received bytes at time
    ``now_ms`` and returns the ack frames to send; ``tick(now_ms)`` only runs the watchdog.

    Args:
        ranges: joint ranges ``[8, 2]`` (rad, ``ACTUATOR_NAMES`` order) compiled into the firmware.
        watchdog_ms: the watchdog period (200 ms on the robot).
    """

    def __init__(self, ranges: np.ndarray, watchdog_ms: int = WATCHDOG_MS) -> None:
        if watchdog_ms <= 0:
            raise ValueError(f"watchdog_ms must be positive, got {watchdog_ms}")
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
        """Process ``data`` received at ``now_ms``; return the ack frames, in order."""
        now_ms &= _U32
        acks = [self._on_frame(frame, now_ms) for frame in self.parser.feed(data)]
        self.tick(now_ms)
        return acks

    def tick(self, now_ms: int) -> None:
        """Watchdog: RUN -> HOLD once no frame was accepted for ``watchdog_ms``."""
        if self.state == BridgeState.RUN and ((now_ms - self.last_accept_ms) & _U32) >= self.watchdog_ms:
            self.state = BridgeState.HOLD

    def _on_frame(self, raw: bytes, now_ms: int) -> bytes:
        frame = decode_command(raw)
        # The watchdog is checked before each frame too, as the firmware's loop() does per byte.
        self.tick(now_ms)
        if self.state != BridgeState.BOOT and not seq_newer(frame.seq, self.last_seq):
            self.stale += 1
            return encode_ack(frame.seq, AckStatus.STALE, 0, self.last_seq)
        status = AckStatus.ACCEPTED if self.state == BridgeState.RUN else AckStatus.RESYNC
        self.targets_q, mask = clamp_fixed(np.asarray(frame.angles_q), self.ranges_q)
        self.last_seq = frame.seq
        self.last_accept_ms = now_ms
        self.state = BridgeState.RUN
        self.accepted += 1
        return encode_ack(frame.seq, status, mask, self.last_seq)
