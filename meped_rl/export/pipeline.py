"""Export a DNN-CPG core: write, load back through the runner, validate in closed loop, publish.

``export_policy`` writes each requested artefact (``torchscript`` -> ``<name>.pt``,
``torch.export`` -> ``<name>.pt2``) under a temporary name, loads it with the torch-only runner
(the deployment path itself), runs the 1000-step closed-loop check of
``meped_rl.export.simulate.check_closed_loop`` against the eager core, and only then renames it into
place, with ``<name>.<suffix>.json`` beside it (the metadata plus the measured check). An artefact
that fails is deleted and ``ExportValidationError`` raised: nothing unvalidated is ever published.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from meped_rl.export.deploy import DeployPolicy, build_metadata, observation_layout, save_exported, save_torchscript
from meped_rl.export.runner import load_policy
from meped_rl.export.simulate import check_closed_loop

if TYPE_CHECKING:
    from meped_rl.modules import DNNCPG

SUFFIX = {"torchscript": ".pt", "torch.export": ".pt2"}


def load_core(path: str | Path) -> DNNCPG:
    """The DNN-CPG core of a pre-training checkpoint (``meped_rl.training.pretrain``).

    ``load_pretrained_core`` already checks the file (missing, unreadable, another format, a simple
    DNN-CPG, mismatched weights) and names it in its messages; here they get the export's wording:
    ``FileNotFoundError`` "does not exist", ``ValueError`` "not a usable DNN-CPG checkpoint: <why>".
    """
    from meped_rl.training.pretrain import load_pretrained_core

    try:
        return load_pretrained_core(path)
    except FileNotFoundError as e:
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist (or is not a file)") from e
    except ValueError as e:
        raise ValueError(f"not a usable DNN-CPG checkpoint: {e}") from e


def deploy_wrapper(core: nn.Module) -> DeployPolicy:
    """``DeployPolicy`` around ``core``, starting from the all-zero CPG state, which the core
    replaces by its on-cycle initial state at the first step (``HopfOscillator.resolve``)."""
    if getattr(core, "has_vision", False):
        raise ValueError("this DNN-CPG has a vision encoder; the deploy signature has no pixels input")
    return DeployPolicy(core, torch.zeros(core.num_oscillators, 2))


def export_policy(
    core: nn.Module,
    out_dir: str | Path,
    env_factory: Callable[[], Any],
    name: str = "dnn_cpg",
    formats: Sequence[str] = ("torchscript", "torch.export"),
    joint_names: Sequence[str] = (),
    joint_ranges: Sequence[Sequence[float]] = (),
    control_period_s: float = 0.02,
    steps: int = 1000,
    tol: float = 1.0e-5,
    extra_model_info: dict[str, Any] | None = None,
    reference: DeployPolicy | None = None,
) -> dict[str, Path]:
    """Write, validate and publish the artefacts (module docstring); returns ``{format: path}``.

    ``env_factory()`` builds a fresh single-robot env for each check; ``reference`` defaults to the
    eager ``DeployPolicy`` of ``core``.
    """
    from meped_rl.modules import ROBOT_STATE_KEYS

    unknown = [f for f in formats if f not in SUFFIX]
    if unknown or not formats:
        raise ValueError(f"unknown export formats {unknown}; valid: {list(SUFFIX)}")
    if steps < 1 or not tol > 0:
        raise ValueError(f"need steps >= 1 and tol > 0, got steps={steps}, tol={tol}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy = deploy_wrapper(core).eval()
    ref = (reference or policy).eval()
    layout = observation_layout(ROBOT_STATE_KEYS)
    model = {"class": type(core).__name__, "config": getattr(core, "config", {}), **(extra_model_info or {})}
    written: dict[str, Path] = {}
    for kind in formats:
        final = out / f"{name}{SUFFIX[kind]}"
        staging = out / f".unvalidated.{final.name}"
        meta = build_metadata(policy, kind, layout, joint_names, joint_ranges, control_period_s, model,
                              validation={"closed_loop_steps": steps, "tolerance": tol})  # fmt: skip
        try:
            if kind == "torchscript":
                save_torchscript(policy, staging, meta)
            else:
                save_exported(policy, staging, meta, sum(s for _, s in ROBOT_STATE_KEYS))
            runner = load_policy(staging)
            report = check_closed_loop(runner, env_factory(), ref, steps=steps, tol=tol)
        except BaseException:
            staging.unlink(missing_ok=True)
            raise
        os.replace(staging, final)
        meta["validation"] = report
        Path(f"{final}.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        written[kind] = final
    return written
