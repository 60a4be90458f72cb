"""The motion command [v_forward, yaw_rate]: schedules followed exactly, seeded per robot, frames vs MuJoCo."""

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.envs import CONTROL_TIMESTEP, CommandConfig, load, make_env
from meped_rl.envs.command import envelope_speed, heading_yaw, yaw_rate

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


# ---- the command envelope: commands outside the supported range get a clear error ------------------------
def test_the_supported_envelope_is_the_slowest_measured_cap_of_both_variants_and_directions():
    """Independent truth: the committed MuJoCo measurements of the gait library and its finer envelope grid
    (``tests/test_gait_library.py`` re-measures rows of both); each knot is the running minimum over |yaw rate|
    of the lowest of the four caps (two variants, two turning directions), rounded down to the mm/s."""
    from meped_rl.envs.command import SUPPORTED_ENVELOPE
    from meped_rl.gaits.library import command_envelope

    rates = tuple(round(0.05 * k, 2) for k in range(11))
    caps = {(variant, sign): dict(command_envelope(variant, tuple(sign * w for w in rates)))
            for variant in ("simplified", "meped") for sign in (1.0, -1.0)}
    lowest = np.minimum.accumulate([min(c[s * w] for (_, s), c in caps.items()) for w in rates])
    expected = np.floor(lowest * 1000.0 + 1e-9) / 1000.0
    knots = dict(SUPPORTED_ENVELOPE)
    from meped_rl.envs.command import envelope_speed

    np.testing.assert_allclose(envelope_speed(np.array(rates)), expected, atol=1e-12)
    assert set(knots) <= set(rates)  # the knots are measured yaw rates (the merged ones are equal)
    # the box's fast corners are infeasible: at 0.4 rad/s no gait reaches even 0.21 m/s, straight ahead 0.24
    assert max(c[s * 0.4] for (_, s), c in caps.items()) < 0.21 < 0.24 <= min(c[0.0] for c in caps.values())


def test_commands_above_the_envelope_are_refused_naming_it():
    cfg = CommandConfig(envelope=True)
    with pytest.raises(ValueError, match=r"above the command envelope's 0\.188 m/s at yaw_rate 0\.5"):
        CommandConfig(envelope=True, fixed=(0.235, 0.5))  # the old box's corner
    with pytest.raises(ValueError, match="command.sequence\\[1\\].*envelope"):
        CommandConfig(envelope=True, sequence=((1.0, 0.1, 0.0), (1.0, 0.2, -0.4)))
    assert cfg.validate([0.188, -0.5]).tolist() == [0.188, -0.5]
    assert cfg.validate([0.235, 0.0]).tolist() == [0.235, 0.0]  # straight: the range's top is below the cap
    # linear between knots: at 0.075 rad/s halfway between 0.215 and 0.201 m/s
    assert float(cfg.max_forward_speed(-0.075)) == pytest.approx(0.208, abs=1e-12)
    CommandConfig(fixed=(0.235, 0.5))  # the box alone (the default) still accepts it
    with pytest.raises(ValueError, match="fixed"):
        make_env("walk", command={"fixed": (0.23, 0.3), "envelope": True})
    with pytest.raises(ValueError, match="yaw_rate_range"):
        CommandConfig(envelope=True, yaw_rate_range=(-0.8, 0.8))  # nothing measured beyond 0.5 rad/s
    with pytest.raises(ValueError, match="forward_range low"):
        CommandConfig(envelope=True, forward_range=(0.2, 0.235))  # 0.2 m/s cannot turn at 0.5 rad/s
    with pytest.raises(ValueError, match="envelope must be true or false"):
        CommandConfig(envelope="supported")


def test_sampled_commands_stay_below_the_envelope_with_the_same_draws():
    box = CommandConfig(segment_duration=(1.0, 1.0), ramp_duration=0.0)
    capped = CommandConfig(segment_duration=(1.0, 1.0), ramp_duration=0.0, envelope=True)
    a = box.schedule(np.random.RandomState(4), 3000.0).values
    b = capped.schedule(np.random.RandomState(4), 3000.0).values
    assert len(a) == len(b) and np.array_equal(a[:, 1], b[:, 1])  # same stream: the yaw rates are the same
    assert np.all(b[:, 0] <= capped.max_forward_speed(b[:, 1]) + 1e-12) and np.all(b[:, 0] <= a[:, 0] + 1e-12)
    fast_turns = (np.abs(a[:, 1]) >= 0.15) & (a[:, 0] > 0.188)
    assert fast_turns.sum() > 20 and not np.any((np.abs(b[:, 1]) >= 0.15) & (b[:, 0] > 0.188 + 1e-12))
    # the cap is used all the way up: turning commands near 0.188 m/s are drawn
    assert np.max(b[np.abs(b[:, 1]) >= 0.15, 0]) > 0.18


def test_the_nearest_supported_command_keeps_the_yaw_rate():
    cfg = CommandConfig(envelope=True)
    out = cfg.nearest_supported(np.array([[0.24, 0.4], [0.24, -0.05], [0.1, 0.3], [0.29, 0.9], [-0.1, 0.0]]))
    np.testing.assert_allclose(out, [[0.188, 0.4], [0.215, -0.05], [0.1, 0.3], [0.188, 0.5], [0.0, 0.0]],
                               atol=1e-12)
    for command in out:  # every one is accepted
        cfg.validate(command)
    with pytest.raises(ValueError, match="finite"):
        cfg.nearest_supported(np.array([np.nan, 0.0]))


def test_limits_in_messages_are_the_numbers_compared_in_every_digit():
    # %g printed the limit 0.2350001 as 0.235: a message that says 0.235 > 0.235
    config = CommandConfig(forward_range=(0.0, 0.2350001))
    with pytest.raises(ValueError, match=r"v_forward 0\.2350003 m/s is outside command\.forward_range "
                                         r"\[0\.0, 0\.2350001\] m/s"):
        config.validate([0.2350003, 0.0])
    with pytest.raises(ValueError, match=r"ramp_duration \(0\.5000001 s\) must not exceed the shortest segment "
                                         r"\(0\.5 s"):
        CommandConfig(ramp_duration=0.5000001, segment_duration=(0.5, 1.0))
    with pytest.raises(ValueError, match=r"v_forward 0\.2400001 m/s is above the command envelope's 0\.24 m/s "
                                         r"at yaw_rate 0\.0 rad/s"):
        CommandConfig(forward_range=(0.0, 0.3), envelope=True).validate([0.2400001, 0.0])
    with pytest.raises(ValueError, match=r"yaw_rate \[0\.5000001\] rad/s: the command envelope covers \|yaw_rate\| "
                                         r"<= 0\.5 rad/s"):
        envelope_speed(np.array([0.1, 0.5000001]))  # the value out of range, not the whole array
