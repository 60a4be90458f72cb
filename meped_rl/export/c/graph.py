"""Reading a DNN-CPG core into what the C code computes, and its float64 evaluation (SPEC §2)."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn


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


def mlp_forward(layers: list[Dense], x: np.ndarray, trace: list[np.ndarray] | None = None) -> np.ndarray:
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
    remb = mlp_forward(g.robot_layers, obs / g.robot_scale)
    ours = readout_forward(g, z, np.concatenate([memb, remb], axis=-1))
    with torch.no_grad():
        ref = core(torch.as_tensor(cmd, dtype=torch.float32), torch.as_tensor(obs, dtype=torch.float32),
                   torch.zeros(samples, n, 2))[0].double().numpy()  # fmt: skip
    err = float(np.abs(ours - ref).max())
    if not err < 1e-4:
        raise ValueError(f"the C export's reading of the core does not reproduce core.forward (max diff {err:.3g})")
