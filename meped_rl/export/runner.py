"""Torch-only runner for exported DNN-CPG policies: TorchScript ``.pt``, ``torch.export`` ``.pt2``, and
AOTInductor packages (``.pt2`` archives holding a compiled ``.so``, written by ``compile_aoti_package``).

Runs on the robot's computer with only ``torch`` and ``numpy`` installed: nothing on this module's
import path imports TorchRL, tensordict, MuJoCo or dm-control (a test checks it in a subprocess
that cannot import them).

    runner = load_policy("outputs/export/dnn_cpg.pt2")   # threads=1: torch.set_num_threads(1)
    runner.reset()                                   # CPG state from the artefact, batch 1
    action = runner.step(observation, command)       # [26], [4] -> [8] rad; keeps the CPG state
    runner.enable_heading_hold()                     # optional: the IMU heading fed back into the yaw rate

``enable_heading_hold(k_p, k_i)`` puts the heading hold of ``meped_rl.modules.heading_hold`` (the loop the
evaluation grid measures, ``recipes/evaluate.py heading_hold.enabled``) in front of the program in
:meth:`PolicyRunner.step`: the commanded yaw rate becomes a heading the robot keeps, read from the
observation's ``orientation`` quaternion. Its state (target heading, integral) is held beside the CPG state,
starts from the heading of the first step after ``reset()``, and is left as it was when a step fails. The
pure ``__call__`` stays open loop.

Both artefacts compute ``forward(observation [B, 26], command [B, 4], cpg_state [B, n, 2]) ->
(action [B, 8], next_cpg_state [B, n, 2])``; the vector layouts, units, joint order and ranges, the
command limits and the control period come from the artefact's metadata
(``meped_rl.export.metadata``).

Loading checks, each failure an ``ArtefactError`` naming the file and the problem: the zip
archive's CRC-32 of every member (a changed byte anywhere), the metadata (``metadata.check``), the
program's tensors against ``weights_sha256`` (TorchScript and torch.export; an AOTInductor package's
weights are compiled into its ``.so``, which the CRCs protect, and were checked against the same hash
when it was packaged), and one probe step from the initial CPG state whose action must have one
finite entry per joint and whose next state the metadata's shape.

Threads: ``load_policy(path, threads=1)`` sets torch's intra-op thread count (process-wide) to 1
unless told otherwise: a batch-1 step is a few small kernels, and on a loaded 2-core machine torch's
default thread count made it 20-30x slower (5.4 ms instead of 0.2 ms per step measured for ``.pt``).
``threads=None`` leaves torch's setting alone.

Stepping never returns a non-finite joint target (on the robot a target is a servo command):
inputs are checked first (``ValueError`` naming the layout field: non-finite observation, command
or CPG state entries, a wrong shape, a command outside ``command_limits`` such as a speed the env
would refuse), and a non-finite action or next CPG state raises ``NonFiniteOutputError`` with the
runner's held state left as it was. The choice is to fail loudly rather than substitute a target:
the caller stops sending, and the servo bridge's 200 ms watchdog holds the robot's position
(``meped_rl.bridge.firmware_model``).
"""

from __future__ import annotations

import hashlib
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from meped_rl.export._jit import jit_deprecation_acknowledged
from meped_rl.export.metadata import (
    METADATA_FILE,
    ArtefactError,
    check,
    describe_layout,
    field_of_index,
    layout_size,
    loads,
)
from meped_rl.modules.heading_hold import DEFAULT_GAINS, HeadingHold

ArrayLike = np.ndarray | torch.Tensor
COMMAND_TOL = 1e-6  # m/s or rad/s beyond forward_range / yaw_rate_range (float32 commands)


class NonFiniteOutputError(RuntimeError):
    """The program produced a NaN or infinite action or CPG state: no joint target is returned."""


def weights_hash(module: nn.Module) -> str:
    """SHA-256 over every parameter and buffer (names, dtypes, shapes and bytes, in sorted name
    order), non-persistent buffers included: the tensors the program computes with."""
    tensors = dict(module.named_parameters())
    tensors.update(module.named_buffers())
    h = hashlib.sha256()
    for name, t in sorted(tensors.items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _unreadable(path: Path, kind: str, e: Exception) -> ArtefactError:
    return ArtefactError(
        f"{path}: cannot load as a {kind} artefact ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
        "the file is truncated, corrupt, or not a meped_rl policy "
        "(.pt2 files are read as torch.export programs, anything else as TorchScript)"
    )


def _check_archive(path: Path, kind: str) -> None:
    """Both artefact kinds are zip archives holding a CRC-32 per member: verify them all."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except Exception as e:  # BadZipFile, EOFError, zlib.error, OSError, ...
        raise _unreadable(path, kind, e) from e
    if bad is not None:
        raise ArtefactError(
            f"{path}: corrupt: archive member {bad!r} fails its CRC-32 check (the file changed after it "
            "was written); copy or re-export it"
        )


AOTI_MARKER = "/data/aotinductor/"  # archive members of an AOTInductor package
AOTI_METADATA = f"extra/{METADATA_FILE}"  # where compile_aoti_package puts the metadata in the package


def _kind(path: Path) -> str:
    if path.suffix != ".pt2":
        return "torchscript"
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except Exception:  # unreadable: reported by _check_archive with the kind's wording
        return "torch.export"
    return "aotinductor" if any(AOTI_MARKER in n for n in names) else "torch.export"


def _aoti_metadata(path: Path) -> str:
    with zipfile.ZipFile(path) as archive:
        members = [n for n in archive.namelist() if n.endswith("/" + AOTI_METADATA)]
        return archive.read(members[0]).decode() if members else ""


class _AOTIProgram:
    """An AOTInductor package's model with the two-output call of the other artefacts. It calls the
    compiled model's loader with the flat input list directly: the package's own ``__call__`` flattens
    and unflattens its arguments with pytree, which cost more than the model itself at batch 1."""

    def __init__(self, model: Any) -> None:
        self.model = model
        self._run = model.loader.run

    def __call__(self, observation: torch.Tensor, command: torch.Tensor, cpg_state: torch.Tensor) -> Any:
        action, next_state = self._run([observation.contiguous(), command.contiguous(), cpg_state.contiguous()])
        return action, next_state


def _load_program(path: Path) -> tuple[Any, dict[str, Any], str]:
    extra = {METADATA_FILE: ""}
    kind = _kind(path)
    _check_archive(path, kind)
    try:
        if kind == "aotinductor":
            program = _AOTIProgram(torch._inductor.aoti_load_package(str(path)))
            extra[METADATA_FILE] = _aoti_metadata(path)
        elif kind == "torch.export":
            program = torch.export.load(str(path), extra_files=extra).module()
        else:
            with jit_deprecation_acknowledged("load"):
                program = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as e:  # torch raises RuntimeError, ValueError, KeyError, zipfile errors, ...
        raise _unreadable(path, kind, e) from e
    meta = loads(extra[METADATA_FILE], str(path))
    if meta["artefact"] != kind:
        raise ArtefactError(f"{path}: metadata says a {meta['artefact']} artefact, the file loaded as {kind}")
    return program, meta, kind


def _all_finite(t: torch.Tensor) -> bool:
    """Whether every entry is finite: a NaN or infinity makes the sum non-finite; a finite sum's
    overflow is told apart by the exact check."""
    return math.isfinite(float(t.sum())) or bool(torch.isfinite(t).all())


class PolicyRunner:
    """Steps an exported policy; see the module docstring. Construct with ``load_policy``."""

    def __init__(self, program: Any, metadata: dict[str, Any], source: str = "<policy>") -> None:
        self.program = program
        self.metadata = check(metadata, source)
        self.source = source
        self.obs_layout = metadata["observation"]
        self.cmd_layout = metadata["command"]
        self.obs_size = layout_size(self.obs_layout)
        self.cmd_size = layout_size(self.cmd_layout)
        self.state_shape = tuple(int(v) for v in metadata["cpg_state_shape"])
        self.joint_names: tuple[str, ...] = tuple(metadata["joint_names"])
        self.joint_ranges = np.asarray(metadata["joint_ranges"], dtype=np.float64)
        self.forward_range = tuple(float(v) for v in metadata["command_limits"]["forward_range"])
        self.yaw_rate_range = tuple(float(v) for v in metadata["command_limits"]["yaw_rate_range"])
        self.control_period_s = float(metadata["control_period_s"])
        self._initial = torch.tensor(metadata["initial_cpg_state"], dtype=torch.float32)
        self._needs_no_grad = not isinstance(program, _AOTIProgram)
        actual = metadata["weights_sha256"] if isinstance(program, _AOTIProgram) else weights_hash(program)
        if actual != metadata["weights_sha256"]:
            raise ArtefactError(
                f"{source}: the program's weights hash to {actual}, the metadata's weights_sha256 says "
                f"{metadata['weights_sha256']}: the weights were changed or the metadata belongs to another export"
            )
        self._probe()
        self.state = self.initial_state(1)
        self.heading_hold: HeadingHold | None = None
        self._hold_state: torch.Tensor | None = None
        self._orientation = slice(0, 0)  # the observation's quaternion, set by enable_heading_hold

    def _probe(self) -> None:
        """One step from the initial state on a neutral input: output widths as the metadata says."""
        cmd = torch.zeros(1, self.cmd_size)
        cmd[0, 0] = 1.0
        try:
            with torch.no_grad():
                action, next_state = self.program(torch.zeros(1, self.obs_size), cmd, self.initial_state(1))
        except Exception as e:
            raise ArtefactError(
                f"{self.source}: the program does not run on the metadata's layouts (observation "
                f"{self.obs_size}, command {self.cmd_size}, cpg_state {self.state_shape}): "
                f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
            ) from e
        n = len(self.joint_names)
        if tuple(action.shape) != (1, n) or tuple(next_state.shape) != (1, *self.state_shape):
            raise ArtefactError(
                f"{self.source}: the program returns an action of shape {tuple(action.shape)} and a CPG state of "
                f"shape {tuple(next_state.shape)}; the metadata says {n} joints ({', '.join(self.joint_names)}) "
                f"and cpg_state_shape {list(self.state_shape)}"
            )
        if not (bool(torch.isfinite(action).all()) and bool(torch.isfinite(next_state).all())):
            raise ArtefactError(f"{self.source}: the program's first step from its initial state is not finite")

    def initial_state(self, batch: int = 1) -> torch.Tensor:
        """The CPG state to start from, ``[batch, n, 2]``."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        return self._initial.expand(batch, *self.state_shape).clone()

    def reset(self, batch: int = 1) -> None:
        """Restart the oscillators (a new episode), and the heading hold's target at the next step's heading."""
        self.state = self.initial_state(batch)
        self._hold_state = None

    def enable_heading_hold(self, k_p: float = DEFAULT_GAINS[0], k_i: float = DEFAULT_GAINS[1]) -> HeadingHold:
        """Feed the IMU heading back into the yaw-rate command in :meth:`step` (module docstring) with gains
        ``k_p`` (1/s) and ``k_i`` (1/s^2), the output clipped to the artefact's ``yaw_rate_range``; the loop's
        target restarts at the next step's heading. ``ValueError`` for bad gains or an observation without a
        4-value ``orientation`` field."""
        starts = np.cumsum([0] + [int(f["size"]) for f in self.obs_layout])
        found = [(int(start), int(f["size"])) for start, f in zip(starts, self.obs_layout, strict=False)
                 if f["name"] == "orientation"]
        if not found or found[0][1] != 4:
            raise ValueError(f"{self.source}: the heading hold reads the observation's 'orientation' quaternion "
                             f"(4 values); this artefact's observation is {describe_layout(self.obs_layout)}")
        self._orientation = slice(found[0][0], found[0][0] + 4)
        self.heading_hold = HeadingHold(self.control_period_s, k_p, k_i, self.yaw_rate_range)
        self._hold_state = None
        return self.heading_hold

    def _check(self, x: ArrayLike, layout: list[dict[str, Any]], size: int, what: str) -> torch.Tensor:
        if not isinstance(x, torch.Tensor):  # numpy in: checked in numpy, handed over without a copy
            a = np.ascontiguousarray(x, dtype=np.float32)
            if a.ndim == 1 and a.shape[0] == size:
                if not math.isfinite(float(a.sum())) and not np.isfinite(a).all():
                    bad = ", ".join(field_of_index(layout, int(i)) for i in np.nonzero(~np.isfinite(a))[0])
                    raise ValueError(f"{what} has non-finite entries: {bad}")
                return torch.from_numpy(a.reshape(1, size))
            x = a
        t = torch.as_tensor(x, dtype=torch.float32)
        if t.dim() == 1:
            t = t.unsqueeze(0)
        if t.dim() != 2 or t.shape[-1] != size:
            raise ValueError(
                f"{what} has shape {tuple(np.shape(x))}; expected ({size},) or (B, {size}) laid out as "
                f"{describe_layout(layout)}"
            )
        if not _all_finite(t):
            idx = sorted({int(i) for i in torch.nonzero(~torch.isfinite(t))[:, 1]})
            raise ValueError(f"{what} has non-finite entries: {', '.join(field_of_index(layout, i) for i in idx)}")
        return t

    def _check_command_limits(self, cmd: torch.Tensor) -> None:
        """Refuse commands the env would refuse (``metadata.command_limits``). Plain float64 math per
        row: at batch 1 it costs a few microseconds, where tensor ops would cost more than the step."""
        (f_lo, f_hi), (w_lo, w_hi) = self.forward_range, self.yaw_rate_range
        for row, (v, w) in enumerate(cmd.tolist()):
            if not f_lo - COMMAND_TOL <= v <= f_hi + COMMAND_TOL:
                why = f"v_forward {v:.4g} m/s outside forward_range [{f_lo:g}, {f_hi:g}] m/s"
            elif not w_lo - COMMAND_TOL <= w <= w_hi + COMMAND_TOL:
                why = f"yaw_rate {w:.4g} rad/s outside yaw_rate_range [{w_lo:g}, {w_hi:g}] rad/s"
            else:
                continue
            raise ValueError(
                f"command {[v, w]} (row {row}): {why}; the artefact's command_limits (what its env accepts) are "
                f"forward_range {list(self.forward_range)} m/s, yaw_rate_range {list(self.yaw_rate_range)} rad/s"
            )

    def __call__(
        self, observation: ArrayLike, command: ArrayLike, cpg_state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pure step: ``(observation [B, D], command [B, 2], cpg_state [B, n, 2]) -> (action, next_state)``."""
        action, next_state, _ = self._step(observation, command, cpg_state, check_state=True)
        return action, next_state

    def _step(self, observation: ArrayLike, command: ArrayLike, cpg_state: torch.Tensor, check_state: bool,
              hold: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:  # fmt: skip
        """Checked inputs -> (action, next CPG state, next heading-hold state or None); with ``hold`` the command,
        once checked against the artefact's limits as it was asked, goes through :attr:`heading_hold` first."""
        obs = self._check(observation, self.obs_layout, self.obs_size, "observation")
        cmd = self._check(command, self.cmd_layout, self.cmd_size, "command")
        state = cpg_state if not check_state else torch.as_tensor(cpg_state, dtype=torch.float32)
        if (check_state and tuple(state.shape) != (obs.shape[0], *self.state_shape)) or not (
                obs.shape[0] == cmd.shape[0] == state.shape[0]):  # fmt: skip
            raise ValueError(
                f"batch mismatch: observation {tuple(obs.shape)}, command {tuple(cmd.shape)}, cpg_state "
                f"{tuple(state.shape)}; expected (B, {self.obs_size}), (B, {self.cmd_size}), (B, {self.state_shape})"
            )
        if check_state and not _all_finite(state):
            rows = sorted({int(i) for i in torch.nonzero(~torch.isfinite(state))[:, 0]})
            raise ValueError(f"cpg_state has non-finite entries (batch rows {rows}); restart with reset()")
        self._check_command_limits(cmd)
        hold_state = None
        if hold:
            q = obs[:, self._orientation]
            start = self._hold_state if self._hold_state is not None else self.heading_hold.initial_state(q)
            with torch.no_grad():
                cmd, hold_state = self.heading_hold(cmd, q, start)
        if self._needs_no_grad:
            with torch.no_grad():
                action, next_state = self.program(obs, cmd, state)
        else:  # a compiled AOTInductor model records no autograd graph
            action, next_state = self.program(obs, cmd, state)
        if not math.isfinite(float(action.sum()) + float(next_state.sum())):  # inf - inf is NaN: caught too
            for name, t in (("action", action), ("next CPG state", next_state)):
                if not bool(torch.isfinite(t).all()):
                    raise NonFiniteOutputError(
                        f"{self.source}: the policy produced a non-finite {name} from finite inputs; no joint "
                        "target is returned (stop sending: the servo bridge's watchdog holds position)"
                    )
        return action, next_state, hold_state

    def step(self, observation: ArrayLike, command: ArrayLike) -> np.ndarray:
        """One control step from the held CPG state; returns the joint targets (rad), ``[8]`` for a
        single observation or ``[B, 8]`` for a batch (then ``reset(B)`` first)."""
        single = np.ndim(observation) == 1
        if single and self.state.shape[0] != 1:
            raise ValueError(f"runner holds a batch of {self.state.shape[0]} states; pass (B, {self.obs_size})")
        # the held state is the program's own last output, already checked finite
        action, self.state, hold_state = self._step(observation, command, self.state, check_state=False,
                                                    hold=self.heading_hold is not None)
        if hold_state is not None:
            self._hold_state = hold_state
        out = action.numpy()
        return out[0] if single else out


def load_policy(path: str | Path, threads: int | None = 1) -> PolicyRunner:
    """Load a TorchScript (``.pt``), ``torch.export`` or AOTInductor (``.pt2``) policy with its metadata,
    after setting torch's thread count to ``threads`` (None: leave it).

    Raises ``FileNotFoundError`` for a missing file, ``ValueError`` for ``threads < 1`` and
    ``ArtefactError`` for a file that is truncated, corrupt, lacks the meped_rl metadata or does not
    match it (module docstring).
    """
    p = Path(path)
    if threads is not None:
        if int(threads) < 1:
            raise ValueError(f"threads must be >= 1 (or None to keep torch's setting), got {threads}")
        torch.set_num_threads(int(threads))
    if not p.is_file():
        raise FileNotFoundError(f"policy artefact {p} does not exist")
    program, meta, _ = _load_program(p)
    return PolicyRunner(program, meta, source=str(p))


def compile_aoti_package(program_path: str | Path, package_path: str | Path) -> Path:
    """Compile a validated ``torch.export`` artefact into an AOTInductor package (needs a C++ compiler;
    about half a minute), with the same metadata (``artefact: "aotinductor"``, the source's weights
    hash) inside; the package is loaded back and probed before this returns. Export time only: the
    runner loads the package without a compiler."""
    src, dst = Path(program_path), Path(package_path)
    if dst.suffix != ".pt2":
        raise ValueError(f"an AOTInductor package must be named *.pt2, got {dst}")
    extra = {METADATA_FILE: ""}
    _check_archive(src, "torch.export")
    try:
        program = torch.export.load(str(src), extra_files=extra)
    except Exception as e:
        raise _unreadable(src, "torch.export", e) from e
    source_meta = loads(extra[METADATA_FILE], str(src))
    if source_meta["artefact"] != "torch.export":
        raise ArtefactError(f"{src}: a {source_meta['artefact']} artefact; AOTInductor compiles torch.export ones")
    meta = dict(source_meta, artefact="aotinductor")
    tmp = dst.with_name(f".tmp.{dst.name}")
    try:
        torch._inductor.aoti_compile_and_package(program, package_path=str(tmp))
        with zipfile.ZipFile(tmp) as archive:
            root = archive.namelist()[0].split("/")[0]
        with zipfile.ZipFile(tmp, "a") as archive:
            archive.writestr(f"{root}/{AOTI_METADATA}", json.dumps(check(meta, str(dst)), indent=1, sort_keys=True))
        load_policy(tmp, threads=None)  # the package loads and its probe step runs
        tmp.replace(dst)
    finally:
        tmp.unlink(missing_ok=True)
    return dst
