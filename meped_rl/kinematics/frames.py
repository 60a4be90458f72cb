"""Heading of the base: its yaw, its yaw rate and the turn of a heading-frame vector into the world.

The torch implementation for everything that needs the robot's heading in tensors (the rewards' desired
velocity, the gait-averaged terms, evaluation; its NumPy twin in :mod:`meped_rl.envs.command` serves the env's
vectorised NumPy step and is tested against MuJoCo the same way): the heading is the body x axis made
horizontal, (cos ψ, sin ψ, 0), with ψ the yaw of the base quaternion (w-first, body → world). ψ is finite for
any quaternion (0 when the body x axis points straight up or down).
"""

from __future__ import annotations

import torch

from meped_rl.checks import check_last_dims


def yaw(quat: torch.Tensor) -> torch.Tensor:
    """Yaw ψ ``[...]`` (rad, in (−π, π]) of the body x axis, from ``quat [..., 4]`` (w-first, body → world)."""
    check_last_dims("quat", quat, 4)
    w, x, y, z = quat.unbind(-1)
    return torch.atan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z))


def heading_to_world(vec: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """A horizontal vector ``vec [..., 2]`` of the heading frame turned into the world ``[..., 3]`` (z = 0).

    The heading frame is the world frame turned by the base's yaw (:func:`yaw`), e.g. the command's
    desired velocity (SPEC §4, v_d of eq. 4.18–4.21). ``vec`` and ``quat`` broadcast against each other.
    """
    check_last_dims("vec", vec, 2)
    psi = yaw(quat)
    c, s = torch.cos(psi), torch.sin(psi)
    vx, vy = vec[..., 0], vec[..., 1]
    return torch.stack(torch.broadcast_tensors(c * vx - s * vy, s * vx + c * vy, torch.zeros_like(vx * c)), -1)


def world_to_heading(vec: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """The horizontal part of a world vector ``vec [..., 3]`` in the heading frame ``[..., 2]`` (forward, left):
    the inverse of :func:`heading_to_world` on horizontal vectors (the vertical component is dropped)."""
    check_last_dims("vec", vec, 3)
    psi = yaw(quat)
    c, s = torch.cos(psi), torch.sin(psi)
    vx, vy = vec[..., 0], vec[..., 1]
    return torch.stack(torch.broadcast_tensors(c * vx + s * vy, c * vy - s * vx), -1)


def yaw_rate(body_ang_vel: torch.Tensor, quat: torch.Tensor) -> torch.Tensor:
    """Angular velocity about world z ``[...]`` (rad/s) of body-frame angular velocities ``[..., 3]`` (MuJoCo's
    free-joint ``qvel[3:6]``, the env's ``base_ang_vel``) for ``quat [..., 4]`` (w-first, body → world): the
    third row of the rotation matrix dotted with the body rates."""
    check_last_dims("body_ang_vel", body_ang_vel, 3)
    check_last_dims("quat", quat, 4)
    w, x, y, z = quat.unbind(-1)
    wx, wy, wz = body_ang_vel.unbind(-1)
    return 2 * (x * z - w * y) * wx + 2 * (y * z + w * x) * wy + (1 - 2 * (x * x + y * y)) * wz
