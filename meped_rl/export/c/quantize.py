"""Fixed-point formats and layers of the C export (see the package docstring)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from meped_rl.export.c.graph import CGraph, mlp_forward, motion_forward

CALIBRATION_MARGIN = 2.0  # activation formats hold twice the largest magnitude of the calibration set
WEIGHT_BITS: tuple[int, ...] = (8, 16)
ANGLE_SCALE = 10_000  # 1e-4 rad counts, as meped_rl.bridge.protocol.ANGLE_SCALE
LUT_STEP = 1.0 / 32.0  # tanh / expm1 tables: 257 entries on [0, 8]
_ACC_LIMIT = 0.9 * 2.0**31
PHASE_POINTS = 128  # phases of the harmonics' table over one turn
PHASE_WEIGHT_FRAC = 13  # the interpolation weights times the radius, in Q13 (|w r| < 1.25 sqrt(mu_max) < 4)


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
    bits: int  # weight width: 8 or 16
    low_products: bool = True  # int16: False leaves the low x low byte products out (the runtime's DNN_W16_HI)


def quantize_layer(w: np.ndarray, b: np.ndarray | None, in_frac: np.ndarray, bits: int, act: str,
                   out_frac: int = 0, in_max: float = 32768.0, extra: np.ndarray | None = None,
                   facc: np.ndarray | None = None) -> QLayer:  # fmt: skip
    """int weights per row scaled by 2^facc (the largest at full width), for integer inputs
    x_q = x 2^in_frac, |x_q| <= in_max; the accumulator stays below 2^31 for any such input, with
    ``extra`` (per row, real units: the largest magnitude of terms added to it elsewhere). ``facc``:
    the rows' scales given (at most what this would choose)."""
    v = w * np.exp2(-np.asarray(in_frac, dtype=np.float64))[None, :]
    qmax = 2 ** (bits - 1) - 1
    rows = v.shape[0]
    given, facc = facc, np.zeros(rows, dtype=np.int64)
    for i in range(rows):
        m = float(np.abs(v[i]).max())
        f = 30 if m == 0 else math.floor(math.log2(qmax / m))
        l1 = float(np.abs(v[i]).sum()) * in_max + (abs(float(b[i])) if b is not None else 0.0)
        l1 += float(extra[i]) if extra is not None else 0.0
        if l1 > 0:
            f = min(f, math.floor(math.log2(_ACC_LIMIT / l1)))
        facc[i] = max(-8, min(f, 30))
    if given is not None:
        if np.any(np.asarray(given) > facc):
            raise ValueError("given row scales exceed what the weights' width and the accumulator allow")
        facc = np.asarray(given, dtype=np.int64).copy()
    wq = np.clip(np.rint(v * np.exp2(facc)[:, None]), -qmax, qmax).astype(np.int64)
    bq = None if b is None else np.clip(np.rint(b * np.exp2(facc)), -(2**31) + 1, 2**31 - 1).astype(np.int64)
    return QLayer(wq, bq, facc, act, out_frac, bits)


KERNEL_ROWS = 4  # the runtime's multiply-accumulate kernels take four rows at a time


def kernel_tables(layer: QLayer) -> np.ndarray:
    """Flash bytes of a layer for the runtime's kernels (``dnn_cpg.c``).

    Rows are padded with zero rows to a multiple of ``KERNEL_ROWS``; each group of four is its four
    32-bit biases (little-endian), then its weights column by column (w0[j], w1[j], w2[j], w3[j];
    int16 weights low byte first). Weights are offset
    binary, ``W' = W + 2^(bits-1)``, and the kernels multiply them with ``x' = x + 2^15``, so the bias
    carries the row's offset terms, ``-2^15 sum_j W'_j + n 2^(bits+14)``, modulo 2^32 (the input's
    term, ``-2^(bits-1) sum_j x'_j``, is added per layer at run time). Without ``low_products`` the
    int16 kernel leaves out the low-byte x low-byte products (a third fewer multiplies): their mean
    over a uniform low byte, ``127.5 sum_j lo(W'_j)``, is in the bias; what is left is below one
    low-byte step of the input times the row's low bytes.
    """
    rows, cols = layer.w.shape
    pad = -rows % KERNEL_ROWS
    w = np.vstack([layer.w.astype(np.int64), np.zeros((pad, cols), np.int64)])
    b = np.zeros(rows + pad, np.int64)
    if layer.b is not None:
        b[:rows] = layer.b
    wo = w + (1 << (layer.bits - 1))
    const = -32768 * wo.sum(1) + cols * (1 << (layer.bits + 14))
    groups = wo.reshape(-1, KERNEL_ROWS, cols).transpose(0, 2, 1)  # [group, column, row]
    if layer.bits == 8:
        data = groups.reshape(-1)
    else:
        lo, hi = groups & 0xFF, groups >> 8
        data = np.stack([lo, hi], axis=-1).reshape(-1)
        if not layer.low_products:
            const = const + np.rint(127.5 * (wo & 0xFF).sum(1)).astype(np.int64)
    bias = ((b + const) % 2**32).astype("<u4").view(np.uint8).reshape(-1, KERNEL_ROWS * 4)
    return np.concatenate([bias, data.reshape(len(bias), -1)], axis=1).reshape(-1).astype(np.uint8)


def lut_table_q14(fn) -> np.ndarray:
    x = np.arange(257) * LUT_STEP
    return np.rint(fn(x) * 16384.0).astype(np.int64)


@dataclass
class QModel:
    """The fixed-point part, ready to render."""

    robot_in_frac: np.ndarray
    robot: list[QLayer]
    memb_frac: int
    phase: np.ndarray  # first complex layer, its harmonics' term at unit radius over the phase (phase_table)
    phase_shift: int
    c1_bias: np.ndarray  # its bias, int32 in the robot-embedding part's row formats
    c1r: QLayer  # its robot-embedding columns (TANH, in the step; the other terms are added in its formats)
    c1m: QLayer  # its motion-embedding columns (RAW, once per command)
    main: list[QLayer]


def calibrate_and_quantize(g: CGraph, obs: np.ndarray, cmd: np.ndarray, bits: int = 8, output_bits: int = 16,
                           cpg_bits: int = 16, margin: float = CALIBRATION_MARGIN,
                           memb_frac: int | None = None, phase_points: int = PHASE_POINTS) -> QModel:  # fmt: skip
    """Formats from the calibration inputs ``obs [N, D]``, ``cmd [N, M]`` and the quantised layers:
    ``bits`` wide weights in the robot-state encoder and the first complex layer's robot-embedding
    part, ``output_bits`` in the last layer, ``cpg_bits`` in the first complex layer's harmonics and
    motion-embedding parts (the harmonics' part every step, the motion part once per command);
    ``memb_frac``: the motion embedding's fractional bits (default: from the calibration commands; the
    export takes its motion table's, ``table.build_table``); ``phase_points``: the harmonics' phase table's
    (:func:`phase_table`). Chosen by measurement on a pre-trained core's rollout: int8 weights in the motion
    part moved the host build's targets from the tabulated core's by 0.005 rad (int16: 0.0014), in the last
    layer by 0.016 (``benchmarks/firmware_sim.py``); in the robot-state encoder and the robot part 0.0001
    (float64 emulation against the float graph)."""
    if phase_points < 4 or phase_points > 256 or phase_points & (phase_points - 1):
        raise ValueError(f"phase_points must be a power of two in 4..256, got {phase_points}")
    for name, value in (("weight_bits", bits), ("output_weight_bits", output_bits), ("cpg_weight_bits", cpg_bits)):
        if value not in WEIGHT_BITS:
            raise ValueError(f"{name} must be one of {WEIGHT_BITS}, got {value}")
    obs, cmd = np.atleast_2d(np.asarray(obs, np.float64)), np.atleast_2d(np.asarray(cmd, np.float64))
    if not (np.isfinite(obs).all() and np.isfinite(cmd).all()) or len(obs) == 0:
        raise ValueError("calibration observations and commands must be finite and non-empty")
    u = obs / g.robot_scale
    in_frac = np.array([_frac_for(margin * float(np.abs(u[:, j]).max())) for j in range(u.shape[1])])
    trace: list[np.ndarray] = []
    mlp_forward(g.robot_layers, u, trace)
    _, mu, memb = motion_forward(g, cmd)
    remb_frac = _frac_for(margin * float(np.abs(trace[-1]).max()))
    if memb_frac is None:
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
    z_max = math.sqrt(g.mu_range[1])  # the harmonics' radius bound
    w_m, b1 = block[:, cols_memb], np.concatenate([br, bi])
    w_z = block[:, np.concatenate([cols_zr, cols_zi])]
    others = np.abs(w_z).sum(1) * z_max + np.abs(w_m).sum(1) * 32768.0 * 2.0**-memb_frac + np.abs(b1)
    c1r = quantize_layer(block[:, cols_remb], None, np.full(len(cols_remb), remb_frac), bits, "TANH", extra=others)
    c1m = quantize_layer(w_m, None, np.full(em, memb_frac), cpg_bits, "RAW")
    c1m.low_products = False  # a third fewer multiplies; once per command
    phase, phase_shift = phase_table(g, c1r.facc, phase_points)
    c1_bias = np.rint(b1 * np.exp2(c1r.facc)).astype(np.int64)
    main = []
    for i, (wr, wi, br, bi) in enumerate(g.complex_layers[1:], start=1):
        if i < len(g.complex_layers) - 1:
            main.append(quantize_layer(np.block([[wr, -wi], [wi, wr]]), np.concatenate([br, bi]),
                                       np.full(2 * wr.shape[1], 14), bits, "TANH", in_max=16384.0))  # fmt: skip
            continue
        w, b = np.concatenate([wr, -wi], axis=1), br
        if g.action_center is not None:  # squash folded in: tanh((r - c) / h)
            w, b = w / g.action_half[:, None], (b - g.action_center) / g.action_half
            main.append(quantize_layer(w, b, np.full(w.shape[1], 14), output_bits, "TANH", in_max=16384.0))
        else:  # raw real part, straight in 1e-4 rad counts
            main.append(quantize_layer(w * ANGLE_SCALE, b * ANGLE_SCALE, np.full(w.shape[1], 14), output_bits,
                                       "LINEAR", 0, in_max=16384.0))  # fmt: skip
    del mu
    return QModel(in_frac, robot, memb_frac, phase, phase_shift, c1_bias, c1r, c1m, main)




def phase_table(g: CGraph, row_facc: np.ndarray, points: int = PHASE_POINTS) -> tuple[np.ndarray, int]:
    """The first complex layer's harmonics term at unit radius, ``G(phi)`` (real rows, then imaginary), sampled at
    ``points`` phases over one turn, and the right shift of the runtime's product.

    Every harmonic has the same radius r and the k-th the phase k phi, so the term is ``r G(phi)``, ``G`` a
    trigonometric polynomial of the first complex layer's harmonic weights. The runtime interpolates ``G``
    between the samples with a Catmull-Rom cubic whose four weights it multiplies by the radius once a step
    (``PHASE_WEIGHT_FRAC`` fractional bits): four multiply-adds a row instead of the 2 ``n`` of the complex
    product. Returns ``(table, shift)``: ``table [rows, points + 3]`` int16, row i's samples at phases
    ``2 pi (m - 1) / points`` (m = 0 .. points + 2: one before the turn, two after, so that every cell has its
    four) in ``2^(row_facc[i] + shift - PHASE_WEIGHT_FRAC)``; ``shift`` the same for every row, as large as the
    samples' int16 range allows, so that ``(sum_k w_k r G_k) >> shift`` lands in ``row_facc``."""
    wr, wi, _, _ = g.complex_layers[0]
    n = g.num_oscillators
    phi = 2.0 * np.pi * (np.arange(points + 3) - 1) / points
    k = np.arange(1, n + 1)
    c, s = np.cos(np.outer(k, phi)), np.sin(np.outer(k, phi))  # [n, P]
    table = np.concatenate([wr[:, :n] @ c - wi[:, :n] @ s, wi[:, :n] @ c + wr[:, :n] @ s], axis=0)
    own = np.array([_frac_for(float(np.abs(row).max()), cap=30) for row in table])
    shift = int(np.min(own + PHASE_WEIGHT_FRAC - np.asarray(row_facc)))
    if shift < 0:
        raise ValueError(f"the harmonics' term does not fit the first complex layer's row formats (shift {shift})")
    frac = np.asarray(row_facc) + shift - PHASE_WEIGHT_FRAC
    return np.clip(np.rint(table * np.exp2(frac)[:, None]), -32768, 32767).astype(np.int64), shift
