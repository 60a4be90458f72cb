"""Stability reward (SPEC §4, eq. 4.8–4.32) and the TorchRL reward transforms."""

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from meped_rl.envs import make_env
from meped_rl.envs.torchrl_env import get_physics
from meped_rl.gaits.drive import drive_function, leg_phase
from meped_rl.kinematics import foot_positions, predict_next_support_line
from meped_rl.rewards import (
    ZMPStabilityReward,
    edge_distance,
    make_reward_transform,
    sin_tau,
    support_line_weights,
    virtual_support_frame,
    zmp_gain,
)

G = (0.0, 0.0, -9.81)


def _t(*x):
    return torch.tensor(x, dtype=torch.float64)


def test_edge_distance_is_signed_distance_to_the_quadrilateral():
    # square |y| + |z| <= 1 with A, B on the z axis: each min is the distance to that side's boundary
    a, b, c, d = _t(0, -1), _t(0, 1), _t(1, 0), _t(-1, 0)
    d_edge, dists = edge_distance(_t(0, 0), a, b, c, d)
    assert float(d_edge) == pytest.approx(2 / math.sqrt(2))
    assert (dists > 0).all()
    _, dists_out = edge_distance(_t(2, 0), a, b, c, d)  # outside on the +y side: negative there
    assert dists_out[:2].max() < 0 and dists_out[2:].min() > 0
    assert float(edge_distance(_t(0, 1.5), a, b, c, d)[0]) < 0  # beyond the front foot: d_edge < 0
    assert float(edge_distance(_t(0, 0.5), a, b, c, d)[0]) < float(d_edge)  # falls off towards B
    torch.testing.assert_close(edge_distance(_t(0.2, 0.1), a, b, d, c)[0], edge_distance(_t(0.2, 0.1), a, b, c, d)[0])


def test_sin_tau_and_weights():
    x = _t(0, 0, -1)
    assert float(sin_tau(_t(0, 0, 0), _t(0, 0, 0.1), x)) == pytest.approx(0.0)
    assert float(sin_tau(_t(0.1, 0, 0), _t(0, 0, 0.1), x)) == pytest.approx(math.sin(math.pi / 4))
    assert float(sin_tau(_t(0, 0, 0), _t(0, 0, 0), x)) == 0.0  # CoM on the plane: finite
    t = torch.linspace(0, 1, 1001, dtype=torch.float64)
    wc, wl = support_line_weights(t, 0.4)
    assert wc[t < 0.1].eq(1).all() and wc[t > 0.3 + 1e-9].eq(0).all()
    torch.testing.assert_close(wc + wl, torch.ones_like(t))
    assert float(support_line_weights(_t(0.2), 0.4)[0]) == pytest.approx(0.5)  # -2t/T_b + 1.5
    assert wc.diff().abs().max() <= 2 / 0.4 * 1e-3 + 1e-12  # continuous, slope 2/T_b
    eta = zmp_gain(_t(0.0, 0.05), 0.122, 0.122)
    assert torch.isfinite(eta).all() and float(eta[1]) == pytest.approx(0.005 * 0.244 / 0.05)


def test_virtual_support_frame_on_flat_ground_and_degenerate_lines():
    bl, fr, br, fl = _t(-0.1, 0.1, 0), _t(0.1, -0.1, 0), _t(-0.1, -0.1, 0), _t(0.1, 0.1, 0)
    f = virtual_support_frame(bl, fr, br, fl, br, fl, 0.5, G)  # previous and next lines cross AB
    torch.testing.assert_close(f.x, _t(0, 0, -1))
    torch.testing.assert_close(f.z, (fr - bl) / (fr - bl).norm())
    torch.testing.assert_close(torch.linalg.cross(f.y, f.z), f.x)
    assert not bool(f.degenerate)
    same = virtual_support_frame(bl, fr, bl, fr, bl, fr, 1.0, G)  # previous line = current (after reset)
    torch.testing.assert_close(same.x, _t(0, 0, -1))
    coincident = virtual_support_frame(bl, bl, bl, bl, bl, bl, 0.0, G)
    assert bool(coincident.degenerate)
    assert all(torch.isfinite(v).all() for v in coincident[:4])
    # a sloped support plane: the next line raised by 2 cm tilts x_s, still pointing down
    tilted = virtual_support_frame(bl, fr, br, fl, br + _t(0, 0, 0.02), fl + _t(0, 0, 0.02), 0.0, G)
    assert float(tilted.x[2]) < -0.9 and float(tilted.x @ tilted.z) == pytest.approx(0.0, abs=1e-12)


# ---- the transform through a smooth synthetic walk: continuity (jumps shrink with the time step) ----

PERIOD, BETA = 0.8, 0.75


def _walk_series(dt, seconds=2.0):
    """M_stability and its terms along a smooth walk: FK feet of the drive function, analytic contacts,
    a CoM on a smooth path with analytic acceleration (given to the transform as env keys)."""
    t = torch.arange(0.0, seconds, dt, dtype=torch.float64)
    q = drive_function(t, BETA * PERIOD, (1 - BETA) * PERIOD, 0.35, 0.6)
    tau = leg_phase(t, torch.tensor(BETA * PERIOD), torch.tensor((1 - BETA) * PERIOD))
    swing = (tau >= BETA * PERIOD / 2) & (tau < PERIOD * (2 - BETA) / 2)
    v = torch.tensor([0.04, 0.0, 0.0], dtype=torch.float64)
    base = torch.tensor([0.0, 0.0, 0.1], dtype=torch.float64) + t[:, None] * v
    quat = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(len(t), 4)
    feet = foot_positions(q, base, quat)
    w = 2 * math.pi / PERIOD
    sway = torch.stack([torch.sin(w * t), torch.cos(2 * w * t), 0 * t], -1)
    dsway = torch.stack([w * torch.cos(w * t), -2 * w * torch.sin(2 * w * t), 0 * t], -1)
    ddsway = torch.stack([-w * w * torch.sin(w * t), -4 * w * w * torch.cos(2 * w * t), 0 * t], -1)
    td = TensorDict({
        "com_pos": base + 0.005 * sway, "com_vel": v + 0.005 * dsway, "com_acc": 0.005 * ddsway,
        "angular_momentum": 1e-4 * sway, "angular_momentum_rate": 1e-4 * dsway,
        "foot_pos": feet, "foot_contact": (~swing).double(), "base_pos": base, "base_quat": quat,
        "command": torch.tensor([1.0, 0.0, 0.04, 0.0], dtype=torch.float64).expand(len(t), 4),
    }, batch_size=[len(t)])
    tr = ZMPStabilityReward("simplified", step_duration=PERIOD / 2, control_dt=dt, next_line="current")
    tr._reset(None, td[0].clone())
    rows = []
    for k in range(1, len(t)):
        nxt = td[k].clone()
        tr._step(td[k - 1], nxt)
        rows.append([float(nxt["reward_terms", "stability"])]
                    + [float(nxt["reward_info", n]) for n in ("d_edge", "sin_tau", "d_spt")]
                    + [bool(nxt["reward_flags", "unsupported"])])
    return np.array(rows)


def test_stability_terms_are_continuous_through_every_phase_of_the_walk():
    coarse, fine = _walk_series(0.004), _walk_series(0.002)
    assert np.isfinite(coarse).all() and not coarse[:, 4].any()  # three or four feet always down
    # The first line change after the reset comes at t = 0.1 s < 0.75 T_b: the clock started at the
    # reset, not at a line change, so d_spt jumps there by omega_C(0.1 s) (d_C - d_L) once. Skip it.
    coarse, fine = coarse[int(0.15 / 0.004):], fine[int(0.15 / 0.002):]
    jump_coarse = np.abs(np.diff(coarse[:, :4], axis=0)).max(0)
    jump_fine = np.abs(np.diff(fine[:, :4], axis=0)).max(0)
    # a jump would stay the same size when the step halves; a continuous signal's steps halve
    assert (jump_fine < 0.6 * jump_coarse).all(), (jump_coarse, jump_fine)
    assert jump_fine[0] < 2e-3  # m per 2 ms: the steepest change of M_stability along the walk
    assert (coarse[:, 1] > 0).all()  # the ZMP stays inside the support quadrilateral


# ---- T_b: from the actor's omega_0, else the measured support phase, else the default ----

SQUARE = ((0.06, -0.06, 0.0), (-0.06, -0.06, 0.0), (0.06, 0.06, 0.0), (-0.06, 0.06, 0.0))  # FR, BR, FL, BL
COM_XY = (0.03, 0.01)
# statics on flat ground: the ZMP is the CoM's vertical projection; its distances to the two diagonals
# BL-FR (y = -x, diagonal 0) and BR-FL (y = x, diagonal 1)
DIST = (abs(COM_XY[0] + COM_XY[1]) / math.sqrt(2), abs(COM_XY[0] - COM_XY[1]) / math.sqrt(2))


def _omega_c(t, t_b):
    """SPEC §4's ω_C (eq. 4.27, with the t fix), written out piecewise."""
    if t < 0.25 * t_b:
        return 1.0
    if t < 0.75 * t_b:
        return -2 * t / t_b + 1.5
    return 0.0


def _static(contact, batch=(), omega=None):
    td = TensorDict({
        "com_pos": _t(*COM_XY, 0.1), "com_vel": _t(0, 0, 0), "angular_momentum": _t(0, 0, 0),
        "foot_pos": torch.tensor(SQUARE, dtype=torch.float64), "foot_contact": _t(*contact),
        "base_pos": _t(0, 0, 0.1), "base_quat": _t(1, 0, 0, 0), "command": _t(1, 0, 0, 0),  # v_d = 0
    }, batch_size=[]).expand(*batch).clone()
    if omega is not None:
        td["cpg", "omega"] = torch.tensor(omega, dtype=torch.float64).reshape(*batch, 1)
    return td


def _d_spt(tr, td):
    nxt = td.exclude("cpg").clone()
    tr._step(td, nxt)
    return nxt["reward_info", "d_spt"].reshape(-1).double()


def test_step_duration_is_pi_over_omega_from_the_actor():
    # four feet down: the line stays diagonal 0 (next: diagonal 1), t = k dt since the reset
    periods = (1.2, 0.6)  # slow and fast gaits: T_b = T/2 = 0.6 s and 0.3 s
    td = _static((1, 1, 1, 1), batch=(2,), omega=[2 * math.pi / p for p in periods])
    tr = ZMPStabilityReward("simplified", step_duration=0.4, next_line="current")
    tr._reset(None, td.exclude("cpg").clone())
    for k in range(1, 50):
        got = _d_spt(tr, td)
        for i, period in enumerate(periods):
            w = _omega_c(k * 0.02, period / 2)
            assert float(got[i]) == pytest.approx(w * DIST[0] + (1 - w) * DIST[1], abs=1e-7), (k, i)
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="omega"):
            _d_spt(tr, _static((1, 1, 1, 1), batch=(2,), omega=[bad, 5.0]))
    wrong = _static((1, 1, 1, 1), batch=(2,))
    wrong["cpg", "omega"] = torch.ones(2, 3)
    with pytest.raises(ValueError, match="omega"):
        _d_spt(tr, wrong)


def test_step_duration_without_omega_is_the_measured_support_phase():
    # scripted contacts: diagonal 0 for 10 steps, diagonal 1 for 45 steps (0.9 s), then diagonal 0 again
    diag0, diag1 = (1, 0, 0, 1), (0, 1, 1, 0)
    tr = ZMPStabilityReward("simplified", step_duration=0.4, next_line="current")
    tr._reset(None, _static(diag0))

    def check(contact, steps, t_b, line):
        for k in range(steps):  # the line changes at the first step of the phase: t = k dt
            w = _omega_c(k * 0.02, t_b)
            expected = w * DIST[line] + (1 - w) * DIST[1 - line]
            assert float(_d_spt(tr, _static(contact))) == pytest.approx(expected, abs=1e-7), (k, t_b)

    for _ in range(10):
        _d_spt(tr, _static(diag0))
    check(diag1, 45, 0.4, 1)  # the phase before began at the reset: not measured, the default T_b
    check(diag0, 60, 0.9, 0)  # T_b = the 0.9 s the diagonal-1 phase lasted
    tr._reset(None, _static(diag0))  # a reset forgets the measured phase
    _d_spt(tr, _static(diag0))
    check(diag1, 40, 0.4, 1)


# ---- through the real env: finite everywhere, edge cases, resets ----


def _rollout_terms(env, actions, setup=None):
    td = env.reset()
    if setup is not None:
        setup(get_physics(env))
    out = []
    for a in actions:
        td["action"] = a
        step = env.step(td)
        nxt = step["next"]
        out.append(torch.cat([nxt["reward"].reshape(-1)] + [nxt["reward_terms", n].reshape(-1)
                                                             for n in ("stability", "energy", "velocity")]))
        if bool(nxt["done"].any()):
            break
        td = env.step_mdp(step)
    return torch.stack(out), nxt


def test_locomotion_reward_in_the_env_finite_for_a_walk_standing_still_and_zero_command():
    t = torch.arange(1, 101) * 0.02
    walk = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
    env = make_env("walk", "meped", seed=0, reward="locomotion")
    terms, nxt = _rollout_terms(env, walk)
    assert torch.isfinite(terms).all() and len(terms) == 100
    assert (terms[:, 2] < 0).all()  # -COT
    still = make_env("walk", "simplified", seed=1, reward="locomotion", command={"speed_range": (0.0, 0.0)})
    terms, nxt = _rollout_terms(still, torch.zeros(50, 8))  # v_d = 0 and v ~ 0
    assert torch.isfinite(terms).all()
    assert float(nxt["command"][2:].norm()) == 0.0


def test_rewards_finite_and_flagged_on_the_back_and_on_one_foot():
    env = make_env("walk", "simplified", seed=2, reward="locomotion", termination={"max_tilt": math.pi})

    def flip(physics):
        physics.data.qpos[2] = 0.1
        physics.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # 180 deg about x: on its back

    terms, nxt = _rollout_terms(env, torch.zeros(10, 8), setup=flip)
    assert torch.isfinite(terms).all()
    assert bool(nxt["reward_flags", "unsupported"].all())
    # one foot down, the others in the air (synthetic state)
    tr = make_reward_transform("stability")
    td = TensorDict({
        "com_pos": _t(0, 0, 0.1), "com_vel": _t(0, 0, 0), "angular_momentum": _t(0, 0, 0),
        "foot_pos": _t(0.1, -0.1, 0, -0.1, -0.1, 0.03, 0.1, 0.1, 0.03, -0.1, 0.1, 0.03).reshape(4, 3),
        "foot_contact": _t(1, 0, 0, 0), "base_pos": _t(0, 0, 0.1), "base_quat": _t(1, 0, 0, 0),
        "command": _t(1, 0, 0, 0),
    }, batch_size=[])
    tr._reset(None, td.clone())
    nxt = td.clone()
    tr._step(td, nxt)
    assert math.isfinite(float(nxt["reward"])) and bool(nxt["reward_flags", "unsupported"])


def test_partial_reset_resets_only_that_env_and_batched_env_matches_single():
    # the batched env seeds robot i with seed + i: the same episodes as a single env with that seed
    seed, names = 4, ("stability", "energy", "velocity")
    env = make_env("walk", "simplified", seed=seed, num_envs=2, reward="locomotion")
    singles = [make_env("walk", "simplified", seed=seed + i, reward="locomotion") for i in range(2)]
    td, tds = env.reset(), [e.reset() for e in singles]
    t = torch.arange(1, 31) * 0.02
    acts = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
    acts = acts + 0.03 * torch.randn(30, 8, generator=torch.Generator().manual_seed(0))
    for a in acts:
        step = env.step(td.set("action", a.expand(2, 8)))
        for i, e in enumerate(singles):
            one = e.step(tds[i].set("action", a))
            assert not bool(one["next", "done"])
            for key in ("reward", *(("reward_terms", n) for n in names), ("reward_info", "zmp_o")):
                torch.testing.assert_close(step["next", key][i], one["next", key], rtol=1e-5, atol=1e-6)
            tds[i] = e.step_mdp(one)
        td = env.step_mdp(step)
    assert not torch.equal(step["next", "reward"][0], step["next", "reward"][1])  # two different episodes
    stab = next(t for t in env.transform if hasattr(t, "terms")).terms[0]
    assert bool(stab._state["timed"].all())  # the support line changed: its state was compared too
    clock = stab._state["t"].clone()
    td["_reset"] = torch.tensor([[True], [False]])
    env.reset(td)
    assert float(stab._state["t"][0]) == 0.0 and float(stab._state["t"][1]) == float(clock[1])


@pytest.mark.parametrize("horizon", [1, 5])
def test_lookahead_next_line_is_fk_of_the_last_lookahead_step(horizon):
    # Timing: the actor writes the lookahead at time t; row k is the target held over [t + k dt, t + (k+1) dt],
    # so the last row is reached at t + H dt. The base moves at constant velocity, p(s) = p0 + v s, and the
    # reward sees the pose of the next state, p(t + dt).
    dt, t = 0.02, 0.3
    q = torch.zeros(3, horizon, 8)
    q[:, -1, 5] = 0.5  # FL knee up at the end of the horizon
    p0, vel = torch.tensor([0.01, -0.02, 0.1]), torch.tensor([0.1, 0.05, 0.0])
    quat = torch.tensor([1.0, 0, 0, 0]).expand(3, 4)
    base = lambda s: (p0 + vel * s).expand(3, 3)  # noqa: E731
    a, b = predict_next_support_line(q, base(t + dt), quat, vel.expand(3, 3), torch.zeros(3, dtype=torch.long), dt)
    feet = foot_positions(q[:, -1], base(t + horizon * dt), quat)
    torch.testing.assert_close(a, feet[:, 1])  # next line of diagonal 0 is diagonal 1: BR -> FL
    torch.testing.assert_close(b, feet[:, 2])


def test_factory_validates_kind_weights_and_options():
    with pytest.raises(ValueError, match="unknown reward kind"):
        make_reward_transform("speed")
    with pytest.raises(ValueError, match="unknown reward weights"):
        make_reward_transform("locomotion", weights={"stabilty": 1.0})
    with pytest.raises(ValueError, match="finite"):
        make_reward_transform("locomotion", weights={"energy": float("nan")})
    with pytest.raises(ValueError, match="unknown reward options"):
        make_reward_transform("locomotion", step_time=0.4)
    with pytest.raises(ValueError, match="step_duration"):
        make_reward_transform("locomotion", step_duration=0.0)
    with pytest.raises(ValueError, match="next_line"):
        make_reward_transform("stability", next_line="guess")
    assert make_reward_transform("energy", weights={"energy": 2.0}).weight == 2.0


def test_single_env_resets_again_after_an_episode_ends():
    # batch shape () (1 env): the second reset merges the fresh support-line state into the old one
    env = make_env("walk", "simplified", seed=0, reward="locomotion", time_limit=0.1)
    td = env.reset()
    for _ in range(12):  # two episodes of 5 steps, reset in between by step_and_maybe_reset
        td = env.step_and_maybe_reset(td.set("action", torch.zeros(8)))[1]
    stab = next(t for t in env.transform if hasattr(t, "terms")).terms[0]
    assert stab._state["t"].shape == () and math.isfinite(float(td["reward_terms", "stability"]))
    env.reset()
    assert float(stab._state["t"]) == 0.0
