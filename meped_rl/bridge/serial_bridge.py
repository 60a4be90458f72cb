"""Host side of the serial bridge: sends joint targets (or, to the DNN-CPG firmware, motion frames)
to the Arduino and reads its acks (pyserial).

Wire format and firmware behaviour: ``meped_rl.bridge.protocol`` and
``meped_rl.bridge.firmware_model``. Only the standard library, numpy and pyserial are imported, so
the runner on the robot can use this with nothing but torch, numpy and pyserial installed.

One ``send`` per control step: write a command frame, wait up to ``ack_timeout_s`` for the ack of
that sequence number (acks of older frames arriving late are skipped). After ``max_missed_acks``
unanswered frames in a row, or on any I/O error (cable pulled, device re-enumerated), the port is
closed and re-opened, retrying until ``reconnect_timeout_s`` has passed; then ``ConnectionError``.
The sequence number keeps counting across reconnects; if the link was down for longer than the
firmware's 200 ms watchdog the Arduino resumes on the next frame (ack ``RESYNC``).

A ``STALE`` ack means the Arduino has accepted a newer sequence number than this bridge sent (a
restarted host, whose numbering began again at 0): the frame was not applied, and the bridge
continues its numbering after the ack's reference, so the next ``send`` is accepted. An ack in
protocol version 1 (old firmware on the board) raises ``ProtocolVersionError`` instead of being
taken for a lost link.

Hazard: opening the port can reset the Arduino. The Mega 2560 resets when the host asserts DTR (its
auto-reset circuit, meant for uploading sketches). After a reset its bootloader listens for about
1.5 s, then the sketch starts in ``BOOT`` with the servo pulses off: the robot goes limp (a standing
robot falls) until the first valid frame, and frames sent meanwhile go to the bootloader. So:

- ports are opened with DTR de-asserted (pyserial's ``dtr = False`` set before ``open()``, see
  ``open_port``). On Linux the kernel still raises DTR for a moment while opening the device,
  before pyserial can clear it, so whether the board resets depends on its USB-serial chip and
  driver: assume that every (re)open, including each reconnect, resets it. A 10 uF capacitor
  between RESET and GND on the Mega disables the auto-reset (remove it to upload a sketch);
- after opening, the bridge waits ``boot_wait_s`` before the first frame: by default
  ``DEVICE_BOOT_WAIT_S`` = 2.0 s for a device path and 0 for pyserial URLs (``loop://``, ...) and
  pseudo-terminals such as ``fake_device`` (``default_boot_wait``). Pass it explicitly for a real
  board behind a URL (``rfc2217://``);
- a reconnect costs the robot its posture: set ``max_missed_acks`` well above what the host drops
  under load, and stand the robot up again after ``stats.reconnects`` grew.

Every wait is bounded. The waits are parameters, checked when set (at construction and on assignment):
real numbers of seconds (not booleans), finite, within their ranges, ``ValueError`` naming the
parameter, the value and the range otherwise:

- ``ack_timeout_s`` in (0, ``ACK_TIMEOUT_MAX_S`` = 1.0] s: five of the firmware's 200 ms watchdog
  periods, fifty 20 ms control periods; waiting longer for one ack is no control loop's;
- ``reconnect_timeout_s`` in (0, ``RECONNECT_TIMEOUT_MAX_S`` = 10.0] s: a re-enumerating USB device
  is back within a few seconds;
- ``boot_wait_s`` in [0, ``BOOT_WAIT_MAX_S`` = 5.0] s: above ``DEVICE_BOOT_WAIT_S`` (2.0 s, the Mega
  bootloader's ~1.5 s with margin), room for a slower bootloader;
- ``max_missed_acks`` an integer in [1, ``MAX_MISSED_ACKS_MAX`` = 1000] (20 s of silence at 50 Hz).

Each loop has a deadline: waiting for an ack ends after ``ack_timeout_s`` (each read is given the
time left), a write after ``write_timeout_s(ack_timeout_s)`` (pyserial's write timeout), re-opening
after ``reconnect_timeout_s`` (each retry pause cut to the time left). So ``send`` returns or raises
within ``max_send_s`` = write timeout + ack timeout + reconnect timeout + boot wait (plus the
scheduler's and the opener's own latency).
"""

from __future__ import annotations

import math
import numbers
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import serial

from meped_rl.bridge.protocol import (
    ACK_LEN,
    ACK_START,
    MOTION_ACK_LEN,
    MOTION_PROTOCOL_VERSION,
    PROTOCOL_VERSION,
    SEQ_MODULUS,
    AckFrame,
    AckStatus,
    FrameParser,
    ProtocolVersionError,
    check_ranges,
    decode_ack,
    decode_motion_ack,
    encode_command,
    encode_motion,
    find_v1_ack,
)

DEFAULT_BAUD = 115_200  # firmware/meped_servo_bridge/servo_config.h: BRIDGE_BAUD
DEVICE_BOOT_WAIT_S = 2.0  # > the Mega bootloader's ~1.5 s after a reset (module docstring)
ACK_TIMEOUT_MAX_S = 1.0  # the bounds of the waits (module docstring)
RECONNECT_TIMEOUT_MAX_S = 10.0
BOOT_WAIT_MAX_S = 5.0
MAX_MISSED_ACKS_MAX = 1000
WRITE_TIMEOUT_MIN_S = 0.1  # a frame (24 to 255 bytes at 115200 baud: at most 22 ms) is written well within


def write_timeout_s(ack_timeout_s: float) -> float:
    """pyserial's write timeout of a port opened with ack timeout ``ack_timeout_s``: the larger of the
    two and ``WRITE_TIMEOUT_MIN_S``."""
    return max(ack_timeout_s, WRITE_TIMEOUT_MIN_S)


def check_seconds(name: str, value: object, high: float, zero_ok: bool = False) -> float:
    """``value`` as float seconds, or ``ValueError`` naming ``name``, the value and the allowed range:
    a real number (not a bool), finite, in ``(0, high]`` (``[0, high]`` with ``zero_ok``). Bounds are
    printed with ``repr``, so a value just beyond one is not shown equal to it."""
    low = "[0" if zero_ok else "(0"
    allowed = f"a number of seconds in {low}, {high!r}]"
    if not isinstance(value, numbers.Real) or isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be {allowed}, got {value!r} ({type(value).__name__})")
    v = float(value)
    if not math.isfinite(v) or v > high or v < 0 or (v == 0 and not zero_ok):
        raise ValueError(f"{name} must be {allowed}, got {value!r}")
    return v


def check_count(name: str, value: object, low: int, high: int) -> int:
    """``value`` as int, or ``ValueError`` naming ``name``, the value and ``[low, high]``: an integer
    (not a bool, not a float)."""
    if not isinstance(value, numbers.Integral) or isinstance(value, (bool, np.bool_)) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return int(value)


def open_port(port: str, baudrate: int, timeout: float) -> serial.SerialBase:
    """Open ``port`` (device path or pyserial URL) with DTR de-asserted from the start, so that
    pyserial does not assert it and reset the Arduino (module docstring: the kernel may still).
    ``timeout``: the read timeout (s); writes time out after ``write_timeout_s(timeout)``."""
    s = serial.serial_for_url(
        port, baudrate=baudrate, timeout=timeout, write_timeout=write_timeout_s(timeout), do_not_open=True
    )
    s.dtr = False  # applied by open()
    s.open()
    return s


def default_boot_wait(port: str) -> float:
    """Pause after opening ``port`` before the first frame: ``DEVICE_BOOT_WAIT_S`` for a device path
    (``/dev/ttyACM0``, ``/dev/serial/by-id/...``, ``COM3``), 0 for a pyserial URL (``loop://``) or a
    pseudo-terminal (``/dev/pts/N`` or a link to one), which no bootloader sits behind."""
    if "://" in port or os.path.realpath(port).startswith("/dev/pts/"):
        return 0.0
    return DEVICE_BOOT_WAIT_S


@dataclass
class BridgeStats:
    """Counters of a ``SerialBridge`` session."""

    sent: int = 0
    acked: int = 0
    missed: int = 0
    stale: int = 0
    clamped: int = 0
    reconnects: int = 0


class SerialBridge:
    """Send joint targets over a serial port (any pyserial URL: ``/dev/ttyACM0``, ``loop://``, ...).

    Args:
        port: device path or pyserial URL.
        ranges: joint ranges ``[8, 2]`` rad (from the artefact metadata), finite with low <= high
            (``ValueError`` otherwise); targets are clamped to them before sending. The firmware
            clamps again to its compiled-in ranges.
        baudrate: must match the firmware (115200); a positive integer.
        ack_timeout_s: how long ``send`` waits for the ack (keep it well under the control period),
            in (0, ``ACK_TIMEOUT_MAX_S`` = 1.0] s.
        max_missed_acks: consecutive unanswered frames before the port is re-opened, an integer in
            [1, ``MAX_MISSED_ACKS_MAX`` = 1000].
        reconnect_timeout_s: how long re-opening is retried before ``ConnectionError``, in
            (0, ``RECONNECT_TIMEOUT_MAX_S`` = 10.0] s.
        boot_wait_s: pause after each open before the first frame, while the bootloader of a board
            that the open reset runs (module docstring); ``None``: ``default_boot_wait(port)``, i.e.
            2.0 s for a device path, 0 for a URL or a pseudo-terminal; else in
            [0, ``BOOT_WAIT_MAX_S`` = 5.0] s.
        opener: callable ``(port, baudrate, timeout) -> serial.SerialBase``; ``open_port`` by default.

    Each bound is checked at construction and when the attribute is assigned later (``ValueError``
    naming the parameter, the value and the allowed range; module docstring).
    """

    def __init__(
        self,
        port: str,
        ranges: np.ndarray | None = None,
        baudrate: int = DEFAULT_BAUD,
        ack_timeout_s: float = 0.01,
        max_missed_acks: int = 3,
        reconnect_timeout_s: float = 2.0,
        boot_wait_s: float | None = None,
        opener: Callable[..., serial.SerialBase] | None = None,
    ) -> None:
        if not isinstance(port, str) or not port:
            raise ValueError(f"port must be a serial port name or pyserial URL (a non-empty str, e.g. "
                             f"'/dev/ttyACM0' or 'loop://'), got {port!r}")
        if boot_wait_s is None:
            boot_wait_s = default_boot_wait(port)
        self.port_name = port
        self.ranges = None if ranges is None else check_ranges(ranges)
        self.baudrate = check_count("baudrate", baudrate, 1, 1 << 31)
        self.ack_timeout_s = ack_timeout_s
        self.max_missed_acks = max_missed_acks
        self.reconnect_timeout_s = reconnect_timeout_s
        self.boot_wait_s = boot_wait_s
        self._opener = opener or open_port
        self._port: serial.SerialBase | None = None
        self._parser = FrameParser(ACK_START, ACK_LEN)
        self._motion_parser = FrameParser(ACK_START, MOTION_ACK_LEN, MOTION_PROTOCOL_VERSION)
        self._received = bytearray()  # bytes read while waiting for the current ack
        self.seq = 0
        self._missed_in_row = 0
        self.stats = BridgeStats()

    # -- the bounded waits (module docstring) -------------------------------------------------------
    @property
    def ack_timeout_s(self) -> float:
        return self._ack_timeout_s

    @ack_timeout_s.setter
    def ack_timeout_s(self, value: float) -> None:
        self._ack_timeout_s = check_seconds("ack_timeout_s", value, ACK_TIMEOUT_MAX_S)

    @property
    def reconnect_timeout_s(self) -> float:
        return self._reconnect_timeout_s

    @reconnect_timeout_s.setter
    def reconnect_timeout_s(self, value: float) -> None:
        self._reconnect_timeout_s = check_seconds("reconnect_timeout_s", value, RECONNECT_TIMEOUT_MAX_S)

    @property
    def boot_wait_s(self) -> float:
        return self._boot_wait_s

    @boot_wait_s.setter
    def boot_wait_s(self, value: float) -> None:
        self._boot_wait_s = check_seconds("boot_wait_s", value, BOOT_WAIT_MAX_S, zero_ok=True)

    @property
    def max_missed_acks(self) -> int:
        return self._max_missed_acks

    @max_missed_acks.setter
    def max_missed_acks(self, value: int) -> None:
        self._max_missed_acks = check_count("max_missed_acks", value, 1, MAX_MISSED_ACKS_MAX)

    @property
    def max_send_s(self) -> float:
        """The longest one ``send`` waits before it returns or raises (module docstring): write
        timeout, ack timeout, reconnect timeout and boot wait, plus scheduling latency."""
        return write_timeout_s(self.ack_timeout_s) + self.ack_timeout_s + self.reconnect_timeout_s + self.boot_wait_s

    # -- connection -------------------------------------------------------------------------------
    def open(self) -> SerialBridge:
        """Open the port (retrying until ``reconnect_timeout_s``); returns self."""
        deadline = time.monotonic() + self.reconnect_timeout_s
        last_error: Exception | None = None
        while True:
            try:
                self._port = self._opener(self.port_name, baudrate=self.baudrate, timeout=self.ack_timeout_s)
                break
            except (serial.SerialException, OSError) as e:
                last_error = e
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise ConnectionError(
                        f"cannot open serial port {self.port_name!r} within {self.reconnect_timeout_s!r} s: "
                        f"{last_error}"
                    ) from e
                time.sleep(min(0.05, remaining))
        if self.boot_wait_s:
            time.sleep(self.boot_wait_s)
        self._port.reset_input_buffer()
        self._parser = FrameParser(ACK_START, ACK_LEN)
        self._motion_parser = FrameParser(ACK_START, MOTION_ACK_LEN, MOTION_PROTOCOL_VERSION)
        self._missed_in_row = 0
        return self

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except (serial.SerialException, OSError):
                pass  # closing a port whose device vanished: nothing left to release
            self._port = None

    def reconnect(self) -> None:
        """Close and re-open the port."""
        self.close()
        self.stats.reconnects += 1
        self.open()

    @property
    def is_open(self) -> bool:
        return self._port is not None and self._port.is_open

    def __enter__(self) -> SerialBridge:
        return self.open() if not self.is_open else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- sending ----------------------------------------------------------------------------------
    def send(self, angles: np.ndarray) -> AckFrame | None:
        """Send joint targets (rad, ``[8]``, ACTUATOR_NAMES order) and wait for the ack.

        Returns the ack, or ``None`` when none came in time or the link failed (the port is then
        re-opened as described in the module docstring). Raises ``ValueError`` for targets that
        cannot be encoded (wrong shape, NaN), ``ConnectionError`` when re-opening fails and
        ``ProtocolVersionError`` when the board answers in protocol version 1.
        """
        return self._send_frame(lambda seq: encode_command(seq, angles, self.ranges), motion=False)

    def send_motion(self, command: np.ndarray, sensors: np.ndarray,
                    command_limits: np.ndarray | None = None) -> AckFrame | None:  # fmt: skip
        """Send a motion frame (``protocol.encode_motion``: the policy's command and the host's IMU
        readings) to the DNN-CPG firmware (``firmware/meped_dnn_cpg``), which runs the policy itself;
        acks (``protocol.encode_motion_ack``: with the HC-SR04's echo, ``AckFrame.range_m``), reconnects and
        sequence numbers as ``send``. Values the firmware would drop (not finite, beyond
        ``protocol.MOTION_VALUE_MAX``, a command outside ``command_limits`` ``[M, 2]`` when given: the
        export's command ranges) are a ``ValueError`` before anything is written."""
        return self._send_frame(lambda seq: encode_motion(seq, command, sensors, command_limits), motion=True)

    def _send_frame(self, encode: Callable[[int], bytes], motion: bool) -> AckFrame | None:
        frame = encode(self.seq)
        seq = self.seq
        self.seq = (self.seq + 1) % SEQ_MODULUS
        if not self.is_open:
            self.open()
        try:
            self._port.write(frame)
            self.stats.sent += 1
            ack = self._wait_ack(seq, motion)
        except (serial.SerialException, OSError):
            self.reconnect()
            return None
        if ack is None:
            self.stats.missed += 1
            self._missed_in_row += 1
            if self._missed_in_row >= self.max_missed_acks:
                self.reconnect()
            return None
        self._missed_in_row = 0
        self.stats.acked += 1
        self.stats.clamped += ack.clamped_mask != 0
        if ack.status == AckStatus.STALE:
            self.stats.stale += 1
            self.seq = (ack.reference + 1) % SEQ_MODULUS  # continue after the Arduino's reference
        return ack

    def _wait_ack(self, seq: int, motion: bool) -> AckFrame | None:
        parser, decode = (self._motion_parser, decode_motion_ack) if motion else (self._parser, decode_ack)
        deadline = time.monotonic() + self.ack_timeout_s
        self._received.clear()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if find_v1_ack(bytes(self._received), seq):
                    raise ProtocolVersionError(
                        f"{self.port_name}: the board answers in serial protocol version 1; this host "
                        f"speaks version {PROTOCOL_VERSION}: flash firmware/meped_servo_bridge"
                    )
                return None
            self._port.timeout = remaining
            data = self._port.read(max(1, self._port.in_waiting))
            self._received.extend(data)
            for raw in parser.feed(data):
                ack = decode(raw)
                if ack.seq == seq:
                    return ack
