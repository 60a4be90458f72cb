"""The four-bar knee (SPEC §1, eq. 2.1–2.28): loop closure, derivatives, and MuJoCo's closed linkage."""

import math

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.assets import LEGS, actuator_ranges, load_model
from meped_rl.kinematics import (
    fourbar_acceleration,
    fourbar_angles,
    fourbar_geometry,
    fourbar_velocity,
    knee_foot_position,
    loop_residual,
    passive_joint_angles,
)

G = fourbar_geometry("meped")
KNEE_LO, KNEE_HI = actuator_ranges("meped")[1]


def test_geometry_read_from_the_mjcf():
    # the author's link lengths (SPEC §1) and phi = 90 deg, as the model's README states
    assert (G.r0, G.r1, G.r2, G.r3) == pytest.approx((0.01738, 0.025677, 0.017849, 0.02550), abs=2e-6)
    assert G.phi == pytest.approx(math.pi / 2)
    assert G.branch == 1.0


def test_loop_closure_over_the_joint_range_and_the_full_turn():
    theta = torch.linspace(KNEE_LO, KNEE_HI, 20001, dtype=torch.float64) + G.theta1_ref
    assert loop_residual(theta, G).max() <= 1e-9
    full_turn = torch.linspace(-math.pi, math.pi, 20001, dtype=torch.float64)  # Grashof double crank
    assert loop_residual(full_turn, G).max() <= 1e-9


def test_spec_delta_breaks_closure_and_the_law_of_sines_fixes_it():
    # SPEC prints delta = asin(l sin(beta2) / |r3|); the loop closes only with asin(|r2| sin(beta2) / |r3|).
    theta1 = torch.tensor(0.3, dtype=torch.float64)
    psi = theta1 - G.phi + math.pi
    l = torch.sqrt(G.r0**2 + G.r1**2 - 2 * G.r0 * G.r1 * torch.cos(psi))
    beta1 = torch.asin(G.r1 * torch.sin(psi) / l)
    beta2 = torch.acos((G.r2**2 + l**2 - G.r3**2) / (2 * G.r2 * l))

    def residual(delta):
        theta2 = beta2 - beta1 + G.phi - math.pi
        theta3 = -beta1 - delta + G.phi - math.pi
        vecs = [(G.r0, G.phi), (G.r1, theta1), (G.r2, theta2), (G.r3, theta3)]
        x = sum(r * torch.cos(torch.as_tensor(a, dtype=torch.float64)) for r, a in vecs)
        y = sum(r * torch.sin(torch.as_tensor(a, dtype=torch.float64)) for r, a in vecs)
        return math.hypot(x, y)

    assert residual(torch.asin(l * torch.sin(beta2) / G.r3)) > 1e-3
    assert residual(torch.asin(G.r2 * torch.sin(beta2) / G.r3)) < 1e-12
    _, t3 = fourbar_angles(theta1, G)  # the atan2 form equals the arcsine form (mod 2 pi)
    expected = -beta1 - torch.asin(G.r2 * torch.sin(beta2) / G.r3) + G.phi - math.pi
    assert math.remainder(float(t3 - expected), 2 * math.pi) == pytest.approx(0.0, abs=1e-12)


def test_velocity_and_acceleration_match_finite_differences():
    t = torch.linspace(0.0, 1.0, 2001, dtype=torch.float64)
    w = 2 * math.pi * 1.5
    mid, amp = 0.5 * (KNEE_LO + KNEE_HI), 0.5 * (KNEE_HI - KNEE_LO)
    theta1 = mid + amp * torch.sin(w * t)
    omega1 = amp * w * torch.cos(w * t)
    alpha1 = -amp * w**2 * torch.sin(w * t)
    theta2, theta3 = (torch.from_numpy(np.unwrap(a.numpy())) for a in fourbar_angles(theta1, G))
    h = float(t[1] - t[0])
    omega2, omega3 = fourbar_velocity(theta1, omega1, G)
    alpha2, alpha3 = fourbar_acceleration(theta1, omega1, alpha1, G)
    for angle, omega, alpha in ((theta2, omega2, alpha2), (theta3, omega3, alpha3)):
        fd_omega = (angle[2:] - angle[:-2]) / (2 * h)
        fd_alpha = (angle[2:] - 2 * angle[1:-1] + angle[:-2]) / h**2
        assert (fd_omega - omega[1:-1]).abs().max() < 1e-4 * omega.abs().max()
        assert (fd_alpha - alpha[1:-1]).abs().max() < 1e-3 * alpha.abs().max()
    # and autograd of the position agrees with eq. 2.17-2.18 exactly
    th = theta1[:50].clone().requires_grad_()
    dtheta3 = torch.autograd.grad(fourbar_angles(th, G)[1].sum(), th)[0]
    torch.testing.assert_close(dtheta3 * omega1[:50], omega3[:50])


def _settle(knee_targets, seconds=1.0):
    """Hold each knee servo at a target until the closed four-bar settles; return (model, data)."""
    model = load_model("meped")
    data = mujoco.MjData(model)
    mujoco.mj_resetData(model, data)
    for i, leg in enumerate(LEGS):
        data.ctrl[model.actuator(f"{leg}_knee").id] = knee_targets[i]
    for _ in range(int(seconds / model.opt.timestep)):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    return model, data


def test_passive_angles_and_foot_match_the_settled_mujoco_linkage():
    targets = np.array([KNEE_LO + 0.05, -0.1, 0.4, KNEE_HI - 0.05])
    model, data = _settle(targets)
    for leg in LEGS:
        q = {j: data.qpos[model.jnt_qposadr[model.joint(f"{leg}_{j}").id]] for j in ("knee", "coupler", "shin")}
        coupler, shin = passive_joint_angles(torch.tensor(q["knee"], dtype=torch.float64), G)
        # MuJoCo's connect is soft (solref 4 ms): measured differences are <= 1e-5 rad and 1e-6 m
        assert float(coupler) == pytest.approx(q["coupler"], abs=1e-4)
        assert float(shin) == pytest.approx(q["shin"], abs=1e-4)
        thigh = model.body(f"{leg}_thigh").id
        rot, origin = data.xmat[thigh].reshape(3, 3), data.xpos[thigh]
        foot = rot.T @ (data.site_xpos[model.site(f"{leg}_foot").id] - origin)
        ours = knee_foot_position(torch.tensor(q["knee"], dtype=torch.float64), G).numpy()
        assert np.abs(ours - foot[[0, 2]]).max() < 1e-5
        assert abs(foot[1]) < 1e-9  # the linkage stays in the thigh's (x, z) plane
