"""Rewards over the gait-averaged velocity: tracking (``MeanVelocityReward``) and cost of transport
(``GaitCostOfTransport``), TorchRL transforms appended after :func:`make_reward_transform`'s terms.

The MePed's base velocity swings by about ±0.1 m/s within each gait cycle around a 0.1 m/s mean, so
terms on the *instant* velocity (``VelocityTrackingReward``, the task's tolerance reward, the energy
term's speed) carry almost no information about the speed a gait achieves; these two read an
exponential average over about one gait period instead. The DDPG recipe (``recipes/train_ddpg.py``)
adds them through its ``env.reward_weights.mean_velocity`` / ``gait_cot`` weights.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from meped_rl.envs.suite import CONTROL_TIMESTEP

MEAN_VELOCITY_KEY = "mean_velocity"


class MeanVelocityReward(Transform):
    """Tracking of the gait-averaged base velocity: ``reward += weight * exp(-d^2 / sigma^2)``,
    ``d = max(|v_bar - v_d| - band |v_d|, 0)`` (1 within ``band`` of the command, a Gaussian outside, as
    dm-control's ``tolerance``; ``band = 0``: a plain Gaussian).

    **[choose]** The locomotion reward's tracking terms read the *instant* base velocity, which swings by
    about ±0.1 m/s within each MePed gait cycle around a 0.1 m/s mean: ``velocity`` (sigma 0.025 m/s) is
    ~0 for any gait, and the task's tolerance reward scores a slow gait as well as the commanded one.
    Neither tells DDPG the mean speed. This term does: v_bar is an exponential average of the world
    horizontal base velocity with time constant ``time_constant`` (0.6 s, a gait period: the in-cycle
    swing is damped ~5x), v_d the command's desired velocity turned into the world by the base's yaw.
    v_bar is an observation (``mean_velocity``, 3, zero at reset), so the critic's state stays Markov.
    The term is logged under ``("reward_terms", "mean_velocity")``.
    """

    def __init__(self, weight: float = 1.0, sigma: float = 0.02, time_constant: float = 0.6,
                 dt: float = CONTROL_TIMESTEP, band: float = 0.0):
        super().__init__(in_keys=[], out_keys=[])
        if not (sigma > 0 and time_constant > 0 and dt > 0 and band >= 0):
            raise ValueError(f"sigma, time_constant and dt must be > 0 and band >= 0, got {sigma}, {time_constant}, "
                             f"{dt}, {band}")
        self.weight, self.sigma, self.band = float(weight), float(sigma), float(band)
        self.alpha = 1.0 - math.exp(-dt / time_constant)

    @staticmethod
    def desired_world(command: torch.Tensor, base_quat: torch.Tensor) -> torch.Tensor:
        """The command's body-frame desired velocity (entries 2:4) turned by the base yaw, world ``[..., 3]``."""
        w, x, y, z = base_quat.unbind(-1)
        yaw = torch.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))
        c, s = torch.cos(yaw), torch.sin(yaw)
        vx, vy = command[..., 2], command[..., 3]
        return torch.stack((c * vx - s * vy, s * vx + c * vy, torch.zeros_like(vx)), -1)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        velocity = next_tensordict.get("base_lin_vel").float() * torch.tensor([1.0, 1.0, 0.0])
        prev = tensordict.get(MEAN_VELOCITY_KEY, None)
        prev = torch.zeros_like(velocity) if prev is None else prev
        mean = prev + self.alpha * (velocity - prev)
        desired = self.desired_world(next_tensordict.get("command").float(), next_tensordict.get("base_quat").float())
        error = torch.linalg.vector_norm(mean - desired, dim=-1, keepdim=True)
        excess = (error - self.band * torch.linalg.vector_norm(desired, dim=-1, keepdim=True)).clamp_min(0.0)
        term = torch.exp(-(excess**2) / self.sigma**2)
        next_tensordict.set(MEAN_VELOCITY_KEY, mean)
        next_tensordict.set(("reward_terms", "mean_velocity"), term)
        reward = next_tensordict.get("reward")
        next_tensordict.set("reward", reward + (self.weight * term).to(reward.dtype).reshape(reward.shape))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        tensordict_reset.set(MEAN_VELOCITY_KEY, torch.zeros(*batch, 3))
        tensordict_reset.set(("reward_terms", "mean_velocity"), torch.zeros(*batch, 1))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        observation_spec[MEAN_VELOCITY_KEY] = Unbounded(shape=(*batch, 3), dtype=torch.float32)
        if ("reward_terms",) not in observation_spec.keys(True):
            observation_spec["reward_terms"] = Composite(shape=batch)
        observation_spec["reward_terms", "mean_velocity"] = Unbounded(shape=(*batch, 1), dtype=torch.float32)
        return observation_spec


class GaitCostOfTransport(Transform):
    """``reward += -weight * P / (m g max(v_bar_fwd, v_min))``: eq. 4.37 over the gait-averaged speed.

    **[choose]** The locomotion reward's energy term divides the servo power by the *instant* forward
    speed (clipped at 2 cm/s), which swings within each gait cycle, so it is noisy and pays for speed
    surges. Here the speed is v_bar (:class:`MeanVelocityReward`'s ``mean_velocity``, which must come
    first) along the commanded direction; P is the servo power of eq. 4.34–4.35
    (:func:`meped_rl.rewards.energy.servo_power`), m the robot's mass. Logged as
    ``("reward_terms", "gait_cot")`` (the COT itself, positive).
    """

    def __init__(self, weight: float, variant: str = "simplified", v_min: float = 0.02):
        super().__init__(in_keys=[], out_keys=[])
        from meped_rl.assets import total_mass

        self.weight, self.v_min = float(weight), float(v_min)
        self.mg = total_mass(variant) * 9.81

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        from meped_rl.rewards.energy import servo_power

        p_mech, p_elec = servo_power(next_tensordict.get("actuator_force").float(),
                                     next_tensordict.get("joint_vel").float())
        desired = MeanVelocityReward.desired_world(next_tensordict.get("command").float(),
                                                   next_tensordict.get("base_quat").float())
        direction = desired / torch.linalg.vector_norm(desired, dim=-1, keepdim=True).clamp_min(1e-9)
        speed = (next_tensordict.get(MEAN_VELOCITY_KEY) * direction).sum(-1)
        cot = ((p_mech + p_elec) / (self.mg * speed.clamp_min(self.v_min))).unsqueeze(-1)
        next_tensordict.set(("reward_terms", "gait_cot"), cot)
        reward = next_tensordict.get("reward")
        next_tensordict.set("reward", reward - (self.weight * cot).to(reward.dtype).reshape(reward.shape))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tensordict_reset.set(("reward_terms", "gait_cot"), torch.zeros(*tensordict_reset.batch_size, 1))
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        observation_spec["reward_terms", "gait_cot"] = Unbounded(shape=(*batch, 1), dtype=torch.float32)
        return observation_spec
