"""Metadata carried inside every exported policy artefact (and written beside it as JSON).

Standard library only: the runner reads it on the robot. The artefact stores it as the extra file
``METADATA_FILE`` (``torch.jit.save(_extra_files=...)`` / ``torch.export.save(extra_files=...)``).

Keys (``REQUIRED_KEYS``), all checked by ``loads`` (``validate``) when an artefact is loaded:

- ``format`` (``"meped_rl.policy"``), ``format_version`` (``FORMAT_VERSION``; files of another
  version are refused, naming it), ``artefact`` (``"torchscript"`` | ``"torch.export"``),
  ``project_version``, ``torch_version``;
- ``weights_sha256``: SHA-256 of the exported tensors (``pipeline.weights_hash``), compared with
  the loaded program's own tensors by the runner;
- ``control_period_s``: the policy must be stepped at this period (0.02 s); finite, > 0;
- ``observation``, ``command``: layouts, lists of ``{"name", "size", "unit"}`` in vector order
  (names unique, sizes positive integers; the command is ``v_forward[1], yaw_rate[1]``,
  ``meped_rl.envs.command``);
- ``command_limits``: what the env accepts (``meped_rl.envs.command.CommandConfig``):
  ``forward_range`` (m/s, >= 0) and ``yaw_rate_range`` (rad/s), each ``[low, high]`` with low <= high;
  the runner refuses a command outside them;
- ``cpg_state_shape`` ``[n, 2]`` and ``initial_cpg_state`` (nested list ``[n, 2]``, finite);
- ``joint_names`` (``ACTUATOR_NAMES`` order of the action) and ``joint_ranges`` ``[8, 2]`` rad,
  finite with low < high, one per joint name;
- ``model``: architecture name and config of the exported core; ``validation``: the export-time
  closed-loop check (steps, max |exported - eager|, tolerance).

Version history: 1 had no ``command_limits`` and hashed only the state dict (not the
non-persistent buffers); 2 is the current one.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

METADATA_FILE = "meped_rl_metadata.json"
FORMAT = "meped_rl.policy"
FORMAT_VERSION = 2
ARTEFACT_KINDS: tuple[str, ...] = ("torchscript", "torch.export", "aotinductor")
COMMAND_FIELDS: tuple[tuple[str, int], ...] = (("v_forward", 1), ("yaw_rate", 1))
REQUIRED_KEYS: tuple[str, ...] = (
    "format", "format_version", "artefact", "project_version", "torch_version", "weights_sha256",
    "control_period_s", "observation", "command", "command_limits", "cpg_state_shape", "initial_cpg_state",
    "joint_names", "joint_ranges", "model",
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


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _finite_pair(x: Any) -> bool:
    return isinstance(x, list) and len(x) == 2 and all(_is_number(v) and math.isfinite(v) for v in x)


def _check_layout(layout: Any, what: str) -> list[str]:
    if not isinstance(layout, list) or not layout:
        return [f"{what} layout must be a non-empty list of {{name, size, unit}}, got {layout!r}"]
    problems = []
    for i, field in enumerate(layout):
        ok = (isinstance(field, dict) and isinstance(field.get("name"), str) and isinstance(field.get("unit"), str)
              and isinstance(field.get("size"), int) and not isinstance(field.get("size"), bool)
              and field["size"] >= 1)  # fmt: skip
        if not ok:
            problems.append(f"{what}[{i}] must be {{name: str, size: int >= 1, unit: str}}, got {field!r}")
    names = [f.get("name") for f in layout if isinstance(f, dict)]
    if len(set(names)) != len(names):
        problems.append(f"{what} layout repeats field names: {names}")
    return problems


def validate(meta: dict[str, Any]) -> list[str]:
    """The problems of a metadata dict of the current ``FORMAT_VERSION`` (empty when it is usable)."""
    problems = []
    if meta["artefact"] not in ARTEFACT_KINDS:
        problems.append(f"unknown artefact kind {meta['artefact']!r}; expected {ARTEFACT_KINDS}")
    if not (isinstance(meta["weights_sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", meta["weights_sha256"])):
        problems.append(f"weights_sha256 must be 64 lowercase hex digits, got {meta['weights_sha256']!r}")
    period = meta["control_period_s"]
    if not (_is_number(period) and math.isfinite(period) and period > 0):
        problems.append(f"control_period_s must be a finite number > 0, got {period!r}")
    problems += _check_layout(meta["observation"], "observation")
    problems += _check_layout(meta["command"], "command")
    if not problems and [(f["name"], f["size"]) for f in meta["command"]] != list(COMMAND_FIELDS):
        problems.append(f"command layout must be {list(COMMAND_FIELDS)}, got {meta['command']!r}")
    limits = meta["command_limits"]
    if not (isinstance(limits, dict) and set(limits) == {"forward_range", "yaw_rate_range"}):
        problems.append(f"command_limits must have exactly forward_range and yaw_rate_range, got {limits!r}")
    else:
        f, w = limits["forward_range"], limits["yaw_rate_range"]
        if not (_finite_pair(f) and 0 <= f[0] <= f[1]):
            problems.append(f"command_limits.forward_range must be finite with 0 <= low <= high, got {f!r}")
        if not (_finite_pair(w) and w[0] <= w[1]):
            problems.append(f"command_limits.yaw_rate_range must be finite with low <= high, got {w!r}")
    shape = meta["cpg_state_shape"]
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(v, int) for v in shape)
            and shape[0] >= 1 and shape[1] == 2):  # fmt: skip
        problems.append(f"cpg_state_shape must be [n >= 1, 2], got {shape!r}")
    else:
        init = meta["initial_cpg_state"]
        if not (isinstance(init, list) and len(init) == shape[0] and all(_finite_pair(row) for row in init)):
            problems.append(f"initial_cpg_state must be {shape[0]} finite [x, y] pairs, got {init!r}")
    names, ranges = meta["joint_names"], meta["joint_ranges"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        problems.append(f"joint_names must be a non-empty list of names, got {names!r}")
    elif not isinstance(ranges, list) or len(ranges) != len(names):
        n = len(ranges) if isinstance(ranges, list) else ranges
        problems.append(f"{len(names)} joint names but joint_ranges {n!r}")
    else:
        bad = [f"{names[j]} {r!r}" for j, r in enumerate(ranges) if not (_finite_pair(r) and r[0] < r[1])]
        if bad:
            problems.append(f"joint_ranges must be finite [low, high] with low < high: {', '.join(bad)}")
    return problems


def check(meta: Any, source: str) -> dict[str, Any]:
    """``meta`` if it is usable metadata of this ``FORMAT_VERSION``, else ``ArtefactError`` naming
    ``source`` and every problem found."""
    if not isinstance(meta, dict):
        raise ArtefactError(f"{source}: {METADATA_FILE} must hold a JSON object, got {type(meta).__name__}")
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise ArtefactError(
            f"{source}: metadata format {meta.get('format')!r} v{meta.get('format_version')}; this runner reads "
            f"{FORMAT!r} v{FORMAT_VERSION} only: re-export the checkpoint with recipes/export.py"
        )
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise ArtefactError(f"{source}: metadata lacks {', '.join(missing)}")
    problems = validate(meta)
    if problems:
        raise ArtefactError(f"{source}: inconsistent metadata: " + "; ".join(problems))
    return meta


def loads(text: str | bytes, source: str) -> dict[str, Any]:
    """Parse and ``check`` metadata; ``ArtefactError`` naming ``source`` and every problem found."""
    if not text:
        raise ArtefactError(
            f"{source}: no {METADATA_FILE} inside: not a meped_rl policy artefact (write one with recipes/export.py)"
        )
    try:
        meta = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ArtefactError(f"{source}: {METADATA_FILE} is not valid JSON: {e}") from e
    return check(meta, source)
