"""The motion command [v_forward, yaw_rate]: schedules followed exactly, seeded per robot, frames vs MuJoCo."""

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.envs import CONTROL_TIMESTEP, CommandConfig, load, make_env
from meped_rl.envs.command import heading_yaw, yaw_rate

SEQUENCE = [(1.0, 0.1, 0.0), (1.5, 0.08, 0.4), (1.0, 0.08, -0.4), (1.0, 0.0, 0.0)]  # straight, left, right, stop
RAMP = 0.3


def _expected(t: float) -> np.ndarray:
    """The sequence's command at time t, written out: hold each segment, ramp linearly into the next."""
    start = 0.0
    previous = np.array(SEQUENCE[0][1:])
    for k, (duration, v, w) in enumerate(SEQUENCE):
        target = np.array([v, w])
        if k > 0 and t < start + RAMP:
            return previous + (t - start) / RAMP * (target - previous)
        if t < start + duration or k == len(SEQUENCE) - 1:
            return target
        start += duration
        previous = target
    raise AssertionError


def test_a_scripted_sequence_is_followed_exactly_by_every_robot():
    env = make_env("walk", seed=3, num_envs=2, time_limit=5.0,
                   command={"sequence": SEQUENCE, "ramp_duration": RAMP})
    td = env.rollout(240, lambda td: td.set("action", torch.zeros(2, 8)), break_when_any_done=False)
    assert not td["next", "done"].any()
    commands = torch.cat([td["command"][:, :1], td["next", "command"]], dim=1).double().numpy()
    expected = np.stack([_expected(k * CONTROL_TIMESTEP) for k in range(commands.shape[1])])
    for robot in commands:
        np.testing.assert_allclose(robot, expected, rtol=0, atol=1e-6)  # float32 observations
    assert commands[0, -1].tolist() == [0.0, 0.0]  # the last segment (stop) is held


def test_resampled_commands_are_seeded_per_robot():
    def commands(seed: int, num_envs: int) -> np.ndarray:
        env = make_env("walk", seed=seed, num_envs=num_envs, time_limit=8.0,
                       command={"segment_duration": (1.0, 2.0), "ramp_duration": 0.4})
        def still(td):  # zero targets: nobody falls, so no episode restarts within the 6 s
            return td.set("action", torch.zeros(num_envs, 8))

        td = env.rollout(300, still, break_when_any_done=False)
        assert not td["next", "done"].any()
        return td["next", "command"].numpy()

    three = commands(10, 3)
    one = commands(11, 1)
    np.testing.assert_array_equal(three[1], one[0])  # robot i is seeded seed + i, whatever the batch
    assert not np.array_equal(three[0], three[1])
    changes = np.abs(np.diff(three[1, :, 0])) > 0
    assert changes.sum() > 10  # several segments and their ramps within the episode


def test_sampled_segments_stand_turn_in_place_and_stay_in_range():
    cfg = CommandConfig(segment_duration=(2.0, 3.0), ramp_duration=0.5, p_stand=0.3, p_turn_in_place=0.3)
    schedule = cfg.schedule(np.random.RandomState(0), 2000.0)
    held = schedule.values[::2]  # the knots at each segment's start (after its ramp)
    assert np.all((held[:, 0] >= 0.0) & (held[:, 0] <= 0.235)) and np.all(np.abs(held[:, 1]) <= 0.5)
    stand = np.all(held == 0.0, axis=1).mean()
    turn_in_place = ((held[:, 0] == 0.0) & (held[:, 1] != 0.0)).mean()
    assert 0.2 < stand < 0.4 and 0.2 < turn_in_place < 0.4
    lengths = np.diff(schedule.times[1::2])  # segment starts
    assert np.all((lengths >= 2.0) & (lengths <= 3.0))
    np.testing.assert_allclose(schedule.times[2::2] - schedule.times[1::2], 0.5)  # ramps
    # a range without 0 never stands
    moving = CommandConfig(forward_range=(0.05, 0.1), p_stand=1.0, p_turn_in_place=0.0, p_straight=0.0)
    moving = moving.schedule(np.random.RandomState(0), 100.0)
    assert np.all(moving.values[:, 0] >= 0.05)


def test_yaw_rate_is_the_world_z_angular_velocity_of_mujoco():
    env = load("walk", random=0)
    env.reset()
    physics = env.physics
    m, d = physics.model.ptr, physics.data.ptr
    rng = np.random.default_rng(0)
    for _ in range(5):
        quat = rng.normal(size=4)
        d.qpos[3:7] = quat / np.linalg.norm(quat)
        d.qvel[3:6] = rng.normal(size=3)
        mujoco.mj_forward(m, d)
        world = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, m.body("base").id, world, 0)  # [rot, lin], world
        assert yaw_rate(d.qvel[3:6], d.qpos[3:7]) == pytest.approx(world[2], abs=1e-12)


def test_heading_yaw_follows_a_turn_and_ignores_pitch():
    half = 0.5 * np.array([0.7, 0.3])  # yaw 0.7 rad, then pitch 0.3 rad about the body y axis
    yaw_q = np.array([np.cos(half[0]), 0.0, 0.0, np.sin(half[0])])
    pitch_q = np.array([np.cos(half[1]), 0.0, np.sin(half[1]), 0.0])
    quat = np.zeros(4)
    mujoco.mju_mulQuat(quat, yaw_q, pitch_q)
    assert heading_yaw(quat) == pytest.approx(0.7, abs=1e-12)


def test_a_ramp_longer_than_a_segment_it_ramps_into_is_refused():
    """The ramp into a segment runs at its start: longer than that segment, the schedule's knots would
    go backwards in time (0.2 s segments with a 0.5 s ramp gave times 0, 0.2, 0.7, 0.4, 0.9)."""
    with pytest.raises(ValueError, match="ramp_duration"):
        CommandConfig(sequence=((0.2, 0.1, 0.0), (0.2, 0.2, 0.0), (1.0, 0.05, 0.0)), ramp_duration=0.5)
    with pytest.raises(ValueError, match="ramp_duration"):
        CommandConfig(segment_duration=(0.1, 0.2), ramp_duration=0.5)
    schedule = CommandConfig(sequence=((0.2, 0.1, 0.0), (0.5, 0.2, 0.0), (0.1, 0.05, 0.0)), ramp_duration=0.5)
    times = schedule.schedule(np.random.RandomState(0), 1.0).times
    assert bool(np.all(np.diff(times) >= 0.0))
