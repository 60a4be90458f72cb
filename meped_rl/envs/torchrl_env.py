"""TorchRL environments over the MePed dm-control tasks.

- ``num_envs == 1``: TorchRL's own ``DMControlWrapper`` around ``load(...)``.
- ``num_envs > 1``: ``MePedBatchEnv``, one ``EnvBase`` stepping ``num_envs`` dm-control environments in
  one call, so TorchRL's per-step overhead (spec checks, tensordict building, transforms) is paid once
  per batch instead of once per robot. It has the same keys, specs and seeding semantics as the
  wrapper (environment ``i`` is seeded with ``seed + i``), and runs in TorchRL's ``ParallelEnv`` to use
  several cores.

Both come back inside ``TransformedEnv(..., Compose(DoubleToFloat(), InitTracker(), StepCounter()))``
(the batch env emits float32 itself and skips ``DoubleToFloat``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from dm_env import StepType
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import (
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.libs.dm_control import DMControlWrapper

from meped_rl.envs.suite import MePedEnvironment, load
from meped_rl.envs.tasks import OBSERVATION_LAYOUT, split_observation

DEFAULT_PIXELS_SIZE = (64, 64)  # (height, width) of the onboard camera image when asked for


class MePedBatchEnv(EnvBase):
    """``num_envs`` MePed dm-control environments stepped together as one batched TorchRL env.

    Actions are float32 like the wrapper's after ``DoubleToFloat`` (the physics reads them as float64).
    Done environments must be reset (TorchRL's collectors and ``rollout`` do it through ``_reset``
    masks) before they are stepped again. Each task writes its observation as one flat vector; the batch
    stacks them, converts to float32 once and hands out the keys as views, so the per-robot cost stays a
    small fraction of the physics (``benchmarks/env_throughput.py``). Observations and rewards are float32
    (what ``DoubleToFloat`` makes of the wrapper's float64).
    """

    def __init__(self, task: str = "walk", variant: str = "simplified", num_envs: int = 2,
                 from_pixels: bool = False, pixels_size: tuple[int, int] = DEFAULT_PIXELS_SIZE,
                 time_limit: float | None = None, **task_kwargs: Any) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        super().__init__(batch_size=torch.Size([num_envs]))
        extra = {} if time_limit is None else {"time_limit": time_limit}
        self.envs: list[MePedEnvironment] = [load(task, variant, **extra, **task_kwargs) for _ in range(num_envs)]
        self.from_pixels = from_pixels
        self.pixels_size = tuple(pixels_size)
        self._done = np.zeros(num_envs, dtype=bool)
        self._make_specs()

    # ---- specs ----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n = self.batch_size[0]
        obs = {key: Unbounded(shape=(n, *shape), dtype=torch.float32) for key, shape in OBSERVATION_LAYOUT}
        if self.from_pixels:
            obs["pixels"] = Bounded(0, 255, shape=(n, *self.pixels_size, 3), dtype=torch.uint8)
        self.observation_spec = Composite(obs, shape=(n,))
        a = self.envs[0].action_spec()
        self.action_spec = Bounded(
            low=torch.as_tensor(np.broadcast_to(a.minimum, (n, *a.shape)).copy()),
            high=torch.as_tensor(np.broadcast_to(a.maximum, (n, *a.shape)).copy()),
            shape=(n, *a.shape), dtype=torch.float32,
        )
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        done = Categorical(n=2, shape=(n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=(n,))

    # ---- helpers --------------------------------------------------------------------------------
    def _observation_td(self) -> dict[str, torch.Tensor]:
        vectors = np.stack([env.task.last_vector for env in self.envs]).astype(np.float32)
        out = dict(split_observation(torch.from_numpy(vectors)))
        if self.from_pixels:
            h, w = self.pixels_size
            frames = [env.physics.render(height=h, width=w, camera_id="head") for env in self.envs]
            out["pixels"] = torch.from_numpy(np.stack(frames))
        return out

    # ---- EnvBase API ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        which = np.ones(n, dtype=bool) if mask is None else mask.reshape(n).cpu().numpy()
        for i in np.flatnonzero(which):
            self.envs[i].reset()
            self._done[i] = False
        out = self._observation_td()
        done = torch.from_numpy(self._done.copy()).unsqueeze(-1)
        out.update(done=done, terminated=done.clone(), truncated=torch.zeros_like(done))
        return TensorDict(out, batch_size=self.batch_size)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").detach().cpu().numpy()
        n = self.batch_size[0]
        rewards = np.zeros((n, 1), dtype=np.float32)
        terminated = np.zeros((n, 1), dtype=bool)
        truncated = np.zeros((n, 1), dtype=bool)
        for i, env in enumerate(self.envs):
            step_type, rewards[i, 0], discount, _ = env.step_vector(actions[i])
            if step_type == StepType.LAST:
                self._done[i] = True
                if discount == 1.0:
                    truncated[i, 0] = True
                else:
                    terminated[i, 0] = True
        out = self._observation_td()
        out["reward"] = torch.from_numpy(rewards)
        out["terminated"] = torch.from_numpy(terminated)
        out["truncated"] = torch.from_numpy(truncated)
        out["done"] = torch.from_numpy(terminated | truncated)
        return TensorDict(out, batch_size=self.batch_size)

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        for i, env in enumerate(self.envs):
            env.task._random = np.random.RandomState(seed + i)
        self.reset()  # as DMControlWrapper does, so both envs draw the same episodes from a seed


def _base_env(task: str, variant: str, seed: int, num_envs: int, from_pixels: bool,
              pixels_size: tuple[int, int], time_limit: float | None, task_kwargs: dict) -> EnvBase:
    if num_envs > 1:
        return MePedBatchEnv(task, variant, num_envs, from_pixels, pixels_size, time_limit, **task_kwargs)
    extra = {} if time_limit is None else {"time_limit": time_limit}
    dm_env_ = load(task, variant, random=seed, **extra, **task_kwargs)
    h, w = pixels_size
    return DMControlWrapper(
        dm_env_, from_pixels=from_pixels, pixels_only=False,
        render_kwargs={"camera_id": "head", "height": h, "width": w}, camera_id="head",
    )


def make_env(task: str = "walk", variant: str = "simplified", seed: int = 0, num_envs: int = 1,
             from_pixels: bool = False, pixels_size: tuple[int, int] = DEFAULT_PIXELS_SIZE,
             time_limit: float | None = None, reward: str = "task", reward_weights: dict | None = None,
             **task_kwargs: Any) -> TransformedEnv:
    """A TorchRL env of the MePed ``task`` (``walk``/``rough``) and ``variant``.

    ``reward="task"`` keeps the task's own [0, 1] tracking reward; ``reward="locomotion"`` replaces it by
    the composed ZMP-stability / cost-of-transport / velocity-tracking reward of ``meped_rl.rewards``
    (weights from ``reward_weights``). ``task_kwargs`` go to the task config (``command``,
    ``termination``, ``randomization``, ``init_joint_noise``, ``roughness``).
    """
    if reward not in ("task", "locomotion"):
        raise ValueError(f"unknown reward {reward!r}; valid rewards: task, locomotion")
    base = _base_env(task, variant, seed, num_envs, from_pixels, pixels_size, time_limit, task_kwargs)
    transforms: list[Transform] = [InitTracker(), StepCounter()]
    if not isinstance(base, MePedBatchEnv):  # the batch env is float32 already
        transforms.insert(0, DoubleToFloat())
    if reward == "locomotion":
        from meped_rl.rewards import make_reward_transform

        transforms.append(make_reward_transform("locomotion", variant=variant, weights=reward_weights))
    env = TransformedEnv(base, Compose(*transforms))
    env.set_seed(seed)
    return env


def get_physics(env: EnvBase, index: int = 0):
    """The dm-control physics of robot ``index`` inside an env built by ``make_env`` (for rendering)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    count = len(base.envs) if isinstance(base, MePedBatchEnv) else 1
    if not 0 <= index < count:
        raise IndexError(f"robot index {index} out of range for an env of {count} robot(s)")
    if isinstance(base, MePedBatchEnv):
        return base.envs[index].physics
    return base._env.physics
