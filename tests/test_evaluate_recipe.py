"""meped_rl.training.grid and recipes/evaluate.py: the command grid (rows, per-robot commands in one batched env,
randomisation, plots, strict JSON) on a tiny grid of the scripted gait controller, and the recipe's config errors."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from recipe_helpers import forge_action_bounds, load_recipe

from meped_rl.assets import total_mass
from meped_rl.envs import make_env
from meped_rl.envs.command import FORWARD_LIMITS, SUPPORTED_ENVELOPE, CommandConfig
from meped_rl.gaits.controller import GaitController
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.training import grid
from meped_rl.training.ddpg import export_actor
from meped_rl.training.evaluation import episode_metrics, run_episodes

ROOT = Path(__file__).resolve().parents[1]
evaluate = load_recipe("evaluate")
CONFIG = ROOT / "recipes" / "configs" / "evaluate.yaml"

TINY = ["preset=quick", "policies=[scripted]", "speeds=[0.0,0.1]", "yaw_rates=[-0.4,0.4]", "seconds=1.0",
        "video.enabled=false"]


def test_grid_rows_commands_and_outputs(tmp_path):
    cfg = grid.load_evaluate_config(CONFIG, [*TINY, "tasks=[walk]"])
    results = grid.run_evaluation(cfg, tmp_path)
    assert [r["command"] for r in results] == [[0.0, -0.4], [0.0, 0.4], [0.1, -0.4], [0.1, 0.4]]
    for r in results:
        assert set(grid.RESULT_KEYS) <= set(r)
        assert {f"{key}_episode" for key in grid.EPISODE_KEYS} <= set(r)  # the whole episode's figures too
        assert r["yaw_rate"] != r["yaw_rate_episode"]  # the settle (0.4 s of 1 s) left the start out
        assert (r["policy"], r["task"], r["variant"], r["randomization"], r["episodes"]) == (
            "scripted", "walk", "simplified", False, 2)
    # each robot got its cell's command: the turns follow the sign of the commanded yaw rate
    for r in results:
        assert np.sign(r["yaw_rate"]) == np.sign(r["command"][1])
    rows = json.loads((tmp_path / "results.json").read_text())  # strict JSON: a zero speed's error is null
    assert rows[0]["speed_error"] is None and rows[2]["speed_error"] is not None
    for name in ("scripted_command_tracking.png", "scripted_path.png", "cot_vs_speed.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 0
    assert (tmp_path / "plots" / "scripted_simplified_walk_nodr" / "footfall.png").is_file()
    assert "| scripted | off | off | walk | simplified | off | 0.100 | +0.40 |" in (tmp_path / "table.md").read_text()


def test_dnn_cpg_rows_open_loop_and_behind_the_heading_hold(tmp_path):
    torch.manual_seed(0)
    actor = DNNCPGActor(make_dnn_cpg_actor(make_env("walk", num_envs=1)).core)
    checkpoint = export_actor(tmp_path / "actor.pt", actor)
    cfg = grid.load_evaluate_config(CONFIG, [
        *TINY, "tasks=[walk]", "policies=[scripted,ddpg]", f"ddpg_checkpoint={checkpoint}", "speeds=[0.1]",
        "yaw_rates=[0.0]", "heading_hold.enabled=[false,true]"])
    results = grid.run_evaluation(cfg, tmp_path / "eval")
    assert [(r["policy"], r["heading_hold"]) for r in results] == [
        ("scripted", False), ("ddpg", False), ("ddpg", True)]  # the scripted controller runs open loop only
    open_loop, held = results[1], results[2]
    assert open_loop["command"] == held["command"] == [0.1, 0.0]
    assert open_loop["yaw_rate"] != held["yaw_rate"]  # the loop changed what the network was given
    assert (tmp_path / "eval" / "plots" / "ddpg_hold_simplified_walk_nodr" / "footfall.png").is_file()
    assert "| ddpg | on | off | walk |" in (tmp_path / "eval" / "table.md").read_text()
    with pytest.raises(ValueError, match="no heading hold"):
        grid.make_policy("scripted", cfg, "simplified", 1, hold=True)


def test_behind_the_speed_loop_the_held_rows_come_twice_and_the_config_needs_an_estimator(tmp_path):
    from meped_rl.modules.speed_loop import SpeedEstimator
    from meped_rl.training.speed_estimation import SpeedEstimationConfig, save_speed_estimator

    torch.manual_seed(0)
    actor = DNNCPGActor(make_dnn_cpg_actor(make_env("walk", num_envs=1)).core)
    checkpoint = export_actor(tmp_path / "actor.pt", actor)
    estimator = save_speed_estimator(tmp_path / "estimator.pt", SpeedEstimator(window=10), {}, SpeedEstimationConfig())
    over = [*TINY, "tasks=[walk]", "policies=[scripted,ddpg]", f"ddpg_checkpoint={checkpoint}", "speeds=[0.1]",
            "yaw_rates=[0.0]", "heading_hold.enabled=[false,true]"]
    cfg = grid.load_evaluate_config(CONFIG, [*over, "speed_loop.enabled=[false,true]",
                                             f"speed_loop.checkpoint={estimator}"])
    results = grid.run_evaluation(cfg, tmp_path / "eval")
    assert [(r["policy"], r["heading_hold"], r["speed_loop"]) for r in results] == [
        ("scripted", False, False), ("ddpg", False, False), ("ddpg", True, False), ("ddpg", True, True)]
    assert results[2]["forward_speed"] != results[3]["forward_speed"]  # the loop changed the forward command
    assert "| ddpg | on | on | walk |" in (tmp_path / "eval" / "table.md").read_text()
    with pytest.raises(grid.ConfigError, match="speed_loop.checkpoint"):
        grid.load_evaluate_config(CONFIG, [*over, "speed_loop.enabled=[true]"])
    with pytest.raises(grid.ConfigError, match="speed_loop.*gain_range"):  # refused at start-up
        grid.load_evaluate_config(CONFIG, [*over, "speed_loop.gain_range=[1.1,1.2]"])
    with pytest.raises(grid.ConfigError, match="speed_loop.enabled"):
        grid.load_evaluate_config(CONFIG, [*over, "heading_hold.enabled=[false]", "speed_loop.enabled=[true]",
                                           f"speed_loop.checkpoint={estimator}"])


@pytest.mark.parametrize(("scale", "shift"), [(100.0, 0.0), (1.0, 5.0)], ids=["x100", "+5rad"])
def test_a_checkpoint_with_action_bounds_outside_the_joint_ranges_exits_2(tmp_path, capsys, scale, shift):
    actor = make_dnn_cpg_actor(make_env("walk", num_envs=1), num_oscillators=4)
    forged = forge_action_bounds(export_actor(tmp_path / "actor.pt", actor), tmp_path / "forged.pt", scale, shift)
    code = evaluate.main([*TINY, "tasks=[walk]", "policies=[ddpg]", f"ddpg_checkpoint={forged}", "speeds=[0.1]",
                          "yaw_rates=[0.0]", "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2 and str(forged) in err and "action bounds of joint FR_hip" in err and "outside" in err


def test_a_cell_in_the_batched_grid_env_equals_the_same_robot_alone():
    """Robot 3 of a grid env (seed s + 3, command [0.1, 0.4]) walks as a one-robot env with that seed and
    the command set the env's own way."""
    cfg = grid.load_evaluate_config(CONFIG, TINY)
    commands = [(0.0, -0.4), (0.0, 0.4), (0.1, -0.4), (0.1, 0.4)]
    td, _ = grid.rollout("scripted", cfg, "walk", "simplified", False, commands, cfg.seed, 1.0)
    batched = episode_metrics(td)
    alone_env = make_env("walk", seed=cfg.seed + 3, num_envs=1, time_limit=1.0, reward="locomotion",
                         reward_weights=dict(cfg.reward_weights), command={"fixed": (0.1, 0.4)})
    alone, _ = run_episodes(alone_env, GaitController(1), 50)
    single = episode_metrics(alone)
    for key in ("forward_speed", "yaw_rate", "cot"):
        assert float(batched[key][3]) == pytest.approx(float(single[key][0]), rel=1e-9, abs=1e-12)
    assert float(batched["forward_speed"][3]) != pytest.approx(float(batched["forward_speed"][2]), rel=1e-3)


def test_randomization_on_applies_the_configured_ranges():
    cfg = grid.load_evaluate_config(CONFIG, TINY)
    env = grid.make_grid_env(cfg, "walk", "simplified", True, [(0.1, 0.0)] * 3, cfg.seed, 1.0)
    masses = []
    for robot in env.base_env.robots:
        m = robot.physics.model.ptr
        masses.append(m.body_subtreemass[m.body("base").id] / total_mass("simplified"))
        assert robot.task.action_delay in (1, 2)
    assert len(set(masses)) == 3 and all(0.8 <= x <= 1.2 * 1.5 for x in masses)
    off = grid.make_grid_env(cfg, "walk", "simplified", False, [(0.1, 0.0)], cfg.seed, 1.0)
    m = off.base_env.robots[0].physics.model.ptr
    assert m.body_subtreemass[m.body("base").id] == pytest.approx(total_mass("simplified"))


@pytest.mark.parametrize("variant", ["simplified", "meped"])
def test_fastest_cells_are_the_supported_top_speed_at_each_yaw_rate(variant):
    cfg = grid.load_evaluate_config(CONFIG, [*TINY, "fastest=true", "yaw_rates=[-0.4,0.0,0.4]"])
    top = grid.fastest_speed(variant)
    assert 0.15 < top <= 0.3
    cells = grid.grid_commands(cfg, variant)
    fastest = {w: max(v for v, yaw in cells if yaw == w) for w in (-0.4, 0.0, 0.4)}
    # straight: the library's fastest trot, unless the envelope caps it (the four-bar trot's 0.244 > 0.240)
    assert fastest[0.0] == pytest.approx(min(top, SUPPORTED_ENVELOPE[0][1]), abs=1e-4)
    # turning: the envelope's cap, well below the straight top speed (no gait turns at 0.4 rad/s above 0.2 m/s)
    assert fastest[0.4] == fastest[-0.4] < 0.2 < fastest[0.0]
    for v, w in cells:  # every cell is a command the env serves with the envelope on
        CommandConfig(forward_range=FORWARD_LIMITS, yaw_rate_range=(-0.5, 0.5), envelope=True).validate((v, w), "cell")


@pytest.mark.parametrize("override, message", [
    ("seed=12345", "seed"), ("preset=huge", "preset"), ("path.speeds=[0.1]", "path"), ("settle=1.0", "settle"),
    ("yaw_rates=[2.0]", "yaw_rates"), ("video.enabled=true", "video.policy"),
    ("path.ramp_duration=5.0", "config key 'path': command.ramp_duration"),
    ("path.speeds=[0.1,0.1,0.5,0.0]", "config key 'path': command.sequence"),
    ("randomization_ranges.payload=[0.5,0.1]", "config key 'randomization_ranges.payload'"),
    ("tasks=[search]", "config key 'tasks[0]'")])
def test_bad_config_exits_2_naming_the_key(override, message, capsys):
    code = evaluate.main(["preset=quick", "policies=[scripted]", "video.enabled=false", override, "--out",
                          "/nonexistent"])
    assert code == 2
    assert message in capsys.readouterr().err


def test_a_standing_cell_stands_behind_the_stance_gate_and_bad_gate_settings_are_refused(tmp_path):
    torch.manual_seed(0)
    actor = make_dnn_cpg_actor(make_env("walk", num_envs=1), num_oscillators=4)
    checkpoint = export_actor(tmp_path / "actor.pt", actor)
    over = [*TINY, "tasks=[walk]", "policies=[ddpg]", f"ddpg_checkpoint={checkpoint}", "speeds=[0.0]",
            "yaw_rates=[0.0]", "heading_hold.enabled=[true]", "seconds=2.0", "settle=1.0"]
    gated = grid.run_evaluation(grid.load_evaluate_config(CONFIG, over), tmp_path / "on")
    free = grid.run_evaluation(grid.load_evaluate_config(CONFIG, [*over, "stance.enabled=false"]), tmp_path / "off")
    assert abs(gated[0]["forward_speed"]) < 1e-3 and abs(gated[0]["yaw_rate"]) < 5e-3  # m/s, rad/s
    assert abs(free[0]["forward_speed"]) > abs(gated[0]["forward_speed"])  # the network alone does not stand
    with pytest.raises(grid.ConfigError, match="stance.blend_time"):
        grid.load_evaluate_config(CONFIG, [*over, "stance.blend_time=0.0"])
