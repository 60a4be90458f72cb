"""Export a DNN-CPG checkpoint for deployment: TorchScript (.pt) and torch.export (.pt2) artefacts
with their metadata, each validated by a closed-loop rollout in the simulator before it is written.

    python recipes/export.py checkpoint=outputs/pretrain/checkpoint.pt
    python recipes/export.py --config recipes/configs/export.yaml formats=[torch.export] steps=200

Run the result with the torch-only runner (``meped_rl.export.runner.load_policy``) and send its
actions to the robot with ``meped_rl.export.serial_bridge.SerialBridge``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import yaml

from meped_rl.assets import ACTUATOR_NAMES, VARIANTS, actuator_ranges
from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.export.pipeline import SUFFIX, export_policy, load_core

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "export.yaml"


def load_config(path: Path, overrides: list[str]) -> dict[str, Any]:
    """The config file with ``key=value`` overrides (values parsed as YAML); checked."""
    cfg = yaml.safe_load(path.read_text())
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in cfg:
            raise SystemExit(f"bad override {item!r}: expected key=value with key in {sorted(cfg)}")
        cfg[key] = yaml.safe_load(value)
    problems = []
    if not isinstance(cfg["formats"], list) or not cfg["formats"] or any(f not in SUFFIX for f in cfg["formats"]):
        problems.append(f"formats must be a non-empty list of {list(SUFFIX)}, got {cfg['formats']!r}")
    if cfg["variant"] not in VARIANTS:
        problems.append(f"variant must be one of {list(VARIANTS)}, got {cfg['variant']!r}")
    if not isinstance(cfg["steps"], int) or cfg["steps"] < 1:
        problems.append(f"steps must be an integer >= 1, got {cfg['steps']!r}")
    if not isinstance(cfg["tolerance"], float) or not cfg["tolerance"] > 0:
        problems.append(f"tolerance must be a float > 0 (write 1.0e-5, with a dot), got {cfg['tolerance']!r}")
    if problems:
        raise SystemExit("config error: " + "; ".join(problems))
    return cfg


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("overrides", nargs="*", help="key=value")
    args = p.parse_args()
    cfg = load_config(args.config, args.overrides)

    core = load_core(cfg["checkpoint"])
    ranges = actuator_ranges(cfg["variant"])
    t0 = time.perf_counter()
    paths = export_policy(
        core,
        cfg["out_dir"],
        lambda: make_env(cfg["task"], variant=cfg["variant"], seed=cfg["seed"]),
        name=cfg["name"],
        formats=cfg["formats"],
        joint_names=ACTUATOR_NAMES,
        joint_ranges=ranges.tolist(),
        control_period_s=CONTROL_TIMESTEP,
        steps=cfg["steps"],
        tol=cfg["tolerance"],
        extra_model_info={"checkpoint": str(cfg["checkpoint"]), "variant": cfg["variant"]},
    )
    for kind, path in paths.items():
        v = json.loads(Path(f"{path}.json").read_text())["validation"]
        print(f"{kind}: {path} (closed loop {v['closed_loop_steps']} steps, max |diff| {v['max_abs_action_diff']:.2e})")
    print(f"done in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
