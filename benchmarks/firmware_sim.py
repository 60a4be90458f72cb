"""The DNN-CPG's C export on the ATmega2560 at 16 MHz, measured cycle-accurately in simavr.

Prints one JSON line. The policy (``--checkpoint``, default the pre-training checkpoint of
``recipes/pretrain.py``; a freshly built default-architecture core when there is none, its
robot-state encoder made used, as after RL) is exported with the deploy signature's command and ranges
(``[v_forward, yaw_rate]``, ``--limits``, the motion table over them) and the formats calibrated on a torch
closed-loop rollout of ``--steps`` steps in MuJoCo, whose observations and commands (the command changed
half-way, ``--command-change``, and restarted with another command at three quarters) are then replayed in
simavr and on the host build, the firmware's loop order (between steps the terms of the observation's joint
fields, ``dnn_cpg_prepare``; then set the command, step):

- ``cycles_per_step`` (median over the steps that keep their command), ``cycles_per_step_max``,
  ``ms_per_step`` at 16 MHz, ``prepare_cycles`` (median of ``dnn_cpg_prepare``, outside the step);
  ``command_change_ms``: set-command + step of a step that brings a new command (the largest);
  ``first_step_ms``: the first step after a (re)start with its command; ``period_ms_max``: the largest
  set-command + step of any step, against ``period_ms`` (20);
- ``command_latency_steps``: 0 when the targets of the step that brings the new command are those of the
  tabulated core given it (closer than given the previous command, ``latency_check``);
- ``profile``: median cycles of each stage (``meped_rl.export.c.avr.PROFILE_STAGES`` and ``ENCODE_STAGES``);
- ``sram_bytes`` = data + bss of the policy-only program + the peak stack depth of the harness run
  (free RAM painted at start-up), ``flash_bytes`` = text + data of the policy-only program;
  ``motion_table``: its nodes, flash bytes and its error against the float encoder over the command box and
  over the command envelope (``meped_rl.envs.command.SUPPORTED_ENVELOPE``), 8 points a cell and axis;
- ``avr_vs_host_max_counts``: the AVR targets against the host build's on the same inputs (1e-4 rad);
  ``host_vs_spec_max_rad``: the host build against the torch core with the export's motion table
  (``meped_rl.export.c.table.tabulated_core``), ``host_vs_torch_max_rad``: against the torch core itself
  (open loop on the record);
- ``closed_loop`` (``--closed-loop-steps``, 0: skipped): the host build driving the MuJoCo robot, with the
  tabulated and the plain torch core alongside, at a fixed command (``meped_rl.export.c.closed_loop``: speeds,
  falls) and under the export validation's changing commands (``recipes/configs/export.yaml``'s command box and
  envelope, seed 0): the largest joint-target difference from each;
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
from meped_rl.export.c import avr, closed_loop, graph, host, render, table
from meped_rl.export.pipeline import COMMAND_LAYOUT, load_core, observation_layout
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS

DEFAULT_CHECKPOINT = Path("outputs/default/pretrain/checkpoint.pt")
F_MHZ = avr.AVR_F_CPU / 1e6
SMALL = {"num_oscillators": 8, "robot_hidden": (32,), "robot_embedding": 8, "mlp_hidden": (32,)}


def _macs(core: torch.nn.Module) -> dict[str, int]:
    """Fixed-point multiply-adds of a step (the harmonics' term is a phase-table read: four a row)."""
    g = graph.extract(core)
    n, em = g.num_oscillators, g.motion_embedding
    hidden, n_in = g.complex_layers[0][0].shape
    step = sum(layer.w.size for layer in g.robot_layers) + 2 * hidden * (n_in - n - em)
    for i, (wr, _, _, _) in enumerate(g.complex_layers[1:], start=1):
        step += (4 if i < len(g.complex_layers) - 1 else 2) * wr.size
    return {"step": step + 4 * 2 * hidden}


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


def _inside_envelope(cmd: np.ndarray) -> np.ndarray:
    from meped_rl.envs.command import SUPPORTED_ENVELOPE, envelope_speed

    w = np.clip(cmd[:, 1], -SUPPORTED_ENVELOPE[-1][0], SUPPORTED_ENVELOPE[-1][0])
    return cmd[:, 0] <= envelope_speed(w) + 1e-9


def measure(core: torch.nn.Module, rec: tuple[np.ndarray, np.ndarray, np.ndarray], work: Path, change_at: int,
            limits: np.ndarray, weight_bits: int = 8, output_bits: int = 16) -> dict[str, object]:  # fmt: skip
    obs, cmd, init = rec
    d = render.write_c_export(core, work, (obs, cmd), observation_layout(ROBOT_STATE_KEYS), COMMAND_LAYOUT,
                              weight_bits=weight_bits, output_weight_bits=output_bits,
                              command_limits=limits)  # fmt: skip
    sim = avr.simulate_avr(d, obs, cmd, init)
    policy = host.load_host_policy(d)
    h = _host_replay(policy, obs, cmd, init) / host.ANGLE_SCALE
    spec_core = table.tabulated_core(core, policy.motion_table)
    spec, plain = _torch_replay(spec_core, obs, cmd, init), _torch_replay(core, obs, cmd, init)
    late = _torch_replay(spec_core, obs, np.concatenate([cmd[:1], cmd[:-1]]), init)
    period = sim.command_cycles + sim.step_cycles
    kept = ~sim.encoded
    changes = np.flatnonzero(sim.encoded[1:]) + 1
    sizes = sim.policy_sizes
    g = graph.extract(core)
    at_change = {"vs_tabulated_core_given_it_rad": round(float(np.abs(h - spec)[change_at].max()), 5),
                 "vs_tabulated_core_given_the_previous_rad": round(float(np.abs(h - late)[change_at].max()), 5)}
    return {
        "cycles_per_step": int(np.median(sim.step_cycles[kept])),
        "cycles_per_step_max": int(sim.step_cycles.max()),
        "prepare_cycles": int(np.median(sim.prepare_cycles)),
        "ms_per_step": _ms(np.median(sim.step_cycles[kept])),
        "command_change_ms": _ms(period[changes].max()) if len(changes) else None,
        "first_step_ms": _ms(period[0]),
        "period_ms_max": _ms(period.max()),
        "period_ms": 20.0,
        "command_latency_steps": int(at_change["vs_tabulated_core_given_it_rad"]
                                     >= at_change["vs_tabulated_core_given_the_previous_rad"]),  # fmt: skip
        "latency_check": at_change,
        "profile": avr.profile_avr(d, obs, cmd, init),
        "sram_bytes": sizes["data"] + sizes["bss"] + sim.stack_bytes,
        "sram_data_bss_bytes": sizes["data"] + sizes["bss"],
        "stack_peak_bytes": sim.stack_bytes,
        "flash_bytes": sizes["text"] + sizes["data"],
        "motion_table": {"nodes": policy.motion_table.counts, "flash_bytes": policy.motion_table.flash_bytes(),
                         "error_vs_float_encoder_box": table.table_error(g, policy.motion_table),
                         "error_vs_float_encoder_envelope": table.table_error(g, policy.motion_table,
                                                                              inside=_inside_envelope)},
        "avr_vs_host_max_counts": int(np.abs(sim.targets_q.astype(int) - np.round(h * host.ANGLE_SCALE)).max()),
        "host_vs_spec_max_rad": round(float(np.abs(h - spec).max()), 5),
        "host_vs_torch_max_rad": round(float(np.abs(h - plain).max()), 5),
        "macs_per_step": _macs(core)["step"],
        "export_dir": d,
    }


def _closed_loop(core: torch.nn.Module, export_dir: Path, steps: int, speed: float,
                 limits: np.ndarray) -> dict[str, object]:  # fmt: skip
    """The host build in closed loop: at a fixed command, and under the export validation's changing commands."""
    from meped_rl.envs import make_env
    from meped_rl.envs.command import CommandConfig
    from meped_rl.export.pipeline import deploy_wrapper
    from meped_rl.export.simulate import simulate

    policy = host.load_host_policy(export_dir)
    fixed = closed_loop.compare_closed_loop(core, policy, speed=speed, steps=steps)
    layout = observation_layout(ROBOT_STATE_KEYS)
    spec = deploy_wrapper(table.tabulated_core(core, policy.motion_table)).eval()
    plain = deploy_wrapper(core).eval()

    class Runner:
        obs_layout, source = layout, str(export_dir)

        def initial_state(self, batch: int = 1) -> torch.Tensor:
            policy.reset()
            return torch.zeros(1, 1)

        def __call__(self, o: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.as_tensor(policy.step(o[0].numpy(), c[0].numpy()), dtype=torch.float32)[None], s

    command = CommandConfig(forward_range=tuple(limits[0]), yaw_rate_range=tuple(limits[1]), envelope=True)
    changing = {}
    for name, ref in (("vs_tabulated_core", spec), ("vs_torch", plain)):
        res = simulate(Runner(), make_env("walk", variant="simplified", seed=0, command=command), steps, ref,
                       ref.initial_state(1))  # fmt: skip
        changing[f"max_joint_target_diff_{name}_rad"] = round(res.max_abs_diff, 5)
        changing[f"median_joint_target_diff_{name}_rad"] = round(float(res.diff_per_step.median()), 5)
    c, t = fixed["c"], fixed["torch"]
    return {"steps": steps,
            "fixed_command": {"speed_command": speed,
                              "max_joint_target_diff_vs_tabulated_core_rad": round(fixed["max_joint_target_diff_rad"],
                                                                                   5),
                              "max_joint_target_diff_vs_torch_rad": round(fixed["max_joint_target_diff_torch_rad"], 5),
                              "speed_c": round(c["forward_speed"], 5), "speed_torch": round(t["forward_speed"], 5),
                              "yaw_rate_c": round(c["yaw_rate"], 5), "yaw_rate_torch": round(t["yaw_rate"], 5),
                              "falls_c": c["falls"], "falls_torch": t["falls"]},
            "changing_commands": changing}  # fmt: skip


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
    p.add_argument("--restart-change", type=float, nargs=2, default=(-0.04, -0.35),
                   help="added to it again at the restart three quarters of the way")  # fmt: skip
    p.add_argument("--limits", type=float, nargs=4, default=(0.0, 0.235, -0.5, 0.5),
                   help="the command ranges: v_forward low high, yaw_rate low high")  # fmt: skip
    p.add_argument("--closed-loop-steps", type=int, default=1000, help="closed-loop MuJoCo steps (0: skip)")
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
    limits = np.asarray(args.limits, np.float64).reshape(2, 2)
    obs, cmd, init = closed_loop.record_inputs(core, args.speed, args.steps)
    change_at, restart_at = args.steps // 2, 3 * args.steps // 4
    cmd, init = cmd.copy(), init.copy()
    cmd[change_at:] += np.asarray(args.command_change, np.float32)
    cmd[restart_at:] += np.asarray(args.restart_change, np.float32)
    init[restart_at] = True
    rec = (obs, cmd, init)
    result: dict[str, object] = {"benchmark": "firmware_sim", "mcu": avr.AVR_MCU, "f_mhz": F_MHZ,
                                 "policy": str(ckpt) if ckpt else "untrained default DNNCPG, robot encoder used "
                                 "(no matching checkpoint)",
                                 "recorded_steps": args.steps, "command_change_at": change_at,
                                 "restart_at": restart_at, "command_limits": limits.tolist()}  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        main_run = measure(core, rec, Path(tmp) / "int8", change_at, limits)
        export_dir = main_run.pop("export_dir")
        result.update(main_run)
        result["within_period"] = result["period_ms_max"] < result["period_ms"]
        result["firmware"] = _firmware_sizes(export_dir, int(result["stack_peak_bytes"]), Path(tmp) / "fw")
        if args.closed_loop_steps > 0:
            result["closed_loop"] = _closed_loop(core, export_dir, args.closed_loop_steps, args.speed, limits)
        keys = ("cycles_per_step", "ms_per_step", "host_vs_spec_max_rad", "flash_bytes")
        full16 = measure(core, rec, Path(tmp) / "int16", change_at, limits, weight_bits=16)
        result["all_int16"] = {k: full16[k] for k in keys}
        out8 = measure(core, rec, Path(tmp) / "out8", change_at, limits, output_bits=8)
        result["int8_output"] = {k: out8[k] for k in keys}
        small = _used(DNNCPG(**SMALL, **bounds).eval())
        s = measure(small, rec, Path(tmp) / "small", change_at, limits)
        result["small_core"] = {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in SMALL.items()},
                                **{k: s[k] for k in ("cycles_per_step", "ms_per_step", "command_change_ms",
                                                     "sram_bytes", "flash_bytes", "macs_per_step")}}  # fmt: skip
    print(json.dumps(result))


if __name__ == "__main__":
    main()
