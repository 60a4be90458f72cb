"""SerialBridge against the firmware model behind a real pseudo-terminal (and pyserial's loop://).

The fake device runs on a test-controlled clock (``ManualClock``) wherever a test is not about real
time, so a loaded machine that schedules the threads late cannot fire the 200 ms watchdog; where
real time is the point, the timeouts are generous (they only cost time when something is wrong).
"""

from __future__ import annotations

import binascii
import os
import re
import select
import struct
import threading
import time
import tty

import numpy as np
import pytest
import serial

from meped_rl.assets import actuator_ranges
from meped_rl.bridge import protocol as P
from meped_rl.bridge.fake_device import PtyFakeDevice
from meped_rl.bridge.firmware_model import WATCHDOG_MS, BridgeState
from meped_rl.bridge.serial_bridge import (
    ACK_TIMEOUT_MAX_S,
    BOOT_WAIT_MAX_S,
    DEVICE_BOOT_WAIT_S,
    MAX_MISSED_ACKS_MAX,
    RECONNECT_TIMEOUT_MAX_S,
    SerialBridge,
    default_boot_wait,
    open_port,
)

RANGES = actuator_ranges("meped")  # the ranges firmware/meped_servo_bridge/joint_config.h holds
ACK_S = ACK_TIMEOUT_MAX_S  # ack timeout where an ack is expected: the most allowed, ample for a loaded machine


class ManualClock:
    """The fake Arduino's millis(), advanced only by the test."""

    def __init__(self) -> None:
        self.ms = 0
        self._lock = threading.Lock()

    def __call__(self) -> int:
        with self._lock:
            return self.ms

    def advance(self, ms: int) -> None:
        with self._lock:
            self.ms += ms


@pytest.fixture
def clock():
    return ManualClock()


@pytest.fixture
def device(tmp_path, clock):
    dev = PtyFakeDevice(RANGES, link=tmp_path / "ttyMEPED", clock=clock)
    yield dev
    dev.stop()


def test_frames_are_acked_and_applied(device, clock):
    rng = np.random.default_rng(0)
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as bridge:
        acks, sent = [], []
        for _ in range(30):
            angles = rng.uniform(RANGES[:, 0], RANGES[:, 1])
            acks.append(bridge.send(angles))
            sent.append(angles)
            clock.advance(20)  # one control period on the device's clock
    # On the wire: exactly the documented frames, nothing else.
    assert bytes(device.received) == b"".join(P.encode_command(i, a) for i, a in enumerate(sent))
    assert [a.seq for a in acks] == list(range(30))
    assert acks[0].status == P.AckStatus.RESYNC
    assert all(a.status == P.AckStatus.ACCEPTED and a.clamped_mask == 0 for a in acks[1:])
    state, targets = device.state()
    assert state == BridgeState.RUN
    np.testing.assert_allclose(targets, angles, atol=0.5 / P.ANGLE_SCALE)
    assert bridge.stats.acked == 30 and bridge.stats.missed == 0


def test_device_clamps_what_the_host_did_not(device):
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as bridge:  # no ranges on the host side
        ack = bridge.send(np.array([1.0, 2.0, 0, 0, 0, 0, 0, -1.0]))
    assert ack.clamped_joints == (0, 1, 7)
    np.testing.assert_allclose(device.state()[1][[0, 1, 7]], [RANGES[0, 1], RANGES[1, 1], RANGES[7, 0]], atol=1e-4)


def test_watchdog_then_resync(device, clock):
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as bridge:
        bridge.send(np.full(8, 0.1))
        clock.advance(20)
        assert bridge.send(np.full(8, 0.2)).status == P.AckStatus.ACCEPTED
        clock.advance(WATCHDOG_MS - 1)
        assert device.state()[0] == BridgeState.RUN
        clock.advance(1)  # WATCHDOG_MS without an accepted frame
        state, targets = device.state()
        assert state == BridgeState.HOLD
        np.testing.assert_allclose(targets, 0.2, atol=1e-4)
        assert bridge.send(np.full(8, 0.0)).status == P.AckStatus.RESYNC
        assert device.state()[0] == BridgeState.RUN


def test_watchdog_in_real_time(tmp_path):
    with PtyFakeDevice(RANGES, link=tmp_path / "ttyMEPED") as device:  # the real-time clock
        with SerialBridge(device.port, ack_timeout_s=ACK_S) as bridge:
            bridge.send(np.full(8, 0.1))
            bridge.send(np.full(8, 0.2))
            time.sleep(0.3)  # at least 300 ms of silence however late the threads run
            state, targets = device.state()
            assert state == BridgeState.HOLD
            np.testing.assert_allclose(targets, 0.2, atol=1e-4)
            assert bridge.send(np.full(8, 0.0)).status == P.AckStatus.RESYNC


def test_missed_acks_trigger_reconnect(device):
    with SerialBridge(device.port, ack_timeout_s=0.3, max_missed_acks=3) as bridge:
        assert bridge.send(np.zeros(8)) is not None
        device.mute = True
        assert [bridge.send(np.zeros(8)) for _ in range(3)] == [None] * 3
        assert bridge.stats.reconnects == 1 and bridge.stats.missed == 3
        device.mute = False
        bridge.ack_timeout_s = ACK_S  # now an ack is expected: no hurry
        ack = bridge.send(np.zeros(8))
        assert ack is not None and ack.seq == 4


def test_unplug_and_replug_under_the_same_name(tmp_path, clock):
    link = tmp_path / "ttyMEPED"
    first = PtyFakeDevice(RANGES, link=link, clock=clock)
    bridge = SerialBridge(str(link), ack_timeout_s=ACK_S, reconnect_timeout_s=5.0).open()
    try:
        assert bridge.send(np.zeros(8)).status == P.AckStatus.RESYNC
        first.unplug()
        second = PtyFakeDevice(RANGES, link=link, clock=clock)  # re-enumerated board, same udev name
        try:
            replies = [bridge.send(np.full(8, 0.05)) for _ in range(3)]
            assert bridge.stats.reconnects >= 1
            ok = [r for r in replies if r is not None]
            assert ok and ok[0].status == P.AckStatus.RESYNC  # the fresh board re-bases the sequence
            np.testing.assert_allclose(second.state()[1], 0.05, atol=1e-4)
        finally:
            second.stop()
    finally:
        bridge.close()
        first.stop()


def test_reconnect_gives_up_with_a_clear_error(tmp_path):
    with pytest.raises(ConnectionError, match="cannot open serial port"):
        SerialBridge(str(tmp_path / "nothing"), reconnect_timeout_s=0.1).open()


def test_timeout_and_bad_targets_over_loop_url():
    # loop:// echoes the command frame back: it is not an ack, so send() times out and returns None.
    bridge = SerialBridge("loop://", ack_timeout_s=0.01, max_missed_acks=100).open()
    assert bridge.send(np.full(8, 0.3)) is None
    assert bridge.stats.missed == 1 and bridge.stats.reconnects == 0
    bridge.close()
    # The host clamps to its ranges before encoding; NaN is refused before anything is written.
    bridge = SerialBridge("loop://", ranges=RANGES, ack_timeout_s=0.01).open()
    with pytest.raises(ValueError, match="finite"):
        bridge.send(np.full(8, np.nan))
    bridge.close()


def test_port_is_opened_with_dtr_deasserted(device, monkeypatch):
    # Asserting DTR resets the Mega into its bootloader (servos off): DTR must already be off when
    # pyserial opens the device, not cleared afterwards.
    dtr_at_open = []
    real_open = serial.Serial.open

    def spy(self):
        dtr_at_open.append(self.dtr)
        real_open(self)

    monkeypatch.setattr(serial.Serial, "open", spy)
    port = open_port(device.port, baudrate=115_200, timeout=0.1)
    try:
        assert dtr_at_open == [False] and port.is_open and port.dtr is False
    finally:
        port.close()
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as bridge:  # the bridge opens it the same way
        assert bridge.send(np.zeros(8)).status == P.AckStatus.RESYNC
    assert dtr_at_open == [False, False]


def test_boot_wait_defaults_to_the_bootloader_time_for_real_devices_only(device, tmp_path):
    assert DEVICE_BOOT_WAIT_S >= 1.5  # the Mega bootloader's listening time after a reset
    for real in ("/dev/ttyACM0", "/dev/ttyUSB0", "COM3"):
        assert default_boot_wait(real) == DEVICE_BOOT_WAIT_S
    by_id = tmp_path / "usb-Arduino_Mega_2560-if00"  # a udev link to the board
    by_id.symlink_to("/dev/ttyACM0")
    assert default_boot_wait(str(by_id)) == DEVICE_BOOT_WAIT_S
    assert default_boot_wait("loop://") == 0.0 and default_boot_wait(device.tty_name) == 0.0
    assert SerialBridge(device.port).boot_wait_s == 0.0  # the fake behind a link to its pty
    assert SerialBridge("/dev/ttyACM0").boot_wait_s == DEVICE_BOOT_WAIT_S
    assert SerialBridge("/dev/ttyACM0", boot_wait_s=0.5).boot_wait_s == 0.5
    with pytest.raises(ValueError, match="boot_wait_s"):
        SerialBridge("/dev/ttyACM0", boot_wait_s=-1.0)


@pytest.mark.parametrize("bad", [[0.5, -0.5], [np.nan, 0.5], [-np.inf, 0.5]])
def test_bridge_refuses_inverted_or_non_finite_ranges(bad):
    # With low > high every target would be clipped to a limit and sent: refused at construction.
    ranges = RANGES.copy()
    ranges[2] = bad
    with pytest.raises(ValueError, match=r"low <= high; joints \[2\]"):
        SerialBridge("loop://", ranges=ranges)


def test_restarted_host_continues_after_the_boards_reference(device, clock):
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as first:
        for _ in range(40):
            first.send(np.full(8, 0.1))
            clock.advance(20)
    clock.advance(WATCHDOG_MS)
    assert device.state()[0] == BridgeState.HOLD
    # A new host process numbers from 0 again: its first frame is older than the board's reference,
    # so it is not applied (the hold goes on), and the bridge continues after the reference.
    with SerialBridge(device.port, ack_timeout_s=ACK_S) as second:
        ack = second.send(np.full(8, -0.2))
        assert (ack.seq, ack.status, ack.reference) == (0, P.AckStatus.STALE, 39)
        state, targets = device.state()
        assert state == BridgeState.HOLD
        np.testing.assert_allclose(targets, 0.1, atol=1e-4)
        ack = second.send(np.full(8, -0.2))
        assert (ack.seq, ack.status) == (40, P.AckStatus.RESYNC) and second.stats.stale == 1
    np.testing.assert_allclose(device.state()[1], -0.2, atol=1e-4)


def test_old_firmware_is_a_clear_error():
    # A board still running protocol version 1 answers each frame with a 7-byte CRC-16 ack.
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def old_firmware():
        seq = 0
        while not stop.is_set():
            ready, _, _ = select.select([master], [], [], 0.01)
            if ready and os.read(master, 256):
                body = struct.pack("<HBB", seq, 1, 0)
                os.write(master, b"\x5a" + body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "little"))
                seq += 1

    thread = threading.Thread(target=old_firmware, daemon=True)
    thread.start()
    try:
        with SerialBridge(os.ttyname(slave), ack_timeout_s=0.3) as bridge:
            with pytest.raises(P.ProtocolVersionError, match="protocol version 1.*flash firmware"):
                bridge.send(np.zeros(8))
    finally:
        stop.set()
        thread.join()
        os.close(master)
        os.close(slave)


def test_motion_frames_reach_the_dnn_cpg_firmware_model(tmp_path, clock):
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    layout = [{"name": n, "size": k, "unit": "-"} for n, k in (("joint_pos", 8), ("joint_pos_delta", 8),
              ("orientation", 4), ("angular_velocity", 3), ("linear_acceleration", 3))]  # fmt: skip
    model = MotionFirmwareModel(RANGES, layout, motion_dim=4)
    dev = PtyFakeDevice(RANGES, link=tmp_path / "ttyMEPED", clock=clock, model=model)
    try:
        with SerialBridge(dev.port, ack_timeout_s=ACK_S) as bridge:
            acks = []
            for i in range(5):
                acks.append(bridge.send_motion([1.0, 0.0, 0.02 * i, 0.0], np.arange(10) + i))
                clock.advance(20)
        assert [a.status for a in acks] == [P.AckStatus.RESYNC] + [P.AckStatus.ACCEPTED] * 4
        assert bytes(dev.received) == b"".join(
            P.encode_motion(i, [1.0, 0.0, 0.02 * i, 0.0], np.arange(10) + i) for i in range(5))  # fmt: skip
        assert model.command[2] == np.float32(0.08) and np.array_equal(model.sensors, np.arange(10) + 4.0)
        assert model.restarts == 1 and model.step_due(clock())
    finally:
        dev.stop()


# -- every wait bounded ---------------------------------------------------------------------------------------
_SECONDS = {"ack_timeout_s": (ACK_TIMEOUT_MAX_S, False), "reconnect_timeout_s": (RECONNECT_TIMEOUT_MAX_S, False),
            "boot_wait_s": (BOOT_WAIT_MAX_S, True)}  # fmt: skip
_NOT_SECONDS = [float("nan"), float("inf"), float("-inf"), -1.0, 1e9, True, False, "0.1", 1j, [0.1], np.float64("nan")]


@pytest.mark.parametrize("name", sorted(_SECONDS))
def test_every_wait_is_checked_at_construction_and_on_assignment(name):
    high, zero_ok = _SECONDS[name]
    bad = [*_NOT_SECONDS, np.nextafter(high, np.inf), high * (1 + 1e-7)] + ([] if zero_ok else [0.0, 0])
    if name == "ack_timeout_s":
        bad.append(None)  # (None is boot_wait_s's default: the port's)
    for value in bad:
        bound = re.escape(repr(high))
        message = rf"^{name} must be a number of seconds in [\[(]0, {bound}\], got {re.escape(repr(value))}"
        with pytest.raises(ValueError, match=message) as err:
            SerialBridge("loop://", **{name: value})
        if isinstance(value, float) and value > high:  # the message tells the value from the bound
            assert repr(value) != repr(high) and repr(value) in str(err.value)
    bridge = SerialBridge("loop://", **{name: high})
    assert getattr(bridge, name) == high
    for value in bad:
        with pytest.raises(ValueError, match=f"^{name} must be"):
            setattr(bridge, name, value)
        assert getattr(bridge, name) == high  # unchanged
    setattr(bridge, name, np.float32(high / 2))  # numpy numbers are numbers
    assert getattr(bridge, name) == high / 2 and type(getattr(bridge, name)) is float


def test_missed_ack_count_and_baudrate_are_integers_in_range():
    for value in (0, -1, MAX_MISSED_ACKS_MAX + 1, 2.0, True, float("nan"), "3", None):
        with pytest.raises(ValueError, match=rf"^max_missed_acks must be an integer in \[1, {MAX_MISSED_ACKS_MAX}\], "
                                             rf"got {re.escape(repr(value))}$"):  # fmt: skip
            SerialBridge("loop://", max_missed_acks=value)
    assert SerialBridge("loop://", max_missed_acks=np.int64(MAX_MISSED_ACKS_MAX)).max_missed_acks == MAX_MISSED_ACKS_MAX
    for value in (0, 115200.0, True, "115200"):
        with pytest.raises(ValueError, match="^baudrate must be an integer"):
            SerialBridge("loop://", baudrate=value)


def test_bounds_suit_the_control_loop():
    assert 5 * WATCHDOG_MS / 1000 == ACK_TIMEOUT_MAX_S  # five watchdog periods, fifty 20 ms periods
    assert DEVICE_BOOT_WAIT_S < BOOT_WAIT_MAX_S <= RECONNECT_TIMEOUT_MAX_S <= 10.0


def test_a_silent_device_costs_one_bounded_wait(device):
    # A hung board (the fake, muted): each send returns None after the ack timeout; the reconnect after
    # max_missed_acks re-opens within its own bound; nothing waits past max_send_s.
    with SerialBridge(device.port, ack_timeout_s=0.05, max_missed_acks=2, reconnect_timeout_s=0.5) as bridge:
        device.mute = True
        for _ in range(3):
            t0 = time.monotonic()
            assert bridge.send(np.zeros(8)) is None
            elapsed = time.monotonic() - t0
            assert 0.05 <= elapsed < bridge.max_send_s + 0.5  # (slack: a loaded machine's scheduling)
        assert bridge.stats.reconnects == 1 and bridge.stats.missed == 3


def test_reopening_stops_at_its_deadline():
    calls = []

    def failing(port, baudrate, timeout):
        calls.append(time.monotonic())
        raise serial.SerialException("no such device")

    bridge = SerialBridge("/dev/ttyMEPED-absent", reconnect_timeout_s=0.3, boot_wait_s=0, opener=failing)
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=r"within 0\.3 s: no such device"):
        bridge.open()
    assert 0.3 <= time.monotonic() - t0 < 0.3 + 0.5 and len(calls) > 2
    assert calls[-1] - t0 >= 0.3  # the last try is at (not before) the deadline: the pause was cut to it


@pytest.mark.parametrize("port", [None, b"loop://", "", 3])
def test_a_bad_port_is_named(port):
    with pytest.raises(ValueError, match="port must be a serial port name or pyserial URL"):
        SerialBridge(port)
