"""Export a DNN-CPG checkpoint for deployment: TorchScript (.pt), torch.export (.pt2) and C (the
Arduino Mega firmware's policy, ``<name>_c/``) artefacts with their metadata, each validated by a
closed-loop rollout in the simulator before it is written.

    python recipes/export.py checkpoint=outputs/default/pretrain/checkpoint.pt
    python recipes/export.py --config recipes/configs/export.yaml formats=[torch.export] steps=200
    python recipes/export.py formats=[c]      # then: make -C firmware/meped_dnn_cpg MODEL_DIR=outputs/export/dnn_cpg_c

Run the result with the torch-only runner (``meped_rl.export.runner.load_policy``) and send its
actions to the robot with ``meped_rl.bridge.serial_bridge.SerialBridge``.

Exit status 0: every artefact published; 2: nothing (more) published, with one line on stderr naming the
cause -- a bad config value, a missing or unusable checkpoint (one of another architecture than the deploy
signature's among them), an ``out_dir`` that cannot be written, the C compiler failing (its first error
line). Before anything is computed the checkpoint's architecture and ``out_dir`` are checked
(:func:`check_deployable`, :func:`check_out_dir`). A closed-loop check the artefact fails raises
``meped_rl.export.simulate.ExportValidationError`` (nothing of that format is written).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from meped_rl.assets import ACTUATOR_NAMES
from meped_rl.envs import make_env
from meped_rl.envs.command import CommandConfig
from meped_rl.export.c.publish import export_c
from meped_rl.export.pipeline import DeployTarget, check_name, export_policy, load_core
from meped_rl.export.recipe_config import COMMAND_KEYS, SCHEMA
from meped_rl.modules.keys import MOTION_STATE_DIM, ROBOT_STATE_DIM
from meped_rl.training.config import ConfigError, build, load_config
from meped_rl.training.console import quiet_libraries

DEFAULT_CONFIG = Path(__file__).resolve().parent / "configs" / "export.yaml"


def check_deployable(core: Any, checkpoint: str | Path) -> None:
    """``ValueError`` naming ``checkpoint`` unless its DNN-CPG ``core`` has the deploy signature's sizes: the
    command (``MOTION_STATE_DIM``), the robot state (``ROBOT_STATE_DIM``, ``meped_rl.modules.ROBOT_STATE_KEYS``),
    one action per joint (``ACTUATOR_NAMES``), and no vision encoder (the signature has no pixels input)."""
    expected = {"motion_dim": (MOTION_STATE_DIM, "command [v_forward, yaw_rate]"),
                "robot_state_dim": (ROBOT_STATE_DIM, "robot state (meped_rl.modules.ROBOT_STATE_KEYS)"),
                "action_dim": (len(ACTUATOR_NAMES), "joints (ACTUATOR_NAMES)")}
    wrong = [f"{field} {getattr(core, field, None)!r} (the deploy signature's {what}: {size})"
             for field, (size, what) in expected.items() if getattr(core, field, None) != size]
    if getattr(core, "has_vision", False):
        wrong.append("a vision encoder (the deploy signature has no pixels input)")
    if wrong:
        raise ValueError(f"checkpoint {str(checkpoint)!r} holds a DNN-CPG of another architecture than the robot's "
                         f"policy: {'; '.join(wrong)}")


def check_out_dir(out_dir: str | Path) -> Path:
    """``out_dir`` as a folder, made if missing, into which a file can be written; ``ValueError`` naming it and
    the cause otherwise (a file in its place, no permission, a read-only file system)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {str(out)!r} is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as err:
        raise ValueError(f"out_dir {str(out)!r} is not a writable folder: {err.strerror or err}") from None
    return out


def compiler_failure(err: subprocess.CalledProcessError) -> str:
    """One line for a failed compiler run: the compiler, its exit status and its first error line."""
    lines = [line.strip() for line in (err.stderr or "").splitlines() if line.strip()]
    first = next((line for line in lines if "error" in line.lower()), lines[0] if lines else "(no output)")
    command = err.cmd if isinstance(err.cmd, (list, tuple)) else [str(err.cmd)]
    source = next((Path(str(a)).name for a in command if str(a).endswith(".c")), "the C export")
    return (f"the C compiler {Path(str(command[0])).name} failed (exit status {err.returncode}) on {source}: "
            f"{first[:300]}")


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("overrides", nargs="*", help="key=value")
    args = p.parse_args(argv)
    try:
        cfg = load_config(args.config, SCHEMA, args.overrides)
        check_name(cfg["name"])
        command = build(CommandConfig, cfg.command, COMMAND_KEYS, "command.")
        core = load_core(cfg["checkpoint"])
        check_deployable(core, cfg["checkpoint"])
        check_out_dir(cfg["out_dir"])
    except (ConfigError, FileNotFoundError, ValueError) as err:
        print(f"export: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    try:
        paths = export_all(cfg, core, command)
    except subprocess.CalledProcessError as err:
        print(f"export: {compiler_failure(err)} (out_dir {cfg['out_dir']!r}: nothing of the C export written)",
              file=sys.stderr)
        return 2
    except FileNotFoundError as err:  # no C compiler, or a folder removed under the export
        print(f"export: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"export: cannot write the artefacts into out_dir {cfg['out_dir']!r}: {err}", file=sys.stderr)
        return 2
    except ValueError as err:
        print(f"export: {str(err).splitlines()[0]}", file=sys.stderr)
        return 2
    for kind, path in paths.items():
        v = json.loads(Path(f"{path}.json").read_text())["validation"]
        print(f"{kind}: {path} (closed loop {v['closed_loop_steps']} steps, max |diff| {v['max_abs_action_diff']:.2e})")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def export_all(cfg: Any, core: Any, command: CommandConfig) -> dict[str, Path]:
    """Export ``core`` in every format of the validated config ``cfg``, validated in the env of its ``task``,
    ``variant``, ``seed`` and ``command``; ``{format: path}`` of the published artefacts."""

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
    return paths


if __name__ == "__main__":
    raise SystemExit(main())
