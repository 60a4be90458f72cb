"""The stance gate (meped_rl.modules.stance): its blend against the smoothstep's closed form, the network's targets
untouched while walking, the robot at rest in MuJoCo after a stop, and its TensorDict contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.command_limits import STAND_SPEED, STAND_YAW_RATE
from meped_rl.envs import CONTROL_TIMESTEP, get_physics, make_env
from meped_rl.gaits.controller import GaitInverse
from meped_rl.modules.actor import (
    LOOKAHEAD_KEY,
    STANCE_BLEND_KEY,
    SpeedLoopActionRecord,
    StanceGateModule,
    make_dnn_cpg_actor,
    with_heading_hold,
    with_speed_loop,
    with_stance,
)
from meped_rl.modules.heading_hold import HeadingHold
from meped_rl.modules.speed_loop import SpeedEstimator, SpeedLoop
from meped_rl.modules.stance import StanceGate

DT = CONTROL_TIMESTEP
STAND = torch.tensor([[0.0, 0.0]])
WALK = torch.tensor([[0.1, 0.0]])


def test_a_stop_blends_into_the_pose_along_the_smoothstep_and_a_start_back_out():
    gate = StanceGate(DT, blend_time=0.2, pose=torch.full((8,), 0.3))  # 10 steps of 0.1
    action = torch.linspace(-0.5, 0.5, 8).unsqueeze(0)
    blend = gate.initial_state(WALK)
    assert blend.tolist() == [[0.0]]
    for k in range(1, 13):
        out, blend, _ = gate(STAND, action, blend)
        b = min(1.0, 0.1 * k)
        s = 3 * b * b - 2 * b ** 3
        torch.testing.assert_close(blend, torch.tensor([[b]]))
        torch.testing.assert_close(out, (1 - s) * action + s * 0.3)
    assert torch.equal(out, torch.full((1, 8), 0.3))  # at rest: the pose itself
    for k in range(1, 11):
        out, blend, _ = gate(WALK, action, blend)
        torch.testing.assert_close(blend, torch.tensor([[max(0.0, 1.0 - 0.1 * k)]]))
    assert torch.equal(out, action)


def test_walking_targets_pass_bit_for_bit_and_a_standing_start_stands_from_the_first_step():
    gate = StanceGate(DT)
    action = torch.randn(5, 8)
    command = torch.tensor([[0.1, 0.0], [0.02, 0.0], [0.0, 0.3], [0.0, -0.06], [0.011, 0.049]])
    out, blend, _ = gate(command, action, gate.initial_state(command))
    assert torch.equal(out[:4], action[:4])  # walking commands: the network's own targets
    assert blend[:4].eq(0).all()
    assert torch.equal(out[4], torch.zeros(8)) and float(blend[4]) == 1.0  # standing from the start


def test_the_targets_rate_stays_within_the_smoothsteps_slope():
    # d/db (3b^2 - 2b^3) peaks at 1.5: a blend of T seconds moves a target at most 1.5 |a - pose| dt / T a step
    gate = StanceGate(DT, blend_time=0.5)
    action = torch.ones(1, 8)
    blend, outs = gate.initial_state(WALK), []
    for _ in range(40):
        out, blend, _ = gate(STAND, action, blend)
        outs.append(out)
    steps = torch.diff(torch.cat(outs), dim=0).abs()
    assert float(steps.max()) <= 1.5 * DT / 0.5 + 1e-6
    assert float(torch.diff(steps[:, 0]).abs().max()) < 0.01  # no jump in the rate either


def test_the_lookahead_is_blended_as_the_gate_will_be_and_row_0_is_the_action():
    gate = StanceGate(DT, blend_time=0.1)  # 5 steps
    action = torch.full((1, 8), 0.4)
    lookahead = torch.full((1, 4, 8), 0.4)
    out, blend, ahead = gate(STAND, action, torch.tensor([[0.2]]), lookahead)
    assert torch.equal(ahead[:, 0], out)
    b = torch.tensor([0.4, 0.6, 0.8, 1.0])
    torch.testing.assert_close(ahead[0, :, 0], 0.4 * (1 - (3 * b ** 2 - 2 * b ** 3)))


def test_both_locomotion_layers_stand_at_the_same_commands():
    inverse = GaitInverse("simplified")
    gate = StanceGate(DT)
    for v in (0.0, STAND_SPEED * 0.99, STAND_SPEED, 0.05):
        for w in (0.0, -STAND_YAW_RATE * 0.99, STAND_YAW_RATE, 0.3):
            command = torch.tensor([[v, w]])
            walking = bool(inverse(command)[2][0])
            assert bool(gate.standing(command)[0]) == (not walking), (v, w)


@pytest.mark.parametrize("kwargs, match", [({"dt": 0.0}, "dt"), ({"blend_time": -1.0}, "blend_time"),
                                           ({"stand_speed": float("nan")}, "stand_speed"),
                                           ({"stand_yaw_rate": True}, "stand_yaw_rate"),
                                           ({"pose": torch.zeros(2, 8)}, "pose"), ({"action_dim": 0}, "action_dim")])
def test_bad_settings_are_refused_naming_them(kwargs, match):
    with pytest.raises(ValueError, match=match):
        StanceGate(**{"dt": DT, **kwargs})


def test_bad_inputs_are_refused_naming_them():
    gate = StanceGate(DT)
    with pytest.raises(ValueError, match="command"):
        gate(torch.zeros(1, 3), torch.zeros(1, 8), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="finite"):
        gate(torch.tensor([[float("nan"), 0.0]]), torch.zeros(1, 8), torch.zeros(1, 1))
    with pytest.raises(ValueError, match="action"):
        gate(STAND, torch.zeros(1, 6), torch.zeros(1, 1))


def test_scripts_and_matches_eager():
    eager = StanceGate(DT, blend_time=0.3)
    scripted = torch.jit.script(eager)
    args = (torch.tensor([[0.0, 0.0], [0.1, 0.2]]), torch.randn(2, 8), torch.tensor([[0.5], [0.5]]))
    for a, b in zip(eager(*args)[:2], scripted(*args)[:2], strict=True):
        assert torch.equal(a, b)


def _policy(env, kind):
    core = make_dnn_cpg_actor(env, num_oscillators=4, motion_hidden=[8], robot_hidden=[8], mlp_hidden=[8],
                              horizon=2).core
    hold = HeadingHold(DT)
    if kind == "actor":
        base = make_dnn_cpg_actor(env, core=core, horizon=2)
    elif kind == "hold":
        base = with_heading_hold(core, hold, horizon=2)
    else:
        base = with_speed_loop(core, SpeedEstimator(5), SpeedLoop(DT), hold, horizon=2)
    return with_stance(base, StanceGate(DT, blend_time=0.2))


def test_a_robot_told_to_stop_comes_to_rest_in_mujoco():
    torch.manual_seed(0)
    env = make_env("walk", num_envs=2, seed=3, time_limit=10.0,
                   command={"sequence": ((1.0, 0.1, 0.0), (2.0, 0.0, 0.0)), "ramp_duration": 0.0})
    policy = _policy(env, "hold")
    env.append_transform(policy.make_tensordict_primer())
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(150, policy, break_when_any_done=False)  # 1 s walking, then 2 s told to stand
    walking = td["action"][:, 10:50]
    assert float((walking - walking.mean(1, keepdim=True)).abs().max()) > 0.05  # it was stepping
    assert torch.equal(td["action"][:, 70:], torch.zeros(2, 80, 8))  # the pose from 0.2 s after the stop
    for robot in range(2):  # MuJoCo's own velocities of the robot standing in its pose
        data = get_physics(env, robot).data
        assert np.abs(data.qvel[:3]).max() < 1e-3  # m/s of the base
        assert np.abs(data.qvel[6:]).max() < 1e-2  # rad/s of the joints
    env.close()


@pytest.mark.parametrize("kind", ["actor", "hold", "speed"])
def test_the_gate_follows_the_actor_and_carries_its_state_in_every_policy(kind):
    env = make_env("walk", num_envs=2, seed=0, time_limit=10.0, command={"fixed": (0.0, 0.0)})
    policy = _policy(env, kind)
    modules = list(policy.module)
    gate_at = next(i for i, m in enumerate(modules) if isinstance(m, StanceGateModule))
    assert type(modules[gate_at - 1]).__name__ == "DNNCPGActor"
    if kind == "speed":  # the speed loop's record keeps the targets that were sent: the gated ones
        assert isinstance(modules[gate_at + 1], SpeedLoopActionRecord)
    env.append_transform(policy.make_tensordict_primer())
    with torch.no_grad():
        td = env.rollout(5, policy, break_when_any_done=False)
    assert torch.equal(td["action"], torch.zeros(2, 5, 8))
    assert torch.equal(td[LOOKAHEAD_KEY], torch.zeros(2, 5, 2, 8))
    assert td["next", *STANCE_BLEND_KEY].eq(1.0).all()
    torch.testing.assert_close(td[STANCE_BLEND_KEY][:, 1:], td["next", *STANCE_BLEND_KEY][:, :-1])
    env.close()


def test_missing_state_after_the_first_step_is_an_error_and_a_policy_without_an_actor_is_refused():
    env = make_env("walk", num_envs=1, seed=0, time_limit=0.2, command={"fixed": (0.0, 0.0)})
    policy = _policy(env, "actor")
    td = policy.module[0](env.reset())  # the actor's first step
    td["is_init"] = torch.zeros_like(td["is_init"])
    with pytest.raises(KeyError, match="stance"):
        policy.module[1](td)
    with pytest.raises(TypeError, match="DNNCPGActor"):
        with_stance(StanceGateModule(StanceGate(DT)), StanceGate(DT))
    env.close()
