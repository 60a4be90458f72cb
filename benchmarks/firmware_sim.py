"""The DNN-CPG's C export on the ATmega2560 at 16 MHz, measured cycle-accurately in simavr.

Prints one JSON line. The policy (``--checkpoint``, default the pre-training checkpoint of
``recipes/pretrain.py``; a freshly built default-architecture core when there is none, its
robot-state encoder made used, as after RL) is exported with the formats calibrated on a torch
closed-loop rollout of ``--steps`` steps in MuJoCo, whose observations and commands (the command
changed half-way, ``--command-change``) are then replayed in simavr and on the host build, the
firmware's loop order (set the command, step, ``dnn_cpg_background``):

- ``cycles_per_step`` (median over the steps after the first), ``cycles_per_step_max``,
  ``ms_per_step`` at 16 MHz against ``budget_ms`` (half the 20 ms control period), ``within_budget``;
- ``worst_ms_per_step_on_command_change``: the longest step from the command change until the new
  command took effect; ``command_latency_steps``: how many steps later it took effect (the header's
  ``DNN_CPG_ENCODER_SLICES``, measured); ``background_ms`` (median, the next step's Hopf step and
  harmonics' term), ``background_ms_max`` (with a motion-encoder slice), ``period_ms_max``: the
  largest set-command + step + background of a period (of the 20 ms); ``restart_step_ms``: the first
  step, which encodes its command at once (the servos are not driven before it);
- ``profile``: median cycles of each stage (``meped_rl.export.c.avr.PROFILE_STAGES``);
- ``sram_bytes`` = data + bss of the policy-only program + the peak stack depth of the harness run
  (free RAM painted at start-up), ``flash_bytes`` = text + data of the policy-only program;
- ``avr_vs_host_max_counts``: the AVR targets against the host build's on the same inputs (1e-4 rad);
  ``host_vs_torch_max_rad``: the host build against the torch core on them (open loop on the record,
  the torch core given the command in effect at each step, ``commands_in_effect``);
- the arithmetic chosen by these measurements: ``all_int16`` repeats the run with int16 weights in
  every layer, ``int8_output`` with int8 weights in the last layer too;
- ``small_core``: a smaller architecture (8 oscillators, 32 hidden units) built fresh, for comparison;
- ``firmware``: the whole motion-command firmware (``firmware/meped_dnn_cpg``, arduino-mk) with this
  policy: ``flash_bytes``, ``sram_bytes`` = its data + bss + the policy's peak stack above (the
  loop's own frames are a few dozen bytes more), or why it was not built.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from meped_rl.assets import actuator_ranges
from meped_rl.bridge.firmware_model import commands_in_effect
from meped_rl.export.c import avr, closed_loop, graph, host, render
from meped_rl.export.pipeline import COMMAND_LAYOUT, load_core, observation_layout
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

DEFAULT_CHECKPOINT = Path("outputs/default/pretrain/checkpoint.pt")
F_MHZ = avr.AVR_F_CPU / 1e6
BUDGET_MS = 10.0
SMALL = {"num_oscillators": 8, "robot_hidden": (32,), "robot_embedding": 8, "mlp_hidden": (32,)}


def _macs(core: torch.nn.Module) -> dict[str, int]:
    """Fixed-point multiply-adds of a step and of the work between steps (the harmonics' term)."""
    g = graph.extract(core)
    n, em = g.num_oscillators, g.motion_embedding
    hidden, n_in = g.complex_layers[0][0].shape
    step = sum(layer.w.size for layer in g.robot_layers) + 2 * hidden * (n_in - n - em)
    for i, (wr, _, _, _) in enumerate(g.complex_layers[1:], start=1):
        step += (4 if i < len(g.complex_layers) - 1 else 2) * wr.size
    return {"step": step, "background": 2 * hidden * 2 * n}


def _torch_replay(core: torch.nn.Module, obs: np.ndarray, cmd: np.ndarray, init: np.ndarray) -> np.ndarray:
    state, out = None, []
    with torch.no_grad():
        for o, c, start in zip(obs, cmd, init, strict=True):
            if start or state is None:
                state = torch.zeros(1, core.num_oscillators, 2)
            a, state, _, _ = core(torch.as_tensor(c[None]), torch.as_tensor(o[None]), state)
            out.append(a[0].numpy())
    return np.stack(out)


def _host_replay(policy: host.HostPolicy, obs: np.ndarray, cmd: np.ndarray, init: np.ndarray) -> np.ndarray:
    out = []
    for i, (o, c) in enumerate(zip(obs, cmd, strict=True)):
        if init[i] or i == 0:
            policy.reset()
        out.append(policy.step_q(o, c))
    return np.stack(out)


def _ms(cycles: float) -> float:
    return round(float(cycles) / F_MHZ / 1e3, 2)


def measure(core: torch.nn.Module, rec: tuple[np.ndarray, np.ndarray, np.ndarray], work: Path, change_at: int,
            weight_bits: int = 8, output_bits: int = 16) -> dict[str, object]:  # fmt: skip
    obs, cmd, init = rec
    d = render.write_c_export(core, work, (obs, cmd), observation_layout(ROBOT_STATE_KEYS), COMMAND_LAYOUT,
                              weight_bits=weight_bits, output_weight_bits=output_bits)  # fmt: skip
    sim = avr.simulate_avr(d, obs, cmd, init)
    policy = host.load_host_policy(d)
    h = _host_replay(policy, obs, cmd, init)
    slices = policy.encoder_slices
    t = _torch_replay(core, obs, commands_in_effect(cmd, init, slices), init)
    steady = sim.step_cycles[1:]
    took = np.flatnonzero(sim.took_effect[change_at:])
    latency = int(took[0]) + 1 if len(took) else -1
    window = sim.step_cycles[change_at : change_at + max(latency, 1) + 1]
    period = (sim.command_cycles + sim.step_cycles + sim.background_cycles)[1:]
    sizes = sim.policy_sizes
    return {
        "cycles_per_step": int(np.median(steady)),
        "cycles_per_step_max": int(steady.max()),
        "ms_per_step": _ms(np.median(steady)),
        "worst_ms_per_step_on_command_change": _ms(window.max()),
        "command_latency_steps": latency,
        "encoder_slices": slices,
        "background_ms": _ms(np.median(sim.background_cycles[1:])),
        "background_ms_max": _ms(sim.background_cycles[1:].max()),
        "period_ms_max": _ms(period.max()),
        "restart_step_ms": _ms(sim.step_cycles[0]),
        "profile": avr.profile_avr(d, obs, cmd, init),
        "sram_bytes": sizes["data"] + sizes["bss"] + sim.stack_bytes,
        "sram_data_bss_bytes": sizes["data"] + sizes["bss"],
        "stack_peak_bytes": sim.stack_bytes,
        "flash_bytes": sizes["text"] + sizes["data"],
        "avr_vs_host_max_counts": int(np.abs(sim.targets_q.astype(int) - h.astype(int)).max()),
        "host_vs_torch_max_rad": round(float(np.abs(h / host.ANGLE_SCALE - t).max()), 5),
        "macs_per_step": _macs(core)["step"],
        "macs_between_steps": _macs(core)["background"],
    }


def _firmware_sizes(export_dir: Path, stack_bytes: int, work: Path) -> dict[str, object]:
    """Build the sketch with this export (needs arduino-mk) and report its flash and static RAM."""
    import shutil
    import subprocess

    sketch = Path(__file__).resolve().parents[1] / "firmware" / "meped_dnn_cpg"
    if not (shutil.which("make") and Path("/usr/share/arduino/Arduino.mk").exists()):
        return {"skipped": "arduino-mk not installed (apt-get install arduino-core-avr arduino-mk)"}
    r = subprocess.run(["make", "-C", str(sketch), f"OBJDIR={work}", f"MODEL_DIR={export_dir}"],
                       capture_output=True, text=True)  # fmt: skip
    if r.returncode:
        return {"skipped": f"sketch build failed: {(r.stdout + r.stderr)[-300:]}"}
    out = subprocess.run(["avr-size", str(work / "meped_dnn_cpg.elf")], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in out.stdout.splitlines()[1].split()[:3])
    return {"flash_bytes": text + data, "data_bss_bytes": data + bss, "sram_bytes": data + bss + stack_bytes}


def _used(core: DNNCPG) -> DNNCPG:
    """A robot-state encoder that is used, as after RL (it starts at zero)."""
    with torch.no_grad():
        core.robot_encoder.net[-1].weight.normal_(0.0, 0.1)
    return core


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--steps", type=int, default=100, help="recorded closed-loop steps replayed in simavr")
    p.add_argument("--speed", type=float, default=0.06, help="commanded forward speed of the recording (m/s)")
    p.add_argument("--command-change", type=float, nargs=2, default=(0.02, 0.2),
                   help="added to the recorded command [v_forward, yaw_rate] from half-way on")  # fmt: skip
    args = p.parse_args()
    why = avr.avr_toolchain_missing()
    if why:
        print(json.dumps({"benchmark": "firmware_sim", "skipped": why}))
        return
    torch.set_num_threads(1)
    torch.manual_seed(0)
    r = actuator_ranges("simplified")
    bounds = {"action_low": r[:, 0].tolist(), "action_high": r[:, 1].tolist()}
    from meped_rl.modules import MOTION_STATE_DIM

    ckpt = args.checkpoint or (DEFAULT_CHECKPOINT if DEFAULT_CHECKPOINT.is_file() else None)
    core = load_core(ckpt) if ckpt else None
    if core is not None and core.motion_dim != MOTION_STATE_DIM:  # an older command layout: the env cannot drive it
        if args.checkpoint:
            raise SystemExit(f"{ckpt}: the core reads a {core.motion_dim}-number command, the env gives "
                             f"{MOTION_STATE_DIM}: re-run recipes/pretrain.py")  # fmt: skip
        ckpt, core = None, None
    if core is None:
        core = _used(DNNCPG(**bounds).eval())
    obs, cmd, init = closed_loop.record_inputs(core, args.speed, args.steps)
    change_at = args.steps // 2
    cmd = cmd.copy()
    cmd[change_at:] += np.asarray(args.command_change, np.float32)
    rec = (obs, cmd, init)
    result: dict[str, object] = {"benchmark": "firmware_sim", "mcu": avr.AVR_MCU, "f_mhz": F_MHZ,
                                 "budget_ms": BUDGET_MS,
                                 "policy": str(ckpt) if ckpt else "untrained default DNNCPG, robot encoder used "
                                 "(no matching checkpoint)",
                                 "recorded_steps": args.steps, "command_change_at": change_at}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        result.update(measure(core, rec, Path(tmp) / "int8", change_at))
        result["within_budget"] = result["ms_per_step"] <= BUDGET_MS
        result["firmware"] = _firmware_sizes(Path(tmp) / "int8", int(result["stack_peak_bytes"]), Path(tmp) / "fw")
        keys = ("cycles_per_step", "ms_per_step", "host_vs_torch_max_rad", "flash_bytes")
        full16 = measure(core, rec, Path(tmp) / "int16", change_at, weight_bits=16)
        result["all_int16"] = {k: full16[k] for k in keys}
        out8 = measure(core, rec, Path(tmp) / "out8", change_at, output_bits=8)
        result["int8_output"] = {k: out8[k] for k in keys}
        small = _used(DNNCPG(**SMALL, **bounds).eval())
        s = measure(small, rec, Path(tmp) / "small", change_at)
        result["small_core"] = {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in SMALL.items()},
                                **{k: s[k] for k in ("cycles_per_step", "ms_per_step", "sram_bytes", "flash_bytes",
                                                     "macs_per_step")}}  # fmt: skip
    print(json.dumps(result))


if __name__ == "__main__":
    main()
