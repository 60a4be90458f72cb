"""The DNN-CPG TorchRL actor: recurrent-state contract in a Collector, recurrent mode, DDPGLoss.

ToyMePedEnv is a small TorchRL env with the MePed's actor keys (tests the actor without MuJoCo): its
"robot" is eight first-order joints that move halfway to the action each step; the command is
drawn at reset; episodes end (truncated) after ``max_steps``.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv
from torchrl.modules import ValueOperator, set_recurrent_mode
from torchrl.modules.utils import get_primers_from_module
from torchrl.objectives import DDPGLoss

from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.modules.keys import MOTION_STATE_DIM


class ToyMePedEnv(EnvBase):
    def __init__(self, max_steps: int = 7, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        ranges = torch.tensor([[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4)
        self.observation_spec = Composite(
            command=Unbounded(shape=(4,)),
            joint_pos=Unbounded(shape=(8,)),
            joint_pos_delta=Unbounded(shape=(8,)),
            orientation=Unbounded(shape=(4,)),
            angular_velocity=Unbounded(shape=(3,)),
            linear_acceleration=Unbounded(shape=(3,)),
            step_count=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(low=ranges[:, 0], high=ranges[:, 1], shape=(8,))
        self.reward_spec = Unbounded(shape=(1,))
        self.full_done_spec = Composite(
            {k: Categorical(2, shape=(1,), dtype=torch.bool) for k in ("done", "terminated", "truncated")}
        )
        self.max_steps = max_steps
        self._set_seed(seed)

    def _obs(self, joint_pos, delta, command, count) -> TensorDict:
        return TensorDict(
            command=command,
            joint_pos=joint_pos,
            joint_pos_delta=delta,
            orientation=torch.tensor([1.0, 0.0, 0.0, 0.0]),
            angular_velocity=torch.zeros(3),
            linear_acceleration=torch.tensor([0.0, 0.0, 9.81]),
            step_count=count,
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        speed = 0.01 + 0.09 * torch.rand((), generator=self.rng)
        command = torch.stack([torch.tensor(1.0), torch.tensor(0.0), speed, torch.tensor(0.0)])
        zeros = torch.zeros(8)
        out = self._obs(zeros, zeros, command, torch.zeros(1, dtype=torch.int64))
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        out.set("truncated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        pos = tensordict["joint_pos"]
        new = pos + 0.5 * (tensordict["action"] - pos)
        count = tensordict["step_count"] + 1
        out = self._obs(new, new - pos, tensordict["command"], count)
        truncated = count >= self.max_steps
        out.set("reward", -(new**2).sum(-1, keepdim=True))
        out.set("done", truncated)
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        out.set("truncated", truncated)
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))


def collect(actor, frames=20, max_steps=7):
    env = ToyMePedEnv(max_steps=max_steps)
    collector = Collector(
        env, actor, frames_per_batch=frames, total_frames=frames, auto_register_policy_transforms=True
    )
    data = next(iter(collector))
    collector.shutdown()
    return data


def make_actor(horizon=3):
    torch.manual_seed(0)
    return make_dnn_cpg_actor(ToyMePedEnv(), horizon=horizon, num_oscillators=6)


def test_factory_sizes_from_specs():
    actor = make_actor()
    core = actor.core
    dims = (core.motion_dim, core.robot_state_dim, core.action_dim, core.num_oscillators)
    assert dims == (4, 26, 8, 6)  # the toy env's command
    assert core.config["action_low"][:2] == pytest.approx([-0.7854, -0.5236])
    assert core.config["robot_input_scale"][-1] == 10.0  # linear acceleration ~ g
    primer = get_primers_from_module(actor)
    assert ("cpg", "z") in primer.primers.keys(True, True)


def test_collector_carries_state_and_reinitialises_at_is_init():
    actor = make_actor()
    data = collect(actor)
    is_init = data["is_init"].squeeze(-1)
    assert is_init.tolist() == [True] + [False] * 6 + [True] + [False] * 6 + [True] + [False] * 5
    z, z_next = data["cpg", "z"], data["next", "cpg", "z"]
    carried = ~is_init[1:]
    assert torch.equal(z[1:][carried], z_next[:-1][carried])  # the primer feeds the state back
    assert float(z[is_init].abs().max()) == 0.0  # reset state (the primer's zeros)
    assert float(z[~is_init].abs().min(-1).values.min()) > 0
    # after a reset the actor restarts from the on-cycle initial state, not the previous episode's
    with torch.no_grad():
        fresh = actor.core(data["command"][is_init], torch.cat([data[k][is_init] for k in actor.robot_state_keys], -1),
                           torch.zeros(int(is_init.sum()), 6, 2))
    assert torch.allclose(z_next[is_init], fresh[1], atol=1e-6)
    assert torch.allclose(data["action"][is_init], fresh[0], atol=1e-6)
    assert data["cpg", "lookahead"].shape == (20, 3, 8)
    assert torch.allclose(data["cpg", "lookahead"][:, 0], data["action"])
    # every action within the action spec
    spec = ToyMePedEnv().action_spec
    assert bool(spec.is_in(data["action"]))


def test_no_leak_across_episodes():
    """Two episodes that see the same inputs produce the same actions: nothing leaks through z."""
    actor = make_actor()
    td = TensorDict(
        {
            "command": torch.tensor([1.0, 0.0, 0.05, 0.0]),
            "joint_pos": torch.zeros(8), "joint_pos_delta": torch.zeros(8),
            "orientation": torch.tensor([1.0, 0.0, 0.0, 0.0]), "angular_velocity": torch.zeros(3),
            "linear_acceleration": torch.tensor([0.0, 0.0, 9.81]),
            ("cpg", "z"): torch.zeros(6, 2), "is_init": torch.tensor([True]),
        }
    )
    first = []
    state = td["cpg", "z"]
    for episode in range(2):
        for t in range(5):
            step = td.clone()
            step["is_init"] = torch.tensor([t == 0])
            step["cpg", "z"] = state if t else torch.full((6, 2), 0.7)  # garbage left by a previous episode
            out = actor(step)
            state = out["next", "cpg", "z"]
            if episode == 0:
                first.append(out["action"])
            else:
                assert torch.allclose(out["action"], first[t], atol=1e-6)


def test_recurrent_mode_slice_equals_stepping_and_handles_resets():
    actor = make_actor(horizon=2)
    data = collect(actor, frames=14, max_steps=7)
    with torch.no_grad():
        seq = data.clone().unsqueeze(0)  # (1, T): one slice with a reset in the middle
        for key in ("action", ("cpg", "lookahead"), ("next", "cpg", "z")):
            del seq[key]
        seq["cpg", "z"][:, 1:] = 0.0  # recurrent mode must rebuild these from the first state
        with set_recurrent_mode(True):
            out = actor(seq)
    assert torch.allclose(out["action"][0], data["action"], atol=1e-5)
    assert torch.allclose(out["next", "cpg", "z"][0], data["next", "cpg", "z"], atol=1e-5)
    assert torch.allclose(out["cpg", "lookahead"][0], data["cpg", "lookahead"], atol=1e-5)
    # a (B,) batch in recurrent mode is independent transitions with their stored states
    with torch.no_grad(), set_recurrent_mode(True):
        flat = actor(data.clone().exclude("action"))
    assert torch.allclose(flat["action"], data["action"], atol=1e-6)


class Critic(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(4 + 8 + 8, 32), nn.ELU(), nn.Linear(32, 1))

    def forward(self, command, joint_pos, action):
        return self.net(torch.cat([command, joint_pos, action], -1))


@pytest.mark.parametrize("shape", ["transitions", "slices"])
def test_actor_inside_ddpg_loss(shape):
    actor = make_actor()
    data = collect(actor, frames=14)
    value = ValueOperator(Critic(), in_keys=["command", "joint_pos", "action"], out_keys=["state_action_value"])
    loss = DDPGLoss(actor, value, loss_function="l2", delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=0.99)
    batch = data if shape == "transitions" else data.reshape(2, 7)
    with set_recurrent_mode(True):
        losses = loss(batch)
    assert torch.isfinite(losses["loss_actor"]) and torch.isfinite(losses["loss_value"])
    losses["loss_actor"].backward()
    grads = [p.grad for p in actor.core.motion_encoder.parameters()]
    assert any(g is not None and bool(g.abs().sum() > 0) for g in grads)


def test_factory_on_foreign_keys_and_errors():
    spec = Composite(position=Unbounded(shape=(6,)), velocity=Unbounded(shape=(5,)), target=Unbounded(shape=(2,)))
    action = Bounded(low=-1.0, high=1.0, shape=(3,))
    actor = make_dnn_cpg_actor((spec, action), motion_keys=["target"], robot_state_keys=["position", "velocity"],
                               num_oscillators=4)
    td = TensorDict(position=torch.randn(5, 6), velocity=torch.randn(5, 5), target=torch.randn(5, 2),
                    is_init=torch.ones(5, 1, dtype=torch.bool), batch_size=[5])  # a first step: no state yet
    out = actor(td)
    assert out["action"].shape == (5, 3) and bool((out["action"].abs() <= 1).all())
    with pytest.raises(ValueError, match="robot_state_keys"):
        make_dnn_cpg_actor((spec, action), motion_keys=["target"])
    with pytest.raises(ValueError, match="lacks keys"):
        make_dnn_cpg_actor(ToyMePedEnv(), motion_keys=["goal"])
    with pytest.raises(ValueError, match="motion_dim"):
        make_dnn_cpg_actor(ToyMePedEnv(), core=actor.core)
    with pytest.raises(TypeError, match="EnvBase"):
        make_dnn_cpg_actor(42)
    with pytest.raises(KeyError, match="joint_pos"):
        make_actor()(TensorDict(command=torch.zeros(4)))
    with pytest.raises(ValueError, match="horizon"):
        DNNCPGActor(actor.core, horizon=-1)


def test_default_keys_are_the_package_key_lists():
    from meped_rl.modules import MOTION_STATE_KEYS, ROBOT_STATE_DIM, ROBOT_STATE_KEYS
    from meped_rl.modules.actor import INPUT_SCALES

    actor = make_actor()
    assert actor.robot_state_keys == [k for k, _ in ROBOT_STATE_KEYS]
    assert actor.motion_keys == [k for k, _ in MOTION_STATE_KEYS]
    assert DNNCPGActor(actor.core).robot_state_keys == actor.robot_state_keys
    assert actor.core.robot_state_dim == ROBOT_STATE_DIM
    assert all(len(INPUT_SCALES[k]) == n for k, n in (*MOTION_STATE_KEYS, *ROBOT_STATE_KEYS))


def _first_step(batch=3):
    env = ToyMePedEnv()
    td = env.reset().expand(batch).clone()
    td["command"][:, 2] = torch.linspace(0.02, 0.1, batch)
    return td.exclude("done", "terminated", "truncated")


def test_missing_state_is_an_error_except_on_a_first_step():
    """Without ("cpg", "z") every step would restart the CPG from phase 0: refuse it."""
    actor = make_actor(horizon=0)
    td = _first_step()
    with torch.no_grad():
        given = td.clone().set(("cpg", "z"), torch.zeros(3, 6, 2)).set("is_init", torch.ones(3, 1, dtype=torch.bool))
        reference = actor(given)
        first = actor(td.clone().set("is_init", torch.ones(3, 1, dtype=torch.bool)))  # a first step needs none
    assert torch.equal(first["action"], reference["action"])
    assert torch.equal(first["next", "cpg", "z"], reference["next", "cpg", "z"])
    partly = torch.tensor([[True], [False], [True]])
    for is_init in (None, torch.zeros(3, 1, dtype=torch.bool), partly):
        step = td.clone() if is_init is None else td.clone().set("is_init", is_init)
        with pytest.raises(KeyError, match=r"make_tensordict_primer.*auto_register_policy_transforms"):
            actor(step)
    with pytest.raises(KeyError, match="auto_register_policy_transforms"), set_recurrent_mode(True):
        actor(td.clone().unsqueeze(1).set("is_init", torch.zeros(3, 1, 1, dtype=torch.bool)))
    # an env without the primer: the second step has no state to read (and so fails loudly)
    env = TransformedEnv(ToyMePedEnv(), InitTracker())
    with pytest.raises(KeyError, match="primer"):
        env.rollout(3, actor)


def test_manual_primer_and_init_tracker_work_too():
    actor = make_actor(horizon=0)
    env = TransformedEnv(ToyMePedEnv(), InitTracker())
    env.append_transform(actor.make_tensordict_primer())
    rollout = env.rollout(6, actor)
    assert torch.equal(rollout["cpg", "z"][1:], rollout["next", "cpg", "z"][:-1])


def test_actor_on_the_meped_env():
    """The real env (MuJoCo): the factory sizes itself from its specs and the state contract holds."""
    from meped_rl.envs import make_env

    env = make_env("walk", num_envs=2, seed=0)
    torch.manual_seed(0)
    actor = make_dnn_cpg_actor(env, horizon=2)
    assert (actor.core.motion_dim, actor.core.robot_state_dim, actor.core.action_dim) == (MOTION_STATE_DIM, 26, 8)
    collector = Collector(env, actor, frames_per_batch=20, total_frames=20, auto_register_policy_transforms=True)
    data = next(iter(collector))
    collector.shutdown()
    assert data.shape == (2, 10)
    assert torch.equal(data["cpg", "z"][:, 1:], data["next", "cpg", "z"][:, :-1])
    assert float(data["cpg", "z"][:, 0].abs().max()) == 0.0 and bool(data["is_init"][:, 0].all())
    low, high = env.action_spec.space.low[0].float(), env.action_spec.space.high[0].float()
    assert bool(((data["action"] >= low) & (data["action"] <= high)).all())
