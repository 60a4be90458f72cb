"""The generated header ``dnn_cpg_model.h`` and the export folder (see the package docstring)."""

from __future__ import annotations

import hashlib
import re
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from meped_rl.bridge.firmware_model import StanceGateSpec
from meped_rl.export.c.graph import CGraph, extract
from meped_rl.export.c.quantize import (
    ANGLE_SCALE,
    PHASE_WEIGHT_FRAC,
    QLayer,
    QModel,
    calibrate_and_quantize,
    kernel_tables,
    lut_table_q14,
)
from meped_rl.export.c.table import MotionTable, build_table, command_box, render_table

RUNTIME_DIR = Path(__file__).resolve().parents[3] / "firmware" / "meped_dnn_cpg"
RUNTIME_FILES: tuple[str, ...] = ("dnn_cpg.c", "dnn_cpg.h", "dnn_cpg_pgm.h")
MODEL_HEADER = "dnn_cpg_model.h"
#: The export folder's manifest: the SHA-256 of every C source it holds, in ``sha256sum`` format (``sha256sum -c
#: SHA256SUMS`` in the folder checks it); ``meped_rl.export.c.host`` compiles nothing that does not match it.
SOURCES_MANIFEST = "SHA256SUMS"
_MANIFEST_LINE = re.compile(r"([0-9a-f]{64})  ([A-Za-z0-9_][A-Za-z0-9_.-]*\.[ch])")


def bits_code(layer: QLayer) -> str:
    """The runtime's weight format of a layer (``dnn_cpg_pgm.h``)."""
    if layer.bits == 8:
        return "DNN_W8"
    return "DNN_W16" if layer.low_products else "DNN_W16_HI"


def _c_ident(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).upper()


def c_ints(values: np.ndarray, per_line: int = 16) -> str:
    vals = [str(int(v)) for v in np.asarray(values).reshape(-1)]
    return ",\n    ".join(", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line))


def c_floats(values: np.ndarray, per_line: int = 8) -> str:
    vals = [f"{float(np.float32(v))!r}f" for v in np.asarray(values).reshape(-1)]
    return ",\n    ".join(", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line))


def _layout_macros(prefix: str, layout: Sequence[dict[str, Any]]) -> list[str]:
    lines, at = [], 0
    for f in layout:
        name = _c_ident(f["name"])
        lines.append(f"#define {prefix}_{name}_AT {at} /* {f['name']}[{f['size']}]: {f['unit']} */")
        lines.append(f"#define {prefix}_{name}_SIZE {int(f['size'])}")
        at += int(f["size"])
    return lines


def _motion_firmware_macros(obs_layout: Sequence[dict[str, Any]]) -> list[str]:
    """Where the motion firmware (``motion_core.c``) puts the Mega's own fields and the host's sensor
    values (``meped_rl.bridge.protocol.sensor_layout``) in the observation vector."""
    from meped_rl.bridge.protocol import MEGA_FIELDS

    at, offsets, sensors = 0, {}, []
    for f in obs_layout:
        n = int(f["size"])
        offsets[f["name"]] = at
        if f["name"] not in MEGA_FIELDS:
            sensors += list(range(at, at + n))
        at += n
    if any(name not in offsets for name in MEGA_FIELDS):
        return ["/* no joint_pos / joint_pos_delta in the layout: motion_core.c does not apply */"]
    index = ", ".join(str(i) for i in sensors + [0])  # one spare entry: never an empty initialiser
    return [
        "/* Motion firmware: the Mega's own fields and the host's sensor values in the observation. */",
        f"#define DNN_CPG_JOINT_POS_AT {offsets['joint_pos']}",
        f"#define DNN_CPG_JOINT_DELTA_AT {offsets['joint_pos_delta']}",
        f"#define DNN_CPG_SENSOR_DIM {len(sensors)}",
        f"#define DNN_CPG_SENSOR_OBS_INDEX_INIT {{{index}}}",
    ]


def _command_limit_macros(command_limits: np.ndarray | None, cmd_dim: int) -> list[str]:
    """``DNN_CPG_CMD_LOW_INIT`` / ``DNN_CPG_CMD_HIGH_INIT``: the export's command ranges (float32), one entry per
    command value; without ``command_limits`` a comment saying there are none."""
    if command_limits is None:
        return ["/* no command limits given: each command value within +-MOTION_VALUE_MAX (meped_rl.bridge) */"]
    from meped_rl.bridge.protocol import check_command_limits

    r = check_command_limits(command_limits, cmd_dim).astype(np.float32)

    def floats(values: np.ndarray) -> str:  # each float32 as its shortest decimal (0.235f, which reads back exactly)
        return ", ".join(f"{v!s}f" for v in values)

    return ["/* The export's command ranges (low, high of each command value): what the policy was validated on. */",
            f"#define DNN_CPG_CMD_LOW_INIT {{{floats(r[:, 0])}}}",
            f"#define DNN_CPG_CMD_HIGH_INIT {{{floats(r[:, 1])}}}"]


def stance_gate(cmd_layout: Sequence[dict[str, Any]], dt: float) -> StanceGateSpec | None:
    """The stance gate the motion firmware applies to the policy's targets (``motion_core.c``): the torch
    ``meped_rl.modules.stance.StanceGate``'s settings (``DEFAULT_BLEND_TIME``, ``meped_rl.command_limits``'s
    ``STAND_SPEED`` and ``STAND_YAW_RATE``) at the core's control period; None for a command without
    ``v_forward`` and ``yaw_rate``."""
    from meped_rl.modules.stance import DEFAULT_BLEND_TIME

    return StanceGateSpec.for_command(cmd_layout, dt, DEFAULT_BLEND_TIME)


def _stance_macros(gate: StanceGateSpec | None) -> list[str]:
    """``DNN_CPG_STANCE`` (0 or 1) and, with a gate, its command indices, thresholds, steps and weights."""
    if gate is None:
        return ["/* No stance gate: the command has no v_forward and yaw_rate (motion_core.c). */",
                "#define DNN_CPG_STANCE 0"]  # fmt: skip
    return ["/* The stance gate of the motion firmware (motion_core.c; meped_rl.bridge.firmware_model.StanceGateSpec):",
            " * a command stands when |v| < SPEED and |w| < YAW_RATE; a full blend takes STEPS steps; the weights of",
            " * the policy's targets, Q16, for k = 1 .. STEPS. */",
            "#define DNN_CPG_STANCE 1",
            f"#define DNN_CPG_STANCE_V_AT {gate.v_at}",
            f"#define DNN_CPG_STANCE_W_AT {gate.w_at}",
            f"#define DNN_CPG_STANCE_SPEED {np.float32(gate.stand_speed)!s}f",
            f"#define DNN_CPG_STANCE_YAW_RATE {np.float32(gate.stand_yaw_rate)!s}f",
            f"#define DNN_CPG_STANCE_STEPS {gate.steps}",
            f"#define DNN_CPG_STANCE_WEIGHT_INIT {{{', '.join(str(int(w)) for w in gate.weights()[1:])}}}"]


def own_dim(obs_layout: Sequence[dict[str, Any]]) -> int:
    """How many of the observation's leading values are the robot's own joint fields (``joint_pos``,
    ``joint_pos_delta``: the Mega has them before the host's frame): the runtime's ``DNN_CPG_OWN_DIM``, whose
    terms of the first robot layer ``dnn_cpg_prepare`` computes ahead of the step; 0 when the layout begins with
    none or has nothing else."""
    from meped_rl.bridge.protocol import MEGA_FIELDS

    n = 0
    for f in obs_layout:
        if f["name"] not in MEGA_FIELDS:
            break
        n += int(f["size"])
    return 0 if n == sum(int(f["size"]) for f in obs_layout) else n


def split_own(layer: QLayer, own: int) -> tuple[QLayer, QLayer]:
    """The first robot layer as its terms of the leading ``own`` inputs (RAW, no bias) and the rest (the layer's
    bias and activation): the kernels' sums of the two (``kernel_tables``: each part carries its own columns'
    offset terms) equal the whole layer's modulo 2^32, so the runtime's split step is bit for bit the whole."""
    if not 0 < own < layer.w.shape[1]:
        raise ValueError(f"own must lie in 1..{layer.w.shape[1] - 1} (the layer's columns), got {own}")
    head = QLayer(layer.w[:, :own], None, layer.facc, "RAW", 0, layer.bits, layer.low_products)
    rest = QLayer(layer.w[:, own:], layer.b, layer.facc, layer.act, layer.out_frac, layer.bits, layer.low_products)
    return head, rest


def _qlayers(q: QModel, own: int = 0) -> list[tuple[str, QLayer]]:
    """The fixed-point layers by their header names (with ``own`` > 0 the first robot layer split,
    :func:`split_own`: ``ROBOT0_OWN`` and ``ROBOT0`` the rest); ``ValueError`` for one the runtime cannot hold."""
    qlayers: list[tuple[str, QLayer]] = [(f"ROBOT{i}", layer) for i, layer in enumerate(q.robot)]
    if own:
        head, rest = split_own(q.robot[0], own)
        qlayers = [("ROBOT0_OWN", head), ("ROBOT0", rest), *qlayers[1:]]
    qlayers += [("C1R", q.c1r), ("C1M", q.c1m)]
    qlayers += [(f"MAIN{i}", layer) for i, layer in enumerate(q.main)]
    too_big = [f"{name} {rows}x{cols}" for name, (rows, cols) in ((n, layer.w.shape) for n, layer in qlayers)
               if rows > 252 or cols > 255]  # fmt: skip
    if too_big:
        raise ValueError(f"layers {too_big}: the runtime counts rows (padded to 4) and columns in 8 bits, at most "
                         "252 x 255")  # fmt: skip
    return qlayers


def render_header(g: CGraph, q: QModel, table: MotionTable, obs_layout: Sequence[dict[str, Any]],
                  cmd_layout: Sequence[dict[str, Any]], info: dict[str, Any],
                  command_limits: np.ndarray | None = None) -> str:  # fmt: skip
    """The text of ``dnn_cpg_model.h`` (``table``: the motion encoder's, ``meped_rl.export.c.table``);
    ``command_limits`` ``[M, 2]``: the command ranges it records (:func:`_command_limit_macros`)."""
    obs_dim, cmd_dim = q.robot[0].w.shape[1], g.motion_layers[0].w.shape[1]
    if sum(int(f["size"]) for f in obs_layout) != obs_dim or sum(int(f["size"]) for f in cmd_layout) != cmd_dim:
        raise ValueError(f"layouts (observation {obs_layout}, command {cmd_layout}) do not match the core's "
                         f"inputs ({obs_dim}, {cmd_dim})")  # fmt: skip
    limit_macros = _command_limit_macros(command_limits, cmd_dim)
    own = own_dim(obs_layout)
    qlayers = _qlayers(q, own)
    width = max(max(layer.w.shape) for _, layer in qlayers)
    out: list[str] = [
        "/* Generated by meped_rl/export/c (render.py, avr.py); do not edit.",
        *[f" * {k}: {v}" for k, v in info.items()],
        " */",
        "#ifndef MEPED_DNN_CPG_MODEL_H",
        "#define MEPED_DNN_CPG_MODEL_H",
        "",
        '#include "dnn_cpg_pgm.h"',
        "",
        f"#define DNN_CPG_N_OSC {g.num_oscillators}",
        f"#define DNN_CPG_MOTION_DIM {cmd_dim}",
        f"#define DNN_CPG_OBS_DIM {obs_dim}",
        f"#define DNN_CPG_ACTION_DIM {q.main[-1].w.shape[0]}",
        f"#define DNN_CPG_DT {float(np.float32(g.dt))!r}f",
        f"#define DNN_CPG_MOTION_EMB {g.motion_embedding}",
        f"#define DNN_CPG_MAX_WIDTH {width}",
        f"#define DNN_CPG_MAX_ROWS4 {max(-(-layer.w.shape[0] // 4) * 4 for _, layer in qlayers)}",
        f"#define DNN_CPG_C1_ROWS {q.c1r.w.shape[0]} /* real rows, then imaginary */",
        f"#define DNN_CPG_N_ROBOT_LAYERS {len(q.robot)}",
        f"#define DNN_CPG_OWN_DIM {own} /* leading observation values whose first-layer terms dnn_cpg_prepare takes */",
        f"#define DNN_CPG_OWN_ROWS4 {-(-q.robot[0].w.shape[0] // 4) * 4} /* the first robot layer's rows, padded */",
        f"#define DNN_CPG_N_MAIN_LAYERS {len(q.main)}",
        f"#define DNN_CPG_BOUNDED {int(g.action_center is not None)}",
        f"#define DNN_CPG_OMEGA_LOW {float(np.float32(g.omega_range[0]))!r}f",
        f"#define DNN_CPG_OMEGA_SPAN {float(np.float32(g.omega_range[1] - g.omega_range[0]))!r}f",
        f"#define DNN_CPG_MU_LOW {float(np.float32(g.mu_range[0]))!r}f",
        f"#define DNN_CPG_MU_SPAN {float(np.float32(g.mu_range[1] - g.mu_range[0]))!r}f",
        f"#define DNN_CPG_PHASE_N {q.phase.shape[1] - 3} /* phases of the harmonics' table over one turn */",
        f"#define DNN_CPG_PHASE_SHIFT {q.phase_shift} /* its product's right shift to the first layer's formats */",
        f"#define DNN_CPG_PHASE_WEIGHT_MULT {float(2.0**PHASE_WEIGHT_FRAC)!r}f"
        f" /* its weights times r, Q{PHASE_WEIGHT_FRAC} */",
        f"#define DNN_CPG_TURN_COUNTS {float(np.float32(2.0**32 / (2.0 * np.pi)))!r}f /* phase counts per rad */",
        "",
        "/* Observation layout (the robot state, in this order) and command layout. */",
        *_layout_macros("DNN_CPG_OBS", obs_layout),
        *_layout_macros("DNN_CPG_CMD", cmd_layout),
        *limit_macros,
        *_motion_firmware_macros(obs_layout),
        *_stance_macros(stance_gate(cmd_layout, g.dt)),
        "",
        f"static const int16_t DNN_CPG_TANH_LUT[257] PROGMEM = {{\n    {c_ints(lut_table_q14(np.tanh))}}};",
        f"static const int16_t DNN_CPG_EXPM1_LUT[257] PROGMEM = "
        f"{{\n    {c_ints(lut_table_q14(lambda x: np.expm1(-x)))}}};",
        f"static const float DNN_CPG_ROBOT_IN_MULT[{obs_dim}] PROGMEM = {{\n    "
        f"{c_floats(np.exp2(q.robot_in_frac) / g.robot_scale)}}};",
    ]
    out += render_table(table)
    for name, layer in qlayers:
        data = kernel_tables(layer)
        out.append(f"static const uint8_t DNN_CPG_{name}_W[{data.size}] PROGMEM = {{\n    {c_ints(data)}}};")
        out.append(f"static const int8_t DNN_CPG_{name}_FACC[{layer.facc.size}] PROGMEM = "
                   f"{{\n    {c_ints(layer.facc)}}};")

    def desc(name: str, layer: QLayer) -> str:
        return (f"{{DNN_CPG_{name}_W, DNN_CPG_{name}_FACC, {layer.w.shape[0]}, {layer.w.shape[1]}, "
                f"DNN_ACT_{layer.act}, {layer.out_frac}, {bits_code(layer)}}}")  # fmt: skip

    named = dict(qlayers)
    robot = ",\n    ".join(desc(f"ROBOT{i}", named[f"ROBOT{i}"]) for i in range(len(q.robot)))
    main = ",\n    ".join(desc(f"MAIN{i}", layer) for i, layer in enumerate(q.main))
    out += [
        f"static const dnn_qlayer_t DNN_CPG_ROBOT[DNN_CPG_N_ROBOT_LAYERS] PROGMEM = {{\n    {robot}}};",
        f"static const dnn_qlayer_t DNN_CPG_MAIN[DNN_CPG_N_MAIN_LAYERS] PROGMEM = {{\n    {main}}};",
        *([f"static const dnn_qlayer_t DNN_CPG_ROBOT0_OWN PROGMEM = {desc('ROBOT0_OWN', named['ROBOT0_OWN'])};"]
          if own else []),
        "/* First complex layer, in its robot-embedding part's row formats: that part (in the step), the",
        " * motion-embedding part (per command; DNN_CPG_C1M_SHIFT: its right shift to those formats), the bias, and",
        " * the harmonics' term at unit radius over the phase (real rows, then imaginary; row i's samples at",
        " * phases 2 pi (m - 1) / DNN_CPG_PHASE_N, m = 0 .. DNN_CPG_PHASE_N + 2), cubic between the samples. */",
        f"static const dnn_qlayer_t DNN_CPG_C1R PROGMEM = {desc('C1R', q.c1r)};",
        f"static const dnn_qlayer_t DNN_CPG_C1M PROGMEM = {desc('C1M', q.c1m)};",
        f"static const int8_t DNN_CPG_C1M_SHIFT[{q.c1r.facc.size}] PROGMEM = "
        f"{{\n    {c_ints(q.c1m.facc - q.c1r.facc)}}};",
        f"static const int32_t DNN_CPG_C1_BIAS[{q.c1_bias.size}] PROGMEM = {{\n    {c_ints(q.c1_bias, 8)}}};",
        *[f"static const int16_t DNN_CPG_PHASE_{part}[{half.size}] PROGMEM = {{\n    {c_ints(half)}}};"
          for part, half in zip(("RE", "IM"), np.split(q.phase, 2), strict=True)],
    ]
    if g.action_center is not None:
        out.append(f"static const int16_t DNN_CPG_ACTION_CENTER_Q[{len(g.action_center)}] PROGMEM = "
                   f"{{{c_ints(np.rint(g.action_center * ANGLE_SCALE))}}};")  # fmt: skip
        out.append(f"static const int16_t DNN_CPG_ACTION_HALF_Q[{len(g.action_half)}] PROGMEM = "
                   f"{{{c_ints(np.rint(g.action_half * ANGLE_SCALE))}}};")  # fmt: skip
    out += ["", "#endif", ""]
    return "\n".join(out)


def weight_bytes(q: QModel, own: int = 0) -> int:
    """Flash bytes of the model's tables read with LPM (fixed-point weights, biases, formats, the tanh / expm1 /
    sine tables; ``own``: the first robot layer split, :func:`split_own`); the motion table
    (``MotionTable.flash_bytes``) is read with ELPM, wherever it lies."""
    n = 0
    for _, layer in _qlayers(q, own):
        n += kernel_tables(layer).size + layer.facc.size
    return n + 2 * 2 * 257 + 2 * q.phase.size + 4 * q.c1_bias.size + q.c1r.facc.size


def source_hashes(folder: str | Path) -> dict[str, str]:
    """``{name: SHA-256 hex}`` of the C sources (``*.c``, ``*.h``) at the top level of ``folder``."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(folder).iterdir()) if p.suffix in (".c", ".h") and p.is_file()}  # fmt: skip


def render_manifest(hashes: Mapping[str, str]) -> str:
    """The text of :data:`SOURCES_MANIFEST` for ``hashes`` (``sha256sum`` lines, sorted by name)."""
    return "".join(f"{digest}  {name}\n" for name, digest in sorted(hashes.items()))


def parse_manifest(text: str, source: str) -> dict[str, str]:
    """``{name: SHA-256 hex}`` of a :data:`SOURCES_MANIFEST` text; ``ValueError`` naming ``source`` for a line
    that is not ``<64 lowercase hex digits>  <name>.c|.h`` (a plain file name), a name given twice, or no line."""
    hashes: dict[str, str] = {}
    for number, line in enumerate(text.splitlines(), 1):
        m = _MANIFEST_LINE.fullmatch(line)
        if m is None or m.group(2) in hashes:
            raise ValueError(f"{source}: line {number} {line[:120]!r} is not a sha256sum line of a C source of the "
                             "export folder (64 lowercase hex digits, two spaces, a .c or .h file name), or names "
                             "it twice")  # fmt: skip
        hashes[m.group(2)] = m.group(1)
    if not hashes:
        raise ValueError(f"{source}: lists no C source")
    return hashes


def write_c_export(core: nn.Module, out_dir: str | Path, calibration: tuple[np.ndarray, np.ndarray],
                   obs_layout: Sequence[dict[str, Any]], cmd_layout: Sequence[dict[str, Any]],
                   weight_bits: int = 8, output_weight_bits: int = 16, cpg_weight_bits: int = 16,
                   info: dict[str, Any] | None = None, command_limits: np.ndarray | None = None,
                   table_nodes: Sequence[int] | None = None) -> Path:  # fmt: skip
    """Write the runtime, ``dnn_cpg_model.h`` for ``core`` and the manifest :data:`SOURCES_MANIFEST` of their
    SHA-256 into ``out_dir``; returns the folder.

    ``calibration``: (observations [N, D], commands [N, M]) the activation formats are sized on (a
    closed-loop rollout of the policy). ``command_limits``: ``[M, 2]`` low and high of each command value,
    recorded in the header (``DNN_CPG_CMD_LOW_INIT`` / ``DNN_CPG_CMD_HIGH_INIT``), where the host policy
    (``meped_rl.export.c.host``) reads the ranges it refuses commands outside of; None: no ranges (each value
    within +-``MOTION_VALUE_MAX``). The motion encoder is tabulated (``meped_rl.export.c.table``) over the box of
    ``command_limits``, or without them over the calibration commands' range (a command beyond it is read at the
    box's edge), with ``table_nodes`` nodes per command value (default ``table.default_counts``). The
    fixed-point weights must sit in the first 64 KiB of the AVR's flash
    (read with LPM): ``ValueError`` when they cannot. A C source already in ``out_dir`` that is not one the
    export writes is left out of the manifest (the host build then refuses the folder).
    """
    g = extract(core)
    table = build_table(g, command_box(command_limits, calibration[1]), table_nodes)
    q = calibrate_and_quantize(g, *calibration, bits=weight_bits, output_bits=output_weight_bits,
                               cpg_bits=cpg_weight_bits, memb_frac=table.memb_frac)  # fmt: skip
    nbytes = weight_bytes(q, own_dim(obs_layout))
    if nbytes > 60_000:
        raise ValueError(f"the model's tables take {nbytes} bytes of flash; the AVR runtime reads them with LPM "
                         "from the first 64 KiB: use weight_bits=8 or a smaller core")  # fmt: skip
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in RUNTIME_FILES:
        shutil.copyfile(RUNTIME_DIR / name, out / name)
    meta = {"weight_bits": weight_bits, "output_weight_bits": output_weight_bits, "cpg_weight_bits": cpg_weight_bits,
            "table_bytes": nbytes, "motion_table_nodes": table.counts, "motion_table_bytes": table.flash_bytes(),
            **(info or {})}  # fmt: skip
    (out / MODEL_HEADER).write_text(render_header(g, q, table, obs_layout, cmd_layout, meta, command_limits))
    written = source_hashes(out)
    (out / SOURCES_MANIFEST).write_text(render_manifest({name: written[name] for name in (*RUNTIME_FILES,
                                                                                           MODEL_HEADER)}))
    return out
