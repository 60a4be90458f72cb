"""Export a DNN-CPG checkpoint for deployment: TorchScript (.pt), torch.export (.pt2) and C (the
Arduino Mega firmware's policy, ``<name>_c/``) artefacts with their metadata, each validated by a
closed-loop rollout in the simulator before it is written.

    python recipes/export.py checkpoint=outputs/default/pretrain/checkpoint.pt
    python recipes/export.py --config recipes/configs/export.yaml formats=[torch.export] steps=200
    python recipes/export.py formats=[c]      # then: make -C firmware/meped_dnn_cpg MODEL_DIR=outputs/export/dnn_cpg_c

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

from meped_rl.assets import VARIANTS
from meped_rl.envs import make_env
from meped_rl.envs.command import CommandConfig
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.export.c.publish import export_c
from meped_rl.export.pipeline import SUFFIX, DeployTarget, check_name, export_policy, load_core
from meped_rl.training.config import ConfigError, Field, build, dataclass_section, load_config

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "export.yaml"
COMMAND_KEYS = ("forward_range", "yaw_rate_range", "envelope")


SCHEMA: dict[str, Any] = {
    "checkpoint": Field(str, help="outputs/<run>/pretrain/checkpoint.pt of recipes/pretrain.py"),
    "out_dir": Field(str),
    "name": Field(str, help="file stem of the artefacts in out_dir (no directories)"),
    "formats": Field(list, item=str, choices=(*SUFFIX, "c"), min_length=1),
    "task": Field(str, choices=LOCOMOTION_TASKS),
    "variant": Field(str, choices=VARIANTS),
    "seed": Field(int, low=0),
    # the env's CommandConfig: the closed-loop check's commands, and the runner's limits
    "command": dataclass_section(CommandConfig, COMMAND_KEYS, forward_range="m/s, v_forward (meped_rl.envs.command)",
                                 yaw_rate_range="rad/s, counter-clockwise"),
    "steps": Field(int, low=1, help="closed-loop validation steps"),
    "tolerance": Field(float, gt=0.0, help="max |exported - eager| action difference (rad)"),
    "c": {  # the C export (meped_rl.export.c): fixed point, so its own tolerance
        "weight_bits": Field(int, choices=(8, 16), help="weights of the hidden layers (the last is int16)"),
        "tolerance": Field(float, gt=0.0, help="max |C - eager| joint-target difference (rad)"),
        "calibration_steps": Field(int, low=1, help="closed-loop steps the fixed-point formats are sized on"),
    },
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("overrides", nargs="*", help="key=value")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_name(cfg["name"])
        command = build(CommandConfig, cfg.command, COMMAND_KEYS, "command.")
        core = load_core(cfg["checkpoint"])
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()

    def env_factory():
        return make_env(cfg["task"], variant=cfg["variant"], seed=cfg["seed"], command=command)

    target = DeployTarget.of_variant(cfg["variant"], command,
                                     {"checkpoint": str(cfg["checkpoint"]), "variant": cfg["variant"]})
    common = {"target": target, "name": cfg["name"], "steps": cfg["steps"]}
    torch_formats = [f for f in cfg["formats"] if f != "c"]
    paths = {}
    if torch_formats:
        paths = export_policy(core, cfg["out_dir"], env_factory, formats=torch_formats, tol=cfg["tolerance"], **common)
    if "c" in cfg["formats"]:
        paths["c"] = export_c(core, cfg["out_dir"], env_factory, tol=cfg["c"]["tolerance"],
                              weight_bits=cfg["c"]["weight_bits"], calibration_steps=cfg["c"]["calibration_steps"],
                              **common)  # fmt: skip
    for kind, path in paths.items():
        v = json.loads(Path(f"{path}.json").read_text())["validation"]
        print(f"{kind}: {path} (closed loop {v['closed_loop_steps']} steps, max |diff| {v['max_abs_action_diff']:.2e})")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
