"""Critics of SPEC §6: the recurrent critic reads the action history, shapes, specs, history transform, bad input."""

import pytest
import torch

from meped_rl.envs import make_env
from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.modules.critic import (
    HISTORY_KEY,
    CriticConfig,
    MLPCritic,
    RecurrentCritic,
    TwinCritic,
    make_action_history_transform,
    make_critic,
)
from meped_rl.modules.keys import MOTION_STATE_DIM

K, A, S = 4, 8, 10
SMALL = CriticConfig(history=K, state_hidden=(16,), hidden_size=8, head_hidden=(8,))
SMALL_MLP = CriticConfig(kind="mlp", mlp_hidden=(16,))


def _inputs(batch=(5,)):
    g = torch.Generator().manual_seed(0)
    return (torch.randn(*batch, S, generator=g), torch.randn(*batch, K * A, generator=g),
            torch.randn(*batch, A, generator=g))


def test_recurrent_critic_reads_history_in_order_and_every_input():
    torch.manual_seed(0)
    critic = RecurrentCritic(S, A, SMALL)
    state, history, action = _inputs()
    q = critic(state, history, action)
    assert q.shape == (5, 1)
    h = history.reshape(5, K, A)
    swapped = h[:, [1, 0, 2, 3]].reshape(5, K * A)  # same actions, another order
    oldest = h.clone()
    oldest[:, 0] += 1.0
    for other in (critic(state, swapped, action), critic(state, oldest.reshape(5, -1), action),
                  critic(state + 1.0, history, action), critic(state, history, action + 0.5)):
        assert not torch.allclose(other, q)
    # the (..., K, A) layout is the same input
    torch.testing.assert_close(critic(state, h, action), q)


def test_critics_value_every_batch_element_on_its_own():
    torch.manual_seed(0)
    rec = RecurrentCritic(S, A, SMALL)
    mlp = MLPCritic(S, A, SMALL_MLP)
    state, history, action = _inputs((3, 4))
    q = rec(state, history, action)
    assert q.shape == (3, 4, 1)
    torch.testing.assert_close(rec(state[1, 2], history[1, 2], action[1, 2]), q[1, 2])
    torch.testing.assert_close(rec(state.reshape(12, S), history.reshape(12, -1), action.reshape(12, A)),
                               q.reshape(12, 1))
    qm = mlp(state, action)
    torch.testing.assert_close(mlp(state[2], action[2]), qm[2])


def test_bad_inputs_are_named():
    critic = RecurrentCritic(S, A, CriticConfig(history=K))
    state, history, action = _inputs()
    with pytest.raises(ValueError, match="state"):
        critic(state[:, :3], history, action)
    with pytest.raises(ValueError, match="action_history"):
        critic(state, history * float("nan"), action)
    with pytest.raises(ValueError, match="history"):
        CriticConfig(history=0)
    with pytest.raises(ValueError, match="kind"):
        CriticConfig(kind="transformer")
    with pytest.raises(ValueError, match="state_hidden"):
        CriticConfig(state_hidden=(16, 0))


@pytest.fixture(scope="module")
def env_and_rollout():
    torch.manual_seed(0)
    env = make_env("walk", num_envs=2, seed=3, time_limit=0.2)  # 10-step episodes
    actor = make_dnn_cpg_actor(env, num_oscillators=4, motion_hidden=[8], robot_hidden=[8], mlp_hidden=[8])
    env.append_transform(actor.make_tensordict_primer())
    env.append_transform(make_action_history_transform(K))
    with torch.no_grad():
        td = env.rollout(14, actor, break_when_any_done=False)
    return env, td


def test_action_history_holds_the_last_k_actions_and_resets(env_and_rollout):
    _, td = env_and_rollout
    hist = td[HISTORY_KEY].reshape(2, 14, K, A).float()
    actions = td["action"].float()
    starts = td["is_init"].reshape(2, 14)
    assert starts[:, 0].all() and starts[:, 10].all() and starts.sum() == 4
    for t in range(14):
        since = t if t < 10 else t - 10  # steps since the episode started
        for j in range(K):  # slot j holds the action of step t - K + j, zeros before the episode began
            back = K - j
            expected = actions[:, t - back] if back <= since else torch.zeros(2, A)
            torch.testing.assert_close(hist[:, t, j], expected)
    # the next-state history is the current one shifted by the action just taken
    torch.testing.assert_close(td["next", HISTORY_KEY][:, 3].reshape(2, K, A).float()[:, -1], actions[:, 3])


def test_factory_sizes_itself_from_specs(env_and_rollout):
    env, td = env_and_rollout
    critic = make_critic(env, CriticConfig(history=K, extra_keys=("base_lin_vel", "foot_contact"),
                                           state_hidden=(16,), hidden_size=8, head_hidden=(8,)))
    # command 4 + robot state 26 + oscillator 4 x 2 + base velocity 3 + contacts 4
    assert critic.core.state_dim == MOTION_STATE_DIM + 26 + 8 + 3 + 4
    assert critic.core.history_length == K and critic.core.action_dim == A
    assert critic.in_keys[-2:] == [HISTORY_KEY, "action"]
    out = critic(td.clone())
    assert out["state_action_value"].shape == (2, 14, 1)
    mlp = make_critic(env, SMALL_MLP)
    assert mlp.core.state_dim == MOTION_STATE_DIM + 26 + 8 and HISTORY_KEY not in mlp.in_keys
    assert torch.isfinite(mlp(td.clone())["state_action_value"]).all()
    with pytest.raises(ValueError, match="lacks critic keys"):
        make_critic(env, CriticConfig(history=K, extra_keys=("no_such_key",)))
    with pytest.raises(ValueError, match=r"critic history 3 .* make_action_history_transform\(3\)"):
        make_critic(env, CriticConfig(history=3))  # the env keeps K = 4 past actions


def test_recurrent_critic_needs_the_history_transform():
    env = make_env("walk", num_envs=2, seed=0, time_limit=0.1)
    with pytest.raises(ValueError, match="make_action_history_transform"):
        make_critic(env)
    with pytest.raises(ValueError, match="history_length"):
        make_action_history_transform(0)


def test_written_out_gru_is_torchs_gru():
    """The critic's GRU (written out for torch.compile) against nn.GRU with the same weights: same last state
    over a sequence, and an nn.GRU state dict loads into it (old checkpoints)."""
    from meped_rl.modules.critic import GRU

    torch.manual_seed(0)
    reference = torch.nn.GRU(A, 8, batch_first=True)
    gru = GRU(A, 8)
    gru.load_state_dict(reference.state_dict())
    x, h0 = torch.randn(5, K + 1, A), torch.randn(5, 8)
    torch.testing.assert_close(gru(x, h0), reference(x, h0.unsqueeze(0))[1][0])
    torch.manual_seed(1)
    fresh_gru = GRU(A, 8)
    torch.manual_seed(1)
    fresh_reference = torch.nn.GRU(A, 8, batch_first=True)
    for a, b in zip(fresh_gru.parameters(), fresh_reference.parameters(), strict=True):
        assert torch.equal(a, b)  # nn.GRU's initialisation, so a seed gives the critic it gave before


@pytest.mark.parametrize("kind", ["recurrent", "mlp"])
def test_value_pair_is_two_critic_values_with_the_second_held(kind):
    """value_pair = (Q(s, a), Q(s, a_pi)) as forward gives them; the second passes gradient to a_pi only."""
    torch.manual_seed(0)
    if kind == "recurrent":
        critic = RecurrentCritic(S, A, SMALL)
    else:
        critic = MLPCritic(S, A, SMALL_MLP)
    state, history, action = _inputs()
    policy_action = torch.randn(5, A, requires_grad=True)

    def value(a):
        return critic(state, history, a) if kind == "recurrent" else critic(state, a)

    q, q_pi = critic.value_pair(state, history, action, policy_action)
    torch.testing.assert_close(q, value(action))
    torch.testing.assert_close(q_pi, value(policy_action))
    grad_a, = torch.autograd.grad(q_pi.sum(), policy_action, retain_graph=True)
    torch.testing.assert_close(grad_a, torch.autograd.grad(value(policy_action).sum(), policy_action)[0])
    params = list(critic.parameters())
    assert all(g is None for g in torch.autograd.grad(q_pi.sum(), params, allow_unused=True))
    assert all(g is not None for g in torch.autograd.grad(q.sum(), params, allow_unused=True))


@pytest.mark.parametrize("kind", ["recurrent", "mlp"])
def test_twin_critic_values_with_both_members_and_the_first_for_the_actor(kind):
    """TwinCritic (TD3): forward = [Q_1, Q_2] of its members run alone; value_pair = (both values of
    a, Q_1 of a_pi with the parameters held: gradient to a_pi only, none to either member)."""
    torch.manual_seed(0)
    cls, config = (RecurrentCritic, SMALL) if kind == "recurrent" else (MLPCritic, SMALL_MLP)
    first, second = cls(S, A, config), cls(S, A, config)
    twin = TwinCritic([first, second])
    state, history, action = _inputs()
    args = (state, history) if kind == "recurrent" else (state,)
    q = twin(*args, action)
    assert q.shape == (5, 2)
    torch.testing.assert_close(q[:, :1], first(*args, action))
    torch.testing.assert_close(q[:, 1:], second(*args, action))
    assert not torch.allclose(q[:, 0], q[:, 1])  # independently initialised
    policy_action = torch.randn(5, A, requires_grad=True)
    q_pair, q_pi = twin.value_pair(state, history if kind == "recurrent" else None, action, policy_action)
    torch.testing.assert_close(q_pair, q)
    torch.testing.assert_close(q_pi, first(*args, policy_action))
    grad_a, = torch.autograd.grad(q_pi.sum(), policy_action, retain_graph=True)
    torch.testing.assert_close(grad_a, torch.autograd.grad(first(*args, policy_action).sum(), policy_action)[0])
    params = list(twin.parameters())
    assert all(g is None for g in torch.autograd.grad(q_pi.sum(), params, allow_unused=True))
    assert all(g is not None for g in torch.autograd.grad(q_pair.sum(), params, allow_unused=True))


def test_twin_critic_from_the_factory_and_bad_members(env_and_rollout):
    env, td = env_and_rollout
    torch.manual_seed(0)
    twin = make_critic(env, CriticConfig(history=K, state_hidden=(16,), hidden_size=8, head_hidden=(8,), twin=True))
    assert isinstance(twin.core, TwinCritic) and twin.recurrent and twin.in_keys[-2:] == [HISTORY_KEY, "action"]
    out = twin(td.clone())["state_action_value"]
    assert out.shape == (2, 14, 2)
    names = set(twin.core.state_dict())
    assert {n.split(".", 2)[1] for n in names} == {"0", "1"}  # members.0.*, members.1.*: one set of weights each
    for p0, p1 in zip(twin.core.members[0].parameters(), twin.core.members[1].parameters(), strict=True):
        assert p0.shape == p1.shape
    assert not torch.equal(twin.core.members[0].head[-1].weight, twin.core.members[1].head[-1].weight)
    mlp_twin = make_critic(env, CriticConfig(kind="mlp", mlp_hidden=(8,), twin=True))
    assert not mlp_twin.recurrent and mlp_twin(td.clone())["state_action_value"].shape == (2, 14, 2)
    with pytest.raises(ValueError, match="two critics of one kind"):
        TwinCritic([RecurrentCritic(S, A, SMALL), MLPCritic(S, A, SMALL_MLP)])
    with pytest.raises(ValueError, match="two critics of one kind"):
        TwinCritic([MLPCritic(S, A, SMALL_MLP)] * 3)
    with pytest.raises(ValueError, match="same state and action sizes"):
        TwinCritic([MLPCritic(S, A, SMALL_MLP), MLPCritic(S + 1, A, SMALL_MLP)])
    with pytest.raises(ValueError, match="twin must be true or false"):
        CriticConfig(twin="yes")
