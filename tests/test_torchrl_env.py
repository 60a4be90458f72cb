"""The batched TorchRL env: specs, the dm-control reference, threads, per-robot resets, divergence, bad input."""

import functools

import mujoco
import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from meped_rl.envs import MePedEnv, get_physics, load, make_env
from meped_rl.envs.tasks import OBSERVATION_LAYOUT

KEYS = tuple(key for key, _ in OBSERVATION_LAYOUT)


@pytest.mark.parametrize("task", ["walk", "rough"])
@pytest.mark.parametrize("variant", ["simplified", "meped"])
@pytest.mark.parametrize("num_envs", [1, 3])
def test_check_env_specs(task, variant, num_envs):
    env = make_env(task, variant, seed=0, num_envs=num_envs)
    check_env_specs(env)
    td = env.reset()
    assert td.batch_size == (num_envs,)
    for key in KEYS:
        assert td[key].dtype == torch.float32, key
    assert td["foot_pos"].shape[-2:] == (4, 3)


def _reference_run(task, variant, seed, actions, **task_kwargs):
    """Observations and task rewards of dm-control's env (``load``) of robot seed ``seed`` under ``actions``."""
    ref = load(task, variant, random=seed, **task_kwargs)
    ref.reset()  # make_env's set_seed draws one episode before the first reset, as TorchRL's wrapper did
    obs, rewards = [ref.reset().observation], []
    for a in actions:
        ts = ref.step(a)
        obs.append(ts.observation)
        rewards.append(ts.reward)
        assert not ts.last()
    return obs, rewards


@pytest.mark.parametrize(("task", "variant"), [("walk", "simplified"), ("rough", "meped")])
def test_batched_core_equals_the_dm_control_task_step_for_step(task, variant):
    kwargs = {"randomization": {"mass_scale": (0.8, 1.2), "friction": (0.6, 1.2), "servo_gain_scale": (0.8, 1.2),
                                "action_delay": (0, 2)},
              "command": {"segment_duration": (0.3, 0.5), "ramp_duration": 0.2}}  # several segments and ramps
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, size=(60, 2, 8)).astype(np.float32)
    env = make_env(task, variant, seed=7, num_envs=2, **kwargs)
    td = env.reset()
    ours = [td]
    for a in actions:
        step = env.step(td.set("action", torch.from_numpy(a)))
        ours.append(step["next"])
        td = env.step_mdp(step)
    for robot in range(2):  # robot i is the dm-control env seeded 7 + i
        obs, rewards = _reference_run(task, variant, 7 + robot, actions[:, robot].astype(np.float64), **kwargs)
        for k, (ref, got) in enumerate(zip(obs, ours, strict=True)):
            for key in KEYS:
                # bit-identical: the batch steps as mj_step does (warm start kept), and reads the same values
                np.testing.assert_array_equal(got[key][robot].numpy(), np.float32(ref[key]),
                                              err_msg=f"robot {robot} step {k} {key}")
            if k:
                assert float(got["reward"][robot]) == np.float32(rewards[k - 1])
        assert len({tuple(o["command"]) for o in obs}) > 10  # the command changed within the episode


@pytest.mark.parametrize(("task", "variant"), [("walk", "simplified"), ("rough", "meped")])
def test_with_target_feedback_the_joints_observe_the_targets_sent_in_both_envs(task, variant):
    # joint_feedback="targets": joint_pos is the last target sent (the reset pose first), joint_pos_delta its change
    same = {"randomization": {"action_delay": (1, 2)}}
    kwargs = {"joint_feedback": "targets", **same}
    rng = np.random.default_rng(1)
    actions = rng.uniform(-0.3, 0.3, size=(20, 2, 8)).astype(np.float32)
    env, measured = make_env(task, variant, seed=5, num_envs=2, **kwargs), make_env(task, variant, seed=5, num_envs=2,
                                                                                    **same)
    td, plain = env.reset(), measured.reset()
    np.testing.assert_array_equal(td["joint_pos"].numpy(), plain["joint_pos"].numpy())  # the reset pose
    np.testing.assert_array_equal(td["joint_pos_delta"].numpy(), 0.0)
    ours, previous = [td], td["joint_pos"].clone()
    for a in actions:
        step = env.step(td.set("action", torch.from_numpy(a)))
        plain = measured.step(plain.set("action", torch.from_numpy(a)))
        nxt = step["next"]
        np.testing.assert_array_equal(nxt["joint_pos"].numpy(), a)
        np.testing.assert_allclose(nxt["joint_pos_delta"].numpy(), (torch.from_numpy(a) - previous).numpy(), atol=1e-6)
        for key in ("joint_vel", "orientation", "base_pos"):  # the physics is the same: only the two keys differ
            np.testing.assert_array_equal(nxt[key].numpy(), plain["next", key].numpy())
        assert not np.array_equal(nxt["joint_pos"].numpy(), plain["next", "joint_pos"].numpy())
        ours.append(nxt)
        previous = torch.from_numpy(a)
        td, plain = env.step_mdp(step), measured.step_mdp(plain)
    for robot in range(2):  # and the dm-control task observes the same
        obs, _ = _reference_run(task, variant, 5 + robot, actions[:, robot].astype(np.float64), **kwargs)
        for k, (ref, got) in enumerate(zip(obs, ours, strict=True)):
            for key in ("joint_pos", "joint_pos_delta"):
                np.testing.assert_allclose(got[key][robot].numpy(), np.float32(ref[key]), atol=1e-6,
                                           err_msg=f"robot {robot} step {k} {key}")
    with pytest.raises(ValueError, match="joint_feedback"):
        make_env("walk", joint_feedback="encoders")


def test_numbers_do_not_depend_on_the_thread_count():
    def rollout(threads):
        env = make_env("rough", seed=3, num_envs=5, threads=threads)
        torch.manual_seed(0)
        return env.rollout(30)

    one, two = rollout(1), rollout(2)
    for key in ("base_pos", "joint_vel", "actuator_force", "reward"):
        torch.testing.assert_close(one["next", key], two["next", key], rtol=0, atol=0)


def test_same_seed_gives_the_same_rollout():
    def rollout(seed):
        env = make_env("walk", seed=seed, num_envs=2)
        torch.manual_seed(0)
        return env.rollout(20)["next", "base_pos"]

    torch.testing.assert_close(rollout(2), rollout(2), rtol=0, atol=0)
    assert not torch.allclose(rollout(2), rollout(3))


def test_batched_env_resets_only_the_done_robots():
    env = make_env("walk", seed=0, num_envs=2)
    td = env.reset()
    env.base_env.batch.qpos[0, 3:7] = [0.0, 1.0, 0.0, 0.0]  # robot 0 on its back
    td, td_next = env.step_and_maybe_reset(td.set("action", td["joint_pos"]))
    assert td["next", "terminated"].squeeze(-1).tolist() == [True, False]
    assert not td["next", "diverged"].any()
    assert td_next["step_count"].squeeze(-1).tolist() == [0, 1]  # robot 0 restarted
    torch.testing.assert_close(td_next["base_pos"][1], td["next", "base_pos"][1])  # robot 1 kept its state
    assert td_next["base_pos"][0, 2] > 0.09  # standing again


@pytest.mark.parametrize("reward", ["task", "locomotion"])
def test_physics_divergence_ends_only_that_robot_unrewarded(reward):
    env = make_env("walk", seed=0, num_envs=2, reward=reward)
    td = env.reset()
    td = env.step_mdp(env.step(td.set("action", td["joint_pos"])))
    before = td["base_pos"].clone()
    env.base_env.batch.qvel[0] = 1e12
    out, td_next = env.step_and_maybe_reset(td.set("action", td["joint_pos"]))
    step = out["next"]
    assert step["terminated"].squeeze(-1).tolist() == [True, False]
    assert step["diverged"].squeeze(-1).tolist() == [True, False]
    assert float(step["reward"][0]) == 0.0 and float(step["reward"][1]) != 0.0
    torch.testing.assert_close(step["base_pos"][0], before[0])  # the last good observation, finite
    assert all(torch.isfinite(step[key]).all() for key in KEYS)
    step = env.step(td_next.set("action", td_next["joint_pos"]))["next"]
    assert not step["done"].any()  # the reset robot steps normally again


def test_time_limit_truncates_each_robot_after_its_steps():
    env = make_env("walk", seed=0, num_envs=2, time_limit=0.1)  # 5 control steps
    td = env.rollout(5, break_when_any_done=False)
    assert td["next", "truncated"][:, :4].sum() == 0
    assert td["next", "truncated"][:, 4].all() and not td["next", "terminated"].any()


def test_action_delay_postpones_each_robots_servo_target():
    env = make_env("walk", seed=1, num_envs=3, randomization={"action_delay": (0, 2)})
    base = env.base_env
    td = env.reset()
    delays = [robot.task.action_delay for robot in base.robots]
    actions = [torch.full((3, 8), 0.01 * (k + 1)) for k in range(4)]
    for k, a in enumerate(actions):
        td = env.step_mdp(env.step(td.set("action", a)))
        for i, d in enumerate(delays):  # MuJoCo's own ctrl of robot i: the action of d steps ago
            if k >= d:
                np.testing.assert_allclose(base.batch.ctrl[i], actions[k - d][i].double().numpy())
    assert len(set(delays)) > 1  # the seed draws different delays for the robots


def test_get_physics_mirrors_the_robot_and_passes_writes_on():
    env = make_env("walk", seed=0, num_envs=2)
    td = env.reset()
    physics = get_physics(env, 1)
    for _ in range(3):
        td = env.step_mdp(env.step(td.set("action", td["joint_pos"])))
        np.testing.assert_allclose(physics.data.qpos[0:3], td["base_pos"][1].double(), atol=1e-6)
        np.testing.assert_allclose(physics.data.site_xpos[physics.model.site("FR_foot").id],
                                   td["foot_pos"][1, 0].double(), atol=1e-6)
    with physics.reset_context():
        physics.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # on its back, written through the physics
    step = env.step(td.set("action", td["joint_pos"]))["next"]
    assert step["terminated"].squeeze(-1).tolist() == [False, True]
    with pytest.raises(IndexError, match="out of range"):
        get_physics(env, 2)


def test_wrong_action_shape_or_nan_is_a_clear_error():
    env = make_env("walk", seed=0, num_envs=2)
    td = env.reset()
    with pytest.raises(ValueError, match=r"robot\(s\) \[1\]"):
        env.step(td.set("action", torch.stack([torch.zeros(8), torch.full((8,), float("nan"))])))
    with pytest.raises(ValueError, match=r"shape \(2, 8\)"):
        env.base_env._step(td.set("action", torch.zeros(2, 7)))


@pytest.mark.parametrize("dtype", [torch.bool, torch.int64, torch.complex64])
def test_an_action_of_another_dtype_than_floating_point_is_refused(dtype):
    # a bool or integer tensor is no joint angle: it used to be cast to 0 / 1 rad without a word
    env = make_env("walk", seed=0, num_envs=2)
    td = env.reset()
    with pytest.raises(ValueError, match=rf"floating point .* got dtype {dtype}"):
        env.step(td.set("action", torch.zeros(2, 8, dtype=dtype)))


def test_seeds_beyond_numpys_range_are_refused_naming_the_range():
    for seed in (2**32, -1, True, 1.0):
        with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 4294967295\], got"):
            make_env("walk", seed=seed)
    with pytest.raises(ValueError, match=r"in \[0, 4294967294\] \(robots seeded seed \+ 0 \.\. 1"):
        make_env("walk", seed=2**32 - 1, num_envs=2)  # robot 1 would be seeded 2**32
    env = make_env("walk", seed=2**32 - 2, num_envs=2)  # the last two seeds numpy takes
    with pytest.raises(ValueError, match=r"seed must be an integer in \[0, 4294967294\]"):
        env.set_seed(2**32 - 1)


def test_pixels_from_the_onboard_camera_only_when_asked():
    assert "pixels" not in make_env("walk", seed=0).reset().keys()
    for n in (1, 2):
        td = make_env("walk", seed=0, num_envs=n, from_pixels=True, pixels_size=(32, 48)).reset()
        assert td["pixels"].shape == (n, 32, 48, 3) and td["pixels"].dtype == torch.uint8
        assert td["pixels"].float().std() > 1.0  # a real image, not a blank buffer


def test_parallel_env_of_batched_envs():
    env = ParallelEnv(2, functools.partial(MePedEnv, num_envs=2), mp_start_method="fork")
    try:
        td = env.rollout(3)
        assert td.batch_size == (2, 2, 3)
        assert np.isfinite(td["next", "base_pos"].numpy()).all()
    finally:
        env.close()


def test_unknown_reward_lists_the_valid_names():
    with pytest.raises(ValueError, match="task, locomotion"):
        make_env("walk", reward="speed")


def test_action_specs_are_float32_for_every_batch_size():
    for n in (1, 2):
        spec = make_env("walk", num_envs=n).action_spec
        assert spec.dtype == torch.float32 and spec.shape == (n, 8)


# ---- env arguments ----------------------------------------------------------------


@pytest.mark.parametrize("num_envs", [0, -1, 1.5, True])
def test_num_envs_must_be_a_positive_integer(num_envs):
    with pytest.raises(ValueError, match="num_envs"):
        make_env("walk", num_envs=num_envs)


def test_numpy_integers_are_accepted_where_python_ints_are():
    def rollout(**kwargs):
        torch.manual_seed(0)
        return make_env("walk", **kwargs).rollout(3)["next", "base_pos"]

    numpy_ints = rollout(seed=np.int64(3), num_envs=np.int64(2), threads=np.int32(1),
                         pixels_size=(np.int64(8), np.int64(8)),
                         randomization={"action_delay": (np.int64(1), np.int64(2))})
    assert numpy_ints.shape == (2, 3, 3)
    torch.testing.assert_close(numpy_ints, rollout(seed=3, num_envs=2, randomization={"action_delay": (1, 2)}),
                               rtol=0, atol=0)


@pytest.mark.parametrize(("option", "value"), [("randomization", 5), ("command", "fast"), ("termination", [1.0])])
def test_a_task_option_group_of_the_wrong_type_fails_at_construction_naming_it(option, value):
    with pytest.raises(ValueError, match=f"'{option}'"):
        make_env("walk", **{option: value})


def test_a_command_outside_its_range_is_refused_naming_the_field():
    with pytest.raises(ValueError, match="v_forward -0.05 m/s is outside command.forward_range"):  # backwards
        make_env("walk", command={"fixed": (-0.05, 0.0)})
    with pytest.raises(ValueError, match="yaw_rate 0.6 rad/s is outside command.yaw_rate_range"):
        make_env("walk", command={"fixed": (0.05, 0.6)})
    with pytest.raises(ValueError, match="forward_range must satisfy"):
        make_env("walk", command={"forward_range": (0.1, 0.5)})
    with pytest.raises(ValueError, match="fixed and command.sequence are exclusive"):
        make_env("walk", command={"fixed": (0.05, 0.0), "sequence": [(1.0, 0.05, 0.0)]})
    assert make_env("walk", command={"fixed": (0.05, 0.6), "yaw_rate_range": (-1.0, 1.0)}).reset()["command"].tolist() \
        == [[pytest.approx(0.05), pytest.approx(0.6)]]


@pytest.mark.parametrize("time_limit", [float("nan"), 0.0, -1.0, "10"])
def test_a_bad_time_limit_is_refused(time_limit):
    with pytest.raises(ValueError, match="time_limit"):
        make_env("walk", time_limit=time_limit)


def test_threads_must_be_a_positive_integer():
    with pytest.raises(ValueError, match="threads"):
        make_env("walk", threads=0)


def test_sensors_are_mujocos_own_quantities():
    """The sensors the batch reads equal MuJoCo's arrays they stand for (checked on one MjData)."""
    physics = load("walk", "meped", random=0).physics
    m, d = physics.model.ptr, physics.data.ptr
    d.qpos[7:] = np.random.default_rng(0).uniform(-0.3, 0.3, m.nq - 7)
    d.ctrl[:] = 0.2
    mujoco.mj_forward(m, d)
    for site in ("FR_foot", "BL_foot"):
        np.testing.assert_array_equal(d.sensor(f"{site}_pos").data, d.site_xpos[m.site(site).id])
    np.testing.assert_array_equal(d.sensordata[[m.sensor(f"{a}_force").adr[0] for a in ("FR_hip", "BL_knee")]],
                                  d.actuator_force[[m.actuator("FR_hip").id, m.actuator("BL_knee").id]])
    assert d.sensor("base_zaxis").data[2] == d.xmat[m.body("base").id, 8]


def test_observation_noise_only_on_the_noisy_keys_and_seeded():
    def first_step(seed):
        env = make_env("walk", seed=seed, num_envs=2, randomization={"obs_noise_std": 0.01})
        td = env.reset()
        return env.step(td.set("action", torch.zeros(2, 8)))["next"], env.base_env

    step, base = first_step(4)
    # MuJoCo's own state: the physics keys carry none, the joint angles do (robot-wise different draws)
    np.testing.assert_allclose(step["base_pos"].double(), base.batch.qpos[:, 0:3], atol=1e-6)
    qpos = base.batch.qpos[:, base._layout.qpos]
    noise = step["joint_pos"].double().numpy() - qpos
    assert 0.003 < noise.std() < 0.03 and not np.allclose(noise[0], noise[1])
    np.testing.assert_allclose(step["orientation"].norm(dim=-1), 1.0, atol=1e-6)
    again, _ = first_step(4)
    torch.testing.assert_close(step["joint_pos"], again["joint_pos"], rtol=0, atol=0)
    clean = make_env("walk", seed=4, num_envs=2)
    np.testing.assert_allclose(clean.reset()["joint_pos"].double(), clean.base_env.batch.qpos[:, base._layout.qpos],
                               atol=1e-6)  # off by default


def test_falls_and_time_limits_end_the_same_steps_as_the_dm_control_task():
    kwargs = {"termination": {"max_tilt": 0.1, "min_height": 0.09}, "roughness": 0.03}
    env = make_env("rough", "simplified", seed=2, num_envs=3, time_limit=0.6, **kwargs)
    refs = [load("rough", "simplified", random=2 + i, time_limit=0.6, **kwargs) for i in range(3)]
    for ref in refs:  # make_env's set_seed draws one episode before the first reset
        ref.reset()
        ref.reset()
    td = env.reset()
    rng = np.random.default_rng(1)
    lo, hi = env.action_spec.space.low[0].numpy(), env.action_spec.space.high[0].numpy()
    ended = {}
    for k in range(30):
        a = rng.uniform(lo, hi, size=(3, 8)).astype(np.float32)  # violent targets: robots 1 and 2 fall
        a[0] = 0.0  # robot 0 holds the zero pose: it stands until the time limit (whatever MuJoCo's version)
        out, td = env.step_and_maybe_reset(td.set("action", torch.from_numpy(a)))
        nxt = out["next"]
        for i, ref in enumerate(refs):
            if i in ended:
                continue
            ts = ref.step(a[i].astype(np.float64))
            assert bool(nxt["done"][i]) == ts.last(), (i, k)
            if ts.last():
                assert bool(nxt["terminated"][i]) == (ts.discount == 0.0)
                assert bool(nxt["truncated"][i]) == (ts.discount == 1.0)
                ended[i] = (k, ts.discount)
    assert {d for _, d in ended.values()} == {0.0, 1.0}  # both a fall and a time limit happened


def test_numpy_numbers_and_arrays_are_accepted_in_the_task_options():
    env = make_env("walk", seed=1, num_envs=2, time_limit=np.float64(1.0), init_joint_noise=np.float32(0.05),
                   command={"yaw_rate_range": np.array([-0.5, 0.5]), "forward_range": np.array([0.02, 0.05])},
                   randomization={"action_delay": np.array([0, 1]), "friction": np.array([0.8, 1.2])})
    assert env.rollout(3).shape == (2, 3)
    with pytest.raises(ValueError, match="forward_range"):
        make_env("walk", command={"forward_range": (True, 0.1)})


def test_unknown_task_or_variant_lists_the_valid_names():
    with pytest.raises(ValueError, match="valid tasks: obstacles, rough, search, walk"):
        make_env("jump")
    with pytest.raises(ValueError, match="valid variants: simplified, meped"):
        make_env("walk", variant="mini")


def test_watching_a_robot_through_get_physics_leaves_its_trajectory_unchanged():
    """Regression: the watched robot's state pushed into the batch carried stale controls (it froze)."""
    def rollout(watch: bool):
        env = make_env("walk", seed=4, num_envs=2, time_limit=1.0)
        actions = torch.tensor(np.random.default_rng(0).uniform(-0.3, 0.3, size=(2, 30, 8)), dtype=torch.float32)
        td = env.reset()
        positions = []
        for k in range(30):
            td["action"] = actions[:, k]
            td = env.step(td)["next"]
            if watch:
                get_physics(env, 0)
            positions.append(td["base_pos"].clone())
        return torch.stack(positions)

    torch.testing.assert_close(rollout(True), rollout(False), rtol=0, atol=0)
