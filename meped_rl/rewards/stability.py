"""Modified ZMP and the stability reward M_stability (SPEC §4, report eq. 4.18–4.32).

Pure, batched torch functions (any leading shape; ``[..., 3]`` arguments broadcast against each other).
The support-plane quantities are 2-D coordinates (y, z) in the support frame of
:func:`meped_rl.rewards.zmp.virtual_support_frame` (x = 0 on the plane). These are the functions the
reward transform runs (compiled, :mod:`meped_rl.rewards.step`) and the tests check
(tests/test_rewards.py, tests/test_zmp.py).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from meped_rl.checks import check_last_dims
from meped_rl.rewards.zmp import SupportFrame, virtual_support_frame, zero_moment_point


def zmp_gain(
    desired_speed: torch.Tensor, base_length: float | torch.Tensor, base_width: float | torch.Tensor,
    v_min: float | torch.Tensor = 0.01,
) -> torch.Tensor:
    """η = 0.005 (L + W) / ‖v_d‖ (eq. 4.21), in seconds.

    **[fix]** ‖v_d‖ → 0 (standing still) would make η infinite: the speed is clipped from below at
    ``v_min`` (default 1 cm/s, half the slowest commanded speed), so η ≤ 0.005 (L + W) / v_min
    (0.122 s for the MePed's 12.2 × 12.2 cm base) and is exact above ``v_min``.
    """
    if not torch.compiler.is_compiling() and not bool(torch.as_tensor(v_min) > 0):
        raise ValueError(f"v_min must be > 0 (m/s), got {v_min}")
    return 0.005 * (base_length + base_width) / desired_speed.clamp_min(v_min)


def modified_zmp(
    zmp_yz: torch.Tensor, v_real_yz: torch.Tensor, v_des_yz: torch.Tensor, eta: torch.Tensor
) -> torch.Tensor:
    """ZMP_o (eq. 4.18–4.20): ``zmp_yz + η (v_r − v_d)`` in support coordinates ``[..., 2]`` (x = 0)."""
    return zmp_yz + eta.unsqueeze(-1) * (v_real_yz - v_des_yz)


def _cross2(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def signed_edge_distance(p: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Signed distance ``[...]`` of 2-D point(s) ``p`` to the line p1→p2, positive on its left."""
    e = p2 - p1
    return _cross2(e, p - p1) / torch.linalg.vector_norm(e, dim=-1).clamp_min(eps)


def line_distance(p: torch.Tensor, p1: torch.Tensor, p2: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Distance ``[...]`` of 2-D point(s) ``p`` to the line through p1, p2 (to p1 when they coincide)."""
    e = p2 - p1
    length = torch.linalg.vector_norm(e, dim=-1)
    to_line = _cross2(e, p - p1).abs() / length.clamp_min(eps)
    return torch.where(length < eps, torch.linalg.vector_norm(p - p1, dim=-1), to_line)


def edge_distance(
    p: torch.Tensor, a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """d_edge = min{d11, d12} + min{d21, d22} (eq. 4.22) and the four distances ``[..., 4]``.

    **[choose]** the virtual-support quadrilateral has the support line's feet A (rear), B (front) and
    the next support line's two feet c, d as vertices, all as 2-D support coordinates (y, z). The vertex
    to the right of A→B in (y, z) (the +y side when AB runs along z) is V+, the other V−, so that
    A → V+ → B → V− runs counter-clockwise; d11, d12 are the signed distances of ``p`` to its edges
    A–V+ and V+–B, d21, d22 to B–V− and V−–A, positive inside and negative outside. (Where an edge is
    parallel to the opposite one the sum is constant across the polygon; the min makes it fall off
    towards the vertices, and d_spt pulls the ZMP towards the line.)
    """
    for name, x in (("p", p), ("a", a), ("b", b), ("c", c), ("d", d)):
        check_last_dims(name, x, 2)
    swap = (_cross2(b - a, c - a) > _cross2(b - a, d - a)).unsqueeze(-1)  # c left of d: V+ = d
    v_plus, v_minus = torch.where(swap, d, c), torch.where(swap, c, d)
    dists = torch.stack(
        [
            signed_edge_distance(p, a, v_plus),
            signed_edge_distance(p, v_plus, b),
            signed_edge_distance(p, b, v_minus),
            signed_edge_distance(p, v_minus, a),
        ],
        dim=-1,
    )
    d_edge = torch.minimum(dists[..., 0], dists[..., 1]) + torch.minimum(dists[..., 2], dists[..., 3])
    return d_edge, dists


def sin_tau(zmp_o: torch.Tensor, com_pos: torch.Tensor, x_s: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """|sin τ| (eq. 4.23–4.25), τ the angle between F_e = P_Zo − P_C and the support normal x_s.

    Computed as ‖F_e × x_s‖ / (‖F_e‖ ‖x_s‖), equal to sqrt(1 − cos² τ) and free of its round-off below 0;
    0 when the CoM lies on the plane (F_e = 0).
    """
    f_e = zmp_o - com_pos
    num = torch.linalg.vector_norm(torch.linalg.cross(f_e, x_s), dim=-1)
    den = torch.linalg.vector_norm(f_e, dim=-1) * torch.linalg.vector_norm(x_s, dim=-1)
    return (num / den.clamp_min(eps)).clamp(0.0, 1.0)


def _check_step_duration(step_duration: float | torch.Tensor) -> None:
    if torch.compiler.is_compiling():  # the compiled caller checks its inputs before the call
        return
    value = torch.as_tensor(step_duration)
    if not (torch.isfinite(value) & (value > 0)).all():
        raise ValueError(f"step_duration T_b must be finite and > 0 (s), got {step_duration}")


def support_line_weights(
    t: torch.Tensor, step_duration: float | torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """ω_C, ω_L (eq. 4.27–4.28, with SPEC's **[fix]** −2t/T_b + 1.5): 1 → 0 linearly over [0.25, 0.75] T_b.

    ``t`` is the time since the current support line appeared; ``step_duration`` T_b a float or a tensor
    broadcasting against ``t`` (one T_b per env); ω_L = 1 − ω_C. Continuous in t.
    """
    _check_step_duration(step_duration)
    omega_c = (-2.0 * t / step_duration + 1.5).clamp(0.0, 1.0)
    return omega_c, 1.0 - omega_c


def step_duration_from_omega(omega: torch.Tensor) -> torch.Tensor:
    """T_b = π / ω0 (s, eq. 4.14 and 4.27) from the CPG's fundamental frequency ω0 (rad/s), ``[...]``.

    ω0 = 2π/T for the gait period T. With the four legs a quarter period apart each leg swings for a
    quarter of the period, the swings of the two diagonals tile it, and each diagonal support line lasts
    the half period in which the other diagonal swings: T_b = T/2 = π/ω0. Raises ``ValueError`` for a
    non-finite or non-positive ω0.
    """
    if not torch.compiler.is_compiling() and not (torch.isfinite(omega) & (omega > 0)).all():
        raise ValueError(f"('cpg', 'omega') must be finite and > 0 (rad/s), got {omega}")
    return math.pi / omega


def support_clock(
    t: torch.Tensor, measured: torch.Tensor, timed: torch.Tensor, switched: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One control step of the support-line clock: (t, measured T_b, timed), each ``[...]``.

    ``t`` is the time since the current support line appeared: 0 where the line ``switched`` at this
    step, else ``t + dt``. ``measured`` is the duration of the last *complete* support phase, the T_b
    used when the actor gives no ω0: at a switch that ends a phase which itself began at a switch
    (``timed``), it becomes that phase's length ``t + dt``; the first phase after a reset began at the
    reset, not at a switch, so it is not measured (``measured`` keeps the default it was reset to) and
    ``timed`` becomes true at the first switch. Without a switch nothing but ``t`` changes.
    """
    ended = t + dt
    measured = torch.where(switched & timed, ended, measured)
    return torch.where(switched, torch.zeros_like(t), ended), measured, timed | switched


class SupportLines(NamedTuple):
    """The (rear A, front B) feet of the current, previous and next support lines, world ``[..., 3]``.

    The previous line A_F B_F is stored by the reward (the old diagonal's feet when it was replaced), the
    next one A_L B_L is predicted (the actor's lookahead through FK) or the other diagonal's feet now.
    """

    a: torch.Tensor
    b: torch.Tensor
    a_prev: torch.Tensor
    b_prev: torch.Tensor
    a_next: torch.Tensor
    b_next: torch.Tensor


class StabilityConstants(NamedTuple):
    """The robot's constants of M_stability: mass m (kg), gravity (m/s², world ``[3]``), the base's length L
    and width W (m, eq. 4.21, 4.30–4.32) and η's speed floor ``v_min`` (m/s, :func:`zmp_gain`). Numbers or
    0-d tensors (a 1-d ``gravity``)."""

    mass: float | torch.Tensor
    gravity: tuple[float, float, float] | torch.Tensor
    base_length: float | torch.Tensor
    base_width: float | torch.Tensor
    v_min: float | torch.Tensor = 0.01


def stability_weights(
    base_length: float | torch.Tensor, base_width: float | torch.Tensor
) -> tuple[float | torch.Tensor, float | torch.Tensor, float | torch.Tensor]:
    """λ1 = 1, λ2 = (L + W)/8, λ3 = 9 (L + W)/(40 W) (eq. 4.30–4.32)."""
    return 1.0, (base_length + base_width) / 8.0, 9.0 * (base_length + base_width) / (40.0 * base_width)


class StabilityTerms(NamedTuple):
    """Everything eq. 4.1–4.32 produce for one state (world points ``[..., 3]``, scalars ``[...]``)."""

    zmp: torch.Tensor
    zmp_o: torch.Tensor
    frame: SupportFrame
    d_edge: torch.Tensor
    sin_tau: torch.Tensor
    d_spt: torch.Tensor
    m_stability: torch.Tensor
    zmp_singular: torch.Tensor


def stability_terms(
    com_pos: torch.Tensor,
    com_vel: torch.Tensor,
    com_acc: torch.Tensor,
    angular_momentum_rate: torch.Tensor,
    lines: SupportLines,
    t: torch.Tensor,
    step_duration: float | torch.Tensor,
    desired_velocity: torch.Tensor,
    constants: StabilityConstants,
    forward: torch.Tensor | None = None,
) -> StabilityTerms:
    """M_stability = λ1 d_edge − λ2 |sin τ| − λ3 d_spt (eq. 4.29) and its parts, for one state.

    ``lines``: the current, previous and next support lines (:class:`SupportLines`); ``t`` the time since
    the current line appeared (= since the previous one disappeared), so μ_b = 1 − t/T_b;
    ``step_duration`` T_b, a float or one per state ``[...]`` (:func:`step_duration_from_omega`,
    :func:`support_clock`); ``desired_velocity`` world ``[..., 3]``; ``forward`` the heading used when the
    support line degenerates (:func:`meped_rl.rewards.zmp.virtual_support_frame`). The ZMP is taken on the
    virtual support plane, ZMP_o from the CoM velocity as the real velocity. d_spt = ω_C d_C + ω_L d_L
    with d_C, d_L the distances of ZMP_o to the current and next lines in the support plane. Lengths in
    metres; M_stability in metres.

    **[choose]** d_edge: eq. 4.22 splits the quadrilateral (A, B, A_L, B_L) by the support line, so at
    a support-line change (the next line becomes the current one) its value would jump; it is blended
    with the same ω_C, ω_L as d_spt between the split by the current line and the split by the next
    line, which makes both terms continuous across the change when the next line was predicted right.
    """
    _check_step_duration(step_duration)
    a, b = lines.a, lines.b
    upcoming = (lines.a_next, lines.b_next)
    c = constants
    frame = virtual_support_frame(a, b, lines.a_prev, lines.b_prev, *upcoming, 1.0 - t / step_duration, c.gravity,
                                  forward)
    zmp, singular = zero_moment_point(
        com_pos, com_acc, angular_momentum_rate, c.mass, frame.origin, frame.x, c.gravity, return_singular=True
    )
    eta = zmp_gain(torch.linalg.vector_norm(desired_velocity, dim=-1), c.base_length, c.base_width, c.v_min)
    zmp_yz = frame.to_local(zmp)[..., 1:]
    zmp_o_yz = modified_zmp(
        zmp_yz, frame.vector_to_local(com_vel)[..., 1:], frame.vector_to_local(desired_velocity)[..., 1:], eta
    )
    zmp_o = frame.to_world(torch.cat([torch.zeros_like(zmp_o_yz[..., :1]), zmp_o_yz], dim=-1))
    a2, b2 = frame.to_local(a)[..., 1:], frame.to_local(b)[..., 1:]
    c2, d2 = frame.to_local(upcoming[0])[..., 1:], frame.to_local(upcoming[1])[..., 1:]
    omega_c, omega_l = support_line_weights(t, step_duration)
    # [choose] the quadrilateral split by the current line, blended into its split by the next line
    d_edge = omega_c * edge_distance(zmp_o_yz, a2, b2, c2, d2)[0] + omega_l * edge_distance(zmp_o_yz, c2, d2, a2, b2)[0]
    s_tau = sin_tau(zmp_o, com_pos, frame.x)
    d_spt = omega_c * line_distance(zmp_o_yz, a2, b2) + omega_l * line_distance(zmp_o_yz, c2, d2)
    lam1, lam2, lam3 = stability_weights(c.base_length, c.base_width)
    m = lam1 * d_edge - lam2 * s_tau - lam3 * d_spt
    return StabilityTerms(zmp, zmp_o, frame, d_edge, s_tau, d_spt, m, singular)
