"""Evaluation: metrics against hand-built rollouts, ZMP-in-polygon geometry, the scripted gait on the real env,
plots and the mp4."""

import math

import imageio.v2 as imageio
import numpy as np
import pytest
import torch
from tensordict import TensorDict

from meped_rl.assets import total_mass
from meped_rl.gaits.controller import GaitController
from meped_rl.training.evaluation import (
    EvalEpisodes,
    Filming,
    episode_metrics,
    evaluate_commands,
    evaluate_policy,
    plot_rollout,
    summarize,
    walks,
    write_video,
    zmp_inside_support,
)


def _rollout(E=2, T=50, v=0.1, yaw=0.3, fall_at=None):
    """A hand-built rollout: base moving at ``v`` along a heading rotated by ``yaw``, constant torques."""
    dt = 0.02
    t = torch.arange(T + 1, dtype=torch.float32) * dt
    heading = torch.tensor([math.cos(yaw), math.sin(yaw)])
    pos = torch.zeros(E, T + 1, 3)
    pos[..., :2] = v * t[None, :, None] * heading
    pos[..., 2] = 0.1
    quat = torch.tensor([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]).expand(E, T + 1, 4)
    done = torch.zeros(E, T, 1, dtype=torch.bool)
    done[:, -1] = True
    terminated = torch.zeros_like(done)
    if fall_at is not None:
        done[0, fall_at] = terminated[0, fall_at] = True
    feet = torch.tensor([[0.05, -0.05, 0], [-0.05, -0.05, 0], [0.05, 0.05, 0], [-0.05, 0.05, 0]]).expand(E, T, 4, 3)

    def step_td(sl):
        return {"base_pos": pos[:, sl], "base_quat": quat[:, sl]}

    nxt = TensorDict({**step_td(slice(1, None)), "done": done, "terminated": terminated,
                      "actuator_force": torch.full((E, T, 8), 0.01), "joint_vel": torch.full((E, T, 8), 2.0),
                      "reward": torch.ones(E, T, 1),
                      "reward_terms": {"stability": torch.full((E, T, 1), 0.05)},
                      "reward_info": {"zmp": torch.zeros(E, T, 3)}, "foot_pos": feet.clone(),
                      "foot_contact": torch.ones(E, T, 4)}, batch_size=[E, T])
    cmd = torch.tensor([0.1, 0.0]).expand(E, T, 2)
    return TensorDict({**step_td(slice(0, T)), "command": cmd, "next": nxt}, batch_size=[E, T])


def test_metrics_of_a_known_motion():
    td = _rollout(fall_at=19)
    m = episode_metrics(td)
    torch.testing.assert_close(m["forward_speed"], torch.tensor([0.1, 0.1], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(m["lateral_drift"], torch.zeros(2, dtype=torch.float64), atol=1e-6, rtol=0)
    assert m["fell"].tolist() == [True, False]
    assert m["seconds"].tolist() == pytest.approx([0.4, 1.0])  # the first episode ends at its fall (step 19)
    # COT = sum(P dt) / (m g d): P = 8 (|0.01 x 2| + |0.01| x 6 V / 0.27 N m/A) W per step
    power = 8 * (0.01 * 2.0 + 0.01 * 6.0 / 0.27)
    expected = power * m["seconds"] / (total_mass() * 9.81 * 0.1 * m["seconds"])
    torch.testing.assert_close(m["cot"], expected, rtol=1e-5, atol=0)
    assert m["zmp_inside"].tolist() == [1.0, 1.0]
    torch.testing.assert_close(m["yaw_rate"], torch.zeros(2, dtype=torch.float64), atol=1e-6, rtol=0)
    s = summarize(m)
    assert s["falls"] == 1 and s["speed_error"] == pytest.approx(0.0, abs=1e-5) and not walks(s)
    assert s["command"] == pytest.approx([0.1, 0.0]) and math.isnan(s["yaw_rate_error"])


def test_metrics_of_a_turn_on_a_circle():
    """Base on a circle of radius v / w, facing along it: forward speed v, yaw rate w, drift w / v."""
    E, T, dt, v, w = 1, 200, 0.02, 0.08, 0.4
    t = torch.arange(T + 1, dtype=torch.float64) * dt
    psi = w * t
    pos = torch.zeros(E, T + 1, 3, dtype=torch.float64)
    pos[0, :, 0], pos[0, :, 1] = v / w * torch.sin(psi), v / w * (1 - torch.cos(psi))
    quat = torch.stack([torch.cos(psi / 2), 0 * psi, 0 * psi, torch.sin(psi / 2)], -1)[None]
    td = _rollout(E=E, T=T)
    for key, value in (("base_pos", pos), ("base_quat", quat)):
        td[key] = value[:, :-1].float()
        td["next", key] = value[:, 1:].float()
    td["command"] = torch.tensor([v, w]).expand(E, T, 2).clone()
    m = episode_metrics(td)
    assert float(m["forward_speed"][0]) == pytest.approx(v * 2 / w * math.sin(w * dt / 2) / dt, rel=1e-4)  # chords
    assert float(m["yaw_rate"][0]) == pytest.approx(w, rel=1e-4)
    chord = 2 * v / w * math.sin(w * dt / 2)
    assert float(m["heading_drift"][0]) == pytest.approx(math.degrees(w * dt) / chord, rel=1e-4)
    s = summarize(m)
    assert s["yaw_rate_error"] == pytest.approx(0.0, abs=1e-3) and s["speed_error"] == pytest.approx(0.0, abs=1e-3)


def test_settle_leaves_the_start_out_of_the_tracking_window():
    """A start from rest: the base accelerates uniformly to v in 1 s, then holds v for 2 s, and turns at
    0.1 rad/s only after the first second. Over the whole episode the mean speed is 2.5 v / 3; after a 1 s
    settle it is v."""
    E, T, dt, v = 1, 150, 0.02, 0.2
    t = torch.arange(T + 1, dtype=torch.float64) * dt
    x = torch.where(t < 1.0, 0.5 * v * t ** 2, 0.5 * v + v * (t - 1.0))
    psi = torch.where(t < 1.0, torch.zeros_like(t), 0.1 * (t - 1.0))  # a slow turn, zero during the start
    pos = torch.zeros(E, T + 1, 3, dtype=torch.float64)
    pos[0, :, 0] = x  # on the x axis; the heading turns, so each step counts x's step times cos(heading)
    quat = torch.stack([torch.cos(psi / 2), 0 * psi, 0 * psi, torch.sin(psi / 2)], -1)[None]
    td = _rollout(E=E, T=T)
    for key, value in (("base_pos", pos), ("base_quat", quat)):
        td[key] = value[:, :-1].float()
        td["next", key] = value[:, 1:].float()
    whole, steady = episode_metrics(td), episode_metrics(td, settle=1.0)
    assert float(whole["yaw_rate"][0]) == pytest.approx(0.1 * 2 / 3, rel=1e-4)
    assert float(steady["yaw_rate"][0]) == pytest.approx(0.1, rel=1e-4)
    mid = 0.5 * (psi[:-1] + psi[1:])
    along = (x[1:] - x[:-1]) * torch.cos(mid)
    assert float(whole["forward_speed"][0]) == pytest.approx(float(along.sum()) / 3.0, rel=1e-5)
    assert float(steady["forward_speed"][0]) == pytest.approx(float(along[50:].sum()) / 2.0, rel=1e-5)
    assert float(steady["forward_speed"][0]) == pytest.approx(v, rel=0.01)
    assert float(whole["forward_speed"][0]) == pytest.approx(2.5 * v / 3, rel=0.01)
    assert whole["seconds"].tolist() == steady["seconds"].tolist() == pytest.approx([3.0])  # the episode's length
    # the heading drift is the whole episode's in both: 0.2 rad turned over the 0.5 m walked
    assert float(steady["heading_drift"][0]) == float(whole["heading_drift"][0])
    assert float(whole["heading_drift"][0]) == pytest.approx(math.degrees(0.1 * 2.0) / (0.5 * v + 2 * v), rel=1e-4)
    with pytest.raises(ValueError, match="settle"):
        episode_metrics(td, settle=-1.0)


def test_zmp_inside_support_polygon():
    feet = torch.tensor([[0.1, -0.1], [-0.1, -0.1], [0.1, 0.1], [-0.1, 0.1]])
    down = torch.tensor([True, True, True, True])
    points = torch.tensor([[0.0, 0.0], [0.09, 0.09], [0.2, 0.0], [0.0, -0.11]])
    inside, polygon = zmp_inside_support(points, feet.expand(4, 4, 2), down.expand(4, 4))
    assert inside.tolist() == [True, True, False, False] and polygon.all()
    # three feet down (FR, BR, FL): the triangle's hypotenuse cuts the square's BL corner off
    tri = torch.tensor([True, True, True, False])
    inside, _ = zmp_inside_support(torch.tensor([[0.05, 0.05], [-0.05, 0.05]]), feet.expand(2, 4, 2), tri.expand(2, 4))
    assert inside.tolist() == [True, False]
    _, polygon = zmp_inside_support(torch.zeros(2), feet, torch.tensor([True, False, False, True]))
    assert not polygon


def test_a_command_set_is_evaluated_command_by_command():
    """Each command runs its own episodes (its own seeds) and the set's figures are over the commands: the
    relative speed error only over those that move, the falls a total."""
    commands = [(0.1, 0.0), (0.0, 0.4)]
    spec = EvalEpisodes("walk", 0.0, episodes=2, seconds=1.0, seed=77)
    summary = evaluate_commands(GaitController(2), spec, commands)
    rows = summary["commands"]
    np.testing.assert_allclose([r["command"] for r in rows], commands, atol=1e-6)
    alone, _, _ = evaluate_policy(GaitController(2), EvalEpisodes("walk", 0.0, 2, 1.0, seed=79, yaw_rate=0.4))
    assert rows[1]["yaw_rate"] == pytest.approx(alone["yaw_rate"], abs=1e-9)  # command 1: seeds 77 + 2 k
    assert summary["speed_error"] == pytest.approx(abs(rows[0]["speed_error"]))  # turning in place has none
    assert summary["yaw_rate_error_abs"] == pytest.approx(np.mean([abs(r["yaw_rate_error_abs"]) for r in rows]))
    assert summary["episodes"] == 4 and summary["falls"] == sum(r["falls"] for r in rows)
    with pytest.raises(ValueError, match="at least one command"):
        evaluate_commands(GaitController(2), spec, [])


@pytest.mark.smoke
def test_scripted_gait_walks_plausibly_on_the_real_env(tmp_path):
    """The gait controller on the measured library, commanded 0.1 m/s straight ahead, over 3 s."""
    summary, td, frames = evaluate_policy(GaitController(2), EvalEpisodes("walk", 0.1, episodes=2, seconds=3.0),
                                          film=Filming((48, 64), seconds=0.4))
    assert summary["falls"] == 0 and summary["episodes"] == 2
    assert 0.06 < summary["forward_speed"] < 0.14  # the first seconds include the start from standing
    assert summary["lateral_drift"] < 0.05
    assert all(math.isfinite(summary[k]) for k in ("cot", "stability", "reward", "zmp_inside"))
    assert 1.0 < summary["cot"] < 500.0 and -1.0 < summary["stability"] < 1.0
    assert len(frames) == 10 and frames[0].shape == (48, 64, 3)
    video = write_video(frames, tmp_path / "v.mp4")
    read = imageio.mimread(video)
    assert len(read) == 10 and np.asarray(read[0]).shape == (48, 64, 3)
    paths = plot_rollout(td, tmp_path / "plots", "scripted")
    assert [p.name for p in paths] == ["joints.png", "velocity.png", "zmp.png", "reward_terms.png"]
    assert all(p.stat().st_size > 1000 for p in paths)
