"""The reward transforms' NumPy kernels give the numbers of the torch reference functions (SPEC §4–5).

The reference below is the straightforward composition of the pure torch functions (``stability_terms``,
``select_support_diagonal``, ``diagonal_feet``, ``predict_next_support_line``, ``support_clock``,
``step_duration_from_omega``, ``servo_power``) that the transforms computed before they moved to
:mod:`meped_rl.rewards.kernels`; those functions are checked against physics, MuJoCo or the SPEC's
definitions in test_zmp.py, test_rewards.py and test_cot.py.
"""

import math

import pytest
import torch
from tensordict import TensorDict

from meped_rl.assets import total_mass
from meped_rl.envs import make_env
from meped_rl.gaits.drive import drive_function
from meped_rl.kinematics import diagonal_feet, predict_next_support_line, select_support_diagonal
from meped_rl.kinematics.chain import base_dimensions
from meped_rl.rewards import make_reward_transform, servo_power, stability_terms
from meped_rl.rewards.stability import step_duration_from_omega, support_clock

DT, T_B, SIGMA = 0.02, 0.4, 0.025
WEIGHTS = {"stability": 10.0, "energy": 0.01, "velocity": 1.0, "task": 0.5}


def _desired_velocity(command, quat):
    w, x, y, z = quat.unbind(-1)
    yaw = torch.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
    fwd = torch.stack([torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)], -1)
    left = torch.stack([-torch.sin(yaw), torch.cos(yaw), torch.zeros_like(yaw)], -1)
    return command[..., 2:3] * fwd + command[..., 3:4] * left, fwd


class Reference:
    """The locomotion reward from the torch functions, with its own support-line state."""

    def __init__(self, reset_td, variant="simplified"):
        self.variant, self.mass = variant, total_mass(variant)
        self.length, self.width = base_dimensions(variant)
        self.diag, _ = select_support_diagonal(reset_td["foot_contact"], torch.zeros(reset_td.batch_size).long())
        self.prev = diagonal_feet(reset_td["foot_pos"].double(), self.diag)
        self.t = torch.zeros(reset_td.batch_size, dtype=torch.float64)
        self.measured = torch.full(reset_td.batch_size, T_B, dtype=torch.float64)
        self.timed = torch.zeros(reset_td.batch_size, dtype=torch.bool)

    def step(self, td, nxt):
        g = lambda key: nxt[key].double()  # noqa: E731
        com_vel, ang_mom, foot_pos = g("com_vel"), g("angular_momentum"), g("foot_pos")
        com_acc = (com_vel - td["com_vel"].double()) / DT
        d_l = (ang_mom - td["angular_momentum"].double()) / DT
        diag, supported = select_support_diagonal(nxt["foot_contact"], self.diag)
        switched = (diag != self.diag).unsqueeze(-1)
        old = diagonal_feet(foot_pos, self.diag)
        self.prev = tuple(torch.where(switched, o, p) for o, p in zip(old, self.prev, strict=True))
        self.t, self.measured, self.timed = support_clock(self.t, self.measured, self.timed, switched.squeeze(-1), DT)
        self.diag = diag
        if ("cpg", "omega") in td.keys(True):
            t_b = step_duration_from_omega(td["cpg", "omega"].double().squeeze(-1))
        else:
            t_b = self.measured
        v_d, fwd = _desired_velocity(g("command"), g("base_quat"))
        if ("cpg", "lookahead") in td.keys(True):
            upcoming = predict_next_support_line(td["cpg", "lookahead"].double(), g("base_pos"), g("base_quat"),
                                                 com_vel, diag, DT, self.variant)
        else:
            upcoming = diagonal_feet(foot_pos, 1 - diag)
        s = stability_terms(g("com_pos"), com_vel, com_acc, d_l, self.mass, diagonal_feet(foot_pos, diag),
                            self.prev, upcoming, self.t, t_b, v_d, self.length, self.width, (0.0, 0.0, -9.81),
                            fwd, 0.01)
        p_mech, p_elec = servo_power(g("actuator_force"), g("joint_vel"))
        speed = torch.linalg.vector_norm(com_vel[..., :2], dim=-1)
        cot = (p_mech + p_elec) / (self.mass * 9.81 * speed.clamp_min(0.01))
        err = g("base_lin_vel")[..., :2] - v_d[..., :2]
        velocity = torch.exp(-(err**2).sum(-1) / SIGMA**2)
        terms = {"stability": s.m_stability, "energy": -cot, "velocity": velocity}
        total = 0.0
        for name, value in terms.items():
            total = total + WEIGHTS[name] * value.float().unsqueeze(-1)
        reward = total + WEIGHTS["task"] * nxt["reward"].reshape(total.shape)
        info = {"zmp": s.zmp, "zmp_o": s.zmp_o, "d_edge": s.d_edge, "sin_tau": s.sin_tau, "d_spt": s.d_spt,
                "cot": cot, "power": p_mech + p_elec}
        flags = {"unsupported": ~supported, "zmp_singular": s.zmp_singular,
                 "support_degenerate": s.frame.degenerate}
        return reward, terms, info, flags


def _compare(tr, ref, td, nxt):
    out = nxt.clone()
    tr._step(td, out)
    reward, terms, info, flags = ref.step(td, nxt)
    torch.testing.assert_close(out["reward"], reward.reshape(out["reward"].shape), rtol=1e-6, atol=1e-6)
    for name, value in terms.items():  # float32 of float64 values that agree to round-off
        torch.testing.assert_close(out["reward_terms", name], value.float().reshape(out["reward_terms", name].shape),
                                   rtol=2e-7, atol=1e-9)
    for name, value in info.items():
        got = out["reward_info", name]
        torch.testing.assert_close(got, value.float().reshape(got.shape), rtol=2e-7, atol=1e-9)
    for name, value in flags.items():
        assert torch.equal(out["reward_flags", name].reshape(value.shape), value), name
    assert out["reward_terms", "stability"].dtype == torch.float32
    return out


def test_kernels_match_the_reference_through_a_batched_env_walk():
    env = make_env("walk", "simplified", seed=3, num_envs=3)
    td = env.reset()
    tr = make_reward_transform("locomotion", weights=WEIGHTS, step_duration=T_B)
    tr._reset(None, td.clone())
    ref = Reference(td)
    t = torch.arange(1, 61) * DT
    walk = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
    gen = torch.Generator().manual_seed(0)
    switches = 0
    for k, a in enumerate(walk):
        td["action"] = a.expand(3, 8) + 0.05 * torch.randn(3, 8, generator=gen) * torch.tensor([[0.0], [1.0], [2.0]])
        if k >= 45:  # the last steps with the actor's omega_0 (T = 1.6, 1.0, 0.6 s), before from measured phases
            td["cpg", "omega"] = 2 * math.pi / torch.tensor([[1.6], [1.0], [0.6]])
        step = env.step(td)
        before = ref.diag.clone()
        out = _compare(tr, ref, step.exclude("next"), step["next"])
        switches += int((ref.diag != before).sum())
        assert out["reward"].shape == (3, 1) and out["reward_info", "zmp"].shape == (3, 3)
        td = env.step_mdp(step)
    assert switches >= 3  # the support line changed along the walk: the state update was exercised
    assert (ref.timed & (ref.measured != T_B)).any()  # a complete support phase was measured: T_b != default


def _synthetic(feet, contact, quat=(1.0, 0, 0, 0), command=(1.0, 0, 0.04, 0.0), com=(0.0, 0.0, 0.1)):
    n = len(feet)
    rep = lambda x: torch.tensor(x, dtype=torch.float32).expand(n, len(x)).clone()  # noqa: E731
    return TensorDict({
        "com_pos": rep(com), "com_vel": rep((0.03, 0.0, 0.0)), "angular_momentum": rep((1e-4, 0.0, 0.0)),
        "foot_pos": torch.tensor(feet, dtype=torch.float32), "foot_contact": torch.tensor(contact).float(),
        "base_pos": rep(com), "base_quat": rep(quat), "base_lin_vel": rep((0.03, 0.0, 0.0)),
        "command": rep(command), "actuator_force": rep((0.05, -0.02) * 4), "joint_vel": rep((0.3, 0.1) * 4),
        "reward": torch.ones(n, 1),
    }, batch_size=[n])


def test_kernels_match_the_reference_in_degenerate_states_and_with_a_lookahead():
    square = [[0.06, -0.06, 0.0], [-0.06, -0.06, 0.0], [0.06, 0.06, 0.0], [-0.06, 0.06, 0.0]]
    coincident = [[0.0, 0.0, 0.0]] * 4
    vertical = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [0.0, 0.0, 0.0]]  # AB along gravity
    # four feet down; coincident feet; AB vertical; airborne; one foot; on its back with v_d = 0
    feet = [square, coincident, vertical, square, square, square]
    contact = [[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0], [1, 1, 1, 1]]
    before = _synthetic(feet, contact)
    before["base_quat"][5] = torch.tensor([0.0, 1.0, 0.0, 0.0])
    before["command"][5, 2:] = 0.0
    tr = make_reward_transform("locomotion", weights=WEIGHTS, step_duration=T_B)
    tr._reset(None, before.clone())
    ref = Reference(before)
    nxt = before.clone()
    nxt["com_vel"] -= torch.tensor([0.0, 0.0, 9.81 * DT])  # free fall: vertical force ~ 0, ZMP singular
    nxt["foot_contact"][0] = torch.tensor([0.0, 1.0, 1.0, 1.0])  # diagonal 0 loses FR: the line switches
    out = _compare(tr, ref, before, nxt)
    assert out["reward_flags", "zmp_singular"].all()
    assert out["reward_flags", "support_degenerate"][1:3].all()
    assert out["reward_flags", "unsupported"][3:5].all()
    assert torch.isfinite(out["reward"]).all()
    # the next support line from the actor's lookahead, through FK
    before2, nxt2 = nxt.clone(), nxt.clone()
    before2["cpg", "lookahead"] = 0.3 * torch.randn(6, 4, 8, generator=torch.Generator().manual_seed(1))
    before2["cpg", "omega"] = torch.linspace(3.0, 10.0, 6).unsqueeze(-1)
    nxt2["com_vel"] = before2["com_vel"] + 0.01
    _compare(tr, ref, before2, nxt2)


@pytest.mark.parametrize("kind", ["stability", "energy", "velocity"])
def test_single_term_transforms_write_their_term_and_reward(kind):
    td = _synthetic([[[0.06, -0.06, 0.0], [-0.06, -0.06, 0.0], [0.06, 0.06, 0.0], [-0.06, 0.06, 0.0]]] * 2,
                    [[1, 1, 1, 1], [1, 0, 0, 1]])
    full = make_reward_transform("locomotion", step_duration=T_B)
    single = make_reward_transform(kind, weights={kind: 2.0}, step_duration=T_B)
    for tr in (full, single):
        tr._reset(None, td.clone())
    a, b = td.clone(), td.clone()
    full._step(td, a)
    single._step(td, b)
    torch.testing.assert_close(b["reward_terms", kind], a["reward_terms", kind])
    torch.testing.assert_close(b["reward"], 2.0 * a["reward_terms", kind])
    assert math.isfinite(float(b["reward"].sum()))
