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

``enable_speed_loop(estimator)`` puts the speed loop of ``meped_rl.modules.speed_loop`` in front of that (the loop
``recipes/evaluate.py speed_loop.enabled`` measures; ``estimator`` is ``recipes/train_speed_estimator.py``'s file or
a ``SpeedEstimator``): the runner keeps the window of what the robot sensed and sent (the observation's IMU fields,
its own last targets, the command the program got), and the estimated speed's gap to the commanded one scales the
forward command, capped at the artefact's ``command_envelope``. Its state restarts at ``reset()`` and, like the
hold's, is left as it was when a step fails.

``enable_stance(blend_time)`` puts the stance gate of ``meped_rl.modules.stance`` after the program (the gate
``recipes/evaluate.py stance.enabled`` measures): while the command as asked stands (|v| < 0.012 m/s and
|w| < 0.05 rad/s) the targets blend into the stand pose (every joint at 0, inside the artefact's ``joint_ranges``)
along a smoothstep over ``blend_time`` seconds, and back out at a start; the program keeps running underneath. The
blend restarts at ``reset()`` (1 if the first command stands, else 0) and is left as it was when a step fails.

Both artefacts compute ``forward(observation [B, 26], command [B, 4], cpg_state [B, n, 2]) ->
(action [B, 8], next_cpg_state [B, n, 2])``; the vector layouts, units, joint order and ranges, the
command limits and the control period come from the artefact's metadata
(``meped_rl.export.metadata``).

Loading (``load_policy(path, sha256=None)``): the file's bytes are read once and checked by
``meped_rl.export.archive.open_verified`` before any torch loader sees them (the pinned ``sha256``, required
for an AOTInductor package since its ``.so`` is native code; the archive's structure, CRCs and members; its
seal over metadata, weights and program), then loaded from those bytes; then the metadata
(``metadata.check``), the program's tensors against ``weights_sha256`` (TorchScript and torch.export; an
AOTInductor package's weights are compiled into its ``.so``, covered by the seal and the pinned digest), and
one probe step from the initial CPG state whose action must have one finite entry per joint and whose next
state the metadata's shape. Each failure is an ``ArtefactError`` naming the file and the problem.

Threads: ``load_policy(path, threads=1)`` sets torch's intra-op thread count (process-wide) to 1
unless told otherwise: a batch-1 step is a few small kernels, and on a loaded 2-core machine torch's
default thread count made it 20-30x slower (5.4 ms instead of 0.2 ms per step measured for ``.pt``).
``threads=None`` leaves torch's setting alone.

Stepping never returns a joint target outside the artefact's ``joint_ranges`` nor a non-finite one (on the
robot a target is a servo command). Inputs are checked first, each a ``ValueError`` naming the input and
layout field: a wrong shape; a dtype that is not real (bool, complex, object); non-finite entries or entries
beyond :data:`OBSERVATION_BOUNDS` (observation) or ``MAX_CPG_STATE`` (a CPG state passed in); a command
outside ``command_limits`` or faster than ``command_envelope`` at its yaw rate (what the gaits can serve).
The program's action is clamped to ``joint_ranges`` (**[choose]** a clamp, not an error: the policy's own
output layer keeps targets inside the ranges, so a clamp only acts on rounding or a wrong program, and a
servo must never see a target beyond its joint's range); a non-finite action or next CPG state raises
``NonFiniteOutputError`` with the runner's held state left as it was. For non-finite outputs the choice is
to fail loudly rather than substitute a target: the caller stops sending, and the servo bridge's 200 ms
watchdog holds the robot's position (``meped_rl.bridge.firmware_model``).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import shutil
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from meped_rl.export._jit import jit_deprecation_acknowledged
from meped_rl.export.archive import METADATA_MEMBER, VerifiedArchive, open_verified, seal, write_digest_file
from meped_rl.export.metadata import (
    MAX_BATCH,
    MAX_CPG_STATE,
    ArtefactError,
    check,
    describe_layout,
    envelope_speed,
    field_of_index,
    layout_size,
    loads,
)
from meped_rl.modules.heading_hold import DEFAULT_GAINS, HeadingHold
from meped_rl.modules.speed_loop import (
    STEP_FEATURES,
    SpeedEstimator,
    SpeedLoop,
    advance,
    load_speed_estimator,
    step_features,
)
from meped_rl.modules.stance import DEFAULT_BLEND_TIME, StanceGate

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
        "the file is truncated, corrupt, or not a meped_rl policy"
    )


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


def _load_aoti(verified: VerifiedArchive) -> Any:
    """The package's compiled model, loaded from the verified bytes through a private copy (the loader
    wants a path; the user's file is not read again)."""
    folder = tempfile.mkdtemp(prefix="meped_rl_aoti_")  # mode 0700
    try:
        copy = Path(folder) / "package.pt2"
        copy.write_bytes(verified.data)
        return torch._inductor.aoti_load_package(str(copy))
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _load_program(path: Path, sha256: str | None = None) -> tuple[Any, dict[str, Any], str, str]:
    """(program, metadata, kind, file SHA-256) of a verified artefact (module docstring)."""
    verified = open_verified(path, sha256)
    kind = verified.kind
    try:
        if kind == "aotinductor":
            program = _AOTIProgram(_load_aoti(verified))
        elif kind == "torch.export":
            # torch's deserializer falls back to an unrestricted unpickler when the safe one refuses the
            # sample inputs: the safe one must accept them here first
            torch.load(io.BytesIO(verified.read("data/sample_inputs/model.pt")), weights_only=True)
            program = torch.export.load(io.BytesIO(verified.data)).module()
        else:
            with jit_deprecation_acknowledged("load"):
                program = torch.jit.load(io.BytesIO(verified.data), map_location="cpu")
    except Exception as e:  # torch raises RuntimeError, ValueError, KeyError, pickle errors, ...
        raise _unreadable(path, kind, e) from e
    try:
        text = verified.read(METADATA_MEMBER)
    except KeyError:
        text = b""
    meta = loads(text, str(path))
    if meta["artefact"] != kind:
        raise ArtefactError(f"{path}: metadata says a {meta['artefact']} artefact, the file loaded as {kind}")
    return program, meta, kind, verified.sha256


#: **[choose]** Magnitude bounds of the observation fields (per entry, the layout's units): far beyond anything
#: the MePed's sensors report (joints within ±pi, a unit quaternion, a gyro's ±35 rad/s, an accelerometer's
#: ±16 g), near enough that a scaled or garbage vector (1e30) is refused. A field not named here: ``1e3``.
OBSERVATION_BOUNDS: dict[str, float] = {"joint_pos": 2 * math.pi, "joint_pos_delta": 2 * math.pi,
                                        "orientation": 1.1, "angular_velocity": 100.0,
                                        "linear_acceleration": 2000.0}  # fmt: skip
DEFAULT_OBSERVATION_BOUND = 1.0e3
_REAL_KINDS = "fiu"  # numpy dtype kinds accepted as input: floating and integer (not bool, complex, object)


def _all_finite(t: torch.Tensor) -> bool:
    """Whether every entry is finite: a NaN or infinity makes the sum non-finite; a finite sum's
    overflow is told apart by the exact check."""
    return math.isfinite(float(t.sum())) or bool(torch.isfinite(t).all())


def _holds_bool(x: list | tuple) -> bool:
    """Whether a (nested) list of numbers holds a bool, which numpy would read as 0 or 1 without a word."""
    return any(_holds_bool(v) if isinstance(v, list | tuple) else isinstance(v, bool | np.bool_) for v in x)


def _f32(x: float) -> str:
    """A float32 input as the shortest decimal that reads back as that float32 (``-0.01``, not the float64
    expansion ``-0.009999999776482582``): the number the check compared, in every digit it has."""
    return str(np.float32(x))


def _real_dtype(x: Any) -> str | None:
    """The dtype's name when ``x`` is an array or tensor of a dtype that is not real (bool, complex, object)."""
    if isinstance(x, torch.Tensor):
        return None if not (x.dtype == torch.bool or x.dtype.is_complex) else str(x.dtype)
    dtype = np.asarray(x).dtype
    return None if dtype.kind in _REAL_KINDS else str(dtype)


class PolicyRunner:
    """Steps an exported policy; see the module docstring. Construct with ``load_policy``; ``sha256`` is the
    artefact file's digest (None when the program did not come from a file)."""

    def __init__(self, program: Any, metadata: dict[str, Any], source: str = "<policy>",
                 sha256: str | None = None) -> None:  # fmt: skip
        self.program = program
        self.metadata = check(metadata, source)
        self.source = source
        self.sha256 = sha256
        self.obs_layout = metadata["observation"]
        self.cmd_layout = metadata["command"]
        self.obs_size = layout_size(self.obs_layout)
        self.cmd_size = layout_size(self.cmd_layout)
        self.state_shape = tuple(int(v) for v in metadata["cpg_state_shape"])
        self.joint_names: tuple[str, ...] = tuple(metadata["joint_names"])
        self.joint_ranges = np.asarray(metadata["joint_ranges"], dtype=np.float64)
        self._action_low_t = torch.from_numpy(self.joint_ranges[:, 0].astype(np.float32))
        self._action_high_t = torch.from_numpy(self.joint_ranges[:, 1].astype(np.float32))
        self._obs_bound = np.concatenate([
            np.full(int(f["size"]), OBSERVATION_BOUNDS.get(f["name"], DEFAULT_OBSERVATION_BOUND))
            for f in self.obs_layout])  # fmt: skip
        # the robot loop's one-observation step, in plain floats, fed two persistent input tensors (_step_one)
        self._obs_in, self._cmd_in = torch.zeros(1, self.obs_size), torch.zeros(1, self.cmd_size)
        self._obs_in_np, self._cmd_in_np = self._obs_in.numpy(), self._cmd_in.numpy()
        self._obs_bound_list: list[float] = self._obs_bound.astype(np.float32).tolist()
        self._low_list: list[float] = self._action_low_t.tolist()
        self._high_list: list[float] = self._action_high_t.tolist()
        self.forward_range = tuple(float(v) for v in metadata["command_limits"]["forward_range"])
        self.yaw_rate_range = tuple(float(v) for v in metadata["command_limits"]["yaw_rate_range"])
        self.command_envelope: list[list[float]] = [[float(w), float(v)] for w, v in metadata["command_envelope"]]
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
        self.speed_loop: SpeedLoop | None = None
        self._estimator: SpeedEstimator | None = None
        self._imu: list[slice] = []  # the observation's IMU fields, set by enable_speed_loop
        self._speed_state: dict[str, torch.Tensor] | None = None
        self.stance: StanceGate | None = None
        self._stance_blend: torch.Tensor | None = None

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
        """The CPG state to start from, ``[batch, n, 2]``; ``ValueError`` unless ``batch`` is an integer in
        ``1 .. MAX_BATCH`` (the exported programs' batch range)."""
        if not isinstance(batch, int | np.integer) or isinstance(batch, bool) or not 1 <= batch <= MAX_BATCH:
            raise ValueError(f"batch must be an integer in [1, {MAX_BATCH}] (the programs' batch range), got "
                             f"{batch!r}")
        return self._initial.expand(int(batch), *self.state_shape).clone()

    def reset(self, batch: int = 1) -> None:
        """Restart the oscillators (a new episode), and the heading hold's target at the next step's heading."""
        self.state = self.initial_state(batch)
        self._hold_state = None
        self._speed_state = None
        self._stance_blend = None

    def enable_stance(self, blend_time: float = DEFAULT_BLEND_TIME) -> StanceGate:
        """Put the stance gate (:class:`~meped_rl.modules.stance.StanceGate`, this artefact's control period, the
        stand pose every joint at 0 clamped into its range) after the program in :meth:`step`; ``ValueError`` for a
        ``blend_time`` it refuses. Returns the gate."""
        pose = torch.clamp(torch.zeros(len(self.joint_names)), self._action_low_t.reshape(-1),
                           self._action_high_t.reshape(-1))
        self.stance = StanceGate(self.control_period_s, blend_time, pose=pose)
        self._stance_blend = None
        return self.stance

    def enable_heading_hold(self, k_p: float = DEFAULT_GAINS[0], k_i: float = DEFAULT_GAINS[1]) -> HeadingHold:
        """Feed the IMU heading back into the yaw-rate command in :meth:`step` (module docstring) with gains
        ``k_p`` (1/s) and ``k_i`` (1/s^2), the output clipped to the artefact's ``yaw_rate_range``; the loop's
        target restarts at the next step's heading. ``ValueError`` for bad gains or an observation without a
        4-value ``orientation`` field."""
        self._orientation = self._field("orientation", 4, "the heading hold")
        self.heading_hold = HeadingHold(self.control_period_s, k_p, k_i, self.yaw_rate_range)
        self._hold_state = None
        return self.heading_hold

    def _field(self, name: str, size: int, what: str) -> slice:
        """The observation's slice of the layout field ``name`` of ``size`` values; ``ValueError`` naming ``what``
        needs it otherwise."""
        starts = np.cumsum([0] + [int(f["size"]) for f in self.obs_layout])
        found = [(int(start), int(f["size"])) for start, f in zip(starts, self.obs_layout, strict=False)
                 if f["name"] == name]
        if not found or found[0][1] != size:
            raise ValueError(f"{self.source}: {what} reads the observation's {name!r} ({size} values); this "
                             f"artefact's observation is {describe_layout(self.obs_layout)}")
        return slice(found[0][0], found[0][0] + size)

    def enable_speed_loop(self, estimator: SpeedEstimator | str | Path, tau: float = 1.5,
                          gain_range: tuple[float, float] = (0.75, 1.25), v_floor: float = 0.06,
                          v_min: float = 0.02) -> SpeedLoop:
        """Feed the estimated forward speed back into the forward command in :meth:`step` (module docstring):
        ``estimator`` a :class:`~meped_rl.modules.speed_loop.SpeedEstimator` or its file (loaded by
        :func:`~meped_rl.modules.speed_loop.load_speed_estimator`, torch only), the loop's settings as
        :class:`~meped_rl.modules.speed_loop.SpeedLoop`'s, its cap the artefact's command envelope. ``ValueError``
        for bad settings, an estimator file it refuses, or an observation without the IMU fields."""
        imu = [self._field("orientation", 4, "the speed loop"), self._field("angular_velocity", 3, "the speed loop"),
               self._field("linear_acceleration", 3, "the speed loop")]
        if not isinstance(estimator, SpeedEstimator):
            estimator = load_speed_estimator(estimator)
        loop = SpeedLoop(self.control_period_s, tau, gain_range, v_floor, v_min,
                         [tuple(k) for k in self.command_envelope])
        self._imu, self._estimator, self.speed_loop = imu, estimator.eval(), loop
        self._speed_state = None
        return loop

    def _speed_command(self, obs: torch.Tensor, cmd: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The speed loop's command ``[B, 2]`` and its state after this step's row (:func:`advance`); the targets
        and the program's command are added by :meth:`_step` once the program has run (``action_before`` is
        ``None`` at the first step after ``reset()``: the targets themselves then)."""
        batch = obs.shape[0]
        old = self._speed_state
        first = old is None or old["window"].shape[0] != batch
        if first:  # no row yet: the window restarts empty, whatever the row holds
            zeros = torch.zeros(batch, len(self.joint_names))
            old = {"window": torch.zeros(batch, self._estimator.window, STEP_FEATURES), "gain": torch.ones(batch),
                   "filled": torch.zeros(batch), "last_action": zeros, "action_before": zeros,
                   "last_command": torch.zeros(batch, 2)}
        row = step_features(*(obs[:, f] for f in self._imu), old["last_action"], old["action_before"],
                            old["last_command"])
        with torch.no_grad():
            out, window, gain, filled = advance(self._estimator, self.speed_loop, cmd, row, old["window"],
                                                old["gain"], old["filled"], torch.full((batch,), first))
        return out, {"window": window, "gain": gain, "filled": filled,
                     "action_before": None if first else old["last_action"]}

    def _refuse(self, a: np.ndarray, layout: list[dict[str, Any]], what: str, bound: np.ndarray | None) -> None:
        """``ValueError`` naming the entries of ``a [B, D]`` (float64) that are non-finite or beyond ``bound``."""
        cols = sorted({int(i) for i in np.nonzero(~np.isfinite(a))[1]})
        if cols:
            raise ValueError(f"{what} has non-finite entries: {', '.join(field_of_index(layout, i) for i in cols)}")
        over = np.nonzero(np.abs(a) > bound)
        parts = [f"{field_of_index(layout, int(j))} = {float(a[i, j])!r} (bound {float(bound[j])!r})"
                 for i, j in zip(*over, strict=True)][:8]  # fmt: skip
        raise ValueError(f"{what} has entries beyond their magnitude bounds: {', '.join(parts)}; laid out as "
                         f"{describe_layout(layout)}")  # fmt: skip

    def _check(self, x: ArrayLike, layout: list[dict[str, Any]], size: int, what: str,
               bound: np.ndarray | None) -> torch.Tensor:  # fmt: skip
        """``x`` as a float32 tensor ``[B, size]`` after the shape, dtype, finiteness and (with ``bound``)
        magnitude checks; ``ValueError`` naming ``what`` and the layout field otherwise."""
        if isinstance(x, np.ndarray) and x.ndim == 1 and x.shape[0] == size and x.dtype.kind in "f":
            # the robot loop's case, checked in numpy before the float32 cast (1e300 must not become inf)
            ok = (np.abs(x) <= bound).all() if bound is not None else math.isfinite(float(x.sum()))
            if not ok:
                self._refuse(x.astype(np.float64).reshape(1, size), layout, what, bound)
            return torch.from_numpy(x.astype(np.float32, copy=False).reshape(1, size))
        bad = _real_dtype(x)
        if bad is None and isinstance(x, list | tuple) and _holds_bool(x):
            bad = "bool (a True / False among the numbers)"
        if bad is not None:
            raise ValueError(f"{what} has dtype {bad}; expected real numbers (float32), laid out as "
                             f"{describe_layout(layout)}")  # fmt: skip
        if isinstance(x, torch.Tensor):  # float16 / bfloat16 have no numpy twin: widened first
            a = (x if x.dtype in (torch.float32, torch.float64) or not x.is_floating_point() else x.double())
            a = a.detach().cpu().numpy()
        else:
            a = np.asarray(x)
        if a.ndim == 1:
            a = a.reshape(1, -1)
        if a.ndim != 2 or a.shape[-1] != size or a.shape[0] == 0:
            raise ValueError(
                f"{what} has shape {tuple(np.shape(x))}; expected ({size},) or (B, {size}) with 1 <= B <= "
                f"{MAX_BATCH}, laid out as {describe_layout(layout)}"
            )
        if a.shape[0] > MAX_BATCH:
            raise ValueError(f"{what} holds a batch of {a.shape[0]}; the programs run batches up to {MAX_BATCH}")
        a64 = a.astype(np.float64)
        if not (np.isfinite(a64).all() and (bound is None or (np.abs(a64) <= bound).all())):
            self._refuse(a64, layout, what, bound)
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32))

    def _check_command_limits(self, cmd: torch.Tensor) -> None:
        """Refuse commands the env would refuse (``metadata.command_limits``) and commands faster than the
        gaits serve at their yaw rate (``metadata.command_envelope``). Plain float math per row: at batch 1 it
        costs a few microseconds, where tensor ops would cost more than the step."""
        (f_lo, f_hi), (w_lo, w_hi) = self.forward_range, self.yaw_rate_range
        for row, (v, w) in enumerate(cmd.tolist()):
            if self._command_ok(v, w):
                continue
            if not f_lo - COMMAND_TOL <= v <= f_hi + COMMAND_TOL:
                why = f"v_forward {_f32(v)} m/s outside forward_range [{f_lo!r}, {f_hi!r}] m/s"
            elif not w_lo - COMMAND_TOL <= w <= w_hi + COMMAND_TOL:
                why = f"yaw_rate {_f32(w)} rad/s outside yaw_rate_range [{w_lo!r}, {w_hi!r}] rad/s"
            else:
                cap = envelope_speed(self.command_envelope, w)
                why = (f"v_forward {_f32(v)} m/s at yaw_rate {_f32(w)} rad/s is faster than the command envelope's "
                       f"{cap!r} m/s there (the fastest the gaits walk while turning at that rate)")
            raise ValueError(
                f"command [{_f32(v)}, {_f32(w)}] (row {row}): {why}; the artefact's command_limits are forward_range "
                f"{list(self.forward_range)} m/s, yaw_rate_range {list(self.yaw_rate_range)} rad/s, below "
                f"command_envelope {self.command_envelope} ([|yaw_rate|, v_max] knots)"
            )

    def _command_ok(self, v: float, w: float) -> bool:
        """Whether ``[v, w]`` lies inside ``command_limits`` and below ``command_envelope`` (NaN does not)."""
        (f_lo, f_hi), (w_lo, w_hi) = self.forward_range, self.yaw_rate_range
        return (f_lo - COMMAND_TOL <= v <= f_hi + COMMAND_TOL and w_lo - COMMAND_TOL <= w <= w_hi + COMMAND_TOL
                and v <= envelope_speed(self.command_envelope, w) + COMMAND_TOL)

    def __call__(
        self, observation: ArrayLike, command: ArrayLike, cpg_state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pure step: ``(observation [B, D], command [B, 2], cpg_state [B, n, 2]) -> (action, next_state)``."""
        action, next_state, _, _, _ = self._step(observation, command, cpg_state, check_state=True)
        return action, next_state

    def _check_state(self, cpg_state: Any, batch: int) -> torch.Tensor:
        bad = _real_dtype(cpg_state)
        if bad is not None:
            raise ValueError(f"cpg_state has dtype {bad}; expected float32 of shape (B, {list(self.state_shape)})")
        state = torch.as_tensor(cpg_state, dtype=torch.float32)
        if tuple(state.shape) != (batch, *self.state_shape):
            raise ValueError(f"batch mismatch: cpg_state {tuple(state.shape)}, expected ({batch}, "
                             f"{', '.join(map(str, self.state_shape))}) for a batch of {batch} observations")
        if not _all_finite(state):
            rows = sorted({int(i) for i in torch.nonzero(~torch.isfinite(state))[:, 0]})
            raise ValueError(f"cpg_state has non-finite entries (batch rows {rows}); restart with reset()")
        if float(state.abs().max()) > MAX_CPG_STATE:
            rows = sorted({int(i) for i in torch.nonzero(state.abs() > MAX_CPG_STATE)[:, 0]})
            raise ValueError(f"cpg_state has entries beyond ±{MAX_CPG_STATE!r} (batch rows {rows}): not an "
                             "oscillator state (their limit cycle has radius about 1); restart with reset()")
        return state

    def _step(self, observation: ArrayLike, command: ArrayLike, cpg_state: torch.Tensor, check_state: bool,
              hold: bool = False, speed: bool = False, stance: bool = False
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, dict[str, torch.Tensor] | None,
                         torch.Tensor | None]:  # fmt: skip
        """Checked inputs -> (clamped action, next CPG state, next heading-hold state or None, next speed-loop
        state or None, next stance blend or None); the command, once checked against the artefact's limits as it
        was asked, goes through :attr:`speed_loop` (with ``speed``), then :attr:`heading_hold` (with ``hold``); the
        program's clamped targets through :attr:`stance` (with ``stance``, on the command as asked)."""
        obs = self._check(observation, self.obs_layout, self.obs_size, "observation", self._obs_bound)
        cmd = self._check(command, self.cmd_layout, self.cmd_size, "command", None)
        state = self._check_state(cpg_state, obs.shape[0]) if check_state else cpg_state
        if not obs.shape[0] == cmd.shape[0] == state.shape[0]:
            raise ValueError(
                f"batch mismatch: observation {tuple(obs.shape)}, command {tuple(cmd.shape)}, cpg_state "
                f"{tuple(state.shape)}; expected (B, {self.obs_size}), (B, {self.cmd_size}), (B, {self.state_shape})"
            )
        self._check_command_limits(cmd)
        asked = cmd
        hold_state = speed_state = blend = None
        if speed:
            cmd, speed_state = self._speed_command(obs, cmd)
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
        if (tuple(action.shape) != (obs.shape[0], len(self.joint_names))
                or tuple(next_state.shape) != (obs.shape[0], *self.state_shape)):
            self._refuse_shapes(tuple(action.shape), tuple(next_state.shape), obs.shape[0])
        # checked before the clamp, which would turn an infinite target into a joint limit
        if not (math.isfinite(float(action.sum())) and float(next_state.abs().max()) <= MAX_CPG_STATE):
            self._refuse_output(action, next_state)
        torch.clamp(action, self._action_low_t, self._action_high_t, out=action)
        if stance:
            old = self._stance_blend
            start = old if old is not None and old.shape[0] == obs.shape[0] else self.stance.initial_state(asked)
            action, blend, _ = self.stance(asked, action, start)
        if speed_state is not None:  # what the next step's row reads: the targets sent and the program's command
            before = speed_state["action_before"]
            speed_state.update(last_action=action.clone(), action_before=action.clone() if before is None else before,
                               last_command=cmd.clone())
        return action, next_state, hold_state, speed_state, blend

    def _refuse_output(self, action: torch.Tensor, next_state: torch.Tensor) -> None:
        """``NonFiniteOutputError`` naming the program's unfit output: a non-finite action, or a next CPG state
        that is not finite or beyond ``MAX_CPG_STATE`` (no oscillator state: fed back, it would drive the next
        steps)."""
        if not bool(torch.isfinite(action).all()):
            what = "a non-finite action"
        elif not bool(torch.isfinite(next_state).all()):
            what = "a non-finite next CPG state"
        else:
            what = (f"a next CPG state of magnitude {float(next_state.abs().max())!r}, beyond ±{MAX_CPG_STATE!r} "
                    "(the oscillators' limit cycle has radius about 1)")
        raise NonFiniteOutputError(
            f"{self.source}: the policy produced {what} from checked inputs; no joint target is returned and the "
            "held state is kept (stop sending: the servo bridge's watchdog holds position)"
        )

    def _refuse_shapes(self, action: tuple[int, ...], next_state: tuple[int, ...], batch: int) -> None:
        raise ArtefactError(
            f"{self.source}: the program returned an action of shape {action} and a CPG state of shape "
            f"{next_state} for a batch of {batch}; the metadata says ({batch}, {len(self.joint_names)}) and "
            f"({batch}, {', '.join(map(str, self.state_shape))})"
        )

    def _step_one(self, observation: np.ndarray, command: np.ndarray) -> np.ndarray | None:
        """:meth:`step` for the robot loop's case (float32 observation ``[D]``, float command ``[2]``, batch 1,
        no heading hold): the same checks and clamp as :meth:`_step` in plain Python floats, about a third of
        its cost at batch 1, where each tensor op costs microseconds. ``None`` when an input fails a check:
        :meth:`step` then takes the checked path, which raises the error naming it."""
        for x, bound in zip(observation.tolist(), self._obs_bound_list, strict=True):
            if not -bound <= x <= bound:  # NaN fails too
                return None
        if not self._command_ok(*command.tolist()):
            return None
        # copied into the same two input tensors every step: a program is fastest fed the tensors it saw last
        self._obs_in_np[0] = observation
        self._cmd_in_np[0] = command
        if self._needs_no_grad:
            with torch.no_grad():
                action, next_state = self.program(self._obs_in, self._cmd_in, self.state)
        else:
            action, next_state = self.program(self._obs_in, self._cmd_in, self.state)
        raw = action.tolist()[0]
        if len(raw) != len(self._low_list) or tuple(next_state.shape) != (1, *self.state_shape):
            self._refuse_shapes(tuple(action.shape), tuple(next_state.shape), 1)
        z = next_state.view(-1).tolist()  # plain floats: two more tensor ops would cost as much as all of this
        if not (math.isfinite(sum(raw) + sum(z)) and max(z) <= MAX_CPG_STATE and min(z) >= -MAX_CPG_STATE):
            self._refuse_output(action, next_state)  # a NaN or inf makes a sum non-finite: max / min see no NaN
        self.state = next_state
        return np.array([min(max(x, lo), hi) for x, lo, hi in zip(raw, self._low_list, self._high_list,
                                                                  strict=True)], dtype=np.float32)  # fmt: skip

    def step(self, observation: ArrayLike, command: ArrayLike) -> np.ndarray:
        """One control step from the held CPG state; returns the joint targets (rad, inside the artefact's
        ``joint_ranges``), ``[8]`` for a single observation or ``[B, 8]`` for a batch (then ``reset(B)`` first)."""
        if (type(observation) is np.ndarray and observation.dtype == np.float32 and observation.shape
                == (self.obs_size,) and type(command) is np.ndarray and command.dtype.kind == "f"
                and command.shape == (2,) and self.cmd_size == 2 and self.heading_hold is None
                and self.speed_loop is None and self.stance is None and self.state.shape[0] == 1):
            action = self._step_one(observation, command)
            if action is not None:
                return action
        single = np.ndim(observation) == 1
        if single and self.state.shape[0] != 1:
            raise ValueError(f"runner holds a batch of {self.state.shape[0]} states; pass (B, {self.obs_size})")
        # the held state is the program's own last output, already checked finite
        action, self.state, hold_state, speed_state, blend = self._step(
            observation, command, self.state, check_state=False, hold=self.heading_hold is not None,
            speed=self.speed_loop is not None, stance=self.stance is not None)
        if hold_state is not None:
            self._hold_state = hold_state
        if speed_state is not None:
            self._speed_state = speed_state
        if blend is not None:
            self._stance_blend = blend
        out = action.numpy()
        return out[0] if single else out


def load_policy(path: str | Path, threads: int | None = 1, sha256: str | None = None) -> PolicyRunner:
    """Load a TorchScript (``.pt``), ``torch.export`` or AOTInductor (``.pt2``) policy with its metadata,
    after setting torch's thread count to ``threads`` (None: leave it). ``sha256`` pins the file's digest
    (its ``<path>.sha256``, written by the export): required for an AOTInductor package, whose ``.so`` is
    native code; checked before anything else is read when given.

    Raises ``FileNotFoundError`` for a missing file, ``ValueError`` for ``threads < 1`` or a malformed
    ``sha256`` and ``ArtefactError`` for a file that is not a regular file, is truncated, corrupt, edited
    after its export, not the pinned one, lacks the meped_rl metadata or does not match it (module docstring).
    """
    p = Path(path)
    if threads is not None:
        if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
            raise ValueError(f"threads must be an integer >= 1 (or None to keep torch's setting), got {threads!r}")
        torch.set_num_threads(threads)
    if not p.exists():
        raise FileNotFoundError(f"policy artefact {p} does not exist")
    if not p.is_file():
        raise ArtefactError(f"{p}: not a regular file (a directory or a device), not a policy artefact")
    program, meta, _, digest = _load_program(p, sha256)
    return PolicyRunner(program, meta, source=str(p), sha256=digest)


def compile_aoti_package(program_path: str | Path, package_path: str | Path) -> Path:
    """Compile a validated ``torch.export`` artefact into an AOTInductor package (needs a C++ compiler;
    about half a minute), with the same metadata (``artefact: "aotinductor"``, the source's weights
    hash) inside, sealed, and its digest in ``<package>.sha256`` (what ``load_policy(package, sha256=...)``
    pins on the robot); the package is loaded back and probed before this returns. Export time only: the
    runner loads the package without a compiler."""
    src, dst = Path(program_path), Path(package_path)
    if dst.suffix != ".pt2":
        raise ValueError(f"an AOTInductor package must be named *.pt2, got {dst}")
    verified = open_verified(src)
    if verified.kind != "torch.export":
        raise ArtefactError(f"{src}: a {verified.kind} artefact; AOTInductor compiles torch.export ones")
    try:
        torch.load(io.BytesIO(verified.read("data/sample_inputs/model.pt")), weights_only=True)
        program = torch.export.load(io.BytesIO(verified.data))
    except Exception as e:
        raise _unreadable(src, "torch.export", e) from e
    source_meta = loads(verified.read(METADATA_MEMBER), str(src))
    if source_meta["artefact"] != "torch.export":
        raise ArtefactError(f"{src}: a {source_meta['artefact']} artefact; AOTInductor compiles torch.export ones")
    meta = dict(source_meta, artefact="aotinductor")
    tmp = dst.with_name(f".tmp.{dst.name}")
    try:
        torch._inductor.aoti_compile_and_package(program, package_path=str(tmp))
        with zipfile.ZipFile(tmp) as archive:
            root = archive.namelist()[0].split("/")[0]
        with zipfile.ZipFile(tmp, "a") as archive:
            archive.writestr(f"{root}/{METADATA_MEMBER}", json.dumps(check(meta, str(dst)), indent=1, sort_keys=True))
        digest = seal(tmp)
        load_policy(tmp, threads=None, sha256=digest)  # the package loads and its probe step runs
        tmp.replace(dst)
        write_digest_file(dst, digest)
    finally:
        tmp.unlink(missing_ok=True)
    return dst
