"""The head camera's cost against the physics: what a camera frame costs the ``search``
training.

Prints one JSON line: for a batch of ``--robots`` robots of the ``search`` arena, rendered frames/s of
``meped_rl.behaviours.camera.HeadCameras`` at 48x64 (every robot's view, as the search renders it at each
behaviour step) and, in the same run, control steps/s of the same batched env (robot-steps: batch size x
batched steps, holding the zero pose), and their ratio ``frames_per_control_step`` (frames the camera makes
in the time the physics makes one robot's control step) -- with the ratio at the search's 5 Hz (a frame
every 10 control steps, ``render_share_at_5_hz``: the fraction of a behaviour step spent rendering, the
locomotion network's forward pass not counted). Also the same camera with the model's 4x multisampling
(``msaa_frames_per_s``: what HeadCameras turned off) and the machine's load average before and after.

Each figure is the best of ``--repeats`` windows that alternate between the three, so other processes on
the machine bias no side of a ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import torch

import meped_rl.behaviours  # noqa: F401 -- first: headless EGL rendering before mujoco is imported
from meped_rl.behaviours.camera import CAMERA_NAME, CAMERA_SIZE, HeadCameras
from meped_rl.envs import make_env


def physics_window(env) -> Callable[[float], tuple[int, float]]:
    td = env.reset()
    action = torch.zeros(env.action_spec.shape)
    batch = td.batch_size.numel()

    def run(seconds: float) -> tuple[int, float]:
        nonlocal td
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            td = env.step_and_maybe_reset(td.set("action", action))[1]
            n += batch
        return n, time.perf_counter() - start

    return run


def camera_window(cameras: HeadCameras, robots: int) -> Callable[[float], tuple[int, float]]:
    def run(seconds: float) -> tuple[int, float]:
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            cameras.render()
            n += robots
        return n, time.perf_counter() - start

    return run


def msaa_window(env, robots: int) -> Callable[[float], tuple[int, float]]:
    """The same views through a renderer made with the model's own multisampling (offsamples 4)."""
    import mujoco

    base = env.base_env
    model = base.robots[0].physics.model.ptr
    renderer = mujoco.Renderer(model, *CAMERA_SIZE)
    data = [mujoco.MjData(robot.physics.model.ptr) for robot in base.robots]
    option = mujoco.MjvOption()
    option.sitegroup[:] = 0
    option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = 0

    def run(seconds: float) -> tuple[int, float]:
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            for i, d in enumerate(data):
                base.batch.get_data(i, d)
                renderer.update_scene(d, camera=CAMERA_NAME, scene_option=option)
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
                renderer.render()
            n += robots
        return n, time.perf_counter() - start

    return run


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=2.0, help="length of one measuring window")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.robots < 1 or args.seconds <= 0 or args.repeats < 1:
        parser.error("--robots and --repeats must be >= 1 and --seconds > 0")
    torch.set_num_threads(1)
    load_before = os.getloadavg()
    env = make_env("search", num_envs=args.robots, seed=0, threads=1)
    cameras = HeadCameras(env)
    runs = [physics_window(env), camera_window(cameras, args.robots), msaa_window(env, args.robots)]
    best = [0.0] * len(runs)
    for _ in range(args.repeats):
        for k, run in enumerate(runs):
            count, wall = run(args.seconds)
            best[k] = max(best[k], count / wall)
    physics, frames, msaa = best
    per_step = frames / physics
    print(json.dumps({
        "robots": args.robots, "size": list(CAMERA_SIZE), "control_steps_per_s": physics, "frames_per_s": frames,
        "frame_ms": 1e3 / frames, "frames_per_control_step": per_step,
        "render_share_at_5_hz": (1.0 / frames) / (1.0 / frames + 10.0 / physics),
        "msaa_frames_per_s": msaa, "load_before": load_before, "load_after": os.getloadavg()}))
    cameras.close()
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
