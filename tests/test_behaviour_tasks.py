"""The behaviour tasks ``obstacles`` and ``search`` (meped_rl.envs.arena): layouts, beacon, collision, success."""

import math

import mujoco
import numpy as np
import pytest
import torch

from meped_rl.assets import LEGS
from meped_rl.envs import load, make_env
from meped_rl.envs.arena import (
    OBSTACLE_POOL,
    POOL_RADII,
    Layout,
    apply_layout,
    draw_layout,
)


def _robot_and_arena_geoms(model):
    arena = model.body("arena").id
    robot = model.body("base").id
    in_arena = {g for g in range(model.ngeom) if arena in _ancestors(model, model.geom_bodyid[g])}
    in_robot = {g for g in range(model.ngeom) if robot in _ancestors(model, model.geom_bodyid[g])}
    feet = {model.geom(f"{leg}_foot_collision").id for leg in LEGS}
    return in_arena, in_robot, feet


def _ancestors(model, body):
    out = {int(body)}
    while body != 0:
        body = model.body_parentid[body]
        out.add(int(body))
    return out


@pytest.mark.parametrize("task", ["obstacles", "search"])
def test_layouts_come_from_the_seed_and_keep_the_model_structure(task):
    a, b, c = (load(task, random=s) for s in (7, 7, 8))
    for env in (a, b, c):
        env.reset()
    np.testing.assert_array_equal(a.task.layout.obstacles, b.task.layout.obstacles)
    assert not np.array_equal(a.task.layout.obstacles, c.task.layout.obstacles)
    ma, mc = a.physics.model.ptr, c.physics.model.ptr
    assert (ma.nbody, ma.ngeom, ma.nsensordata) == (mc.nbody, mc.ngeom, mc.nsensordata)
    assert not np.array_equal(ma.body_pos, mc.body_pos)


def test_obstacle_layouts_keep_their_clearances():
    random = np.random.RandomState(0)
    for _ in range(50):
        layout = draw_layout("obstacles", random)
        assert 2.0 <= np.linalg.norm(layout.target) <= 3.0
        xy = layout.obstacles[layout.active, :2]
        radii = POOL_RADII[layout.active]
        assert layout.active.sum() >= 6
        assert np.all(np.linalg.norm(xy, axis=1) >= radii + 0.35 - 1e-9)
        assert np.all(np.linalg.norm(xy - layout.target, axis=1) >= radii + 0.25 - 1e-9)
        gaps = np.linalg.norm(xy[:, None] - xy[None], axis=-1) - radii[:, None] - radii[None]
        assert np.all(gaps[~np.eye(len(xy), dtype=bool)] >= 0.05 - 1e-9)


def test_search_object_is_out_of_the_cameras_view_at_the_start():
    for seed in range(4):
        env = load("search", random=seed)
        env.reset()
        image = env.physics.render(48, 64, camera_id="head").astype(int)
        red = (image[..., 0] > 150) & (image[..., 1] < 60) & (image[..., 2] < 60)
        assert not red.any(), f"seed {seed}: the ball is in view at the start"
        # turned toward it (and nothing in between) the camera sees it: the detector above is not blind
        physics = env.physics
        target = env.task.target
        yaw = math.atan2(target[1], target[0])
        d = physics.data.ptr
        d.qpos[3:7] = (math.cos(yaw / 2), 0, 0, math.sin(yaw / 2))
        layout = env.task.layout
        apply_layout(physics.model.ptr, Layout(np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1)),
                                               np.zeros(len(OBSTACLE_POOL), bool), layout.target))
        mujoco.mj_forward(physics.model.ptr, d)
        image = physics.render(48, 64, camera_id="head").astype(int)
        assert ((image[..., 0] > 150) & (image[..., 1] < 60) & (image[..., 2] < 60)).any()


def test_beacon_is_the_goal_in_the_base_frame():
    env = load("obstacles", random=3)
    env.reset()
    d, m = env.physics.data.ptr, env.physics.model.ptr
    d.qpos[3:7] = (math.cos(0.35), 0, 0, math.sin(0.35))  # yawed by 0.7 rad
    mujoco.mj_forward(m, d)
    beacon = env.task.extra_observation(env.physics)["beacon"]
    goal = d.site_xpos[m.site("goal").id]
    base = d.xpos[m.body("base").id]
    local = d.xmat[m.body("base").id].reshape(3, 3).T @ (goal - base)  # MuJoCo's own frame
    assert beacon[2] == pytest.approx(np.hypot(*(goal - base)[:2]), abs=1e-9)
    assert math.atan2(beacon[1], beacon[0]) == pytest.approx(math.atan2(local[1], local[0]), abs=1e-4)


def test_range_finder_sees_a_pool_obstacle():
    env = load("obstacles", random=0)
    env.reset()
    m, d = env.physics.model.ptr, env.physics.data.ptr
    obstacles = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))
    obstacles[0] = (0.6, 0.0, 0.0)  # box_0: half-size 0.1, its face 0.5 m ahead of the base centre
    apply_layout(m, Layout(obstacles, np.eye(len(OBSTACLE_POOL), dtype=bool)[0], np.array([100.0, -100.0])))
    mujoco.mj_forward(m, d)
    site = d.site_xpos[m.site("range").id]
    assert env.physics.range()[0] == pytest.approx(0.5 - site[0], abs=5e-3)


def test_collision_counts_non_foot_contacts_with_the_arena_only():
    env = load("obstacles", random=1)
    env.reset()
    m, d = env.physics.model.ptr, env.physics.data.ptr
    in_arena, in_robot, feet = _robot_and_arena_geoms(m)
    obstacles = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))
    results = []
    for x in (0.5, 0.2, 0.0):  # far, a cylinder touching the front, the cylinder through the body
        obstacles[6] = (x, 0.0, 0.0)
        apply_layout(m, Layout(obstacles, np.eye(len(OBSTACLE_POOL), dtype=bool)[6], np.array([100.0, -100.0])))
        mujoco.mj_forward(m, d)
        truth = any({int(c.geom1), int(c.geom2)} & in_arena and {int(c.geom1), int(c.geom2)} & (in_robot - feet)
                    for c in d.contact[:d.ncon])
        assert env.task.extra_observation(env.physics)["collision"][0] == truth
        results.append(truth)
    assert results[0] is False and results[-1] is True


@pytest.mark.parametrize("task", ["obstacles", "search"])
def test_batched_env_matches_the_task_and_detects_success(task):
    env = make_env(task, num_envs=2, seed=11, time_limit=60.0)
    td = env.reset()
    key = "beacon" if task == "obstacles" else "object_privileged"
    reference = load(task, random=11)  # robot 0's RNG; set_seed reset once before env.reset()
    reference.reset()
    observation = reference.reset().observation
    np.testing.assert_allclose(td[key][0].numpy(), observation[key], atol=1e-6)
    assert not td["success"].any() and not td["collision"].any()
    base = env.base_env
    target = base.robots[1].task.target
    offset = np.array([-0.1, 0.0])  # 0.1 m short of the target, facing it (+x)
    base.batch.qpos[1, 0:2] = target + offset
    td["action"] = torch.zeros(2, 8)
    td = env.step(td)["next"]
    assert td["success"][:, 0].tolist() == [False, True]
    assert td[key][1, 2] == pytest.approx(0.1, abs=0.02)
