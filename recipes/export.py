"""Export a DNN-CPG checkpoint for deployment: TorchScript (.pt) and torch.export (.pt2) artefacts
with their metadata, each validated by a closed-loop rollout in the simulator before it is written.

    python recipes/export.py checkpoint=outputs/default/pretrain/checkpoint.pt
    python recipes/export.py --config recipes/configs/export.yaml formats=[torch.export] steps=200

Run the result with the torch-only runner (``meped_rl.export.runner.load_policy``) and send its
actions to the robot with ``meped_rl.bridge.serial_bridge.SerialBridge``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from meped_rl.assets import ACTUATOR_NAMES, VARIANTS, actuator_ranges
from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.config import CommandConfig
from meped_rl.export.pipeline import SUFFIX, check_name, export_policy, load_core
from meped_rl.training.config import ConfigError, Field, load_config

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "export.yaml"


SCHEMA: dict[str, Any] = {
    "checkpoint": Field(str, help="outputs/<run>/pretrain/checkpoint.pt of recipes/pretrain.py"),
    "out_dir": Field(str),
    "name": Field(str, help="file stem of the artefacts in out_dir (no directories)"),
    "formats": Field(list, item=str, choices=tuple(SUFFIX), min_length=1),
    "task": Field(str, choices=("walk", "rough")),
    "variant": Field(str, choices=VARIANTS),
    "seed": Field(int, low=0),
    "command": {  # the env's CommandConfig: the closed-loop check's commands, and the runner's limits
        "heading_range": Field(list, item=float, length=2, help="rad, 0 = the body's forward axis"),
        "speed_range": Field(list, item=float, length=2, help="m/s"),
    },
    "steps": Field(int, low=1, help="closed-loop validation steps"),
    "tolerance": Field(float, gt=0.0, help="max |exported - eager| action difference (rad)"),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("overrides", nargs="*", help="key=value")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_name(cfg["name"])
        command = CommandConfig(heading_range=tuple(cfg["command"]["heading_range"]),
                                speed_range=tuple(cfg["command"]["speed_range"]))  # fmt: skip
        core = load_core(cfg["checkpoint"])
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    ranges = actuator_ranges(cfg["variant"])
    t0 = time.perf_counter()
    paths = export_policy(
        core,
        cfg["out_dir"],
        lambda: make_env(cfg["task"], variant=cfg["variant"], seed=cfg["seed"], command=command),
        name=cfg["name"],
        formats=cfg["formats"],
        joint_names=ACTUATOR_NAMES,
        joint_ranges=ranges.tolist(),
        control_period_s=CONTROL_TIMESTEP,
        steps=cfg["steps"],
        tol=cfg["tolerance"],
        extra_model_info={"checkpoint": str(cfg["checkpoint"]), "variant": cfg["variant"]},
        command=command,
    )
    for kind, path in paths.items():
        v = json.loads(Path(f"{path}.json").read_text())["validation"]
        print(f"{kind}: {path} (closed loop {v['closed_loop_steps']} steps, max |diff| {v['max_abs_action_diff']:.2e})")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
