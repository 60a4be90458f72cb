"""The search arena families (meped_rl.envs.arena): the ``open`` family's layouts unchanged, the ``occluded``
family's walls hiding the ball from the start camera (MuJoCo's own ``mj_ray``), its distractors, its seeding and
its config keys."""

from __future__ import annotations

import hashlib
import math

import mujoco
import numpy as np
import pytest
import torch

import meped_rl.behaviours  # noqa: F401 -- headless EGL before mujoco renders
from meped_rl.behaviours.baselines import MIN_PIXELS, red_pixels
from meped_rl.behaviours.camera import HeadCameras
from meped_rl.behaviours.search import CAMERA_AHEAD, CAMERA_HEIGHT, ball_visible
from meped_rl.envs import make_env
from meped_rl.envs.arena import (
    DISTRACTORS,
    OBJECT_RADIUS,
    OBSTACLE_POOL,
    OCCLUDER,
    POOL_RADII,
    POOL_RGBA,
    START_CLEARANCE,
    Layout,
    apply_layout,
    draw_layout,
    make_arena_physics,
    set_arena_family,
)
from tests.recipe_helpers import load_recipe

NAMES = [name for name, _, _ in OBSTACLE_POOL]


def _fingerprint(task: str, **family: str) -> str:
    digest = hashlib.sha256()
    for seed in range(60):
        layout = draw_layout(task, np.random.RandomState(seed), **family)
        for array in (layout.obstacles, layout.active, layout.target):
            digest.update(np.ascontiguousarray(array).tobytes())
    return digest.hexdigest()[:16]


def test_the_open_family_and_the_obstacle_arenas_draw_the_layouts_they_always_drew():
    """Fingerprints of 60 seeded layouts each, taken from the arena module before the families existed."""
    assert _fingerprint("obstacles") == "fe12d594b40116f2"
    assert _fingerprint("search") == _fingerprint("search", family="open") == "21327a112725dac0"


def test_occluded_layouts_are_seeded_and_keep_their_clearances():
    for seed in range(40):
        a = draw_layout("search", np.random.RandomState(seed), "occluded")
        b = draw_layout("search", np.random.RandomState(seed), "occluded")
        assert a.family == "occluded" and np.array_equal(a.obstacles, b.obstacles)
        assert np.array_equal(a.target, b.target)
        distance = float(np.hypot(*a.target))
        assert 1.6 <= distance <= 2.6
        bearing = abs(math.degrees(math.atan2(a.target[1], a.target[0])))
        assert bearing >= 60.0 - 1e-9  # out of the start view, as in the open family
        for k, name in enumerate(NAMES):
            if not a.active[k] or name == OCCLUDER:
                continue
            xy = a.obstacles[k, :2]
            assert np.hypot(*xy) >= POOL_RADII[k] + START_CLEARANCE - 1e-9
    differ = draw_layout("search", np.random.RandomState(1), "occluded")
    assert not np.array_equal(differ.target, draw_layout("search", np.random.RandomState(2), "occluded").target)


def test_the_wall_hides_the_ball_from_the_start_camera_in_most_occluded_layouts():
    """``mj_ray`` from the head camera at the start (the base at the origin, turned toward the ball: the robot's
    own legs left out of the way) to the ball's centre, over 400 seeded layouts: hidden in 78 % (at least half
    asked; by construction 75 % behind the wall, a few more behind other obstacles); the distractors all placed."""
    model = make_arena_physics().model.ptr
    data = mujoco.MjData(model)
    data.qpos[0:3] = (-50.0, -50.0, 0.1)
    ball = model.geom("object").id
    hidden, behind, distractors = 0, 0, 0
    for seed in range(400):
        layout = draw_layout("search", np.random.RandomState(10_000 + seed), "occluded")
        apply_layout(model, layout)
        mujoco.mj_kinematics(model, data)
        target = np.array([*layout.target, OBJECT_RADIUS])
        hidden += not ball_visible(model, data, np.zeros(2), target, ball)
        heading = layout.target / np.hypot(*layout.target)
        origin = np.array([*(CAMERA_AHEAD * heading), CAMERA_HEIGHT])
        geom = np.zeros(1, dtype=np.int32)
        mujoco.mj_ray(model, data, origin, target - origin, None, 1, -1, geom)
        behind += int(geom[0] == model.geom(f"{OCCLUDER}_geom").id)
        distractors += sum(bool(layout.active[NAMES.index(name)]) for name in DISTRACTORS)
    assert hidden == 312 and behind == 301  # 78 % hidden, 75 % behind the wall (OCCLUDED_FRACTION)
    assert distractors >= 0.95 * 400 * len(DISTRACTORS)


def test_the_occluded_familys_colours_and_the_colour_detectors_lure():
    """Applying an occluded layout colours the distractors (every other pool body keeps its colour, and an open
    layout restores them); the red box in front of the camera fools the random walk's colour threshold."""
    env = make_env("search", num_envs=1, seed=3)
    set_arena_family(env, "occluded", 3)
    robot = env.base_env.robots[0]
    assert robot.task.layout.family == "occluded"
    model = robot.physics.model.ptr
    for k, name in enumerate(NAMES):
        expected = DISTRACTORS.get(name, POOL_RGBA[k])
        assert np.allclose(model.geom(f"{name}_geom").rgba, expected)
    obstacles = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))
    active = np.zeros(len(OBSTACLE_POOL), dtype=bool)
    k = NAMES.index("box_1")  # the red box
    obstacles[k], active[k] = (1.0, 0.0, 0.0), True
    apply_layout(model, Layout(obstacles, active, np.array([-2.0, 0.0]), "occluded"))
    cameras = HeadCameras(env)
    zero = env.reset().set("action", torch.zeros(1, *env.action_spec.shape[1:]))
    apply_layout(model, Layout(obstacles, active, np.array([-2.0, 0.0]), "occluded"))
    env.step(zero)
    count, column, _ = red_pixels(cameras.render())
    assert count[0] >= MIN_PIXELS and abs(column[0]) < 0.3
    apply_layout(model, Layout(obstacles, active, np.array([-2.0, 0.0])))
    assert np.allclose(model.geom("box_1_geom").rgba, POOL_RGBA[k])
    cameras.close()
    env.close()


def test_each_robot_is_rendered_in_its_own_familys_colours():
    """Robot 0 in an occluded layout, robot 1 in an open one, the red box 1 m ahead of both: only robot 0's camera
    shows it red (the renderer takes each robot's geom colours)."""
    env = make_env("search", num_envs=2, seed=3)
    set_arena_family(env, ["occluded", "open"], 3)
    cameras = HeadCameras(env)
    zero = env.reset().set("action", torch.zeros(2, *env.action_spec.shape[1:]))
    obstacles = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))
    active = np.zeros(len(OBSTACLE_POOL), dtype=bool)
    k = NAMES.index("box_1")
    obstacles[k], active[k] = (1.0, 0.0, 0.0), True
    for robot, family in zip(env.base_env.robots, ("occluded", "open"), strict=True):
        apply_layout(robot.physics.model.ptr, Layout(obstacles, active, np.array([-2.0, 0.0]), family))
    env.step(zero)
    count, _, _ = red_pixels(cameras.render())
    assert count[0] >= MIN_PIXELS and count[1] == 0
    with pytest.raises(ValueError, match="1 families for 2 robots"):
        set_arena_family(env, ["occluded"], 3)
    cameras.close()
    env.close()


def test_set_arena_family_refuses_other_tasks_and_unknown_families():
    env = make_env("search", num_envs=2, seed=5)
    with pytest.raises(ValueError, match="unknown arena family 'walls'.*open, occluded"):
        set_arena_family(env, "walls", 5)
    set_arena_family(env, "occluded", 5)
    layouts = [robot.task.layout for robot in env.base_env.robots]
    again = make_env("search", num_envs=2, seed=5)
    set_arena_family(again, "occluded", 5)
    for a, b in zip(layouts, [robot.task.layout for robot in again.base_env.robots], strict=True):
        assert np.array_equal(a.obstacles, b.obstacles) and np.array_equal(a.target, b.target)
    obstacles = make_env("obstacles", num_envs=1)
    with pytest.raises(ValueError, match="search task"):
        set_arena_family(obstacles, "occluded", 0)
    with pytest.raises(ValueError, match="family 'occluded' for the obstacles task"):
        draw_layout("obstacles", np.random.RandomState(0), "occluded")
    for e in (env, again, obstacles):
        e.close()


@pytest.mark.parametrize(("recipe", "key"), [("evaluate_behaviours", "arena_family"),
                                             ("train_search", "env.arena_family")])
def test_a_bad_arena_family_in_the_recipes_config_names_the_key(recipe, key, capsys):
    module = load_recipe(recipe)
    assert module.main([f"{key}=walls"]) == 2
    assert key in capsys.readouterr().err
