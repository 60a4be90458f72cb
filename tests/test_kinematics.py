"""FK chain from the MJCF against MuJoCo's own kinematics (site_xpos, subtree_com)."""

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.assets import FOOT_SITES, VARIANTS, actuator_ranges, load_model
from meped_rl.kinematics import (
    base_dimensions,
    center_of_mass,
    foot_positions,
    get_kinematics,
    heading_to_world,
    model_gravity,
    yaw,
    yaw_rate,
)
from meped_rl.kinematics.chain import UPSTREAM_JOINT_TYPE_MAP


def test_upstream_joint_type_map_still_needs_the_int_rekeying():
    # If this fails, pytorch-kinematics fixed its MJCF joint-type lookup: drop the workaround in
    # meped_rl/kinematics/chain.py (and this test).
    with pytest.raises(KeyError):
        UPSTREAM_JOINT_TYPE_MAP[np.int32(mujoco.mjtJoint.mjJNT_HINGE)]


def _random_states(variant, n, rng):
    lo, hi = actuator_ranges(variant).T
    q = rng.uniform(lo, hi, size=(n, 8))
    pos = rng.uniform(-1.0, 1.0, size=(n, 3))
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return q, pos, quat


def _mujoco_truth(variant, q, pos, quat):
    """Set every hinge from our joint expansion, the free joint from the pose; read MuJoCo's FK."""
    model = load_model(variant)
    data = mujoco.MjData(model)
    kin = get_kinematics(variant, torch.float64)
    full = kin.full_joint_angles(torch.as_tensor(q)).numpy()
    adr = np.array([model.jnt_qposadr[model.joint(j).id] for j in kin.joint_names])
    root = model.jnt_qposadr[model.joint("root").id]
    sites = [model.site(s).id for s in FOOT_SITES]
    feet, com, closure = [], [], []
    for i in range(len(q)):
        data.qpos[adr] = full[i]
        data.qpos[root:root + 3], data.qpos[root + 3:root + 7] = pos[i], quat[i]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        feet.append(data.site_xpos[sites].copy())
        com.append(data.subtree_com[model.body("base").id].copy())
        for e in range(model.neq):
            if model.eq_type[e] == mujoco.mjtEq.mjEQ_CONNECT:
                b1, b2 = model.eq_obj1id[e], model.eq_obj2id[e]
                p1 = data.xpos[b1] + data.xmat[b1].reshape(3, 3) @ model.eq_data[e, 0:3]
                p2 = data.xpos[b2] + data.xmat[b2].reshape(3, 3) @ model.eq_data[e, 3:6]
                closure.append(np.linalg.norm(p1 - p2))
    return np.array(feet), np.array(com), np.array(closure)


@pytest.mark.parametrize("variant", VARIANTS)
def test_fk_and_com_match_mujoco_over_random_configurations(variant):
    rng = np.random.default_rng(0)
    q, pos, quat = _random_states(variant, 1000, rng)
    feet_mj, com_mj, closure = _mujoco_truth(variant, q, pos, quat)
    args = [torch.as_tensor(x) for x in (q, pos, quat)]
    feet = foot_positions(*args, variant=variant).numpy()
    com = center_of_mass(*args, variant=variant).numpy()
    assert np.abs(feet - feet_mj).max() < 1e-6
    assert np.abs(com - com_mj).max() < 1e-6
    # float32 inputs give float32 results within the same tolerance
    feet32 = foot_positions(*(a.float() for a in args), variant=variant)
    assert feet32.dtype == torch.float32 and np.abs(feet32.numpy() - feet_mj).max() < 1e-6
    if variant == "meped":  # the four-bar's passive angles close every loop
        assert closure.max() < 1e-9


@pytest.mark.parametrize("variant", VARIANTS)
def test_fk_gradient_matches_finite_differences(variant):
    rng = np.random.default_rng(1)
    q, pos, quat = (torch.as_tensor(x).requires_grad_() for x in _random_states(variant, 3, rng))
    torch.autograd.gradcheck(lambda a, b, c: foot_positions(a, b, c, variant=variant), (q, pos, quat))
    torch.autograd.gradcheck(lambda a: center_of_mass(a, variant=variant), (q,))


def test_batched_over_any_leading_shape():
    q = torch.zeros(2, 3, 5, 8)
    pos = torch.zeros(2, 3, 5, 3)
    quat = torch.tensor([1.0, 0, 0, 0]).expand(2, 3, 5, 4)
    feet = foot_positions(q, pos, quat)
    assert feet.shape == (2, 3, 5, 4, 3)
    torch.testing.assert_close(feet[1, 2, 4], foot_positions(q[0, 0, 0]))
    assert center_of_mass(q, variant="meped").shape == (2, 3, 5, 3)


def test_bad_input_names_the_problem():
    with pytest.raises(ValueError, match=r"joint_pos must have shape \[\.\.\., 8\]"):
        foot_positions(torch.zeros(3, 7))
    with pytest.raises(ValueError, match="base_pos"):
        foot_positions(torch.zeros(3, 8), torch.zeros(2, 3), torch.zeros(3, 4))
    with pytest.raises(ValueError, match="NaN"):
        foot_positions(torch.full((8,), float("nan")))
    with pytest.raises(ValueError, match="both"):
        foot_positions(torch.zeros(8), torch.zeros(3))
    with pytest.raises(ValueError, match="unknown MePed variant"):
        foot_positions(torch.zeros(8), variant="quadruped")


def test_base_dimensions_from_the_collision_outline():
    model = load_model("simplified")
    half = model.geom("base_collision").size[:2]
    assert base_dimensions("simplified") == pytest.approx(tuple(2 * half))


def test_yaw_is_the_heading_of_the_body_x_axis_and_turns_heading_vectors_into_the_world():
    rng = np.random.default_rng(3)
    quat = rng.normal(size=(200, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    mats = np.zeros((200, 9))
    for q, m in zip(quat, mats, strict=True):
        mujoco.mju_quat2Mat(m, q)
    x_axis = mats.reshape(-1, 3, 3)[:, :, 0]  # body x in the world
    heading = x_axis[:, :2] / np.linalg.norm(x_axis[:, :2], axis=1, keepdims=True)
    psi = yaw(torch.from_numpy(quat))
    np.testing.assert_allclose(torch.stack([psi.cos(), psi.sin()], 1).numpy(), heading, atol=1e-12)
    v = torch.tensor([0.1, -0.02], dtype=torch.float64)  # broadcast: one vector, 200 orientations
    world = heading_to_world(v, torch.from_numpy(quat))
    assert world.shape == (200, 3) and bool((world[:, 2] == 0).all())
    left = np.stack([-heading[:, 1], heading[:, 0]], 1)
    np.testing.assert_allclose(world[:, :2].numpy(), 0.1 * heading - 0.02 * left, atol=1e-12)
    assert model_gravity("simplified") == tuple(load_model("simplified").opt.gravity)


def test_yaw_rate_is_the_world_z_angular_velocity_and_the_yaw_derivative_when_upright():
    rng = np.random.default_rng(4)
    dt = 1e-6
    for k in range(50):
        quat = rng.normal(size=4) if k < 25 else np.array([1.0, *(0.002 * rng.normal(size=2)), rng.normal()])
        quat /= np.linalg.norm(quat)
        omega = rng.normal(size=3)  # body-frame angular velocity (MuJoCo's free-joint qvel[3:6])
        world = np.zeros(3)
        mujoco.mju_rotVecQuat(world, omega, quat)
        rate = float(yaw_rate(torch.from_numpy(omega), torch.from_numpy(quat)))
        assert rate == pytest.approx(world[2], abs=1e-12)
        if k >= 25:  # nearly upright: the heading turns at that rate
            later = quat.copy()
            mujoco.mju_quatIntegrate(later, omega, dt)
            psi = yaw(torch.from_numpy(np.stack([quat, later])))
            finite = float(torch.atan2(torch.sin(psi[1] - psi[0]), torch.cos(psi[1] - psi[0]))) / dt
            assert rate == pytest.approx(finite, rel=0.02, abs=0.02)


def test_world_to_heading_inverts_heading_to_world_and_drops_the_vertical():
    from meped_rl.kinematics import heading_to_world, world_to_heading

    psi = torch.linspace(-3.0, 3.0, 7, dtype=torch.float64)
    quat = torch.stack([torch.cos(psi / 2), 0 * psi, 0 * psi, torch.sin(psi / 2)], -1)
    f64 = torch.float64
    vec = torch.stack([torch.linspace(-1, 1, 7, dtype=f64), torch.linspace(0.5, -0.3, 7, dtype=f64)], -1)
    world = heading_to_world(vec, quat) + torch.tensor([0.0, 0.0, 0.7], dtype=torch.float64)
    torch.testing.assert_close(world_to_heading(world, quat), vec)
    # along the heading (cos psi, sin psi) is (1, 0); to its left (-sin psi, cos psi) is (0, 1)
    along = torch.stack([torch.cos(psi), torch.sin(psi), 0 * psi], -1)
    torch.testing.assert_close(world_to_heading(along, quat), torch.tensor([[1.0, 0.0]], dtype=f64).expand(7, 2))
