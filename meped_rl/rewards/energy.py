"""Servo power and cost of transport (SPEC §5, report eq. 4.33–4.37).

**[choose] k_m.** The report gives k_m = 472.22 "kg m A⁻¹" (:data:`REPORT_TORQUE_CONSTANT`), a unit that
does not fit a torque constant. Here k_m is the SG90's output torque per ampere of supply current, gear
train included: a vendor specification of the TowerPro SG90 lists stall torque 1.8 kgf·cm at 650 mA
(4.8 V) and 2.2 kgf·cm at 800 mA (6 V), i.e. 0.1765 N·m / 0.65 A = 0.272 N·m/A and
0.2157 N·m / 0.80 A = 0.270 N·m/A; :data:`SG90_TORQUE_CONSTANT` = 0.27 N·m/A. The supply voltage is
the report's 6 V (:data:`SG90_VOLTAGE`). The electrical term |τ| V / k_m is then the power drawn to
hold the torque τ (a stalled SG90 at the model's 0.147 N·m limit draws 0.54 A, 3.3 W); the servo's idle
current (≈ 0.2 A) is outside eq. 4.35 and left out.

These torch functions are what the reward transform runs (compiled, :mod:`meped_rl.rewards.step`) and what
tests/test_cot.py checks against MuJoCo's joint power.
"""

from __future__ import annotations

import torch

REPORT_TORQUE_CONSTANT = 472.22  # the report's k_m, "kg m A^-1" (kept for reference only)
SG90_TORQUE_CONSTANT = 0.27  # N m / A, see the module docstring
SG90_VOLTAGE = 6.0  # V


def servo_power(
    torque: torch.Tensor,
    joint_vel: torch.Tensor,
    voltage: float = SG90_VOLTAGE,
    torque_constant: float = SG90_TORQUE_CONSTANT,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mechanical and electrical power ``[...]`` (W) summed over the joints (last axis), eq. 4.34–4.35.

    P_mech = Σ f(τ θ̇), f(p) = max(p, 0) (braking is not recovered); P_elec = Σ |τ| V / k_m
    (**[fix]** SPEC: |τ|, electrical power cannot be negative). P = P_mech + P_elec.
    """
    if torque.shape != joint_vel.shape:
        raise ValueError(f"torque {tuple(torque.shape)} and joint_vel {tuple(joint_vel.shape)} must match")
    if not torch.compiler.is_compiling() and not (voltage > 0 and torque_constant > 0):
        raise ValueError(f"voltage and torque_constant must be > 0, got {voltage}, {torque_constant}")
    p_mech = (torque * joint_vel).clamp_min(0.0).sum(-1)
    p_elec = (torque.abs() * (voltage / torque_constant)).sum(-1)
    return p_mech, p_elec


def cost_of_transport(
    torque: torch.Tensor,
    joint_vel: torch.Tensor,
    mass: float | torch.Tensor,
    speed: torch.Tensor,
    gravity: float | torch.Tensor,
    voltage: float = SG90_VOLTAGE,
    torque_constant: float = SG90_TORQUE_CONSTANT,
    v_min: float | torch.Tensor = 0.01,
) -> torch.Tensor:
    """COT = P / (m g v) (eq. 4.37), ``[...]``, dimensionless; the energy reward is −COT.

    ``torque``, ``joint_vel`` ``[..., J]`` (actuator forces and the actuated joints' velocities), ``speed``
    ``[...]`` the speed of transport (m/s), ``gravity`` the magnitude |g| of the model's gravity (m/s²,
    :func:`meped_rl.kinematics.model_gravity`). **[fix]** v → 0: the speed is clipped from below at ``v_min``
    (default 1 cm/s), so standing still costs P / (m g v_min), finite, instead of inf.
    """
    if torque.ndim < 1 or speed.shape != torque.shape[:-1]:
        raise ValueError(
            f"speed must have torque's leading shape {tuple(torque.shape[:-1])}, got {tuple(speed.shape)}"
        )
    if not torch.compiler.is_compiling() and not (mass > 0 and v_min > 0 and gravity > 0):
        raise ValueError(f"mass, v_min and gravity must be > 0, got {mass}, {v_min}, {gravity}")
    p_mech, p_elec = servo_power(torque, joint_vel, voltage, torque_constant)
    return (p_mech + p_elec) / (mass * gravity * speed.clamp_min(v_min))
