"""The search with learned exploration (meped_rl.behaviours.search: the range map, the privileged teacher, the
ExplorerNet, the ExplorerSearch cycle, recipes/train_search.py learner=explorer and its evaluation)."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import meped_rl.behaviours  # noqa: F401 -- headless EGL before mujoco renders
from meped_rl.behaviours.baselines import DECISION_DT
from meped_rl.behaviours.search import (
    RANGE_CAP,
    SECTOR,
    SECTORS,
    WALK_MAX,
    ExplorerSearch,
    explorer_metrics,
    explorer_samples,
    load_explorer,
    mirror_sectors,
    save_explorer,
    sector_ranges,
    teacher_costs,
    train_explorer,
)
from meped_rl.envs.arena import OBJECT_RADIUS, OBSTACLE_POOL, Layout, apply_layout, make_arena_physics
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.training.ddpg import export_actor
from tests.recipe_helpers import load_recipe

META = {"hold_steps": 10, "command_low": [0.0, -0.5], "command_high": [0.1, 0.5], "detector": "unused"}


def _wall_in_front():
    """An arena model with only the 1.2 m wall across the x axis at x = 1 and the ball behind it at (2, 0)."""
    model = make_arena_physics().model.ptr
    data = mujoco.MjData(model)
    data.qpos[0:3] = (-50.0, -50.0, 0.1)
    obstacles = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))
    active = np.zeros(len(OBSTACLE_POOL), dtype=bool)
    k = [name for name, _, _ in OBSTACLE_POOL].index("wall_1")
    obstacles[k], active[k] = (1.0, 0.0, math.pi / 2), True
    apply_layout(model, Layout(obstacles, active, np.array([2.0, 0.0]), "occluded"))
    mujoco.mj_kinematics(model, data)
    return model, data, np.array([2.0, 0.0, OBJECT_RADIUS]), model.geom("object").id


def test_the_teacher_walks_round_the_end_of_the_wall_that_hides_the_ball():
    model, data, ball, geom = _wall_in_front()
    ranges = sector_ranges(model, data, np.zeros(2), 0.0)
    assert 0.85 < ranges[0] < 1.0  # the wall, 1 m ahead less its half-thickness and the sensor's offset
    assert ranges[SECTORS // 4] > 3.0 and ranges[SECTORS // 2] > 3.0  # the boundary, 3.6 m to the side and behind
    costs, right = teacher_costs(model, data, np.zeros(2), 0.0, ball, geom, ranges)
    assert np.allclose(costs[1:], costs[1:][::-1], atol=0.05)  # the layout is symmetric about the heading
    assert right[1:4].all() and not right[SECTORS - 3:].any()  # past the left end, the ball is to the right
    best = int(costs.argmin())
    assert best in (1, 2, 3, SECTORS - 1, SECTORS - 2, SECTORS - 3)  # past an end of the wall, not into it
    assert costs[0] > costs[best] + 0.5


def test_mirrored_sectors_swap_left_and_right():
    x = torch.arange(SECTORS, dtype=torch.float32)
    mirrored = mirror_sectors(x)
    assert mirrored[0] == 0 and mirrored[1] == SECTORS - 1 and mirrored[SECTORS // 2] == SECTORS // 2
    assert torch.equal(mirror_sectors(mirrored), x)


def test_the_explorer_net_learns_the_teachers_choice_and_round_trips(tmp_path):
    generator = torch.Generator().manual_seed(0)
    ranges = RANGE_CAP * torch.rand((1500, SECTORS), generator=generator)
    turn = 0.2 * torch.remainder(torch.arange(SECTORS) * SECTOR + math.pi, 2 * math.pi).sub(math.pi).abs()

    def teacher(r: torch.Tensor) -> torch.Tensor:  # a long way free, and little to turn
        return turn - r

    def side(r: torch.Tensor) -> torch.Tensor:  # right where the sector to the left is the longer (mirrors to left)
        return (torch.roll(r, -1, -1) > torch.roll(r, 1, -1)).float()

    net, history = train_explorer(ranges, teacher(ranges), side(ranges), hidden=(64,), epochs=30, seed=0)
    assert history[-1] < history[0]
    held = RANGE_CAP * torch.rand((300, SECTORS), generator=generator)
    metrics = explorer_metrics(net, held, teacher(held), side(held))
    assert metrics["chosen_cost_m"] < metrics["best_cost_m"] + 0.2 < metrics["random_cost_m"] - 1.0
    assert metrics["best_pick_fraction"] > 0.5 and metrics["side_accuracy"] > 0.7
    path = save_explorer(tmp_path / "explorer.pt", net, "det.pt", 10, [0.0, -0.5], [0.1, 0.5], "loco.pt",
                         {"chosen_cost_m": metrics["chosen_cost_m"]})
    loaded, meta = load_explorer(path)
    assert torch.equal(loaded(held), net(held)) and meta["detector"] == "det.pt" and meta["hold_steps"] == 10
    with pytest.raises(FileNotFoundError):
        load_explorer(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="reads 16 sector ranges"):
        net(torch.zeros(3, 5))


def test_explorer_samples_are_seeded_training_layouts():
    a, costs, right = explorer_samples(4, 0, poses=2)
    b, _, _ = explorer_samples(4, 0, poses=2)
    assert a.shape[1] == SECTORS and costs.shape == right.shape == a.shape and 1 <= len(a) <= 8
    assert torch.equal(a, b) and set(right.unique().tolist()) <= {0.0, 1.0}
    with pytest.raises(ValueError, match="training seeds"):
        explorer_samples(4, 300_000_000)


class _Blind:
    """A detector stub: sees the ball (p = 1, straight ahead, 1 m) where ``seen`` says so."""

    def __init__(self) -> None:
        self.seen = False

    def features(self, pixels: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[1.0 if self.seen else 0.0, 0.0, 1.0]] * len(pixels))


class _Pick(torch.nn.Module):
    """Sector 4, and the ball to the right at the leg's end."""

    def forward(self, ranges: torch.Tensor) -> torch.Tensor:
        pick = torch.nn.functional.one_hot(torch.full(ranges.shape[:-1], 4), SECTORS).float()
        return torch.cat((pick, torch.ones_like(pick)), -1)


def test_the_explorer_scans_a_revolution_turns_to_its_pick_walks_and_homes_on_a_sighting():
    detector = _Blind()
    behaviour = ExplorerSearch(1, _Pick(), META, detector=detector)
    yaw, commands = 0.0, []

    def step(reading: float = 3.0) -> np.ndarray:
        nonlocal yaw
        td = TensorDict({"pixels": torch.zeros(1, 48, 64, 3, dtype=torch.uint8), "range": torch.tensor([[reading]]),
                         "orientation": torch.tensor([[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]])}, [1])
        behaviour.decide(td)
        command = behaviour.command[0].copy()
        yaw += command[1] * DECISION_DT  # a robot that turns as commanded
        commands.append(command)
        return command

    scan = int(math.ceil((2 * math.pi + SECTOR / 2) / (0.5 * DECISION_DT)))
    for _ in range(scan):
        assert np.allclose(step(), (0.0, 0.5))
    facing = round(math.remainder(yaw, 2 * math.pi) / SECTOR)  # the sector it faces after the revolution
    assert step()[0] < 1e-6  # the revolution done: it picks and turns
    assert behaviour.target[0] == pytest.approx((facing + 4) * SECTOR)  # the pick: 4 sectors (90 deg) left of it
    while abs(math.remainder(yaw - behaviour.target[0], 2 * math.pi)) > 0.15:
        command = step()
        assert command[0] < 1e-6 and len(commands) < scan + 40
    walked = 0.0
    while True:
        command = step()
        if command[0] < 1e-6:
            break
        walked += command[0] * DECISION_DT
    assert walked == pytest.approx(min(3.0 - 0.35, WALK_MAX), abs=0.03)  # the leg, then a new scan
    assert np.allclose(commands[-1], (0.0, -0.5)) and np.allclose(step(), (0.0, -0.5))  # to the right
    detector.seen = True
    command = step()
    assert command[0] > 0.05 and abs(command[1]) < 0.05  # homing on the ball straight ahead


def test_the_explorer_trains_by_the_recipe_and_the_evaluation_runs_it(tmp_path, capsys):
    torch.manual_seed(0)
    from meped_rl.envs import make_env

    locomotion = export_actor(tmp_path / "loco.pt", DNNCPGActor(make_dnn_cpg_actor(make_env("search")).core))
    recipe = load_recipe("train_search")
    args = ["--out", str(tmp_path), "run=x", "learner=explorer", "env.arena_family=occluded", "env.num_envs=1",
            "detector.robots=2", "detector.steps=3", "detector.validation_steps=2", "detector.episode_seconds=1.0",
            "detector.epochs=1", "detector.batch_size=4", "detector.embedding=4", "explorer.layouts=6",
            "explorer.validation_layouts=3", "explorer.epochs=2", "explorer.hidden=[8]", "logger.progress=false",
            f"locomotion.checkpoint={locomotion}"]
    assert recipe.main(args) == 0
    out = tmp_path / "x" / "behaviour" / "search"
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["status"] == "done"
    report = json.loads((out / "explorer.json").read_text())
    assert report["validation"]["samples"] > 0 and "distractor_false_positive" in json.loads(
        (out / "detector.json").read_text())["validation"]
    _, meta = load_explorer(out / "explorer.pt")
    assert meta["detector"] == str(out / "detector.pt")
    evaluate = load_recipe("evaluate_behaviours")
    assert evaluate.main(["--out", str(tmp_path), "run=e", "episodes=2", "seconds=1.0", "plot_episodes=1",
                          "behaviours=[search]", "arena_family=occluded", "strip_every=0", "video=false",
                          "baselines=false", f"learned_explorer={out / 'explorer.pt'}"]) == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summaries) == {"search_explorer", "search_explorer_longest", "search_prior"}
    assert all(s["arena_family"] == "occluded" for s in summaries.values())
