"""Metadata carried inside every exported policy artefact (and written beside it as JSON).

Standard library only: the runner reads it on the robot. The artefact stores it as the extra file
``METADATA_FILE`` (``torch.jit.save(_extra_files=...)`` / ``torch.export.save(extra_files=...)``).

Keys (``REQUIRED_KEYS``):

- ``format`` (``"meped_rl.policy"``), ``format_version`` (int), ``artefact``
  (``"torchscript"`` | ``"torch.export"``), ``project_version``, ``torch_version``;
- ``weights_sha256``: hash of the exported weights (``pipeline.weights_hash``);
- ``control_period_s``: the policy must be stepped at this period (0.02 s);
- ``observation``, ``command``: layouts, lists of ``{"name", "size", "unit"}`` in vector order;
- ``cpg_state_shape`` ``[n, 2]`` and ``initial_cpg_state`` (nested list ``[n, 2]``);
- ``joint_names`` (``ACTUATOR_NAMES`` order of the action) and ``joint_ranges`` ``[8, 2]`` rad;
- ``model``: architecture name and config of the exported core; ``validation``: the export-time
  closed-loop check (steps, max |exported - eager|, tolerance).
"""

from __future__ import annotations

import json
from typing import Any

METADATA_FILE = "meped_rl_metadata.json"
FORMAT = "meped_rl.policy"
FORMAT_VERSION = 1
ARTEFACT_KINDS: tuple[str, ...] = ("torchscript", "torch.export")
REQUIRED_KEYS: tuple[str, ...] = (
    "format", "format_version", "artefact", "project_version", "torch_version", "weights_sha256",
    "control_period_s", "observation", "command", "cpg_state_shape", "initial_cpg_state", "joint_names",
    "joint_ranges", "model",
)  # fmt: skip


class ArtefactError(RuntimeError):
    """A policy artefact cannot be used: missing, truncated, of another format, or inconsistent."""


def layout_size(layout: list[dict[str, Any]]) -> int:
    return sum(int(field["size"]) for field in layout)


def describe_layout(layout: list[dict[str, Any]]) -> str:
    """``"joint_pos[0:8] (rad), joint_pos_delta[8:16] (rad), ..."``"""
    parts, i = [], 0
    for field in layout:
        n = int(field["size"])
        parts.append(f"{field['name']}[{i}:{i + n}] ({field['unit']})")
        i += n
    return ", ".join(parts)


def field_of_index(layout: list[dict[str, Any]], index: int) -> str:
    """Name of the layout field holding vector entry ``index`` (``"orientation[1]"``)."""
    i = 0
    for field in layout:
        n = int(field["size"])
        if index < i + n:
            return f"{field['name']}[{index - i}]"
        i += n
    raise IndexError(index)


def dumps(meta: dict[str, Any]) -> str:
    return json.dumps(meta, indent=1, sort_keys=True)


def loads(text: str | bytes, source: str) -> dict[str, Any]:
    """Parse and check metadata; ``ArtefactError`` naming ``source`` and the problem."""
    if not text:
        raise ArtefactError(
            f"{source}: no {METADATA_FILE} inside: not a meped_rl policy artefact (write one with recipes/export.py)"
        )
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as e:
        raise ArtefactError(f"{source}: {METADATA_FILE} is not valid JSON: {e}") from e
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ArtefactError(f"{source}: metadata lacks {', '.join(missing)}")
    if meta["format"] != FORMAT or int(meta["format_version"]) > FORMAT_VERSION:
        raise ArtefactError(
            f"{source}: metadata format {meta['format']!r} v{meta['format_version']}; "
            f"this runner reads {FORMAT!r} up to v{FORMAT_VERSION}"
        )
    if meta["artefact"] not in ARTEFACT_KINDS:
        raise ArtefactError(f"{source}: unknown artefact kind {meta['artefact']!r}; expected {ARTEFACT_KINDS}")
    if len(meta["joint_names"]) != len(meta["joint_ranges"]):
        raise ArtefactError(f"{source}: {len(meta['joint_names'])} joint names but {len(meta['joint_ranges'])} ranges")
    return meta
