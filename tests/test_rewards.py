"""Stability reward (SPEC §4, eq. 4.8–4.32), the gait-averaged terms and the TorchRL reward transform."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from meped_rl.assets import total_mass
from meped_rl.envs import make_env
from meped_rl.envs.torchrl_env import get_physics
from meped_rl.gaits.drive import drive_function, leg_phase
from meped_rl.kinematics import foot_positions, get_kinematics, model_gravity, predict_foot_positions
from meped_rl.rewards import (
    LocomotionReward,
    RewardOptions,
    edge_distance,
    make_reward_transform,
    sin_tau,
    support_line_weights,
    virtual_support_frame,
    zmp_gain,
)
from meped_rl.rewards.transforms import LOOKAHEAD_KEY, STATE

G = model_gravity("simplified")
CARRIED = (STATE, "mean_velocity")  # the reward state the tensordict carries from step to step


def _t(*x):
    return torch.tensor(x, dtype=torch.float64)


def _reward(weights=None, **options):
    return LocomotionReward(weights, "simplified", RewardOptions(**{"compile": False, **options}))


def _carry(nxt, following):
    """The next step's input: ``following`` (observations) with the reward state of ``nxt``."""
    return following.update(nxt.select(*CARRIED))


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
        "base_lin_vel": v.expand(len(t), 3), "base_ang_vel": torch.zeros(len(t), 3),
        "command": _t(0.04, 0.0).expand(len(t), 2),
        "actuator_force": torch.zeros(len(t), 8), "joint_vel": torch.zeros(len(t), 8),
    }, batch_size=[len(t)])
    tr = _reward(step_duration=PERIOD / 2, control_dt=dt, next_line="current")
    prev = tr._reset(None, td[0:1].clone())
    rows = []
    for k in range(1, len(t)):
        nxt = tr._step(prev, td[k:k + 1].clone())
        rows.append([float(nxt["reward_terms", "stability"])]
                    + [float(nxt["reward_info", n]) for n in ("d_edge", "sin_tau", "d_spt")]
                    + [bool(nxt["reward_flags", "unsupported"])])
        prev = _carry(nxt, td[k:k + 1].clone())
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


def _static(contact, batch=1, omega=None):
    td = TensorDict({
        "com_pos": _t(*COM_XY, 0.1), "com_vel": _t(0, 0, 0), "angular_momentum": _t(0, 0, 0),
        "foot_pos": torch.tensor(SQUARE, dtype=torch.float64), "foot_contact": _t(*contact),
        "base_pos": _t(0, 0, 0.1), "base_quat": _t(1, 0, 0, 0), "base_lin_vel": _t(0, 0, 0),
        "base_ang_vel": _t(0, 0, 0), "command": _t(0, 0),  # v_d = 0
        "actuator_force": torch.zeros(8), "joint_vel": torch.zeros(8),
    }, batch_size=[]).expand(batch).clone()
    if omega is not None:
        td["cpg", "omega"] = torch.tensor(omega, dtype=torch.float64).reshape(batch, 1)
    return td


class _Static:
    """Steps a bare transform through static states, the reward state carried by the tensordict."""

    def __init__(self, tr, contact, batch=1):
        self.tr, self.td = tr, tr._reset(None, _static(contact, batch))

    def d_spt(self, contact, batch=1, omega=None):
        inp = _carry(self.td, _static(contact, batch, omega))
        self.td = self.tr._step(inp, _static(contact, batch))
        return self.td["reward_info", "d_spt"].reshape(-1).double()


def test_step_duration_is_pi_over_omega_from_the_actor():
    # four feet down: the line stays diagonal 0 (next: diagonal 1), t = k dt since the reset
    periods = (1.2, 0.6)  # slow and fast gaits: T_b = T/2 = 0.6 s and 0.3 s
    omega = [2 * math.pi / p for p in periods]
    run = _Static(_reward(step_duration=0.4, next_line="current"), (1, 1, 1, 1), batch=2)
    for k in range(1, 50):
        got = run.d_spt((1, 1, 1, 1), 2, omega)
        for i, period in enumerate(periods):
            w = _omega_c(k * 0.02, period / 2)
            assert float(got[i]) == pytest.approx(w * DIST[0] + (1 - w) * DIST[1], abs=1e-6), (k, i)
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="omega"):
            run.d_spt((1, 1, 1, 1), 2, [bad, 5.0])
    wrong = _carry(run.td, _static((1, 1, 1, 1), 2))
    wrong["cpg", "omega"] = torch.ones(2, 3)
    with pytest.raises(ValueError, match="omega"):
        run.tr._step(wrong, _static((1, 1, 1, 1), 2))


def test_step_duration_without_omega_is_the_measured_support_phase():
    # scripted contacts: diagonal 0 for 10 steps, diagonal 1 for 45 steps (0.9 s), then diagonal 0 again
    diag0, diag1 = (1, 0, 0, 1), (0, 1, 1, 0)
    run = _Static(_reward(step_duration=0.4, next_line="current"), diag0)

    def check(contact, steps, t_b, line):
        for k in range(steps):  # the line changes at the first step of the phase: t = k dt
            w = _omega_c(k * 0.02, t_b)
            expected = w * DIST[line] + (1 - w) * DIST[1 - line]
            assert float(run.d_spt(contact)) == pytest.approx(expected, abs=1e-6), (k, t_b)

    for _ in range(10):
        run.d_spt(diag0)
    check(diag1, 45, 0.4, 1)  # the phase before began at the reset: not measured, the default T_b
    check(diag0, 60, 0.9, 0)  # T_b = the 0.9 s the diagonal-1 phase lasted
    run.td = run.tr._reset(None, _static(diag0))  # a reset forgets the measured phase
    run.d_spt(diag0)
    check(diag1, 40, 0.4, 1)


# ---- the gait-averaged terms (moved here from test_ddpg.py with the transforms they tested) ----


def _moving(v, quat, command, mean=None, force=None, joint_vel=None):
    n = v.shape[0]
    td = _static((1, 1, 1, 1), n)
    td.update({"base_lin_vel": v, "base_quat": quat, "command": command})
    if force is not None:
        td.update({"actuator_force": force, "joint_vel": joint_vel})
    if mean is not None:
        td["mean_velocity"] = mean
    return td


def test_mean_velocity_is_an_exponential_average_tracked_against_the_command():
    tr = _reward({"mean_velocity": 2.0}, mean_velocity_sigma=0.02, mean_velocity_time_constant=0.6,
                 mean_velocity_band=0.0)
    alpha = 1 - math.exp(-0.02 / 0.6)
    yaw = 0.5
    quat = _t(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)).reshape(1, 4)
    command = _t(0.1, 0.0).reshape(1, 2)
    v = _t(0.08 * math.cos(yaw), 0.08 * math.sin(yaw), 0.3).reshape(1, 3)  # 0.08 m/s along the heading
    td = tr._reset(None, _moving(v, quat, command))
    for _ in range(40):
        nxt = tr._step(td, _moving(v, quat, command))
        td = _carry(nxt, _moving(v, quat, command))
    # heading frame (forward, left, yaw rate): the vertical velocity is ignored, no turn
    expected = (_t(0.08, 0.0, 0.0) * (1 - (1 - alpha) ** 40)).reshape(1, 3).float()
    torch.testing.assert_close(nxt["mean_velocity"], expected)
    term = torch.exp(-((expected.double()[:, :2] - _t(0.1, 0.0)) ** 2).sum(-1, keepdim=True) / 0.02**2).float()
    torch.testing.assert_close(nxt["reward_terms", "mean_velocity"], term)
    torch.testing.assert_close(nxt["reward"], 2.0 * term)  # the one sum: only this term weighted


def test_a_steady_turn_averages_to_the_commanded_twist():
    """A robot walking 0.1 m/s along its heading while turning at 0.4 rad/s (the heading and the world velocity
    rotate every step): the heading-frame average settles at (0.1, 0, 0.4) exactly, so the command [0.1, 0.4]
    scores 1 on both tracking terms, and the command [0.1, 0] loses only on the yaw-rate term."""
    tr = _reward({"mean_velocity": 1.0, "yaw_rate": 1.0}, mean_velocity_sigma=0.02, mean_velocity_band=0.0,
                 yaw_rate_sigma=0.1)
    omega, speed, dt = 0.4, 0.1, 0.02
    command = torch.tensor([[speed, omega], [speed, 0.0]], dtype=torch.float64)

    def state(k):
        psi = omega * dt * k
        quat = _t(math.cos(psi / 2), 0.0, 0.0, math.sin(psi / 2)).expand(2, 4)
        v = _t(speed * math.cos(psi), speed * math.sin(psi), 0.0).expand(2, 3)
        td = _moving(v, quat, command)
        td["base_ang_vel"] = _t(0.0, 0.0, omega).expand(2, 3).clone()  # body z = world z: upright
        return td

    td = tr._reset(None, state(0))
    for k in range(1, 400):  # 8 s, 13 time constants
        nxt = tr._step(td, state(k))
        td = _carry(nxt, state(k))
    torch.testing.assert_close(nxt["mean_velocity"], _t(speed, 0.0, omega).expand(2, 3).float(), atol=1e-5, rtol=0)
    torch.testing.assert_close(nxt["reward_terms", "mean_velocity"], torch.ones(2, 1), atol=1e-4, rtol=0)
    torch.testing.assert_close(nxt["reward_terms", "yaw_rate"],
                               torch.tensor([[1.0], [math.exp(-(omega / 0.1) ** 2)]]), atol=1e-4, rtol=0)


def test_mean_velocity_band_scores_one_inside_and_a_gaussian_outside():
    tr = _reward({"mean_velocity": 1.0}, mean_velocity_sigma=0.02, mean_velocity_band=0.1)
    command = _t(0.1, 0.0).expand(3, 2)
    quat = _t(1.0, 0.0, 0.0, 0.0).expand(3, 4)
    held = _t(0.105, 0.0, 0.0, 0.09, 0.0, 0.0, 0.13, 0.0, 0.0).reshape(3, 3)  # v_bar already at these speeds
    start = tr._reset(None, _moving(held, quat, command))
    start["mean_velocity"] = held.float()
    out = tr._step(start, _moving(held, quat, command))
    expected = torch.tensor([[1.0], [1.0], [math.exp(-((0.03 - 0.01) / 0.02) ** 2)]])
    torch.testing.assert_close(out["reward_terms", "mean_velocity"], expected)


def test_gait_cost_of_transport_divides_servo_power_by_the_averaged_speed():
    tr = _reward({"gait_cot": 0.5, "task": 1.0}, mean_velocity_time_constant=1e-9)  # v_bar = v at once
    yaw = -0.4
    quat = _t(math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)).expand(3, 4)
    heading = _t(math.cos(yaw), math.sin(yaw), 0.0)
    v = torch.stack([0.1 * heading, 0.01 * heading, -0.1 * heading])  # forward, slow, backwards
    force, joint_vel = torch.full((3, 8), 0.02), torch.full((3, 8), -1.0)  # braking: nothing recovered
    command = _t(0.1, 0.0).expand(3, 2)
    start = tr._reset(None, _moving(v, quat, command, force=force, joint_vel=joint_vel))
    nxt = _moving(v, quat, command, force=force, joint_vel=joint_vel)
    nxt["reward"] = torch.ones(3, 1)  # the env's own reward, the task term
    out = tr._step(start, nxt)
    power = 8 * 0.02 * 6.0 / 0.27  # electrical only (eq. 4.35), W
    speed = torch.tensor([0.1, 0.02, 0.02])  # clipped from below at 2 cm/s
    expected = (power / (total_mass() * 9.81 * speed)).unsqueeze(-1)
    torch.testing.assert_close(out["reward_terms", "gait_cot"], -expected)
    torch.testing.assert_close(out["reward"], 1.0 - 0.5 * expected)


# ---- through the real env: finite everywhere, edge cases, resets, the state in the tensordict ----

NAMES = ("stability", "energy", "velocity", "mean_velocity", "gait_cot", "yaw_rate", "task")


def _walk_actions(steps, noise=0.0, seed=0):
    t = torch.arange(1, steps + 1) * 0.02
    acts = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
    return acts + noise * torch.randn(steps, 8, generator=torch.Generator().manual_seed(seed))


def _env(variant="simplified", seed=0, num_envs=2, compile=False, **task):
    env = make_env("walk", variant, seed=seed, num_envs=num_envs, reward="task", **task)
    env.append_transform(make_reward_transform("locomotion", variant, compile=compile))
    return env


def _rollout_terms(env, actions, setup=None):
    td = env.reset()
    if setup is not None:
        for i in range(env.batch_size[0]):
            setup(get_physics(env, i))
    out = []
    for a in actions:
        step = env.step(td.set("action", a.expand(*env.batch_size, 8)))
        nxt = step["next"]
        out.append(torch.cat([nxt["reward"]] + [nxt["reward_terms", n] for n in NAMES], -1))
        if bool(nxt["done"].any()):
            break
        td = env.step_mdp(step)
    return torch.stack(out), nxt


def test_locomotion_reward_in_the_env_finite_for_a_walk_standing_still_and_zero_command():
    terms, nxt = _rollout_terms(_env("meped"), _walk_actions(100))
    assert torch.isfinite(terms).all() and len(terms) == 100
    assert (terms[..., 2] < 0).all()  # -COT
    still = _env(seed=1, command={"fixed": (0.0, 0.0)})
    terms, nxt = _rollout_terms(still, torch.zeros(50, 8))  # v_d = 0 and v ~ 0
    assert torch.isfinite(terms).all()
    assert float(nxt["command"].norm()) == 0.0


def test_rewards_finite_and_flagged_on_the_back_and_on_one_foot():
    env = _env(seed=2, termination={"max_tilt": math.pi})

    def flip(physics):
        physics.data.qpos[2] = 0.1
        physics.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # 180 deg about x: on its back

    terms, nxt = _rollout_terms(env, torch.zeros(10, 8), setup=flip)
    assert torch.isfinite(terms).all()
    assert bool(nxt["reward_flags", "unsupported"].all())
    # one foot down, the others in the air (synthetic state)
    tr = _reward(next_line="current")
    td = _static((1, 0, 0, 0))
    td["foot_pos"] = _t(0.1, -0.1, 0, -0.1, -0.1, 0.03, 0.1, 0.1, 0.03, -0.1, 0.1, 0.03).reshape(1, 4, 3)
    nxt = tr._step(tr._reset(None, td.clone()), td.clone())
    assert math.isfinite(float(nxt["reward"])) and bool(nxt["reward_flags", "unsupported"])


@pytest.fixture(scope="module")
def transitions():
    """40 steps of 3 robots walking (with noise, a line change in each), as (input, next) tensordict pairs."""
    env = _env(seed=3, num_envs=3)
    td, out = env.reset(), []
    for a in _walk_actions(40, noise=0.03):
        step = env.step(td.set("action", a.expand(3, 8)))
        nxt = step["next"].exclude(*CARRIED, "reward_terms", "reward_info", "reward_flags")
        out.append((step.exclude("next"), nxt.set("reward", step["next", "reward_terms", "task"])))  # env's own
        td = env.step_mdp(step)
    assert bool(step["next", STATE, "timed"].all())  # every robot changed its support line
    return env.reset().exclude("action"), out


def _replay(tr, start, pairs):
    """Run ``tr`` over recorded transitions, the reward state carried by the tensordicts only."""
    td, outs = start, []
    for inp, nxt in pairs:
        out = tr._step(_carry(td, inp.clone()), nxt.clone())
        outs.append(out)
        td = out
    return outs


def test_a_rollout_split_in_two_equals_one_rollout(transitions):
    reset, pairs = transitions
    start = _reward()._reset(None, reset.clone())
    whole = _replay(_reward(), start, pairs)
    first = _replay(_reward(), start, pairs[:20])  # a fresh transform for each half: nothing in the transform
    second = _replay(_reward(), first[-1], pairs[20:])
    for a, b in zip(whole, first + second, strict=True):
        for key in (*(("reward_terms", n) for n in NAMES), "reward", ("reward_info", "zmp_o"), STATE,
                    "mean_velocity"):
            assert (a[key] == b[key]).all(), key


def test_compiled_step_equals_the_eager_one(transitions):
    reset, pairs = transitions
    eager = _reward()
    compiled = LocomotionReward(None, "simplified", RewardOptions(compile=True))
    start = eager._reset(None, reset.clone())
    for a, b in zip(_replay(eager, start, pairs[:12]), _replay(compiled, start, pairs[:12]), strict=True):
        for key in (*(("reward_terms", n) for n in NAMES), ("reward_info", "zmp")):
            torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6)
        assert (a[STATE, "support_diagonal"] == b[STATE, "support_diagonal"]).all()


def test_env_specs_declare_every_reward_key():
    check_env_specs(_env(num_envs=2), seed=0)


def test_partial_reset_resets_only_those_robots_and_robots_are_independent():
    # the batched env seeds robot i with seed + i: robot 1 of seed 4 is robot 0 of seed 5
    env, shifted = _env(seed=4, num_envs=2), _env(seed=5, num_envs=2)
    td, td_s = env.reset(), shifted.reset()
    for a in _walk_actions(30, noise=0.03):
        step, step_s = env.step(td.set("action", a.expand(2, 8))), shifted.step(td_s.set("action", a.expand(2, 8)))
        for key in ("reward", *(("reward_terms", n) for n in NAMES), ("reward_info", "zmp_o")):
            torch.testing.assert_close(step["next", key][1], step_s["next", key][0])
        td, td_s = env.step_mdp(step), shifted.step_mdp(step_s)
    assert bool(td[STATE, "timed"].all()) and bool((td["mean_velocity"][:, :2] != 0).all())
    before = td.select(*CARRIED).clone()
    td["_reset"] = torch.tensor([[True], [False]])
    after = env.reset(td)
    assert float(after[STATE, "support_time"][0]) == 0.0 and not bool(after[STATE, "timed"][0])
    assert bool((after["mean_velocity"][0] == 0).all())
    for key in (STATE, "mean_velocity"):  # robot 1 keeps its state
        assert (after[key][1] == before[key][1]).all(), key


def test_the_lookahead_gives_the_next_support_line_through_fk(transitions):
    # Holding the next state's own joint angles for H = 1 step, FK puts the feet where MuJoCo has them
    # (foot_pos): the reward with that lookahead equals the one with the other diagonal's feet now.
    reset, pairs = transitions
    start = _reward()._reset(None, reset.clone())
    with_lookahead = []
    for inp, nxt in pairs:
        inp = inp.clone()
        inp[LOOKAHEAD_KEY] = nxt["joint_pos"][:, None, :]
        with_lookahead.append((inp, nxt))
    predicted = _replay(_reward(next_line="lookahead"), start, with_lookahead)
    current = _replay(_reward(next_line="current"), start, pairs)
    for a, b in zip(predicted, current, strict=True):
        torch.testing.assert_close(a["reward_terms", "stability"], b["reward_terms", "stability"], atol=1e-5, rtol=0)
    # a different lookahead moves the next line, and the reward follows
    moved = [(inp.clone().set(LOOKAHEAD_KEY, inp[LOOKAHEAD_KEY] + 0.3), nxt) for inp, nxt in with_lookahead]
    shifted = _replay(_reward(next_line="lookahead"), start, moved)
    assert any(not torch.allclose(a["reward_terms", "stability"], b["reward_terms", "stability"])
               for a, b in zip(shifted, predicted, strict=True))
    with pytest.raises(KeyError, match="lookahead"):
        _replay(_reward(next_line="lookahead"), start, pairs[:1])


@pytest.mark.parametrize("horizon", [1, 5])
def test_predicted_feet_are_fk_of_the_last_lookahead_row_at_the_moved_base(horizon):
    # Timing: the actor writes the lookahead at time t; row k is the target held over [t + k dt, t + (k+1) dt],
    # so the last row is reached at t + H dt. The base moves at constant velocity, p(s) = p0 + v s, and the
    # reward sees the pose of the next state, p(t + dt).
    dt, t = 0.02, 0.3
    q = torch.zeros(3, horizon, 8)
    q[:, -1, 5] = 0.5  # FL knee up at the end of the horizon
    p0, vel = torch.tensor([0.01, -0.02, 0.1]), torch.tensor([0.1, 0.05, 0.0])
    quat = torch.tensor([1.0, 0, 0, 0]).expand(3, 4)
    base = lambda s: (p0 + vel * s).expand(3, 3)  # noqa: E731
    feet = predict_foot_positions(q, base(t + dt), quat, vel.expand(3, 3), dt, get_kinematics())
    torch.testing.assert_close(feet, foot_positions(q[:, -1], base(t + horizon * dt), quat))


def test_factory_validates_kind_weights_options_and_batch():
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
    with pytest.raises(ValueError, match="mean_velocity_band"):
        make_reward_transform("locomotion", mean_velocity_band=-0.1)
    assert make_reward_transform("energy", weights={"energy": 2.0}).weights == {**dict.fromkeys(NAMES, 0.0),
                                                                                 "energy": 2.0}
    assert make_reward_transform("task").weights["task"] == 1.0
    with pytest.raises(ValueError, match=r"batch of robots \(num_envs,\)"):
        _reward()._reset(None, _static((1, 1, 1, 1))[0])


def test_the_ddpg_recipe_defaults_feed_the_actors_lookahead_to_the_stability_reward():
    from pathlib import Path

    from meped_rl.training.config import load_config
    from meped_rl.training.ddpg import SCHEMA, add_policy_transforms, make_actor, make_base_env

    config = Path(__file__).resolve().parents[1] / "recipes" / "configs" / "train_ddpg.yaml"
    cfg = load_config(config, SCHEMA, ["actor.init=scratch", "env.num_envs=2"])
    assert cfg.actor.horizon > 0  # the default run writes ("cpg", "lookahead")
    torch.manual_seed(0)
    env = make_base_env(cfg.env, 0)
    actor = make_actor(cfg.actor, env)
    add_policy_transforms(env, actor, cfg.critic.history)
    with torch.no_grad():
        td = env.rollout(6, actor)
    assert td[LOOKAHEAD_KEY].shape == (2, 6, cfg.actor.horizon, 8)
    # the env's reward used it: replaying the steps with the lookahead reproduces the logged term, and the
    # fallback (the other diagonal's feet now) gives another one
    reward = next(t for t in env.transform if isinstance(t, LocomotionReward))
    options = dataclasses.replace(reward.options, compile=False)
    pairs = [(td[:, k].exclude("next"), td[:, k]["next"].exclude(*CARRIED, "reward_terms", "reward_info",
                                                                   "reward_flags").set(
        "reward", td[:, k]["next", "reward_terms", "task"])) for k in range(6)]
    start = td[:, 0].exclude("next")
    for next_line, same in (("lookahead", True), ("current", False)):
        tr = LocomotionReward(reward.weights, "simplified", dataclasses.replace(options, next_line=next_line))
        outs = _replay(tr, start, pairs)
        got = torch.stack([o["reward_terms", "stability"] for o in outs], 1)
        assert torch.allclose(got, td["next", "reward_terms", "stability"], atol=1e-5) == same, next_line


def test_envs_of_many_kinds_never_exhaust_the_compilers_recompile_limit():
    """One process steps envs of batch 1 and 2, with and without the actor's omega (the test suite, an
    evaluation grid of scripted and DNN-CPG policies): one compiled reward step shared by all of them ran
    out of Dynamo's recompilations (``torch._dynamo.exc.Unsupported: recompile limit exceeded``, at the
    default 8 in the full test suite; here the limit is lowered to 2); one compiled copy per input
    signature holds at most the size-1 graph or the static + dynamic pair of larger batches."""
    import torch._dynamo
    from tensordict.nn import TensorDictModule

    def omega_policy(n: int) -> TensorDictModule:
        def act(command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.zeros(n, 8), torch.full((n, 1), 2 * math.pi / 0.8)

        return TensorDictModule(act, in_keys=["command"], out_keys=["action", ("cpg", "omega")])

    from meped_rl.rewards import transforms

    transforms._compiled_step.cache_clear()  # fresh compiled copies: earlier tests' graphs do not count
    with torch._dynamo.config.patch(recompile_limit=2):
        for n, policy in ((1, None), (2, None), (2, omega_policy(2))):
            td = make_env("walk", num_envs=n, reward="locomotion", seed=n).rollout(2, policy)
            assert bool(torch.isfinite(td["next", "reward"]).all())
