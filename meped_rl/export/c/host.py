"""The C export compiled for the host and stepped through ctypes (the equivalence tests' build).

Only what the export wrote is compiled: :func:`verify_sources` checks every C source of the folder against
the export's SHA-256 manifest (``render.SOURCES_MANIFEST``, and the published metadata's ``c.sources_sha256``
when ``<folder>.json`` lies beside it) before the compiler runs, and the build compiles the verified bytes
from a private copy. An edited, added or missing ``.c`` / ``.h`` is a ``ValueError`` naming the file, and
nothing is compiled.

A step's inputs are checked before they reach the compiled code (:meth:`HostPolicy.check_inputs`): real
numbers of the layout's widths, finite, within ``meped_rl.bridge.protocol.MOTION_VALUE_MAX`` (what the motion
firmware accepts from a frame), and every command value within the export's command ranges
(``DNN_CPG_CMD_LOW_INIT`` / ``DNN_CPG_CMD_HIGH_INIT`` of ``dnn_cpg_model.h``, compared as float32).
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from meped_rl.bridge.firmware_model import StanceGateSpec
from meped_rl.bridge.protocol import MOTION_VALUE_MAX, check_command_limits, real_values
from meped_rl.export.c.quantize import ANGLE_SCALE
from meped_rl.export.c.render import MODEL_HEADER, SOURCES_MANIFEST, parse_manifest, render_manifest
from meped_rl.export.c.table import MotionTable, parse_table

_LAYOUT_MACRO = re.compile(r"#define DNN_CPG_(OBS|CMD)_\w+_AT (\d+) /\* (\S+?)\[(\d+)\]: ")


def _entry_names(fields: Sequence[tuple[str, int]]) -> list[str]:
    """One name per value of a layout: the field's name, with ``[i]`` for a field of several values."""
    return [name if size == 1 else f"{name}[{i}]" for name, size in fields for i in range(size)]


class HostPolicy:
    """The generated C compiled for the host, through ctypes: ``reset()``, ``step(obs, cmd) -> rad``.

    A step runs as the firmware's loop does: ``dnn_cpg_set_command`` (the command encoded from the motion table
    when it differs from the one in effect), then ``dnn_cpg_step`` on it: a new command changes the joint
    targets at that step.

    Args:
        library: the shared library of :func:`build_host`.
        obs_dim, cmd_dim, action_dim: the export's widths.
        command_limits: ``[cmd_dim, 2]`` low and high of each command value (the export's command ranges);
            None: each value within +-``MOTION_VALUE_MAX``.
        obs_names, cmd_names: one name per value, for the messages (default ``observation[k]``, ``command[j]``).
        motion_table: the export's motion table (``meped_rl.export.c.table.MotionTable``), for :meth:`motion`.
        stance: the stance gate the motion firmware built with this export applies after the policy (its header's
            ``DNN_CPG_STANCE_*``; None: none). The policy's :meth:`step_q` does not apply it: the firmware's
            ``motion_apply`` does, as ``meped_rl.bridge.firmware_model.MotionFirmwareModel(stance=...)`` specifies.
    """

    def __init__(self, library: Path, obs_dim: int, cmd_dim: int, action_dim: int,
                 command_limits: np.ndarray | None = None, obs_names: Sequence[str] | None = None,
                 cmd_names: Sequence[str] | None = None, motion_table: MotionTable | None = None,
                 stance: StanceGateSpec | None = None) -> None:  # fmt: skip
        import ctypes

        self.obs_dim, self.cmd_dim, self.action_dim = obs_dim, cmd_dim, action_dim
        self.command_limits = None if command_limits is None else check_command_limits(command_limits, cmd_dim)
        self.obs_names = list(obs_names) if obs_names is not None else [f"observation[{k}]" for k in range(obs_dim)]
        self.cmd_names = list(cmd_names) if cmd_names is not None else [f"command[{j}]" for j in range(cmd_dim)]
        if len(self.obs_names) != obs_dim or len(self.cmd_names) != cmd_dim:
            raise ValueError(f"need {obs_dim} observation and {cmd_dim} command names, got {len(self.obs_names)} "
                             f"and {len(self.cmd_names)}")  # fmt: skip
        self._ct = ctypes
        self.lib = ctypes.CDLL(str(library))
        self.lib.dnn_cpg_sizeof.restype = ctypes.c_uint16
        self.lib.dnn_cpg_set_command.restype = ctypes.c_uint8
        self.motion_table = motion_table
        self.stance = stance
        self._state = ctypes.create_string_buffer(int(self.lib.dnn_cpg_sizeof()))
        self._obs = (ctypes.c_float * obs_dim)()
        self._cmd = (ctypes.c_float * cmd_dim)()
        self._out = (ctypes.c_int16 * action_dim)()
        self._effect = (ctypes.c_float * cmd_dim)()
        self.encoded = False  # whether the last step's command was encoded (it differed from the one before)
        self.reset()

    def reset(self) -> None:
        self._ct.memset(self._state, 0, len(self._state))
        self.lib.dnn_cpg_reset(self._state)

    def check_inputs(self, obs: object, cmd: object) -> tuple[np.ndarray, np.ndarray]:
        """``(obs, cmd)`` as float32 vectors, or ``ValueError`` naming the first bad input: not real numbers
        (bool, complex, strings refused), another width, a value not finite or beyond ``MOTION_VALUE_MAX`` in
        magnitude, a command value outside its range (``command_limits``, compared as float32: a limit is
        met exactly). Values printed with ``repr``."""
        o, c = real_values(obs, "C policy observation"), real_values(cmd, "C policy command")
        if o.shape != (self.obs_dim,) or c.shape != (self.cmd_dim,):
            raise ValueError(f"C policy: expected observation ({self.obs_dim},) and command ({self.cmd_dim},), "
                             f"got {np.shape(obs)}, {np.shape(cmd)}")  # fmt: skip
        for kind, values, names in (("command", c, self.cmd_names), ("observation", o, self.obs_names)):
            bad = np.flatnonzero(~(np.abs(values) <= MOTION_VALUE_MAX))  # NaN fails the comparison too
            if bad.size:
                k = int(bad[0])
                why = "is not finite" if not np.isfinite(values[k]) else f"is beyond +-{MOTION_VALUE_MAX!r}"
                raise ValueError(f"C policy {kind} {names[k]} = {float(values[k])!r} {why}: refused before the "
                                 "compiled policy sees it")  # fmt: skip
        c32 = c.astype(np.float32)
        if self.command_limits is not None:
            lo, hi = self.command_limits[:, 0].astype(np.float32), self.command_limits[:, 1].astype(np.float32)
            bad = np.flatnonzero((c32 < lo) | (c32 > hi))
            if bad.size:
                j = int(bad[0])
                raise ValueError(f"C policy command {self.cmd_names[j]} = {float(c[j])!r} is outside its range "
                                 f"[{float(self.command_limits[j, 0])!r}, {float(self.command_limits[j, 1])!r}] "
                                 "(the export's command limits): refused before the compiled policy sees it")
        return o.astype(np.float32), c32

    def step_q(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets in 1e-4 rad counts (int16), as the firmware produces them; the inputs are checked
        first (:meth:`check_inputs`)."""
        obs, cmd = self.check_inputs(obs, cmd)
        self._obs[:] = obs.tolist()
        self._cmd[:] = cmd.tolist()
        self.encoded = bool(self.lib.dnn_cpg_set_command(self._state, self._cmd))
        self.lib.dnn_cpg_step(self._state, self._obs, self._out)
        return np.frombuffer(self._out, dtype=np.int16).copy()

    def prepare(self, obs: np.ndarray) -> None:
        """What the firmware does between steps (``dnn_cpg_prepare``): the next step's terms of the observation's
        leading joint fields (``DNN_CPG_OWN_DIM`` values: the robot's own, known before the host's frame). The next
        :meth:`step_q` uses them when its observation begins with the same values and computes them itself
        otherwise: its targets are the same either way. ``obs`` is checked as :meth:`step_q`'s is."""
        obs, _ = self.check_inputs(obs, np.zeros(self.cmd_dim) if self.command_limits is None
                                   else self.command_limits[:, 0])  # fmt: skip
        self._obs[:] = obs.tolist()
        self.lib.dnn_cpg_prepare(self._state, self._obs)

    def command_in_effect(self) -> np.ndarray:
        """The command the last step ran on (float32)."""
        self.lib.dnn_cpg_command_in_effect(self._state, self._effect)
        return np.frombuffer(self._effect, dtype=np.float32).copy()

    def motion(self) -> tuple[float, float, np.ndarray]:
        """``(omega0, mu, embedding)`` the motion table gave for the command in effect (the embedding in its
        units: the runtime's counts over ``2^memb_frac``); needs ``motion_table``."""
        if self.motion_table is None:
            raise ValueError("this host policy was built without its motion table")
        out = (self._ct.c_float * (2 + self.motion_table.memb_q.shape[1]))()
        self.lib.dnn_cpg_motion(self._state, out)
        v = np.frombuffer(out, dtype=np.float32)
        return float(v[0]), float(v[1]), v[2:].astype(np.float64) / 2.0**self.motion_table.memb_frac

    def step(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets (rad, float64)."""
        return self.step_q(obs, cmd).astype(np.float64) / ANGLE_SCALE


def published_metadata(export_dir: str | Path) -> dict | None:
    """The published metadata ``<export_dir>.json`` beside the folder (``meped_rl.export.c.publish``), or None
    where there is none."""
    path = Path(f"{Path(export_dir)}.json")
    if not path.is_file():
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: the C export's published metadata is not readable JSON ({err})") from None


def export_manifest(export_dir: str | Path) -> dict[str, str]:
    """``{name: SHA-256 hex}`` the export wrote for the C sources of ``export_dir``: the published metadata's
    ``c.sources_sha256`` where ``<export_dir>.json`` lies beside the folder (and then the folder's own
    ``SHA256SUMS``, if any, must say the same), else the folder's ``SHA256SUMS``. ``ValueError`` when there is
    none, or they disagree."""
    src = Path(export_dir)
    folder = None
    if (src / SOURCES_MANIFEST).is_file():
        folder = parse_manifest((src / SOURCES_MANIFEST).read_text(errors="replace"), str(src / SOURCES_MANIFEST))
    meta = published_metadata(src)
    if meta is None:
        if folder is None:
            raise ValueError(f"{src}: no {SOURCES_MANIFEST} (and no published {src}.json): not a C export folder "
                             "whose sources can be verified; export it again (meped_rl.export.c.render.write_c_export)")
        return folder
    section = meta.get("c") if isinstance(meta, dict) else None
    published = section.get("sources_sha256") if isinstance(section, dict) else None
    if not isinstance(published, dict):
        raise ValueError(f"{src}.json has no c.sources_sha256: not the published metadata of a C export whose "
                         "sources can be verified; export it again")  # fmt: skip
    published = parse_manifest(render_manifest({str(k): str(v) for k, v in published.items()}), f"{src}.json")
    if folder is not None and folder != published:
        raise ValueError(f"{src / SOURCES_MANIFEST} and {src}.json's c.sources_sha256 disagree: the manifest was "
                         "changed after the export published it")  # fmt: skip
    return published


def verify_sources(export_dir: str | Path, manifest: Mapping[str, str] | None = None) -> dict[str, bytes]:
    """``{name: content}`` of the C sources of ``export_dir``, each checked against ``manifest`` (``{name: SHA-256
    hex}``, plain ``.c`` / ``.h`` file names; default :func:`export_manifest`). ``ValueError`` naming the file
    for a source whose SHA-256 differs (edited after the export wrote it), a ``.c`` / ``.h`` in the folder the
    manifest does not list, or one it lists that is missing."""
    src = Path(export_dir)
    expected = export_manifest(src) if manifest is None else parse_manifest(render_manifest(manifest), "manifest")
    present = sorted(p.name for p in src.iterdir() if p.suffix in (".c", ".h"))
    extra = [name for name in present if name not in expected]
    if extra:
        raise ValueError(f"{src / extra[0]}: a C source the export did not write (its manifest lists "
                         f"{sorted(expected)}): nothing compiled")
    verified = {}
    for name, digest in sorted(expected.items()):
        path = src / name
        if not path.is_file():
            raise ValueError(f"{path}: listed in the export's manifest but missing: nothing compiled")
        data = path.read_bytes()
        actual = hashlib.sha256(data).hexdigest()
        if actual != digest:
            raise ValueError(f"{path}: its SHA-256 is {actual}, the export's manifest says {digest}: the file was "
                             "changed after the export wrote it; nothing compiled")  # fmt: skip
        verified[name] = data
    return verified


def build_host(export_dir: str | Path, out: str | Path | None = None, cc: str | None = None,
               manifest: Mapping[str, str] | None = None) -> Path:  # fmt: skip
    """Compile the export folder into a shared library for ``HostPolicy`` (needs a C compiler): its sources
    verified first (:func:`verify_sources` against ``manifest``, default :func:`export_manifest`), then the
    verified bytes compiled (:func:`compile_sources`). ``out``: the library (default ``libdnn_cpg.so`` in the
    folder)."""
    src = Path(export_dir)
    return compile_sources(verify_sources(src, manifest), Path(out) if out else src / "libdnn_cpg.so", cc)


def compile_sources(sources: Mapping[str, bytes], lib: Path, cc: str | None = None) -> Path:
    """Compile ``sources`` (``{name: content}``, ``dnn_cpg.c`` and what it includes) from a private copy into
    the shared library ``lib``; ``FileNotFoundError`` without a C compiler, ``subprocess.CalledProcessError``
    (stderr captured) when it fails."""
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise FileNotFoundError("no host C compiler (cc/gcc) to build the C export")
    with tempfile.TemporaryDirectory(prefix="dnn_cpg_build.") as tmp:
        for name, data in sources.items():
            (Path(tmp) / name).write_bytes(data)
        cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", "-ffp-contract=off",
               str(Path(tmp) / "dnn_cpg.c"), "-o", str(lib), "-lm"]  # fmt: skip
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    return lib


def _layout(header: str, prefix: str, dim: int, source: str) -> list[str]:
    """The value names of the header's ``OBS`` or ``CMD`` layout (:func:`_entry_names`), ``dim`` of them."""
    fields = [(m.group(3), int(m.group(4))) for m in _LAYOUT_MACRO.finditer(header) if m.group(1) == prefix]
    names = _entry_names(fields)
    if len(names) != dim:
        raise ValueError(f"{source}: its {prefix} layout names {len(names)} values, its width is {dim}")
    return names


def _float_list(header: str, name: str, source: str) -> list[float] | None:
    """The floats of the header's ``#define <name> {..f, ..f}``, or None where it has none."""
    m = re.search(rf"^#define {name} \{{([^}}]*)\}}$", header, re.M)
    if m is None:
        return None
    try:
        return [float(v.strip().removesuffix("f")) for v in m.group(1).split(",")]
    except ValueError:
        raise ValueError(f"{source}: {name} is not a list of floats") from None


def _stance(header: str, source: str) -> StanceGateSpec | None:
    """The stance gate of the header's ``DNN_CPG_STANCE_*`` (None where ``DNN_CPG_STANCE`` is 0); ``ValueError``
    where the header has no ``DNN_CPG_STANCE`` or its weights are not the gate's (``StanceGateSpec.weights``)."""
    values = dict(re.findall(r"^#define (DNN_CPG_STANCE\w*) (.+?)f?$", header, re.M))
    if values.get("DNN_CPG_STANCE") not in ("0", "1"):
        raise ValueError(f"{source} has no DNN_CPG_STANCE 0 / 1: an export without the stance gate's settings; "
                         "export it again")  # fmt: skip
    if values["DNN_CPG_STANCE"] == "0":
        return None
    try:
        gate = StanceGateSpec(int(values["DNN_CPG_STANCE_V_AT"]), int(values["DNN_CPG_STANCE_W_AT"]),
                              float(values["DNN_CPG_STANCE_SPEED"]), float(values["DNN_CPG_STANCE_YAW_RATE"]),
                              int(values["DNN_CPG_STANCE_STEPS"]))  # fmt: skip
    except (KeyError, ValueError) as err:
        raise ValueError(f"{source}: its stance gate's settings are incomplete or invalid ({err})") from None
    weights = _int_list(header, "DNN_CPG_STANCE_WEIGHT_INIT")
    if weights != gate.weights()[1:].tolist():
        raise ValueError(f"{source}: DNN_CPG_STANCE_WEIGHT_INIT is not the stance gate's weights for "
                         f"{gate.steps} steps")  # fmt: skip
    return gate


def _int_list(header: str, name: str) -> list[int] | None:
    """The integers of the header's ``#define <name> {.., ..}``, or None where it has none (or not integers)."""
    m = re.search(rf"^#define {name} \{{([^}}]*)\}}$", header, re.M)
    try:
        return None if m is None else [int(v) for v in m.group(1).split(",")]
    except ValueError:
        return None


def load_host_policy(export_dir: str | Path, manifest: Mapping[str, str] | None = None) -> HostPolicy:
    """Verify (:func:`verify_sources`), build (into the folder) and load the host library of a C export, with
    its widths, layout names, command ranges, motion table and stance gate read from the verified
    ``dnn_cpg_model.h``."""
    src = Path(export_dir)
    sources = verify_sources(src, manifest)
    source = f"{src}/{MODEL_HEADER}"
    if MODEL_HEADER not in sources:
        raise ValueError(f"{source}: not in the export's manifest")
    header = sources[MODEL_HEADER].decode("utf-8", errors="replace")

    def define(name: str) -> int:
        for line in header.splitlines():
            if line.startswith(f"#define {name} "):
                return int(line.split()[2])
        raise ValueError(f"{source} lacks {name}")

    obs_dim, cmd_dim = define("DNN_CPG_OBS_DIM"), define("DNN_CPG_MOTION_DIM")
    low, high = (_float_list(header, f"DNN_CPG_CMD_{end}_INIT", source) for end in ("LOW", "HIGH"))
    limits = None if low is None or high is None else np.stack([low, high], axis=1)
    table, stance = parse_table(header, source), _stance(header, source)
    lib = compile_sources(sources, src / "libdnn_cpg.so")  # the bytes verified and read here
    return HostPolicy(lib, obs_dim, cmd_dim, define("DNN_CPG_ACTION_DIM"), limits, _layout(header, "OBS", obs_dim,
                      source), _layout(header, "CMD", cmd_dim, source), table, stance)  # fmt: skip
