"""A small TorchRL env with the MePed's actor keys, for testing the DNN-CPG actor without MuJoCo.

Its "robot" is eight first-order joints that move halfway to the action each step; the command is
drawn at reset; episodes end (truncated) after ``max_steps``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase


class ToyMePedEnv(EnvBase):
    def __init__(self, max_steps: int = 7, seed: int = 0):
        super().__init__(batch_size=torch.Size([]))
        ranges = torch.tensor([[-0.7854, 0.7854], [-0.5236, 1.0472]] * 4)
        self.observation_spec = Composite(
            command=Unbounded(shape=(4,)),
            joint_pos=Unbounded(shape=(8,)),
            joint_pos_delta=Unbounded(shape=(8,)),
            orientation=Unbounded(shape=(4,)),
            angular_velocity=Unbounded(shape=(3,)),
            linear_acceleration=Unbounded(shape=(3,)),
            step_count=Unbounded(shape=(1,), dtype=torch.int64),
        )
        self.action_spec = Bounded(low=ranges[:, 0], high=ranges[:, 1], shape=(8,))
        self.reward_spec = Unbounded(shape=(1,))
        self.max_steps = max_steps
        self._set_seed(seed)

    def _obs(self, joint_pos, delta, command, count) -> TensorDict:
        return TensorDict(
            command=command,
            joint_pos=joint_pos,
            joint_pos_delta=delta,
            orientation=torch.tensor([1.0, 0.0, 0.0, 0.0]),
            angular_velocity=torch.zeros(3),
            linear_acceleration=torch.tensor([0.0, 0.0, 9.81]),
            step_count=count,
        )

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        speed = 0.01 + 0.09 * torch.rand((), generator=self.rng)
        command = torch.stack([torch.tensor(1.0), torch.tensor(0.0), speed, torch.tensor(0.0)])
        zeros = torch.zeros(8)
        out = self._obs(zeros, zeros, command, torch.zeros(1, dtype=torch.int64))
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        out.set("truncated", torch.zeros(1, dtype=torch.bool))
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        pos = tensordict["joint_pos"]
        new = pos + 0.5 * (tensordict["action"] - pos)
        count = tensordict["step_count"] + 1
        out = self._obs(new, new - pos, tensordict["command"], count)
        truncated = count >= self.max_steps
        out.set("reward", -(new**2).sum(-1, keepdim=True))
        out.set("done", truncated)
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        out.set("truncated", truncated)
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.rng = torch.Generator().manual_seed(0 if seed is None else int(seed))
