"""The Arduino firmware: its C core against the Python model, its header against the MJCF, and a
build of the sketch for the ATmega2560."""

from __future__ import annotations

import binascii
import ctypes
import importlib.util
import os
import re
import shutil
import struct
import subprocess
import zlib
from pathlib import Path

import numpy as np
import pytest

from meped_rl.assets import ACTUATOR_NAMES, actuator_ranges
from meped_rl.bridge import protocol as P
from meped_rl.bridge.firmware_model import FirmwareModel

ROOT = Path(__file__).resolve().parents[1]
SKETCH = ROOT / "firmware" / "meped_servo_bridge"
FIRMWARE_VARIANT = "meped"  # the MJCF variant joint_config.h is generated from (the generator's default)
RANGES = actuator_ranges(FIRMWARE_VARIANT)


class _Bridge(ctypes.Structure):
    _fields_ = [
        ("buf", ctypes.c_uint8 * 24),
        ("len", ctypes.c_uint8),
        ("state", ctypes.c_uint8),
        ("last_seq", ctypes.c_uint16),
        ("last_accept_ms", ctypes.c_uint32),
        ("watchdog_ms", ctypes.c_uint32),
        ("lo", ctypes.c_int16 * 8),
        ("hi", ctypes.c_int16 * 8),
        ("target", ctypes.c_int16 * 8),
        ("accepted", ctypes.c_uint32),
        ("stale", ctypes.c_uint32),
        ("discarded", ctypes.c_uint32),
    ]


@pytest.fixture(scope="module")
def core(tmp_path_factory):
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        why = "no host C compiler (cc/gcc) to build firmware/meped_servo_bridge/bridge_core.c"
        # CI (CI=true) has a compiler: its absence there is a broken image, to fail rather than skip.
        if os.environ.get("CI", "").lower() not in ("", "0", "false"):
            pytest.fail(f"{why} (CI={os.environ['CI']!r})")
        pytest.skip(why)
    lib = tmp_path_factory.mktemp("core") / "bridge_core.so"
    cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC",
           str(SKETCH / "bridge_core.c"), "-o", str(lib)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    so.bridge_feed.restype = ctypes.c_uint8
    so.bridge_feed.argtypes = [ctypes.POINTER(_Bridge), ctypes.c_uint8, ctypes.c_uint32, ctypes.c_char_p]
    so.bridge_tick.argtypes = [ctypes.POINTER(_Bridge), ctypes.c_uint32]
    so.bridge_crc32.restype = ctypes.c_uint32
    so.bridge_crc32.argtypes = [ctypes.c_char_p, ctypes.c_uint8]
    so.bridge_sizeof.restype = ctypes.c_uint16
    assert so.bridge_sizeof() == ctypes.sizeof(_Bridge)
    return so


def _new(core, ranges=RANGES, watchdog_ms=200):
    q = P.ranges_to_fixed(ranges)
    b = _Bridge()
    lo = (ctypes.c_int16 * 8)(*map(int, q[:, 0]))
    hi = (ctypes.c_int16 * 8)(*map(int, q[:, 1]))
    core.bridge_init(ctypes.byref(b), lo, hi, ctypes.c_uint32(watchdog_ms))
    return b


def _truncate_or_flip(data: bytes, kind: int, rng: np.random.Generator) -> bytes:
    """``data`` cut short (kind 0) or with one bit flipped (kind 1); unchanged for any other kind."""
    if kind == 0:
        return data[: rng.integers(1, len(data))]
    if kind == 1:
        bad = bytearray(data)
        bad[rng.integers(0, len(bad))] ^= 1 << int(rng.integers(0, 8))
        return bytes(bad)
    return data


def _random_session(rng, n_events):
    """Frames with in-order, repeated and old sequence numbers, out-of-range angles, corruption,
    truncation and garbage, at times with gaps that sometimes exceed the watchdog."""
    t, seq, events = 0, int(rng.integers(0, 65536)), []
    for _ in range(n_events):
        t += int(rng.choice([1, 5, 20, 20, 20, 150, 199, 200, 250]))
        seq = (seq + int(rng.choice([1, 1, 1, 2, 0, -1, -3, 40000]))) % 65536
        data = P.encode_command(seq, rng.uniform(-1.5, 1.5, 8))
        kind = rng.integers(0, 10)
        data = _truncate_or_flip(data, kind, rng)
        if kind == 2:
            data = bytes(rng.integers(0, 256, rng.integers(1, 30), dtype=np.uint8)) + data
        events.append((t, data))
    return events


def test_c_core_matches_python_model_byte_for_byte(core):
    rng = np.random.default_rng(0)
    events = _random_session(rng, 3000)
    model, c = FirmwareModel(RANGES), _new(core)
    ack = ctypes.create_string_buffer(P.ACK_LEN)
    seen_states = set()
    stale_in_hold = 0
    for t, data in events:
        model.tick(t)
        held = model.state == 2
        model_acks = model.feed(data, t)
        expected = b"".join(model_acks)
        got = _feed(core, c, data, t, ack)
        core.bridge_tick(ctypes.byref(c), t)
        assert got == expected
        assert c.state == int(model.state)
        assert list(c.target) == model.targets_q.tolist()
        assert c.discarded + c.len == model.parser.discarded + model.parser.pending
        seen_states.add(int(model.state))
        stale_in_hold += any(P.decode_ack(a).status == P.AckStatus.STALE for a in model_acks) and held
    assert seen_states == {1, 2}  # both RUN and HOLD were exercised
    assert stale_in_hold > 0  # and old frames arriving during the hold
    assert (c.accepted, c.stale) == (model.accepted, model.stale) and model.stale > 0


def test_c_crc_matches(core):
    assert core.bridge_crc32(b"123456789", 9) == 0xCBF43926  # the CRC-32/ISO-HDLC catalogue value
    data = bytes(np.random.default_rng(1).integers(0, 256, 255, dtype=np.uint8))
    assert core.bridge_crc32(data, len(data)) == zlib.crc32(data)


def _feed(core, c, data, t, ack):
    out = b""
    for byte in data:
        n = core.bridge_feed(ctypes.byref(c), byte, t, ack)
        out += ack.raw[:n]
    return out


def _motion_feed(so, c, data, t, ack):
    """The acknowledgements motion_core.c answers ``data`` with, fed a byte at a time at ``t`` ms."""
    out = b""
    for byte in data:
        n = so.motion_feed(ctypes.byref(c), byte, t, ack)
        out += ack.raw[:n]
    return out


def test_c_core_ignores_noise_rich_in_start_bytes_and_old_frames(core):
    # Half the bytes are start bytes: version 1 (CRC-16) took one window in 2^16 for a frame and
    # switched the servos on; version 2 needs the version byte and a CRC-32 (see test_protocol.py).
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 256, 1 << 18, dtype=np.uint8)
    noise[rng.random(noise.size) < 0.5] = P.COMMAND_START
    v1 = b"".join(b"\xa5" + body + binascii.crc_hqx(body, 0xFFFF).to_bytes(2, "little")
                  for body in (struct.pack("<H8h", s, *[1000] * 8) for s in range(100)))  # fmt: skip
    c = _new(core)
    ack = ctypes.create_string_buffer(P.ACK_LEN)
    assert _feed(core, c, noise.tobytes() + v1, 0, ack) == b""
    assert c.state == 0 and c.accepted == 0  # BOOT: the servo outputs were never switched on
    assert c.discarded + c.len == noise.size + len(v1)
    # A valid frame after all that is still found.
    (a,) = FirmwareModel(RANGES).feed(P.encode_command(9, np.zeros(8)), 0)
    assert _feed(core, c, P.encode_command(9, np.zeros(8)), 0, ack) == a and c.state == 1


def test_joint_config_header_matches_mjcf():
    spec = importlib.util.spec_from_file_location("make_firmware_config", ROOT / "tools" / "make_firmware_config.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    text = gen.render_joint_config(RANGES, ACTUATOR_NAMES, FIRMWARE_VARIANT)
    assert (SKETCH / "joint_config.h").read_text() == text, (
        "firmware/meped_servo_bridge/joint_config.h is out of date: "
        "run python tools/make_firmware_config.py"
    )


def test_sketch_builds_for_atmega2560(tmp_path):
    missing = [
        what
        for what, ok in [
            ("gcc-avr (avr-gcc)", shutil.which("avr-gcc")),
            ("make", shutil.which("make")),
            ("arduino-mk (/usr/share/arduino/Arduino.mk)", Path("/usr/share/arduino/Arduino.mk").exists()),
            ("arduino-core-avr", Path("/usr/share/arduino/hardware/arduino/avr/cores/arduino").is_dir()),
            ("avr-libc", Path("/usr/lib/avr/include/avr/io.h").exists()),
        ]
        if not ok
    ]
    if missing:
        pytest.skip("AVR toolchain absent (apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk): "
                    + ", ".join(missing))  # fmt: skip
    r = subprocess.run(["make", "-C", str(SKETCH), f"OBJDIR={tmp_path}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    hexfile = tmp_path / "meped_servo_bridge.hex"
    assert hexfile.exists() and hexfile.read_text().startswith(":")
    # Our own sources compile without warnings (the Arduino core's are not ours).
    names = ("meped_servo_bridge.ino", "bridge_core", "_config.h")
    log = (r.stdout + r.stderr).splitlines()
    ours = [line for line in log if "warning" in line and any(n in line for n in names)]
    assert not ours, "\n".join(ours)
    # The image fits the Mega 2560 (256 KiB flash, 8 KiB SRAM); avr-size reports the sections.
    elf = tmp_path / "meped_servo_bridge.elf"
    size = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in size.stdout.splitlines()[1].split()[:3])
    assert text + data < 256 * 1024 - 8 * 1024 and data + bss < 8 * 1024


# -- the DNN-CPG firmware's motion core (firmware/meped_dnn_cpg/motion_core.c) -------------------------------
DNN = ROOT / "firmware" / "meped_dnn_cpg"


def _motion_core(out_dir: Path, m: int = 4, command_limits: np.ndarray | None = None,
                 cmd_layout: list[dict] | None = None):  # fmt: skip
    """The motion core compiled for the host with the C export of a small core of an ``m``-number command (one field
    ``command``, no stance gate, unless ``cmd_layout`` is given; with ``command_limits`` recorded when given), and
    its layout."""
    import torch

    from meped_rl.export.c import render
    from meped_rl.export.pipeline import observation_layout
    from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no host C compiler (cc/gcc) to build firmware/meped_dnn_cpg/motion_core.c")
    torch.manual_seed(0)
    core = DNNCPG(num_oscillators=4, motion_dim=m, motion_hidden=(8,), robot_hidden=(8,), mlp_hidden=(8,)).eval()
    cmd_layout = cmd_layout or [{"name": "command", "size": m, "unit": "-"}]
    layout = observation_layout(ROBOT_STATE_KEYS)
    rng = np.random.default_rng(0)
    d = render.write_c_export(core, out_dir, (rng.normal(size=(20, 26)), np.full((20, m), 0.1)), layout, cmd_layout,
                              command_limits=command_limits)  # fmt: skip
    lib = d / "motion_core.so"
    cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", f"-I{d}", f"-I{SKETCH}",
           str(DNN / "motion_core.c"), str(SKETCH / "bridge_core.c"), "-o", str(lib)]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    so = ctypes.CDLL(str(lib))
    k = sum(f["size"] for f in P.sensor_layout(layout))

    class Motion(ctypes.Structure):
        _fields_ = [("buf", ctypes.c_uint8 * P.motion_frame_len(m, k)), ("len", ctypes.c_uint8),
                    ("state", ctypes.c_uint8), ("fresh", ctypes.c_uint8), ("pending", ctypes.c_uint8),
                    ("last_seq", ctypes.c_uint16), ("echo_us", ctypes.c_uint16), ("last_accept_ms", ctypes.c_uint32),
                    ("watchdog_ms", ctypes.c_uint32), ("last_step_ms", ctypes.c_uint32), ("crc", ctypes.c_uint32),
                    ("lo", ctypes.c_int16 * 8), ("hi", ctypes.c_int16 * 8),
                    ("target", ctypes.c_int16 * 8), ("prev_target", ctypes.c_int16 * 8),
                    ("command", ctypes.c_float * m), ("sensors", ctypes.c_float * k),
                    ("accepted", ctypes.c_uint32), ("stale", ctypes.c_uint32), ("discarded", ctypes.c_uint32),
                    ("restarts", ctypes.c_uint32), ("steps", ctypes.c_uint32),
                    ("rejected", ctypes.c_uint32), ("stance", ctypes.c_uint8)]  # fmt: skip

    so.motion_sizeof.restype = ctypes.c_uint16
    assert so.motion_sizeof() == ctypes.sizeof(Motion)
    so.motion_feed.restype = ctypes.c_uint8
    so.motion_feed.argtypes = [ctypes.POINTER(Motion), ctypes.c_uint8, ctypes.c_uint32, ctypes.c_char_p]
    so.motion_tick.argtypes = [ctypes.POINTER(Motion), ctypes.c_uint32]
    so.motion_step_due.restype = ctypes.c_uint8
    so.motion_step_due.argtypes = [ctypes.POINTER(Motion), ctypes.c_uint32]
    so.motion_apply.restype = ctypes.c_uint8
    so.motion_apply.argtypes = [ctypes.POINTER(Motion), ctypes.POINTER(ctypes.c_int16), ctypes.c_uint32]
    return so, Motion, layout, m, k


def _started(so, Motion, layout, m, command_limits=None):
    """``(C state, MotionFirmwareModel, ack buffer)``: ``motion_core.c``'s state initialised with the joint ranges
    and the 200 ms watchdog, and the Python model of the same firmware beside it."""
    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    q = P.ranges_to_fixed(RANGES)
    c = Motion()
    so.motion_init(ctypes.byref(c), (ctypes.c_int16 * 8)(*map(int, q[:, 0])), (ctypes.c_int16 * 8)(*map(int, q[:, 1])),
                   ctypes.c_uint32(200))  # fmt: skip
    model = MotionFirmwareModel(RANGES, layout, motion_dim=m, command_limits=command_limits)
    return c, model, ctypes.create_string_buffer(P.MOTION_ACK_LEN)


@pytest.fixture(scope="module")
def motion(tmp_path_factory):
    return _motion_core(tmp_path_factory.mktemp("export"))


def test_motion_core_matches_the_python_model(motion):
    so, Motion, layout, m, k = motion
    c, model, ack = _started(so, Motion, layout, m)
    rng = np.random.default_rng(0)
    obs = (ctypes.c_float * 26)()
    t, seq, steps, states = 0, 100, 0, set()
    for _ in range(2500):
        t += int(rng.choice([1, 7, 14, 15, 20, 20, 21, 25, 150, 250]))
        seq = (seq + int(rng.choice([1, 1, 1, 0, -2, 3]))) % 65536
        data = P.encode_motion(seq, rng.normal(size=m), rng.normal(size=k))
        kind = rng.integers(0, 8)
        data = _truncate_or_flip(data, kind, rng)
        if kind == 2:
            data = bytes([P.MOTION_START]) + bytes(rng.integers(0, 256, 9, dtype=np.uint8)) + data
        if rng.random() < 0.05:  # the HC-SR04 measured (or timed out): every ack from then on carries it
            echo = None if rng.random() < 0.3 else int(rng.integers(0, 30000))
            model.measure_echo(echo)
            c.echo_us = P.ECHO_NONE if echo is None else echo
        model.tick(t)
        expected = b"".join(model.feed(data, t))
        got = _motion_feed(so, c, data, t, ack)
        so.motion_tick(ctypes.byref(c), t)
        assert got == expected and c.state == int(model.state)
        due = model.step_due(t)
        assert bool(so.motion_step_due(ctypes.byref(c), t)) == due
        if due:
            so.motion_observation(ctypes.byref(c), obs)
            np.testing.assert_allclose(np.frombuffer(obs, np.float32), model.observation(), rtol=0, atol=1e-7)
            targets = rng.integers(-12000, 12000, 8).astype(np.int16)
            mask = so.motion_apply(ctypes.byref(c), targets.ctypes.data_as(ctypes.POINTER(ctypes.c_int16)), t)
            assert mask == model.apply(targets, t)
            steps += 1
        assert list(c.target) == model.targets_q.tolist()
        assert (c.accepted, c.stale, c.restarts, c.steps) == (model.accepted, model.stale, model.restarts, model.steps)
        assert c.discarded + c.len == model.parser.discarded + model.parser.pending
        assert (bool(c.pending), bool(c.fresh)) == (model.pending, model.fresh)
        states.add(int(model.state))
    assert states == {1, 2} and steps > 100 and model.restarts > 1 and model.stale > 0


def test_motion_core_drops_forged_frames_as_the_model_does(motion):
    so, Motion, layout, m, k = motion
    c, model, ack = _started(so, Motion, layout, m)
    for seq, bad in enumerate([float("nan"), float("inf"), 1e30]):
        body = struct.pack("<BH", P.MOTION_PROTOCOL_VERSION, seq) + struct.pack(f"<{m + k}f", bad, *[0.0] * (m + k - 1))
        frame = bytes([P.MOTION_START]) + body + struct.pack("<I", zlib.crc32(body))  # a valid CRC
        expected = b"".join(model.feed(frame, seq))
        got = _motion_feed(so, c, frame, seq, ack)
        assert expected == b"" and model.rejected == seq + 1
        assert got == expected and c.state == int(model.state) == 0, f"the C core acted on a frame carrying {bad}"
        assert c.rejected == model.rejected and c.accepted == 0


def _frame(seq: int, values: list[float]) -> bytes:
    body = struct.pack("<BH", P.MOTION_PROTOCOL_VERSION, seq) + struct.pack(f"<{len(values)}f", *values)
    return bytes([P.MOTION_START]) + body + struct.pack("<I", zlib.crc32(body))  # a valid CRC


def test_motion_core_refuses_commands_outside_the_exports_ranges(tmp_path):
    # motion_core.c reads the export's command ranges (DNN_CPG_CMD_LOW_INIT / HIGH_INIT of dnn_cpg_model.h):
    # a frame whose command lies outside them is dropped unanswered, as MotionFirmwareModel does, a limit itself
    # is met exactly (float32), and random values inside and out agree with the model frame by frame.
    limits = np.array([[0.0, 0.235], [-0.5, 0.5]])
    so, Motion, layout, m, k = _motion_core(tmp_path, m=2, command_limits=limits)
    value_max = re.search(r"#define MOTION_VALUE_MAX (\S+)f", (DNN / "motion_core.h").read_text()).group(1)
    assert float(value_max) == P.MOTION_VALUE_MAX
    c, model, ack = _started(so, Motion, layout, m, command_limits=limits)
    rng = np.random.default_rng(1)
    cases = [[0.3, 0.0], [0.1, -0.6], [-0.01, 0.0], [0.235, 0.5], [0.0, -0.5], [0.2350001, 0.0]]
    cases += rng.uniform([-0.1, -0.7], [0.35, 0.7], (200, 2)).tolist()
    sensors = [0.0] * k
    for seq, cmd in enumerate(cases):
        frame = _frame(seq, [*cmd, *sensors])
        expected = b"".join(model.feed(frame, seq))
        got = _motion_feed(so, c, frame, seq, ack)
        assert got == expected, (seq, cmd, model.last_rejection)
        assert (c.accepted, c.rejected) == (model.accepted, model.rejected)
    assert model.rejected > 50 and model.accepted > 50
    assert model.accepted >= 2 and list(c.command) == [np.float32(v) for v in model.command]


def test_dnn_cpg_firmware_builds_and_fits(tmp_path):
    """The motion-command firmware with the default-architecture policy and the deploy signature's command
    and ranges (its motion table over them): builds for the ATmega2560 without warnings from our sources,
    flash <= 128 KiB, static RAM leaves the policy's stack room within 6 KiB (benchmarks/firmware_sim.py
    measures the peak stack), and the policy tables sit where LPM reads them."""
    import torch

    from meped_rl.export.c import avr, render
    from meped_rl.export.pipeline import observation_layout
    from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

    if not (shutil.which("avr-gcc") and shutil.which("make") and Path("/usr/share/arduino/Arduino.mk").exists()):
        pytest.skip("AVR toolchain absent (apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk)")
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    torch.manual_seed(0)
    core = DNNCPG(motion_dim=2).eval()
    rng = np.random.default_rng(0)
    model = render.write_c_export(core, tmp_path / "model", (rng.normal(size=(30, 26)), np.full((30, 2), 0.1)),
                                  observation_layout(ROBOT_STATE_KEYS), COMMAND_LAYOUT,
                                  command_limits=np.array([[0.0, 0.235], [-0.5, 0.5]]))  # fmt: skip
    out = tmp_path / "build"
    r = subprocess.run(["make", "-C", str(DNN), f"OBJDIR={out}", f"MODEL_DIR={model}"], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    log = (r.stdout + r.stderr).splitlines()
    ours = [line for line in log if "warning:" in line and any(n in line for n in ("meped_dnn_cpg.ino", "dnn_cpg",
                                                                                  "motion_core", "bridge_core"))]
    assert not ours, "\n".join(ours)
    elf = out / "meped_dnn_cpg.elf"
    size = subprocess.run(["avr-size", str(elf)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in size.stdout.splitlines()[1].split()[:3])
    assert text + data <= 128 * 1024 and data + bss <= 6 * 1024 - 1024
    if shutil.which("avr-nm"):
        avr._check_low_flash(elf)


# -- the stance gate (motion_core.c motion_apply; MotionFirmwareModel's StanceGateSpec; torch StanceGate) -----------
def _torch_gate(targets: np.ndarray, commands: np.ndarray, restarts: np.ndarray, dt: float) -> np.ndarray:
    """``meped_rl.modules.stance.StanceGate`` (its defaults: the thresholds of ``meped_rl.command_limits``,
    ``DEFAULT_BLEND_TIME``) over a sequence of targets ``[T, 8]`` (rad) and commands ``[T, 2]``, its blend restarted
    at each ``restarts[t]`` (the step an episode begins with)."""
    import torch

    from meped_rl.modules.stance import StanceGate

    gate, out, blend = StanceGate(dt), [], None
    for a, c, first in zip(targets, commands, restarts, strict=True):
        cmd = torch.as_tensor(c, dtype=torch.float32)[None]
        if first or blend is None:
            blend = gate.initial_state(cmd)
        y, blend, _ = gate(cmd, torch.as_tensor(a, dtype=torch.float32)[None], blend)
        out.append(y[0].double().numpy())
    return np.stack(out)


def test_the_stance_gate_spec_is_the_torch_gate_within_0_75_count():
    # StanceGateSpec (integer arithmetic on 1e-4 rad counts) against the torch StanceGate on the same targets over
    # stops, starts and restarts: within 0.75 count (the Q16 weight's rounding, 0.25 count at |a| <= 2^15, and the
    # result's, 0.5); the network's targets exactly where the blend is 0, exactly the pose (0) where it is 1; a
    # command exactly at a threshold (float32) does not stand, one just below does, as in torch.
    from meped_rl.export.c.render import stance_gate
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    spec = stance_gate(COMMAND_LAYOUT, 0.02)
    assert (spec.steps, spec.v_at, spec.w_at) == (25, 0, 1)
    w = spec.weights()
    assert w[0] == 1 << 16 and w[-1] == 0 and np.all(np.diff(w) < 0)
    rng = np.random.default_rng(4)
    walk, stop = [0.1, 0.2], [0.0, 0.0]
    edge = [[np.float32(0.012), 0.0], [np.nextafter(np.float32(0.012), np.float32(0)), -0.0],
            [0.0, np.float32(0.05)], [-0.005, np.nextafter(np.float32(-0.05), np.float32(0))]]
    plan = [walk] * 5 + [stop] * 30 + [walk] * 12 + [stop] * 8 + [walk] * 30 + edge * 10 + [stop] * 3 + [walk] * 3
    cmds = np.asarray(plan, dtype=np.float32)
    restarts = np.zeros(len(cmds), bool)
    restarts[[0, 100]] = True  # a restart while walking, one while standing
    cmds[100] = stop
    a_q = rng.integers(-15000, 15000, (len(cmds), 8)).astype(np.int16)
    a_q[::17] = [32767, -32768, 0, 1, -1, 2, 12345, -12345]  # extremes of the counts
    k, got, ks = 0, [], []
    for q, c, first in zip(a_q, cmds, restarts, strict=True):
        k = spec.next_k(k, c, bool(first))
        ks.append(k)
        got.append(spec.gate(q, k))
    got, ks = np.stack(got).astype(np.int64), np.asarray(ks)
    ref = _torch_gate(a_q / 1e4, cmds, restarts, 0.02)
    assert np.abs(got / 1e4 - ref).max() <= 0.75e-4 + 1e-9
    assert np.array_equal(got[ks == 0], a_q[ks == 0]) and np.all(got[ks == 25] == 0)
    assert set(ks) == set(range(26)) and ks[100] == 25 and ks[0] == 0  # every blend reached; restarts all or nothing
    assert [spec.standing(c) for c in edge] == [False, True, False, True]


@pytest.fixture(scope="module")
def gated(tmp_path_factory):
    """The motion core built with the C export of a small core of the deploy command ``[v_forward, yaw_rate]`` (its
    stance gate in the header), the export folder, and the core."""
    import torch

    from meped_rl.export.pipeline import COMMAND_LAYOUT
    from meped_rl.modules import DNNCPG

    d = tmp_path_factory.mktemp("gated")
    built = _motion_core(d, m=2, cmd_layout=COMMAND_LAYOUT)
    torch.manual_seed(0)  # the core _motion_core exported
    core = DNNCPG(num_oscillators=4, motion_dim=2, motion_hidden=(8,), robot_hidden=(8,), mlp_hidden=(8,)).eval()
    return built, d, core


def test_the_host_build_gates_a_stop_and_a_start_as_the_torch_stance_gate(gated):
    # The firmware's step on the host (motion_core.c with the export's host build, fed frames as the sketch is)
    # through walk, stop, start, a short stop, walk, a restart standing and one walking: every step's targets those
    # of MotionFirmwareModel with the header's stance gate (bit for bit, the blend too), and within the host
    # build's own difference from the torch core (times 1 - s, the gate contracts it) plus 0.75 count of the torch
    # StanceGate applied to the torch core's targets (the tabulated core, what the C computes); while the blend is
    # 1 the targets are exactly the stand pose (0), while it is 0 exactly the network's.
    import torch

    from meped_rl.bridge.firmware_model import MotionFirmwareModel
    from meped_rl.export.c.host import load_host_policy
    from meped_rl.export.c.table import tabulated_core

    (so, Motion, layout, m, k), d, core = gated
    host = load_host_policy(d)
    assert host.stance is not None and host.stance.steps == 25
    ref_core = tabulated_core(core, host.motion_table)
    c, _, ack = _started(so, Motion, layout, m)
    model = MotionFirmwareModel(RANGES, layout, motion_dim=m, stance=host.stance)
    rng = np.random.default_rng(5)
    walk, turn, stop = [0.1, 0.0], [0.08, 0.3], [0.0, 0.0]
    plan = [walk] * 10 + [stop] * 40 + [turn] * 15 + [stop] * 10 + [walk] * 30 + [None] + [stop] * 30 + [None]
    plan += [walk] * 10
    t, seq, state, rows = 0, 1, None, []
    for cmd in plan:
        if cmd is None:  # a gap beyond the watchdog: the next frame restarts the policy
            t += 300
            continue
        t += 20
        seq += 1
        data = P.encode_motion(seq, cmd, rng.normal(size=k) * 0.2)
        expected = b"".join(model.feed(data, t))
        got = _motion_feed(so, c, data, t, ack)
        so.motion_tick(ctypes.byref(c), t)
        assert got == expected and so.motion_step_due(ctypes.byref(c), t) and model.step_due(t)
        restart = model.restart_next
        obs = model.observation()
        if restart:
            host.reset()
        q = host.step_q(obs, model.command)
        with torch.no_grad():
            if restart or state is None:
                state = torch.zeros(1, ref_core.num_oscillators, 2)
            a, state, _, _ = ref_core(torch.as_tensor(model.command)[None], torch.as_tensor(obs)[None], state)
        model.apply(q, t)
        so.motion_apply(ctypes.byref(c), q.ctypes.data_as(ctypes.POINTER(ctypes.c_int16)), t)
        assert list(c.target) == model.targets_q.tolist() and c.stance == model.stance_k
        rows.append((q.astype(np.float64) / 1e4, a[0].double().numpy(), model.targets_q / 1e4, model.command.copy(),
                     restart, model.stance_k))  # fmt: skip
    net_c, net_t, out, cmds, restarts, ks = (np.stack(v) for v in zip(*rows, strict=True))
    gate_torch = _torch_gate(net_t, cmds, restarts, 0.02)  # the control period the core was built for
    s = 3 * (ks / 25) ** 2 - 2 * (ks / 25) ** 3
    bound = (1 - s)[:, None] * np.abs(net_c - net_t) + 0.75e-4 + 1e-9
    assert np.all(np.abs(out - gate_torch) <= bound), np.abs(out - gate_torch).max()
    assert np.abs(out - gate_torch).max() < 0.01  # the export's tolerance of the C policy against the torch core
    assert np.all(out[ks == 25] == 0) and np.array_equal(out[ks == 0], np.clip(net_c[ks == 0], RANGES[:, 0],
                                                                               RANGES[:, 1]).round(4))  # fmt: skip
    assert (ks == 25).sum() > 40 and 0 < ks[50:75].min() < 25  # stood still, and a start left part of the way
    assert ks[np.flatnonzero(restarts)].tolist() == [0, 25, 0]
    assert np.abs(net_c[ks == 25]).max() > 0.01  # the network runs on underneath
