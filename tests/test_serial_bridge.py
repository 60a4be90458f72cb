"""SerialBridge against the firmware model behind a real pseudo-terminal (and pyserial's loop://)."""

from __future__ import annotations

import time

import numpy as np
import pytest

from meped_rl.export import protocol as P
from meped_rl.export.fake_device import PtyFakeDevice
from meped_rl.export.firmware_model import BridgeState
from meped_rl.export.serial_bridge import SerialBridge

RANGES = np.array([[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4)


@pytest.fixture
def device(tmp_path):
    dev = PtyFakeDevice(RANGES, link=tmp_path / "ttyMEPED")
    yield dev
    dev.stop()


def test_frames_are_acked_and_applied(device):
    rng = np.random.default_rng(0)
    with SerialBridge(device.port, ack_timeout_s=0.5) as bridge:
        acks, sent = [], []
        for _ in range(30):
            angles = rng.uniform(RANGES[:, 0], RANGES[:, 1])
            acks.append(bridge.send(angles))
            sent.append(angles)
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
    with SerialBridge(device.port, ack_timeout_s=0.5) as bridge:  # no ranges on the host side
        ack = bridge.send(np.array([1.0, 2.0, 0, 0, 0, 0, 0, -1.0]))
    assert ack.clamped_joints == (0, 1, 7)
    np.testing.assert_allclose(device.state()[1][[0, 1, 7]], [0.7854, 1.0472, -0.5236], atol=1e-4)


def test_watchdog_in_real_time_then_resync(device):
    with SerialBridge(device.port, ack_timeout_s=0.5) as bridge:
        bridge.send(np.full(8, 0.1))
        bridge.send(np.full(8, 0.2))
        time.sleep(0.3)
        state, targets = device.state()
        assert state == BridgeState.HOLD
        np.testing.assert_allclose(targets, 0.2, atol=1e-4)
        assert bridge.send(np.full(8, 0.0)).status == P.AckStatus.RESYNC
        assert device.state()[0] == BridgeState.RUN


def test_missed_acks_trigger_reconnect(device):
    with SerialBridge(device.port, ack_timeout_s=0.02, max_missed_acks=3) as bridge:
        assert bridge.send(np.zeros(8)) is not None
        device.mute = True
        assert [bridge.send(np.zeros(8)) for _ in range(3)] == [None] * 3
        assert bridge.stats.reconnects == 1 and bridge.stats.missed == 3
        device.mute = False
        ack = bridge.send(np.zeros(8))
        assert ack is not None and ack.seq == 4


def test_unplug_and_replug_under_the_same_name(tmp_path):
    link = tmp_path / "ttyMEPED"
    first = PtyFakeDevice(RANGES, link=link)
    bridge = SerialBridge(str(link), ack_timeout_s=0.2, reconnect_timeout_s=2.0).open()
    try:
        assert bridge.send(np.zeros(8)).status == P.AckStatus.RESYNC
        first.unplug()
        second = PtyFakeDevice(RANGES, link=link)  # re-enumerated board, same udev name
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
