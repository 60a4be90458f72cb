"""The head camera of a batch of MePed robots, rendered at the behaviour rate (OV7670-like).

**[choose]** 64 x 48 pixels (:data:`CAMERA_SIZE`, height x width 48 x 64), rendered only when a behaviour
reads it (5 Hz for the scripted baselines, below the OV7670's 15 frames/s at this size), with MuJoCo's
shadows and reflections off and **no multisampling** (``vis.quality.offsamples = 0`` for the renderer's
context): on a software GL (this project's 2-core machine, EGL on Mesa) a frame then takes about 13 ms,
against 25 ms with the model's 4x multisampling and 150-200 ms with shadows (dm-control's default
``physics.render``); a low-resolution sensor sees neither shadows nor reflections reliably, and an
OV7670 does not antialias. ``benchmarks/camera_throughput.py`` measures it.

**No markers are drawn**: neither the range finders' rays (``mjVIS_RANGEFINDER``) nor sites
(``MjvOption.sitegroup`` all off). The five range-finder rays start 2 mm in front of the head camera, and
MuJoCo's default option drew them as yellow bars over the lower middle third of the view (a ball straight
ahead beyond ~0.5 m was hidden) -- a camera on the robot sees the world, not the simulator's markers.
One ``mujoco.Renderer`` serves every robot: the arena models share their structure and assets, and
the scene is built from each robot's own ``MjData`` (copied out of the env's ``mujoco.batch.Batch``) and its
own geom colours (an arena family colours its distractors in its robots' models; the renderer keeps a copy of
the first robot's model and takes each robot's ``geom_rgba`` into it).

:meth:`HeadCameras.project` tells, for the state of the last :meth:`~HeadCameras.render`, where a geom's
centre falls in each robot's image (the pinhole model of MuJoCo's camera: ``cam_xpos``, ``cam_xmat``,
``cam_fovy``) and whether the camera sees it (inside the image, in front of the camera, and the first
thing ``mj_ray`` meets along the line of sight): the search's privileged visibility label (a critic's
input, the perception's training target), checked against the renderer's own segmentation image in the
tests.
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np
import torch
from torchrl.envs import EnvBase, TransformedEnv

CAMERA_SIZE = (48, 64)  # (height, width)
CAMERA_NAME = "head"


class HeadCameras:
    """``render(env) -> uint8 [B, H, W, 3]``: every robot's head camera view of a ``MePedEnv``."""

    def __init__(self, env: EnvBase, size: tuple[int, int] = CAMERA_SIZE) -> None:
        self.base = env.base_env if isinstance(env, TransformedEnv) else env
        model = copy.copy(self.base.robots[0].physics.model.ptr)  # the renderer's own: each robot's colours
        self._models = [robot.physics.model.ptr for robot in self.base.robots]
        self.size = (int(size[0]), int(size[1]))
        model.vis.quality.offsamples = 0  # read when the renderer's GL context is made (module docstring)
        self.renderer = mujoco.Renderer(model, *self.size)
        self._rgba = model.geom_rgba
        self._data = [mujoco.MjData(robot.physics.model.ptr) for robot in self.base.robots]
        self._option = mujoco.MjvOption()
        self._option.sitegroup[:] = 0  # no markers (module docstring)
        self._option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = 0

    def render(self) -> torch.Tensor:
        frames = []
        for i, data in enumerate(self._data):
            self.base.batch.get_data(i, data)
            self._rgba[:] = self._models[i].geom_rgba
            self.renderer.update_scene(data, camera=CAMERA_NAME, scene_option=self._option)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            frames.append(self.renderer.render())
        return torch.from_numpy(np.stack(frames))

    def project(self, geom: str = "object") -> np.ndarray:
        """``[B, 4]`` per robot at the last render: ``[visible, column, row, depth]`` of ``geom``'s centre:
        column ``-1`` .. ``1`` (left .. right edge), row ``0`` .. ``1`` (top .. bottom), depth (m) along the
        optical axis; ``visible`` is 1 where the centre lies in the image in front of the camera and no other
        geom (the robot's own head body excepted) cuts the line of sight to it, else 0."""
        model = self.base.robots[0].physics.model.ptr
        camera = model.camera(CAMERA_NAME)
        geom_id = model.geom(geom).id
        height, width = self.size
        focal = 0.5 * height / np.tan(np.radians(float(camera.fovy[0])) / 2.0)  # pixels
        out = np.zeros((len(self._data), 4))
        hit = np.zeros(1, dtype=np.int32)
        for i, data in enumerate(self._data):
            origin = data.cam_xpos[camera.id].copy()
            frame = data.cam_xmat[camera.id].reshape(3, 3)  # columns: camera x (right), y (up), z (backward)
            target = data.geom_xpos[geom_id]
            local = frame.T @ (target - origin)
            depth = -local[2]
            if depth <= 1e-6:
                out[i, 3] = depth
                continue
            u = width / 2.0 + focal * local[0] / depth  # pixels from the left edge
            v = height / 2.0 - focal * local[1] / depth  # pixels from the top edge
            out[i, 1:] = (2.0 * u / width - 1.0, v / height, depth)
            inside = 0.0 <= u < width and 0.0 <= v < height
            if inside:
                mujoco.mj_ray(model, data, origin, target - origin, None, 1, int(camera.bodyid[0]), hit)
                out[i, 0] = float(hit[0] == geom_id)
        return out

    def close(self) -> None:
        self.renderer.close()
