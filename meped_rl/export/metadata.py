"""Metadata carried inside every exported policy artefact (and written beside it as JSON).

Standard library only: the runner reads it on the robot. The artefact stores it as the extra file
``METADATA_FILE`` (``torch.jit.save(_extra_files=...)`` / ``torch.export.save(extra_files=...)``).

Keys (``REQUIRED_KEYS``), all checked by ``loads`` (``validate``) when an artefact is loaded:

- ``format`` (``"meped_rl.policy"``), ``format_version`` (``FORMAT_VERSION``; files of another
  version are refused, naming it), ``artefact`` (``"torchscript"`` | ``"torch.export"``),
  ``project_version``, ``torch_version``;
- ``weights_sha256``: SHA-256 of the exported tensors (``pipeline.weights_hash``), compared with
  the loaded program's own tensors by the runner;
- ``control_period_s``: the policy must be stepped at this period (0.02 s); finite, in
  ``(0, MAX_CONTROL_PERIOD_S]``;
- ``observation``, ``command``: layouts, lists of ``{"name", "size", "unit"}`` in vector order
  (names unique, sizes positive integers; the command is ``v_forward[1], yaw_rate[1]``,
  ``meped_rl.envs.command``);
- ``command_limits``: what the env accepts (``meped_rl.envs.command.CommandConfig``):
  ``forward_range`` (m/s, >= 0) and ``yaw_rate_range`` (rad/s), each ``[low, high]`` with low <= high;
  inside the env's hard bounds ``FORWARD_LIMITS`` x ``YAW_RATE_LIMITS`` (``meped_rl.command_limits``); the
  runner refuses a command outside them;
- ``command_envelope``: the fastest forward speed the gaits serve at each |yaw rate|
  (``meped_rl.envs.command.SUPPORTED_ENVELOPE``), knots ``[[|yaw_rate| rad/s, v_max m/s], ...]`` with
  |yaw rate| rising from 0 to at least the yaw-rate range's largest magnitude and ``v_max`` non-increasing,
  inside ``FORWARD_LIMITS``; the runner refuses a command faster than the envelope at its yaw rate;
- ``cpg_state_shape`` ``[n, 2]`` and ``initial_cpg_state`` (nested list ``[n, 2]``, finite, each entry
  at most ``MAX_CPG_STATE`` in magnitude);
- ``joint_names`` (``ACTUATOR_NAMES`` order of the action) and ``joint_ranges`` ``[8, 2]`` rad,
  finite with ``-pi <= low < high <= pi``, one per joint name; the runner clamps every joint target to them;
- ``model``: architecture name and config of the exported core; ``validation``: the export-time
  closed-loop check (steps, max |exported - eager|, tolerance).

Bounds that no MePed artefact comes near (**[choose]**): ``MAX_CONTROL_PERIOD_S`` 0.1 s (the servos are
commanded at 50 Hz; a policy stepped ten times slower is not this controller), ``MAX_CPG_STATE`` 10 (the Hopf
oscillators' limit cycle has radius ``sqrt(mu)``, about 1). The metadata itself is covered by the archive's
seal (``meped_rl.export.archive``): these checks catch a consistent export of nonsense, the seal an edit.

Version history: 1 had no ``command_limits`` and hashed only the state dict (not the non-persistent
buffers); 2 had no ``command_envelope`` and no seal; 3 is the current one.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from meped_rl.command_limits import FORWARD_LIMITS, YAW_RATE_LIMITS

METADATA_FILE = "meped_rl_metadata.json"
FORMAT = "meped_rl.policy"
FORMAT_VERSION = 3
MAX_CONTROL_PERIOD_S = 0.1
MAX_CPG_STATE = 10.0
#: The largest batch an artefact runs: the ``torch.export`` programs' dynamic batch dimension goes up to it.
MAX_BATCH = 4096
ARTEFACT_KINDS: tuple[str, ...] = ("torchscript", "torch.export", "aotinductor")
COMMAND_FIELDS: tuple[tuple[str, int], ...] = (("v_forward", 1), ("yaw_rate", 1))
REQUIRED_KEYS: tuple[str, ...] = (
    "format", "format_version", "artefact", "project_version", "torch_version", "weights_sha256",
    "control_period_s", "observation", "command", "command_limits", "command_envelope", "cpg_state_shape",
    "initial_cpg_state",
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


def _check_envelope(knots: Any, max_yaw_rate: float) -> list[str]:
    """Problems of ``command_envelope`` for a yaw-rate range reaching ``max_yaw_rate`` (module docstring)."""
    ok = (isinstance(knots, list) and len(knots) >= 1 and all(_finite_pair(k) for k in knots)
          and knots[0][0] == 0 and knots[-1][0] >= max_yaw_rate
          and all(a[0] < b[0] and a[1] >= b[1] for a, b in zip(knots, knots[1:], strict=False))
          and all(FORWARD_LIMITS[0] <= k[1] <= FORWARD_LIMITS[1] for k in knots))  # fmt: skip
    if ok:
        return []
    return [f"command_envelope must be [|yaw_rate|, v_max] knots from |yaw_rate| 0 rising to >= {max_yaw_rate!r} "
            f"rad/s with v_max non-increasing in {list(FORWARD_LIMITS)} m/s, got {knots!r}"]


def envelope_speed(knots: list[list[float]], yaw_rate: float) -> float:
    """The envelope's fastest forward speed (m/s) at ``yaw_rate`` (rad/s): linear in ``|yaw_rate|`` between
    the knots (``meped_rl.envs.command.envelope_speed``), the last knot's beyond it."""
    w = abs(yaw_rate)
    for (w0, v0), (w1, v1) in zip(knots, knots[1:], strict=False):
        if w <= w1:
            return v0 + (v1 - v0) * (w - w0) / (w1 - w0)
    return knots[-1][1]


def validate(meta: dict[str, Any]) -> list[str]:
    """The problems of a metadata dict of the current ``FORMAT_VERSION`` (empty when it is usable)."""
    problems = []
    if meta["artefact"] not in ARTEFACT_KINDS:
        problems.append(f"unknown artefact kind {meta['artefact']!r}; expected {ARTEFACT_KINDS}")
    if not (isinstance(meta["weights_sha256"], str) and re.fullmatch(r"[0-9a-f]{64}", meta["weights_sha256"])):
        problems.append(f"weights_sha256 must be 64 lowercase hex digits, got {meta['weights_sha256']!r}")
    period = meta["control_period_s"]
    if not (_is_number(period) and math.isfinite(period) and 0 < period <= MAX_CONTROL_PERIOD_S):
        problems.append(f"control_period_s must be a number in (0, {MAX_CONTROL_PERIOD_S!r}] s, got {period!r}")
    problems += _check_layout(meta["observation"], "observation")
    problems += _check_layout(meta["command"], "command")
    if not problems and [(f["name"], f["size"]) for f in meta["command"]] != list(COMMAND_FIELDS):
        problems.append(f"command layout must be {list(COMMAND_FIELDS)}, got {meta['command']!r}")
    limits = meta["command_limits"]
    if not (isinstance(limits, dict) and set(limits) == {"forward_range", "yaw_rate_range"}):
        problems.append(f"command_limits must have exactly forward_range and yaw_rate_range, got {limits!r}")
    else:
        f, w = limits["forward_range"], limits["yaw_rate_range"]
        (f_lo, f_hi), (w_lo, w_hi) = FORWARD_LIMITS, YAW_RATE_LIMITS
        if not (_finite_pair(f) and f_lo <= f[0] <= f[1] <= f_hi):
            problems.append(f"command_limits.forward_range must be finite with {f_lo!r} <= low <= high <= {f_hi!r} "
                            f"m/s, got {f!r}")
        if not (_finite_pair(w) and w_lo <= w[0] <= w[1] <= w_hi):
            problems.append(f"command_limits.yaw_rate_range must be finite with {w_lo!r} <= low <= high <= {w_hi!r} "
                            f"rad/s, got {w!r}")
        else:
            problems += _check_envelope(meta["command_envelope"], max(abs(w[0]), abs(w[1])))
    shape = meta["cpg_state_shape"]
    if not (isinstance(shape, list) and len(shape) == 2 and all(isinstance(v, int) for v in shape)
            and shape[0] >= 1 and shape[1] == 2):  # fmt: skip
        problems.append(f"cpg_state_shape must be [n >= 1, 2], got {shape!r}")
    else:
        init = meta["initial_cpg_state"]
        if not (isinstance(init, list) and len(init) == shape[0]
                and all(_finite_pair(row) and max(abs(row[0]), abs(row[1])) <= MAX_CPG_STATE for row in init)):
            problems.append(f"initial_cpg_state must be {shape[0]} finite [x, y] pairs of magnitude <= "
                            f"{MAX_CPG_STATE!r}, got {init!r}")
    names, ranges = meta["joint_names"], meta["joint_ranges"]
    if not (isinstance(names, list) and names and all(isinstance(n, str) for n in names)):
        problems.append(f"joint_names must be a non-empty list of names, got {names!r}")
    elif not isinstance(ranges, list) or len(ranges) != len(names):
        n = len(ranges) if isinstance(ranges, list) else ranges
        problems.append(f"{len(names)} joint names but joint_ranges {n!r}")
    else:
        bad = [f"{names[j]} {r!r}" for j, r in enumerate(ranges)
               if not (_finite_pair(r) and -math.pi <= r[0] < r[1] <= math.pi)]
        if bad:
            problems.append(f"joint_ranges must be finite [low, high] with -pi <= low < high <= pi rad: "
                            f"{', '.join(bad)}")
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
