"""The config schema of the export job (``recipes/export.py``, :func:`meped_rl.export.pipeline.export_policy` and
the C export :mod:`meped_rl.export.c`): export time only, with the project installed (``runner``, ``archive`` and
``metadata`` do not import it)."""

from __future__ import annotations

from typing import Any

from meped_rl.assets import VARIANTS
from meped_rl.envs.command import CommandConfig
from meped_rl.envs.config import MAX_SEED
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.export.pipeline import SUFFIX
from meped_rl.training.config import Field, dataclass_section

#: The keys of the env's ``CommandConfig`` the ``command`` section sets.
COMMAND_KEYS = ("forward_range", "yaw_rate_range", "envelope")

SCHEMA: dict[str, Any] = {
    "checkpoint": Field(str, help="outputs/<run>/pretrain/checkpoint.pt of recipes/pretrain.py"),
    "out_dir": Field(str),
    "name": Field(str, help="file stem of the artefacts in out_dir (no directories)"),
    "formats": Field(list, item=str, choices=(*SUFFIX, "c"), min_length=1),
    "task": Field(str, choices=LOCOMOTION_TASKS),
    "variant": Field(str, choices=VARIANTS),
    "seed": Field(int, low=0, high=MAX_SEED),
    # the env's CommandConfig: the closed-loop check's commands, and the runner's limits
    "command": dataclass_section(CommandConfig, COMMAND_KEYS, forward_range="m/s, v_forward (meped_rl.envs.command)",
                                 yaw_rate_range="rad/s, counter-clockwise"),
    "steps": Field(int, low=1, help="closed-loop validation steps"),
    "tolerance": Field(float, gt=0.0, help="max |exported - eager| action difference (rad)"),
    "c": {  # the C export (meped_rl.export.c): fixed point, so its own tolerance
        "weight_bits": Field(int, choices=(8, 16), help="weights of the hidden layers (the last is int16)"),
        "tolerance": Field(float, gt=0.0, help="max |C - eager| joint-target difference (rad)"),
        "calibration_steps": Field(int, low=1, help="closed-loop steps the fixed-point formats are sized on"),
    },
}
