"""Input checks shared by the DNN-CPG modules.

Checks that read tensor values (finite, positive) force a host sync and a data-dependent branch, which
neither ``torch.jit.script`` nor ``torch.export`` can carry; they run in eager mode only
(:func:`eager`), so training and the TorchRL actor always validate, while an exported graph relies on
its runner to feed finite inputs (the encoders' bounded outputs keep omega and mu positive).
"""

from __future__ import annotations

import torch
from torch import Tensor


def eager() -> bool:
    """True when running plain Python (not tracing, compiling or exporting).

    TorchScript cannot compile this; call sites guard it with ``if not torch.jit.is_scripting():``,
    a branch the script compiler drops.
    """
    return not (torch.jit.is_tracing() or torch.compiler.is_compiling())


def check_last_dims(name: str, tensor: Tensor, shape: tuple[int, ...]) -> None:
    """``ValueError`` naming ``name`` unless ``tensor`` ends in ``shape``."""
    if tuple(tensor.shape[tensor.dim() - len(shape) :]) != shape or tensor.dim() < len(shape):
        expected = ", ".join(["..."] + [str(s) for s in shape])
        raise ValueError(f"{name} must have shape [{expected}], got {list(tensor.shape)}")


def check_finite(name: str, tensor: Tensor) -> None:
    """``ValueError`` naming ``name`` if ``tensor`` holds NaN or inf."""
    if not bool(torch.isfinite(tensor).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")


def check_positive(name: str, tensor: Tensor) -> None:
    """``ValueError`` naming ``name`` unless every element is finite and > 0."""
    check_finite(name, tensor)
    if not bool((tensor > 0).all()):
        raise ValueError(f"{name} must be > 0, got min {float(tensor.min())}")
