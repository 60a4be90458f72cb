"""The serial frame format (meped_rl.bridge.protocol) and the firmware's state machine model."""

from __future__ import annotations

import binascii

import numpy as np
import pytest

from meped_rl.bridge import protocol as P
from meped_rl.bridge.firmware_model import WATCHDOG_MS, BridgeState, FirmwareModel

RANGES = np.array([[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4)


def test_crc_is_ccitt_false():
    # Catalogue check value of CRC-16/CCITT-FALSE, and the standard library's independent CRC-CCITT.
    assert P.crc16_ccitt(b"123456789") == 0x29B1
    data = bytes(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8))
    assert P.crc16_ccitt(data) == binascii.crc_hqx(data, 0xFFFF)


def test_command_frame_layout_and_round_trip():
    angles = np.array([0.1, -0.2, 0.3, -0.4, 0.5, 0.6, -0.7, 1.0])
    frame = P.encode_command(513, angles)
    assert len(frame) == P.COMMAND_LEN == 21 and frame[0] == 0xA5
    assert frame[1:3] == bytes([1, 2])  # little-endian 513
    assert int.from_bytes(frame[3:5], "little", signed=True) == 1000  # 0.1 rad in 1e-4 rad counts
    decoded = P.decode_command(frame)
    assert decoded.seq == 513
    np.testing.assert_allclose(decoded.angles, angles, atol=0.5 / P.ANGLE_SCALE)


def test_ack_round_trip():
    frame = P.encode_ack(65535, P.AckStatus.RESYNC, 0b10000001)
    assert len(frame) == P.ACK_LEN == 7 and frame[0] == 0x5A
    ack = P.decode_ack(frame)
    assert (ack.seq, ack.status, ack.clamped_joints) == (65535, P.AckStatus.RESYNC, (0, 7))


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda f: f[:-1], "truncated"),
        (lambda f: f + b"\x00", "overlong"),
        (lambda f: b"\x00" + f[1:], "start byte"),
        (lambda f: f[:5] + bytes([f[5] ^ 0x10]) + f[6:], "CRC mismatch"),
        (lambda f: f[:-1] + bytes([f[-1] ^ 1]), "CRC mismatch"),
    ],
)
def test_bad_frames_are_rejected_with_reason(mutate, message):
    frame = P.encode_command(7, np.zeros(8))
    with pytest.raises(P.FrameError, match=message):
        P.decode_command(mutate(frame))


def test_every_single_bit_flip_is_detected():
    frame = P.encode_command(42, np.linspace(-0.5, 0.5, 8))
    for i in range(1, len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            with pytest.raises(P.FrameError):
                P.decode_command(bytes(bad))


def test_host_refuses_unencodable_angles_and_clamps_to_given_ranges():
    with pytest.raises(ValueError, match="finite"):
        P.encode_command(0, np.array([np.nan] + [0.0] * 7))
    with pytest.raises(ValueError, match="fixed-point range"):
        P.encode_command(0, np.array([4.0] + [0.0] * 7))
    with pytest.raises(ValueError, match="8 joint angles"):
        P.encode_command(0, np.zeros(7))
    with pytest.raises(ValueError, match="sequence number"):
        P.encode_command(70000, np.zeros(8))
    frame = P.encode_command(0, np.full(8, 3.0), ranges=RANGES)
    np.testing.assert_allclose(P.decode_command(frame).angles, RANGES[:, 1], atol=1e-4)


def test_ranges_are_rounded_inwards():
    q = P.ranges_to_fixed(RANGES)
    assert np.all(q[:, 0] / P.ANGLE_SCALE >= RANGES[:, 0]) and np.all(q[:, 1] / P.ANGLE_SCALE <= RANGES[:, 1])
    with pytest.raises(ValueError, match="lo <= hi"):
        P.ranges_to_fixed(RANGES[:, ::-1])


def test_serial_number_order_wraps():
    assert P.seq_newer(1, 0) and P.seq_newer(0, 65535) and P.seq_newer(100, 65500)
    assert not P.seq_newer(5, 5) and not P.seq_newer(4, 5) and not P.seq_newer(65535, 0)


def test_parser_resynchronises_after_garbage_and_truncation():
    f1, f2, f3 = (P.encode_command(s, np.full(8, 0.01 * s)) for s in (1, 2, 3))
    stream = b"\x00\xa5\x13" + f1 + f2[:9] + f3  # garbage with a stray start byte, f2 truncated
    parser = P.FrameParser(P.COMMAND_START, P.COMMAND_LEN)
    # Byte by byte and in one go give the same frames: f2's remains never hide f3.
    one_by_one = [fr for b in stream for fr in parser.feed(bytes([b]))]
    assert one_by_one == [f1, f3]
    assert P.FrameParser(P.COMMAND_START, P.COMMAND_LEN).feed(stream) == [f1, f3]


def _frame(seq, value=0.0):
    return P.encode_command(seq, np.full(8, value))


def test_model_boot_run_and_clamping():
    fw = FirmwareModel(RANGES)
    assert fw.state == BridgeState.BOOT and not fw.servos_enabled
    (ack,) = fw.feed(_frame(10, 0.1), now_ms=1000)
    a = P.decode_ack(ack)
    assert (a.seq, a.status, a.clamped_mask) == (10, P.AckStatus.RESYNC, 0)
    assert fw.state == BridgeState.RUN and fw.servos_enabled
    np.testing.assert_allclose(fw.targets, 0.1)
    # Out-of-range angles: applied clamped to the joint ranges, reported in the mask.
    (ack,) = fw.feed(P.encode_command(11, np.array([2.0, -2.0, 0, 0, 0, 0, 0, 1.2])), now_ms=1020)
    a = P.decode_ack(ack)
    assert a.status == P.AckStatus.ACCEPTED and a.clamped_joints == (0, 1, 7)
    np.testing.assert_allclose(fw.targets[[0, 1, 7]], [0.7854, -0.5236, 1.0472], atol=1e-4)


def test_model_rejects_out_of_order_and_duplicate_frames():
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(100, 0.1), 0)
    acks = fw.feed(_frame(99, 0.5) + _frame(100, 0.5) + _frame(101, 0.2), 20)
    S = P.AckStatus
    assert [P.decode_ack(a).status for a in acks] == [S.STALE, S.STALE, S.ACCEPTED]
    np.testing.assert_allclose(fw.targets, 0.2)
    assert fw.stale == 2
    # Wrap-around 65535 -> 0 is in order.
    fw = FirmwareModel(RANGES)
    acks = fw.feed(_frame(65534) + _frame(65535) + _frame(0, 0.3) + _frame(65535), 0)
    assert [P.decode_ack(a).status for a in acks] == [
        P.AckStatus.RESYNC, P.AckStatus.ACCEPTED, P.AckStatus.ACCEPTED, P.AckStatus.STALE
    ]
    np.testing.assert_allclose(fw.targets, 0.3)


def test_model_ignores_corrupt_frames_without_ack():
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(1, 0.1), 0)
    bad = bytearray(_frame(2, 0.4))
    bad[7] ^= 0xFF
    assert fw.feed(bytes(bad), 10) == []
    np.testing.assert_allclose(fw.targets, 0.1)


def test_watchdog_holds_position_after_200ms_and_resyncs():
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(5, 0.25), 1000)
    fw.tick(1000 + WATCHDOG_MS - 1)
    assert fw.state == BridgeState.RUN
    # Stale and corrupt frames do not feed the watchdog.
    fw.feed(_frame(5, 0.5), 1100)
    fw.feed(_frame(6, 0.5)[:-1], 1150)
    fw.tick(1000 + WATCHDOG_MS)
    assert fw.state == BridgeState.HOLD and fw.servos_enabled
    np.testing.assert_allclose(fw.targets, 0.25)  # holds the last accepted targets
    fw.tick(5000)
    np.testing.assert_allclose(fw.targets, 0.25)
    # A restarted host begins again at seq 0: accepted after the watchdog fired.
    (ack,) = fw.feed(_frame(0, -0.1)[1:] + _frame(0, -0.1), 5010)  # note: leading partial frame
    assert P.decode_ack(ack).status == P.AckStatus.RESYNC and fw.state == BridgeState.RUN
    np.testing.assert_allclose(fw.targets, -0.1)


def test_watchdog_survives_millis_wrap():
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(1), 2**32 - 50)
    fw.tick(100)  # 150 ms later, across the wrap
    assert fw.state == BridgeState.RUN
    fw.tick(150)
    assert fw.state == BridgeState.HOLD


def test_frame_arriving_late_after_silence_resyncs():
    # The check happens when the frame arrives, even if no tick ran in between.
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(1), 0)
    (ack,) = fw.feed(_frame(1, 0.2), 300)  # same seq, but after 300 ms of silence
    assert P.decode_ack(ack).status == P.AckStatus.RESYNC
