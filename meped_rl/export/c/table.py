"""The C export's motion encoder: its outputs tabulated over the command box and interpolated.

The runtime (``dnn_cpg.c``) does not run the float motion encoder; it reads ``omega0``, ``mu`` and the motion
embedding of a command from a table of their values on a grid over the command box (the export's command
limits, or without them the calibration commands' range), multilinear between the grid's nodes, so that a new
command changes the joint targets at the next step. :class:`MotionTable` is that table and :meth:`MotionTable.encode`
the specification of the interpolation, in the runtime's own arithmetic (float32 weights, ``omega0`` and ``mu`` in
float32, the embedding in int16 counts of ``2^-memb_frac`` with Q15 corner weights); :func:`tabulated_core` is the
torch core with its motion encoder replaced by it, the reference the C policy is validated against.

**[choose]** a table, measured against the alternatives (``benchmarks/firmware_sim.py``, the pre-trained default
core): the float encoder (5 376 multiply-adds of ~270 cycles on the ATmega2560) takes ~90 ms, in fixed point
~9 ms (int16 weights) on top of a step that already takes ~15.6 ms of the 20 ms period; the table costs one
interpolation and the embedding's term of the first complex layer (~3.4 ms) in the step a command changes.
What it costs in accuracy: the pre-trained encoder is steep in ``v_forward`` at low speed (``omega0`` rises from
4.5 to 9 rad/s between 0 and 0.05 m/s), so the interpolated ``omega0`` is off by up to a few hundredths of a
rad/s between nodes, and the gait's phase drifts from the float encoder's by that times the time a command is
held (docs/RESULTS.md has the measured figures). The nodes of each axis are placed where the encoder bends
(:func:`axis_nodes`).

Flash layout (``render``): the nodes of every axis (float32, ``DNN_CPG_GRID_NODES``), and per grid point, in
row-major order over the axes (the last axis fastest), ``omega0`` and ``mu`` (float32) and the embedding (int16),
in a section placed after the code (``DNN_PGM_FAR``, read with ELPM: the table may lie beyond the first 64 KiB).
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from meped_rl.export.c.graph import CGraph, motion_forward
from meped_rl.export.c.quantize import _frac_for

TABLE_POINTS = 1089  # the default grid's size: 33 x 33 for a two-number command (40 bytes a point, 43.6 kB)
MAX_NODES = 65  # nodes on one axis at most (a one-number command)
CURVATURE_SHARE = 0.75  # share of each axis's nodes placed by the encoder's curvature (the rest uniformly)
_F32 = np.float32


@dataclass
class MotionTable:
    """The motion encoder's outputs on a grid (module docstring).

    Attributes:
        nodes: per command value, its nodes (float32, increasing; one node: that value is not interpolated).
        omega: ``[P]`` omega0 (rad/s, float32) at each grid point, row-major over the axes (the last fastest).
        mu: ``[P]`` mu (float32).
        memb_q: ``[P, E]`` the motion embedding in int16 counts of ``2^-memb_frac``.
        memb_frac: fractional bits of ``memb_q``.
    """

    nodes: list[np.ndarray]
    omega: np.ndarray
    mu: np.ndarray
    memb_q: np.ndarray
    memb_frac: int

    @property
    def counts(self) -> list[int]:
        return [len(n) for n in self.nodes]

    @property
    def strides(self) -> list[int]:
        out, s = [], 1
        for n in reversed(self.counts):
            out.append(s)
            s *= n
        return out[::-1]

    @property
    def points(self) -> int:
        return int(np.prod(self.counts))

    def flash_bytes(self) -> int:
        """Bytes of flash the table takes: nodes, omega0 and mu, embedding."""
        return 4 * sum(self.counts) + self.points * (8 + 2 * self.memb_q.shape[1])

    def encode(self, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(omega0 [N], mu [N], embedding [N, E])`` of the commands ``cmd [N, M]`` as the runtime computes them
        (float32 ``omega0`` and ``mu``, the embedding as its int16 counts over ``2^memb_frac``). Each command
        value is clamped to its axis's nodes; on an axis of n >= 2 nodes the cell is the last ``i <= n - 2`` with
        ``nodes[i] <= x`` and the weight ``f = (x - nodes[i]) / (nodes[i + 1] - nodes[i])``; the corners in binary
        order (axis 0 the lowest bit), each weighted by the product over the axes, in axis order, of ``f`` or
        ``1 - f``; the embedding accumulates ``round(w 2^15) memb_q`` in 32 bits and is rounded half up by 2^15."""
        x = np.atleast_2d(np.asarray(cmd, dtype=_F32))
        n_cmd, m = x.shape
        if m != len(self.nodes):
            raise ValueError(f"the table is over {len(self.nodes)} command values, got commands of {m}")
        base = np.zeros(n_cmd, dtype=np.int64)
        frac = []
        for d, (nodes, stride) in enumerate(zip(self.nodes, self.strides, strict=True)):
            if len(nodes) == 1:
                frac.append(None)
                continue
            v = np.minimum(np.maximum(x[:, d], nodes[0]), nodes[-1]).astype(_F32)
            i = (v[:, None] >= nodes[None, 1:-1]).sum(1)
            f = ((v - nodes[i]) / (nodes[i + 1] - nodes[i])).astype(_F32)
            frac.append(f)
            base += i * stride
        omega, mu = np.zeros(n_cmd, _F32), np.zeros(n_cmd, _F32)
        acc = np.zeros((n_cmd, self.memb_q.shape[1]), np.int64)
        for corner in range(1 << m):
            if any((corner >> d) & 1 and frac[d] is None for d in range(m)):
                continue
            w, idx = np.ones(n_cmd, _F32), base.copy()
            for d in range(m):
                if frac[d] is None:
                    continue
                if (corner >> d) & 1:
                    w = (w * frac[d]).astype(_F32)
                    idx += self.strides[d]
                else:
                    w = (w * (_F32(1.0) - frac[d])).astype(_F32)
            omega = (omega + w * self.omega[idx]).astype(_F32)
            mu = (mu + w * self.mu[idx]).astype(_F32)
            wq = (w * _F32(32768.0) + _F32(0.5)).astype(np.int64)
            acc += wq[:, None] * self.memb_q[idx].astype(np.int64)
        memb = np.clip((acc + 16384) >> 15, -32768, 32767)
        return omega, mu, memb / 2.0**self.memb_frac


def command_box(command_limits: np.ndarray | None, calibration_cmd: np.ndarray) -> np.ndarray:
    """``[M, 2]`` the box the table spans: ``command_limits`` when given, else the calibration commands' range."""
    if command_limits is not None:
        return np.asarray(command_limits, dtype=np.float64).reshape(-1, 2)
    c = np.atleast_2d(np.asarray(calibration_cmd, dtype=np.float64))
    return np.stack([c.min(0), c.max(0)], axis=1)


def default_counts(box: np.ndarray) -> list[int]:
    """Nodes per axis: one on an axis of zero width, else about ``TABLE_POINTS`` points over the others (at most
    ``MAX_NODES`` on one axis, at least 2)."""
    wide = [float(hi) > float(lo) for lo, hi in box]
    k = sum(wide)
    n = max(2, min(MAX_NODES, math.floor(TABLE_POINTS ** (1.0 / k) + 1e-9))) if k else 1
    return [n if w else 1 for w in wide]


def _outputs(g: CGraph, cmd: np.ndarray) -> np.ndarray:
    omega, mu, memb = motion_forward(g, cmd)
    return np.concatenate([omega[:, None], mu[:, None], memb], axis=1)


def axis_nodes(g: CGraph, box: np.ndarray, axis: int, n: int, seed: int = 0) -> np.ndarray:
    """``n`` nodes on ``axis`` of ``box`` (float32, the box's ends included): ``CURVATURE_SHARE`` of them by the
    encoder's curvature along the axis (node density proportional to the square root of the largest second
    derivative of any output, each output scaled by its range, over samples of the other axes: where linear
    interpolation errs most), the rest uniformly."""
    lo, hi = float(box[axis, 0]), float(box[axis, 1])
    if n == 1 or not hi > lo:
        return np.array([lo], dtype=_F32)
    fine = np.linspace(lo, hi, 8 * (n - 1) + 1)
    others = [np.linspace(b[0], b[1], 9) if b[1] > b[0] else np.array([b[0]]) for j, b in enumerate(box) if j != axis]
    combos = np.array(list(itertools.product(*others)) or [()], dtype=np.float64).reshape(-1, len(box) - 1)
    if len(combos) > 81:
        combos = combos[np.random.default_rng(seed).choice(len(combos), 81, replace=False)]
    cmd = np.empty((len(combos), len(fine), len(box)))
    cmd[..., axis] = fine
    cmd[..., [j for j in range(len(box)) if j != axis]] = combos[:, None, :]
    y = _outputs(g, cmd.reshape(-1, len(box))).reshape(len(combos), len(fine), -1)
    y = y / (np.ptp(y.reshape(-1, y.shape[-1]), axis=0) + 1e-12)
    h = fine[1] - fine[0]
    kappa = np.abs(y[:, 2:] - 2 * y[:, 1:-1] + y[:, :-2]).max(axis=(0, 2)) / h**2
    kappa = np.sqrt(np.concatenate([kappa[:1], kappa, kappa[-1:]]))
    total = np.trapezoid(kappa, fine)
    density = np.full_like(fine, 1.0 / (hi - lo))
    if total > 0:
        density = (1 - CURVATURE_SHARE) * density + CURVATURE_SHARE * kappa / total
    cdf = np.concatenate([[0.0], np.cumsum(0.5 * (density[1:] + density[:-1]) * h)])
    nodes = np.interp(np.linspace(0.0, 1.0, n), cdf / cdf[-1], fine).astype(_F32)
    nodes[0], nodes[-1] = _F32(lo), _F32(hi)
    if not np.all(np.diff(nodes) > 0):  # float32 rounding merged two nodes: fall back to uniform ones
        nodes = np.linspace(lo, hi, n).astype(_F32)
    return nodes


def build_table(g: CGraph, box: np.ndarray, counts: Sequence[int] | None = None) -> MotionTable:
    """The table of ``g``'s motion encoder over ``box`` (``[M, 2]``) with ``counts`` nodes per axis (default
    :func:`default_counts`); ``ValueError`` for a box or counts the runtime cannot hold. The embedding's format
    holds the largest magnitude at the nodes (the interpolation never exceeds it)."""
    box = np.asarray(box, dtype=np.float64).reshape(-1, 2)
    if box.shape[0] != g.motion_layers[0].w.shape[1]:
        raise ValueError(f"the command box has {box.shape[0]} rows, the core reads {g.motion_layers[0].w.shape[1]} "
                         "command values")  # fmt: skip
    if not (np.all(np.isfinite(box)) and np.all(box[:, 0] <= box[:, 1])):
        raise ValueError(f"the command box must be finite with low <= high, got {box.tolist()}")
    counts = list(default_counts(box) if counts is None else counts)
    if len(counts) != len(box) or any(int(c) != c or not 1 <= c <= 255 for c in counts):
        raise ValueError(f"table nodes per axis must be {len(box)} integers in 1..255, got {counts}")
    counts = [int(c) if box[d, 1] > box[d, 0] else 1 for d, c in enumerate(counts)]
    if int(np.prod(counts)) > 65535:
        raise ValueError(f"a table of {counts} nodes has {int(np.prod(counts))} points; the runtime indexes 65535")
    nodes = [axis_nodes(g, box, d, n) for d, n in enumerate(counts)]
    grid = np.stack(np.meshgrid(*[v.astype(np.float64) for v in nodes], indexing="ij"), -1).reshape(-1, len(box))
    y = _outputs(g, grid)
    memb_frac = _frac_for(float(np.abs(y[:, 2:]).max()))
    memb_q = np.clip(np.rint(y[:, 2:] * 2.0**memb_frac), -32768, 32767).astype(np.int16)
    return MotionTable(nodes, y[:, 0].astype(_F32), y[:, 1].astype(_F32), memb_q, int(memb_frac))


def table_error(g: CGraph, table: MotionTable, samples: int = 200_000, seed: int = 0,
                inside: object = None) -> dict[str, float]:  # fmt: skip
    """Largest and mean difference of the table (:meth:`MotionTable.encode`) from the float64 encoder over its
    box: on a grid of 8 points per cell and axis for a command of up to two values, at ``samples`` uniform random
    commands otherwise. ``inside``: a function of the commands ``[N, M]`` giving the ones to count (the command
    envelope), or None for all. Keys ``omega0_max`` (rad/s), ``omega0_mean``, ``mu_max``, ``embedding_max``,
    ``embedding_mean``, ``points`` (commands compared)."""
    lo = np.array([n[0] for n in table.nodes], np.float64)
    hi = np.array([n[-1] for n in table.nodes], np.float64)
    if len(table.nodes) <= 2:
        axes = []
        for nodes in table.nodes:
            if len(nodes) == 1:
                axes.append(nodes.astype(np.float64))
            else:
                t = np.linspace(0.0, 1.0, 9)[:-1]
                axes.append(np.concatenate([a + (b - a) * t for a, b in zip(nodes[:-1], nodes[1:], strict=True)]
                                           + [nodes[-1:]]).astype(np.float64))  # fmt: skip
        cmd = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(table.nodes))
    else:
        cmd = lo + (hi - lo) * np.random.default_rng(seed).random((samples, len(table.nodes)))
    if inside is not None:
        cmd = cmd[np.asarray(inside(cmd), bool)]
    cmd = cmd.astype(_F32).astype(np.float64)  # the float32 commands the runtime is given
    ref = _outputs(g, cmd)
    omega, mu, memb = table.encode(cmd)
    e_o, e_m, e_e = np.abs(omega - ref[:, 0]), np.abs(mu - ref[:, 1]), np.abs(memb - ref[:, 2:])
    return {"omega0_max": float(e_o.max()), "omega0_mean": float(e_o.mean()), "mu_max": float(e_m.max()),
            "embedding_max": float(e_e.max()), "embedding_mean": float(e_e.mean()), "points": int(len(cmd))}


class TabulatedMotionEncoder(nn.Module):
    """A motion encoder ``command (..., M) -> (omega0 (..., 1), mu (..., 1), embedding (..., E))`` that reads
    :class:`MotionTable` as the C runtime does (:meth:`MotionTable.encode`); eager only (numpy inside)."""

    def __init__(self, table: MotionTable) -> None:
        super().__init__()
        self.table = table

    def forward(self, motion_state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        lead = motion_state.shape[:-1]
        omega, mu, memb = self.table.encode(motion_state.detach().reshape(-1, motion_state.shape[-1]).cpu().numpy())
        dtype = motion_state.dtype

        def back(a: np.ndarray, width: int) -> Tensor:
            return torch.as_tensor(np.asarray(a, np.float64).reshape(*lead, width), dtype=dtype)

        return back(omega, 1), back(mu, 1), back(memb, memb.shape[1])


def tabulated_core(core: nn.Module, table: MotionTable) -> nn.Module:
    """A copy of the DNN-CPG ``core`` whose motion encoder is ``table`` (:class:`TabulatedMotionEncoder`): what the
    C policy computes, up to its fixed-point arithmetic."""
    import copy

    out = copy.deepcopy(core).eval()
    out.motion_encoder = TabulatedMotionEncoder(table)
    return out


AVR_OBJECT_BYTES = 32767  # avr-gcc's largest object: the table is split into arrays of at most this size


def _chunks(name: str, data: np.ndarray, per_point: int, kind: str, fmt) -> tuple[list[str], list[str]]:
    """Arrays ``<name>0, <name>1, ...`` of at most :data:`AVR_OBJECT_BYTES` holding ``data`` (``[P, k]``, ``per_point``
    bytes a point), and the body of the accessor that returns grid point ``idx``'s far address."""
    step = AVR_OBJECT_BYTES // per_point
    arrays, body = [], []
    for k, at in enumerate(range(0, len(data), step)):
        part = data[at : at + step]
        arrays.append(f"static const {kind} {name}{k}[{part.size}] DNN_PGM_FAR = {{\n    {fmt(part)}}};")
        cond = f"if (idx < {at + len(part)}u) " if at + step < len(data) else ""
        body.append(f"    {cond}return DNN_FAR_ADDR({name}{k}) + {per_point}u * (uint32_t)(idx - {at}u);")
    return arrays, body


def render_table(table: MotionTable) -> list[str]:
    """The header lines of the table (``dnn_cpg_model.h``; see the module docstring): the nodes, the grid points'
    values in arrays of at most :data:`AVR_OBJECT_BYTES`, and ``dnn_cpg_omega_mu_at`` / ``dnn_cpg_memb_at``, the far
    address of a grid point's ``omega0, mu`` (two float32) and embedding (E int16)."""
    from meped_rl.export.c.render import c_floats, c_ints

    counts, strides = table.counts, table.strides
    at = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(int)
    om = np.stack([table.omega, table.mu], axis=1)
    om_arrays, om_body = _chunks("DNN_CPG_FAR_OMEGA_MU", om, 8, "float", c_floats)
    e = table.memb_q.shape[1]
    memb_arrays, memb_body = _chunks("DNN_CPG_FAR_MEMB", table.memb_q, 2 * e, "int16_t", c_ints)
    return [
        "/* The motion encoder's outputs on a grid over the command box (meped_rl/export/c/table.py): nodes per",
        " * command value, then per grid point (row-major, the last value fastest) omega0 and mu, and the motion",
        " * embedding in counts of 2^-DNN_CPG_MEMB_FRAC; multilinear between the nodes. */",
        f"#define DNN_CPG_TABLE_POINTS {table.points}",
        f"#define DNN_CPG_GRID_N_INIT {{{', '.join(map(str, counts))}}}",
        f"#define DNN_CPG_GRID_STRIDE_INIT {{{', '.join(map(str, strides))}}}",
        f"#define DNN_CPG_GRID_AT_INIT {{{', '.join(map(str, at))}}}",
        f"#define DNN_CPG_MEMB_FRAC {table.memb_frac}",
        f"static const float DNN_CPG_GRID_NODES[{sum(counts)}] PROGMEM = "
        f"{{\n    {c_floats(np.concatenate(table.nodes))}}};",
        *om_arrays,
        *memb_arrays,
        "static inline dnn_far_t dnn_cpg_omega_mu_at(uint16_t idx) {",
        *om_body,
        "}",
        "static inline dnn_far_t dnn_cpg_memb_at(uint16_t idx) {",
        *memb_body,
        "}",
    ]


def _array(header: str, name: str, source: str) -> list[str]:
    """The values of ``name`` (or of its parts ``name0, name1, ...``, in order) in the header."""
    found = re.findall(rf"\b{name}(\d*)\[\d+\] (?:PROGMEM|DNN_PGM_FAR) = \{{([^}}]*)\}};", header)
    if not found or [k for k, _ in found] not in ([""], [str(i) for i in range(len(found))]):
        raise ValueError(f"{source}: no {name} table")
    return [v.strip() for _, body in found for v in body.split(",") if v.strip()]


def parse_table(header: str, source: str = "dnn_cpg_model.h") -> MotionTable:
    """The :class:`MotionTable` a generated header holds (``ValueError`` naming ``source`` when it holds none)."""

    def ints(name: str) -> list[int]:
        m = re.search(rf"^#define {name} \{{([^}}]*)\}}$", header, re.M)
        if m is None:
            raise ValueError(f"{source} lacks {name}")
        return [int(v) for v in m.group(1).split(",")]

    counts = ints("DNN_CPG_GRID_N_INIT")
    frac = re.search(r"^#define DNN_CPG_MEMB_FRAC (\d+)$", header, re.M)
    if frac is None:
        raise ValueError(f"{source} lacks DNN_CPG_MEMB_FRAC")
    flat = np.array([float(v.removesuffix("f")) for v in _array(header, "DNN_CPG_GRID_NODES", source)], _F32)
    nodes = np.split(flat, np.cumsum(counts)[:-1])
    om = np.array([float(v.removesuffix("f")) for v in _array(header, "DNN_CPG_FAR_OMEGA_MU", source)], _F32)
    memb = np.array([int(v) for v in _array(header, "DNN_CPG_FAR_MEMB", source)], np.int16)
    points = int(np.prod(counts))
    if om.size != 2 * points or memb.size % points:
        raise ValueError(f"{source}: the motion table's sizes do not match its grid {counts}")
    return MotionTable(list(nodes), om[0::2].copy(), om[1::2].copy(), memb.reshape(points, -1), int(frac.group(1)))
