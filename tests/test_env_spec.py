"""The one env builder: every caller's env is an ``EnvSpec``'s, with the reward, the divergence guard and the
policy's transforms in one order; the training env's diverged steps score 0; selection scores the training
reward."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torchrl.envs import TransformedEnv

from meped_rl.envs import EnvSpec, make_env
from meped_rl.envs.torchrl_env import ZeroRewardOnDivergence
from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.rewards import DEFAULT_WEIGHTS, RewardOptions
from meped_rl.rewards.transforms import LocomotionReward
from meped_rl.training.config import load_config
from meped_rl.training.ddpg import SCHEMA, env_spec, make_base_env, make_train_env, reward_options
from meped_rl.training.evaluation import EvalEpisodes, make_eval_env

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "train_ddpg.yaml"
TINY = ["actor.init=scratch", "env.num_envs=2", "env.episode_steps=12", "critic.history=3"]


def _transforms(env: TransformedEnv) -> list:
    return list(env.transform)


def _reward(env: TransformedEnv) -> LocomotionReward:
    (reward,) = [t for t in _transforms(env) if isinstance(t, LocomotionReward)]
    return reward


def test_a_diverged_step_in_the_training_env_scores_zero():
    # Before: the training env appended the locomotion reward after make_env's transforms and no guard, so a
    # diverged robot's step was scored on the stale observation the env returns.
    cfg = load_config(CONFIG, SCHEMA, TINY)
    env = make_base_env(cfg.env, cfg.seed)
    assert isinstance(_transforms(env)[-1], ZeroRewardOnDivergence)
    td = env.step_mdp(env.step(env.reset().set("action", torch.zeros(2, 8))))
    env.base_env.batch.qvel[0] = 1e12  # robot 0's physics blows up in the next step
    step = env.step(td.set("action", torch.zeros(2, 8)))["next"]
    assert step["diverged"].squeeze(-1).tolist() == [True, False]
    assert float(step["reward"][0]) == 0.0 and float(step["reward"][1]) != 0.0
    env.close()


def test_the_training_env_with_the_policys_transforms():
    cfg = load_config(CONFIG, SCHEMA, TINY)
    probe = make_base_env(cfg.env, cfg.seed)
    actor = make_dnn_cpg_actor(probe)
    env = make_train_env(cfg.env, cfg.seed, cfg.critic.history, actor)
    names = [type(t).__name__ for t in _transforms(env)]
    assert names[:5] == ["InitTracker", "StepCounter", "LocomotionReward", "ZeroRewardOnDivergence",
                         "TensorDictPrimer"]  # fmt: skip
    assert env.observation_spec["action_history"].shape[-1] == 3 * 8
    td = env.rollout(3, actor)
    assert td["next", "reward"].shape == (2, 3, 1) and torch.isfinite(td["next", "reward"]).all()
    probe.close()
    env.close()


def test_selection_scores_the_training_reward():
    # Before: model selection built its episodes with the default RewardOptions (yaw-rate sigma 0.2) while the
    # training env used the config's 0.1: the two scored different rewards.
    cfg = load_config(CONFIG, SCHEMA, [*TINY, "env.mean_velocity.yaw_rate_sigma=0.1"])
    train = make_base_env(cfg.env, cfg.seed)
    spec = EvalEpisodes("walk", 0.1, 2, 0.5, reward_weights=env_spec(cfg.env).reward_weights,
                        reward_options=reward_options(cfg.env))
    select = make_eval_env(spec)
    a, b = _reward(train), _reward(select)
    assert a.options == b.options and a.options.yaw_rate_sigma == 0.1 != RewardOptions().yaw_rate_sigma
    assert a.weights == b.weights
    train.close()
    select.close()


def test_make_env_is_the_specs_build():
    seed = 7
    by_spec = EnvSpec("walk", num_envs=2, time_limit=0.2, reward="locomotion",
                      reward_options={"yaw_rate_sigma": 0.15}, task_options={"command": {"fixed": (0.1, 0.0)}})
    envs = [by_spec.build(seed), make_env("walk", seed=seed, num_envs=2, time_limit=0.2, reward="locomotion",
                                          reward_options={"yaw_rate_sigma": 0.15}, command={"fixed": (0.1, 0.0)})]
    rollouts = []
    for env in envs:
        torch.manual_seed(0)
        rollouts.append(env.rollout(10, break_when_any_done=False))
        env.close()
    for key in ("reward", "joint_pos", "base_pos"):
        assert torch.equal(rollouts[0]["next", key], rollouts[1]["next", key])
    assert _reward(envs[0]).options.yaw_rate_sigma == 0.15
    assert _reward(envs[0]).weights == {**DEFAULT_WEIGHTS}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"reward": "fast"}, "unknown reward 'fast'; valid rewards: task, locomotion"),
        ({"reward_options": {"yaw_rate_sigma": 0.1}}, "reward_options .* need reward='locomotion'"),
        ({"reward": "locomotion", "reward_options": {"yaw_sigma": 0.1}}, r"unknown reward options \['yaw_sigma'\]"),
    ],
)
def test_bad_specs_name_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        EnvSpec(**kwargs)


def test_bad_history_is_refused():
    with pytest.raises(ValueError, match="history must be an integer >= 0"):
        EnvSpec().build(0, history=-1)
