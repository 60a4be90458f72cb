"""Servo power and cost of transport (SPEC §5) against MuJoCo's actuator forces and joint velocities."""


import numpy as np
import pytest
import torch

from meped_rl.assets import ACTUATOR_NAMES, total_mass
from meped_rl.envs import make_env
from meped_rl.envs.torchrl_env import get_physics
from meped_rl.gaits.drive import drive_function
from meped_rl.kinematics import model_gravity
from meped_rl.rewards import SG90_TORQUE_CONSTANT, SG90_VOLTAGE, cost_of_transport, servo_power


def test_power_and_cot_guards():
    tau, vel = torch.tensor([0.1, -0.1, 0.05]), torch.tensor([1.0, 2.0, -1.0])
    p_mech, p_elec = servo_power(tau, vel)
    assert float(p_mech) == pytest.approx(0.1)  # negative tau*omega (braking) is not recovered
    assert float(p_elec) == pytest.approx(0.25 * SG90_VOLTAGE / SG90_TORQUE_CONSTANT)  # |tau| V / k_m
    cot = cost_of_transport(tau, vel, 0.345, torch.tensor(0.0), 9.81)  # v = 0: clipped at 1 cm/s, finite
    assert float(cot) == pytest.approx((0.1 + float(p_elec)) / (0.345 * 9.81 * 0.01))
    with pytest.raises(ValueError, match="leading shape"):
        cost_of_transport(tau, vel, 0.345, torch.zeros(2), 9.81)
    with pytest.raises(ValueError, match="gravity"):
        cost_of_transport(tau, vel, 0.345, torch.tensor(0.1), 0.0)
    with pytest.raises(ValueError, match="must match"):
        servo_power(tau, vel[:2])


@pytest.mark.parametrize("variant", ["simplified", "meped"])
def test_mechanical_power_matches_mujoco_and_gait_cot_is_plausible(variant):
    env = make_env("walk", variant, seed=0, num_envs=2, reward="locomotion")
    td = env.reset()
    physics = get_physics(env, 0)
    model = physics.model
    dofs = [model.jnt_dofadr[model.actuator(a).trnid[0]] for a in ACTUATOR_NAMES]
    t = torch.arange(1, 151) * 0.02
    actions = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
    ours, truth, power, dist = [], [], [], 0.0
    start = td["base_pos"][0, :2].double().numpy()
    for k, a in enumerate(actions):
        td["action"] = a.expand(2, 8)
        step = env.step(td)
        nxt = step["next"][0]  # robot 0
        p_mech, _ = servo_power(nxt["actuator_force"].double(), nxt["joint_vel"].double())
        ours.append(float(p_mech))
        # MuJoCo's generalized actuator force on each actuated dof times that dof's velocity
        truth.append(float(np.clip(physics.data.qfrc_actuator[dofs] * physics.data.qvel[dofs], 0, None).sum()))
        if k >= 50:  # after the first steps from rest
            power.append(float(nxt["reward_info", "power"]))
        td = env.step_mdp(step)
    np.testing.assert_allclose(ours, truth, rtol=1e-4, atol=1e-6)
    dist = float(np.linalg.norm(nxt["base_pos"][:2].double().numpy() - start))
    speed = dist / (len(actions) * 0.02)
    g = np.linalg.norm(model_gravity(variant))
    cot = np.mean(power) / (total_mass(variant) * g * speed)  # energy per weight per distance
    # measured ~42 (6.6-7.1 W at 4.5-5 cm/s) for this 0.35 kg servo robot: the SG90s' holding current dominates
    assert speed > 0.01 and 5.0 < cot < 100.0
