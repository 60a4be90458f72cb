"""Software in the loop: the DNN-CPG sketch (``firmware/meped_dnn_cpg``, the source ``make`` builds for the
Mega) running in simavr behind a virtual UART, driven byte for byte from Python.

:class:`SketchSim` builds the sketch with a C export (arduino-mk, as for the board) and the simavr host
``firmware/meped_dnn_cpg/sil_host.c`` (needs Debian's ``libsimavr-dev``), then runs the ATmega2560 at 16 MHz in
windows of cycles: bytes written to its receive line at the sketch's baud rate (115200), what it sends back
with the cycle of each byte, every ``loop()`` iteration that ran a policy step (its start, end, and the cycles
``dnn_cpg_set_command`` and ``dnn_cpg_step`` were entered: interrupts, serial parsing and the PWM write are
inside), the servo pulse widths of the eight PWM channels and the sketch's ``motion_t`` (its state, counters
and targets).

:func:`walk` closes the loop with MuJoCo: every 20 ms of the AVR's clock the host sends one motion frame (the
env's command and the IMU fields of its observation, ``protocol.encode_motion``) and the env steps with the
joint angles the servo pulses stand for (``servo_config.h`` read back: 1 us of pulse is 1.6e-3 rad). The Mega
keeps its own 20 ms schedule (``millis()``); the physics window of step k runs with the pulses in effect at its
end, so a step of the Mega that is not done by then (one that brings a new command) reaches the physics one
window later; the observation the Mega's policy sees is its own: ``joint_pos`` are its last targets
(``MotionFirmwareModel``). The sketch's HC-SR04 is answered from the env's range finder: each window's triggers
get the echo of the env's ``range`` at the window's start (``protocol.range_to_echo``), and the acks carry what
the sketch measured (``WalkLog.acks``, ``protocol.decode_motion_ack``).
"""

from __future__ import annotations

import re
import shutil
import struct
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meped_rl.bridge.protocol import ECHO_NONE

F_CPU = 16_000_000
PERIOD_CYCLES = F_CPU // 50  # the 20 ms control period
BAUD = 115_200
BYTE_CYCLES = (F_CPU * 10 + BAUD // 2) // BAUD  # a byte on the line: start bit, 8 data bits, stop bit
ROOT = Path(__file__).resolve().parents[2]
SKETCH = ROOT / "firmware" / "meped_dnn_cpg"
SERVO_CONFIG = ROOT / "firmware" / "meped_servo_bridge" / "servo_config.h"
_DATA_OFFSET = 0x800000  # avr-nm's addresses of the data space
_CPU_STATES = {0: "limbo", 1: "stopped", 2: "running", 3: "sleeping", 4: "step", 5: "step_done", 6: "done",
               7: "crashed"}  # fmt: skip


def sil_missing() -> str | None:
    """Why the sketch cannot run in the loop here (None when it can): the AVR toolchain, arduino-mk, simavr's
    library and headers, a host C compiler."""
    from meped_rl.export.c.avr import avr_toolchain_missing

    why = avr_toolchain_missing()
    missing = [why] if why else []
    if not Path("/usr/share/arduino/Arduino.mk").exists():
        missing.append("arduino-mk (/usr/share/arduino/Arduino.mk)")
    if not Path("/usr/include/simavr/sim_avr.h").exists():
        missing.append("libsimavr-dev (/usr/include/simavr/sim_avr.h)")
    if shutil.which("cc") is None and shutil.which("gcc") is None:
        missing.append("a host C compiler (cc/gcc)")
    if missing:
        return "; ".join(missing) + " (Debian: apt-get install gcc-avr avr-libc arduino-core-avr arduino-mk simavr " \
                                    "libsimavr-dev)"
    return None


#: The functions whose entry :class:`SketchSim` records in every ``loop()`` iteration that ran a step (the first
#: two mark it: dnn_cpg_step entered), in the order of ``Window.steps``' columns after start and end.
PROBES: tuple[str, ...] = ("dnn_cpg_set_command", "dnn_cpg_step", "motion_sensors", "motion_apply")


@dataclass
class Window:
    """What one :meth:`SketchSim.run` saw (cycles are the AVR's, from reset)."""

    cycle: int
    cpu_state: str
    sent: list[tuple[int, int]]  # (byte, cycle its transmission began)
    injected: list[int]  # cycles at which the queued bytes went onto the receive line
    steps: np.ndarray  # [n, 2 + len(PROBES)] loop() iterations that ran a step: start, end, each probe's entry
    step_ocr: np.ndarray  # [n, 8] the pulse widths at the end of each of them
    step_motion: list[dict[str, Any]]  # the sketch's motion_t at the end of each of them
    other_iterations: int
    other_longest: int  # cycles of the longest loop() iteration without a step
    ocr: np.ndarray  # [8] the PWM channels' compare values (0.5 us ticks) at the end of the run
    motion: dict[str, Any] = field(default_factory=dict)  # the sketch's motion_t at the end of the run


def servo_config(path: Path = SERVO_CONFIG) -> tuple[np.ndarray, np.ndarray, float]:
    """``(centre us [8], sign [8], us per rad)`` of ``servo_config.h``."""
    text = path.read_text()

    def values(name: str) -> np.ndarray:
        m = re.search(rf"{name}\[8\] = \{{([^}}]*)\}}", text)
        if m is None:
            raise ValueError(f"{path}: no {name}")
        return np.array([float(v) for v in m.group(1).split(",")])

    per_rad = re.search(r"#define SERVO_US_PER_RAD (\d+)L?", text)
    if per_rad is None:
        raise ValueError(f"{path}: no SERVO_US_PER_RAD")
    return values("SERVO_CENTER_US"), values("SERVO_SIGN"), float(per_rad.group(1))


def pulses_to_angles(ocr: np.ndarray, config: tuple[np.ndarray, np.ndarray, float] | None = None) -> np.ndarray:
    """The joint angles (rad) the PWM compare values (0.5 us ticks) stand for, ``servo_pwm.h`` inverted."""
    centre, sign, per_rad = config or servo_config()
    return sign * (np.asarray(ocr, np.float64) / 2.0 - centre) / per_rad


def _symbols(elf: Path) -> dict[str, tuple[int, int]]:
    out = subprocess.run(["avr-nm", "-S", str(elf)], check=True, capture_output=True, text=True).stdout
    syms = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4:
            syms[parts[3]] = (int(parts[0], 16), int(parts[1], 16))
        elif len(parts) == 3:
            syms.setdefault(parts[2], (int(parts[0], 16), 0))
    return syms


def _motion_layout(motion_dim: int, sensor_dim: int) -> tuple[str, list[tuple[str, int]]]:
    """``struct`` format and fields of ``motion_core.h``'s ``motion_t`` on the AVR (no padding)."""
    from meped_rl.bridge.protocol import motion_frame_len

    n = motion_frame_len(motion_dim, sensor_dim)
    fields = [("buf", n), ("len", 1), ("state", 1), ("fresh", 1), ("pending", 1), ("last_seq", 1),
              ("echo_us", 1), ("last_accept_ms", 1), ("watchdog_ms", 1), ("last_step_ms", 1), ("crc", 1),
              ("lo", 8), ("hi", 8), ("target", 8), ("prev_target", 8),
              ("command", motion_dim), ("sensors", sensor_dim), ("accepted", 1), ("stale", 1), ("discarded", 1),
              ("restarts", 1), ("steps", 1), ("rejected", 1), ("stance", 1)]  # fmt: skip
    fmt = f"<{n}sBBBBHHIIII8h8h8h8h{motion_dim}f{sensor_dim}fIIIIIIB"
    return fmt, fields


class SketchSim:
    """The sketch of ``firmware/meped_dnn_cpg`` built with the C export ``export_dir`` and run in simavr.

    Args:
        export_dir: a C export folder (``meped_rl.export.c``), the ``MODEL_DIR`` of the sketch's Makefile.
        work_dir: where the sketch and the simavr host are built.
        motion_dim, sensor_dim: the motion frame's widths (the command's, the sensors', ``protocol.sensor_layout``).
    """

    def __init__(self, export_dir: str | Path, work_dir: str | Path, motion_dim: int, sensor_dim: int) -> None:
        why = sil_missing()
        if why:
            raise FileNotFoundError(why)
        work = Path(work_dir)
        work.mkdir(parents=True, exist_ok=True)
        build = subprocess.run(["make", "-C", str(SKETCH), f"OBJDIR={work / 'sketch'}",
                                f"MODEL_DIR={Path(export_dir).resolve()}"], capture_output=True, text=True)  # fmt: skip
        if build.returncode:
            raise RuntimeError(f"the sketch did not build:\n{(build.stdout + build.stderr)[-3000:]}")
        self.elf = work / "sketch" / "meped_dnn_cpg.elf"
        cc = shutil.which("cc") or shutil.which("gcc")
        self.host = work / "sil_host"
        subprocess.run([cc, "-O2", "-Wall", "-Wextra", "-Werror", "-o", str(self.host), str(SKETCH / "sil_host.c"),
                        "-lsimavr"], check=True, capture_output=True, text=True)  # fmt: skip
        syms = _symbols(self.elf)
        self.motion_fmt, self.motion_fields = _motion_layout(motion_dim, sensor_dim)
        size = struct.calcsize(self.motion_fmt)
        addr, got = syms["_ZL10link_state"]
        if got != size:
            raise RuntimeError(f"the sketch's motion_t has {got} bytes, expected {size} for a command of "
                               f"{motion_dim} and {sensor_dim} sensor values")  # fmt: skip
        missing = [name for name in ("loop", *PROBES) if name not in syms]
        if missing:
            raise RuntimeError(f"{self.elf} has no symbol {missing}: the sketch's functions were inlined or renamed")
        self.addresses = {name: syms[name][0] for name in ("loop", *PROBES)}
        args = [str(self.host), str(self.elf), hex(self.addresses["loop"]), hex(addr - _DATA_OFFSET), str(size),
                *(hex(self.addresses[k]) for k in PROBES)]
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        self.cycle = 0

    def _read(self, n: int) -> bytes:
        data = self.proc.stdout.read(n)
        if len(data) != n:
            raise RuntimeError(f"the simavr host stopped (exit status {self.proc.poll()})")
        return data

    def run(self, until_cycle: int, data: bytes = b"", echo_us: int = ECHO_NONE) -> Window:
        """Queue ``data`` for the receive line and run the AVR until its cycle counter reaches ``until_cycle``; the
        HC-SR04 answers the sketch's triggers in this run with an echo of ``echo_us`` (``protocol.range_to_echo``;
        ``ECHO_NONE``: none, the sensor's 38 ms pulse)."""
        if isinstance(echo_us, bool) or not isinstance(echo_us, int) or not 0 <= echo_us <= ECHO_NONE:
            raise ValueError(f"echo_us must be an integer in [0, {ECHO_NONE}], got {echo_us!r}")
        self.proc.stdin.write(b"R" + struct.pack("<QHI", int(until_cycle), echo_us, len(data)) + bytes(data))
        self.proc.stdin.flush()
        if self._read(1) != b"O":
            raise RuntimeError("the simavr host answered out of step")
        cycle, state = struct.unpack("<QB", self._read(9))
        (n,) = struct.unpack("<I", self._read(4))
        raw = self._read(9 * n)
        sent = [struct.unpack_from("<BQ", raw, 9 * i) for i in range(n)]
        (n,) = struct.unpack("<I", self._read(4))
        injected = list(struct.unpack(f"<{n}Q", self._read(8 * n)))
        (n,) = struct.unpack("<I", self._read(4))
        size, cols = struct.calcsize(self.motion_fmt), 2 + len(PROBES)
        rows, step_ocr, step_motion = [], [], []
        for _ in range(n):
            raw = self._read(8 * cols + 16 + size)
            rows.append(np.frombuffer(raw[: 8 * cols], dtype="<u8").astype(np.int64))
            step_ocr.append(np.frombuffer(raw[8 * cols : 8 * cols + 16], dtype="<u2").astype(np.int64))
            step_motion.append(self._motion(raw[8 * cols + 16 :]))
        other, longest = struct.unpack("<IQ", self._read(12))
        ocr = np.frombuffer(self._read(16), dtype="<u2").astype(np.int64)
        motion = self._motion(self._read(size))
        self.cycle = int(cycle)
        return Window(int(cycle), _CPU_STATES.get(state, str(state)), sent, injected,
                      np.stack(rows) if rows else np.zeros((0, cols), np.int64),
                      np.stack(step_ocr) if step_ocr else np.zeros((0, 8), np.int64), step_motion, int(other),
                      int(longest), ocr, motion)  # fmt: skip

    def _motion(self, raw: bytes) -> dict[str, Any]:
        values = struct.unpack(self.motion_fmt, raw)
        motion, k = {}, 0
        for name, count in self.motion_fields:
            motion[name] = values[k] if count == 1 or name == "buf" else np.array(values[k : k + count])
            k += 1 if name == "buf" else count
        return motion

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(b"Q")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass
            self.proc.wait(timeout=10)

    def __enter__(self) -> SketchSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class WalkLog:
    """A :func:`walk`: per control step the frame sent, its first byte's cycle on the line, its sequence number and
    command, the angles applied (rad) and the sketch's targets at the window's end (rad); every ack (its bytes and
    the cycle its last byte ended) and every step iteration with the targets and pulses at its end."""

    frames: list[bytes] = field(default_factory=list)
    echoes: list[int] = field(default_factory=list)  # the HC-SR04 echo (us) of the env's range in each window
    frame_start: list[int] = field(default_factory=list)
    frame_seq: list[int] = field(default_factory=list)
    commands: list[np.ndarray] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    ram_targets: list[np.ndarray] = field(default_factory=list)
    acks: list[tuple[bytes, int]] = field(default_factory=list)
    steps: list[np.ndarray] = field(default_factory=list)
    step_targets: list[np.ndarray] = field(default_factory=list)  # the sketch's targets (1e-4 rad) after each step
    step_pulses: list[np.ndarray] = field(default_factory=list)  # its pulse widths then (0.5 us ticks)
    other_longest: int = 0
    final_motion: dict[str, Any] = field(default_factory=dict)

    def step_iterations(self) -> np.ndarray:
        """``[n, 2 + len(PROBES)]``: start, end and the probes' entries of every iteration that ran a step."""
        return np.concatenate(self.steps) if self.steps else np.zeros((0, 2 + len(PROBES)), np.int64)


def _acks(sent: Sequence[tuple[int, int]], pending: bytearray, pending_start: list[int]) -> list[tuple[bytes, int]]:
    """Complete motion acks (``MOTION_ACK_LEN`` bytes from a 0x5A start) in the stream, with the cycle their last
    byte ended."""
    from meped_rl.bridge.protocol import ACK_START, MOTION_ACK_LEN

    out = []
    for byte, cycle in sent:
        if not pending and byte != ACK_START:
            continue
        pending.append(byte)
        pending_start.append(cycle)
        if len(pending) == MOTION_ACK_LEN:
            out.append((bytes(pending), pending_start[-1] + BYTE_CYCLES))
            pending.clear()
            pending_start.clear()
    return out


def walk(sim: SketchSim, env: Any, steps: int, obs_layout: list[dict], command_limits: np.ndarray | None = None,
         first_phase_cycles: int = 24_000, seq0: int = 1,
         frame_period_cycles: int = PERIOD_CYCLES) -> tuple[Any, WalkLog]:  # fmt: skip
    """``steps`` control steps of ``env`` (one robot) driven by the sketch in ``sim`` (module docstring); returns
    the rollout (``[1, steps]``, as ``env.rollout`` stacks it) and the :class:`WalkLog`. Frame k goes onto the
    line at cycle ``k * frame_period_cycles`` (the first at ``first_phase_cycles``: where the Mega's steps fall in
    the period follows from it; a period other than ``PERIOD_CYCLES`` is a host clock that runs slow or fast
    against the Mega's); before the servo outputs are on, the env holds its initial joint angles."""
    import torch

    if not isinstance(frame_period_cycles, int) or not PERIOD_CYCLES // 2 <= frame_period_cycles <= 2 * PERIOD_CYCLES:
        raise ValueError(f"frame_period_cycles must be an integer in [{PERIOD_CYCLES // 2}, {2 * PERIOD_CYCLES}] "
                         f"(cycles of the AVR's clock), got {frame_period_cycles!r}")  # fmt: skip

    from meped_rl.bridge.protocol import MEGA_FIELDS, encode_motion, range_to_echo
    from meped_rl.export.simulate import observation_vector

    config = servo_config()
    sensor_idx, at = [], 0
    for f in obs_layout:
        if f["name"] not in MEGA_FIELDS:
            sensor_idx += list(range(at, at + int(f["size"])))
        at += int(f["size"])
    log, pending, pending_start = WalkLog(), bytearray(), []
    td = env.reset()
    hold = td["joint_pos"].to(torch.float32).clone()
    tds = []
    for k in range(steps):
        obs = observation_vector(td, obs_layout)[0].numpy().astype(np.float64)
        cmd = td["command"][0].numpy().astype(np.float64)
        seq = (seq0 + k) % 65536
        frame = encode_motion(seq, cmd, obs[sensor_idx], command_limits)
        echo = range_to_echo(float(td["range"].reshape(-1)[0])) if "range" in td.keys() else ECHO_NONE
        start = k * frame_period_cycles + (first_phase_cycles if k == 0 else 0)
        w0 = sim.run(start, echo_us=echo)
        w1 = sim.run((k + 1) * frame_period_cycles, frame, echo)
        for w in (w0, w1):
            log.acks += _acks(w.sent, pending, pending_start)
            log.steps.append(w.steps)
            log.step_targets += [np.asarray(m["target"]) for m in w.step_motion]
            log.step_pulses += list(w.step_ocr)
            log.other_longest = max(log.other_longest, w.other_longest)
        if w1.cpu_state in ("done", "crashed"):
            raise RuntimeError(f"the sketch stopped ({w1.cpu_state}) at cycle {w1.cycle}")
        log.frames.append(frame)
        log.echoes.append(echo)
        log.frame_start.append(w1.injected[0] if w1.injected else start)
        log.frame_seq.append(seq)
        log.commands.append(cmd)
        log.ram_targets.append(np.asarray(w1.motion["target"]) / 1e4)
        on = w1.motion["steps"] > 0
        action = torch.as_tensor(pulses_to_angles(w1.ocr, config), dtype=torch.float32)[None] if on else hold
        log.applied.append(action[0].numpy().astype(np.float64))
        td["action"] = action
        td = env.step(td)
        tds.append(td.clone())
        td = env.step_mdp(td)
    log.final_motion = w1.motion
    return torch.stack(tds, dim=1), log


def walk_timing(log: WalkLog) -> dict[str, Any]:
    """Loop times, serial round trip and command latency of a :func:`walk` (ms of the AVR's clock):

    - ``loop_ms_max`` / ``loop_ms_mean``: the ``loop()`` iterations that ran a step, whole (serial parsing, the
      step, the PWM write and the interrupts in between); ``other_loop_ms_max``: the longest of the others;
    - ``round_trip_ms_*``: from a frame's first byte on the line to its ack's last byte back;
    - ``command_latency_ms_*``: from a frame with a new command fully received (its last byte off the line) to
      the end of the first step iteration that began after it was parsed (the step runs on the latest frame's
      command: its PWM write);
    - ``frame_latency_ms_*``: the same for every frame (its IMU readings' way to the servo pulses);
    - ``zero_window_latency``: the share of frames whose step ended inside the frame's own 20 ms window."""
    from meped_rl.bridge.protocol import MOTION_ACK_LEN, decode_motion_ack

    ms = 1e3 / F_CPU
    it = log.step_iterations()
    acks = {}
    for raw, end in log.acks:
        a = decode_motion_ack(raw)
        acks.setdefault(a.seq, end)
    rtt = [acks[s] - t0 for s, t0 in zip(log.frame_seq, log.frame_start, strict=True) if s in acks]
    lat, frame_lat, same_window = [], [], 0
    for k, (s, t0) in enumerate(zip(log.frame_seq, log.frame_start, strict=True)):
        if s not in acks:
            continue
        arrived = t0 + len(log.frames[k]) * BYTE_CYCLES  # its last byte off the line
        accepted = acks[s] - MOTION_ACK_LEN * BYTE_CYCLES  # the frame was in when the ack began
        later = it[it[:, 2] > accepted]
        if len(later) == 0:
            continue
        if (later[0, 1] // PERIOD_CYCLES) == (t0 // PERIOD_CYCLES):
            same_window += 1
        frame_lat.append(later[0, 1] - arrived)
        if k > 0 and not np.array_equal(log.commands[k], log.commands[k - 1]):
            lat.append(later[0, 1] - arrived)
    durations = (it[:, 1] - it[:, 0]) * ms if len(it) else np.zeros(0)
    return {"steps_run": int(len(it)),
            "loop_ms_max": round(float(durations.max()), 3) if len(durations) else None,
            "loop_ms_mean": round(float(durations.mean()), 3) if len(durations) else None,
            "other_loop_ms_max": round(log.other_longest * ms, 3),
            "round_trip_ms_mean": round(float(np.mean(rtt)) * ms, 3) if rtt else None,
            "round_trip_ms_max": round(float(np.max(rtt)) * ms, 3) if rtt else None,
            "frame_latency_ms_mean": round(float(np.mean(frame_lat)) * ms, 3) if frame_lat else None,
            "frame_latency_ms_max": round(float(np.max(frame_lat)) * ms, 3) if frame_lat else None,
            "command_changes": len(lat),
            "command_latency_ms_mean": round(float(np.mean(lat)) * ms, 3) if lat else None,
            "command_latency_ms_max": round(float(np.max(lat)) * ms, 3) if lat else None,
            "zero_window_latency": round(same_window / max(len(log.frame_seq), 1), 3)}  # fmt: skip
