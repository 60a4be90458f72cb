"""Heading hold: an outer loop on the IMU that makes the yaw-rate command a heading the robot keeps.

The DNN-CPG takes ``[v_forward, yaw_rate]`` open loop: a zero yaw rate is a gait without steering, and any
asymmetry of the gait, the ground or the payload turns the robot slowly (up to 7.7 deg/m at omega = 0 on the
evaluation grid, 13.8 for the network pre-trained for 400 + 150 iterations: docs/RESULTS.md "Heading hold";
the target is less than 5 deg/m). This loop closes it on the IMU's heading:

    psi_k   = atan2(2 (w z + x y), w^2 + x^2 - y^2 - z^2)       heading of the IMU quaternion q_k = (w, x, y, z)
    t_k     = t_{k-1} + w_cmd,k dt                            target heading, the integral of the command
    e_k     = clip(wrap(t_k - psi_k), -e_max, e_max)          heading error; t_k <- psi_k + e_k (anti-windup)
    s_k     = clip(s_{k-1} + e_k dt, -s_max, s_max)           its integral (only with k_i > 0), held while
                                                              w_out is clipped in e_k's direction
    w_out,k = clip(w_cmd,k + k_p e_k + k_i s_k, w_min, w_max)  the yaw rate the DNN-CPG is given

``dt`` is the control period; the forward speed passes unchanged. A constant disturbance ``b`` of the yaw rate
leaves a constant heading offset ``b / k_p`` instead of a heading that drifts (with ``k_i > 0`` no offset
either), and a turn's mean yaw rate meets its command while the correction is not clipped. SPEC has no equation
for it (the report's motion encoder takes a heading, §3.2.3; SPEC's command is a rate): this is the outer loop
that makes a rate command hold a heading.

**[choose]** the heading of the orientation quaternion, not the integral of the gyro sampled at the control
rate: the gait turns the body in short bursts at foot impacts, which 50 Hz samples of the gyro miss, so a loop
on the sampled gyro held a mean yaw rate 0.06 rad/s off the heading's at 0.03 m/s (the calibrated DNN-CPG,
5 episodes a cell: turns 14-19 % off their command against 1-19 % open loop). An IMU's own fusion integrates
its gyro at its sampling rate (hundreds of Hz), which is what the quaternion stands for; without a magnetometer
its heading drifts with the gyro's bias, which the simulator does not model. The target heading starts at the
heading of an episode's first step (``is_init``). A standing command (``|v|`` and ``|w|`` below ``1e-3``)
resets the target to the current heading and the integral to 0 and passes unchanged: the hold never makes a
standing robot turn in place, and a walk after a stop holds the heading it starts from. ``e_max`` (0.5 rad)
and the held integral are the anti-windup of a turn the gait cannot follow (e.g. in place at 0.5 rad/s);
``w_min``/``w_max`` are the command range the network was trained on (``CommandConfig``'s ±0.5 rad/s).
The gains are chosen from measurements on the evaluation grid (docs/RESULTS.md "Heading hold"): :data:`DEFAULT_GAINS`.

:class:`HeadingHold` is the plain ``nn.Module`` (tensors in and out, scriptable, torch only: the robot's runner
uses it, ``meped_rl.export.runner.PolicyRunner.enable_heading_hold``); its TensorDict wrapper
:class:`~meped_rl.modules.actor.HeadingHoldModule` has the recurrent-state contract of the DNN-CPG actor
(state ``("heading_hold", "state")`` = (target heading, integral) read, ``("next", "heading_hold", "state")``
written, re-initialised where ``is_init``, a primer registering it), and
:func:`~meped_rl.modules.actor.with_heading_hold` puts it in front of a DNN-CPG core.
"""

from __future__ import annotations

import math
import numbers

import torch
from torch import Tensor, nn

#: ``(k_p (1/s), k_i (1/s^2))``: **[choose]** from the gain sweep of docs/RESULTS.md "Heading hold".
DEFAULT_GAINS: tuple[float, float] = (1.0, 0.5)
STANDING = 1e-3  # |v| (m/s) and |w| (rad/s) below which a command stands still


def heading(orientation: Tensor) -> Tensor:
    """Heading angle (rad, counter-clockwise from world x) of the body x axis projected on the ground, from
    quaternions ``[..., 4]`` (w, x, y, z; need not be normalised): ``atan2`` of the rotation matrix's first
    column. The same angle as :func:`meped_rl.kinematics.yaw` for unit quaternions, which writes the cosine term
    as ``1 - 2 (y^2 + z^2)``: the two differ at float rounding, and that rounding moves the calibrated network's
    evaluation cells by up to 12 points (docs/RESULTS.md), so each keeps its form. A second copy here because
    this module stays scriptable and importable without the kinematics package (pytorch-kinematics, MuJoCo),
    which the robot's torch-only runner must not load."""
    w, x, y, z = orientation.unbind(-1)
    return torch.atan2(2 * (w * z + x * y), w * w + x * x - y * y - z * z)


def check_orientation(orientation: Tensor) -> None:
    """``ValueError`` (``torch.jit.Error`` carrying its message when scripted) unless every quaternion of
    ``orientation [..., 4]`` is finite with a nonzero norm: the heading of any other is undefined (NaN, or an
    arbitrary 0 for a zero quaternion), and would reach the DNN-CPG's command as if the policy had failed."""
    norm = (orientation * orientation).sum(-1)  # NaN for a NaN entry, inf for an inf one, 0 for a zero quaternion
    if not bool(((norm > 0) & (norm < math.inf)).all()):
        raise ValueError("HeadingHold: the orientation input (the IMU quaternion w, x, y, z) has a non-finite entry "
                         "or a zero norm: its heading is undefined")


def wrap(angle: Tensor) -> Tensor:
    """``angle`` wrapped to ``[-pi, pi)``."""
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def _is_real(value: object) -> bool:
    """A real number, bools excluded (``True`` is no gain)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


class HeadingHold(nn.Module):
    """The heading-hold loop of the module docstring on ``[..., 2]`` commands.

    Every argument is checked here (``ValueError`` naming it): numbers (bools refused), finite, in range.

    Args:
        dt: control period (s).
        k_p: heading-error gain (1/s): yaw rate added per radian of heading error.
        k_i: gain of the heading error's integral (1/s^2); 0 disables it.
        yaw_rate_range: ``(low, high)`` of the output yaw rate (rad/s).
        max_error: clip of the heading error ``e`` (rad), the anti-windup.
    """

    def __init__(self, dt: float, k_p: float = DEFAULT_GAINS[0], k_i: float = DEFAULT_GAINS[1],
                 yaw_rate_range: tuple[float, float] = (-0.5, 0.5), max_error: float = 0.5) -> None:
        super().__init__()
        for name, value, positive in (("dt", dt, True), ("k_p", k_p, False), ("k_i", k_i, False),
                                      ("max_error", max_error, True)):
            if not _is_real(value) or not math.isfinite(value) or value < 0 or (positive and value == 0):
                raise ValueError(f"HeadingHold: {name} must be a finite number {'> 0' if positive else '>= 0'}, "
                                 f"got {value!r}")
        if (not isinstance(yaw_rate_range, (tuple, list)) or len(yaw_rate_range) != 2
                or not all(_is_real(v) for v in yaw_rate_range)):
            raise ValueError(f"HeadingHold: yaw_rate_range must be a (low, high) pair of numbers, "
                             f"got {yaw_rate_range!r}")
        low, high = (float(v) for v in yaw_rate_range)
        if not (math.isfinite(low) and math.isfinite(high) and low < 0 < high):
            raise ValueError(f"HeadingHold: yaw_rate_range must be finite with low < 0 < high, got {yaw_rate_range!r}")
        self.dt, self.k_p, self.k_i = float(dt), float(k_p), float(k_i)
        self.low, self.high, self.max_error = low, high, float(max_error)
        self.standing = STANDING
        # the integral's clip: as much yaw rate as the heading error's own clip gives
        self.max_integral = self.max_error * self.k_p / self.k_i if self.k_i > 0 else 0.0

    @torch.jit.export
    def initial_state(self, orientation: Tensor) -> Tensor:
        """The state ``[..., 2]`` of an episode's first step: target = the current heading, integral 0
        (``ValueError`` for a non-finite or zero quaternion: :func:`check_orientation`)."""
        check_orientation(orientation)
        psi = heading(orientation)
        return torch.stack((psi, torch.zeros_like(psi)), dim=-1)

    def forward(self, command: Tensor, orientation: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """``(command [..., 2] for the DNN-CPG, next state [..., 2] = (target heading, integral))`` from the
        commanded ``[v_forward, yaw_rate]``, the IMU quaternion and the state (:meth:`initial_state` at an
        episode's first step). ``ValueError`` for a non-finite or zero quaternion (:func:`check_orientation`)."""
        check_orientation(orientation)
        psi = heading(orientation)
        v, w = command[..., 0], command[..., 1]
        error = wrap(state[..., 0] + w * self.dt - psi).clamp(-self.max_error, self.max_error)
        integral = (state[..., 1] + error * self.dt).clamp(-self.max_integral, self.max_integral)
        # conditional integration: no integrating while the output is clipped in the error's direction
        raw = w + self.k_p * error + self.k_i * integral
        clipped = ((raw > self.high) & (error > 0)) | ((raw < self.low) & (error < 0))
        integral = torch.where(clipped, state[..., 1], integral)
        standing = (v.abs() < self.standing) & (w.abs() < self.standing)
        error = torch.where(standing, torch.zeros_like(error), error)
        integral = torch.where(standing, torch.zeros_like(integral), integral)
        corrected = (w + self.k_p * error + self.k_i * integral).clamp(self.low, self.high)
        out = torch.stack((v, torch.where(standing, w, corrected)), dim=-1)
        return out, torch.stack((wrap(psi + error), integral), dim=-1)
