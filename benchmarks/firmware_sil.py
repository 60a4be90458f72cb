"""The whole DNN-CPG sketch in simavr driving the MuJoCo robot (software in the loop), against the torch policy.

Prints one JSON line. The policy (``--checkpoint``, default the pre-training checkpoint of ``recipes/pretrain.py``)
is exported as ``recipes/export.py formats=[c]`` does (validated in closed loop; ``--export`` takes an existing
export folder instead), the sketch of ``firmware/meped_dnn_cpg`` is built with it (arduino-mk, as for the board)
and run in simavr (``meped_rl.bridge.sil``): the host sends a motion frame every 20 ms of the AVR's clock
(``--host-period-us``: a host clock that runs slow or fast against the Mega's) with
the env's command and IMU readings, the env steps with the joint angles of the servo pulses the sketch
produces. The command follows the demo's path (``recipes/configs/evaluate.yaml``'s ``path``: straight, left
turn, right turn, stop, 0.5 s ramps; ``--then`` appends segments), and the torch policy walks the same env and seed
behind the torch stance gate (``meped_rl.modules.stance.StanceGate``, as the sketch's ``motion_apply`` gates its
policy's targets). Reported:

- per segment (its first second left out: the ramp and the settling) forward speed and yaw rate of the SIL
  walk and of the torch policy, their ratio, and the heading at the segment's end; falls of each;
- ``timing`` (``sil.walk_timing``): the whole sketch's loop time (serial parsing, the step, the PWM write,
  interrupts), worst and mean over the iterations that ran a step; the serial round trip (a frame's first
  byte on the line to its ack's last byte); the command latency (a frame with a new command received to the
  PWM write of the step that ran on it); the share of frames whose step finished inside their own 20 ms window;
- ``link``: the sketch's counters at the end (frames accepted, stale, discarded bytes, rejected, restarts,
  steps), the largest difference between the targets it holds and the angles its pulses stand for, and the steps
  whose targets were the stand pose exactly (the stance gate at rest);
- ``plain_sim``: the same walk in plain simulation (no AVR, no link), to tell apart what the SIL walk's
  difference from the torch policy comes from: ``c_host``: the host build of the C export in the torch
  policy's loop (the motion table and the fixed point), behind the firmware's stance gate (``HostPolicy.stance``,
  ``StanceGateSpec``); ``c_host_own_targets``: that, with the observation the
  Mega gives its policy (``joint_pos`` its own last targets, ``joint_pos_delta`` their change:
  ``MotionFirmwareModel``); the SIL walk adds the link's timing (a frame, 4.9 ms on the line, then the Mega's
  next step) to it;
- ``wall_s``: how long the run took here (simavr runs the ATmega2560 at about a fifth of real time).
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

DEFAULT_CHECKPOINT = Path("outputs/default/pretrain/checkpoint.pt")
LIMITS = np.array([[0.0, 0.235], [-0.5, 0.5]])


def _path() -> tuple[list[float], list[float], list[float], float]:
    import yaml

    cfg = yaml.safe_load((Path(__file__).resolve().parents[1] / "recipes" / "configs" / "evaluate.yaml").read_text())
    p = cfg["path"]
    return p["durations"], p["speeds"], p["yaw_rates"], float(p["ramp_duration"])


def _segments(td, durations: list[float], dt: float, settle_s: float = 1.0) -> list[dict[str, float]]:
    from meped_rl.kinematics import yaw as base_yaw

    pos = td["next", "base_pos"][0].double().numpy()
    yaw = base_yaw(td["next", "base_quat"][0].double()).numpy()
    n = len(pos)
    out, start = [], 0
    for d in durations:
        end = min(start + int(round(d / dt)), n)
        a = min(start + int(round(settle_s / dt)), end - 1)
        if end - a < 2:
            break
        dxy = np.diff(pos[a:end, :2], axis=0)
        heading = np.stack([np.cos(yaw[a:end - 1]), np.sin(yaw[a:end - 1])], axis=1)
        dyaw = (np.diff(yaw[a:end]) + math.pi) % (2 * math.pi) - math.pi
        out.append({"forward_speed": float((dxy * heading).sum(1).mean() / dt), "yaw_rate": float(dyaw.mean() / dt),
                    "heading_end_deg": float(np.degrees(yaw[end - 1]))})  # fmt: skip
        start = end
    return out


class _HostDriver:
    """The C export's host build behind the firmware's stance gate (``policy.stance``, where the export has one) as a
    rollout policy, optionally with the Mega's own joint angles as its ``joint_pos`` / ``joint_pos_delta`` (its last
    targets and their change, clamped to the joint ranges)."""

    def __init__(self, policy, layout: list[dict], own_targets: bool) -> None:
        from meped_rl.assets import actuator_ranges
        from meped_rl.bridge.protocol import ranges_to_fixed

        self.policy, self.layout, self.own = policy, layout, own_targets
        self.ranges_q = ranges_to_fixed(actuator_ranges("simplified"))
        at, self.offsets = 0, {}
        for f in layout:
            self.offsets[f["name"]] = at
            at += int(f["size"])
        self.targets = self.prev = None
        self.blend = 0

    def __call__(self, td):
        from meped_rl.export.simulate import observation_vector

        obs = observation_vector(td, self.layout)[0].numpy().astype(np.float32)
        restart = bool(td["is_init"].any())
        if restart:
            self.policy.reset()
            self.targets = self.prev = None
        if self.own and self.targets is not None:
            scale = np.float32(1e-4)
            j, d = self.offsets["joint_pos"], self.offsets["joint_pos_delta"]
            obs[j : j + 8] = self.targets.astype(np.float32) * scale
            first = self.prev is None
            obs[d : d + 8] = 0.0 if first else obs[j : j + 8] - self.prev.astype(np.float32) * scale
        cmd = td["command"][0].numpy()
        q = self.policy.step_q(obs, cmd)
        if self.policy.stance is not None:
            self.blend = self.policy.stance.next_k(self.blend, cmd, restart)
            q = self.policy.stance.gate(q, self.blend)
        q = np.clip(q, self.ranges_q[:, 0], self.ranges_q[:, 1])
        self.prev, self.targets = self.targets, q
        td["action"] = torch.as_tensor(q / 1e4, dtype=torch.float32)[None]
        return td


class _StanceTorchDriver:
    """The torch core behind ``meped_rl.modules.stance.StanceGate`` (its defaults) as a rollout policy: the torch
    policy whose gate the sketch's follows."""

    def __init__(self, core, dt: float) -> None:
        from meped_rl.export.c import closed_loop
        from meped_rl.modules.stance import StanceGate

        self.core, self.gate, self.blend = closed_loop._TorchDriver(core), StanceGate(dt), None

    def __call__(self, td):
        cmd = td["command"].to(torch.float32)
        action = self.core.act(td)
        if self.blend is None or bool(td["is_init"].any()):
            self.blend = self.gate.initial_state(cmd)
        td["action"], self.blend, _ = self.gate(cmd, action, self.blend)
        return td


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--export", type=Path, default=None, help="an existing C export folder (skips the export)")
    p.add_argument("--seed", type=int, default=12345, help="the env's seed (the evaluation's first)")
    p.add_argument("--seconds", type=float, default=None, help="walk only this long (default: the whole path)")
    p.add_argument("--host-period-us", type=int, default=20_000,
                   help="the host's frame period in us of the AVR's clock (20000: the clocks agree; 20100: the host's "
                        "runs 0.5 %% slow)")  # fmt: skip
    p.add_argument("--then", type=float, nargs=3, action="append", default=[], metavar=("V", "W", "SECONDS"),
                   help="a segment [v, w] of SECONDS after the path's (repeatable): a start after the stop, whose "
                        "ramp steps with a new command while the stance gate blends out")  # fmt: skip
    args = p.parse_args()
    from meped_rl.bridge import protocol, sil

    why = sil.sil_missing()
    if why:
        print(json.dumps({"benchmark": "firmware_sil", "skipped": why}))
        return
    from meped_rl.envs import CONTROL_TIMESTEP
    from meped_rl.export.pipeline import load_core, observation_layout
    from meped_rl.modules import ROBOT_STATE_KEYS
    from meped_rl.training.evaluation import EvalEpisodes, make_eval_env, run_episodes

    torch.set_num_threads(1)
    ckpt = args.checkpoint or DEFAULT_CHECKPOINT
    core = load_core(ckpt)
    durations, speeds, rates, _ramp = _path()
    names = ["straight", "left", "right", "stop"] + [f"then_{k + 1}" for k in range(len(args.then))]
    for v, w, seconds in args.then:
        durations, speeds, rates = [*durations, seconds], [*speeds, v], [*rates, w]
    total = sum(durations) if args.seconds is None else args.seconds
    steps = int(round(total / CONTROL_TIMESTEP))
    spec = EvalEpisodes("walk", 0.0, 1, total, args.seed, sequence=tuple(zip(durations, speeds, rates, strict=True)))
    layout = observation_layout(ROBOT_STATE_KEYS)
    sensors = sum(int(f["size"]) for f in protocol.sensor_layout(layout))
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        export = args.export
        if export is None:
            from meped_rl.envs import make_env
            from meped_rl.envs.command import CommandConfig
            from meped_rl.export.c.publish import export_c
            from meped_rl.export.pipeline import DeployTarget

            command = CommandConfig(forward_range=tuple(LIMITS[0]), yaw_rate_range=tuple(LIMITS[1]), envelope=True)
            export = export_c(core, tmp, lambda: make_env("walk", variant="simplified", seed=0, command=command),
                              target=DeployTarget.of_variant("simplified", command))
        with sil.SketchSim(export, Path(tmp) / "sil", int(core.motion_dim), sensors) as sim:
            env = make_eval_env(spec)
            td_sil, log = sil.walk(sim, env, steps, layout, LIMITS, frame_period_cycles=args.host_period_us * 16)
            env.close()
        wall = time.perf_counter() - t0
        from meped_rl.export.c.host import load_host_policy

        host = load_host_policy(export)
        plain = {}
        for name, own in (("c_host", False), ("c_host_own_targets", True)):
            env = make_eval_env(spec)
            td, _ = run_episodes(env, _HostDriver(host, layout, own), steps)
            env.close()
            plain[name] = _segments(td, durations, CONTROL_TIMESTEP)
    env = make_eval_env(spec)
    td_torch, _ = run_episodes(env, _StanceTorchDriver(core, CONTROL_TIMESTEP), steps)
    env.close()
    seg_sil = _segments(td_sil, durations, CONTROL_TIMESTEP)
    seg_torch = _segments(td_torch, durations, CONTROL_TIMESTEP)
    segments = []
    for name, cmd_v, cmd_w, a, b in zip(names, speeds, rates, seg_sil, seg_torch, strict=False):
        segments.append({"segment": name, "command": [cmd_v, cmd_w],
                         **{f"{k}_sil": round(v, 4) for k, v in a.items()},
                         **{f"{k}_torch": round(v, 4) for k, v in b.items()},
                         "speed_ratio": round(a["forward_speed"] / b["forward_speed"], 4)
                         if abs(b["forward_speed"]) > 1e-3 else None,
                         "yaw_rate_ratio": round(a["yaw_rate"] / b["yaw_rate"], 4)
                         if abs(b["yaw_rate"]) > 1e-2 else None,
                         "heading_diff_deg": round(a["heading_end_deg"] - b["heading_end_deg"], 3)})  # fmt: skip
    falls = {name: int(td["next", "terminated"].any()) for name, td in (("sil", td_sil), ("torch", td_torch))}
    plain_sim = {name: [{"segment": s["segment"], **{k: round(v, 4) for k, v in seg.items()},
                         "speed_ratio": round(seg["forward_speed"] / t["forward_speed"], 4)
                         if abs(t["forward_speed"]) > 1e-3 else None,
                         "yaw_rate_ratio": round(seg["yaw_rate"] / t["yaw_rate"], 4) if abs(t["yaw_rate"]) > 1e-2
                         else None}
                        for s, seg, t in zip(segments, segs, seg_torch, strict=False)]
                 for name, segs in plain.items()}  # fmt: skip
    m = log.final_motion
    link = {k: int(m[k]) for k in ("accepted", "stale", "discarded", "rejected", "restarts", "steps")}
    pulses = sil.pulses_to_angles(np.stack(log.step_pulses))
    link["pulse_vs_target_max_rad"] = round(float(np.abs(pulses - np.stack(log.step_targets) / 1e4).max()), 5)
    link["steps_at_stand_pose"] = int((np.stack(log.step_targets) == 0).all(1).sum())  # the stance gate's rest
    print(json.dumps({"benchmark": "firmware_sil", "policy": str(ckpt), "export": str(args.export or "exported here"),
                      "seed": args.seed, "steps": steps, "host_period_us": args.host_period_us, "segments": segments,
                      "falls": falls,
                      "timing": sil.walk_timing(log), "link": link, "plain_sim": plain_sim,
                      "wall_s": round(wall, 1)}))  # fmt: skip


if __name__ == "__main__":
    main()
