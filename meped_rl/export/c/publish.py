"""The ``c`` format of ``recipes/export.py``: write, validate in closed loop, then publish.

``export_c(core, out_dir, env_factory, ...)`` follows the other formats (``meped_rl.export.pipeline``):

1. a closed-loop rollout of the eager policy in ``env_factory()`` gives the calibration set of the
   fixed-point formats;
2. the C folder is written under a staging name, compiled for the host, and driven through
   ``meped_rl.export.simulate.check_closed_loop`` (``steps`` steps in the simulator, every joint target
   within ``tol`` of the reference's, ``ExportValidationError`` otherwise). The reference is the eager
   policy with its motion encoder tabulated as the C export's (``meped_rl.export.c.table.tabulated_core``):
   the check measures the C code's fixed-point arithmetic; the table's own effect, against the eager
   policy itself, is measured on the same rollout and published (``c.vs_eager``);
3. only then is it renamed to ``<out_dir>/<name>_c/`` with ``<name>_c.json`` beside it: the metadata
   of the other artefacts (layouts, joint names and ranges, control period, command limits, weights
   hash) with ``artefact: "c"``, the C build's figures, the motion table (nodes, flash bytes, its error
   against the float encoder over the command box, ``c.motion_table``), the SHA-256 of every C source of the
   folder (``c.sources_sha256``, also the folder's ``SHA256SUMS``), the stance gate the motion firmware applies
   after the policy (``c.stance_gate``: the header's ``DNN_CPG_STANCE_*``, or None) and the measured check. A failed
   folder is deleted.

The validation is the policy's (``dnn_cpg_step``): the stance gate is the firmware's (``motion_core.c``), outside
it, as ``meped_rl.modules.stance.StanceGate`` is outside the torch core; ``tests/test_firmware.py`` checks the
firmware's against the torch gate.

The header records the command limits (``DNN_CPG_CMD_LOW_INIT`` / ``DNN_CPG_CMD_HIGH_INIT``, in the
command layout's order): the host policy refuses a command outside them (``meped_rl.export.c.host``), and
compiles only sources that match ``c.sources_sha256``. Build the firmware from that folder
(``firmware/meped_dnn_cpg``'s Makefile, ``MODEL_DIR=...``) after ``sha256sum -c SHA256SUMS`` in it.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from meped_rl.export.c.graph import extract
from meped_rl.export.c.host import HostPolicy, load_host_policy
from meped_rl.export.c.render import MODEL_HEADER, SOURCES_MANIFEST, parse_manifest, write_c_export
from meped_rl.export.c.table import table_error as motion_table_error
from meped_rl.export.c.table import tabulated_core

C_TOLERANCE = 0.01  # rad: the bound on the C policy's joint targets against its torch specification
#: The metadata's ``command_limits`` entry of each command field (``meped_rl.export.pipeline.COMMAND_LAYOUT``).
LIMIT_KEYS: dict[str, str] = {"v_forward": "forward_range", "yaw_rate": "yaw_rate_range"}


def command_limit_rows(meta: dict[str, Any]) -> np.ndarray:
    """``[M, 2]`` low and high of each command value, in the metadata's command layout order, from its
    ``command_limits``; ``ValueError`` for a command field it has no range for."""
    rows = []
    for f in meta["command"]:
        key = LIMIT_KEYS.get(f["name"])
        if key is None or key not in meta["command_limits"]:
            raise ValueError(f"no command limit for the command field {f['name']!r} (known: {LIMIT_KEYS})")
        rows += [[float(v) for v in meta["command_limits"][key]]] * int(f["size"])
    return np.asarray(rows, dtype=np.float64)


class HostRunner:
    """A ``HostPolicy`` behind the runner interface ``simulate`` drives. The C policy holds its own
    oscillator state: the state tensor passed around is a placeholder, and ``initial_state`` (called
    at every episode start) restarts the C oscillators."""

    def __init__(self, policy: HostPolicy, obs_layout: list[dict[str, Any]], source: str) -> None:
        self.policy, self.obs_layout, self.source = policy, obs_layout, source

    def initial_state(self, batch: int = 1) -> Tensor:
        if batch != 1:
            raise ValueError(f"the C policy steps one robot, got batch {batch}")
        self.policy.reset()
        return torch.zeros(1, 1)

    def __call__(self, observation: Tensor, command: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        action = self.policy.step(np.asarray(observation[0]), np.asarray(command[0]))
        return torch.as_tensor(action, dtype=torch.float32)[None], state


class _Alongside:
    """The reference of the check (``spec``: the eager policy with the C export's motion table) with the eager
    policy itself alongside on the same inputs and its own state; ``max_diff_eager`` is the largest difference of
    the reference's actions from the eager policy's (the table's effect)."""

    def __init__(self, spec: nn.Module, eager: nn.Module) -> None:
        self.spec, self.eager, self.state, self.max_diff_eager = spec, eager, None, 0.0

    def __call__(self, observation: Tensor, command: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        if self.state is None or not bool(state.any()):  # an episode start (an all-zero state)
            self.state = state.clone()
        out, next_state = self.spec(observation, command, state)
        eager_out, self.state = self.eager(observation, command, self.state)
        self.max_diff_eager = max(self.max_diff_eager, float((out - eager_out).abs().max()))
        return out, next_state


def _calibration_rollout(policy: nn.Module, env: Any, obs_layout: list[dict[str, Any]],
                         steps: int) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    from meped_rl.export.simulate import observation_vector

    td, state, obs, cmd = env.reset(), policy.initial_state(1), [], []
    with torch.no_grad():
        for _ in range(steps):
            o, c = observation_vector(td, obs_layout), td["command"].to(torch.float32)
            action, state = policy(o, c, state)
            obs.append(o[0].numpy())
            cmd.append(c[0].numpy())
            td["action"] = action
            td = env.step_mdp(env.step(td))
            if bool(td["done"].any()):
                td, state = env.reset(), policy.initial_state(1)
    return np.stack(obs), np.stack(cmd)


def export_c(core: nn.Module, out_dir: str | Path, env_factory: Callable[[], Any], target: Any = None,
             name: str = "dnn_cpg", steps: int = 1000, tol: float = C_TOLERANCE, calibration_steps: int = 300,
             weight_bits: int = 8) -> Path:  # fmt: skip
    """Write, validate and publish ``<out_dir>/<name>_c/`` (module docstring) for ``target`` (a
    ``meped_rl.export.pipeline.DeployTarget``; None: its defaults); returns the folder."""
    from meped_rl.export.pipeline import (
        DeployTarget,
        build_metadata,
        check_name,
        deploy_wrapper,
        observation_layout,
    )
    from meped_rl.export.simulate import check_closed_loop
    from meped_rl.modules import ROBOT_STATE_KEYS

    check_name(name)
    if steps < 1 or calibration_steps < 1 or not tol > 0:
        raise ValueError(f"need steps >= 1, calibration_steps >= 1 and tol > 0, got {steps}, {calibration_steps}, "
                         f"{tol}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    policy = deploy_wrapper(core).eval()
    layout = observation_layout(ROBOT_STATE_KEYS)
    target = target or DeployTarget()
    model = target.model(core)
    meta = build_metadata(policy, "torch.export", layout, target, model)
    meta["artefact"] = "c"
    final, staging = out / f"{name}_c", out / f".unvalidated.{name}_c"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        calib = _calibration_rollout(policy, env_factory(), layout, calibration_steps)
        info = {"policy": model["class"], "calibration": f"{calibration_steps} closed-loop simulator steps"}
        write_c_export(core, staging, calib, layout, meta["command"], weight_bits=weight_bits, info=info,
                       command_limits=command_limit_rows(meta))
        sources = parse_manifest((staging / SOURCES_MANIFEST).read_text(), str(staging / SOURCES_MANIFEST))
        host = load_host_policy(staging, sources)  # the build validated is that of the published hashes
        runner = HostRunner(host, layout, str(final))
        spec = deploy_wrapper(tabulated_core(core, host.motion_table)).eval()
        eager = _Alongside(spec, policy)
        report = check_closed_loop(runner, env_factory(), eager, steps=steps, tol=tol,
                                   reference_initial_state=policy.initial_state(1))  # fmt: skip
        table_error = motion_table_error(extract(core), host.motion_table)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    for built in staging.glob("*.so"):
        built.unlink()
    shutil.rmtree(final, ignore_errors=True)
    staging.rename(final)
    meta["validation"] = report
    meta["c"] = {"folder": final.name, "model_header": MODEL_HEADER, "weight_bits": weight_bits,
                 "action_unit": "1e-4 rad counts (int16), as the serial protocol",
                 "command_latency_steps": 0, "sources_manifest": SOURCES_MANIFEST, "sources_sha256": sources,
                 "vs_eager": {"max_abs_action_diff": eager.max_diff_eager, "closed_loop_steps": steps},
                 "motion_table": {"nodes": host.motion_table.counts, "flash_bytes": host.motion_table.flash_bytes(),
                                  "error_vs_float_encoder": table_error},
                 "stance_gate": None if host.stance is None else {
                     "applied_by": "the motion firmware (motion_core.c motion_apply), after the policy",
                     "command_index": {"v_forward": host.stance.v_at, "yaw_rate": host.stance.w_at},
                     "stand_speed": host.stance.stand_speed, "stand_yaw_rate": host.stance.stand_yaw_rate,
                     "blend_steps": host.stance.steps, "stand_pose": "every target 0"}}  # fmt: skip
    Path(f"{final}.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
    return final
