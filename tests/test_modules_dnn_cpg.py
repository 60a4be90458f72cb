"""DNN-CPG core (Fig. 3.7/3.8): shapes, bounds, lookahead, recurrence, TorchScript and torch.export."""

import warnings

import pytest
import torch

from meped_rl.assets import actuator_ranges
from meped_rl.modules import DNNCPG, MOTION_STATE_DIM, ROBOT_STATE_DIM, ROBOT_STATE_KEYS, SimpleDNNCPG

RANGES = torch.as_tensor(actuator_ranges(), dtype=torch.float32)


def make_core(**kw):
    torch.manual_seed(0)
    return DNNCPG(num_oscillators=6, action_low=RANGES[:, 0].tolist(), action_high=RANGES[:, 1].tolist(), **kw)


def inputs(*batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(*batch, MOTION_STATE_DIM, generator=g), torch.randn(*batch, 26, generator=g),
            torch.zeros(*batch, 6, 2))


def test_robot_state_keys_constant():
    assert [k for k, _ in ROBOT_STATE_KEYS] == [
        "joint_pos", "joint_pos_delta", "orientation", "angular_velocity", "linear_acceleration"]
    assert ROBOT_STATE_DIM == 26


def test_shapes_over_leading_dims_and_config_roundtrip():
    core = make_core()
    for batch in [(), (3,), (2, 5)]:
        action, z, omega0, mu = core(*inputs(*batch))
        assert action.shape == (*batch, 8) and z.shape == (*batch, 6, 2)
        assert omega0.shape == (*batch, 1) and mu.shape == (*batch, 1)
    clone = DNNCPG(**core.config)
    clone.load_state_dict(core.state_dict())
    assert torch.equal(clone(*inputs(3))[0], core(*inputs(3))[0])


def test_actions_stay_in_actuator_ranges_and_encoder_outputs_bounded():
    core = make_core()
    with torch.no_grad():
        for p in core.mlp.parameters():
            p.mul_(200.0)  # drive the raw output far out of range
    cmd, rs, z = inputs(64)
    action, _, omega0, mu = core(cmd * 100, rs * 100, z)
    assert bool((action >= RANGES[:, 0]).all() and (action <= RANGES[:, 1]).all())
    assert bool(((omega0 >= 1.0) & (omega0 <= 20.0)).all() and ((mu >= 0.1) & (mu <= 5.0)).all())


def test_zero_state_starts_on_the_limit_cycle():
    core = make_core()
    cmd, rs, z = inputs(4)
    _, z1, omega0, mu = core(cmd, rs, z)
    # one exact step from (sqrt(mu), 0): radius sqrt(mu), harmonic k at angle k omega0 dt
    assert torch.allclose(z1.norm(dim=-1), mu.sqrt().expand(4, 6), rtol=1e-5)
    k = torch.arange(1, 7)
    angle = torch.remainder(k * omega0 * core.config["dt"] + torch.pi, 2 * torch.pi) - torch.pi
    assert torch.allclose(torch.atan2(z1[..., 1], z1[..., 0]), angle, atol=1e-5)
    assert torch.allclose(core.initial_state(cmd), core.oscillator.initial_state(mu))


def test_lookahead_and_sequence_match_stepping():
    core = make_core()
    cmd, rs, z = inputs(3)
    a, zn, _, _ = core(cmd, rs, z)
    acts, zl, _, _ = core.lookahead(cmd, rs, z, 5)
    assert torch.allclose(acts[:, 0], a, atol=1e-6) and torch.allclose(zl, zn)
    zz = z
    for h in range(5):
        ah, zz, _, _ = core(cmd, rs, zz)
        assert torch.allclose(acts[:, h], ah, atol=1e-5)
    T = 6
    g = torch.Generator().manual_seed(1)
    cmds, rss = torch.randn(3, T, MOTION_STATE_DIM, generator=g), torch.randn(3, T, 26, generator=g)
    reset = torch.zeros(3, T, dtype=torch.bool)
    reset[1, 3] = True
    seq, states, _, _ = core.sequence(cmds, rss, z, reset)
    zz = z
    for t in range(T):
        zz = torch.where(reset[:, t, None, None], torch.zeros_like(zz), zz)
        at, zz, _, _ = core(cmds[:, t], rss[:, t], zz)
        assert torch.allclose(seq[:, t], at, atol=1e-6) and torch.allclose(states[:, t], zz)


def test_script_and_export_match_eager():
    core = make_core().eval()
    cmd, rs, z = inputs(3)
    z = core(cmd, rs, z)[1]  # a started state
    ref = core(cmd, rs, z)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scripted = torch.jit.script(core)
    for a, b in zip(scripted(cmd, rs, z), ref, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    assert torch.allclose(scripted.lookahead(cmd, rs, z, 4)[0], core.lookahead(cmd, rs, z, 4)[0], atol=1e-6)
    batch = torch.export.Dim("batch")
    ep = torch.export.export(core, (cmd, rs, z), dynamic_shapes=({0: batch}, {0: batch}, {0: batch}))
    for a, b in zip(ep.module()(cmd, rs, z), ref, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    cmd7, rs7, z7 = inputs(7, seed=3)
    assert torch.allclose(ep.module()(cmd7, rs7, z7)[0], core(cmd7, rs7, z7)[0], atol=1e-6)


def test_vision_encoder_path():
    core = DNNCPG(num_oscillators=4, vision_channels=3, vision_embedding=8)
    cmd, rs, _ = inputs(2)
    out = core(cmd, rs, torch.zeros(2, 4, 2), torch.rand(2, 3, 32, 40))
    assert out[0].shape == (2, 8)
    with pytest.raises(ValueError, match="pixels"):
        core(cmd, rs, torch.zeros(2, 4, 2))


def test_bad_inputs_are_named():
    core = make_core()
    cmd, rs, z = inputs(2)
    with pytest.raises(ValueError, match=rf"motion_state must have shape \[\.\.\., {MOTION_STATE_DIM}\]"):
        core(torch.zeros(2, 3), rs, z)
    with pytest.raises(ValueError, match=r"robot_state must have shape \[\.\.\., 26\]"):
        core(cmd, torch.zeros(2, 25), z)
    with pytest.raises(ValueError, match=r"cpg_state must have shape \[\.\.\., 6, 2\]"):
        core(cmd, rs, torch.zeros(2, 5, 2))
    bad = cmd.clone()
    bad[0, -1] = float("nan")
    with pytest.raises(ValueError, match="motion_state contains non-finite"):
        core(bad, rs, z)
    with pytest.raises(ValueError, match="cpg_state contains non-finite"):
        core(cmd, rs, torch.full_like(z, float("inf")))
    with pytest.raises(ValueError, match="horizon"):
        core.lookahead(cmd, rs, z, 0)
    with pytest.raises(ValueError, match="action_low"):
        DNNCPG(action_low=[0.0] * 8)
    with pytest.raises(ValueError, match="omega_range"):
        DNNCPG(omega_range=(2.0, 1.0))


def test_simple_dnn_cpg_trajectory_matches_stepping():
    model = SimpleDNNCPG(5, [7], 0.001)
    omega0, mu = torch.tensor([[60.0]]), torch.tensor([[1.5]])
    traj = model.trajectory(omega0, mu, 10)
    z = torch.zeros(1, 5, 2)
    for t in range(10):
        out, z = model(omega0, mu, z)
        assert torch.allclose(traj[:, t], out, atol=1e-5)


def test_config_dataclass_is_what_a_checkpoint_stores(tmp_path):
    """DNNCPG(config) and DNNCPG(**fields) build the same core; dict(config) = asdict(config), plain values
    (lists, as checkpoints stored them before the dataclass), round-trips through torch.save(weights_only)."""
    import dataclasses

    from meped_rl.modules import DNNCPGConfig

    config = DNNCPGConfig(num_oscillators=6, motion_hidden=(16,), action_low=RANGES[:, 0].tolist(),
                          action_high=RANGES[:, 1].tolist())
    torch.manual_seed(0)
    core = DNNCPG(config)
    torch.manual_seed(0)
    same = DNNCPG(num_oscillators=6, motion_hidden=[16], action_low=RANGES[:, 0], action_high=RANGES[:, 1])
    assert core.config is config and same.config == config
    for (name, a), (_, b) in zip(core.state_dict().items(), same.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    stored = dict(core.config)
    assert stored == dataclasses.asdict(config) and stored["motion_hidden"] == [16]
    assert all(type(v) in (int, float, str, list, type(None)) for v in stored.values())
    torch.save({"config": stored}, tmp_path / "c.pt")
    loaded = torch.load(tmp_path / "c.pt", weights_only=True)["config"]
    assert DNNCPG(**loaded).config == config
    with pytest.raises(TypeError, match="not both"):
        DNNCPG(config, num_oscillators=4)
    with pytest.raises(TypeError, match="unknown_size"):
        DNNCPG(unknown_size=3)
    with pytest.raises(ValueError, match="mlp_hidden"):
        DNNCPGConfig(mlp_hidden=[0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.num_oscillators = 3
