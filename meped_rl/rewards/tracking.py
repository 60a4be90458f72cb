"""Velocity tracking, instant and gait-averaged, and the cost of transport over the gait-averaged speed.

Pure, batched torch functions (any leading shape), run by the reward transform (compiled,
:mod:`meped_rl.rewards.step`).

The MePed's base velocity swings by about ±0.1 m/s within each gait cycle around a 0.1 m/s mean, and its
yaw rate by a few tenths of a rad/s, so a term on the *instant* velocity (:func:`velocity_tracking`,
σ = 0.025 m/s) is about 0 for any gait and does not tell DDPG the mean speed. **[choose]** The
gait-averaged terms read an exponential average, with a time constant of about one gait period
(:func:`mean_velocity_step`; the in-cycle swing is damped ~5× at 0.6 s), of the base's *planar twist in
its heading frame* (:func:`planar_twist`): ``[v_forward, v_left, ω_z]``. Averaging in the heading frame
keeps the mean of a steady turn steady (a world-frame average of the velocity vector lags the heading
by ω τ, which scored a 0.1 m/s walk turning at 0.4 rad/s 0.024 m/s off its command), and it is what
the command ``[v_forward, yaw_rate]`` is stated in. The average is reward state carried in the
tensordict (``mean_velocity``), so the critic may read it and its state stays Markov.
"""

from __future__ import annotations

import math

import torch

from meped_rl.kinematics.frames import world_to_heading


def velocity_tracking(velocity: torch.Tensor, desired: torch.Tensor, sigma: float | torch.Tensor) -> torch.Tensor:
    """exp(−‖v − v_d‖² / σ²) ``[...]`` over the horizontal components of ``[..., 3]`` velocities, in [0, 1]."""
    err = velocity[..., :2] - desired[..., :2]
    return torch.exp(-(err * err).sum(-1) / (sigma * sigma))


def yaw_rate_tracking(rate: torch.Tensor, desired: torch.Tensor, sigma: float | torch.Tensor) -> torch.Tensor:
    """exp(−(ω_z − ω_d)² / σ²) ``[...]`` of the yaw rate against the command's, in [0, 1]."""
    err = rate - desired
    return torch.exp(-(err * err) / (sigma * sigma))


def average_rate(dt: float, time_constant: float) -> float:
    """α = 1 − exp(−dt/τ): the weight of the new sample in an exponential average of time constant τ."""
    if not (dt > 0 and time_constant > 0):
        raise ValueError(f"dt and time_constant must be > 0 (s), got {dt}, {time_constant}")
    return 1.0 - math.exp(-dt / time_constant)


def planar_twist(velocity: torch.Tensor, yaw_rate: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """``[v_forward, v_left, ω_z]`` ``[..., 3]``: the world ``velocity [..., 3]`` turned into the heading frame of
    ``quat [..., 4]`` (its horizontal part, :func:`meped_rl.kinematics.world_to_heading`) and the yaw rate
    ``[...]`` (rad/s about world z)."""
    return torch.cat([world_to_heading(velocity, quat), yaw_rate.unsqueeze(-1)], -1)


def mean_velocity_step(mean: torch.Tensor, twist: torch.Tensor, alpha: float | torch.Tensor) -> torch.Tensor:
    """x̄ ← x̄ + α (x − x̄) ``[..., 3]``: one step of the exponential average of the planar twist
    (:func:`planar_twist`)."""
    return mean + alpha * (twist - mean)


def band_tracking(
    mean: torch.Tensor, desired: torch.Tensor, sigma: float | torch.Tensor, band: float | torch.Tensor
) -> torch.Tensor:
    """exp(−d²/σ²), d = max(‖v̄ − v_d‖ − band ‖v_d‖, 0) ``[...]`` of ``[..., n]`` velocities: 1 within ``band``
    of the command, a Gaussian outside (dm-control's ``tolerance`` shape; ``band = 0``: a plain Gaussian)."""
    error = torch.linalg.vector_norm(mean - desired, dim=-1)
    excess = (error - band * torch.linalg.vector_norm(desired, dim=-1)).clamp_min(0.0)
    return torch.exp(-(excess * excess) / (sigma * sigma))


def gait_cost_of_transport(
    power: torch.Tensor, mean: torch.Tensor, desired: torch.Tensor, mass_gravity: float | torch.Tensor,
    v_min: float | torch.Tensor,
) -> torch.Tensor:
    """P / (m g max(v̄ · d̂, v_min)) ``[...]``: eq. 4.37 over the gait-averaged speed along the command.

    ``power [...]`` is the servo power P of eq. 4.34–4.35 (:func:`meped_rl.rewards.energy.servo_power`, W),
    d̂ the unit commanded direction (``desired [..., n]``, in the frame of ``mean [..., n]``), ``mass_gravity``
    m |g|. The speed is
    clipped from below at ``v_min`` (walking backwards or standing still costs P / (m g v_min)).
    """
    direction = desired / torch.linalg.vector_norm(desired, dim=-1, keepdim=True).clamp_min(1e-9)
    speed = (mean * direction).sum(-1)
    return power / (mass_gravity * speed.clamp_min(v_min))
