"""TorchRL envs over the MePed tasks: specs, keys, batching, seeding, pixels, bad input."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv
from torchrl.envs.utils import check_env_specs

from meped_rl.envs import MePedBatchEnv, get_physics, make_env

KEYS = ("joint_pos", "joint_vel", "joint_pos_delta", "orientation", "angular_velocity", "linear_acceleration",
        "foot_contact", "range", "command", "base_pos", "base_quat", "base_lin_vel", "com_pos", "com_vel",
        "angular_momentum", "actuator_force", "foot_pos")


@pytest.mark.parametrize("task", ["walk", "rough"])
@pytest.mark.parametrize("variant", ["simplified", "meped"])
@pytest.mark.parametrize("num_envs", [1, 3])
def test_check_env_specs(task, variant, num_envs):
    env = make_env(task, variant, seed=0, num_envs=num_envs)
    check_env_specs(env)
    td = env.reset()
    assert td.batch_size == (() if num_envs == 1 else (num_envs,))
    for key in KEYS:
        assert td[key].dtype == torch.float32, key
    assert td["foot_pos"].shape[-2:] == (4, 3)


def test_single_and_batched_envs_agree_step_for_step():
    single = make_env("walk", seed=11)
    batched = make_env("walk", seed=11, num_envs=2)
    actions = torch.rand(5, 8) * 0.4 - 0.2
    s, b = single.reset(), batched.reset()
    torch.testing.assert_close(s["joint_pos"], b["joint_pos"][0])
    for a in actions:
        s = single.step(s.set("action", a))["next"]
        b = batched.step(b.set("action", torch.stack([a, a])))["next"]
        torch.testing.assert_close(s["base_pos"], b["base_pos"][0])
        torch.testing.assert_close(s["reward"], b["reward"][0])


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
    physics = get_physics(env, 0)
    with physics.reset_context():
        physics.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # robot 0 on its back
    td, td_next = env.step_and_maybe_reset(td.set("action", td["joint_pos"]))
    assert td["next", "terminated"].squeeze(-1).tolist() == [True, False]
    assert td_next["step_count"].squeeze(-1).tolist() == [0, 1]  # robot 0 restarted
    torch.testing.assert_close(td_next["base_pos"][1], td["next", "base_pos"][1])  # robot 1 kept its state
    assert td_next["base_pos"][0, 2] > 0.09  # standing again


def test_physics_divergence_terminates_and_env_stays_usable():
    env = make_env("walk", seed=0)
    td = env.reset()
    get_physics(env).data.qvel[:] = 1e12
    td = env.step(td.set("action", td["joint_pos"]))
    assert bool(td["next", "terminated"])
    td = env.reset()
    td = env.step(td.set("action", td["joint_pos"]))
    assert not bool(td["next", "done"])


def test_wrong_action_shape_or_nan_is_a_clear_error():
    env = make_env("walk", seed=0)
    td = env.reset()
    with pytest.raises(ValueError, match="NaN"):
        env.step(td.set("action", torch.full((8,), float("nan"))))
    batched = MePedBatchEnv(num_envs=2)
    td = batched.reset()
    with pytest.raises(ValueError, match=r"shape \(8,\)"):
        batched._step(td.set("action", torch.zeros(2, 7, dtype=torch.float64)))


def test_pixels_from_the_onboard_camera_only_when_asked():
    assert "pixels" not in make_env("walk", seed=0).reset().keys()
    for n in (1, 2):
        td = make_env("walk", seed=0, num_envs=n, from_pixels=True, pixels_size=(32, 48)).reset()
        assert td["pixels"].shape[-3:] == (32, 48, 3) and td["pixels"].dtype == torch.uint8
        assert td["pixels"].float().std() > 1.0  # a real image, not a blank buffer


def test_parallel_env_of_batched_envs():
    env = ParallelEnv(2, functools.partial(MePedBatchEnv, num_envs=2), mp_start_method="fork")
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
        assert make_env("walk", num_envs=n).action_spec.dtype == torch.float32


def test_get_physics_checks_the_robot_index():
    with pytest.raises(IndexError, match="out of range"):
        get_physics(make_env("walk", num_envs=2), 2)
