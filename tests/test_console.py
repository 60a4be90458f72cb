"""Recipes' output: TorchRL's INFO chatter is silenced, its warnings are not, and a user's level is kept."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import gc, os
from meped_rl.training.console import quiet_libraries
{setup}
from torchrl.envs import Compose, StepCounter
from torchrl._utils import logger
logger.info("transform container out of scope. Returning None for parent.")
logger.warning("a real warning")
print("level", os.environ["RL_LOGGING_LEVEL"])
"""


def _run(setup: str, env: dict[str, str] | None = None) -> str:
    import os

    environ = {k: v for k, v in os.environ.items() if k != "RL_LOGGING_LEVEL"}
    environ.update(env or {})
    out = subprocess.run([sys.executable, "-c", SCRIPT.format(setup=setup)], capture_output=True, text=True,
                         env=environ, check=True)
    return out.stdout + out.stderr


def test_torchrl_info_lines_are_silenced_and_warnings_kept():
    loud = _run("os.environ['RL_LOGGING_LEVEL'] = 'INFO'")  # torchrl's own default
    assert "container out of scope" in loud and "a real warning" in loud
    quiet = _run("quiet_libraries()")
    assert "container out of scope" not in quiet and "a real warning" in quiet and "level WARNING" in quiet


def test_quiet_after_torchrl_was_imported():
    quiet = _run("import torchrl\nquiet_libraries()")
    assert "container out of scope" not in quiet and "a real warning" in quiet


def test_a_users_level_is_kept():
    out = _run("quiet_libraries()", {"RL_LOGGING_LEVEL": "INFO"})
    assert "container out of scope" in out and "level INFO" in out
