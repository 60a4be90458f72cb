"""The behaviour layer (meped_rl.behaviours.env / policy, recipes/train_behaviour.py): the command
held for N locomotion steps, the action bounds, the reward against MuJoCo's geometry, the training seeds
and a tiny training run."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.behaviours.env import (
    ACTOR_KEYS,
    ECHO_KEY,
    ECHO_POINTS,
    MEMORY_ACTOR_KEYS,
    SENSOR_OFFSET,
    BehaviourEnv,
    EchoMemory,
    check_command_box,
    command_from_action,
)
from meped_rl.behaviours.locomotion import load_locomotion
from meped_rl.behaviours.policy import (
    BehaviourActor,
    BehaviourMLP,
    LearnedObstacleBehaviour,
    load_behaviour,
    make_behaviour_actor,
    save_behaviour,
)
from meped_rl.envs import make_env
from meped_rl.envs.arena import (
    OBSTACLE_REWARD_TERMS,
    RewardWeights,
    behaviour_reward,
)
from meped_rl.envs.seeds import EVALUATION_SEEDS, TRAINING_SEEDS
from meped_rl.envs.torchrl_env import MePedEnv
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.training.ddpg import export_actor
from tests.recipe_helpers import assert_same_run, forge_action_bounds, load_recipe

LOW, HIGH = np.array([0.0, -0.5]), np.array([0.1, 0.5])


class CountingActor(DNNCPGActor):
    """The DNN-CPG actor, recording the command of every call (one call = one locomotion control step)."""

    def __init__(self, core):
        super().__init__(core)
        self.commands: list[torch.Tensor] = []

    def forward(self, tensordict):
        self.commands.append(tensordict.get("command").clone())
        return super().forward(tensordict)


@pytest.fixture(scope="module")
def core():
    torch.manual_seed(0)
    return make_dnn_cpg_actor(make_env("obstacles", num_envs=1)).core


@pytest.fixture(scope="module")
def locomotion_checkpoint(tmp_path_factory, core):
    return export_actor(tmp_path_factory.mktemp("loco") / "loco.pt", DNNCPGActor(core))


def test_a_behaviour_step_holds_the_command_for_hold_steps_locomotion_steps(core):
    counting = CountingActor(core)
    env = BehaviourEnv("obstacles", counting, num_envs=2, seed=3, hold_steps=7, time_limit=1.4)
    td = env.reset()
    inner_steps = env.inner.base_env._step_count.copy()
    action = torch.tensor([[1.0, -1.0], [-0.5, 0.25]])
    td = env.step(td.set("action", action))["next"]
    assert len(counting.commands) == 7
    assert (env.inner.base_env._step_count - inner_steps == 7).all()  # MuJoCo's robots stepped 7 times
    expected = torch.tensor([[0.1, -0.5], [0.025, 0.125]])
    for command in counting.commands:
        torch.testing.assert_close(command, expected)
    env.step(td.set("action", -action))
    assert len(counting.commands) == 14
    assert env.episode_steps == 10  # 1.4 s / (7 x 20 ms)


def test_actions_map_onto_the_command_box_and_are_bounded():
    a = torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0], [5.0, -7.0]])
    c = command_from_action(a, LOW, HIGH)
    torch.testing.assert_close(c, torch.tensor([[0.0, -0.5], [0.1, 0.5], [0.05, 0.0], [0.1, -0.5]]))
    with pytest.raises(ValueError, match="v_forward"):
        check_command_box([0.0, -0.5], [0.5, 0.5])  # beyond FORWARD_LIMITS' 0.3 m/s
    with pytest.raises(ValueError, match="yaw_rate"):
        check_command_box([0.0, 0.5], [0.1, 0.5])  # empty
    with pytest.raises(ValueError, match="multiple"):
        BehaviourEnv("obstacles", torch.nn.Identity(), hold_steps=7, time_limit=1.0)


def test_a_training_env_refuses_evaluation_seeds_and_an_evaluation_env_takes_them():
    with pytest.raises(ValueError, match="kept for evaluation"):
        BehaviourEnv("obstacles", torch.nn.Identity(), seed=EVALUATION_SEEDS.start)
    with pytest.raises(ValueError, match="kept for evaluation"):
        BehaviourEnv("obstacles", torch.nn.Identity(), num_envs=3, seed=TRAINING_SEEDS.stop - 2)
    with pytest.raises(ValueError, match="training must be true or false"):
        BehaviourEnv("obstacles", torch.nn.Identity(), training=1)
    env = BehaviourEnv("obstacles", torch.nn.Identity(), num_envs=2, seed=5)
    with pytest.raises(ValueError, match="kept for evaluation"):
        env.set_seed(EVALUATION_SEEDS.start)
    evaluation = BehaviourEnv("obstacles", torch.nn.Identity(), seed=EVALUATION_SEEDS.start, training=False)
    evaluation.set_seed(EVALUATION_SEEDS.start + 1)


@pytest.mark.parametrize("dtype", [torch.bool, torch.int64, torch.complex64])
def test_a_behaviour_action_must_be_floating_point(dtype):
    # True is no command in [-1, 1]: it used to be cast to 1.0 without a word
    env = BehaviourEnv("obstacles", torch.nn.Identity(), num_envs=2, seed=5)
    with pytest.raises(ValueError, match=rf"floating point .* got dtype {dtype}"):
        env.step(env.reset().set("action", torch.ones(2, 2, dtype=dtype)))


def test_progress_reward_is_the_decrease_of_the_goal_distance_from_mujoco_positions(core):
    env = BehaviourEnv("obstacles", DNNCPGActor(core), num_envs=2, seed=11)
    td = env.reset()
    base = env.inner.base_env

    def distances():
        out = []
        for i, robot in enumerate(base.robots):
            data = mujoco.MjData(robot.physics.model.ptr)
            base.batch.get_data(i, data)
            goal = robot.physics.model.ptr.body("target").pos[:2]
            out.append(np.hypot(*(data.qpos[:2] - goal)))
        return np.array(out)

    before = distances()
    td = env.step(td.set("action", torch.tensor([[1.0, 0.0], [0.0, 1.0]])))["next"]
    after = distances()
    np.testing.assert_allclose(td["progress"][:, 0].numpy(), before - after, atol=1e-5)
    np.testing.assert_allclose(td["reward_terms", "progress"][:, 0].numpy(), 10.0 * (before - after), atol=1e-4)
    assert not td["success"].any() and not td["terminated"].any()


def test_reward_terms_and_weights():
    w = RewardWeights(progress=2.0, success=5.0, collision=1.5, fall=4.0, proximity=3.0, clearance=2.0)
    args = (np.array([0.1, -0.2, 0.0]), np.array([True, False, False]), np.array([False, True, False]),
            np.array([False, False, True]), np.array([4.0, 0.15, 0.0]), w)
    reward, terms = behaviour_reward(*args)
    np.testing.assert_allclose(reward, [0.2 + 5.0, -0.4 - 1.5 - 1.5, -4.0 - 3.0])
    assert set(terms) == {"progress", "success", "collision", "fall", "proximity"}  # no clearance given: no term
    # clearance 0.4 m: none; 0.2 m: half way from 0.3 to 0.1 m; 0.05 m: the full weight
    reward, terms = behaviour_reward(*args, clearance=np.array([0.4, 0.2, 0.05]))
    assert tuple(terms) == OBSTACLE_REWARD_TERMS
    np.testing.assert_allclose(terms["clearance"], [0.0, -1.0, -2.0])
    np.testing.assert_allclose(reward, [0.2 + 5.0, -0.4 - 1.5 - 1.5 - 1.0, -4.0 - 3.0 - 2.0])
    with pytest.raises(ValueError, match="collision"):
        RewardWeights(collision=-1.0)


def test_training_refuses_evaluation_seeds_and_draws_only_training_seeds(tmp_path, monkeypatch,
                                                                          locomotion_checkpoint):
    recipe = load_recipe("train_behaviour")
    from meped_rl.training.config import load_config

    cfg = load_config(recipe.DEFAULT_CONFIG, recipe.SCHEMA, [f"locomotion.checkpoint={locomotion_checkpoint}"])
    with pytest.raises(ValueError, match="TRAINING_SEEDS"):
        recipe.make_behaviour_env(cfg, EVALUATION_SEEDS.start, 1)
    with pytest.raises(ValueError, match="TRAINING_SEEDS"):
        recipe.make_behaviour_env(cfg, TRAINING_SEEDS.stop - 1, 2)
    seen: list[tuple[int, int]] = []
    original = MePedEnv._set_seed

    def record(self, seed):
        seen.append((int(seed), self.batch_size[0]))
        return original(self, seed)

    monkeypatch.setattr(MePedEnv, "_set_seed", record)
    assert recipe.main(["--out", str(tmp_path), *TINY, f"locomotion.checkpoint={locomotion_checkpoint}"]) == 0
    assert seen, "no env was seeded"
    assert all(seed + n <= EVALUATION_SEEDS.start for seed, n in seen)


TINY = ["run=t", "env.num_envs=2", "env.seconds=0.6", "collector.total_frames=9", "collector.warmup_frames=3",
        "optim.batch_size=4", "optim.critic_warmup_updates=2", "logger.eval_every=1", "logger.eval_episodes=2",
        "actor.hidden=[8]", "critic.mlp_hidden=[8]", "replay_buffer.size=100", "optim.compile=false"]


@pytest.mark.parametrize("td3", [(), ("critic.twin=true", "optim.policy_delay=2", "optim.target_noise=0.1",
                                          "optim.bc_weight=1.0", "exploration.kind=ou")], ids=["ddpg", "td3-bc-ou"])
def test_a_stopped_and_resumed_behaviour_training_is_the_uninterrupted_one(tmp_path, capsys, locomotion_checkpoint,
                                                                             td3):
    """4 iterations straight, or 2 then a resume to 4: the same rows, weights, optimisers and replay buffer; the
    contact curriculum (off after the first iteration) is restored from the counters."""
    recipe = load_recipe("train_behaviour")
    args = ["--out", str(tmp_path), *TINY, "logger.eval_every=2", "env.contact_curriculum=0.0", *td3,
            f"locomotion.checkpoint={locomotion_checkpoint}"]
    assert recipe.main([*args, "run=full", "collector.total_frames=24"]) == 0
    assert recipe.main([*args, "run=split", "collector.total_frames=12"]) == 0
    assert recipe.main([*args, "run=split", "collector.total_frames=24", "resume=true"]) == 0
    assert "resumed from" in capsys.readouterr().out
    full, split = (tmp_path / run / "behaviour" / "obstacles" for run in ("full", "split"))
    assert_same_run(full, split, ("behaviour_best.pt", "behaviour_final.pt"))
    flags = (split / "logs" / "behaviour" / "scalars" / "train" / "ends_at_contact.csv").read_text().split()
    assert [float(line.split(",")[1]) for line in flags] == [1.0, 0.0, 0.0, 0.0]
    assert recipe.main([*args, "run=split", "collector.total_frames=24", "resume=true"]) == 2  # nothing left
    assert "nothing left to do" in capsys.readouterr().err
    assert recipe.main([*args, "run=split", "collector.total_frames=36", "resume=true", "optim.gamma=0.5"]) == 2
    assert "optim.gamma" in capsys.readouterr().err


def test_a_diverged_behaviour_training_exits_3_and_keeps_the_last_good_checkpoint(tmp_path, capsys, monkeypatch,
                                                                                 locomotion_checkpoint):
    from meped_rl.training import loop
    from meped_rl.training.checkpoint import read_checkpoint

    real_update, calls = loop.update, {"n": 0}

    def failing_update(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] > 3:  # the second iteration's updates (3 an iteration)
            raise loop.NonFiniteLossError("non-finite DDPG loss: loss_value=nan")
        return real_update(*args, **kwargs)

    monkeypatch.setattr(loop, "update", failing_update)
    recipe = load_recipe("train_behaviour")
    args = ["--out", str(tmp_path), *TINY, "collector.total_frames=24",
            f"locomotion.checkpoint={locomotion_checkpoint}"]
    assert recipe.main(args) == 3
    captured = capsys.readouterr()
    assert "train_behaviour: stopped: non-finite DDPG loss" in captured.err
    assert "last good checkpoint kept" in captured.err
    assert json.loads(captured.out.strip().splitlines()[-1])["status"].startswith("stopped")
    out = tmp_path / "t" / "behaviour" / "obstacles"
    assert not (out / "behaviour_final.pt").exists() and (out / "behaviour_best.pt").is_file()
    kept = read_checkpoint(out / "checkpoint", recipe.RUN)
    assert kept["counters"]["iteration"] == 1 and kept["counters"]["updates"] == 3


def test_tiny_training_run_writes_a_behaviour_the_evaluation_runs(tmp_path, capsys, locomotion_checkpoint):
    recipe = load_recipe("train_behaviour")
    assert recipe.main(["--out", str(tmp_path), *TINY, f"locomotion.checkpoint={locomotion_checkpoint}"]) == 0
    out = tmp_path / "t" / "behaviour" / "obstacles"
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == "done" and summary["frames"] >= 9 and summary["updates"] > 0
    rows = [json.loads(line) for line in (out / "eval.jsonl").read_text().splitlines()]
    ends = (out / "logs" / "behaviour" / "scalars" / "train" / "ends_at_contact.csv").read_text().split()
    flags = [float(line.split(",")[1]) for line in ends]  # the contact curriculum: 0.5 of the 9 frames
    assert flags[0] == 1.0 and flags[-1] == 0.0 and flags == sorted(flags, reverse=True)
    assert [r["iteration"] for r in rows] == list(range(len(rows))) and len(rows) >= 3
    actor, meta = load_behaviour(out / "behaviour_final.pt")
    assert meta["hold_steps"] == 10 and meta["locomotion"] == str(locomotion_checkpoint)
    behaviour = LearnedObstacleBehaviour(2, actor, meta)
    td = make_env("obstacles", num_envs=2, seed=5).reset()
    command = behaviour(td)["command"]
    low, high = torch.tensor(LOW, dtype=torch.float32), torch.tensor(HIGH, dtype=torch.float32)
    assert ((command >= low) & (command <= high)).all()
    assert actor.in_keys == list(MEMORY_ACTOR_KEYS)  # the default reads the echo memory
    assert recipe.main(["--out", str(tmp_path), "behaviour=search"]) == 2
    capsys.readouterr()
    evaluate = load_recipe("evaluate_behaviours")
    args = ["--out", str(tmp_path), "run=e", "episodes=2", "seconds=1.0", "plot_episodes=2", "behaviours=[obstacles]"]
    assert evaluate.main([*args, "baselines=false", f"learned_obstacles={out / 'behaviour_best.pt'}"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["obstacles_learned"]["episodes"] == 2
    # the combined controller's obstacle layer passes no IMU orientation yet: a range-history behaviour there
    assert recipe.main(["--out", str(tmp_path), *TINY, "run=h", "actor.inputs=history",
                        f"locomotion.checkpoint={locomotion_checkpoint}"]) == 0
    capsys.readouterr()
    out = tmp_path / "h" / "behaviour" / "obstacles"
    args = [*args[:-1], "behaviours=[obstacles,search]", "strip_every=0.0"]
    assert evaluate.main([*args, f"learned_obstacles={out / 'behaviour_best.pt'}"]) == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summaries) == {"obstacles", "obstacles_learned", "obstacles_baseline_dnn_cpg", "search",
                              "search_combined"}
    assert summaries["obstacles_learned"]["locomotion"] == str(locomotion_checkpoint)
    assert (tmp_path / "e" / "behaviours" / "obstacles_learned_paths.png").is_file()
    assert evaluate.main([*args[:-2], "behaviours=[obstacles]", "baselines=false",
                          f"learned_obstacles={out / 'behaviour_best.pt'}"]) == 0
    assert set(json.loads(capsys.readouterr().out.strip().splitlines()[-1])) == {"obstacles_learned",
                                                                                "obstacles_baseline_dnn_cpg"}
    assert evaluate.main([*args, f"learned_obstacles={tmp_path / 'missing.pt'}"]) == 2
    assert "no behaviour checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize("keys", [ACTOR_KEYS, MEMORY_ACTOR_KEYS])
def test_learned_behaviour_sees_what_the_behaviour_env_shows_its_actor(core, keys):
    """The evaluation's per-control-step module and the training env give the actor the same observations
    (the echo memory dead-reckoned the same way), so the same actor issues the same commands on the same
    layouts."""
    torch.manual_seed(1)
    env = BehaviourEnv("obstacles", DNNCPGActor(core), num_envs=2, seed=21)
    actor = make_behaviour_actor(env.observation_spec, [16], prior=False, keys=keys)  # every input counts
    td = env.reset()
    trained = []
    with torch.no_grad():
        for _ in range(5):
            td = actor(td)
            trained.append(command_from_action(td["action"], LOW, HIGH))
            td = env.step(td)["next"]
    if ECHO_KEY in keys:
        assert td[ECHO_KEY][:, 2].any(), "no echo remembered: the test would not compare the memory"
    locomotion = DNNCPGActor(core)
    inner = make_env("obstacles", num_envs=2, seed=21)
    inner.append_transform(locomotion.make_tensordict_primer())
    behaviour = LearnedObstacleBehaviour(2, actor, {"hold_steps": 10, "command_low": LOW, "command_high": HIGH})
    td = inner.reset()
    issued = []
    with torch.no_grad():
        for step in range(50):
            td = locomotion(behaviour(td))
            if step % 10 == 0:
                issued.append(td["command"].clone())
            td = inner.step_and_maybe_reset(td)[1]
    for a, b in zip(trained, issued, strict=True):
        torch.testing.assert_close(a, b)


def test_nearest_obstacles_measures_clearance_to_the_rotated_footprints():
    from meped_rl.envs.arena import OBSTACLE_POOL, PARKED, Layout, nearest_obstacles

    n = len(OBSTACLE_POOL)
    names = [name for name, _, _ in OBSTACLE_POOL]
    obstacles = np.array([[PARKED + 2 * k, PARKED, 0.0] for k in range(n)])
    active = np.zeros(n, dtype=bool)
    wall, cyl = names.index("wall_1"), names.index("cylinder_2")  # 0.6 x 0.02 half-sizes; radius 0.12
    obstacles[wall], obstacles[cyl] = (1.0, 0.0, np.pi / 2), (0.0, -2.0, 0.0)  # the wall turned across +x
    active[[wall, cyl]] = True
    yaw = np.pi / 2  # the robot faces +y
    quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    rows = nearest_obstacles(Layout(obstacles, active, np.zeros(2)), np.array([0.0, 0.3, 0.1]), quat, count=3)
    np.testing.assert_allclose(rows[0], [0.0, -1.0, 0.98], atol=1e-9)  # the wall's face x = 0.98, to the right
    np.testing.assert_allclose(rows[1], [-1.0, 0.0, 2.3 - 0.12], atol=1e-9)  # the cylinder behind
    np.testing.assert_allclose(rows[2, 2], 3.6 - 0.3, atol=1e-9)  # the +y boundary wall ahead


def test_subsumption_lets_the_obstacle_layer_override_the_search_near_obstacles():
    from tensordict import TensorDict

    from meped_rl.behaviours.baselines import EVERY, PASS_TIME
    from meped_rl.behaviours.combined import SubsumptionSearch
    from meped_rl.behaviours.policy import BehaviourActor, BehaviourMLP

    torch.manual_seed(0)
    actor = BehaviourActor(BehaviourMLP(16 + 32 + 3 + 3, [8]))
    meta = {"hold_steps": 10, "command_low": LOW, "command_high": HIGH}
    combined = SubsumptionSearch(3, actor, meta, seed=4)
    pixels = torch.zeros(3, 48, 64, 3, dtype=torch.uint8)
    pixels[2, 20:28, 28:36, 0] = 255  # a red blob ahead of robot 2
    td = TensorDict({"range": torch.tensor([[0.2], [2.0], [0.2]]), "pixels": pixels,
                     "angular_velocity": torch.zeros(3, 3), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    command = combined(td)["command"]
    assert combined.active.tolist() == [True, False, False]  # robot 2 homes on the ball: no override
    torch.testing.assert_close(command[0].double(), torch.as_tensor(combined.obstacle.command[0]))
    torch.testing.assert_close(command[1].double(), torch.as_tensor(np.clip(combined.search.command[1], LOW, HIGH)))
    td.set("is_init", torch.zeros(3, 1, dtype=torch.bool))
    td.set("range", torch.full((3, 1), 2.0))
    decisions = int(round(PASS_TIME / 0.2))
    for step in range(1, EVERY * (decisions + 1) + 1):
        combined(td)
        if step == EVERY:
            assert combined.active[0]  # the range cleared, the obstacle layer still holds it
    assert not combined.active[0]  # PASS_TIME later the search has it back


def test_the_untrained_actor_with_the_homing_prior_steers_to_the_beacon():
    from meped_rl.behaviours.policy import HOMING_COS, HOMING_SPEED, HOMING_YAW

    env = BehaviourEnv("obstacles", torch.nn.Identity(), num_envs=3)
    actor = make_behaviour_actor(env.observation_spec, [8])
    bearing = torch.tensor([0.0, 0.5, -2.0])
    td = env.observation_spec.zero()
    td.set("beacon", torch.stack((bearing.cos(), bearing.sin(), torch.full((3,), 2.0)), dim=-1))
    td.set("range_history", torch.rand(3, 16))  # the MLP's inputs do not count yet: its last layer is zero
    action = actor(td)["action"]
    speed = torch.tanh(HOMING_SPEED * (bearing.cos() - HOMING_COS))
    expected = torch.stack((speed, torch.tanh(HOMING_YAW * bearing)), -1)
    torch.testing.assert_close(action, expected)
    assert action[1, 1] > 0 > action[2, 1]  # turns toward the beacon's side
    assert action[2, 0] < -0.99  # the beacon behind: no forward speed


@pytest.mark.parametrize("ends", [True, False])
def test_a_box_against_the_body_is_a_collision_that_ends_training_episodes(core, ends):
    env = BehaviourEnv("obstacles", DNNCPGActor(core), num_envs=2, seed=3, collision_ends_episode=ends)
    td = env.reset()
    env.inner.base_env.robots[0].physics.model.ptr.body("box_3").pos[:] = (0.18, 0.0, 0.15)  # 6 cm from the base
    layout = env.inner.base_env.robots[0].task.layout  # what the privileged clearance reads: the same box
    layout.obstacles[3, :2], layout.active[3] = (0.18, 0.0), True
    td = env.step(td.set("action", torch.zeros(2, 2)))["next"]
    assert td["collision"][:, 0].tolist() == [True, False]
    assert td["reward_terms", "collision"][:, 0].tolist() == [-5.0, 0.0]
    assert td["terminated"][:, 0].tolist() == [ends, False]
    assert td["reward_terms", "clearance"][0, 0] < -0.25  # the box (it shoves the base back) within 0.2 m
    if not ends:  # the episode runs on; the box pushed against the body again within 0.5 s: no new onset
        x, y = env.inner.base_env.batch.qpos[0, :2]
        env.inner.base_env.robots[0].physics.model.ptr.body("box_3").pos[:] = (x + 0.18, y, 0.15)
        td = env.step(td.set("action", torch.zeros(2, 2)))["next"]
        assert td["collision"][:, 0].tolist() == [True, False]
        assert td["reward_terms", "collision"][:, 0].tolist() == [0.0, 0.0]


def test_the_evaluation_recipe_renders_headless_when_run_as_a_script(tmp_path):
    """The script's first import selects EGL before mujoco loads (a module importing mujoco first made
    MuJoCo pick GLFW, which fails without a display)."""
    import os
    import subprocess
    import sys

    from tests.recipe_helpers import ROOT

    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    done = subprocess.run([sys.executable, str(ROOT / "recipes" / "evaluate_behaviours.py"), "--out", str(tmp_path),
                           "behaviours=[search]", "episodes=1", "seconds=0.4", "plot_episodes=0"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_echo_memory_keeps_a_seen_box_where_mujoco_has_it_while_the_robot_turns_away():
    """The echo of a box 0.4 m ahead, dead-reckoned from the IMU's heading and the command while the scripted
    gait turns in place for 3 s (about 1.3 rad, the box long out of the cone), stays where the box's face point
    is in the true base frame (MuJoCo's qpos), up to the base's own drift (the odometry's one unseen motion:
    the command says 0 m/s) and 5 mm."""
    from meped_rl.envs.arena import OBSTACLE_POOL
    from meped_rl.envs.command import heading_yaw
    from meped_rl.envs.tasks import CONTROL_TIMESTEP
    from meped_rl.gaits.controller import GaitController

    env = BehaviourEnv("obstacles", GaitController(1, "simplified", CONTROL_TIMESTEP), num_envs=1, seed=3)
    td = env.reset()
    model = env.inner.base_env.robots[0].physics.model.ptr
    for k, (name, _, _) in enumerate(OBSTACLE_POOL):  # everything parked but one box across the heading
        model.body(name).pos[:] = (100.0 + 2 * k, 100.0, 0.15)
    physics = env.inner.base_env.physics(0)
    base, yaw0 = physics.data.qpos[:2].copy(), float(heading_yaw(physics.data.qpos[3:7].copy()))
    heading = np.array([np.cos(yaw0), np.sin(yaw0)])
    face = base + (SENSOR_OFFSET + 0.4) * heading  # the box's near face, 0.4 m beyond the sensor
    half = 0.12  # box_3's half size
    model.body("box_3").pos[:] = (*(face + half * heading), 0.15)
    model.body("box_3").quat[:] = (np.cos(yaw0 / 2), 0.0, 0.0, np.sin(yaw0 / 2))
    td = env.step(td.set("action", torch.tensor([[-1.0, 0.0]])))["next"]  # stand one step: the sensor sees it
    assert abs(float(td["range_history"][0, -1]) - 0.4) < 0.01
    rows = td[ECHO_KEY].reshape(ECHO_POINTS, 3).numpy()
    seen = rows[rows[:, 2] == 1.0, :2]  # (the reset's echo of the drawn layout may be there too)
    assert np.linalg.norm(seen - [SENSOR_OFFSET + 0.4, 0.0], axis=1).min() < 0.01
    for _ in range(15):  # turn left in place at 0.5 rad/s
        td = env.step(td.set("action", torch.tensor([[-1.0, 1.0]])))["next"]
    physics = env.inner.base_env.physics(0)
    xy, yaw = physics.data.qpos[:2].copy(), float(heading_yaw(physics.data.qpos[3:7].copy()))
    assert 1.0 < (yaw - yaw0) % (2 * np.pi) < 2.2  # it turned well away: the box is to the right now
    rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
    truth = rot @ (face - xy)  # the face point in the true base frame
    rows = td[ECHO_KEY].reshape(ECHO_POINTS, 3).numpy()
    remembered = rows[rows[:, 2] == 1.0, :2]
    assert truth[1] < -0.25 and len(remembered) >= 1
    error = np.linalg.norm(remembered - truth, axis=1).min()
    drift = np.linalg.norm(xy - base)
    assert error <= drift + 0.005, (error, drift)
    assert float(td["range_history"][0, -1]) > 1.0  # the cone no longer sees it


def test_echo_memory_odometry_and_nearest_points_on_an_analytic_path():
    memory = EchoMemory(2, points=3, steps=4, max_range=1.0)
    memory.reset(np.array([0, 1]), np.zeros(2))
    memory.record(np.array([0.5, 2.0]))  # robot 1: beyond max_range, no echo
    for k in range(50):  # a quarter turn left in 1 s while walking at 0.1 m/s: an arc of radius 0.2 / pi
        memory.integrate(np.array([0.1, 0.0]), np.array([np.pi / 2 * (k + 1) / 50, 0.0]), 0.02)
    np.testing.assert_allclose(memory.pose[0, 2], np.pi / 2)
    np.testing.assert_allclose(memory.pose[0, :2], [0.2 / np.pi, 0.2 / np.pi], atol=2e-3)  # the arc's chord
    obs = memory.observation().reshape(2, 3, 3)
    x, y = memory.pose[0, :2]
    point = np.array([SENSOR_OFFSET + 0.5, 0.0])  # recorded at the origin facing +x
    np.testing.assert_allclose(obs[0, 0], [point[1] - y, -(point[0] - x), 1.0], atol=1e-6)  # now to the right
    np.testing.assert_array_equal(obs[0, 1:], 0.0)
    np.testing.assert_array_equal(obs[1], 0.0)
    for r in (0.9, 0.3, 0.6, 0.2):  # robot 0 has room for 4: the first echo (0.5) drops out
        memory.record(np.array([r, 0.1]))
    obs = memory.observation().reshape(2, 3, 3)
    np.testing.assert_allclose(obs[0, :, 0], SENSOR_OFFSET + np.array([0.2, 0.3, 0.6]), atol=1e-6)  # nearest first
    np.testing.assert_allclose(obs[1, :, 0], SENSOR_OFFSET + 0.1, atol=1e-6)  # robot 1 did not move
    with pytest.raises(ValueError, match="points"):
        EchoMemory(1, points=0)


@pytest.mark.parametrize("variant", ["simplified", "meped"])
def test_sensor_offset_is_the_range_finders_site(variant):
    from meped_rl.envs.arena import make_arena_physics

    model = make_arena_physics(variant).model.ptr
    assert model.site_bodyid[model.site("range").id] == model.body("base").id
    np.testing.assert_allclose(model.site("range").pos, [SENSOR_OFFSET, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize(("scale", "shift"), [(100.0, 0.0), (1.0, 5.0)], ids=["x100", "+5rad"])
def test_the_locomotion_checkpoint_must_bound_the_joints_inside_their_ranges(tmp_path, locomotion_checkpoint, scale,
                                                                             shift):
    forged = forge_action_bounds(locomotion_checkpoint, tmp_path / "forged.pt", scale, shift)
    with pytest.raises(ValueError, match="forged.pt'.*action bounds of joint FR_hip .* outside the simplified model"):
        load_locomotion(make_env("obstacles", num_envs=1), forged)


@pytest.fixture
def behaviour_checkpoint(tmp_path):
    actor = BehaviourActor(BehaviourMLP(12, [8], beacon_at=5), ACTOR_KEYS)  # widths only: nothing runs it
    return save_behaviour(tmp_path / "behaviour.pt", actor, 10, LOW, HIGH, "loco.pt")


@pytest.mark.parametrize(("edit", "message"), [
    (lambda p: p.pop("hold_steps"), "lacks the 'hold_steps' entry"),
    (lambda p: p.pop("state_dict"), "lacks the 'state_dict' entry"),
    (lambda p: p.update(keys="range_history"), "entry 'keys' must be a list, got str"),
    (lambda p: p.update(keys=["range_history"]), r"entry 'keys' is \['range_history'\], this version builds"),
    (lambda p: p["config"].update(hidden=[10**12]), r"entry 'hidden' must list 1 to 64 widths in \[1, 4096\]"),
    (lambda p: p["config"].update(hidden=[8.0]), r"entry 'hidden' must list 1 to 64 widths"),
    (lambda p: p["config"].update(obs_dim=True), "entry 'obs_dim' must be an int, got bool"),
    (lambda p: p["config"].update(beacon_at="5"), "entry 'beacon_at' must be an int or None, got str"),
    (lambda p: p["config"].update(beacon_at=10**6), "stored BehaviourMLP config is invalid: beacon_at must index"),
    (lambda p: p.update(command_low=[0.0, "x"]), "entries 'command_low' / 'command_high' must list numbers"),
    (lambda p: p.update(command_high=[9.0, 0.5]), "entries 'command_low' / 'command_high': command v_forward range"),
    (lambda p: p.update(locomotion=None), "entry 'locomotion' must be a str, got NoneType"),
    (lambda p: p.update(state_dict=[]), "entry 'state_dict' must be a dict, got list"),
    (lambda p: p["state_dict"].pop("net.0.bias"), "state_dict does not fit the model: .*Missing key.*net.0.bias"),
    (lambda p: p["state_dict"].update({"net.0.weight": torch.zeros(3, 3)}), "state_dict does not fit the model"),
    (lambda p: p["state_dict"]["net.0.weight"].fill_(float("nan")), r"state_dict\['net.0.weight'\] holds NaN or inf"),
    (lambda p: p["state_dict"]["net.0.bias"].fill_(-1e7), r"state_dict\['net.0.bias'\] holds \|value\| 10000000.0"),
])
def test_a_broken_behaviour_checkpoint_is_a_value_error_naming_the_file_and_the_entry(behaviour_checkpoint, edit,
                                                                                      message):
    load_behaviour(behaviour_checkpoint)  # the untouched file loads
    payload = torch.load(behaviour_checkpoint, weights_only=True)
    edit(payload)
    torch.save(payload, behaviour_checkpoint)
    with pytest.raises(ValueError, match=f"behaviour.pt'.*{message}"):
        load_behaviour(behaviour_checkpoint)


def test_a_behaviour_is_not_saved_through_a_symlink_nor_read_from_a_directory(tmp_path, behaviour_checkpoint):
    actor, _ = load_behaviour(behaviour_checkpoint)
    victim = tmp_path / "victim.pt"
    victim.write_bytes(b"keep")
    (tmp_path / "link.pt").symlink_to(victim)
    with pytest.raises(ValueError, match="link.pt' is a symlink"):
        save_behaviour(tmp_path / "link.pt", actor, 10, LOW, HIGH, "loco.pt")
    assert victim.read_bytes() == b"keep"
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(ValueError, match="dir.pt' is a directory, not a behaviour checkpoint file"):
        load_behaviour(tmp_path / "dir.pt")
