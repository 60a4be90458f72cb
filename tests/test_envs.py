"""dm-control tasks: sensors read true values, seeds reproduce, falls and divergences end episodes."""


import mujoco
import numpy as np
import pytest

from meped_rl.assets import VARIANTS, model_path
from meped_rl.envs import MePedPhysics, load
from meped_rl.envs.physics import RANGE_MAX, RANGE_MIN


def _stand(env, seconds: float = 1.0):
    ts = env.reset()
    hold = ts.observation["joint_pos"].copy()
    for _ in range(int(seconds / 0.02)):
        ts = env.step(hold)
    return ts


@pytest.mark.parametrize("variant", VARIANTS)
def test_at_rest_the_imu_reads_gravity_and_all_feet_touch(variant):
    env = load("walk", variant, random=0, init_joint_noise=0.0)
    ts = _stand(env)
    acc = ts.observation["linear_acceleration"]
    up = env.physics.base_rotation().T @ np.array([0.0, 0.0, 1.0])  # world up in the body frame
    assert acc @ up == pytest.approx(9.81, rel=0.02)
    assert np.linalg.norm(acc - (acc @ up) * up) < 0.02 * 9.81
    np.testing.assert_array_equal(ts.observation["foot_contact"], np.ones(4))
    # the four touch sensors carry the robot's weight
    assert env.physics.foot_forces().sum() == pytest.approx(env.physics.total_mass() * 9.81, rel=0.05)
    np.testing.assert_allclose(np.linalg.norm(ts.observation["orientation"]), 1.0, atol=1e-9)


def _range_physics(distance: float | None) -> MePedPhysics:
    spec = mujoco.MjSpec.from_file(str(model_path("simplified")))
    if distance is not None:
        wall = spec.worldbody.add_geom()
        wall.type = mujoco.mjtGeom.mjGEOM_BOX
        wall.size = [0.05, 0.5, 0.5]
        wall.pos = [distance + 0.05, 0.0, 0.0]  # near face at x = distance
    spec.compile()
    physics = MePedPhysics.from_xml_string(spec.to_xml())
    with physics.reset_context():
        physics.data.qpos[2] = 0.2
    return physics


@pytest.mark.parametrize("distance", [0.3, 1.0, 2.5])
def test_range_finder_reads_a_wall_at_a_known_distance(distance):
    physics = _range_physics(distance)
    sensor_x = physics.data.site_xpos[physics.model.ptr.site("range").id, 0]
    assert physics.range()[0] == pytest.approx(distance - sensor_x, abs=0.005)


def test_range_finder_clamps_to_the_sensor_limits():
    assert _range_physics(None).range()[0] == pytest.approx(RANGE_MAX)  # nothing ahead
    far = _range_physics(10.0)
    assert far.range()[0] == pytest.approx(RANGE_MAX)
    near = _range_physics(0.07)  # 8 mm in front of the sensor
    assert near.range()[0] == pytest.approx(RANGE_MIN)


def _trajectory(seed: int, task: str = "walk", steps: int = 30) -> np.ndarray:
    env = load(task, random=seed)
    ts = env.reset()
    rng = np.random.default_rng(123)
    states = [ts.observation["joint_pos"]]
    for _ in range(steps):
        ts = env.step(rng.uniform(-0.3, 0.3, size=8))
        states.append(np.concatenate([ts.observation["base_pos"], ts.observation["joint_pos"]]))
    return np.concatenate(states)


def test_same_seed_same_trajectory_and_different_seeds_differ():
    np.testing.assert_array_equal(_trajectory(3), _trajectory(3))
    assert not np.allclose(_trajectory(3)[:8], _trajectory(4)[:8])  # initial joint angles differ


def test_rough_terrain_is_reproducible_per_seed():
    def terrain(seed):
        env = load("rough", random=seed, roughness=0.02)
        env.reset()
        return env.physics.model.hfield_data.copy() * env.physics.model.hfield_size[0, 2]

    a, b, c = terrain(5), terrain(5), terrain(6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.max() - a.min() == pytest.approx(0.02, rel=0.05)


def test_rough_resets_make_no_rendering_contexts_and_a_rendering_physics_shows_the_new_terrain():
    """A reset draws a new terrain; it is uploaded to the renderer only where one exists (dm-control's
    ``contexts`` property would create one, ~110 MB a robot), and a physics that renders shows the new terrain:
    the second episode renders as a physics that first rendered in it."""
    quiet = load("rough", random=5, roughness=0.05)
    quiet.reset()
    quiet.reset()
    assert quiet.physics._contexts is None

    rendering = load("rough", random=5, roughness=0.05)
    rendering.reset()
    first = rendering.physics.render(height=48, width=64, camera_id="track")
    rendering.reset()
    second = rendering.physics.render(height=48, width=64, camera_id="track")
    late = load("rough", random=5, roughness=0.05)
    late.reset()
    late.reset()
    np.testing.assert_array_equal(second, late.physics.render(height=48, width=64, camera_id="track"))
    assert not np.array_equal(first, second)


def test_a_forced_fall_terminates_the_episode():
    env = load("walk", random=0)
    env.reset()
    with env.physics.reset_context():
        env.physics.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # on its back
        env.physics.data.qpos[2] = 0.1
    ts = env.step(np.zeros(8))
    assert ts.last() and ts.discount == 0.0


def test_command_is_sampled_in_range_and_fixed_commands_are_validated():
    env = load("walk", random=0, time_limit=12.0,
               command={"forward_range": (0.02, 0.06), "yaw_rate_range": (-0.3, 0.2)})
    for _ in range(3):
        commands = [env.reset().observation["command"].copy()]
        for _ in range(600):
            ts = env.step(np.zeros(8))
            commands.append(ts.observation["command"].copy())
            if ts.last():
                break
        commands = np.array(commands)
        assert commands.shape[1] == 2
        assert np.all((0.02 <= commands[:, 0]) & (commands[:, 0] <= 0.06))
        assert np.all((-0.3 <= commands[:, 1]) & (commands[:, 1] <= 0.2))
        assert len(np.unique(commands[:, 0])) > 2  # resampled (and ramped) within the episode
    fixed = load("walk", random=0, command={"fixed": (0.05, -0.2)})
    np.testing.assert_array_equal(fixed.reset().observation["command"], [0.05, -0.2])
    with pytest.raises(ValueError, match=r"v_forward 0.5 m/s is outside command.forward_range \[0.0, 0.235\] m/s"):
        load("walk", command={"fixed": (0.5, 0.0)})
    with pytest.raises(ValueError, match="yaw_rate -0.7 rad/s is outside command.yaw_rate_range"):
        load("walk", command={"sequence": [(1.0, 0.1, 0.0), (1.0, 0.1, -0.7)]})
    with pytest.raises(ValueError, match="2 finite numbers"):
        load("walk", command={"fixed": (1.0, 0.0, 0.05, 0.0)})


def test_task_reward_is_in_unit_interval_and_rewards_tracking():
    env = load("walk", random=0, command={"fixed": (0.05, 0.3)})
    env.reset()
    physics, task = env.physics, env.task
    with physics.reset_context():
        physics.data.qvel[0] = 0.05  # moving forward at the commanded speed ...
        physics.data.qvel[5] = 0.3  # ... and turning at the commanded rate (body z = world z: upright)
    assert task.get_reward(physics) == pytest.approx(1.0, abs=1e-3)
    with physics.reset_context():
        physics.data.qvel[5] = -0.3  # turning the wrong way
    assert 0.0 <= task.get_reward(physics) < 0.01
    with physics.reset_context():
        physics.data.qvel[0], physics.data.qvel[5] = -0.05, 0.3
    assert 0.0 <= task.get_reward(physics) < 0.01


def test_bad_names_and_actions_give_clear_errors():
    with pytest.raises(ValueError, match="valid tasks: obstacles, rough, search, walk"):
        load("run")
    with pytest.raises(ValueError, match="simplified, meped"):
        load("walk", variant="anymal")
    env = load("walk", random=0)
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        env.step(np.zeros(7))
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.full(8, np.nan))
    with pytest.raises(ValueError, match="unknown task option"):
        load("walk", speed=3)
    with pytest.raises(ValueError, match="max_tilt"):
        load("walk", termination={"max_tilt": -1.0})


@pytest.mark.parametrize("random", ["x", 1.5, True, -1, 2**32, np.random.default_rng(0)])
def test_walk_refuses_a_random_that_is_no_seed_naming_it(random):
    from meped_rl.envs.tasks import Walk

    with pytest.raises(ValueError, match=r"random must be .*\[0, 4294967295\], got"):
        Walk(random=random)
    Walk(random=np.random.RandomState(0))
    Walk(random=np.uint32(2**32 - 1))


@pytest.mark.parametrize("dtype", [bool, np.int64, np.complex128, object])
def test_a_dm_control_action_must_be_floating_point(dtype):
    env = load("walk", random=0)
    env.reset()
    with pytest.raises(ValueError, match=r"floating point .* got dtype"):
        env.step(np.zeros(8, dtype=dtype))
    env.step(np.zeros(8, dtype=np.float32))


def test_physics_divergence_ends_the_episode_and_reset_recovers():
    env = load("walk", random=0)
    env.reset()
    env.physics.data.qvel[:] = 1e12  # blow the state up
    ts = env.step(np.zeros(8))
    assert ts.last() and ts.discount == 0.0
    assert env.physics_errors == 1
    ts = env.reset()
    assert np.all(np.isfinite(ts.observation["base_pos"]))
    assert not env.step(ts.observation["joint_pos"]).last()


def test_action_delay_postpones_the_servo_target():
    env = load("walk", random=0, init_joint_noise=0.0, randomization={"action_delay": (2, 2)})
    env.reset()
    target = np.full(8, 0.2)
    env.step(target)
    np.testing.assert_allclose(env.physics.data.ctrl, 0.0)
    env.step(target)
    np.testing.assert_allclose(env.physics.data.ctrl, 0.0)
    env.step(target)
    np.testing.assert_allclose(env.physics.data.ctrl, 0.2)


def test_domain_randomization_is_seeded_and_off_by_default():
    nominal = load("walk", random=0)
    nominal.reset()
    kw = {"randomization": {"friction": (0.5, 1.5), "mass_scale": (0.9, 1.1), "servo_gain_scale": (0.8, 1.2),
                            "torque_limit_scale": (0.8, 1.0)}}
    a, b = load("walk", random=7, **kw), load("walk", random=7, **kw)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.physics.model.body_mass, b.physics.model.body_mass)
    assert not np.allclose(a.physics.model.body_mass, nominal.physics.model.body_mass)
    assert not np.allclose(a.physics.model.actuator_gainprm[:, 0], 2.0)
    assert np.all(np.abs(a.physics.model.actuator_forcerange) <= 0.147 + 1e-12)
    np.testing.assert_allclose(nominal.physics.model.actuator_gainprm[:, 0], 2.0)


@pytest.mark.parametrize("roughness", [0.01, 0.05])
def test_rough_episodes_start_with_every_foot_just_above_the_terrain(roughness):
    env = load("rough", random=0, roughness=roughness)
    for _ in range(5):
        env.reset()
        physics = env.physics
        feet = physics.foot_pos()
        radius = physics.model.geom_size[physics.model.ptr.geom("FR_foot_collision").id, 0]
        clearance = feet[:, 2] - radius - env.task.ground_height(physics, feet[:, :2])
        assert clearance.min() == pytest.approx(0.001, abs=1e-6)  # FOOT_CLEARANCE
        assert np.all(clearance > 0.0)


def test_rough_ground_height_agrees_with_mujocos_own_ray():
    env = load("rough", random=3, roughness=0.05)
    env.reset()
    physics = env.physics
    rng = np.random.default_rng(0)
    geomid = np.zeros(1, dtype=np.int32)
    for x, y in rng.uniform(-1.0, 1.0, size=(20, 2)):
        # MuJoCo's ray against the heightfield (the collision surface itself): cast down from 1 m
        dist = mujoco.mj_ray(physics.model.ptr, physics.data.ptr, np.array([x, y, 1.0]), np.array([0, 0, -1.0]),
                             np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8), 1, -1, geomid)
        assert 1.0 - dist == pytest.approx(float(env.task.ground_height(physics, np.array([x, y]))), abs=1e-7)


def test_physics_accessors_equal_the_observation():
    env = load("walk", random=0)
    obs = env.reset().observation
    ts = env.step(obs["joint_pos"] + 0.05)
    physics = env.physics
    for key, value in ts.observation.items():
        accessor = getattr(physics, key, None)
        if callable(accessor):
            np.testing.assert_allclose(np.asarray(accessor()).reshape(value.shape), value, err_msg=key)


def test_ankle_ratio_comes_from_the_mjcf():
    from meped_rl.assets import load_model
    from meped_rl.envs.assembly import LoopCloser

    model = load_model("simplified")
    np.testing.assert_allclose(LoopCloser(model).ankle_ratio, -0.01)  # SPEC §1


@pytest.mark.parametrize("variant", VARIANTS)
def test_rough_and_arena_scenes_keep_the_robot_as_the_mjcf_compiles_it(variant):
    """The terrain and arena scenes are compiled once from their MjSpec: the robot's quantities equal those of
    the MJCF compiled directly (an XML round trip of the spec rounded joint ranges, inertias and quaternions)."""
    from meped_rl.envs.arena import make_arena_physics
    from meped_rl.envs.suite import make_physics

    reference = mujoco.MjModel.from_xml_path(str(model_path(variant)))
    robot = [reference.body(i).name for i in range(reference.nbody) if reference.body(i).rootid[0] != 0]
    for physics in (make_physics(variant, terrain=True), make_arena_physics(variant)):
        model = physics.model.ptr
        np.testing.assert_array_equal(model.actuator_ctrlrange, reference.actuator_ctrlrange)
        np.testing.assert_array_equal(model.eq_data, reference.eq_data)
        for name in robot:
            for field in ("inertia", "quat", "ipos", "iquat", "mass"):
                np.testing.assert_array_equal(getattr(model.body(name), field), getattr(reference.body(name), field),
                                              err_msg=f"{variant} {name} {field}")
