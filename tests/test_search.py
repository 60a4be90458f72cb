"""The learned object search (meped_rl.behaviours.search, the spatial-softmax VisionEncoder, the
camera's projection, recipes/train_search.py): checked against MuJoCo's renderer and geometry."""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest
import torch

import meped_rl.behaviours  # noqa: F401 -- headless EGL before mujoco renders
from meped_rl.behaviours.camera import HeadCameras
from meped_rl.behaviours.combined import SubsumptionSearch
from meped_rl.behaviours.env import command_from_action
from meped_rl.behaviours.search import (
    HISTORY,
    LOST_CLOSE,
    SCAN_TIME,
    WANDER_WALK,
    LearnedSearchBehaviour,
    ObjectDetector,
    SearchEnv,
    detector_metrics,
    load_detector,
    load_search,
    make_search_actor,
    save_detector,
    save_search,
    search_prior,
    train_detector,
)
from meped_rl.envs import make_env
from meped_rl.envs.arena import OBSTACLE_POOL, Layout, apply_layout, body_frame_beacon
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.modules.encoders import SpatialSoftmax, VisionEncoder
from meped_rl.training.ddpg import export_actor
from tests.recipe_helpers import assert_same_run, load_recipe

LOW, HIGH = np.array([0.0, -0.5]), np.array([0.1, 0.5])
NONE = np.tile([100.0, 100.0, 0.0], (len(OBSTACLE_POOL), 1))


def _layout(target, **placed) -> Layout:
    obstacles, active = NONE.copy(), np.zeros(len(OBSTACLE_POOL), dtype=bool)
    for name, xy_yaw in placed.items():
        k = [n for n, _, _ in OBSTACLE_POOL].index(name)
        obstacles[k], active[k] = xy_yaw, True
    return Layout(obstacles, active, np.asarray(target, dtype=np.float64))


@pytest.fixture(scope="module")
def core():
    torch.manual_seed(0)
    return make_dnn_cpg_actor(make_env("search", num_envs=1)).core


def test_spatial_softmax_gives_the_centre_of_the_peak_pixel_and_the_encoder_default_is_unchanged():
    maps = torch.full((1, 2, 6, 8), -50.0)
    maps[0, 0, 4, 1] = 50.0  # row 4 of 6, column 1 of 8
    maps[0, 1, 0, 7] = 50.0
    x0, x1, y0, y1, s0, s1 = SpatialSoftmax()(maps)[0].tolist()
    assert x0 == pytest.approx(2 * 1.5 / 8 - 1, abs=1e-6) and y0 == pytest.approx(2 * 4.5 / 6 - 1, abs=1e-6)
    assert x1 == pytest.approx(2 * 7.5 / 8 - 1, abs=1e-6) and y1 == pytest.approx(2 * 0.5 / 6 - 1, abs=1e-6)
    assert s0 == pytest.approx(50.0 - math.log(48), abs=1e-4) and s1 == pytest.approx(s0)
    uniform = SpatialSoftmax()(torch.zeros(1, 1, 6, 8))[0]
    torch.testing.assert_close(uniform, torch.tensor([0.0, 0.0, 0.0]))  # log of the mean of exp(0)
    default = VisionEncoder(3, 16)  # the average pooling the DNN-CPG's checkpoints hold, same parameter names
    assert [k for k in default.state_dict()] == ["net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias",
                                                 "net.4.weight", "net.4.bias", "net.8.weight", "net.8.bias"]
    assert VisionEncoder(3, 16, pooling="spatial_softmax")(torch.rand(2, 5, 3, 48, 64)).shape == (2, 5, 16)
    with pytest.raises(ValueError, match="pooling"):
        VisionEncoder(3, 16, pooling="max")


def _segmentation(cameras: HeadCameras, geom: str) -> tuple[int, float, float]:
    """(pixel count, mean column in [-1, 1], mean row in [0, 1]) of ``geom`` in robot 0's segmentation image."""
    model = cameras.base.robots[0].physics.model.ptr
    renderer = mujoco.Renderer(model, *cameras.size)
    renderer.enable_segmentation_rendering()
    renderer.update_scene(cameras._data[0], camera="head", scene_option=cameras._option)  # what it renders
    seg = renderer.render()
    renderer.close()
    mask = (seg[..., 0] == model.geom(geom).id) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    rows, cols = np.nonzero(mask)
    h, w = mask.shape
    if not len(rows):
        return 0, math.nan, math.nan
    return len(rows), float(((cols + 0.5) / w * 2 - 1).mean()), float(((rows + 0.5) / h).mean())


def test_the_cameras_projection_of_the_ball_matches_the_renderers_segmentation():
    """HeadCameras.project (pinhole model + ray cast) against MuJoCo's segmentation image of the same view."""
    env = make_env("search", num_envs=1, seed=3)
    env.reset()
    model = env.base_env.robots[0].physics.model.ptr
    cameras = HeadCameras(env)
    zero = env.reset().set("action", torch.zeros(1, *env.action_spec.shape[1:]))
    cases = [((1.0, 0.0), {}), ((0.8, 0.3), {}), ((1.2, -0.4), {}), ((0.5, 0.1), {}),
             ((-1.0, 0.2), {}),  # behind
             ((1.4, 0.0), {"box_3": (0.7, 0.0, 0.0)})]  # hidden by a 0.24 m box half way
    for target, placed in cases:
        apply_layout(model, _layout(target, **placed))
        env.step(zero.clone())  # the batch's state with the moved bodies
        cameras.render()
        visible, column, row, depth = cameras.project("object")[0]
        count, seg_column, seg_row = _segmentation(cameras, "object")
        assert bool(visible) == (count > 0), (target, placed, count)
        if count:
            assert abs(column - seg_column) < 2.0 / 64 and abs(row - seg_row) < 1.0 / 48  # within a pixel
            assert 0.0 < depth < math.hypot(*target)  # along the optical axis, from 6.4 cm ahead of the base
    cameras.close()


def test_the_search_prior_homes_on_a_sighting_scans_and_then_wanders():
    vision = torch.zeros(5, HISTORY, 3)
    unseen = torch.tensor([0.0, 1.0, SCAN_TIME + 1.0, SCAN_TIME + 1.0, SCAN_TIME + WANDER_WALK + 0.5])
    reading = torch.tensor([4.0, 4.0, 4.0, 0.2, 4.0])
    vision[0, -1] = torch.tensor([0.9, 0.4, 1.0])  # seen now 0.4 rad to the left
    vision[1, -3] = torch.tensor([0.9, 0.0, LOST_CLOSE - 0.2])  # seen close up 0.4 s ago: lost at the bottom
    pre = search_prior(vision, unseen, reading)
    command = command_from_action(torch.tanh(pre), LOW, HIGH)
    assert command[0, 0] > 0.05 and command[0, 1] > 0.2  # walk and turn toward the ball
    assert command[1, 0] > 0.09 and abs(command[1, 1]) < 1e-6  # straight on over it
    assert command[2, 0] > 0.09 and abs(command[2, 1]) < 1e-6  # a revolution without it: walk elsewhere
    for k in (3, 4):  # an obstacle ahead / the wander's turn: turn in place
        assert command[k, 0] < 0.001 and command[k, 1] > 0.49
    vision[1, -3, 2] = LOST_CLOSE + 0.5  # the last sighting was far: scan again
    assert command_from_action(torch.tanh(search_prior(vision, unseen, reading)), LOW, HIGH)[1, 0] < 0.001


def test_the_learned_search_sees_what_the_search_env_shows_its_actor(core):
    """The evaluation's per-control-step module and the training env give the actor the same observations (the
    same frames, detector outputs, histories), so the same actor issues the same commands."""
    torch.manual_seed(1)
    detector = ObjectDetector(8).eval()
    actor = make_search_actor([16], prior=False)  # every input counts
    env = SearchEnv(DNNCPGActor(core), detector, num_envs=2, seed=21)
    td = env.reset()
    trained = []
    with torch.no_grad():
        for _ in range(3):
            td = actor(td)
            trained.append(command_from_action(td["action"], LOW, HIGH))
            td = env.step(td)["next"]
    locomotion = DNNCPGActor(core)
    inner = make_env("search", num_envs=2, seed=21)
    inner.append_transform(locomotion.make_tensordict_primer())
    cameras = HeadCameras(inner)
    meta = {"hold_steps": 10, "command_low": LOW, "command_high": HIGH}
    behaviour = LearnedSearchBehaviour(2, actor, meta, detector)
    td = inner.reset()
    issued = []
    with torch.no_grad():
        for step in range(30):
            if step % 10 == 0:
                td.set("pixels", cameras.render())
            td = locomotion(behaviour(td))
            if step % 10 == 0:
                issued.append(td["command"].clone())
            td = inner.step_and_maybe_reset(td)[1]
    for a, b in zip(trained, issued, strict=True):
        torch.testing.assert_close(a, b)
    env.close()


def test_search_env_rewards_progress_to_the_ball_and_shows_the_critic_its_visibility(core):
    env = SearchEnv(DNNCPGActor(core), None, num_envs=2, seed=4)
    td = env.reset()
    base = env.inner.base_env
    target = np.stack([robot.task.target for robot in base.robots])

    def distance() -> np.ndarray:
        qpos = base.batch.qpos
        return body_frame_beacon(qpos[:, 0:3], qpos[:, 3:7], target)[:, 2]

    before = distance()
    td.set("action", torch.tensor([[1.0, 0.0], [1.0, 1.0]]))
    nxt = env.step(td)["next"]
    np.testing.assert_allclose(nxt["reward_terms", "progress"][:, 0].numpy(), 10.0 * (before - distance()),
                               atol=1e-5)
    np.testing.assert_allclose(nxt["object_privileged"][:, 3].numpy(), env.cameras.project("object")[:, 0])
    assert nxt["pixels"].dtype == torch.uint8 and nxt["pixels"].shape == (2, 48, 64, 3)
    assert "vision_history" not in nxt.keys()  # no detector: the frames-collecting env
    with pytest.raises(ValueError, match="multiple of hold_steps"):
        SearchEnv(DNNCPGActor(core), None, time_limit=1.01)
    env.close()


@pytest.mark.slow
def test_the_detector_learns_the_balls_bearing_from_rendered_frames():
    """Frames of the ball at known places in front of a standing robot, labelled by MuJoCo's geometry (the
    projection's visibility, the heading-frame bearing and distance): after a short fit the detector reads the
    bearing of held-out frames to a few degrees."""
    env = make_env("search", num_envs=8, seed=7)
    env.reset()
    cameras = HeadCameras(env)
    models = [robot.physics.model.ptr for robot in env.base_env.robots]
    random = np.random.RandomState(0)
    zero = env.reset().set("action", torch.zeros(8, *env.action_spec.shape[1:]))
    pixels, labels = [], []
    for _ in range(56):
        bearing = random.uniform(-0.8, 0.8, size=8)  # some outside the +-32 deg view
        distance = random.uniform(0.4, 2.0, size=8)
        targets = np.stack((distance * np.cos(bearing), distance * np.sin(bearing)), axis=1)
        for model, target in zip(models, targets, strict=True):
            apply_layout(model, _layout(target))
        env.step(zero.clone())
        pixels.append(cameras.render())
        qpos = env.base_env.batch.qpos  # the ball seen from where the base stands now
        truth = torch.as_tensor(body_frame_beacon(qpos[:, 0:3], qpos[:, 3:7], targets), dtype=torch.float32)
        visible = torch.as_tensor(cameras.project("object")[:, 0], dtype=torch.float32)
        labels.append(torch.stack((visible, torch.atan2(truth[:, 1], truth[:, 0]), truth[:, 2]), dim=-1))
    cameras.close()
    pixels, labels = torch.cat(pixels), torch.cat(labels)
    torch.manual_seed(0)
    detector, history = train_detector(pixels[:384], labels[:384], epochs=60, batch_size=16, lr=2e-3, seed=0,
                                       embedding=16)
    assert history[-1]["bce"] < history[0]["bce"]
    held = detector_metrics(detector, pixels[384:], labels[384:])
    assert held["accuracy"] >= 0.85 and held["bearing_mae_deg"] < 6.0, held


def test_the_combined_controller_takes_a_search_layer_that_reports_sightings(core):
    from meped_rl.behaviours.env import BehaviourEnv
    from meped_rl.behaviours.policy import make_behaviour_actor

    obstacle = make_behaviour_actor(BehaviourEnv("obstacles", DNNCPGActor(core)).observation_spec)
    meta = {"hold_steps": 10, "command_low": LOW, "command_high": HIGH}
    search = LearnedSearchBehaviour(2, make_search_actor(), meta, ObjectDetector(8).eval())
    combined = SubsumptionSearch(2, obstacle, meta, search=search)
    assert combined.search is search
    with pytest.raises(ValueError, match="search layer"):
        SubsumptionSearch(3, obstacle, meta, search=search)


TINY = ["run=t", "env.num_envs=2", "env.seconds=1.0", "detector.robots=2", "detector.steps=6",
        "detector.validation_steps=3", "detector.episode_seconds=1.0", "detector.epochs=1", "detector.batch_size=4",
        "detector.embedding=4", "actor.hidden=[8]", "critic.mlp_hidden=[8]", "collector.total_frames=20",
        "collector.warmup_frames=10", "optim.batch_size=8", "optim.utd_ratio=0.1", "optim.critic_warmup_updates=1",
        "replay_buffer.size=200", "logger.eval_every=1", "logger.eval_episodes=1", "logger.progress=false"]


def test_a_stopped_and_resumed_search_training_is_the_uninterrupted_one(tmp_path, capsys, core):
    """4 iterations straight, or 2 then a resume to 4 (with the detector the first part trained): the same rows,
    weights, optimisers and replay buffer."""
    locomotion = export_actor(tmp_path / "loco.pt", DNNCPGActor(core))
    recipe = load_recipe("train_search")
    args = ["--out", str(tmp_path), *TINY, "logger.eval_every=2", f"locomotion.checkpoint={locomotion}"]
    assert recipe.main([*args, "run=full", "collector.total_frames=40"]) == 0
    assert recipe.main([*args, "run=split", "collector.total_frames=20"]) == 0
    detector = (tmp_path / "split" / "behaviour" / "search" / "detector.pt").read_bytes()
    assert recipe.main([*args, "run=split", "collector.total_frames=40", "resume=true"]) == 0
    assert "resumed from" in capsys.readouterr().out
    full, split = (tmp_path / run / "behaviour" / "search" for run in ("full", "split"))
    assert (split / "detector.pt").read_bytes() == detector  # not trained again
    assert_same_run(full, split, ("search_best.pt", "search_final.pt"))


@pytest.mark.slow
def test_tiny_search_training_writes_a_behaviour_the_evaluation_runs(tmp_path, capsys, core):
    locomotion = export_actor(tmp_path / "loco.pt", DNNCPGActor(core))
    recipe = load_recipe("train_search")
    assert recipe.main(["--out", str(tmp_path), *TINY, f"locomotion.checkpoint={locomotion}"]) == 0
    out = tmp_path / "t" / "behaviour" / "search"
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["status"] == "done" and summary["updates"] > 0
    assert json.loads((out / "detector.json").read_text())["validation"]["frames"] == 6
    actor, meta = load_search(out / "search_best.pt")
    assert meta["locomotion"] == str(locomotion) and meta["detector"] == str(out / "detector.pt")
    assert recipe.main(["--out", str(tmp_path), "seed=999999999"]) == 2  # would leave the training seeds
    evaluate = load_recipe("evaluate_behaviours")
    args = ["--out", str(tmp_path), "run=e", "episodes=2", "seconds=1.0", "plot_episodes=1", "behaviours=[search]",
            "strip_every=0.4", "baselines=false", f"learned_search={out / 'search_best.pt'}"]
    capsys.readouterr()
    assert evaluate.main(args) == 0
    summaries = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(summaries) == {"search_learned", "search_prior"}
    assert (tmp_path / "e" / "behaviours" / "search_learned_camera.png").is_file()
    assert evaluate.main([*args[:-1], f"learned_search={tmp_path / 'missing.pt'}"]) == 2
    assert "no search behaviour checkpoint" in capsys.readouterr().err


@pytest.mark.parametrize(("edit", "message"), [
    (lambda p: p["config"].pop("embedding"), "lacks the 'embedding' entry"),
    (lambda p: p["config"].update(embedding=4.0), "entry 'embedding' must be an int, got float"),
    (lambda p: p["config"].update(embedding=10**9), r"entry 'embedding' must be in \[1, 4096\]"),
    (lambda p: p.update(metrics=[]), "entry 'metrics' must be a dict, got list"),
    (lambda p: p.pop("state_dict"), "lacks the 'state_dict' entry"),
    (lambda p: p["config"].update(embedding=8), "state_dict does not fit the model: .*size mismatch"),
    (lambda p: p["state_dict"]["head.1.weight"].fill_(float("inf")), r"state_dict\['head.1.weight'\] holds NaN or inf"),
])
def test_a_broken_detector_checkpoint_is_a_value_error_naming_the_file_and_the_entry(tmp_path, edit, message):
    path = save_detector(tmp_path / "detector.pt", ObjectDetector(4))
    load_detector(path)
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    with pytest.raises(ValueError, match=f"detector.pt'.*{message}"):
        load_detector(path)


@pytest.mark.parametrize(("edit", "message"), [
    (lambda p: p.pop("detector"), "lacks the 'detector' entry"),
    (lambda p: p.update(detector=3), "entry 'detector' must be a str, got int"),
    (lambda p: p["config"].update(prior="yes"), "entry 'prior' must be a bool, got str"),
    (lambda p: p.update(keys=None), "entry 'keys' must be a list, got NoneType"),
    (lambda p: p["config"].update(hidden=[0]), r"entry 'hidden' must list 1 to 64 widths in \[1, 4096\], got \[0\]"),
    (lambda p: p.pop("hold_steps"), "lacks the 'hold_steps' entry"),
    (lambda p: p.update(command_low=(0.0, -0.5)), "entry 'command_low' must be a list, got tuple"),
    (lambda p: p["config"].update(hidden=[16]), "state_dict does not fit the model: .*size mismatch"),
    (lambda p: p["state_dict"]["net.0.weight"].fill_(float("nan")), r"state_dict\['net.0.weight'\] holds NaN or inf"),
])
def test_a_broken_search_checkpoint_is_a_value_error_naming_the_file_and_the_entry(tmp_path, edit, message):
    path = save_search(tmp_path / "search.pt", make_search_actor([8]), "detector.pt", 10, LOW, HIGH, "loco.pt")
    actor, meta = load_search(path)
    assert meta["detector"] == "detector.pt" and meta["hold_steps"] == 10 and meta["command_low"] == [0.0, -0.5]
    payload = torch.load(path, weights_only=True)
    edit(payload)
    torch.save(payload, path)
    with pytest.raises(ValueError, match=f"search.pt'.*{message}"):
        load_search(path)


def test_search_checkpoints_are_not_saved_through_a_symlink(tmp_path):
    victim = tmp_path / "victim.pt"
    victim.write_bytes(b"keep")
    for name, save in (("detector", lambda p: save_detector(p, ObjectDetector(4))),
                       ("search", lambda p: save_search(p, make_search_actor([8]), "d.pt", 10, LOW, HIGH, "l.pt"))):
        (tmp_path / f"{name}.pt").symlink_to(victim)
        with pytest.raises(ValueError, match=f"{name}.pt' is a symlink"):
            save(tmp_path / f"{name}.pt")
    assert victim.read_bytes() == b"keep"
