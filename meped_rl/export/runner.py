"""Torch-only runner for exported DNN-CPG policies (TorchScript ``.pt`` or ``torch.export`` ``.pt2``).

Runs on the robot's computer with only ``torch`` and ``numpy`` installed: nothing on this module's
import path imports TorchRL, tensordict, MuJoCo or dm-control (a test checks it in a subprocess
that cannot import them).

    runner = load_policy("outputs/export/dnn_cpg.pt2")
    runner.reset()                                   # CPG state from the artefact, batch 1
    action = runner.step(observation, command)       # [26], [4] -> [8] rad; keeps the CPG state

Both artefacts compute ``forward(observation [B, 26], command [B, 4], cpg_state [B, n, 2]) ->
(action [B, 8], next_cpg_state [B, n, 2])``; the vector layouts, units, joint order and ranges and
the control period come from the artefact's metadata (``meped_rl.export.metadata``), and inputs
are checked against them with errors that name the expected layout.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from meped_rl.export._jit import jit_deprecation_acknowledged
from meped_rl.export.metadata import (
    METADATA_FILE,
    ArtefactError,
    describe_layout,
    field_of_index,
    layout_size,
    loads,
)

ArrayLike = np.ndarray | torch.Tensor


def _load_program(path: Path) -> tuple[Any, dict[str, Any], str]:
    extra = {METADATA_FILE: ""}
    kind = "torch.export" if path.suffix == ".pt2" else "torchscript"
    try:
        if kind == "torch.export":
            program = torch.export.load(str(path), extra_files=extra).module()
        else:
            with jit_deprecation_acknowledged("load"):
                program = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as e:  # torch raises RuntimeError, ValueError, KeyError, zipfile errors, ...
        raise ArtefactError(
            f"{path}: cannot load as a {kind} artefact ({type(e).__name__}: {str(e).splitlines()[0][:200]}); "
            "the file is truncated, corrupt, or not a meped_rl policy "
            "(.pt2 files are read as torch.export programs, anything else as TorchScript)"
        ) from e
    meta = loads(extra[METADATA_FILE], str(path))
    if meta["artefact"] != kind:
        raise ArtefactError(f"{path}: metadata says a {meta['artefact']} artefact, the file loaded as {kind}")
    return program, meta, kind


class PolicyRunner:
    """Steps an exported policy; see the module docstring. Construct with ``load_policy``."""

    def __init__(self, program: Any, metadata: dict[str, Any], source: str = "<policy>") -> None:
        self.program = program
        self.metadata = metadata
        self.source = source
        self.obs_layout = metadata["observation"]
        self.cmd_layout = metadata["command"]
        self.obs_size = layout_size(self.obs_layout)
        self.cmd_size = layout_size(self.cmd_layout)
        self.state_shape = tuple(int(v) for v in metadata["cpg_state_shape"])
        self.joint_names: tuple[str, ...] = tuple(metadata["joint_names"])
        self.joint_ranges = np.asarray(metadata["joint_ranges"], dtype=np.float64)
        self.control_period_s = float(metadata["control_period_s"])
        self._initial = torch.tensor(metadata["initial_cpg_state"], dtype=torch.float32)
        if tuple(self._initial.shape) != self.state_shape:
            raise ArtefactError(
                f"{source}: initial_cpg_state has shape {tuple(self._initial.shape)}, "
                f"cpg_state_shape says {self.state_shape}"
            )
        self.state = self.initial_state(1)

    def initial_state(self, batch: int = 1) -> torch.Tensor:
        """The CPG state to start from, ``[batch, n, 2]``."""
        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        return self._initial.expand(batch, *self.state_shape).clone()

    def reset(self, batch: int = 1) -> None:
        """Restart the oscillators (a new episode)."""
        self.state = self.initial_state(batch)

    def _check(self, x: ArrayLike, layout: list[dict[str, Any]], size: int, what: str) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x, dtype=torch.float32)
        if t.dim() == 1:
            t = t.unsqueeze(0)
        if t.dim() != 2 or t.shape[-1] != size:
            raise ValueError(
                f"{what} has shape {tuple(np.shape(x))}; expected ({size},) or (B, {size}) laid out as "
                f"{describe_layout(layout)}"
            )
        bad = ~torch.isfinite(t)
        if bool(bad.any()):
            idx = sorted({int(i) for i in torch.nonzero(bad)[:, 1]})
            raise ValueError(f"{what} has non-finite entries: {', '.join(field_of_index(layout, i) for i in idx)}")
        return t

    def __call__(
        self, observation: ArrayLike, command: ArrayLike, cpg_state: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Pure step: ``(observation [B, D], command [B, 4], cpg_state [B, n, 2]) -> (action, next_state)``."""
        obs = self._check(observation, self.obs_layout, self.obs_size, "observation")
        cmd = self._check(command, self.cmd_layout, self.cmd_size, "command")
        state = torch.as_tensor(cpg_state, dtype=torch.float32)
        if state.shape != (obs.shape[0], *self.state_shape) or cmd.shape[0] != obs.shape[0]:
            raise ValueError(
                f"batch mismatch: observation {tuple(obs.shape)}, command {tuple(cmd.shape)}, cpg_state "
                f"{tuple(state.shape)}; expected (B, {self.obs_size}), (B, {self.cmd_size}), (B, {self.state_shape})"
            )
        with torch.no_grad():
            action, next_state = self.program(obs, cmd, state)
        return action, next_state

    def step(self, observation: ArrayLike, command: ArrayLike) -> np.ndarray:
        """One control step from the held CPG state; returns the joint targets (rad), ``[8]`` for a
        single observation or ``[B, 8]`` for a batch (then ``reset(B)`` first)."""
        single = np.ndim(observation) == 1
        if single and self.state.shape[0] != 1:
            raise ValueError(f"runner holds a batch of {self.state.shape[0]} states; pass (B, {self.obs_size})")
        action, self.state = self(observation, command, self.state)
        out = action.numpy()
        return out[0] if single else out


def load_policy(path: str | Path) -> PolicyRunner:
    """Load a TorchScript (``.pt``) or ``torch.export`` (``.pt2``) policy with its metadata.

    Raises ``FileNotFoundError`` for a missing file and ``ArtefactError`` for one that is truncated,
    corrupt, or lacks the meped_rl metadata.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"policy artefact {p} does not exist")
    program, meta, _ = _load_program(p)
    return PolicyRunner(program, meta, source=str(p))
