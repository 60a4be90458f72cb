"""Stance gate: a standing command holds the stand pose instead of the DNN-CPG's gait (torch only, like
:mod:`meped_rl.modules.heading_hold`).

Why: the DNN-CPG has no rest state. Its Hopf oscillators run on a limit cycle of radius sqrt(mu) > 0 for every
command (SPEC §2: a Hopf oscillator stops only for mu <= 0, outside the motion encoder's range), so at the command
[0, 0] the complex MLP has to cancel the harmonics with the motion embedding alone, and it does so only
approximately: the calibrated network keeps stepping there with 0.024 rad RMS of joint motion, creeps 4-6 mm/s
forward and turns up to 0.01 rad/s, and after a walk, while its oscillators decay at the slow rate 2 mu, 18-25
mm/s (docs/RESULTS.md "Standing at a zero command"). The scripted gait controller stands still, because its stand
gait has zero amplitudes.

The gate gives the network the same rest state, between the actor and the servos:

    b_k = clip(b_{k-1} + dt / T_blend, 0, 1)   while the command stands,
    b_k = clip(b_{k-1} - dt / T_blend, 0, 1)   otherwise;
    s_k = 3 b_k^2 - 2 b_k^3                     (smoothstep: the targets' rate is continuous at both ends)
    a_out = (1 - s_k) a_net + s_k a_stand

A command stands when ``|v| < stand_speed`` and ``|w| < stand_yaw_rate``: **[choose]** the scripted controller's
definition (:data:`meped_rl.command_limits.STAND_SPEED` 0.012 m/s and :data:`~meped_rl.command_limits.STAND_YAW_RATE`
0.05 rad/s, about half of the slowest trot's speed and of the smallest steered yaw rate), so both locomotion layers
stand at the same commands. ``a_stand`` is the library's stand gait, every target 0 (the pose the robot is built
and spawned in). **[choose]** ``T_blend`` = 0.5 s, the time the scripted controller's amplitude takes from walking to
standing (its slew rate 2/s): a stop ends the steps within one gait period, and a start fades the gait in from the
stand pose over the same time. The network keeps running underneath (its oscillators and its state encoder see the
robot as it is), so a start resumes its own gait at its own phase. At an episode's first step ``b`` is 1 if the
command stands and 0 otherwise: an episode that starts walking is the network's alone, target for target.

With a lookahead ``[..., H, A]`` (the actor RNN's predicted targets, row 0 the action) row h is blended with the
``b`` the gate reaches h steps on under the same command, so row 0 stays the action sent.

:class:`StanceGate` is the plain ``nn.Module`` (tensors in and out, scriptable); its TensorDict wrapper is
:class:`~meped_rl.modules.actor.StanceGateModule` (state ``("stance", "blend")``) and
:func:`~meped_rl.modules.actor.with_stance` puts it after the DNN-CPG actor of any policy.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from meped_rl.checks import is_finite_real
from meped_rl.command_limits import STAND_SPEED, STAND_YAW_RATE

#: **[choose]** seconds from walking to the stand pose and back (module docstring).
DEFAULT_BLEND_TIME = 0.5


def _positive(name: str, value: object) -> float:
    if not is_finite_real(value) or value <= 0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


class StanceGate(nn.Module):
    """Blend the DNN-CPG's joint targets into the stand pose while the command stands (module docstring).

    Args:
        dt: control period, s.
        blend_time: seconds of a full blend from the gait to the stand pose (and back).
        stand_speed: ``|v|`` (m/s) below which (with ``|w|`` below ``stand_yaw_rate``) a command stands.
        stand_yaw_rate: ``|w|`` (rad/s) below which (with ``|v|`` below ``stand_speed``) a command stands.
        pose: the stand pose ``[A]`` (rad); default all zeros, the library's stand gait.
        action_dim: ``A``, used when ``pose`` is not given.
    """

    def __init__(self, dt: float, blend_time: float = DEFAULT_BLEND_TIME, stand_speed: float = STAND_SPEED,
                 stand_yaw_rate: float = STAND_YAW_RATE, pose: Tensor | None = None, action_dim: int = 8) -> None:
        super().__init__()
        self.dt = _positive("dt", dt)
        self.blend_time = _positive("blend_time", blend_time)
        self.stand_speed = _positive("stand_speed", stand_speed)
        self.stand_yaw_rate = _positive("stand_yaw_rate", stand_yaw_rate)
        if pose is None:
            if isinstance(action_dim, bool) or not isinstance(action_dim, int) or action_dim < 1:
                raise ValueError(f"action_dim must be an int >= 1, got {action_dim!r}")
            pose = torch.zeros(action_dim)
        pose = torch.as_tensor(pose, dtype=torch.float32)
        if pose.ndim != 1 or not bool(torch.isfinite(pose).all()):
            raise ValueError(f"pose must be a finite 1-D tensor of joint targets, got shape {tuple(pose.shape)}")
        self.register_buffer("pose", pose)
        self.rate = self.dt / self.blend_time

    def standing(self, command: Tensor) -> Tensor:
        """``[...]`` bool: whether each ``[v, w]`` of ``command [..., 2]`` stands."""
        if command.shape[-1] != 2:
            raise ValueError(f"command must be [..., 2] = [v_forward, yaw_rate], got shape {list(command.shape)}")
        if not bool(torch.isfinite(command).all()):
            raise ValueError("command must be finite")
        return (command[..., 0].abs() < self.stand_speed) & (command[..., 1].abs() < self.stand_yaw_rate)

    def initial_state(self, command: Tensor) -> Tensor:
        """The blend ``[..., 1]`` an episode starts from: 1 where ``command`` stands, else 0 (the first
        :meth:`forward` keeps it there, clipped)."""
        return self.standing(command).to(torch.float32).unsqueeze(-1)

    def forward(self, command: Tensor, action: Tensor, blend: Tensor,
                lookahead: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
        """(targets ``[..., A]``, next blend ``[..., 1]``, blended lookahead ``[..., H, A]`` or None) for the
        network's ``action [..., A]`` (and ``lookahead``) under ``command [..., 2]``, from the blend of the step
        before ``blend [..., 1]`` (in [0, 1])."""
        if action.shape[-1] != self.pose.shape[0]:
            raise ValueError(f"action must be [..., {self.pose.shape[0]}], got shape {list(action.shape)}")
        direction = torch.where(self.standing(command), 1.0, -1.0).to(blend.dtype).unsqueeze(-1)
        blend = (blend + direction * self.rate).clamp(0.0, 1.0)
        pose = self.pose.to(action.dtype)
        out = self._mix(action, pose, blend)
        if lookahead is not None:
            steps = torch.arange(lookahead.shape[-2], dtype=blend.dtype, device=blend.device)
            ahead = (blend + direction * self.rate * steps).clamp(0.0, 1.0)  # [..., H]
            lookahead = self._mix(lookahead, pose, ahead.unsqueeze(-1))
        return out, blend, lookahead

    @staticmethod
    def _mix(action: Tensor, pose: Tensor, blend: Tensor) -> Tensor:
        """``(1 - s) action + s pose`` with ``s`` the smoothstep of ``blend``; exactly ``action`` where it is 0."""
        s = (blend * blend * (3.0 - 2.0 * blend)).to(action.dtype)
        return torch.where(s > 0, (1.0 - s) * action + s * pose, action)
