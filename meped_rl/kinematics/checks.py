"""Input checks shared by the kinematics and reward functions: clear errors naming what is wrong."""

from __future__ import annotations

import torch


def check_last_dim(name: str, x: object, *size: int) -> torch.Tensor:
    """Return ``x`` if it is a tensor of shape ``[..., *size]``, else raise ``ValueError`` naming it."""
    if not torch.is_tensor(x) or x.ndim < len(size) or tuple(x.shape[x.ndim - len(size):]) != size:
        got = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        want = ", ".join(["...", *map(str, size)])
        raise ValueError(f"{name} must have shape [{want}], got {got}")
    return x


def check_finite(name: str, x: torch.Tensor) -> torch.Tensor:
    """Return ``x`` if every entry is finite, else raise ``ValueError`` naming it.

    Skipped while ``torch.compile`` traces (a data-dependent branch would break the graph): callers of a
    compiled function check their inputs before the call.
    """
    if not torch.compiler.is_compiling() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or inf")
    return x
