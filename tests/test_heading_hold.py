"""The heading hold (meped_rl.modules.heading_hold): its heading against MuJoCo's rotation matrix, its closed loop
against the analytic fixed point of a yaw-rate plant with a constant disturbance, and its TensorDict contract in
the MePed env."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.modules.actor import HOLD_COMMAND_KEY, HOLD_STATE_KEY, make_dnn_cpg_actor, with_heading_hold
from meped_rl.modules.heading_hold import HeadingHold, heading

DT = CONTROL_TIMESTEP


def test_heading_is_the_ground_projection_of_mujocos_body_x_axis():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= rng.uniform(0.5, 2.0, size=(200, 1))  # not normalised: the heading must not care
    expected = []
    for quat in q:
        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, quat / np.linalg.norm(quat))
        x_axis = mat.reshape(3, 3)[:, 0]
        expected.append(math.atan2(x_axis[1], x_axis[0]))
    got = heading(torch.tensor(q, dtype=torch.float64)).numpy()
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - np.array(expected)))), 0.0, atol=1e-12)


def close_loop(hold: HeadingHold, w_cmd: float, bias: float, gain: float = 1.0, steps: int = 3000):
    """Plant: the heading advances by (gain * w_out + bias) dt per step; returns (the heading each step's loop
    saw, states, outputs)."""
    psi = 0.3
    state = hold.initial_state(yaw_quaternion(psi))
    command = torch.tensor([0.1, w_cmd])
    headings, states, outputs = [], [], []
    for _ in range(steps):
        out, state = hold(command, yaw_quaternion(psi), state)
        headings.append(psi)
        psi = psi + (gain * float(out[1]) + bias) * hold.dt
        states.append(state)
        outputs.append(out)
    return np.array(headings), torch.stack(states), torch.stack(outputs)


def yaw_quaternion(psi: float) -> torch.Tensor:
    return torch.tensor([math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)], dtype=torch.float64)


@pytest.mark.parametrize("w_cmd", [0.0, 0.3, -0.2])
def test_proportional_hold_turns_a_rate_disturbance_into_a_constant_offset(w_cmd):
    # fixed point of e_k: the heading advances at w_cmd, so gain * (w_cmd + k_p e) + bias = w_cmd
    bias, gain, k_p = 0.05, 0.6, 1.5
    hold = HeadingHold(DT, k_p=k_p, k_i=0.0)
    headings, _, _ = close_loop(hold, w_cmd, bias, gain)
    target = 0.3 + w_cmd * DT * np.arange(1, len(headings) + 1)  # the integral of the command
    offset = target - headings
    expected = ((w_cmd - bias) / gain - w_cmd) / k_p
    assert offset[-1] == pytest.approx(expected, abs=1e-6)
    rate = (headings[-1] - headings[-1001]) / (1000 * DT)
    assert rate == pytest.approx(w_cmd, abs=1e-6)  # open loop it would be gain * w_cmd + bias
    assert abs(gain * w_cmd + bias - w_cmd) > 0.04


def test_integral_term_removes_the_offset():
    hold = HeadingHold(DT, k_p=1.0, k_i=0.5)
    headings, states, outputs = close_loop(hold, 0.0, bias=0.05, steps=6000)
    assert headings[-1] + (float(outputs[-1, 1]) + 0.05) * DT - 0.3 == pytest.approx(0.0, abs=1e-5)
    assert float(hold.k_i * states[-1, 1]) == pytest.approx(-0.05, abs=1e-5)  # the integral cancels the bias
    assert float(outputs[-1, 1]) == pytest.approx(-0.05, abs=1e-5)


def test_a_turn_the_plant_cannot_follow_saturates_without_windup():
    hold = HeadingHold(DT, k_p=2.0, k_i=0.5, max_error=0.4)
    headings, states, outputs = close_loop(hold, 0.3, bias=0.0, gain=0.0, steps=500)  # the plant never turns
    error = torch.remainder(states[:, 0] - torch.tensor(headings) + math.pi, 2 * math.pi) - math.pi
    assert float(error.abs().max()) <= 0.4 + 1e-9
    assert float(states[:, 1].abs().max()) <= hold.max_integral + 1e-9
    assert torch.all(outputs[20:, 1] == 0.5)  # clipped at the trained range
    # the plant starts turning: the error is back within 0.05 rad in 5 s (the clipped output closes 0.4 rad at
    # 0.2 rad/s, then the integral unwinds), not after minutes of unwinding an unclipped integral (0.4 rad x 10 s)
    state, psi = states[-1], headings[-1]
    for _ in range(250):
        out, state = hold(torch.tensor([0.1, 0.3]), yaw_quaternion(psi), state)
        psi += float(out[1]) * DT
    assert abs(math.remainder(float(state[0]) - psi, 2 * math.pi)) < 0.05


def test_error_wraps_across_pi():
    hold = HeadingHold(DT, k_p=1.0, k_i=0.0)
    state = torch.tensor([math.pi - 0.01, 0.0])
    out, _ = hold(torch.tensor([0.1, 0.0]), yaw_quaternion(-math.pi + 0.01), state)
    assert float(out[1]) == pytest.approx(-0.02, abs=1e-6)  # 0.02 rad to the right, not 2 pi - 0.02 to the left


def test_standing_passes_unchanged_and_resets_the_target():
    hold = HeadingHold(DT, k_p=1.0, k_i=0.5)
    state = torch.tensor([[1.0, 0.3], [1.0, 0.3]])
    command = torch.tensor([[0.0, 0.0], [0.0, 0.2]])  # stand; turn in place (held)
    q = torch.stack([yaw_quaternion(0.2), yaw_quaternion(0.2)]).float()
    out, nxt = hold(command, q, state)
    assert torch.equal(out[0], command[0])
    assert nxt[0].tolist() == pytest.approx([0.2, 0.0])
    assert float(out[1, 1]) > 0.2 and float(out[1, 0]) == 0.0


@pytest.mark.parametrize("kwargs", [{"dt": 0.0}, {"dt": DT, "k_p": -1.0}, {"dt": DT, "k_i": float("nan")},
                                    {"dt": DT, "max_error": 0.0}, {"dt": DT, "yaw_rate_range": (0.1, 0.5)},
                                    {"dt": DT, "k_p": True}, {"dt": True}, {"dt": DT, "k_i": "0.5"},
                                    {"dt": DT, "max_error": torch.tensor(0.5)},
                                    {"dt": DT, "yaw_rate_range": (-0.5, True)},
                                    {"dt": DT, "yaw_rate_range": (-0.5, 0.0, 0.5)}])
def test_bad_arguments_are_errors_naming_them(kwargs):
    with pytest.raises(ValueError, match="HeadingHold"):
        HeadingHold(**kwargs)


@pytest.mark.parametrize("quaternion", [[float("nan"), 0.0, 0.0, 1.0], [1.0, 0.0, float("inf"), 0.0], [0.0] * 4])
def test_an_orientation_without_a_heading_is_an_error_naming_it(quaternion):
    # its heading would be NaN (or an arbitrary 0), and reach the DNN-CPG's command as if the policy had failed
    eager = HeadingHold(DT, k_p=1.0, k_i=0.2)
    scripted = torch.jit.script(eager)
    good = yaw_quaternion(0.1).float()
    bad = torch.stack([good, torch.tensor(quaternion)])
    state = eager.initial_state(torch.stack([good, good]))
    for hold, error in ((eager, ValueError), (scripted, torch.jit.Error)):
        with pytest.raises(error, match="HeadingHold: the orientation input"):
            hold(torch.tensor([[0.1, 0.0], [0.1, 0.0]]), bad, state)
        with pytest.raises(error, match="HeadingHold: the orientation input"):
            hold.initial_state(bad)


def test_scripts_and_matches_eager():
    eager = HeadingHold(DT, k_p=1.0, k_i=0.2)
    hold = torch.jit.script(eager)
    state = hold.initial_state(yaw_quaternion(0.1).float())
    out, nxt = hold(torch.tensor([0.1, 0.0]), yaw_quaternion(0.15).float(), state)
    # e = -0.05 rad, s = e dt: k_p e + k_i s
    assert float(out[1]) == pytest.approx(-0.05 + 0.2 * -0.05 * DT, abs=1e-6)
    for a, b in zip((out, nxt), eager(torch.tensor([0.1, 0.0]), yaw_quaternion(0.15).float(), state), strict=True):
        assert torch.equal(a, b)


def test_policy_in_the_env_keeps_the_command_and_carries_its_state():
    env = make_env("walk", num_envs=2, seed=0, time_limit=0.2, command={"fixed": (0.1, 0.0)})
    core = make_dnn_cpg_actor(env, num_oscillators=4, motion_hidden=[8], robot_hidden=[8], mlp_hidden=[8]).core
    policy = with_heading_hold(core, HeadingHold(DT, k_p=2.0, k_i=0.0))
    env.append_transform(policy.make_tensordict_primer())
    td = env.rollout(6, policy, break_when_any_done=False)
    assert torch.equal(td["command"], torch.tensor([0.1, 0.0]).expand(2, 6, 2))  # the env's command, untouched
    psi = heading(td["orientation"])
    # first step: the target is the initial heading; every step the loop's yaw command is k_p times the error
    np.testing.assert_allclose(td["next", *HOLD_STATE_KEY][:, 0, 0], psi[:, 0], atol=1e-6)
    expected = (2.0 * (td["next", *HOLD_STATE_KEY][..., 0] - psi)).clamp(-0.5, 0.5)
    np.testing.assert_allclose(td[HOLD_COMMAND_KEY][..., 1], expected, atol=1e-5)
    np.testing.assert_allclose(td[HOLD_STATE_KEY][:, 1:], td["next", *HOLD_STATE_KEY][:, :-1])  # carried by the primer
    assert td[HOLD_COMMAND_KEY][:, 1:, 1].abs().max() > 0  # the robot turned, and the loop answered


def test_missing_state_after_the_first_step_is_an_error():
    env = make_env("walk", num_envs=1, seed=0, time_limit=0.2, command={"fixed": (0.1, 0.0)})
    core = make_dnn_cpg_actor(env, num_oscillators=4, motion_hidden=[8], robot_hidden=[8], mlp_hidden=[8]).core
    policy = with_heading_hold(core, HeadingHold(DT))
    td = env.reset()
    td["is_init"] = torch.zeros_like(td["is_init"])
    with pytest.raises(KeyError, match="heading_hold"):
        policy.module[0](td)
