"""The head camera of a batch of MePed robots, rendered at the behaviour rate (issue 11: OV7670-like).

**[choose]** 64 x 48 pixels (:data:`CAMERA_SIZE`, height x width 48 x 64), rendered only when a behaviour
reads it (5 Hz for the scripted baselines, below the OV7670's 15 frames/s at this size), with MuJoCo's
shadows and reflections off: on a software GL (this project's 2-core machine, EGL on Mesa) a frame
then takes about 20 ms against 150 ms for dm-control's default ``physics.render`` of the same view,
and a low-resolution sensor sees neither reliably.
One ``mujoco.Renderer`` serves every robot: the arena models share their structure and assets, and
the scene is built from each robot's own ``MjData`` (copied out of the env's ``mujoco.batch.Batch``).
"""

from __future__ import annotations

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
        model = self.base.robots[0].physics.model.ptr
        self.size = (int(size[0]), int(size[1]))
        self.renderer = mujoco.Renderer(model, *self.size)
        self._data = [mujoco.MjData(robot.physics.model.ptr) for robot in self.base.robots]

    def render(self) -> torch.Tensor:
        frames = []
        for i, data in enumerate(self._data):
            self.base.batch.get_data(i, data)
            self.renderer.update_scene(data, camera=CAMERA_NAME)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            frames.append(self.renderer.render())
        return torch.from_numpy(np.stack(frames))

    def close(self) -> None:
        self.renderer.close()
