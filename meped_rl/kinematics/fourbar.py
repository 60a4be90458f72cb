"""The MePed four-bar knee (SPEC §1, report sec. 2.4.1, eq. 2.1–2.28), as batched torch functions.

Notation (SPEC §1). The linkage lies in the thigh's (x, z) plane; every knee-plane hinge of the model has
axis (0, −1, 0), so a positive angle turns counter-clockwise from +x towards +z and a link angle is
``atan2(z, x)``. Points (thigh frame): F the shin pivot, O the knee-servo shaft, A the crank/coupler
joint, B the coupler/rocker joint (the equality ``connect`` anchor). Links, with the loop closure
``r0 + r1 + r2 + r3 = 0`` (2.9):

- ``r0 = O − F`` (ground link, fixed to the thigh, angle φ),
- ``r1 = A − O`` (crank, driven by the servo, angle θ1),
- ``r2 = B − A`` (coupler, θ2),
- ``r3 = F − B`` (rocker, rigid with the shin, θ3).

Position (2.1–2.6), with ψ = θ1 − φ + π. Two corrections on top of SPEC's:

- **[fix]** (SPEC) β2 uses ``2 |r2| l`` in the law of cosines (the angle at A between r2 and l).
- **[fix]** (found here) δ must be the angle at F of the triangle A B F, opposite the side r2, so the
  law of sines gives ``sin δ = |r2| sin β2 / |r3|``; SPEC's ``l sin β2 / |r3|`` is the sine of the angle
  at B and breaks the loop closure (θ3 off by 54° at the model's reference pose).
- β1 and δ are evaluated with ``atan2`` (same value as the arcsines wherever those are valid, correct
  in every quadrant): with F at the origin, A lies at ``(|r0| − |r1| cos ψ, |r1| sin ψ)`` relative to r0.

Velocity (2.15–2.18) as printed. Acceleration (2.22–2.28): from Σ(α_i × r_i − ω_i² r_i) = 0,
``α2 r2y + α3 r3y = b3`` and ``α2 r2x + α3 r3x = b4`` with ``b3 = −α1 r1y − Σ ω_i² r_ix`` (the report's
β3 = β5) and **[fix]** ``b4 = −α1 r1x + Σ ω_i² r_iy`` (the report's β4 = β6 print the wrong signs);
``α2 = (r3x b3 − r3y b4)/D``, ``α3 = (r2y b4 − r2x b3)/D``, ``D = r2y r3x − r3y r2x``.

The geometry is read from the compiled MJCF (joint anchors and the equality anchor at ``qpos0``), never
from a second copy of the numbers. With the model's lengths (r0 = 17.38 mm the shortest link, s + l <
p + q) the linkage is a Grashof double crank: it assembles for every crank angle and never reaches a
toggle (D ≠ 0), so the functions are smooth over the whole circle.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np
import torch

from meped_rl.assets import LEGS, load_model

_PLANE_AXIS = np.array([0.0, -1.0, 0.0])  # knee-plane hinge axis in the thigh frame (model convention)


@dataclass(frozen=True)
class FourBarGeometry:
    """Lengths (m) and angles (rad) of one knee four-bar, in the thigh's (x, z) plane.

    ``theta*_ref`` are the link angles at the model's reference pose (every joint angle 0); ``branch`` is
    +1 for the assembly the report's equations describe (B below the line F–A), −1 for the other one.
    ``f`` is F and ``foot`` the foot site, both in thigh (x, z) coordinates at the reference pose.
    """

    r0: float
    r1: float
    r2: float
    r3: float
    phi: float
    theta1_ref: float
    theta2_ref: float
    theta3_ref: float
    branch: float
    f: tuple[float, float]
    foot: tuple[float, float]


def _angles(theta1: torch.Tensor, g: FourBarGeometry, branch: float) -> tuple[torch.Tensor, ...]:
    """Eq. 2.1–2.6 (with the fixes of the module docstring): (θ2, θ3, cos β2 before clamping)."""
    psi = theta1 - g.phi + math.pi
    l2 = g.r0**2 + g.r1**2 - 2.0 * g.r0 * g.r1 * torch.cos(psi)  # (2.1), l = |r0 + r1| = |A − F|
    l = torch.sqrt(l2.clamp_min(1e-30))
    beta1 = torch.atan2(g.r1 * torch.sin(psi), g.r0 - g.r1 * torch.cos(psi))  # (2.2)
    cos_beta2 = (g.r2**2 + l2 - g.r3**2) / (2.0 * g.r2 * l)  # (2.3) [fix] 2|r2| l
    beta2 = torch.acos(cos_beta2.clamp(-1.0, 1.0))
    delta = torch.atan2(g.r2 * torch.sin(beta2), l - g.r2 * torch.cos(beta2))  # (2.4) [fix] angle at F
    theta2 = branch * beta2 - beta1 + g.phi - math.pi  # (2.5)
    theta3 = -beta1 - branch * delta + g.phi - math.pi  # (2.6)
    return theta2, theta3, cos_beta2


def fourbar_angles(theta1: torch.Tensor, g: FourBarGeometry) -> tuple[torch.Tensor, torch.Tensor]:
    """Link angles (θ2, θ3) of the coupler and rocker for crank angle θ1 (eq. 2.1–2.6), any shape.

    Angles are absolute, in the thigh's (x, z) plane, wrapped to (−π, π]. Where the linkage cannot be
    assembled (never, for a Grashof double crank such as the model's) β2 is clamped to [0, π].
    """
    theta2, theta3, _ = _angles(theta1, g, g.branch)
    return _wrap(theta2), _wrap(theta3)


def fourbar_vectors(theta1: torch.Tensor, g: FourBarGeometry) -> tuple[torch.Tensor, ...]:
    """The link vectors r0, r1, r2, r3 (eq. 2.7–2.8), each ``[..., 2]`` in thigh (x, z) coordinates."""
    theta2, theta3 = fourbar_angles(theta1, g)

    def vec(length: float, angle: torch.Tensor) -> torch.Tensor:
        return length * torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1)

    r0 = vec(g.r0, torch.full_like(theta1, g.phi))
    return r0, vec(g.r1, theta1), vec(g.r2, theta2), vec(g.r3, theta3)


def loop_residual(theta1: torch.Tensor, g: FourBarGeometry) -> torch.Tensor:
    """``|r0 + r1 + r2 + r3|`` (m), the loop-closure error of eq. 2.9 (0 for an exact solution)."""
    return torch.linalg.vector_norm(sum(fourbar_vectors(theta1, g)), dim=-1)


def fourbar_velocity(
    theta1: torch.Tensor, omega1: torch.Tensor, g: FourBarGeometry
) -> tuple[torch.Tensor, torch.Tensor]:
    """Absolute angular velocities (ω2, ω3) of coupler and rocker for crank (θ1, ω1), eq. 2.17–2.18."""
    _, r1, r2, r3 = fourbar_vectors(theta1, g)
    d = r2[..., 1] * r3[..., 0] - r3[..., 1] * r2[..., 0]
    omega2 = -omega1 * (r1[..., 1] * r3[..., 0] - r3[..., 1] * r1[..., 0]) / d
    omega3 = -omega1 * (r2[..., 1] * r1[..., 0] - r1[..., 1] * r2[..., 0]) / d
    return omega2, omega3


def fourbar_acceleration(
    theta1: torch.Tensor, omega1: torch.Tensor, alpha1: torch.Tensor, g: FourBarGeometry
) -> tuple[torch.Tensor, torch.Tensor]:
    """Absolute angular accelerations (α2, α3) for crank (θ1, ω1, α1), eq. 2.22–2.28 re-derived."""
    _, r1, r2, r3 = fourbar_vectors(theta1, g)
    omega2, omega3 = fourbar_velocity(theta1, omega1, g)
    w1, w2, w3 = omega1**2, omega2**2, omega3**2
    b3 = -alpha1 * r1[..., 1] - (w1 * r1[..., 0] + w2 * r2[..., 0] + w3 * r3[..., 0])
    b4 = -alpha1 * r1[..., 0] + (w1 * r1[..., 1] + w2 * r2[..., 1] + w3 * r3[..., 1])  # [fix] signs
    d = r2[..., 1] * r3[..., 0] - r3[..., 1] * r2[..., 0]
    alpha2 = (r3[..., 0] * b3 - r3[..., 1] * b4) / d
    alpha3 = (r2[..., 1] * b4 - r2[..., 0] * b3) / d
    return alpha2, alpha3


def passive_joint_angles(knee: torch.Tensor, g: FourBarGeometry) -> tuple[torch.Tensor, torch.Tensor]:
    """MuJoCo ``qpos`` of the passive ``<leg>_coupler`` and ``<leg>_shin`` hinges for knee servo angle ``knee``.

    The crank hinge's angle is θ1 − θ1_ref; the coupler hinge (on the crank) turns by the coupler's
    rotation relative to the crank, (θ2 − θ1) − (θ2_ref − θ1_ref); the shin hinge (on the thigh) by
    θ3 − θ3_ref. Both are wrapped to (−π, π].
    """
    theta1 = knee + g.theta1_ref
    theta2, theta3 = fourbar_angles(theta1, g)
    return _wrap(theta2 - theta1 - (g.theta2_ref - g.theta1_ref)), _wrap(theta3 - g.theta3_ref)


def knee_foot_position(knee: torch.Tensor, g: FourBarGeometry) -> torch.Tensor:
    """The foot site in thigh (x, z) coordinates ``[..., 2]`` for knee servo angle ``knee``.

    The shin turns rigidly about F by the shin hinge angle of :func:`passive_joint_angles`.
    """
    _, shin = passive_joint_angles(knee, g)
    c, s = torch.cos(shin), torch.sin(shin)
    dx, dz = g.foot[0] - g.f[0], g.foot[1] - g.f[1]
    return torch.stack((g.f[0] + c * dx - s * dz, g.f[1] + s * dx + c * dz), dim=-1)


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi


def _leg_points(model: mujoco.MjModel, data: mujoco.MjData, leg: str) -> dict[str, np.ndarray]:
    """F, O, A, B and the foot site of ``leg`` in its thigh's (x, z) plane, at ``qpos0``."""
    thigh = model.body(f"{leg}_thigh").id
    rot, origin = data.xmat[thigh].reshape(3, 3), data.xpos[thigh]

    def local(p_world: np.ndarray) -> np.ndarray:
        return rot.T @ (p_world - origin)

    for joint in (f"{leg}_knee", f"{leg}_coupler", f"{leg}_shin"):
        jid = model.joint(joint).id
        axis = rot.T @ data.xaxis[jid]
        if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE or not np.allclose(axis, _PLANE_AXIS, atol=1e-9):
            raise ValueError(f"four-bar joint {joint!r} must be a hinge with axis (0, -1, 0) in the thigh frame")
    eq = model.equality(f"{leg}_fourbar")
    coupler, shin = model.body(f"{leg}_coupler").id, model.body(f"{leg}_shin").id
    if int(eq.type[0]) != int(mujoco.mjtEq.mjEQ_CONNECT) or (eq.obj1id[0], eq.obj2id[0]) != (coupler, shin):
        raise ValueError(f"equality {leg}_fourbar must be a connect between {leg}_coupler and {leg}_shin")
    b_coupler = data.xpos[coupler] + data.xmat[coupler].reshape(3, 3) @ eq.data[0:3]
    b_shin = data.xpos[shin] + data.xmat[shin].reshape(3, 3) @ eq.data[3:6]
    if np.linalg.norm(b_coupler - b_shin) > 1e-9:
        raise ValueError(f"equality {leg}_fourbar is not closed at qpos0 ({np.linalg.norm(b_coupler - b_shin)} m)")
    points = {
        "F": local(data.xanchor[model.joint(f"{leg}_shin").id]),
        "O": local(data.xanchor[model.joint(f"{leg}_knee").id]),
        "A": local(data.xanchor[model.joint(f"{leg}_coupler").id]),
        "B": local(b_coupler),
        "foot": local(data.site_xpos[model.site(f"{leg}_foot").id]),
    }
    return {k: v[[0, 2]] for k, v in points.items()}


def geometry_from_model(model: mujoco.MjModel, leg: str = "FR") -> FourBarGeometry:
    """Read the four-bar of ``leg`` from a compiled four-bar MePed model (body/joint positions, connect anchor)."""
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    p = _leg_points(model, data, leg)
    vecs = {"r0": p["O"] - p["F"], "r1": p["A"] - p["O"], "r2": p["B"] - p["A"], "r3": p["F"] - p["B"]}
    lengths = {k: float(np.linalg.norm(v)) for k, v in vecs.items()}
    angles = {k: math.atan2(v[1], v[0]) for k, v in vecs.items()}
    base = dict(
        **lengths,
        phi=angles["r0"],
        theta1_ref=angles["r1"],
        theta2_ref=angles["r2"],
        theta3_ref=angles["r3"],
        f=(float(p["F"][0]), float(p["F"][1])),
        foot=(float(p["foot"][0]), float(p["foot"][1])),
    )
    theta1 = torch.tensor(angles["r1"], dtype=torch.float64)
    for branch in (1.0, -1.0):
        g = FourBarGeometry(branch=branch, **base)
        t2, t3 = fourbar_angles(theta1, g)
        err = max(abs(_wrap(t2 - angles["r2"]).item()), abs(_wrap(t3 - angles["r3"]).item()))
        if err < 1e-9:
            return g
    raise ValueError(f"the four-bar of {leg} at qpos0 matches neither assembly branch of eq. 2.1-2.6")


@functools.cache
def fourbar_geometry(variant: str = "meped") -> FourBarGeometry:
    """The knee four-bar of ``variant`` (cached), checked to be the same on all four legs."""
    model = load_model(variant, scene=False)
    if model.nbody == 0 or "FR_crank" not in {model.body(i).name for i in range(model.nbody)}:
        raise ValueError(f"variant {variant!r} has no four-bar knee (use 'meped')")
    geoms = [geometry_from_model(model, leg) for leg in LEGS]
    ref = np.array([geoms[0].r0, geoms[0].r1, geoms[0].r2, geoms[0].r3, geoms[0].phi, *geoms[0].foot])
    for leg, g in zip(LEGS[1:], geoms[1:], strict=True):
        if not np.allclose(ref, [g.r0, g.r1, g.r2, g.r3, g.phi, *g.foot], atol=1e-9):
            raise ValueError(f"four-bar of leg {leg} differs from FR; the batched knee needs identical legs")
    return geoms[0]
