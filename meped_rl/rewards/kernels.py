"""Float64 NumPy kernels of the reward transforms' per-step work (SPEC §4–5, report eq. 4.1–4.37).

The transforms in :mod:`meped_rl.rewards.transforms` run every env step on a handful of small arrays,
where the cost is the number of array operations, not their size: the torch functions of
:mod:`meped_rl.rewards.zmp`, :mod:`meped_rl.rewards.stability` and :mod:`meped_rl.rewards.energy`
(the reference, checked against physics and MuJoCo in the tests) take ~600 small torch ops per step,
~2 ms whatever the batch. These kernels compute the same equations, in the same order of floating-point
operations up to the summation order of dot products, with the legs, the four plane normals and the two
quadrilateral splits stacked into single NumPy operations (~10x faster per step).
``tests/test_rewards_kernels.py`` checks that they agree with the reference functions to round-off.

Layout: component-major, ``[3, B]`` for B vectors (``[3, K, B]`` for K stacked ones, ``[2, ...]`` for
the 2-D support-plane coordinates (y, z)), so that a per-env scalar ``[B]`` broadcasts against a vector
without reshaping and a dot product is a sum over the first axis.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from meped_rl.kinematics.support import SUPPORT_DIAGONALS

_P1, _P2 = np.array([1, 2, 0]), np.array([2, 0, 1])
_DIAG = np.array(SUPPORT_DIAGONALS)  # [2 diagonals, (rear A, front B)]
_REAR_LEGS, _FRONT_LEGS = _DIAG[:, 0], _DIAG[:, 1]


_sum = np.add.reduce  # the ufunc method: ``ndarray.sum`` costs twice as much on arrays this small


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return _sum(u * v, 0)


def _norm(v: np.ndarray) -> np.ndarray:
    return np.sqrt(_sum(v * v, 0))


def _unit(v: np.ndarray, eps: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """``v / max(|v|, eps)`` and ``|v|`` (as :func:`meped_rl.rewards.zmp._unit`)."""
    norm = _norm(v)
    return v / np.maximum(norm, eps), norm


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[_P1] * v[_P2] - u[_P2] * v[_P1]


def _cross2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[0] * v[1] - u[1] * v[0]


def _clip01(x: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(x, 0.0), 1.0)


def heading(base_quat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos and sin ``[B]`` of the yaw of the body x axis, from ``base_quat [4, B]`` (w-first).

    The heading is the body x axis made horizontal, (cos, sin, 0), its left (−sin, cos, 0); the yaw is 0
    when the x axis points straight up or down (finite).
    """
    w, x, y, z = base_quat
    yaw = np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    return np.cos(yaw), np.sin(yaw)


def desired_velocity(command: np.ndarray, cos: np.ndarray, sin: np.ndarray) -> np.ndarray:
    """The command's body-frame desired velocity (rows 2:4 of ``command [4, B]``) in the world ``[3, B]``."""
    vx, vy = command[2], command[3]
    return np.array([vx * cos + vy * -sin, vx * sin + vy * cos, np.zeros_like(vx)])


def select_support(contact: np.ndarray, current: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`meped_rl.kinematics.support.select_support_diagonal` for ``contact [4, B]``, ``current [B]``."""
    down = contact > 0.5
    full = down[_REAR_LEGS] & down[_FRONT_LEGS]  # [2, B]
    cols = np.arange(current.shape[0])
    keep, other_full = full[current, cols], full[1 - current, cols]
    return np.where(keep | ~other_full, current, 1 - current), keep | other_full


def diagonal_feet(foot_pos: np.ndarray, diagonals: np.ndarray) -> np.ndarray:
    """The (A, B) feet ``[3, K, 2, B]`` of ``diagonals [K, B]`` from ``foot_pos [3, 4, B]``."""
    legs = _DIAG[diagonals].swapaxes(1, 2)  # [K, 2, B]
    return foot_pos[:, legs, np.arange(foot_pos.shape[-1])]


class SupportFrame(NamedTuple):
    """:class:`meped_rl.rewards.zmp.SupportFrame` in the kernels' layout (axes ``[3, B]``)."""

    origin: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    degenerate: np.ndarray


def virtual_support_frame(
    a: np.ndarray, b: np.ndarray, others: np.ndarray, mu: np.ndarray, down: np.ndarray, forward: np.ndarray,
    eps_length: float = 1e-3, eps_area: float = 1e-5,
) -> SupportFrame:
    """:func:`meped_rl.rewards.zmp.virtual_support_frame` (eq. 4.8–4.17, same fallbacks and flags).

    ``a``, ``b`` ``[3, B]``; ``others [3, 4, B]`` = previous A, previous B, next A, next B; ``mu [B]``
    μ_b before clipping; ``down [3, 1]`` unit gravity; ``forward [3, B]``.
    """
    ab = b - a
    z, length = _unit(ab)
    short = length < eps_length
    fwd, _ = _unit(forward - _dot(forward, down) * down)
    if short.any():
        z = np.where(short, fwd, z)
        ab = np.where(short, z * eps_length, ab)
    fallback, fb_norm = _unit(down - _dot(down, z) * z)
    flat = fb_norm < 1e-6
    if flat.any():  # AB along gravity: any direction perpendicular to z
        fallback = np.where(flat, _unit(_cross(z, _cross(down, fwd)))[0], fallback)
    # the four planes (A, B, X) of eq. 4.8-4.13, X = previous A, previous B, next A, next B
    normals, area = _unit(_cross(ab[:, None], others - np.array([a, b, a, b]).swapaxes(0, 1)))  # [3, 4, B]
    normals = normals * (1.0 - 2.0 * (_dot(normals, down[:, None]) < 0))  # turned to point down
    weight = _clip01(area / eps_area).reshape(2, 2, -1)  # [line, foot, B]
    normals = normals.reshape(3, 2, 2, -1)
    share = 1.0 - np.maximum(weight[:, 0], weight[:, 1])
    blended, _ = _unit(weight[:, 0] * normals[:, :, 0] + weight[:, 1] * normals[:, :, 1] + share * fallback[:, None])
    mu = _clip01(mu)
    x, x_norm = _unit(mu * blended[:, 0] + (1.0 - mu) * blended[:, 1])
    bad = x_norm < 1e-6
    if bad.any():
        x = np.where(bad, fallback, x)
    x, _ = _unit(x - _dot(x, z) * z)
    return SupportFrame(0.5 * (a + b), x, _cross(z, x), z, short | bad)


def step_duration_from_omega(omega: np.ndarray) -> np.ndarray:
    """:func:`meped_rl.rewards.stability.step_duration_from_omega`: T_b = π / ω0 ``[B]`` (same ``ValueError``)."""
    if not (np.isfinite(omega) & (omega > 0)).all():
        raise ValueError(f"('cpg', 'omega') must be finite and > 0 (rad/s), got {omega}")
    return np.pi / omega


def support_clock(
    t: np.ndarray, measured: np.ndarray, timed: np.ndarray, switched: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`meped_rl.rewards.stability.support_clock`: (t, measured T_b, timed) ``[B]`` after one step."""
    ended = t + dt
    measured = np.where(switched & timed, ended, measured)
    return np.where(switched, 0.0, ended), measured, timed | switched


class StabilityConstants(NamedTuple):
    """Per-robot constants of M_stability: gravity ``[3, 1]`` and its unit ``down``, mass (kg), the ZMP's
    normal-force floor (N), 0.005 (L + W) of η (m), λ2, λ3 (eq. 4.30–4.32) and η's v_min."""

    gravity: np.ndarray
    down: np.ndarray
    mass: float
    normal_floor: float
    eta_scale: float
    lam2: float
    lam3: float
    v_min: float


def stability_constants(
    mass: float, gravity: tuple[float, float, float], base_length: float, base_width: float, v_min: float,
    min_normal_ratio: float = 0.05,
) -> StabilityConstants:
    """:class:`StabilityConstants` as :func:`meped_rl.rewards.stability.stability_terms` derives them."""
    g = np.asarray(gravity, dtype=np.float64).reshape(3, 1)
    down, g_norm = _unit(g)
    lam2 = (base_length + base_width) / 8.0
    lam3 = 9.0 * (base_length + base_width) / (40.0 * base_width)
    return StabilityConstants(g, down, float(mass), min_normal_ratio * float(mass) * float(g_norm[0]),
                              0.005 * (base_length + base_width), lam2, lam3, float(v_min))


class Stability(NamedTuple):
    """M_stability ``[B]`` and its parts (world points ``[3, B]``, scalars and flags ``[B]``)."""

    zmp: np.ndarray
    zmp_o: np.ndarray
    d_edge: np.ndarray
    sin_tau: np.ndarray
    d_spt: np.ndarray
    m_stability: np.ndarray
    zmp_singular: np.ndarray
    degenerate: np.ndarray


def stability(
    com_pos: np.ndarray, com_vel: np.ndarray, com_acc: np.ndarray, angular_momentum_rate: np.ndarray,
    support: np.ndarray, lines: np.ndarray, t: np.ndarray, step_duration: np.ndarray, desired_velocity: np.ndarray,
    forward: np.ndarray, c: StabilityConstants,
) -> Stability:
    """:func:`meped_rl.rewards.stability.stability_terms` (eq. 4.1–4.32) in the kernels' layout.

    ``support [3, 2, B]`` the current line (A, B); ``lines [3, 4, B]`` previous A, B and next A, B;
    ``t [B]`` the time since the current line appeared, ``step_duration [B]`` T_b; the rest ``[3, B]``.
    """
    a, b = support[:, 0], support[:, 1]
    frame = virtual_support_frame(a, b, lines, 1.0 - t / step_duration, c.down, forward)
    # zero_moment_point on the plane (origin, x), eq. 4.1-4.7; x is a unit vector already
    n = frame.x
    w = c.mass * (c.gravity - com_acc)
    h = _dot(n, com_pos - frame.origin)
    den = _dot(n, w)
    singular = np.abs(den) < c.normal_floor
    if singular.any():
        den = np.where(singular, np.where(den < 0, -c.normal_floor, c.normal_floor), den)
    zmp = com_pos - h * w / den + _cross(n, -angular_momentum_rate) / den
    eta = c.eta_scale / np.maximum(_norm(desired_velocity), c.v_min)
    # support-plane coordinates (y, z) of the ZMP, the feet of both lines and the two velocities
    pts = np.array([zmp, a, b, lines[:, 2], lines[:, 3], com_vel, desired_velocity])  # [7, 3, B]
    pts[:5] -= frame.origin
    loc = _sum(pts * np.array([frame.y, frame.z])[:, None], 2)  # [2 (y, z), 7, B]
    zmp_o_yz = loc[:, 0] + eta * (loc[:, 5] - loc[:, 6])  # eq. 4.18-4.20
    zmp_o = frame.origin + zmp_o_yz[0] * frame.y + zmp_o_yz[1] * frame.z
    # quadrilateral split by the current line (A, B, c, d) and by the next one (c, d, A, B), eq. 4.22
    quad = loc[:, 1:5]
    pa, pb = quad[:, ::2], quad[:, 1::2]  # [2, 2 splits, B]
    pc, pd = pa[:, ::-1], pb[:, ::-1]
    e = pb - pa
    swap = _cross2(e, pc - pa) > _cross2(e, pd - pa)
    v_plus, v_minus = np.where(swap, pd, pc), np.where(swap, pc, pd)
    p1 = np.array([pa, v_plus, pb, v_minus]).swapaxes(0, 1)  # [2, 4 edges, 2 splits, B]
    edges = np.array([v_plus, pb, v_minus, pa]).swapaxes(0, 1) - p1
    dists = _cross2(edges, zmp_o_yz[:, None, None] - p1) / np.maximum(_norm(edges), 1e-9)
    split = np.minimum(dists[0], dists[1]) + np.minimum(dists[2], dists[3])  # [2 splits, B]
    omega_c = _clip01(-2.0 * t / step_duration + 1.5)  # eq. 4.27-4.28
    omega_l = 1.0 - omega_c
    d_edge = omega_c * split[0] + omega_l * split[1]
    # distances to the current and next lines (d_C, d_L), eq. 4.26
    to_zmp = zmp_o_yz[:, None] - pa
    length = _norm(e)
    line = np.abs(_cross2(e, to_zmp)) / np.maximum(length, 1e-9)
    if (length < 1e-9).any():
        line = np.where(length < 1e-9, _norm(to_zmp), line)
    d_spt = omega_c * line[0] + omega_l * line[1]
    # |sin tau|, eq. 4.23-4.25
    f_e = zmp_o - com_pos
    s_tau = _clip01(_norm(_cross(f_e, frame.x)) / np.maximum(_norm(f_e) * _norm(frame.x), 1e-9))
    m = d_edge - c.lam2 * s_tau - c.lam3 * d_spt  # eq. 4.29 (lambda1 = 1)
    return Stability(zmp, zmp_o, d_edge, s_tau, d_spt, m, singular, frame.degenerate)


def cost_of_transport(
    torque: np.ndarray, joint_vel: np.ndarray, com_vel: np.ndarray, mass_gravity: float, v_min: float,
    volts_per_torque: float,
) -> tuple[np.ndarray, np.ndarray]:
    """COT and P ``[B]`` (eq. 4.34–4.37) from ``torque``, ``joint_vel`` ``[J, B]`` and ``com_vel [3, B]``.

    As ``CostOfTransportReward``: P = Σ max(τ θ̇, 0) + Σ |τ| V/k_m, v the CoM's horizontal speed clipped
    at ``v_min``; ``mass_gravity`` = m g, ``volts_per_torque`` = V / k_m.
    """
    power = _sum(np.maximum(torque * joint_vel, 0.0), 0) + _sum(np.abs(torque) * volts_per_torque, 0)
    return power / (mass_gravity * np.maximum(_norm(com_vel[:2]), v_min)), power


def velocity_tracking(lin_vel: np.ndarray, desired_velocity: np.ndarray, sigma: float) -> np.ndarray:
    """exp(−‖v − v_d‖² / σ²) ``[B]`` over the horizontal components of ``[3, B]`` velocities."""
    err = lin_vel[:2] - desired_velocity[:2]
    return np.exp(-_sum(err**2, 0) / sigma**2)
