"""TorchScript calls with torch >= 2.11's deprecation warning handled on purpose.

``torch.jit.script`` / ``save`` / ``load`` still work (torch 2.13) but each call emits
``DeprecationWarning: `torch.jit.<name>` is deprecated. Please switch to ...``. The users asked for
TorchScript files, and we also write a ``torch.export`` program, so that warning is known and not
actionable here: we silence exactly it (category and message) around exactly these calls, and let
every other warning through.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator


@contextlib.contextmanager
def jit_deprecation_acknowledged(name: str) -> Iterator[None]:
    """Suppress only torch's ``DeprecationWarning`` for ``torch.jit.<name>`` inside the block."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=rf"`torch\.jit\.{name}` is deprecated", category=DeprecationWarning)
        yield
