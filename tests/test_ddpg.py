"""DDPG builders: a dm-control suite task, the real MePed env (smoke), replay shapes, soft update, NaN guard,
config errors."""

import math
from pathlib import Path

import pytest
import torch
from recipe_helpers import load_recipe
from torchrl.envs import Compose, DMControlEnv, DoubleToFloat, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.modules.actor import STATE_KEY, make_dnn_cpg_actor
from meped_rl.modules.critic import HISTORY_KEY, CriticConfig, make_critic
from meped_rl.training.config import load_config
from meped_rl.training.ddpg import (
    SCHEMA,
    NonFiniteLossError,
    add_policy_transforms,
    as_slices,
    check_consistency,
    frames_per_batch,
    make_actor,
    make_base_env,
    make_collector,
    make_ddpg_critic,
    make_exploration,
    make_loss,
    make_optimizers,
    make_replay_buffer,
    make_target_smoothing,
    update,
    update_schedule,
)

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "train_ddpg.yaml"
TINY = ["actor.init=scratch", "optim.compile=false", "env.num_envs=2", "env.episode_steps=12", "optim.batch_size=16",
        "critic.history=3", "critic.state_hidden=[16]", "critic.hidden_size=8", "critic.head_hidden=[8]",
        "critic.mlp_hidden=[16]", "collector.warmup_frames=0", "replay_buffer.size=1000", "replay_buffer.slice_len=4",
        # DDPG (the recipe's default is TD3): the TD3 tests add their options
        "critic.twin=false", "optim.policy_delay=1", "optim.target_noise=0.0"]
TINY_CORE = {"num_oscillators": 4, "motion_hidden": [8], "robot_hidden": [8], "mlp_hidden": [8]}


def tiny_cfg(*overrides):
    return load_config(CONFIG, SCHEMA, [*TINY, *overrides])


def _flat_params(module):
    return torch.cat([p.detach().reshape(-1).clone() for p in module.parameters()])


@pytest.mark.parametrize("kind", ["recurrent", "mlp"])
def test_builders_train_on_a_dm_control_suite_task(kind):
    """The same builders on pendulum swingup (TorchRL's DMControlEnv): collect, store, update."""
    torch.manual_seed(0)
    cfg = tiny_cfg(f"critic.kind={kind}", "critic.extra_keys=[]", "env.num_envs=1", "env.episode_steps=20",
                   "optim.utd_ratio=0.2")
    env = TransformedEnv(DMControlEnv("pendulum", "swingup"), Compose(DoubleToFloat(), InitTracker(), StepCounter()))
    env.set_seed(0)
    actor = make_dnn_cpg_actor(env, motion_keys=["velocity"], robot_state_keys=["orientation", "velocity"],
                               dt=0.02, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    assert critic.core.state_dim == 2 + 1 + 4 * 2  # orientation, velocity, oscillator state
    policy = make_exploration(cfg.exploration, actor, env.action_spec)
    loss, target_updater = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size)
    collector = make_collector(cfg.collector, frames_per_batch(cfg), lambda w: env, policy, env=env)
    actor_before, critic_before = _flat_params(actor), _flat_params(critic)
    for i, batch in enumerate(collector):
        assert batch.shape == (20,) and HISTORY_KEY in batch.keys() and STATE_KEY in batch.keys(True)
        low, high = env.action_spec.space.low, env.action_spec.space.high
        assert ((batch["action"] >= low) & (batch["action"] <= high)).all()
        replay.extend(batch.reshape(-1))
        for _ in range(4):
            out = update(loss, replay.sample(), optimizers, max_grad_norm=1.0)
            target_updater.step()
            assert all(math.isfinite(v) for v in out.values())
        collector.update_policy_weights_()
        if i == 2:
            break
    collector.shutdown()
    assert len(replay) == 60
    assert not torch.equal(_flat_params(actor), actor_before)
    assert not torch.equal(_flat_params(critic), critic_before)


def test_soft_update_moves_targets_by_tau():
    """After one update, target = (1 - tau) target_old + tau online_new (SoftUpdate's definition)."""
    torch.manual_seed(0)
    cfg = tiny_cfg("critic.kind=mlp", "optim.tau=0.25")
    env = make_base_env(cfg.env, 0)
    actor = make_dnn_cpg_actor(env, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    loss, target_updater = make_loss(cfg.optim, actor, make_ddpg_critic(cfg.critic, env))
    optimizers = make_optimizers(cfg.optim, loss)
    with torch.no_grad():
        data = env.rollout(12, actor).reshape(-1)
    old_target = loss.target_value_network_params.clone()
    update(loss, data, optimizers, max_grad_norm=10.0)
    target_updater.step()
    online = loss.value_network_params
    expected = old_target.apply(lambda t, o: 0.75 * t + 0.25 * o, online)
    for key, value in expected.items(True, True):
        torch.testing.assert_close(loss.target_value_network_params[key], value)


def test_nan_loss_raises_and_steps_nothing():
    torch.manual_seed(0)
    cfg = tiny_cfg("critic.kind=mlp")
    env = make_base_env(cfg.env, 0)
    actor = make_dnn_cpg_actor(env, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    loss, _ = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    with torch.no_grad():
        data = env.rollout(6, actor).reshape(-1)
    data["next", "reward"][2] = float("nan")
    before = _flat_params(critic)
    with pytest.raises(NonFiniteLossError, match="loss_value=nan"):
        update(loss, data, optimizers, max_grad_norm=1.0)
    assert torch.equal(_flat_params(critic), before)


@pytest.mark.smoke
def test_builders_wire_the_real_env_and_carry_the_cpg_state():
    """Tiny run on the MePed env: keys, the oscillator state through collection, replay shapes for both samplers."""
    torch.manual_seed(0)
    cfg = tiny_cfg("env.reward=locomotion")
    env = make_base_env(cfg.env, 0)
    actor = make_actor(cfg.actor, env)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    policy = make_exploration(cfg.exploration, actor, env.action_spec)
    collector = make_collector(cfg.collector, frames_per_batch(cfg), lambda w: env, policy, env=env)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.shape == (2, 12)
    for key in ("action", HISTORY_KEY, STATE_KEY, ("next", STATE_KEY), ("next", "reward_terms", "stability"),
                ("cpg", "omega"), ("cpg", "mu"), "is_init"):
        assert key in batch.keys(True), key
    is_init = batch["is_init"].squeeze(-1)
    assert is_init[:, 0].all()
    # carried: the state read at t + 1 is the one written at t (within an episode)
    carry = ~batch["next", "done"].squeeze(-1)[:, :-1]
    z_in, z_out = batch[STATE_KEY][:, 1:], batch["next", STATE_KEY][:, :-1]
    assert torch.equal(z_in[carry], z_out[carry]) and z_out.abs().sum() > 0
    # reset: at an episode start the actor ran from the core's fresh state (a zero state means "start")
    first = batch[:, 0]
    motion = first["command"]
    robot = torch.cat([first[k].reshape(2, -1) for k in actor.robot_state_keys], -1)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        _, z_fresh, _, _ = actor.core(motion, robot, torch.zeros(2, actor.core.num_oscillators, 2))
    torch.testing.assert_close(first["next", STATE_KEY], z_fresh)
    # the primer's zeros were in the carrier at the start, never a state from another episode
    assert torch.equal(first[STATE_KEY], torch.zeros_like(first[STATE_KEY]))

    loss, _ = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    for sampler in ("random", "slice"):
        rb_cfg = tiny_cfg(f"replay_buffer.sampler={sampler}").replay_buffer
        replay = make_replay_buffer(rb_cfg, cfg.optim.batch_size)
        replay.extend(batch.reshape(-1))
        sample = replay.sample()
        assert sample.shape == (16,)
        if sampler == "slice":
            sample = as_slices(sample, rb_cfg.slice_len)
            assert sample.shape == (4, 4)
            traj = sample["collector", "traj_ids"]
            assert (traj == traj[:, :1]).all()  # each slice is within one trajectory
            steps = sample["step_count"].squeeze(-1)
            assert (steps[:, 1:] - steps[:, :-1] == 1).all()  # consecutive steps
        out = update(loss, sample, optimizers, max_grad_norm=1.0)
        assert math.isfinite(out["loss_value"]) and math.isfinite(out["loss_actor"])
    critic_out = critic(batch.clone())
    assert critic_out["state_action_value"].shape == (2, 12, 1)
    critic_mlp = make_critic(env, CriticConfig(kind="mlp", mlp_hidden=(8,)))
    assert critic_mlp(batch.clone())["state_action_value"].shape == (2, 12, 1)


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="optim.gamma"):
        tiny_cfg("optim.gamma=2.0")
    with pytest.raises(ValueError, match="critic.kind"):
        tiny_cfg("critic.kind=lstm")
    with pytest.raises(ValueError, match="env.num_envs"):
        tiny_cfg("env.num_envs=two")
    with pytest.raises(ValueError, match="exploration.sigma_end"):
        check_consistency(tiny_cfg("exploration.sigma_init=0.01", "exploration.sigma_end=0.1"))
    with pytest.raises(ValueError, match="optim.batch_size"):
        check_consistency(tiny_cfg("replay_buffer.sampler=slice", "optim.batch_size=15"))
    with pytest.raises(ValueError, match="actor.checkpoint"):
        check_consistency(tiny_cfg("actor.init=pretrained", "actor.checkpoint=null"))
    with pytest.raises(ValueError, match="logger.eval_yaw_rates"):
        check_consistency(tiny_cfg("logger.eval_speeds=[0.1,0.2]", "logger.eval_yaw_rates=[0.0]"))
    with pytest.raises(ValueError, match=r"logger.eval_speeds\[0\]"):
        tiny_cfg("logger.eval_speeds=[0.5]")  # beyond the command's forward limit
    # TD3's options
    with pytest.raises(ValueError, match="optim.policy_delay"):
        tiny_cfg("optim.policy_delay=0")
    with pytest.raises(ValueError, match="optim.target_noise"):
        tiny_cfg("optim.target_noise=-0.1")
    with pytest.raises(ValueError, match="optim.noise_clip"):
        tiny_cfg("optim.noise_clip=-0.1")
    with pytest.raises(ValueError, match="config key 'optim.noise_clip' must be > 0 when optim.target_noise > 0"):
        check_consistency(tiny_cfg("optim.target_noise=0.05", "optim.noise_clip=0.0"))
    with pytest.raises(ValueError, match="critic.twin"):
        tiny_cfg("critic.twin=maybe")


def test_env_and_critic_sections_are_checked_by_the_envs_and_critics_own_configs():
    """env.speed_range / yaw_rate_range / init_joint_noise / randomization are the env's TaskConfig fields and
    critic the CriticConfig: their values are refused by those dataclasses, under the recipe's keys, at load."""
    from meped_rl.envs.command import FORWARD_LIMITS
    from meped_rl.training.ddpg import task_config

    for override, match in [
        ("env.speed_range=[0.2, 0.1]", r"config key 'env.speed_range': command.forward_range must satisfy"),
        (f"env.speed_range=[0.0, {FORWARD_LIMITS[1] + 0.01}]", r"config key 'env.speed_range'"),
        ("env.yaw_rate_range=[0.0]", r"config key 'env.yaw_rate_range': expected 2 items"),
        ("env.init_joint_noise=0.6", r"config key 'env.init_joint_noise': init_joint_noise must be in \[0, 0.5\]"),
        ("env.randomization.payload=[0.5, 0.1]", r"config key 'env.randomization.payload'"),
        ("env.randomization.action_delay=[0, 11]", r"config key 'env.randomization.action_delay'"),
        ("env.task=obstacles", r"config key 'env.task'.*one of \['walk', 'rough'\]"),
        ("critic.history=0", r"config key 'critic.history': history must be an integer >= 1"),
        ("critic.state_hidden=[]", r"config key 'critic.state_hidden'"),
    ]:
        with pytest.raises(ValueError, match=match):
            tiny_cfg(override)
    cfg = tiny_cfg("env.speed_range=[0.05, 0.1]", "env.randomization.enabled=true",
                   "env.randomization.payload=[0.1, 0.2]")
    env = make_base_env(cfg.env, 0)
    config = env.base_env.robots[0].task.config  # what the env runs with
    assert config == task_config(cfg.env)
    assert config.command.forward_range == (0.05, 0.1) and config.randomization.payload == (0.1, 0.2)
    assert config.init_joint_noise == cfg.env.init_joint_noise
    off = tiny_cfg("env.randomization.enabled=false")
    assert task_config(off.env).randomization == type(config.randomization)()  # nothing randomised


@pytest.mark.smoke
def test_multi_process_collector_runs_the_recipe(tmp_path):
    recipe = load_recipe("train_ddpg")
    cfg = tiny_cfg("collector.num_workers=2", "env.episode_steps=10", "collector.total_frames=80",
                   "collector.warmup_frames=40", "logger.eval_episodes=2", "logger.eval_seconds=0.1",
                   "logger.progress=false", "optim.utd_ratio=0.1")
    result = recipe.train(cfg, tmp_path)
    assert result["status"] == "done" and result["frames_per_batch"] == 2 * 2 * 10
    assert result["iteration"] == 2 and result["updates"] == 8  # 4 per 40-frame batch, both after the warm-up


def test_frozen_motion_encoder_and_behaviour_cloning():
    from meped_rl.training.ddpg import BehaviourCloning, freeze_actor_parts

    torch.manual_seed(0)
    cfg = tiny_cfg("critic.kind=mlp", "optim.actor_lr=0.01")
    env = make_base_env(cfg.env, 0)
    actor = make_dnn_cpg_actor(env, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    bc = BehaviourCloning(actor, weight=5.0)
    assert freeze_actor_parts(actor, "feedback") == ["motion_encoder"]
    loss, _ = make_loss(cfg.optim, actor, make_ddpg_critic(cfg.critic, env))
    optimizers = make_optimizers(cfg.optim, loss)
    with torch.no_grad():
        data = env.rollout(12, actor).reshape(-1)
    inputs = actor.transition_inputs(data)
    with torch.no_grad():
        assert float(bc(actor(data.clone())["action"], inputs)) == 0.0  # the reference is the initial actor
    encoder, rest = _flat_params(actor.core.motion_encoder), _flat_params(actor.core.mlp)
    out = update(loss, data, optimizers, max_grad_norm=10.0, behaviour_cloning=bc)
    assert out["loss_bc"] == 0.0
    update(loss, data, optimizers, max_grad_norm=10.0, behaviour_cloning=bc)
    assert torch.equal(_flat_params(actor.core.motion_encoder), encoder)  # frozen
    assert not torch.equal(_flat_params(actor.core.mlp), rest)  # trained
    with torch.no_grad():
        moved = actor(data.clone())["action"]
        ref = bc.reference(data.clone())["action"]
        torch.testing.assert_close(bc(moved, inputs), 5.0 * ((moved - ref) ** 2).mean())
        assert float(bc(moved, inputs)) > 0


def test_exported_actor_loads_as_a_pretraining_checkpoint(tmp_path):
    from meped_rl.envs import make_env
    from meped_rl.modules.actor import make_dnn_cpg_actor
    from meped_rl.training.ddpg import export_actor
    from meped_rl.training.pretrain import load_pretrained_core

    actor = make_dnn_cpg_actor(make_env("walk", seed=0), num_oscillators=4)
    core = load_pretrained_core(export_actor(tmp_path / "actor.pt", actor, {"speed": 0.1}))
    for name, value in actor.core.state_dict().items():
        torch.testing.assert_close(core.state_dict()[name], value, rtol=0, atol=0)


def _update_setup(kind="recurrent", bc_weight=5.0):
    """A tiny actor, critic, loss, optimisers, a frozen BC reference away from the actor, and replay data."""
    import copy

    from meped_rl.training.ddpg import BehaviourCloning

    torch.manual_seed(0)
    cfg = tiny_cfg(f"critic.kind={kind}", "optim.actor_lr=0.01")
    env = make_base_env(cfg.env, 0)
    actor = make_dnn_cpg_actor(env, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    with torch.no_grad():
        data = env.rollout(12, actor).reshape(-1)
        data["next", "terminated"][3] = True  # one transition that does not bootstrap
    bc = BehaviourCloning(actor, bc_weight)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    setups = []
    for _ in range(2):
        a, c, b = copy.deepcopy(actor), copy.deepcopy(critic), copy.deepcopy(bc)
        loss, target_updater = make_loss(cfg.optim, a, c)
        setups.append((loss, target_updater, make_optimizers(cfg.optim, loss), b))
    return setups, data


@pytest.mark.parametrize("kind", ["recurrent", "mlp"])
def test_update_is_torchrls_ddpg_loss(kind):
    """Three updates of the fused update and of TorchRL's DDPGLoss (its forward, a backward per loss, the BC
    term through the actor modules) move the actor, the critic and the targets alike."""
    (fused, reference), data = _update_setup(kind)
    for _ in range(3):
        out = update(fused[0], data, fused[2], max_grad_norm=1.0, behaviour_cloning=fused[3])
        fused[1].step()
        loss, target_updater, optimizers, bc = reference
        td = loss(data.clone())
        actor = loss.actor_network
        action = actor(data.select(*actor.in_keys, strict=False).clone(False))["action"]
        with torch.no_grad():
            target = bc.reference(data.select(*actor.in_keys, strict=False).clone(False))["action"]
        loss_actor = td["loss_actor"] + bc.weight * ((action - target) ** 2).mean()
        for opt in optimizers.values():
            opt.zero_grad(set_to_none=True)
        td["loss_value"].backward()
        loss_actor.backward()
        for opt in optimizers.values():
            torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], 1.0)
            opt.step()
        target_updater.step()
        assert out["loss_value"] == pytest.approx(float(td["loss_value"].detach()), rel=1e-5)
        assert out["loss_actor"] == pytest.approx(float(loss_actor.detach()), rel=1e-5)
    for name in ("actor_network_params", "value_network_params", "target_actor_network_params",
                 "target_value_network_params"):
        got, want = getattr(fused[0], name), getattr(reference[0], name)
        for key, value in want.items(True, True):
            torch.testing.assert_close(got[key], value, rtol=1e-5, atol=1e-6)


def test_update_is_deterministic_on_cpu():
    (first, second), data = _update_setup()
    for loss, target_updater, optimizers, bc in (first, second):
        for i in range(3):
            update(loss, data, optimizers, max_grad_norm=1.0, train_actor=i > 0, behaviour_cloning=bc)
            target_updater.step()
    assert torch.equal(_flat_params(first[0]), _flat_params(second[0]))


@pytest.mark.slow
def test_compiled_update_gives_the_eager_numbers():
    """optim.compile: the torch.compile-d losses give the eager update's parameters (critic-only, then full).
    Slow: about 2 min of compilation on 2 cores from a cold cache."""
    (eager, compiled), data = _update_setup()
    for compile_, (loss, target_updater, optimizers, bc) in ((False, eager), (True, compiled)):
        for i in range(3):
            update(loss, data, optimizers, max_grad_norm=1.0, train_actor=i > 0, behaviour_cloning=bc,
                   compile=compile_)
            target_updater.step()
    torch.testing.assert_close(_flat_params(compiled[0]), _flat_params(eager[0]), rtol=1e-5, atol=1e-6)


# ---- TD3: twin critics, target-policy smoothing, delayed actor and target updates -------------
def _td3_setup(kind, *overrides):
    """A tiny actor, twin critic and loss whose targets differ from the online networks, and replay data."""
    torch.manual_seed(0)
    cfg = tiny_cfg(f"critic.kind={kind}", "critic.twin=true", "optim.target_noise=0.05", "optim.noise_clip=0.1",
                   "optim.actor_lr=0.01", *overrides)
    env = make_base_env(cfg.env, 0)
    actor = make_dnn_cpg_actor(env, **TINY_CORE)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    loss, target_updater = make_loss(cfg.optim, actor, critic)
    with torch.no_grad():
        data = env.rollout(12, actor).reshape(-1)
        data["next", "terminated"][3] = True  # one transition that does not bootstrap
        for params, core in ((loss.target_actor_network_params, actor.core),
                             (loss.target_value_network_params, critic.core)):
            weights = dict(params.get("core").flatten_keys(".").items())
            for name, _ in core.named_parameters():  # the weights; the buffers (input scales) stay
                weights[name].add_(0.05 * torch.randn_like(weights[name]))
    return cfg, env, actor, critic, loss, target_updater, data


def _target_cores(loss, actor, critic):
    """Copies of the actor's and critic's cores holding the loss's target weights (loaded by name)."""
    import copy

    cores = []
    for core, params in ((actor.core, loss.target_actor_network_params),
                         (critic.core, loss.target_value_network_params)):
        target = copy.deepcopy(core)
        weights = dict(params.get("core").flatten_keys(".").items())
        target.load_state_dict({name: weights[name] for name in core.state_dict()})  # every saved tensor, by name
        cores.append(target)
    return cores


@pytest.mark.parametrize("kind", ["recurrent", "mlp"])
def test_td3_target_is_the_smaller_twin_value_of_the_clipped_smoothed_target_action(kind):
    """The TD target by hand on a tiny net: y = r + gamma (1 - d) min(Q'_1, Q'_2)(s', clip(pi'(s') + noise, low,
    high)) with each target critic run alone; the value loss = mean (Q_1 - y)^2 + mean (Q_2 - y)^2."""
    from meped_rl.training.ddpg import _core_params, _ddpg_losses, transition_tensors

    cfg, env, actor, critic, loss, _, data = _td3_setup(kind)
    # shift the second target critic's output bias so that the two target values cross (the min picks from both)
    nxt = data["next"]
    with torch.no_grad():
        target_actor, target_critic = _target_cores(loss, actor, critic)
        gap = (target_critic(*critic.state_inputs(nxt), target_actor(*actor.transition_inputs(nxt))[0])
               if kind == "recurrent" else
               target_critic(critic.state_inputs(nxt)[0], target_actor(*actor.transition_inputs(nxt))[0]))
        weights = dict(loss.target_value_network_params.get("core").flatten_keys(".").items())
        last_bias = [k for k in weights if k.startswith("members.1.") and k.endswith("bias")][-1]
        weights[last_bias].sub_((gap[:, 1] - gap[:, 0]).median())
    target_actor, target_critic = _target_cores(loss, actor, critic)
    low = env.action_spec.space.low.reshape(-1, 8)[0]
    high = env.action_spec.space.high.reshape(-1, 8)[0]
    n = data.shape[0]
    noise = 0.5 * torch.where(torch.arange(n * 8).reshape(n, 8) % 3 == 0, -1.0, 1.0)  # pushes some past the range
    with torch.no_grad():
        pi_next = target_actor(*actor.transition_inputs(nxt))[0]
        assert ((pi_next + noise > high) | (pi_next + noise < low)).any()  # the clip to the joint range acts
        a_next = torch.maximum(torch.minimum(pi_next + noise, high), low)
        state_next, hist_next = critic.state_inputs(nxt)
        args_next = (state_next, hist_next) if kind == "recurrent" else (state_next,)
        q1_next = target_critic.members[0](*args_next, a_next)
        q2_next = target_critic.members[1](*args_next, a_next)
        assert (q1_next < q2_next).any() and (q2_next < q1_next).any()  # the min picks from both critics
        done = nxt["terminated"].float()
        y = nxt["reward"] + cfg.optim.gamma * (1 - done) * torch.minimum(q1_next, q2_next)
        state, hist = critic.state_inputs(data)
        args = (state, hist) if kind == "recurrent" else (state,)
        q1, q2 = critic.core.members[0](*args, data["action"]), critic.core.members[1](*args, data["action"])
        want_loss = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
    loss_value, _, _, value, target = _ddpg_losses(
        actor, critic, _core_params(loss.target_actor_network_params), _core_params(loss.target_value_network_params),
        None, cfg.optim.gamma, "l2", False, transition_tensors(actor, critic, data), (noise, low, high))
    torch.testing.assert_close(target, y)
    torch.testing.assert_close(target[3], nxt["reward"][3])  # terminated: no bootstrap
    torch.testing.assert_close(value, torch.cat((q1, q2), -1))
    torch.testing.assert_close(loss_value.detach(), want_loss)


def test_td3_losses_are_torchrls_td3_loss():
    """The twin-critic losses with smoothing against TorchRL's TD3Loss holding the same online and target weights:
    both draw the smoothing noise as clip(randn * sigma) from torch's generator, so with one seed they see the
    same noise and give the same value loss (summed over the critics) and actor loss (-Q_1). TD3Loss values s'
    on the actor's input keys only, so the check uses the MLP critic on the actor's observations."""
    import copy

    from torchrl.objectives import TD3Loss

    from meped_rl.modules.critic import CriticModule
    from meped_rl.training.ddpg import _core_params, _ddpg_losses, transition_tensors

    cfg, env, actor, critic, loss, _, data = _td3_setup("mlp", "critic.extra_keys=[]")
    smoothing = make_target_smoothing(cfg.optim, env.action_spec)
    single = CriticModule(copy.deepcopy(critic.core.members[0]), critic.state_keys, critic.history_key)
    ref = TD3Loss(copy.deepcopy(actor), single, bounds=(smoothing.low, smoothing.high), num_qvalue_nets=2,
                  policy_noise=smoothing.sigma, noise_clip=smoothing.noise_clip, loss_function="l2",
                  deactivate_vmap=True)
    ref.make_value_estimator(gamma=cfg.optim.gamma)
    with torch.no_grad():
        for mine, theirs in ((loss.value_network_params, ref.qvalue_network_params),
                             (loss.target_value_network_params, ref.target_qvalue_network_params)):
            for key, value in theirs.items(True, True):
                for i in range(2):
                    value[i].copy_(mine["core", "members", str(i), *key[1:]])
        for mine, theirs in ((loss.actor_network_params, ref.actor_network_params),
                             (loss.target_actor_network_params, ref.target_actor_network_params)):
            for key, value in theirs.items(True, True):
                value.copy_(mine[key])
    torch.manual_seed(3)
    td = ref(data.clone())
    torch.manual_seed(3)
    tensors = transition_tensors(actor, critic, data)
    loss_value, loss_actor, _, _, _ = _ddpg_losses(
        actor, critic, _core_params(loss.target_actor_network_params), _core_params(loss.target_value_network_params),
        None, cfg.optim.gamma, "l2", True, tensors, (smoothing.noise(tensors[4].shape), smoothing.low, smoothing.high))
    torch.testing.assert_close(loss_value.detach(), td["loss_qvalue"].detach())
    torch.testing.assert_close(loss_actor.detach(), td["loss_actor"].detach())


def test_target_smoothing_noise_is_clipped_gaussian():
    """TargetSmoothing.noise: N(0, sigma^2) clipped to +-noise_clip: every value within the clip, the clipped
    fraction P(|z| > clip / sigma) of a standard normal, the unclipped values' spread that of N(0, sigma^2)."""
    from meped_rl.training.ddpg import TargetSmoothing

    cfg = tiny_cfg("optim.target_noise=0.05", "optim.noise_clip=0.1")
    env = make_base_env(cfg.env, 0)
    smoothing = make_target_smoothing(cfg.optim, env.action_spec)
    assert smoothing.sigma == 0.05 and smoothing.noise_clip == 0.1 and smoothing.low.shape == (8,)
    torch.testing.assert_close(smoothing.high, env.action_spec.space.high[0])
    torch.manual_seed(0)
    x = smoothing.noise((200_000, 8))
    assert x.shape == (200_000, 8) and float(x.abs().max()) == pytest.approx(0.1)
    clipped = float((x.abs() >= 0.1).float().mean())
    assert clipped == pytest.approx(math.erfc(2.0 / math.sqrt(2.0)), abs=0.002)  # P(|z| > 2) = 0.0455
    assert float(x.mean()) == pytest.approx(0.0, abs=5e-4)
    # a N(0, 1) truncated to |z| < 2 has variance 1 - 2 * 2 phi(2) / (2 Phi(2) - 1) = 0.7737
    inner = x[x.abs() < 0.1]
    phi2 = math.exp(-2.0) / math.sqrt(2 * math.pi)
    assert float(inner.var()) == pytest.approx(0.05 ** 2 * (1 - 4 * phi2 / math.erf(2 / math.sqrt(2))), rel=0.02)
    assert make_target_smoothing(tiny_cfg().optim, env.action_spec) is None  # target_noise 0: DDPG's target
    with pytest.raises(ValueError, match="noise_clip must be a finite number > 0"):
        TargetSmoothing(0.05, 0.0, smoothing.low, smoothing.high)
    with pytest.raises(ValueError, match="low < high"):
        TargetSmoothing(0.05, 0.1, smoothing.high, smoothing.low)


def test_update_schedule_delays_the_actor_and_the_targets():
    """policy_delay d: the actor and the targets step at updates 0, d, 2d, ...; the actor only after the warm-up;
    d = 1 is DDPG's schedule (targets every update, the actor every update after the warm-up)."""
    cfg = tiny_cfg("optim.policy_delay=2", "optim.critic_warmup_updates=4").optim
    assert [update_schedule(u, cfg) for u in range(8)] == [
        (False, True), (False, False), (False, True), (False, False),
        (True, True), (False, False), (True, True), (False, False)]
    ddpg = tiny_cfg("optim.policy_delay=1", "optim.critic_warmup_updates=2").optim
    assert [update_schedule(u, ddpg) for u in range(4)] == [(False, True), (False, True), (True, True), (True, True)]


def test_td3_update_steps_the_actor_and_targets_every_policy_delay_updates():
    """Seven TD3 updates with policy_delay 3 on the recipe's schedule: the critic moves at each, the actor and
    both target networks only at updates 0, 3 and 6; every step is finite."""
    cfg, env, actor, critic, loss, target_updater, data = _td3_setup("mlp", "optim.policy_delay=3",
                                                                     "optim.critic_warmup_updates=0")
    optimizers = make_optimizers(cfg.optim, loss)
    smoothing = make_target_smoothing(cfg.optim, env.action_spec)

    def snapshot():
        return (_flat_params(actor), _flat_params(critic), loss.target_actor_network_params.clone(),
                loss.target_value_network_params.clone())

    for u in range(7):
        before = snapshot()
        train_actor, step_targets = update_schedule(u, cfg.optim)
        out = update(loss, data, optimizers, 1.0, train_actor, compile=False, smoothing=smoothing)
        if step_targets:
            target_updater.step()
        after = snapshot()
        assert all(math.isfinite(v) for v in out.values())
        assert not torch.equal(before[1], after[1])  # the critics every update
        assert (not torch.equal(before[0], after[0])) == (u % 3 == 0), u
        for old, new in zip(before[2:], after[2:], strict=True):
            assert (old != new).any() == (u % 3 == 0), u


@pytest.mark.slow
def test_compiled_td3_update_gives_the_eager_numbers():
    """optim.compile with TD3's options: the compiled losses (twin critic, smoothing noise passed in) give the eager
    update's parameters over three scheduled updates with the same draws. Slow: minutes of compilation."""
    runs = []
    for compile_ in (False, True):
        cfg, env, actor, critic, loss, target_updater, data = _td3_setup("recurrent", "optim.policy_delay=2",
                                                                         "optim.critic_warmup_updates=1")
        optimizers = make_optimizers(cfg.optim, loss)
        smoothing = make_target_smoothing(cfg.optim, env.action_spec)
        torch.manual_seed(1)
        for u in range(4):
            train_actor, step_targets = update_schedule(u, cfg.optim)
            update(loss, data, optimizers, 1.0, train_actor, compile=compile_, smoothing=smoothing)
            if step_targets:
                target_updater.step()
        runs.append(_flat_params(loss))
    # Adam divides each gradient element by its own scale, so the compiled kernels' rounding in a near-zero element
    # reaches a fraction of one step: 1e-4 is 1 % of the actor's step (lr 0.01); measured 1.9e-5 on 1 of 4084
    torch.testing.assert_close(runs[1], runs[0], rtol=1e-5, atol=1e-4)
