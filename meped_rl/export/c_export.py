"""C export of the DNN-CPG core (SPEC §2) for the ATmega2560 (avr-gcc) and the host (ctypes).

``write_c_export(core, out_dir, calibration, ...)`` writes a folder that builds as it is:

- ``dnn_cpg.c``, ``dnn_cpg.h``, ``dnn_cpg_pgm.h``: the runtime (copied from ``firmware/meped_dnn_cpg``);
- ``dnn_cpg_model.h``: generated here: sizes, the observation and command layouts (offsets of each
  field, from the metadata, so the C side follows whatever the core reads), the number formats,
  the weights in flash (``PROGMEM``) and the tanh / expm1 tables.

What runs where, and in which arithmetic (**[choose] by measurement**, ``benchmarks/firmware_sim.py``;
the AVR has no FPU: avr-gcc's float multiply-add costs ~195 cycles, its int16 widening one ~66, the
hand-written int8 x int16 one 24, measured in simavr):

- the motion encoder (command -> omega0, mu, embedding) in float, once per command change: omega0
  is integrated into the oscillator phase over thousands of steps, so it must be float-exact (a
  1e-4 relative error turns the 12th harmonic by ~2 rad over 1000 steps);
- the exact Hopf step in float, every step (n oscillators: cheap);
- the robot-state encoder and the complex MLP in fixed point, every step: weights int8 (default) or
  int16 with a power-of-two scale per output row (the largest weight of a row uses the full width,
  bounded so the int32 accumulator cannot overflow), int16 activations whose formats come from a
  calibration set (the largest magnitude seen times ``CALIBRATION_MARGIN``; values beyond saturate),
  the harmonics in the format their radius bound sqrt(mu_max) allows, tanh outputs in Q14;
- the complex layers in real arithmetic with the zero imaginary parts of the lifted embeddings
  dropped, the motion embedding's term of the first layer folded into a per-command bias, and of
  the last layer only the real rows, with the squash ``c + h tanh((r - c) / h)`` folded into its
  weights: the C code yields the joint targets in 1e-4 rad (``meped_rl.bridge.protocol`` units).

The weights are read through the core's forward semantics where its layout is internal: each complex
layer is probed with zero and unit inputs (in float64), so a change of how ``ComplexLinear`` stores
its weights does not change the export; ``extract`` then checks a float64 evaluation of what it read
against ``core.forward`` and refuses a core it does not reproduce.
"""

from __future__ import annotations

import copy
import math
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

RUNTIME_DIR = Path(__file__).resolve().parents[2] / "firmware" / "meped_dnn_cpg"
RUNTIME_FILES: tuple[str, ...] = ("dnn_cpg.c", "dnn_cpg.h", "dnn_cpg_pgm.h")
MODEL_HEADER = "dnn_cpg_model.h"
CALIBRATION_MARGIN = 2.0  # activation formats hold twice the largest magnitude of the calibration set
WEIGHT_BITS: tuple[int, ...] = (8, 16)
ANGLE_SCALE = 10_000  # 1e-4 rad counts, as meped_rl.bridge.protocol.ANGLE_SCALE
LUT_STEP = 1.0 / 32.0  # tanh / expm1 tables: 257 entries on [0, 8]
_ACC_LIMIT = 0.9 * 2.0**31


@dataclass
class Dense:
    """Real dense layer y = W x + b (float64)."""

    w: np.ndarray
    b: np.ndarray


@dataclass
class CGraph:
    """What the C code computes, read from a core (float64)."""

    motion_scale: np.ndarray
    motion_layers: list[Dense]  # ELU after all but the last (the head: [omega logit, mu logit, embedding])
    omega_range: tuple[float, float]
    mu_range: tuple[float, float]
    robot_scale: np.ndarray
    robot_layers: list[Dense]  # ELU after all but the last
    complex_layers: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]  # (Wr, Wi, br, bi)
    num_oscillators: int
    dt: float
    motion_embedding: int
    action_center: np.ndarray | None  # None: unbounded actions
    action_half: np.ndarray | None


def _dense_stack(seq: nn.Module, what: str) -> list[Dense]:
    layers, acts = [], []
    for m in seq.modules() if not isinstance(seq, nn.Linear) else [seq]:
        if isinstance(m, nn.Linear):
            layers.append(Dense(m.weight.detach().double().numpy().copy(), m.bias.detach().double().numpy().copy()))
        elif isinstance(m, nn.ELU):
            if m.alpha != 1.0:
                raise ValueError(f"{what}: ELU alpha {m.alpha}; the C export implements alpha = 1")
            acts.append(m)
        elif not isinstance(m, nn.Sequential):
            raise ValueError(f"{what}: unsupported layer {type(m).__name__}; the C export knows Linear and ELU")
    if len(acts) != len(layers) - 1 and not (len(acts) == len(layers) and what == "motion trunk"):
        raise ValueError(f"{what}: expected ELU between Linear layers, got {len(layers)} Linear, {len(acts)} ELU")
    return layers


def _probe_complex(layer: nn.Module) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(Wr, Wi, br, bi) of a complex layer ``(..., in, 2) -> (..., out, 2)`` from its outputs on zero
    and on the real unit inputs (float64 copy: exact)."""
    m = copy.deepcopy(layer).double().eval()
    n_in = int(m.in_features)
    x = torch.zeros(n_in + 1, n_in, 2, dtype=torch.float64)
    x[1:, :, 0] = torch.eye(n_in, dtype=torch.float64)
    with torch.no_grad():
        y = m(x).numpy()
    bias = y[0]
    w = (y[1:] - bias).transpose(1, 0, 2)  # [out, in, 2]
    return w[..., 0].copy(), w[..., 1].copy(), bias[:, 0].copy(), bias[:, 1].copy()


def extract(core: nn.Module) -> CGraph:
    """Read a ``DNNCPG`` into a ``CGraph``; ``ValueError`` naming what the C export does not support,
    or when the float64 evaluation of what was read does not reproduce ``core.forward``."""
    cfg = getattr(core, "config", {}) or {}
    if getattr(core, "has_vision", False):
        raise ValueError("this DNN-CPG has a vision encoder; the C export has no camera input")
    osc = core.oscillator
    if getattr(osc, "integrator", "exact") != "exact":
        raise ValueError(f"integrator {osc.integrator!r}: the C export implements the exact Hopf step only")
    if cfg.get("activation", "split_tanh") != "split_tanh":
        raise ValueError(f"activation {cfg.get('activation')!r}: the C export implements split_tanh only")
    me, re_ = core.motion_encoder, core.robot_encoder
    trunk = _dense_stack(me.trunk, "motion trunk") if len(list(me.trunk.children())) else []
    head = _dense_stack(me.head, "motion head")
    low = me.low.detach().double().numpy()
    span = me.span.detach().double().numpy()
    linears = [m for m in core.mlp.modules() if hasattr(m, "in_features") and hasattr(m, "out_features")
               and not isinstance(m, nn.Linear) and m is not core.mlp]  # fmt: skip
    if len(linears) < 2:
        raise ValueError("the C export needs a complex MLP with at least one hidden layer (mlp_hidden)")
    bounded = bool(getattr(core, "bounded", False))
    graph = CGraph(
        motion_scale=me.input_scale.detach().double().numpy().copy(),
        motion_layers=trunk + head,
        omega_range=(float(low[0]), float(low[0] + span[0])),
        mu_range=(float(low[1]), float(low[1] + span[1])),
        robot_scale=re_.input_scale.detach().double().numpy().copy(),
        robot_layers=_dense_stack(re_.net, "robot encoder"),
        complex_layers=[_probe_complex(m) for m in linears],
        num_oscillators=int(core.num_oscillators),
        dt=float(osc.dt),
        motion_embedding=int(head[0].w.shape[0] - 2),
        action_center=core.action_center.detach().double().numpy().copy() if bounded else None,
        action_half=core.action_half_range.detach().double().numpy().copy() if bounded else None,
    )
    graph_check(graph, core)
    return graph


def _elu(x: np.ndarray) -> np.ndarray:
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0)))


def _mlp(layers: list[Dense], x: np.ndarray, trace: list[np.ndarray] | None = None) -> np.ndarray:
    for i, layer in enumerate(layers):
        x = x @ layer.w.T + layer.b
        if i < len(layers) - 1:
            x = _elu(x)
        if trace is not None:
            trace.append(x)
    return x


def motion_forward(g: CGraph, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(omega0 [N], mu [N], embedding [N, E]) in float64."""
    x = np.asarray(cmd, dtype=np.float64) / g.motion_scale
    for i, layer in enumerate(g.motion_layers):
        x = x @ layer.w.T + layer.b
        if i < len(g.motion_layers) - 1:
            x = _elu(x)
    sig = 1.0 / (1.0 + np.exp(-x[:, :2]))
    omega = g.omega_range[0] + (g.omega_range[1] - g.omega_range[0]) * sig[:, 0]
    mu = g.mu_range[0] + (g.mu_range[1] - g.mu_range[0]) * sig[:, 1]
    return omega, mu, x[:, 2:]


def readout_forward(g: CGraph, z: np.ndarray, embedding: np.ndarray) -> np.ndarray:
    """Complex MLP on [harmonics z [N, n, 2], lifted embedding] and the squash, float64 ``[N, A]``."""
    xr = np.concatenate([z[..., 0], embedding], axis=-1)
    xi = np.concatenate([z[..., 1], np.zeros_like(embedding)], axis=-1)
    for i, (wr, wi, br, bi) in enumerate(g.complex_layers):
        xr, xi = xr @ wr.T - xi @ wi.T + br, xr @ wi.T + xi @ wr.T + bi
        if i < len(g.complex_layers) - 1:
            xr, xi = np.tanh(xr), np.tanh(xi)
    if g.action_center is None:
        return xr
    return g.action_center + g.action_half * np.tanh((xr - g.action_center) / g.action_half)


def graph_check(g: CGraph, core: nn.Module, samples: int = 16, seed: int = 0) -> None:
    """One step from the initial state on random inputs: the float64 graph against ``core.forward``."""
    rng = np.random.default_rng(seed)
    cmd = rng.normal(size=(samples, int(core.motion_dim)))
    obs = rng.normal(size=(samples, int(core.robot_state_dim)))
    omega, mu, memb = motion_forward(g, cmd)
    n = g.num_oscillators
    z = np.stack([np.full((samples, n), 1.0), np.zeros((samples, n))], axis=-1) * np.sqrt(mu)[:, None, None]
    ang = omega[:, None] * np.arange(1, n + 1) * g.dt
    c, s = np.cos(ang), np.sin(ang)
    z = np.stack([c * z[..., 0] - s * z[..., 1], s * z[..., 0] + c * z[..., 1]], axis=-1)  # on the cycle
    remb = _mlp(g.robot_layers, obs / g.robot_scale)
    ours = readout_forward(g, z, np.concatenate([memb, remb], axis=-1))
    with torch.no_grad():
        ref = core(torch.as_tensor(cmd, dtype=torch.float32), torch.as_tensor(obs, dtype=torch.float32),
                   torch.zeros(samples, n, 2))[0].double().numpy()  # fmt: skip
    err = float(np.abs(ours - ref).max())
    if not err < 1e-4:
        raise ValueError(f"the C export's reading of the core does not reproduce core.forward (max diff {err:.3g})")


# -- quantisation -------------------------------------------------------------------------------------
def _frac_for(max_abs: float, cap: int = 14) -> int:
    """Fractional bits of an int16 holding magnitudes up to ``max_abs``."""
    if not max_abs > 0:
        return cap
    return int(max(0, min(cap, math.floor(math.log2(32767.0 / max_abs)))))


@dataclass
class QLayer:
    w: np.ndarray  # int rows x cols
    b: np.ndarray | None  # int32 rows
    facc: np.ndarray  # int8 rows
    act: str  # LINEAR | ELU | TANH | RAW
    out_frac: int


def quantize_layer(w: np.ndarray, b: np.ndarray | None, in_frac: np.ndarray, bits: int, act: str,
                   out_frac: int = 0) -> QLayer:  # fmt: skip
    """int weights per row scaled by 2^facc (the largest at full width, the accumulator bounded below
    2^31 for any int16 input), for integer inputs x_q = x 2^in_frac."""
    v = w * np.exp2(-np.asarray(in_frac, dtype=np.float64))[None, :]
    qmax = 2 ** (bits - 1) - 1
    rows = v.shape[0]
    facc = np.zeros(rows, dtype=np.int64)
    for i in range(rows):
        m = float(np.abs(v[i]).max())
        f = 30 if m == 0 else math.floor(math.log2(qmax / m))
        l1 = float(np.abs(v[i]).sum()) * 32768.0 + (abs(float(b[i])) if b is not None else 0.0)
        if l1 > 0:
            f = min(f, math.floor(math.log2(_ACC_LIMIT / l1)))
        facc[i] = max(-8, min(f, 30))
    wq = np.clip(np.rint(v * np.exp2(facc)[:, None]), -qmax, qmax).astype(np.int64)
    bq = None if b is None else np.clip(np.rint(b * np.exp2(facc)), -(2**31) + 1, 2**31 - 1).astype(np.int64)
    return QLayer(wq, bq, facc, act, out_frac)


def interleave_rows(w: np.ndarray) -> np.ndarray:
    """Flash order of a weight matrix for the runtime's two-row kernel: each row pair interleaved
    column by column (w0[0], w1[0], w0[1], ...), an odd last row as it is."""
    pairs = w[: len(w) // 2 * 2].reshape(-1, 2, w.shape[1]).transpose(0, 2, 1).reshape(-1)
    return np.concatenate([pairs, w[len(w) // 2 * 2 :].reshape(-1)])


def _lut(fn) -> np.ndarray:
    x = np.arange(257) * LUT_STEP
    return np.rint(fn(x) * 16384.0).astype(np.int64)


@dataclass
class QModel:
    """The fixed-point part, ready to render."""

    robot_in_frac: np.ndarray
    robot: list[QLayer]
    z_frac: int
    memb_frac: int
    c1: QLayer
    c1m: QLayer
    main: list[QLayer]


def calibrate_and_quantize(g: CGraph, obs: np.ndarray, cmd: np.ndarray, bits: int = 8,
                           margin: float = CALIBRATION_MARGIN) -> QModel:  # fmt: skip
    """Formats from the calibration inputs ``obs [N, D]``, ``cmd [N, M]`` and the quantised layers."""
    if bits not in WEIGHT_BITS:
        raise ValueError(f"weight_bits must be one of {WEIGHT_BITS}, got {bits}")
    obs, cmd = np.atleast_2d(np.asarray(obs, np.float64)), np.atleast_2d(np.asarray(cmd, np.float64))
    if not (np.isfinite(obs).all() and np.isfinite(cmd).all()) or len(obs) == 0:
        raise ValueError("calibration observations and commands must be finite and non-empty")
    u = obs / g.robot_scale
    in_frac = np.array([_frac_for(margin * float(np.abs(u[:, j]).max())) for j in range(u.shape[1])])
    trace: list[np.ndarray] = []
    _mlp(g.robot_layers, u, trace)
    _, mu, memb = motion_forward(g, cmd)
    z_frac = _frac_for(math.sqrt(g.mu_range[1]))
    remb_frac = min(_frac_for(margin * float(np.abs(trace[-1]).max())), z_frac)
    memb_frac = _frac_for(margin * float(np.abs(memb).max()))
    robot, frac = [], in_frac
    for i, layer in enumerate(g.robot_layers):
        last = i == len(g.robot_layers) - 1
        out = remb_frac if last else _frac_for(margin * float(np.abs(trace[i]).max()))
        robot.append(quantize_layer(layer.w, layer.b, frac, bits, "LINEAR" if last else "ELU", out))
        frac = np.full(layer.w.shape[0], out)
    n, em = g.num_oscillators, g.motion_embedding
    wr, wi, br, bi = g.complex_layers[0]
    block = np.block([[wr, -wi], [wi, wr]])  # over [xr (n + E), xi (n + E)]
    n_in = wr.shape[1]
    cols_zr, cols_zi = np.arange(n), n_in + np.arange(n)
    cols_memb, cols_remb = n + np.arange(em), np.arange(n + em, n_in)
    c1_frac = np.concatenate([np.full(2 * n, z_frac), np.full(len(cols_remb), remb_frac)])
    c1 = quantize_layer(block[:, np.concatenate([cols_zr, cols_zi, cols_remb])], np.concatenate([br, bi]),
                        c1_frac, bits, "TANH")  # fmt: skip
    c1m = quantize_layer(block[:, cols_memb], None, np.full(em, memb_frac), bits, "RAW")
    main = []
    for i, (wr, wi, br, bi) in enumerate(g.complex_layers[1:], start=1):
        if i < len(g.complex_layers) - 1:
            main.append(quantize_layer(np.block([[wr, -wi], [wi, wr]]), np.concatenate([br, bi]),
                                       np.full(2 * wr.shape[1], 14), bits, "TANH"))  # fmt: skip
            continue
        w, b = np.concatenate([wr, -wi], axis=1), br
        if g.action_center is not None:  # squash folded in: tanh((r - c) / h)
            w, b = w / g.action_half[:, None], (b - g.action_center) / g.action_half
            main.append(quantize_layer(w, b, np.full(w.shape[1], 14), bits, "TANH"))
        else:  # raw real part, straight in 1e-4 rad counts
            main.append(quantize_layer(w * ANGLE_SCALE, b * ANGLE_SCALE, np.full(w.shape[1], 14), bits, "LINEAR", 0))
    del mu
    return QModel(in_frac, robot, z_frac, memb_frac, c1, c1m, main)


# -- rendering ----------------------------------------------------------------------------------------
def _c_ident(name: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in name).upper()


def _ints(values: np.ndarray, per_line: int = 16) -> str:
    vals = [str(int(v)) for v in np.asarray(values).reshape(-1)]
    return ",\n    ".join(", ".join(vals[i : i + per_line]) for i in range(0, len(vals), per_line))


def _floats(values: np.ndarray, per_line: int = 8) -> str:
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


def render_header(g: CGraph, q: QModel, obs_layout: Sequence[dict[str, Any]], cmd_layout: Sequence[dict[str, Any]],
                  bits: int, info: dict[str, Any]) -> str:  # fmt: skip
    """The text of ``dnn_cpg_model.h``."""
    obs_dim, cmd_dim = q.robot[0].w.shape[1], g.motion_layers[0].w.shape[1]
    if sum(int(f["size"]) for f in obs_layout) != obs_dim or sum(int(f["size"]) for f in cmd_layout) != cmd_dim:
        raise ValueError(f"layouts (observation {obs_layout}, command {cmd_layout}) do not match the core's "
                         f"inputs ({obs_dim}, {cmd_dim})")  # fmt: skip
    wtype = "int8_t" if bits == 8 else "int16_t"
    qlayers: list[tuple[str, QLayer]] = [(f"ROBOT{i}", layer) for i, layer in enumerate(q.robot)]
    qlayers += [("C1", q.c1), ("C1M", q.c1m)] + [(f"MAIN{i}", layer) for i, layer in enumerate(q.main)]
    fwidth = max(max(layer.w.shape) for layer in g.motion_layers)
    width = max(max(layer.w.shape) for _, layer in qlayers)
    out: list[str] = [
        "/* Generated by meped_rl/export/c_export.py; do not edit.",
        *[f" * {k}: {v}" for k, v in info.items()],
        " */",
        "#ifndef MEPED_DNN_CPG_MODEL_H",
        "#define MEPED_DNN_CPG_MODEL_H",
        "",
        '#include "dnn_cpg_pgm.h"',
        "",
        f"#define DNN_CPG_WEIGHT_BITS {bits}",
        f"#define DNN_CPG_N_OSC {g.num_oscillators}",
        f"#define DNN_CPG_MOTION_DIM {cmd_dim}",
        f"#define DNN_CPG_OBS_DIM {obs_dim}",
        f"#define DNN_CPG_ACTION_DIM {q.main[-1].w.shape[0]}",
        f"#define DNN_CPG_DT {float(np.float32(g.dt))!r}f",
        f"#define DNN_CPG_MOTION_EMB {g.motion_embedding}",
        f"#define DNN_CPG_MAX_FWIDTH {fwidth}",
        f"#define DNN_CPG_MAX_WIDTH {width}",
        f"#define DNN_CPG_C1_ROWS {q.c1.w.shape[0]}",
        f"#define DNN_CPG_C1_COLS {q.c1.w.shape[1]}",
        f"#define DNN_CPG_N_MOTION_LAYERS {len(g.motion_layers)}",
        f"#define DNN_CPG_N_ROBOT_LAYERS {len(q.robot)}",
        f"#define DNN_CPG_N_MAIN_LAYERS {len(q.main)}",
        f"#define DNN_CPG_BOUNDED {int(g.action_center is not None)}",
        f"#define DNN_CPG_OMEGA_LOW {float(np.float32(g.omega_range[0]))!r}f",
        f"#define DNN_CPG_OMEGA_SPAN {float(np.float32(g.omega_range[1] - g.omega_range[0]))!r}f",
        f"#define DNN_CPG_MU_LOW {float(np.float32(g.mu_range[0]))!r}f",
        f"#define DNN_CPG_MU_SPAN {float(np.float32(g.mu_range[1] - g.mu_range[0]))!r}f",
        f"#define DNN_CPG_Z_MULT {float(2.0**q.z_frac)!r}f /* harmonics in Q{q.z_frac} */",
        f"#define DNN_CPG_MEMB_MULT {float(2.0**q.memb_frac)!r}f /* motion embedding in Q{q.memb_frac} */",
        "",
        "/* Observation layout (the robot state, in this order) and command layout. */",
        *_layout_macros("DNN_CPG_OBS", obs_layout),
        *_layout_macros("DNN_CPG_CMD", cmd_layout),
        "",
        f"static const int16_t DNN_CPG_TANH_LUT[257] PROGMEM = {{\n    {_ints(_lut(np.tanh))}}};",
        f"static const int16_t DNN_CPG_EXPM1_LUT[257] PROGMEM = {{\n    {_ints(_lut(lambda x: np.expm1(-x)))}}};",
        f"static const float DNN_CPG_MOTION_SCALE[{cmd_dim}] PROGMEM = {{{_floats(g.motion_scale)}}};",
        f"static const float DNN_CPG_ROBOT_IN_MULT[{obs_dim}] PROGMEM = {{\n    "
        f"{_floats(np.exp2(q.robot_in_frac) / g.robot_scale)}}};",
    ]
    for i, layer in enumerate(g.motion_layers):
        out.append(f"static const float DNN_CPG_M{i}_W[{layer.w.size}] PROGMEM = {{\n    {_floats(layer.w)}}};")
        out.append(f"static const float DNN_CPG_M{i}_B[{layer.b.size}] PROGMEM = {{\n    {_floats(layer.b)}}};")
    descs = [f"    {{DNN_CPG_M{i}_W, DNN_CPG_M{i}_B, {layer.w.shape[0]}, {layer.w.shape[1]}, "
             f"{int(i < len(g.motion_layers) - 1)}}}" for i, layer in enumerate(g.motion_layers)]  # fmt: skip
    out.append("static const dnn_flayer_t DNN_CPG_MOTION[DNN_CPG_N_MOTION_LAYERS] PROGMEM = {\n"
               + ",\n".join(descs) + "};")  # fmt: skip
    for name, layer in qlayers:
        out.append(f"static const {wtype} DNN_CPG_{name}_W[{layer.w.size}] PROGMEM = "
                   f"{{\n    {_ints(interleave_rows(layer.w))}}};")
        if layer.b is not None:
            out.append(f"static const int32_t DNN_CPG_{name}_B[{layer.b.size}] PROGMEM = "
                       f"{{\n    {_ints(layer.b, 8)}}};")
        out.append(f"static const int8_t DNN_CPG_{name}_FACC[{layer.facc.size}] PROGMEM = "
                   f"{{\n    {_ints(layer.facc)}}};")

    def desc(name: str, layer: QLayer, bias: bool = True) -> str:
        b = f"DNN_CPG_{name}_B" if (layer.b is not None and bias) else "0"
        return (f"{{DNN_CPG_{name}_W, {b}, DNN_CPG_{name}_FACC, {layer.w.shape[0]}, {layer.w.shape[1]}, "
                f"DNN_ACT_{layer.act}, {layer.out_frac}}}")  # fmt: skip

    robot = ",\n    ".join(desc(f"ROBOT{i}", layer) for i, layer in enumerate(q.robot))
    main = ",\n    ".join(desc(f"MAIN{i}", layer) for i, layer in enumerate(q.main))
    out += [
        f"static const dnn_qlayer_t DNN_CPG_ROBOT[DNN_CPG_N_ROBOT_LAYERS] PROGMEM = {{\n    {robot}}};",
        f"static const dnn_qlayer_t DNN_CPG_MAIN[DNN_CPG_N_MAIN_LAYERS] PROGMEM = {{\n    {main}}};",
        "/* First complex layer: its bias is added per command (with the motion embedding's term). */",
        f"static const dnn_qlayer_t DNN_CPG_C1 PROGMEM = {desc('C1', q.c1, bias=False)};",
        f"static const dnn_qlayer_t DNN_CPG_C1M PROGMEM = {desc('C1M', q.c1m)};",
    ]
    if g.action_center is not None:
        out.append(f"static const int16_t DNN_CPG_ACTION_CENTER_Q[{len(g.action_center)}] PROGMEM = "
                   f"{{{_ints(np.rint(g.action_center * ANGLE_SCALE))}}};")  # fmt: skip
        out.append(f"static const int16_t DNN_CPG_ACTION_HALF_Q[{len(g.action_half)}] PROGMEM = "
                   f"{{{_ints(np.rint(g.action_half * ANGLE_SCALE))}}};")  # fmt: skip
    out += ["", "#endif", ""]
    return "\n".join(out)


def weight_bytes(q: QModel, g: CGraph, bits: int) -> int:
    """Flash bytes of the model's tables (fixed-point weights, biases, formats, float motion encoder)."""
    layers = [*q.robot, q.c1, q.c1m, *q.main]
    n = sum(layer.w.size * bits // 8 + (0 if layer.b is None else 4 * layer.b.size) + layer.facc.size
            for layer in layers)  # fmt: skip
    return n + sum(4 * (layer.w.size + layer.b.size) for layer in g.motion_layers) + 2 * 2 * 257


def write_c_export(core: nn.Module, out_dir: str | Path, calibration: tuple[np.ndarray, np.ndarray],
                   obs_layout: Sequence[dict[str, Any]], cmd_layout: Sequence[dict[str, Any]],
                   weight_bits: int = 8, info: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """Write the runtime and ``dnn_cpg_model.h`` for ``core`` into ``out_dir``; returns the folder.

    ``calibration``: (observations [N, D], commands [N, M]) the activation formats are sized on (a
    closed-loop rollout of the policy). The fixed-point weights must sit in the first 64 KiB of the
    AVR's flash (read with LPM): ``ValueError`` when they cannot.
    """
    g = extract(core)
    q = calibrate_and_quantize(g, *calibration, bits=weight_bits)
    nbytes = weight_bytes(q, g, weight_bits)
    if nbytes > 60_000:
        raise ValueError(f"the model's tables take {nbytes} bytes of flash; the AVR runtime reads them with LPM "
                         "from the first 64 KiB: use weight_bits=8 or a smaller core")  # fmt: skip
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for name in RUNTIME_FILES:
        shutil.copyfile(RUNTIME_DIR / name, out / name)
    meta = {"weight_bits": weight_bits, "table_bytes": nbytes, **(info or {})}
    (out / MODEL_HEADER).write_text(render_header(g, q, obs_layout, cmd_layout, weight_bits, meta))
    return out


# -- the host build ------------------------------------------------------------------------------------
class HostPolicy:
    """The generated C compiled for the host, through ctypes: ``reset()``, ``step(obs, cmd) -> rad``."""

    def __init__(self, library: Path, obs_dim: int, cmd_dim: int, action_dim: int) -> None:
        import ctypes

        self._ct = ctypes
        self.lib = ctypes.CDLL(str(library))
        self.lib.dnn_cpg_sizeof.restype = ctypes.c_uint16
        self.obs_dim, self.cmd_dim, self.action_dim = obs_dim, cmd_dim, action_dim
        self._state = ctypes.create_string_buffer(int(self.lib.dnn_cpg_sizeof()))
        self._obs = (ctypes.c_float * obs_dim)()
        self._cmd = (ctypes.c_float * cmd_dim)()
        self._out = (ctypes.c_int16 * action_dim)()
        self.reset()

    def reset(self) -> None:
        self._ct.memset(self._state, 0, len(self._state))
        self.lib.dnn_cpg_reset(self._state)

    def step_q(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets in 1e-4 rad counts (int16), as the firmware produces them."""
        obs, cmd = np.asarray(obs, np.float32).reshape(-1), np.asarray(cmd, np.float32).reshape(-1)
        if obs.shape != (self.obs_dim,) or cmd.shape != (self.cmd_dim,):
            raise ValueError(f"expected observation ({self.obs_dim},) and command ({self.cmd_dim},), "
                             f"got {obs.shape}, {cmd.shape}")  # fmt: skip
        self._obs[:] = obs.tolist()
        self._cmd[:] = cmd.tolist()
        self.lib.dnn_cpg_set_command(self._state, self._cmd)
        self.lib.dnn_cpg_step(self._state, self._obs, self._out)
        return np.frombuffer(self._out, dtype=np.int16).copy()

    def step(self, obs: np.ndarray, cmd: np.ndarray) -> np.ndarray:
        """Joint targets (rad, float64)."""
        return self.step_q(obs, cmd).astype(np.float64) / ANGLE_SCALE


def build_host(export_dir: str | Path, out: str | Path | None = None, cc: str | None = None) -> Path:
    """Compile the export folder into a shared library for ``HostPolicy`` (needs a C compiler)."""
    src = Path(export_dir)
    cc = cc or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise FileNotFoundError("no host C compiler (cc/gcc) to build the C export")
    lib = Path(out) if out else src / "libdnn_cpg.so"
    cmd = [cc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC", "-ffp-contract=off",
           str(src / "dnn_cpg.c"), "-o", str(lib), "-lm"]  # fmt: skip
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    return lib


def load_host_policy(export_dir: str | Path) -> HostPolicy:
    """Build (into the folder) and load the host library of a C export."""
    header = (Path(export_dir) / MODEL_HEADER).read_text()

    def define(name: str) -> int:
        for line in header.splitlines():
            if line.startswith(f"#define {name} "):
                return int(line.split()[2])
        raise ValueError(f"{export_dir}/{MODEL_HEADER} lacks {name}")

    lib = build_host(export_dir)
    return HostPolicy(lib, define("DNN_CPG_OBS_DIM"), define("DNN_CPG_MOTION_DIM"), define("DNN_CPG_ACTION_DIM"))


# -- the AVR build and its cycle-accurate simulation ------------------------------------------------------
AVR_MCU = "atmega2560"
AVR_F_CPU = 16_000_000
AVR_CFLAGS: tuple[str, ...] = ("-mmcu=atmega2560", f"-DF_CPU={AVR_F_CPU}UL", "-O2", "-std=gnu99", "-Wall", "-Wextra",
                               "-Werror")  # fmt: skip
_SIZE_MAIN = """/* Policy-only program: what the policy costs in flash and static RAM. */
#include "dnn_cpg.h"
static dnn_cpg_t policy;
static volatile float in_obs[DNN_CPG_OBS_DIM], in_cmd[DNN_CPG_MOTION_DIM];
volatile int16_t out_target[DNN_CPG_ACTION_DIM];
int main(void) {
    float obs[DNN_CPG_OBS_DIM], cmd[DNN_CPG_MOTION_DIM];
    int16_t t[DNN_CPG_ACTION_DIM];
    for (uint8_t j = 0; j < DNN_CPG_OBS_DIM; ++j) obs[j] = in_obs[j];
    for (uint8_t j = 0; j < DNN_CPG_MOTION_DIM; ++j) cmd[j] = in_cmd[j];
    dnn_cpg_reset(&policy);
    dnn_cpg_set_command(&policy, cmd);
    dnn_cpg_step(&policy, obs, t);
    for (uint8_t j = 0; j < DNN_CPG_ACTION_DIM; ++j) out_target[j] = t[j];
    return 0;
}
"""


def render_sim_inputs(obs: np.ndarray, cmd: np.ndarray, reset: np.ndarray) -> str:
    """``sim_inputs.h``: recorded observations, commands and episode starts for ``sim_main.c``."""
    obs, cmd = np.asarray(obs, np.float32), np.asarray(cmd, np.float32)
    n = len(obs)
    rows_o = ",\n    ".join("{" + _floats(o, 1000) + "}" for o in obs)
    rows_c = ",\n    ".join("{" + _floats(c, 1000) + "}" for c in cmd)
    return (f"/* Generated by meped_rl/export/c_export.py: recorded inputs of the simavr harness. */\n"
            f"#include <avr/pgmspace.h>\n#define SIM_STEPS {n}\n"
            f"static const float SIM_OBS[{n}][{obs.shape[1]}] PROGMEM = {{\n    {rows_o}}};\n"
            f"static const float SIM_CMD[{n}][{cmd.shape[1]}] PROGMEM = {{\n    {rows_c}}};\n"
            f"static const uint8_t SIM_RESET[{n}] PROGMEM = "
            f"{{{_ints(np.asarray(reset, bool).astype(int), 40)}}};\n")  # fmt: skip


def avr_toolchain_missing() -> str | None:
    """Why the AVR build or its simulation cannot run here (None when avr-gcc, avr-size, simavr exist)."""
    missing = [t for t in ("avr-gcc", "avr-size", "avr-nm", "simavr") if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not installed (Debian: apt-get install gcc-avr avr-libc binutils-avr simavr)"
    return None


def _avr_sizes(elf: Path) -> dict[str, int]:
    text, data, bss = subprocess.run(["avr-size", str(elf)], check=True, capture_output=True, text=True
                                     ).stdout.splitlines()[1].split()[:3]  # fmt: skip
    return {"text": int(text), "data": int(data), "bss": int(bss)}


def _check_low_flash(elf: Path) -> None:
    """The fixed-point tables are read with LPM (first 64 KiB of flash): check where they landed."""
    syms = subprocess.run(["avr-nm", "-S", str(elf)], check=True, capture_output=True, text=True).stdout
    for line in syms.splitlines():
        parts = line.split()
        if len(parts) == 4 and parts[3].startswith("DNN_CPG_") and int(parts[0], 16) + int(parts[1], 16) > 0x10000:
            raise ValueError(f"{elf}: {parts[3]} lies beyond the first 64 KiB of flash, where LPM cannot read it")


@dataclass
class SimResult:
    """A simavr run of the harness: per-step cycles and targets, the peak stack, the sizes."""

    command_cycles: np.ndarray  # [N] dnn_cpg_set_command (the motion encoder when the command changed)
    step_cycles: np.ndarray  # [N] dnn_cpg_step
    targets_q: np.ndarray  # [N, A] joint targets, 1e-4 rad
    stack_bytes: int  # peak stack depth over the run (painted RAM)
    state_bytes: int
    policy_sizes: dict[str, int]  # avr-size of the policy-only program (text, data, bss)


def simulate_avr(export_dir: str | Path, obs: np.ndarray, cmd: np.ndarray, reset: np.ndarray,
                 work_dir: str | Path | None = None, timeout_s: float = 120.0) -> SimResult:  # fmt: skip
    """Build the C export for the ATmega2560 and run it in simavr (16 MHz) on recorded inputs."""
    why = avr_toolchain_missing()
    if why:
        raise FileNotFoundError(why)
    src = Path(export_dir)
    work = Path(work_dir) if work_dir else src / "avr"
    work.mkdir(parents=True, exist_ok=True)
    (work / "sim_inputs.h").write_text(render_sim_inputs(obs, cmd, reset))
    (work / "size_main.c").write_text(_SIZE_MAIN)
    shutil.copyfile(RUNTIME_DIR / "sim_main.c", work / "sim_main.c")
    inc = [f"-I{src}", f"-I{work}"]
    sim_elf, size_elf = work / "sim.elf", work / "policy.elf"
    for elf, main in ((sim_elf, work / "sim_main.c"), (size_elf, work / "size_main.c")):
        cmd_line = ["avr-gcc", *AVR_CFLAGS, *inc, str(main), str(src / "dnn_cpg.c"), "-o", str(elf), "-lm"]
        res = subprocess.run(cmd_line, capture_output=True, text=True)
        if res.returncode:
            raise RuntimeError(f"avr-gcc failed on {main.name}:\n{res.stderr[-2000:]}")
    _check_low_flash(sim_elf)
    run = subprocess.run(["simavr", "-m", AVR_MCU, "-f", str(AVR_F_CPU), str(sim_elf)], capture_output=True,
                         text=True, timeout=timeout_s, errors="replace")  # fmt: skip
    text = re.sub(r"\x1b\[[0-9;]*m", "", run.stdout + run.stderr)
    steps = [list(map(int, m.group(1).split())) for m in re.finditer(r"^S ([-\d ]+?)\.?$", text, re.M)]
    stack = re.search(r"^STACK (\d+)", text, re.M)
    state = re.search(r"^STATE (\d+)", text, re.M)
    if len(steps) != len(obs) or stack is None or state is None:
        raise RuntimeError(f"simavr output incomplete ({len(steps)} of {len(obs)} steps):\n{text[-2000:]}")
    arr = np.asarray(steps, dtype=np.int64)
    return SimResult(arr[:, 1], arr[:, 2], arr[:, 3:].astype(np.int16), int(stack.group(1)), int(state.group(1)),
                     _avr_sizes(size_elf))  # fmt: skip
