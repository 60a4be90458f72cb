"""Zero moment point, support frame and virtual support plane (SPEC §4, report eq. 4.1–4.17).

Pure, batched torch functions: every ``[..., 3]`` argument broadcasts against the others like a torch
operation (one plane for a batch of CoMs, one gravity for all). World frame unless said otherwise. These
are the functions the reward transform runs (compiled, :mod:`meped_rl.rewards.step`) and the tests check
against MuJoCo (tests/test_zmp.py, tests/test_rewards.py). ``gravity`` is the model's
(:func:`meped_rl.kinematics.model_gravity`).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from meped_rl.checks import check_last_dims


def _unit(v: torch.Tensor, eps: float = 1e-12) -> tuple[torch.Tensor, torch.Tensor]:
    """``v / |v|`` (0 where ``|v| < eps``) and ``|v|``."""
    norm = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    return v / norm.clamp_min(eps), norm.squeeze(-1)


def _vec(x: torch.Tensor | tuple[float, ...], like: torch.Tensor) -> torch.Tensor:
    return torch.as_tensor(x, dtype=like.dtype, device=like.device)


def zero_moment_point(
    com_pos: torch.Tensor,
    com_acc: torch.Tensor,
    angular_momentum_rate: torch.Tensor,
    mass: float | torch.Tensor,
    plane_point: torch.Tensor,
    plane_normal: torch.Tensor,
    gravity: tuple[float, float, float] | torch.Tensor,
    min_normal_ratio: float = 0.05,
    return_singular: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The ZMP on the plane (``plane_point``, ``plane_normal``), world frame ``[..., 3]`` (eq. 4.1–4.7).

    With W = F_I + G = m (g − a_C) and N = N_I = −dL_C/dt (about the CoM), eq. 4.1 asks for the point P
    of the plane about which W (acting at the CoM C) and N have no moment along the plane:
    ``(C − P) × W + N ∥ n``. Its solution is

        P = C − (n·(C − p) / n·W) W + (n × N) / n·W,

    which is eq. 4.6–4.7 written without coordinates: in the support frame (x = n, x_Z = 0) it reads
    y_Z = y_C − (x_C W_y + N_z)/W_x and z_Z = z_C − (x_C W_z − N_y)/W_x, with SPEC's **[fix]** −N_y. The
    result does not depend on the sign of ``plane_normal``.

    Degenerate case: when the force along the normal ``|n·W|`` is below ``min_normal_ratio · m|g|``
    (airborne, free fall), ``n·W`` is clamped to that magnitude (keeping its sign), so P stays finite and
    continuous; ``return_singular=True`` also returns that flag ``[...]``. ``mass`` is a number or a tensor
    broadcasting against the leading shape.
    """
    for name, x in (("com_pos", com_pos), ("com_acc", com_acc), ("angular_momentum_rate", angular_momentum_rate),
                    ("plane_point", plane_point), ("plane_normal", plane_normal)):
        check_last_dims(name, x, 3)
    dtype = com_pos.dtype
    g = _vec(gravity, com_pos)
    com_pos, com_acc, angular_momentum_rate, plane_point, plane_normal, g = torch.broadcast_tensors(
        com_pos, com_acc.to(dtype), angular_momentum_rate.to(dtype), plane_point.to(dtype), plane_normal.to(dtype), g
    )
    mass = torch.as_tensor(mass, dtype=dtype, device=com_pos.device)
    n, _ = _unit(plane_normal)
    w = mass.unsqueeze(-1) * (g - com_acc)
    nn = -angular_momentum_rate
    h = (n * (com_pos - plane_point)).sum(-1, keepdim=True)
    den = (n * w).sum(-1, keepdim=True)
    floor = min_normal_ratio * mass.unsqueeze(-1) * torch.linalg.vector_norm(g, dim=-1, keepdim=True)
    singular = den.abs() < floor
    den = torch.where(singular, torch.where(den < 0, -floor, floor), den)
    p = com_pos - h * w / den + torch.linalg.cross(n, nn) / den
    return (p, singular.squeeze(-1)) if return_singular else p


class SupportFrame(NamedTuple):
    """Support coordinate system (sec. 4.2.2): origin at the middle of AB, unit axes ``[..., 3]``.

    ``x`` is the support-plane normal pointing down (into the ground), ``z`` runs from the rear foot A to
    the front foot B, ``y = z × x``. ``degenerate [...]`` flags a fallback (see
    :func:`virtual_support_frame`).
    """

    origin: torch.Tensor
    x: torch.Tensor
    y: torch.Tensor
    z: torch.Tensor
    degenerate: torch.Tensor

    def to_local(self, p: torch.Tensor) -> torch.Tensor:
        """World point(s) ``[..., 3]`` → support coordinates (x, y, z)."""
        d = p - self.origin
        return torch.stack([(d * self.x).sum(-1), (d * self.y).sum(-1), (d * self.z).sum(-1)], dim=-1)

    def vector_to_local(self, v: torch.Tensor) -> torch.Tensor:
        """World vector(s) ``[..., 3]`` → support-frame components."""
        return torch.stack([(v * self.x).sum(-1), (v * self.y).sum(-1), (v * self.z).sum(-1)], dim=-1)

    def to_world(self, p: torch.Tensor) -> torch.Tensor:
        """Support coordinates ``[..., 3]`` → world point(s)."""
        return self.origin + p[..., :1] * self.x + p[..., 1:2] * self.y + p[..., 2:3] * self.z


def _down_normal(
    ab: torch.Tensor, to_other: torch.Tensor, down: torch.Tensor, eps_area: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """unit(AB × AX) turned to point down, and its weight in [0, 1] (0 when AX is along AB)."""
    n, area = _unit(torch.linalg.cross(ab, to_other))
    sign = torch.where((n * down).sum(-1, keepdim=True) < 0, -1.0, 1.0).to(n.dtype)
    return n * sign, (area / eps_area).clamp(0.0, 1.0)


def _blend_normal(
    ab: torch.Tensor, a: torch.Tensor, b: torch.Tensor, a_o: torch.Tensor, b_o: torch.Tensor,
    down: torch.Tensor, fallback: torch.Tensor, eps_area: float,
) -> torch.Tensor:
    """Eq. 4.8–4.10 (or 4.11–4.13): unit(n_1 + n_2) of the planes (A, B, A_o) and (A, B, B_o).

    **[choose]** each normal is turned to point down before the sum (the two feet of the other diagonal
    lie on opposite sides of AB, so unturned normals would cancel). A normal whose triangle is flat
    (|AB × AX| < ``eps_area``) fades out continuously in favour of ``fallback``.
    """
    n1, w1 = _down_normal(ab, a_o - a, down, eps_area)
    n2, w2 = _down_normal(ab, b_o - b, down, eps_area)
    share = 1.0 - torch.maximum(w1, w2)
    return _unit(w1.unsqueeze(-1) * n1 + w2.unsqueeze(-1) * n2 + share.unsqueeze(-1) * fallback)[0]


def virtual_support_frame(
    a: torch.Tensor,
    b: torch.Tensor,
    a_prev: torch.Tensor,
    b_prev: torch.Tensor,
    a_next: torch.Tensor,
    b_next: torch.Tensor,
    mu: torch.Tensor | float,
    gravity: tuple[float, float, float] | torch.Tensor,
    forward: torch.Tensor | None = None,
    eps_length: float = 1e-3,
    eps_area: float = 1e-5,
) -> SupportFrame:
    """The virtual support frame of eq. 4.8–4.17 from the current (A, B), previous and next support lines.

    ``mu`` is μ_b = 1 − t/T_b (eq. 4.14, clipped to [0, 1]): x_s = unit(μ n1 + (1 − μ) n2) blends the
    plane through the previous line (n1) into the plane through the next one (n2); z_s = unit(AB);
    y_s = z_s × x_s. All points ``[..., 3]``, world frame, broadcasting against each other (``mu`` against
    their leading shape).

    Degenerate geometry, flagged in ``degenerate`` and never NaN:

    - a normal whose triangle is flat (the previous/next line on the line AB, e.g. right after a reset
      when the previous line is the current one) fades into the fallback "down perpendicular to AB",
      unit(ĝ − (ĝ·z_s) z_s) (exact on flat ground);
    - |AB| < ``eps_length`` (coincident feet): z_s falls back to ``forward`` (default world x, the
      transforms pass the base heading) made perpendicular to gravity.
    """
    for name, x in (("a", a), ("b", b), ("a_prev", a_prev), ("b_prev", b_prev), ("a_next", a_next),
                    ("b_next", b_next)):
        check_last_dims(name, x, 3)
    fwd = _vec((1.0, 0.0, 0.0), a) if forward is None else forward.to(a.dtype)
    a, b, a_prev, b_prev, a_next, b_next, fwd, g = torch.broadcast_tensors(
        a, b, a_prev.to(a.dtype), b_prev.to(a.dtype), a_next.to(a.dtype), b_next.to(a.dtype), fwd, _vec(gravity, a)
    )
    mu = torch.as_tensor(mu, dtype=a.dtype, device=a.device).clamp(0.0, 1.0).unsqueeze(-1)
    down, _ = _unit(g)
    ab = b - a
    z, length = _unit(ab)
    short = length < eps_length
    fwd, _ = _unit(fwd - (fwd * down).sum(-1, keepdim=True) * down)
    z = torch.where(short.unsqueeze(-1), fwd, z)
    ab = torch.where(short.unsqueeze(-1), z * eps_length, ab)
    fallback, fb_norm = _unit(down - (down * z).sum(-1, keepdim=True) * z)
    side = _unit(torch.linalg.cross(z, torch.linalg.cross(down, fwd)))[0]  # any ⊥ z when AB ∥ g
    fallback = torch.where((fb_norm < 1e-6).unsqueeze(-1), side, fallback)
    n1 = _blend_normal(ab, a, b, a_prev, b_prev, down, fallback, eps_area)
    n2 = _blend_normal(ab, a, b, a_next, b_next, down, fallback, eps_area)
    x, x_norm = _unit(mu * n1 + (1.0 - mu) * n2)
    x = torch.where((x_norm < 1e-6).unsqueeze(-1), fallback, x)
    x, _ = _unit(x - (x * z).sum(-1, keepdim=True) * z)
    y = torch.linalg.cross(z, x)
    degenerate = short | (x_norm < 1e-6)
    return SupportFrame(origin=0.5 * (a + b), x=x, y=y, z=z, degenerate=degenerate)
