"""Input checks shared by the package's tensor functions: clear errors naming what is wrong.

A leaf module (torch only), so that the kinematics, the rewards and the DNN-CPG modules, the torch-only
runner's import path included, take them from one place.

Checks that read tensor values (finite, positive) force a host sync and a data-dependent branch, which
neither ``torch.jit.script``, ``torch.export`` nor ``torch.compile`` can carry. Scripted and exported
code guards its calls with ``if not torch.jit.is_scripting(): if eager(): ...`` (so training and the
TorchRL actor always validate, while an exported graph relies on its runner to feed finite inputs);
:func:`check_finite` also skips itself while ``torch.compile`` traces, so the callers of a compiled
function check their inputs before the call. Every non-finite error says "NaN or inf": the DDPG recipe
recognises a divergence by that wording.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor


def eager() -> bool:
    """True when running plain Python (not tracing, compiling or exporting).

    TorchScript cannot compile this; call sites guard it with ``if not torch.jit.is_scripting():``,
    a branch the script compiler drops.
    """
    return not (torch.jit.is_tracing() or torch.compiler.is_compiling())


def is_finite_real(value: object) -> bool:
    """Whether ``value`` is a finite real number (a setting, not a tensor; bools excluded: ``True`` is no gain)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(float(value))


def check_last_dims(name: str, x: object, *size: int) -> Tensor:
    """Return ``x`` if it is a tensor of shape ``[..., *size]``, else raise ``ValueError`` naming it."""
    if not torch.is_tensor(x) or x.ndim < len(size) or tuple(x.shape[x.ndim - len(size):]) != size:
        got = tuple(x.shape) if torch.is_tensor(x) else type(x).__name__
        want = ", ".join(["...", *map(str, size)])
        raise ValueError(f"{name} must have shape [{want}], got {got}")
    return x


def check_finite(name: str, x: Tensor) -> Tensor:
    """Return ``x`` if every entry is finite, else raise ``ValueError`` naming it (skipped while compiling)."""
    if not torch.compiler.is_compiling() and not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    return x


def check_positive(name: str, x: Tensor) -> Tensor:
    """Return ``x`` if every entry is finite and > 0, else raise ``ValueError`` naming it."""
    check_finite(name, x)
    if not bool((x > 0).all()):
        raise ValueError(f"{name} must be > 0, got min {float(x.min())}")
    return x
