"""ZMP on a plane (SPEC §4, eq. 4.1–4.7 with the −N_y fix) against physics and MuJoCo's contact forces."""

import math

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.assets import LEGS, load_model
from meped_rl.gaits.drive import drive_function
from meped_rl.rewards.zmp import virtual_support_frame, zero_moment_point

G = (0.0, 0.0, -9.81)


def _t(*x):
    return torch.tensor(x, dtype=torch.float64)


def test_static_zmp_is_the_projection_of_the_com():
    z = zero_moment_point(_t(0.1, -0.2, 0.3), _t(0, 0, 0), _t(0, 0, 0), 2.0, _t(0, 0, 0), _t(0, 0, 1), G)
    torch.testing.assert_close(z, _t(0.1, -0.2, 0.0))


def test_cart_table_model_and_normal_sign():
    # accelerating forward moves the ZMP back by h a / g (the cart-table model)
    c, a = _t(0.0, 0.0, 0.1), _t(2.0, -1.0, 0.0)
    z = zero_moment_point(c, a, _t(0, 0, 0), 0.3, _t(0, 0, 0), _t(0, 0, 1), G)
    torch.testing.assert_close(z, _t(-0.1 * 2.0 / 9.81, 0.1 * 1.0 / 9.81, 0.0))
    torch.testing.assert_close(z, zero_moment_point(c, a, _t(0, 0, 0), 0.3, _t(0, 0, 0), _t(0, 0, -1), G))


def test_zmp_satisfies_the_moment_balance_of_eq_4_1_on_any_plane():
    gen = torch.Generator().manual_seed(0)
    n = 256
    com = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.1 + _t(0, 0, 0.1)
    acc = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    dl = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.01
    point = torch.randn(n, 3, generator=gen, dtype=torch.float64) * 0.05
    normal = _t(0, 0, 1) + 0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64)
    m = 0.345
    z = zero_moment_point(com, acc, dl, m, point, normal, G)
    unit = normal / normal.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(((z - point) * unit).sum(-1), torch.zeros(n, dtype=torch.float64))  # on plane
    w = m * (_t(*G) - acc)  # F_I + G
    moment = torch.linalg.cross(com - z, w) - dl  # (P_C - P_Z) x (F_I + G) + N_I
    tangential = moment - (moment * unit).sum(-1, keepdim=True) * unit
    assert tangential.abs().max() < 1e-12


def test_support_frame_coordinates_need_minus_n_y():
    # eq. 4.6-4.7 in the support frame: y_Z = y_C - (x_C W_y + N_z)/W_x, z_Z = z_C - (x_C W_z - N_y)/W_x
    gen = torch.Generator().manual_seed(1)
    a, b = _t(-0.05, 0.05, 0.0), _t(0.05, -0.05, 0.0)
    frame = virtual_support_frame(a, b, a, b, a, b, 1.0, G)
    for _ in range(20):
        com = _t(0.01, 0.02, 0.09) + 0.01 * torch.randn(3, generator=gen, dtype=torch.float64)
        acc, dl = torch.randn(3, generator=gen, dtype=torch.float64), 0.02 * torch.randn(3, generator=gen)
        dl = dl.double()
        z = frame.to_local(zero_moment_point(com, acc, dl, 0.345, frame.origin, frame.x, G))
        c = frame.to_local(com)
        w = frame.vector_to_local(0.345 * (_t(*G) - acc))
        n = frame.vector_to_local(-dl)
        assert float(z[0]) == pytest.approx(0.0, abs=1e-15)
        assert float(z[1]) == pytest.approx(float(c[1] - (c[0] * w[1] + n[2]) / w[0]), abs=1e-12)
        assert float(z[2]) == pytest.approx(float(c[2] - (c[0] * w[2] - n[1]) / w[0]), abs=1e-12)
        assert abs(float(z[2] - (c[2] - (c[0] * w[2] + n[1]) / w[0]))) > 1e-6  # the printed +N_y differs


def test_airborne_zmp_is_finite_and_flagged():
    z, singular = zero_moment_point(
        _t(0, 0, 0.1), _t(0.0, 0.0, -9.81), _t(0.01, 0.0, 0.0), 0.345, _t(0, 0, 0), _t(0, 0, 1), G,
        return_singular=True,
    )
    assert bool(singular) and torch.isfinite(z).all()
    _, singular = zero_moment_point(
        _t(0, 0, 0.1), _t(0, 0, 0), _t(0, 0, 0), 0.345, _t(0, 0, 0), _t(0, 0, 1), G, return_singular=True
    )
    assert not bool(singular)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match=r"com_acc must have shape \[\.\.\., 3\]"):
        zero_moment_point(_t(0, 0, 0), _t(0, 0), _t(0, 0, 0), 1.0, _t(0, 0, 0), _t(0, 0, 1), G)


def test_one_plane_and_one_acceleration_broadcast_over_a_batch_of_coms():
    # regression: one plane for a batch of CoMs raised "linalg.cross: inputs must have the same number of dims"
    coms = torch.tensor([[0.01, 0.02, 0.1], [-0.03, 0.0, 0.12], [0.0, 0.05, 0.08]], dtype=torch.float64)
    acc, dl = _t(0.5, -0.2, 0.1), _t(0.001, -0.002, 0.0005)
    batched = zero_moment_point(coms, acc, dl, 0.345, _t(0, 0, 0), _t(0, 0, 1), G)
    assert batched.shape == (3, 3)
    for i in range(3):  # each row equals the unbatched call
        torch.testing.assert_close(batched[i], zero_moment_point(coms[i], acc, dl, 0.345, _t(0, 0, 0), _t(0, 0, 1), G))
    # and one support line for a batch of next lines (mu per row)
    bl, fr = _t(-0.1, 0.1, 0), _t(0.1, -0.1, 0)
    nxt = torch.stack([_t(-0.1, -0.1, 0), _t(-0.1, -0.1, 0.02)])
    frame = virtual_support_frame(bl, fr, bl, fr, nxt, _t(0.1, 0.1, 0), _t(0.0, 0.0), G)
    assert frame.x.shape == (2, 3)
    torch.testing.assert_close(frame.x[0], virtual_support_frame(bl, fr, bl, fr, nxt[0], _t(0.1, 0.1, 0), 0.0, G).x)


# ---- against MuJoCo: ZMP from the body accelerations vs the centre of pressure of the contact forces ----


def _com_and_momentum_rates(model, data, bodies):
    """CoM, CoM acceleration and dL_C/dt from MuJoCo's body accelerations (``cacc``) and inertias."""
    mujoco.mj_rnePostConstraint(model, data)
    acc, vel = np.zeros((len(bodies), 6)), np.zeros((len(bodies), 6))
    for i, b in enumerate(bodies):
        mujoco.mj_objectAcceleration(model, data, mujoco.mjtObj.mjOBJ_BODY, b, acc[i], 0)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, b, vel[i], 0)
    mass, x = model.body_mass[bodies], data.xipos[bodies]
    total = mass.sum()
    com = mass @ x / total
    lin = acc[:, 3:] + model.opt.gravity  # cacc includes the world's -gravity acceleration
    rot = data.ximat[bodies].reshape(-1, 3, 3)
    inertia = rot @ (model.body_inertia[bodies][:, :, None] * rot.transpose(0, 2, 1))
    w, alpha = vel[:, :3], acc[:, :3]
    d_l = (np.cross(x - com, mass[:, None] * lin) + np.einsum("nij,nj->ni", inertia, alpha)
           + np.cross(w, np.einsum("nij,nj->ni", inertia, w))).sum(0)
    return com, mass @ lin / total, d_l, total


def _center_of_pressure(model, data, floor):
    """CoP on the floor plane z = 0 of the contact forces (``mj_contactForce``), and the feet touching it."""
    force, moment, touching = np.zeros(3), np.zeros(3), set()
    for i in range(data.ncon):
        con = data.contact[i]
        if floor not in (con.geom1, con.geom2):
            continue
        f6 = np.zeros(6)
        mujoco.mj_contactForce(model, data, i, f6)
        frame = con.frame.reshape(3, 3)
        sign = 1.0 if con.geom1 == floor else -1.0  # the force acts on geom2, along the normal from geom1
        f, tq = sign * frame.T @ f6[:3], sign * frame.T @ f6[3:]
        force += f
        moment += np.cross(con.pos, f) + tq
        touching.add(con.geom2 if con.geom1 == floor else con.geom1)
    # the point P = (px, py, 0) about which the contact moment M_O - P x F has no horizontal part
    if force[2] <= 0.0:
        return None, touching
    return np.array([-moment[1] / force[2], moment[0] / force[2], 0.0]), touching


@pytest.mark.parametrize("variant", ["simplified", "meped"])
def test_zmp_equals_center_of_pressure_during_a_scripted_walk(variant):
    model = load_model(variant)
    data = mujoco.MjData(model)
    floor = model.geom("floor").id
    feet = {model.geom(f"{leg}_foot_collision").id for leg in LEGS}
    bodies = np.flatnonzero(model.body_rootid == model.body("base").id)
    t = torch.arange(0.0, 3.0, model.opt.timestep, dtype=torch.float64)
    targets = drive_function(t, 0.6, 0.2, 0.35, 0.6).numpy()  # walk, beta = 0.75, period 0.8 s
    errors, errors_plus_ny = [], []
    for k in range(len(t)):
        data.ctrl[:] = targets[k]
        mujoco.mj_forward(model, data)
        cop, touching = _center_of_pressure(model, data, floor)
        if len(touching & feet) >= 3 and t[k] > 0.1:
            com, acc, d_l, mass = _com_and_momentum_rates(model, data, bodies)
            zmp = zero_moment_point(*(torch.from_numpy(v) for v in (com, acc, d_l)), mass,
                                    _t(0, 0, 0), _t(0, 0, 1), tuple(model.opt.gravity)).numpy()
            errors.append(np.linalg.norm(zmp[:2] - cop[:2]))
            # the report's +N_y: on the horizontal support plane (x_s down, z_s = world x) it flips N_x
            flipped = zero_moment_point(*(torch.from_numpy(v) for v in (com, acc, d_l * [-1, 1, 1])), mass,
                                        _t(0, 0, 0), _t(0, 0, 1), tuple(model.opt.gravity)).numpy()
            errors_plus_ny.append(np.linalg.norm(flipped[:2] - cop[:2]))
        mujoco.mj_step(model, data)
    errors = np.array(errors)
    assert len(errors) > 300
    assert np.median(errors) < 1e-3 and np.percentile(errors, 95) < 3e-3
    # measured: simplified ~1e-17 m median; meped ~3e-6 m (its soft four-bar connect leaves a tiny couple)
    assert np.percentile(errors, 95) < 1e-4
    assert np.median(errors_plus_ny) > 1e-3  # measured ~9 mm: the CoP check catches the sign error
    assert math.isfinite(float(np.max(errors)))
