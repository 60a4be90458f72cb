"""The scripted behaviour baselines (meped_rl.behaviours.baselines) on hand-made layouts in MuJoCo."""

import math

import mujoco
import numpy as np
import pytest
import torch
from recipe_helpers import load_recipe
from tensordict import TensorDict

from meped_rl.behaviours.baselines import (
    EVERY,
    BraitenbergAvoidance,
    RandomWalkSearch,
    _ScriptedBehaviour,
    red_pixels,
)
from meped_rl.behaviours.camera import HeadCameras
from meped_rl.envs import load, make_env
from meped_rl.envs.arena import OBSTACLE_POOL, Layout, apply_layout, body_frame_beacon, is_success
from meped_rl.gaits.controller import GaitController

NONE = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))


def _layout(target, **placed):
    obstacles, active = NONE.copy(), np.zeros(len(OBSTACLE_POOL), dtype=bool)
    for name, xy_yaw in placed.items():
        k = [n for n, _, _ in OBSTACLE_POOL].index(name)
        obstacles[k], active[k] = xy_yaw, True
    return Layout(obstacles, active, np.asarray(target, dtype=np.float64))


def _inputs(distance, bearing):
    return TensorDict({"range": torch.tensor([[distance]]),
                       "beacon": torch.tensor([[math.cos(bearing), math.sin(bearing), 2.0]])}, batch_size=[1])


def test_avoidance_decides_at_5_hz_and_turns_away_below_the_range_threshold():
    behaviour = BraitenbergAvoidance(1)
    v, w = behaviour(_inputs(4.5, 0.4))["command"][0].tolist()
    assert v > 0.0 and w > 0.0  # the beacon to the left: walk and turn left
    for _ in range(EVERY - 1):  # held between decisions, whatever the range says
        assert behaviour(_inputs(0.2, 0.4))["command"][0].tolist() == [v, w]
    v, w = behaviour(_inputs(0.2, 0.4))["command"][0].tolist()
    assert v == 0.0 and w > 0.0  # blocked: turn in place
    for _ in range(3 * EVERY):
        v, w = behaviour(_inputs(4.5, -1.0))["command"][0].tolist()
    assert v == 0.0 and w > 0.0  # clear again: the extra turn keeps the side though the beacon is now right
    for _ in range(5 * EVERY):
        v, w = behaviour(_inputs(4.5, -1.0))["command"][0].tolist()
    assert v > 0.0 and w == 0.0  # then it walks straight past


def test_avoidance_goes_round_a_wall_to_the_goal_without_collision():
    env = make_env("obstacles", num_envs=1, seed=0, time_limit=60.0)
    model = env.base_env.robots[0].physics.model.ptr
    layout = _layout([2.2, 0.0], wall_1=(1.0, 0.0, math.pi / 2))  # a 1.2 m wall across the straight path
    behaviour, controller = BraitenbergAvoidance(1), GaitController(1)
    td = env.reset()
    apply_layout(model, layout)  # replaces the drawn layout before the first step
    qpos = env.base_env.batch.qpos
    reached, collided = False, False
    for _ in range(2500):
        beacon = body_frame_beacon(qpos[:, 0:3], qpos[:, 3:7], layout.target[None])
        td["beacon"] = torch.as_tensor(beacon, dtype=torch.float32)
        td = env.step(controller(behaviour(td)))["next"]
        collided |= bool(td["collision"].any())
        if is_success("obstacles", body_frame_beacon(qpos[:, 0:3], qpos[:, 3:7], layout.target[None]))[0]:
            reached = True
            break
    assert reached and not collided


def test_colour_detector_sees_the_ball_on_its_side():
    env = load("search", random=0)
    env.reset()
    physics = env.physics
    m, d = physics.model.ptr, physics.data.ptr
    for bearing in (0.3, -0.3):  # ball to the left, then to the right of the heading
        apply_layout(m, _layout([1.0 * math.cos(bearing), 1.0 * math.sin(bearing)]))
        mujoco.mj_forward(m, d)
        image = torch.from_numpy(physics.render(48, 64, camera_id="head").copy())[None]
        count, column, _ = red_pixels(image)
        assert count[0] >= 3 and np.sign(column[0]) == -np.sign(bearing)  # image column -1 is the left


def test_search_approaches_a_ball_in_view_and_faces_it():
    env = make_env("search", num_envs=1, seed=0, time_limit=60.0)
    model = env.base_env.robots[0].physics.model.ptr
    layout = _layout([1.0, 0.25])
    behaviour, controller = RandomWalkSearch(1, seed=0), GaitController(1)
    td = env.reset()
    apply_layout(model, layout)
    cameras = HeadCameras(env)
    qpos = env.base_env.batch.qpos
    found = False
    for _ in range(1500):
        if behaviour.calls % EVERY == 0:
            td["pixels"] = cameras.render()
        td = env.step(controller(behaviour(td)))["next"]
        if is_success("search", body_frame_beacon(qpos[:, 0:3], qpos[:, 3:7], layout.target[None]))[0]:
            found = True
            break
    cameras.close()
    assert found


def test_recipe_writes_results_and_plots_and_prints_one_json_line(tmp_path, capsys):
    import json

    recipe = load_recipe("evaluate_behaviours")
    assert recipe.main(["--out", str(tmp_path), "run=t", "episodes=2", "seconds=1.0", "plot_episodes=2",
                        "strip_every=0.4"]) == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summaries) == {"obstacles", "search"} and summaries["search"]["episodes"] == 2
    out = tmp_path / "t" / "behaviours"
    results = json.loads((out / "results.json").read_text())
    assert len(results["obstacles"]["episodes"]["success"]) == 2
    names = {p.name for p in out.iterdir()}
    expected = {"results.json", "obstacles_paths.png", "search_paths.png", "search_camera.png"}
    assert expected <= names and all(n.endswith(".mp4") for n in names - expected)  # (and videos, if written)
    assert recipe.main(["--out", str(tmp_path), "episodes=0"]) == 2
    assert "episodes" in capsys.readouterr().err


def test_collisions_count_contact_onsets_a_gait_flicker_once_and_contact_time_apart():
    """A contact flickering with 0.2 s gaps (a leg touching once a stride) is one collision; one after a 0.6 s
    gap is another; a robot whose episode ended counts nothing; contact seconds add every step in contact."""
    from meped_rl.behaviours.evaluation import COLLISION_GAP, CollisionCounter, summarize

    assert COLLISION_GAP == 25  # 0.5 s of 20 ms control steps
    pattern = [1, 1, 1] + [0] * 10 + [1, 1] + [0] * 30 + [1] + [0] * 5
    counter = CollisionCounter(3)
    for k, hit in enumerate(pattern):
        counter.update(np.array([bool(hit), bool(hit), False]), np.array([True, k < 20, True]))
    assert counter.onsets.tolist() == [2, 1, 0] and counter.steps.tolist() == [6, 5, 0]
    metrics = {"success": [True, False, True], "time_to_target_s": [10.0, None, 20.0],
               "collisions": counter.onsets.tolist(), "fall": [False] * 3, "path_ratio": [1.5, None, 2.5],
               "collision_free": (counter.steps == 0).tolist(), "contact_s": (counter.steps * 0.02).tolist()}
    s = summarize(metrics)
    assert s["collisions_per_episode"] == 1.0 and s["collision_free_rate"] == 1 / 3
    assert math.isclose(s["contact_s_per_episode"], 0.22 / 3) and s["mean_time_to_target_s"] == 15.0


class _Straight(_ScriptedBehaviour):
    """Walks straight on at 0.15 m/s."""

    def decide(self, tensordict):
        self.command[:] = (0.15, 0.0)


def test_collision_classes_sort_by_bearing_motion_sonar_and_repeat():
    from meped_rl.behaviours.evaluation import collision_classes

    def event(bearing, command, min_range, repeat):
        return {"bearing_deg": bearing, "command": command, "min_range_m": min_range, "repeat": repeat}

    classes = collision_classes([event(10.0, [0.1, 0.0], 0.3, False), event(-75.0, [0.0, 0.5], 4.5, True),
                                 event(150.0, [0.05, 0.2], 0.44, True), event(-30.0, [0.01, 0.05], 0.46, False)])
    assert classes == {"all": 4, "first": 2, "repeat": 2, "first:ahead:walking:seen": 1,
                       "repeat:side:turning:unseen": 1, "repeat:rear:walking:seen": 1, "first:ahead:walking:unseen": 1}


@pytest.mark.slow
def test_contact_log_names_what_mujoco_touched_on_a_straight_walk():
    """Robots walking straight on meet an obstacle or the boundary: one record per counted collision, the
    touched geom an obstacle of the layout in MuJoCo's contact list, each robot's first in front of the base's
    centre line (|bearing| < 90 deg: walking straight on, nothing comes from behind), while walking."""
    from meped_rl.behaviours.evaluation import collision_classes, run_layouts

    run = run_layouts("obstacles", _Straight, 2, 1_000_000_007, 40.0, record_contacts=True)
    events = run["contacts"]
    assert len(events) == sum(run["metrics"]["collisions"]) > 0
    for e in events:
        assert e["obstacle"].startswith("boundary_") or e["obstacle"].endswith("_geom")
        assert e["parts"] and not any("foot" in p for p in e["parts"])
    firsts = [next(e for e in events if e["robot"] == i) for i in {e["robot"] for e in events}]
    for e in firsts:
        assert abs(e["bearing_deg"]) < 90.0 and np.allclose(e["command"], [0.15, 0.0]) and not e["repeat"]
    classes = collision_classes(events)
    assert classes["all"] == len(events) and classes["first"] + classes.get("repeat", 0) == len(events)
    assert sum(v for k, v in classes.items() if k.startswith("first:") and ":walking:" in k) >= len(firsts)
