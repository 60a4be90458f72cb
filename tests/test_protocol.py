"""The serial frame format (meped_rl.bridge.protocol) and the firmware's state machine model."""

from __future__ import annotations

import binascii
import re
import struct
import zlib

import numpy as np
import pytest

from meped_rl.bridge import protocol as P
from meped_rl.bridge.firmware_model import WATCHDOG_MS, BridgeState, FirmwareModel

RANGES = np.array([[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4)


def test_crc_is_crc32_iso_hdlc():
    # Catalogue check value of CRC-32/ISO-HDLC (the firmware's bridge_crc32 is checked against it too).
    assert P.crc32(b"123456789") == 0xCBF43926


def test_command_frame_layout_and_round_trip():
    angles = np.array([0.1, -0.2, 0.3, -0.4, 0.5, 0.6, -0.7, 1.0])
    frame = P.encode_command(513, angles)
    assert len(frame) == P.COMMAND_LEN == 24 and frame[0] == 0xA5 and frame[1] == P.PROTOCOL_VERSION == 2
    assert frame[2:4] == bytes([1, 2])  # little-endian 513
    assert int.from_bytes(frame[4:6], "little", signed=True) == 1000  # 0.1 rad in 1e-4 rad counts
    assert int.from_bytes(frame[20:24], "little") == binascii.crc32(frame[1:20])
    decoded = P.decode_command(frame)
    assert decoded.seq == 513
    np.testing.assert_allclose(decoded.angles, angles, atol=0.5 / P.ANGLE_SCALE)


def test_ack_round_trip():
    frame = P.encode_ack(65535, P.AckStatus.RESYNC, 0b10000001, reference=65535)
    assert len(frame) == P.ACK_LEN == 12 and frame[0] == 0x5A and frame[1] == 2
    assert frame[4] == 1 and frame[5] == 0b10000001 and frame[6:8] == b"\xff\xff"
    assert int.from_bytes(frame[8:12], "little") == binascii.crc32(frame[1:8])
    ack = P.decode_ack(frame)
    assert (ack.seq, ack.status, ack.clamped_joints, ack.reference) == (65535, P.AckStatus.RESYNC, (0, 7), 65535)


def _v1_command(seq, angles_q):
    """A protocol-version-1 command frame, built from its specification (21 bytes, CRC-16)."""
    body = struct.pack("<H8h", seq, *angles_q)
    return b"\xa5" + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def _v1_ack(seq, status=0, mask=0):
    body = struct.pack("<HBB", seq, status, mask)
    return b"\x5a" + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))


def test_old_protocol_version_frames_are_a_clear_error():
    with pytest.raises(P.ProtocolVersionError, match="protocol version 1 .* speaks version 2"):
        P.decode_command(_v1_command(7, [0] * 8))
    with pytest.raises(P.ProtocolVersionError, match="protocol version 1"):
        P.decode_ack(_v1_ack(7))
    # A well-formed frame of another version (valid CRC) names its version.
    body = struct.pack("<BH8h", 3, 7, *[0] * 8)
    with pytest.raises(P.ProtocolVersionError, match="protocol version 3"):
        P.decode_command(b"\xa5" + body + struct.pack("<I", zlib.crc32(body)))
    # The firmware never acts on a v1 frame, however many arrive.
    fw = FirmwareModel(RANGES)
    assert fw.feed(b"".join(_v1_command(s, [1000] * 8) for s in range(300)), 0) == []
    assert not fw.servos_enabled


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda f: f[:-1], "truncated"),
        (lambda f: f + b"\x00", "overlong"),
        (lambda f: b"\x00" + f[1:], "start byte"),
        (lambda f: f[:5] + bytes([f[5] ^ 0x10]) + f[6:], "CRC mismatch"),
        (lambda f: f[:1] + bytes([f[1] ^ 0x01]) + f[2:], "CRC mismatch"),
        (lambda f: f[:-1] + bytes([f[-1] ^ 1]), "CRC mismatch"),
    ],
)
def test_bad_frames_are_rejected_with_reason(mutate, message):
    frame = P.encode_command(7, np.zeros(8))
    with pytest.raises(P.FrameError, match=message):
        P.decode_command(mutate(frame))


def test_every_single_and_double_bit_flip_is_detected():
    frame = P.encode_command(42, np.linspace(-0.5, 0.5, 8))
    value = int.from_bytes(frame[1:], "little")
    bits = 8 * (len(frame) - 1)
    flips = [1 << i for i in range(bits)] + [(1 << i) | (1 << j) for i in range(bits) for j in range(i)]
    for flip in flips:
        bad = frame[:1] + (value ^ flip).to_bytes(len(frame) - 1, "little")
        with pytest.raises(P.FrameError):
            P.decode_command(bad)
        assert P.FrameParser(P.COMMAND_START, P.COMMAND_LEN).feed(bad) == []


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


@pytest.mark.parametrize("joint, bad", [(3, [0.5, -0.5]), (0, [np.nan, 0.5]), (7, [-0.5, np.inf])])
def test_host_refuses_inverted_or_non_finite_ranges(joint, bad):
    # With low > high, clipping would send a limit as the target for every angle.
    ranges = RANGES.copy()
    ranges[joint] = bad
    with pytest.raises(ValueError, match=rf"low <= high; joints \[{joint}\]"):
        P.encode_command(0, np.zeros(8), ranges=ranges)
    with pytest.raises(ValueError, match="low <= high"):
        P.ranges_to_fixed(ranges)


def test_ranges_are_rounded_inwards():
    q = P.ranges_to_fixed(RANGES)
    assert np.all(q[:, 0] / P.ANGLE_SCALE >= RANGES[:, 0]) and np.all(q[:, 1] / P.ANGLE_SCALE <= RANGES[:, 1])
    with pytest.raises(ValueError, match="low <= high"):
        P.ranges_to_fixed(RANGES[:, ::-1])
    with pytest.raises(ValueError, match="hold no multiple"):  # non-empty, but empty once rounded inwards
        P.ranges_to_fixed(np.array([[1.00001, 1.00002]] * 8))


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
    # A newer frame resumes (note: after a leading partial frame).
    (ack,) = fw.feed(_frame(6, -0.1)[1:] + _frame(6, -0.1), 5010)
    assert P.decode_ack(ack).status == P.AckStatus.RESYNC and fw.state == BridgeState.RUN
    np.testing.assert_allclose(fw.targets, -0.1)


@pytest.mark.parametrize("old_seq", [5, 4, 0, 65000])
def test_after_the_hold_an_older_frame_never_becomes_the_target(old_seq):
    # "instead of acting on old commands": a delayed or replayed frame arriving after the watchdog
    # fired is refused like in RUN, and the ack tells a restarted host where to continue.
    fw = FirmwareModel(RANGES)
    fw.feed(_frame(5, 0.25), 1000)
    fw.tick(1000 + WATCHDOG_MS)
    assert fw.state == BridgeState.HOLD
    (ack,) = fw.feed(_frame(old_seq, 0.6), 1300)
    a = P.decode_ack(ack)
    assert (a.status, a.reference) == (P.AckStatus.STALE, 5)
    assert fw.state == BridgeState.HOLD and fw.stale == 1
    np.testing.assert_allclose(fw.targets, 0.25)
    (ack,) = fw.feed(_frame(a.reference + 1, -0.1), 1320)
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
    (ack,) = fw.feed(_frame(1, 0.2), 300)  # same seq after 300 ms of silence: still stale
    assert P.decode_ack(ack).status == P.AckStatus.STALE and fw.state == BridgeState.HOLD
    (ack,) = fw.feed(_frame(2, 0.2), 300)
    assert P.decode_ack(ack).status == P.AckStatus.RESYNC


def _noise(n, p_start, seed=0):
    """``n`` bytes of line noise: each byte 0xA5 with probability ``p_start``, else uniform."""
    rng = np.random.default_rng(seed)
    data = rng.integers(0, 256, n, dtype=np.uint8)
    data[rng.random(n) < p_start] = P.COMMAND_START
    return data.tobytes()


def test_noise_rich_in_start_bytes_never_switches_the_servos_on():
    # Measured on 2^20 bytes of noise, half of them start bytes (~524k candidate frames).
    p_start = 0.5
    noise = _noise(1 << 20, p_start)
    starts = [i for i in range(len(noise) - P.COMMAND_LEN) if noise[i] == P.COMMAND_START]
    # Version 1's rule (CRC-16 over the 18 bytes after a start byte) takes ~n/2^16 windows for frames:
    v1 = sum(
        binascii.crc_hqx(noise[i + 1 : i + 19], 0xFFFF) == int.from_bytes(noise[i + 19 : i + 21], "little")
        for i in starts
    )
    expected_v1 = len(starts) / 2**16
    assert 0.25 * expected_v1 <= v1 <= 3 * expected_v1
    # Version 2 first needs the version byte after the start byte: rarer than 1/256 in such noise ...
    version_ok = sum(noise[i + 1] == P.PROTOCOL_VERSION for i in starts) / len(starts)
    expected = (1 - p_start) / 256
    assert abs(version_ok - expected) < 5 * np.sqrt(expected / len(starts))
    # ... and then a CRC-32 match: residual false-accept rate version_ok * 2^-32 <= 2^-40 per start byte.
    assert version_ok * 2.0**-32 <= 2.0**-40
    fw = FirmwareModel(RANGES)
    assert fw.feed(noise, 0) == [] and not fw.servos_enabled and fw.state == BridgeState.BOOT
    assert fw.parser.discarded + fw.parser.pending == len(noise)


# -- motion frames (firmware/meped_dnn_cpg) ---------------------------------------------------------------
OBS_LAYOUT = [{"name": n, "size": k, "unit": "-"} for n, k in (("joint_pos", 8), ("joint_pos_delta", 8),
              ("orientation", 4), ("angular_velocity", 3), ("linear_acceleration", 3))]  # fmt: skip


def test_motion_frame_layout_and_round_trip():
    cmd, sen = np.array([1.0, 0.0, 0.06, 0.0]), np.arange(10) * 0.5 - 2.0
    frame = P.encode_motion(258, cmd, sen)
    assert len(frame) == P.motion_frame_len(4, 10) == 4 + 56 + 4
    assert frame[0] == P.MOTION_START == 0xA6 and frame[1] == P.MOTION_PROTOCOL_VERSION == 3
    assert frame[2:4] == bytes([2, 1])
    assert struct.unpack("<4f", frame[4:20]) == tuple(np.float32(cmd))  # float32 little-endian
    assert struct.unpack("<f", frame[20:24])[0] == -2.0
    assert int.from_bytes(frame[-4:], "little") == zlib.crc32(frame[1:-4])
    m = P.decode_motion(frame, 4, 10)
    assert m.seq == 258 and np.array_equal(m.command, np.float32(cmd)) and np.array_equal(m.sensors, np.float32(sen))
    # Another policy's widths: a wrong length, not a silent misreading.
    with pytest.raises(P.FrameError, match="must be 60 bytes"):
        P.decode_motion(frame, 3, 10)
    assert [f["name"] for f in P.sensor_layout(OBS_LAYOUT)] == ["orientation", "angular_velocity",
                                                                "linear_acceleration"]  # fmt: skip


def test_motion_frame_refuses_bad_values_and_flipped_bits():
    with pytest.raises(ValueError, match="finite"):
        P.encode_motion(1, [1.0, np.nan, 0.0], np.zeros(10))
    with pytest.raises(ValueError, match=r"command\[0\] = 1e\+39 is beyond \+-10000\.0"):
        P.encode_motion(1, [1e39], np.zeros(1))  # not even a float32
    with pytest.raises(ValueError, match="1..61 values"):
        P.encode_motion(1, np.zeros(40), np.zeros(40))
    frame = P.encode_motion(7, [0.1, 0.2, 0.3], np.ones(10))
    for i in range(1, len(frame)):
        for bit in range(8):
            bad = bytearray(frame)
            bad[i] ^= 1 << bit
            assert P.FrameParser(P.MOTION_START, len(frame), P.MOTION_PROTOCOL_VERSION).feed(bytes(bad)) == []
    assert P.FrameParser(P.MOTION_START, len(frame), P.MOTION_PROTOCOL_VERSION).feed(frame) == [frame]


def test_motion_ack_carries_the_echo_and_version_2_is_refused():
    # Protocol version 3 of the motion link: the 14-byte ack adds the HC-SR04's echo (us) to the command ack's
    # fields; the range is the echo's sound path halved (343 m/s), ECHO_NONE none. A version-2 motion frame or ack
    # (the firmware before the echo) is refused by name, and the command link keeps version 2.
    ack = P.encode_motion_ack(513, P.AckStatus.ACCEPTED, 512, 5831)
    assert len(ack) == P.MOTION_ACK_LEN == 14 and ack[0] == P.ACK_START and ack[1] == 3
    assert struct.unpack("<BHBBHH", ack[1:10]) == (3, 513, 0, 0, 512, 5831)
    assert int.from_bytes(ack[-4:], "little") == zlib.crc32(ack[1:-4])
    a = P.decode_motion_ack(ack)
    assert (a.seq, a.status, a.reference, a.echo_us) == (513, P.AckStatus.ACCEPTED, 512, 5831)
    assert abs(a.range_m - 1.0) < 1e-4 and P.decode_ack(P.encode_ack(1, P.AckStatus.ACCEPTED)).range_m is None
    assert P.decode_motion_ack(P.encode_motion_ack(1, P.AckStatus.RESYNC)).range_m is None  # ECHO_NONE
    for r in (0.02, 0.5, 1.234, 4.5):
        assert abs(P.echo_to_range(P.range_to_echo(r)) - r) <= 0.5e-6 * P.SPEED_OF_SOUND / 2 + 1e-12
    for bad in (-0.1, float("nan"), 6.0):
        with pytest.raises(ValueError, match="range_m must be finite"):
            P.range_to_echo(bad)
    for bad in (-1, 65536, 1.5, True):
        with pytest.raises(ValueError, match="echo_us must be an integer"):
            P.encode_motion_ack(1, P.AckStatus.ACCEPTED, 0, bad)
    body = struct.pack("<BHBBHH", 2, 513, 0, 0, 512, 5831)
    with pytest.raises(P.ProtocolVersionError, match="motion ack frame has protocol version 2; this side speaks "
                                                     "version 3"):  # fmt: skip
        P.decode_motion_ack(bytes([P.ACK_START]) + body + struct.pack("<I", zlib.crc32(body)))
    v2 = _forged_motion(4, _good(4), version=2)
    with pytest.raises(P.ProtocolVersionError, match="motion frame has protocol version 2"):
        P.decode_motion(v2, 4, 10)
    assert P.FrameParser(P.MOTION_START, len(v2), P.MOTION_PROTOCOL_VERSION).feed(v2) == []
    with pytest.raises(P.FrameError, match="must be 14 bytes"):
        P.decode_motion_ack(P.encode_ack(1, P.AckStatus.ACCEPTED))


def _motion(seq, cmd=(1.0, 0.0, 0.05, 0.0), sen=None):
    return P.encode_motion(seq, cmd, np.arange(10, dtype=float) if sen is None else sen)


def test_motion_model_steps_on_the_hosts_frames_and_builds_the_observation():
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4)
    m.tick(0)
    assert not m.step_due(0) and not m.servos_enabled  # BOOT: no policy, servos limp
    (ack,) = m.feed(_motion(5), 3)
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC and m.restarts == 1
    assert P.decode_motion_ack(ack).echo_us == P.ECHO_NONE  # no HC-SR04 reading yet
    assert m.step_due(3)  # a (re)start steps at once
    obs = m.observation()
    assert obs.shape == (26,) and np.all(obs[:16] == 0)
    assert np.array_equal(obs[16:], np.arange(10, dtype=np.float32))  # the host's readings, in layout order
    first = np.array([1000, -2000, 0, 0, 0, 0, 0, 30000], dtype=np.int16)  # the last one beyond the range
    assert m.apply(first, 3) == 1 << 7
    assert not m.step_due(27) and m.step_due(28)  # no frame since: 25 ms after the last step
    m.feed(_motion(6), 10)
    assert not m.step_due(17) and m.step_due(18)  # a frame since: at once, but not before 15 ms after the last step
    obs = m.observation()
    np.testing.assert_allclose(obs[:8], m.targets, atol=1e-7)
    np.testing.assert_allclose(obs[8:16], m.targets, atol=1e-7)  # change since the previous step (from 0)
    m.apply(first // 2, 23)
    assert not m.pending and not m.step_due(47) and m.step_due(48)
    moved = (m.targets_q.astype(int) - m.prev_targets_q) / P.ANGLE_SCALE  # the clamped targets' change
    assert moved[0] == -0.05 and moved[7] == 0.0
    np.testing.assert_allclose(m.observation()[8:16], moved, atol=1e-6)
    # A stale frame changes nothing; a newer one replaces the command and sensors.
    m.measure_echo(2915)  # the HC-SR04 read 0.5 m: every ack from then on carries it, the stale one's too
    (ack,) = m.feed(_motion(4, cmd=(1.0, 0.0, 0.09, 0.0)), 30)
    assert m.command[2] == np.float32(0.05) and not m.pending  # a stale frame does not pace a step
    assert P.decode_motion_ack(ack).echo_us == 2915 and abs(P.decode_motion_ack(ack).range_m - 0.5) < 1e-3
    for bad in (-1, 65535, 2.5, True):
        with pytest.raises(ValueError, match="echo_us must be None or an integer"):
            m.measure_echo(bad)
    m.measure_echo(None)
    assert m.echo_us == P.ECHO_NONE
    m.feed(_motion(8, cmd=(1.0, 0.0, 0.09, 0.0)), 31)
    assert m.command[2] == np.float32(0.09)


def test_motion_model_holds_after_the_watchdog_and_restarts_the_policy():
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4)
    for bad in ((0, 25), (16, 15), (15.0, 25), (True, 25)):
        with pytest.raises(ValueError, match="step_min_ms and step_max_ms"):
            MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, step_min_ms=bad[0], step_max_ms=bad[1])
    m.feed(_motion(1), 0)
    m.apply(np.full(8, 500, np.int16), 0)
    m.tick(200)
    assert m.state == BridgeState.HOLD and not m.step_due(400)  # no policy step: the targets hold
    assert np.all(m.targets_q == 500)
    (ack,) = m.feed(_motion(1), 401)  # the old frame again: ignored
    assert P.decode_motion_ack(ack).status == P.AckStatus.STALE and m.state == BridgeState.HOLD
    (ack,) = m.feed(_motion(2), 402)
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC and m.restarts == 2 and m.step_due(402)
    assert np.all(m.observation()[8:16] == 0)  # restart: no joint change carried over the hold
    with pytest.raises(ValueError, match="lacks"):
        MotionFirmwareModel(RANGES, OBS_LAYOUT[2:], motion_dim=4)


def test_motion_model_gates_its_targets_into_the_stand_pose_while_the_command_stands():
    # MotionFirmwareModel(stance=...): a step on a standing command moves the blend up by one of its steps, a walking
    # one down; a (re)start's step starts all or nothing; the targets are blended before the clamp.
    from meped_rl.bridge.firmware_model import MotionFirmwareModel, StanceGateSpec

    gate = StanceGateSpec(v_at=2, w_at=0, stand_speed=0.012, stand_yaw_rate=0.05, steps=4)
    assert gate.weights().tolist() == [65536, 55296, 32768, 10240, 0]  # (1 - s) 2^16 at b = 0, 1/4, ... 1
    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, stance=gate)
    a = np.array([1000, -2000, 0, 0, 0, 0, 0, 30000], dtype=np.int16)  # the last beyond its range
    m.feed(_motion(1, cmd=(0.0, 0.0, 0.0, 0.0)), 0)  # a restart standing: the pose at once
    assert m.apply(a, 0) == 0 and np.all(m.targets_q == 0) and m.stance_k == 4
    ks, t = [], 0
    for seq, v in enumerate([0.1] * 5 + [0.011] * 2, start=2):
        t += 20
        m.feed(_motion(seq, cmd=(0.0, 0.0, v, 0.0)), t)
        m.apply(a, t)
        ks.append(m.stance_k)
    assert ks == [3, 2, 1, 0, 0, 1, 2] and m.targets_q.tolist() == [500, -1000, 0, 0, 0, 0, 0, m.ranges_q[7, 1]]
    for bad in (dict(steps=0), dict(steps=256), dict(v_at=1, w_at=1), dict(stand_speed=0.0), dict(steps=2.0)):
        with pytest.raises(ValueError):
            StanceGateSpec(**{**dict(v_at=0, w_at=1, stand_speed=0.012, stand_yaw_rate=0.05, steps=25), **bad})
    with pytest.raises(ValueError, match="within the command's 4 values"):
        MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, stance=StanceGateSpec(0, 4, 0.012, 0.05, 25))
    assert StanceGateSpec.for_command([{"name": "command", "size": 2}], 0.02, 0.5) is None


# -- forged motion frames: valid CRC, values the firmware must not act on ------------------------------------
def _forged_motion(seq, values, start=P.MOTION_START, version=P.MOTION_PROTOCOL_VERSION):
    """A motion frame built from the wire format alone (struct, zlib), bypassing encode_motion's checks."""
    body = struct.pack("<BH", version, seq) + struct.pack(f"<{len(values)}f", *values)
    return bytes([start]) + body + struct.pack("<I", zlib.crc32(body))


LIMITS = np.array([[-1.0, 1.0], [-1.0, 1.0], [0.0, 0.235], [-0.5, 0.5]])  # heading (2), v_forward, yaw_rate


def _good(seq, v=0.05):
    return [1.0, 0.0, v, 0.0] + list(np.arange(10, dtype=float))


@pytest.mark.parametrize(("at", "value", "field", "why"), [
    (2, float("nan"), r"command\[2\]", "is not finite"),
    (3, float("-inf"), r"command\[3\]", "is not finite"),
    (2, 5.0, r"command\[2\]", r"is outside its range \[0\.0, 0\.235\]"),
    (2, -0.001, r"command\[2\]", r"is outside its range \[0\.0, 0\.235\]"),
    (3, 0.5000001, r"command\[3\]", r"is outside its range \[-0\.5, 0\.5\]"),
    (6, 1e30, r"orientation\[2\]", r"is beyond \+-10000\.0 \(MOTION_VALUE_MAX\)"),
    (12, float("inf"), r"linear_acceleration\[1\]", "is not finite"),
    (13, -2e4, r"linear_acceleration\[2\]", r"is beyond \+-10000\.0"),
])  # fmt: skip
def test_forged_motion_frames_are_dropped_like_corrupt_ones(at, value, field, why):
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, command_limits=LIMITS)
    forged = _good(7)
    forged[at] = value
    assert m.feed(_forged_motion(7, forged), 0) == []  # in BOOT: no ack, the servos stay off
    assert m.state == BridgeState.BOOT and m.accepted == 0 and m.rejected == 1
    carried = re.escape(repr(float(np.float32(value))))  # the value as the frame carries it (float32)
    assert re.match(rf"motion frame 7 dropped: {field} = {carried} {why}", m.last_rejection), m.last_rejection
    (ack,) = m.feed(_forged_motion(8, _good(8)), 10)  # the next good frame: accepted, from BOOT
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC and m.command[2] == np.float32(0.05)
    # In RUN: the forged frame is not applied, its sequence number not taken, the watchdog not fed.
    assert m.feed(_forged_motion(9, forged), 150) == []
    assert m.command[2] == np.float32(0.05) and np.array_equal(m.sensors, np.arange(10, dtype=np.float32))
    assert m.last_seq == 8 and m.rejected == 2
    m.tick(10 + WATCHDOG_MS)
    assert m.state == BridgeState.HOLD  # as if nothing had come since the good frame
    (ack,) = m.feed(_forged_motion(9, _good(9, 0.06)), 220)  # the dropped number is still free
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC and m.command[2] == np.float32(0.06)
    # The host refuses to send what the firmware would drop, naming the value as it was given (the
    # host's encoder knows no layout: sensors by index).
    host_field = field if at < 4 else rf"sensors\[{at - 4}\]"
    given = re.escape(repr(float(value)))
    with pytest.raises(ValueError, match=rf"^motion frame refused: {host_field} = {given} {why}"):
        P.encode_motion(10, forged[:4], forged[4:], command_limits=LIMITS)


def test_the_command_limits_are_met_exactly():
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, command_limits=LIMITS)
    edge = [-1.0, 1.0, 0.235, -0.5] + [-1e4, 1e4] + [0.0] * 8  # float32(0.235) is the limit's float32
    (ack,) = m.feed(P.encode_motion(1, edge[:4], edge[4:], command_limits=LIMITS), 0)
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC and m.command[2] == np.float32(0.235)
    beyond = list(edge)
    beyond[2] = float(np.nextafter(np.float32(0.235), np.float32(1)))  # one float32 step above
    assert m.feed(_forged_motion(2, beyond), 5) == [] and m.rejected == 1
    # Without the export's limits, only the absurd is refused.
    free = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4)
    assert len(free.feed(_forged_motion(1, [5.0, -9999.0, 0.0, 0.0] + [0.0] * 10), 0)) == 1
    assert free.feed(_forged_motion(2, [5.0, -10001.0, 0.0, 0.0] + [0.0] * 10), 1) == [] and free.rejected == 1
    for bad in ([[0.0, 1.0]] * 3, [[0.0, np.nan]] * 4, [[1.0, 0.0]] * 4, [[0.0, 1e5]] * 4):
        with pytest.raises(ValueError, match="command_limits must"):
            MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, command_limits=np.array(bad))


def test_motion_frames_of_another_shape_or_a_bad_crc_or_sequence_are_not_applied():
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    m = MotionFirmwareModel(RANGES, OBS_LAYOUT, motion_dim=4, command_limits=LIMITS)
    (ack,) = m.feed(_forged_motion(5, _good(5)), 0)
    assert P.decode_motion_ack(ack).status == P.AckStatus.RESYNC
    crc_bad = bytearray(_forged_motion(6, _good(6, 0.2)))
    crc_bad[-1] ^= 0x01
    forged = [
        _forged_motion(6, _good(6, 0.2)[:-1]),  # one value short: another policy's frame, its own CRC valid
        _forged_motion(6, _good(6, 0.2) + [0.0]),  # one value more
        bytes(crc_bad),
        _forged_motion(6, _good(6, 0.2), version=1),  # another protocol version
        _forged_motion(6, _good(6, 0.2), start=P.COMMAND_START),  # a joint-target frame's start byte
        _forged_motion(6, _good(6, 0.2))[:-5],  # truncated
    ]
    for i, frame in enumerate(forged):
        assert m.feed(frame, 1 + i) == [], i
    assert m.feed(_forged_motion(5, _good(5, 0.2)), 10) != []  # a replay: acked STALE ...
    assert m.stale == 1 and m.accepted == 1 and m.command[2] == np.float32(0.05)  # ... nothing applied
    (ack,) = m.feed(b"\x00" * 3 + _forged_motion(6, _good(6, 0.1)), 20)  # a good frame after all that is found
    assert P.decode_motion_ack(ack).status == P.AckStatus.ACCEPTED and m.command[2] == np.float32(0.1)


@pytest.mark.parametrize(("command", "what"), [
    ([1.0, True, 0.0], r"command\[1\] must be a real number, got True"),
    (np.array([1.0, 0.5j]), "command must be real numbers .* got dtype complex128"),
    (np.array([True, False]), "command must be real numbers .* got dtype bool"),
    (["0.1"], "command must be real numbers .* got dtype <U3"),
    ([0.1, 1j], r"command\[1\] must be a real number, got 1j"),
])  # fmt: skip
def test_motion_values_must_be_real_numbers_not_cast(command, what):
    with pytest.raises(ValueError, match=what):
        P.encode_motion(1, command, np.zeros(3))
    with pytest.raises(ValueError, match=what.replace("command", "sensors")):
        P.encode_motion(1, [0.0], command)
    assert P.encode_motion(1, np.array([1, 0], dtype=np.int64), np.zeros(3, np.float32))  # integers are numbers


@pytest.mark.parametrize("seq", [1.5, True, "1", None, -1, 65536])
def test_a_sequence_number_must_be_an_integer_in_range(seq):
    # Before: 1.5 was sent as 1 without a word, and "1" or None raised from int().
    with pytest.raises(ValueError, match=r"sequence number must be an integer in \[0, 65535\], got"):
        P.encode_command(seq, np.zeros(8))


@pytest.mark.parametrize("decode, args", [("decode_command", ()), ("decode_ack", ()), ("decode_motion", (2, 14))])
def test_decoders_refuse_what_is_not_bytes(decode, args):
    # Before: a str reached the start-byte check's format code ("Unknown format code 'X'").
    with pytest.raises(P.FrameError, match="frame must be bytes .* got str"):
        getattr(P, decode)("not a frame", *args)


def test_the_firmware_model_names_a_bad_argument():
    # Before: TypeErrors from deep code ("'str' object cannot be interpreted as an integer", "'<=' not supported").
    model = FirmwareModel(np.tile([[-1.0, 1.0]], (8, 1)))
    with pytest.raises(ValueError, match="feed: data must be the bytes received, got str"):
        model.feed("not bytes", 0)
    with pytest.raises(ValueError, match="feed: now_ms must be an integer"):
        model.feed(b"", float("nan"))
    for bad in (None, 0, 1.5, True):
        with pytest.raises(ValueError, match="watchdog_ms must be a positive integer"):
            FirmwareModel(np.tile([[-1.0, 1.0]], (8, 1)), watchdog_ms=bad)
    with pytest.raises(ValueError, match="joint ranges must be numbers"):
        FirmwareModel([["a", "b"]] * 8)
