"""Export a DNN-CPG core: the deploy wrapper, the artefact writers, and the validated publishing.

``DeployPolicy(core)`` exposes the deployment signature

    forward(observation [B, 26], command [B, 4], cpg_state [B, n, 2]) -> (action [B, 8], next_cpg_state)
    initial_state(batch) -> cpg_state [batch, n, 2]

around ``DNNCPG.forward(motion_state, robot_state, cpg_state) -> (action, next_state, omega, mu)``
(the motion state is the command; the robot state is the observation vector).

``export_policy`` writes each requested artefact (``torchscript`` -> ``<name>.pt``,
``torch.export`` -> ``<name>.pt2``, the metadata of ``meped_rl.export.metadata`` inside, sealed by
``meped_rl.export.archive.seal``) under a temporary name, loads it with the torch-only runner (the
deployment path itself), runs the 1000-step closed-loop check of
``meped_rl.export.simulate.check_closed_loop`` against the eager core, and only then renames it into
place, with ``<name>.<suffix>.json`` beside it (the metadata plus the measured check and the file's
``sha256``) and ``<name>.<suffix>.sha256`` (``sha256sum`` format: the digest to pin on the robot,
``load_policy(path, sha256=...)``). An artefact that fails is deleted and ``ExportValidationError``
raised: nothing unvalidated is ever published.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor, nn

import meped_rl
from meped_rl.export._jit import jit_deprecation_acknowledged
from meped_rl.export.archive import seal, write_digest_file
from meped_rl.export.metadata import (
    FORMAT,
    FORMAT_VERSION,
    MAX_BATCH,
    METADATA_FILE,
    ArtefactError,
    check,
    dumps,
    envelope_speed,
)
from meped_rl.export.runner import load_policy, weights_hash
from meped_rl.export.simulate import check_closed_loop

if TYPE_CHECKING:
    from meped_rl.envs.command import CommandConfig
    from meped_rl.modules import DNNCPG

# Units of the observation fields (the env conventions, meped_rl.envs); the layout itself (names,
# sizes, order) is the DNN-CPG's ROBOT_STATE_KEYS.
OBSERVATION_UNITS: dict[str, str] = {
    "joint_pos": "rad, ACTUATOR_NAMES order",
    "joint_pos_delta": "rad, joint_pos minus joint_pos one control step earlier, 0 at reset",
    "orientation": "quaternion (w, x, y, z), body to world",
    "angular_velocity": "rad/s, body frame (gyro)",
    "linear_acceleration": "m/s^2, body frame (accelerometer, +9.81 along body up at rest)",
}
COMMAND_LAYOUT: list[dict[str, Any]] = [
    {"name": "v_forward", "size": 1, "unit": "m/s, along the heading (meped_rl.envs.command)"},
    {"name": "yaw_rate", "size": 1, "unit": "rad/s, about world z, counter-clockwise"},
]
MAX_EXPORT_BATCH = MAX_BATCH
_NAME = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,99}")


@dataclass(frozen=True)
class DeployTarget:
    """The robot an artefact is for, as its metadata records it: the joints' names and ranges (rad, the
    actuator order), the control period (s), the command ranges of the env it runs in (None: the env's
    default ``CommandConfig`` drawn below the envelope, ``envelope=True``; recorded as ``command_limits``), the
    command envelope (None: the gaits' measured ``SUPPORTED_ENVELOPE``, recorded as ``command_envelope``;
    every command of ``command`` must lie below it: :func:`check_box_in_envelope`) and ``model_info`` added to the
    metadata's ``model`` (where the weights came from: checkpoint, variant)."""

    joint_names: Sequence[str] = ()
    joint_ranges: Sequence[Sequence[float]] = ()
    control_period_s: float = 0.02
    command: CommandConfig | None = None
    model_info: Mapping[str, Any] = field(default_factory=dict)
    command_envelope: Sequence[Sequence[float]] | None = None

    @classmethod
    def of_variant(cls, variant: str, command: CommandConfig | None = None,
                   model_info: Mapping[str, Any] | None = None) -> DeployTarget:
        """The MePed ``variant``'s joints (names, ranges from its MJCF) at the env's control period."""
        from meped_rl.assets import ACTUATOR_NAMES, actuator_ranges
        from meped_rl.envs import CONTROL_TIMESTEP

        return cls(tuple(ACTUATOR_NAMES), actuator_ranges(variant).tolist(), CONTROL_TIMESTEP, command,
                   dict(model_info or {}))

    def model(self, core: nn.Module) -> dict[str, Any]:
        """The metadata's ``model``: the core's class and config (a mapping, ``DNNCPGConfig``: JSON wants a
        dict), then :attr:`model_info`."""
        return {"class": type(core).__name__, "config": dict(getattr(core, "config", None) or {}),
                **self.model_info}


class DeployPolicy(nn.Module):
    """The DNN-CPG core with the deployment signature (module docstring). Plain tensors only, so it
    scripts and exports; the initial CPG state is a buffer, also recorded in the metadata."""

    def __init__(self, core: nn.Module, initial_cpg_state: Tensor) -> None:
        super().__init__()
        if initial_cpg_state.dim() != 2 or initial_cpg_state.shape[-1] != 2:
            raise ValueError(f"initial_cpg_state must be [n, 2], got {tuple(initial_cpg_state.shape)}")
        self.core = core
        self.register_buffer("initial_cpg_state", initial_cpg_state.detach().to(torch.float32).clone())

    def forward(self, observation: Tensor, command: Tensor, cpg_state: Tensor) -> tuple[Tensor, Tensor]:
        action, next_state, _omega, _mu = self.core(command, observation, cpg_state)
        return action, next_state

    @torch.jit.export
    def initial_state(self, batch: int) -> Tensor:
        """The CPG state to start an episode from, ``[batch, n, 2]``."""
        return self.initial_cpg_state.unsqueeze(0).expand(batch, -1, -1).clone()


def observation_layout(names_sizes: Sequence[tuple[str, int]]) -> list[dict[str, Any]]:
    """Metadata layout from the core's ``(name, size)`` pairs, with the units of the env keys."""
    unknown = [n for n, _ in names_sizes if n not in OBSERVATION_UNITS]
    if unknown:
        raise ValueError(f"no unit known for observation fields {unknown}; known: {list(OBSERVATION_UNITS)}")
    return [{"name": n, "size": int(s), "unit": OBSERVATION_UNITS[n]} for n, s in names_sizes]


def build_metadata(policy: DeployPolicy, kind: str, obs_layout: list[dict[str, Any]], target: DeployTarget,
                   model: dict[str, Any], validation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The metadata dict of ``meped_rl.export.metadata`` for ``policy`` written as ``kind`` for ``target``,
    checked (``ArtefactError`` for bad joint ranges, control period, ...)."""
    from meped_rl.envs.command import SUPPORTED_ENVELOPE, CommandConfig

    command = target.command or CommandConfig(envelope=True)
    envelope = SUPPORTED_ENVELOPE if target.command_envelope is None else target.command_envelope
    check_box_in_envelope(command, envelope)
    init = policy.initial_cpg_state
    meta = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "artefact": kind,
        "project_version": meped_rl.__version__,
        "torch_version": torch.__version__,
        "weights_sha256": weights_hash(policy),
        "control_period_s": float(target.control_period_s),
        "observation": obs_layout,
        "command": COMMAND_LAYOUT,
        "command_limits": {"forward_range": [float(v) for v in command.forward_range],
                           "yaw_rate_range": [float(v) for v in command.yaw_rate_range]},  # fmt: skip
        "command_envelope": [[float(w), float(v)] for w, v in envelope],
        "cpg_state_shape": list(init.shape),
        "initial_cpg_state": init.tolist(),
        "joint_names": list(target.joint_names),
        "joint_ranges": [[float(lo), float(hi)] for lo, hi in target.joint_ranges],
        "action_unit": "rad (joint position targets)",
        "model": model,
        "validation": validation or {},
    }
    return check(meta, f"{kind} export")


def check_box_in_envelope(command: CommandConfig, envelope: Sequence[Sequence[float]]) -> None:
    """``ArtefactError`` unless every command ``command`` serves lies below ``envelope``, the artefact's
    ``command_envelope`` (its runner refuses a faster command): ``command.envelope`` draws below the gaits'
    envelope, else the box's fastest speed must be below the envelope at the box's largest |yaw rate| (the
    envelope's speed falls as |yaw rate| rises, so that corner is the binding one)."""
    from meped_rl.envs.command import SUPPORTED_ENVELOPE

    if command.envelope and [list(map(float, k)) for k in envelope] == [list(k) for k in SUPPORTED_ENVELOPE]:
        return
    (_, v_hi), (w_lo, w_hi) = command.forward_range, command.yaw_rate_range
    reach = max(abs(float(w_lo)), abs(float(w_hi)))
    knots = [[float(w), float(v)] for w, v in envelope]
    if reach > knots[-1][0] or v_hi > envelope_speed(knots, reach) + 1e-9:
        cap = envelope_speed(knots, min(reach, knots[-1][0]))
        raise ArtefactError(
            f"command box forward_range {list(command.forward_range)!r} m/s x yaw_rate_range "
            f"{list(command.yaw_rate_range)!r} rad/s reaches above the command envelope stored in the artefact "
            f"({cap!r} m/s at |yaw_rate| {reach!r} rad/s), which its runner refuses: set command.envelope: true "
            "(commands drawn below the envelope) or lower forward_range"
        )


def example_inputs(policy: DeployPolicy, obs_size: int, batch: int = 2) -> tuple[Tensor, Tensor, Tensor]:
    """Inputs of the deployment signature (a standing robot, forward command) for tracing/export."""
    obs = torch.zeros(batch, obs_size)
    cmd = torch.zeros(batch, int(policy.core.motion_dim))  # the core's command width
    cmd[:, 0] = 0.05
    return obs, cmd, policy.initial_state(batch)


def _atomic_write(path: Path, write) -> None:
    """``write(tmp)`` writes torch's archive, :func:`seal` seals it, and only then it takes ``path``'s name."""
    tmp = path.with_name(f".tmp{os.getpid()}.{path.name}")  # keeps the suffix (.pt2)
    try:
        write(str(tmp))
        seal(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_torchscript(policy: DeployPolicy, path: Path, metadata: dict[str, Any]) -> Path:
    """Script ``policy`` (forward and initial_state) and save it, sealed, with the metadata inside."""
    with jit_deprecation_acknowledged("script"):
        scripted = torch.jit.script(policy.eval())
    extra = {METADATA_FILE: dumps(metadata)}
    with jit_deprecation_acknowledged("save"):
        _atomic_write(path, lambda p: torch.jit.save(scripted, p, _extra_files=extra))
    return path


def save_exported(policy: DeployPolicy, path: Path, metadata: dict[str, Any], obs_size: int) -> Path:
    """``torch.export`` the forward with a dynamic batch dimension and save the sealed ``.pt2`` program."""
    batch = torch.export.Dim("batch", min=1, max=MAX_EXPORT_BATCH)
    program = torch.export.export(
        policy.eval(), example_inputs(policy, obs_size), dynamic_shapes=({0: batch}, {0: batch}, {0: batch})
    )
    extra = {METADATA_FILE: dumps(metadata)}
    _atomic_write(path, lambda p: torch.export.save(program, p, extra_files=extra))
    return path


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


def check_name(name: str) -> str:
    """``name`` if it is a plain file stem (letters, digits, ``_ . -``, not starting with a dot), so
    that ``<out_dir>/<name>.pt`` stays inside ``out_dir``; ``ValueError`` otherwise."""
    if not (isinstance(name, str) and _NAME.fullmatch(name)):
        raise ValueError(
            f"artefact name {name!r} must be a plain file stem: 1-100 letters, digits, '_', '.', '-', "
            "not starting with '.' (no directories: the files go to out_dir)"
        )
    return name


def export_policy(
    core: nn.Module,
    out_dir: str | Path,
    env_factory: Callable[[], Any],
    target: DeployTarget = DeployTarget(),
    name: str = "dnn_cpg",
    formats: Sequence[str] = ("torchscript", "torch.export"),
    steps: int = 1000,
    tol: float = 1.0e-5,
    reference: DeployPolicy | None = None,
) -> dict[str, Path]:
    """Write, validate and publish the artefacts for ``target`` (module docstring); returns ``{format: path}``.

    ``env_factory()`` builds a fresh single-robot env for each check of ``steps`` steps (max |action
    difference| ``tol``), whose commands must lie in ``target.command``; ``reference`` defaults to the
    eager ``DeployPolicy`` of ``core``. ``name`` must be a plain file stem (``check_name``).
    """
    from meped_rl.modules import ROBOT_STATE_KEYS

    check_name(name)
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
    model = target.model(core)
    written: dict[str, Path] = {}
    for kind in formats:
        final = out / f"{name}{SUFFIX[kind]}"
        staging = out / f".unvalidated.{final.name}"
        meta = build_metadata(policy, kind, layout, target, model,
                              validation={"closed_loop_steps": steps, "tolerance": tol})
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
        digest = runner.sha256
        write_digest_file(final, digest)
        meta["validation"] = report
        meta["sha256"] = digest
        Path(f"{final}.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        written[kind] = final
    return written
