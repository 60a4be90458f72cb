"""The C export (host build, ctypes) against the torch core over a 1000-step closed-loop MuJoCo rollout.

Prints one JSON line: the largest joint-target difference while the C policy drives (the torch core
alongside on the same observations), and the walking metrics of the C-driven and the torch-driven
rollouts (forward speed, yaw rate, falls, COT; ``meped_rl.export.c.closed_loop``), with the speed
ratio. The policy is ``--checkpoint`` (default: the pre-training checkpoint of recipes/pretrain.py);
the fixed-point formats are calibrated on a separate torch rollout of ``--calibration-steps``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import torch

from meped_rl.export.c import closed_loop, host, render
from meped_rl.export.pipeline import COMMAND_LAYOUT, load_core, observation_layout
from meped_rl.modules import ROBOT_STATE_KEYS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=Path("outputs/default/pretrain/checkpoint.pt"))
    p.add_argument("--speed", type=float, default=0.06, help="commanded forward speed (m/s)")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--calibration-steps", type=int, default=300)
    p.add_argument("--weight-bits", type=int, default=8)
    args = p.parse_args()
    torch.set_num_threads(1)
    core = load_core(args.checkpoint)
    obs, cmd, _ = closed_loop.record_inputs(core, args.speed, args.calibration_steps, seed=1)
    with tempfile.TemporaryDirectory() as tmp:
        d = render.write_c_export(core, tmp, (obs, cmd), observation_layout(ROBOT_STATE_KEYS), COMMAND_LAYOUT,
                                  weight_bits=args.weight_bits)  # fmt: skip
        res = closed_loop.compare_closed_loop(core, host.load_host_policy(d), args.speed, args.steps)
    c, t = res["c"], res["torch"]
    print(json.dumps({"benchmark": "c_policy_closed_loop", "policy": str(args.checkpoint), "speed_command": args.speed,
                      "weight_bits": args.weight_bits, "steps": args.steps,
                      "max_joint_target_diff_rad": round(res["max_joint_target_diff_rad"], 5),
                      "speed_ratio_c_over_torch": round(c["forward_speed"] / t["forward_speed"], 4),
                      "c": {k: round(v, 5) if isinstance(v, float) else v for k, v in c.items()},
                      "torch": {k: round(v, 5) if isinstance(v, float) else v for k, v in t.items()}}))  # fmt: skip


if __name__ == "__main__":
    main()
