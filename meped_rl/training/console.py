"""What a recipe prints: its progress bar, its stage lines and its result, not the libraries' chatter.

TorchRL logs at INFO by default (``RL_LOGGING_LEVEL``): a line each time a transform outlives its container
("transform container out of scope", every collected rollout), collector and env descriptions when workers
start. :func:`quiet_libraries` raises that to WARNING for the process and for the worker processes it starts
(Ray's local workers and multiprocessing collectors inherit the environment), unless the user chose a level
by setting ``RL_LOGGING_LEVEL``: warnings and errors are still printed.
"""

from __future__ import annotations

import logging
import os

QUIET_LEVEL = "WARNING"


def quiet_libraries() -> None:
    """Set TorchRL's logger (and its console handler) to :data:`QUIET_LEVEL` unless ``RL_LOGGING_LEVEL`` is set
    in the environment; export that level to the worker processes started after this call."""
    if "RL_LOGGING_LEVEL" in os.environ:
        return
    os.environ["RL_LOGGING_LEVEL"] = QUIET_LEVEL
    logger = logging.getLogger("torchrl")
    logger.setLevel(QUIET_LEVEL)
    for handler in logger.handlers:
        handler.setLevel(QUIET_LEVEL)
