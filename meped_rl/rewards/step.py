"""One control step of the locomotion reward: every term, its diagnostics and the next reward state.

:func:`reward_step` is a pure torch function of one transition, batched over robots ``[B]``, composed of the
equations of :mod:`.zmp`, :mod:`.stability`, :mod:`.energy` and :mod:`.tracking` (the same functions the
physics tests check) and the support-line rules of :mod:`meped_rl.kinematics.support`. The reward transform
(:class:`meped_rl.rewards.transforms.LocomotionReward`) runs it through ``torch.compile`` (one fused graph
instead of ~600 small eager ops, ``benchmarks/reward_overhead.py``), or eagerly with ``compile=False``.
Everything is computed in float64; the outputs are float32 like the env's observations.

The reward state (:class:`RewardState`) goes in and comes out explicitly, as recurrent state does in the
actor's core: the transform carries it in the tensordict.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from meped_rl.kinematics.chain import MePedKinematics
from meped_rl.kinematics.frames import heading_to_world, yaw_rate
from meped_rl.kinematics.support import diagonal_feet, predict_foot_positions, select_support_diagonal
from meped_rl.rewards.energy import cost_of_transport, servo_power
from meped_rl.rewards.stability import StabilityConstants, SupportLines, stability_terms, support_clock
from meped_rl.rewards.tracking import (
    band_tracking,
    gait_cost_of_transport,
    mean_velocity_step,
    planar_twist,
    velocity_tracking,
    yaw_rate_tracking,
)

#: The reward terms, in the order of :func:`reward_step`'s ``values`` columns; ``task`` is the env's own reward.
TERM_NAMES = ("stability", "energy", "velocity", "mean_velocity", "gait_cot", "yaw_rate", "task")
#: Diagnostics after the terms: (name, width). ``zmp``/``zmp_o`` world points, ``cot`` and ``power`` (W)
#: of the instant energy term.
INFO_COLUMNS = (("zmp", 3), ("zmp_o", 3), ("d_edge", 1), ("sin_tau", 1), ("d_spt", 1), ("cot", 1), ("power", 1))
#: Flags: no diagonal has both feet down; the ZMP's normal force floor was hit; degenerate support frame.
FLAG_NAMES = ("unsupported", "zmp_singular", "support_degenerate")


class RewardState(NamedTuple):
    """Per-robot reward state ``[B, ...]``: the support diagonal (long, 0/1), the previous support line
    (A_F, B_F) ``[B, 2, 3]``, the time since the current line appeared (s), the measured T_b (s, the last
    complete support phase), whether the current phase began at a line change (bool), and the
    gait-averaged planar twist in the heading frame ``[B, 3]``, ``[v̄_forward, v̄_left, ω̄_z]``
    (:func:`meped_rl.rewards.tracking.planar_twist`)."""

    diagonal: torch.Tensor
    previous_line: torch.Tensor
    support_time: torch.Tensor
    step_duration: torch.Tensor
    timed: torch.Tensor
    mean_velocity: torch.Tensor


class RewardConstants(NamedTuple):
    """The reward's constants, each a float64 tensor (0-d unless said), so that a compiled step never
    specialises on their values. ``stability`` holds m, g ``[3]``, L, W and η's v_min; ``gravity_norm`` is
    |g|; ``voltage`` and ``torque_constant`` the servo's V and k_m (SPEC §5); ``weights [len(TERM_NAMES)]``."""

    stability: StabilityConstants
    gravity_norm: torch.Tensor
    control_dt: torch.Tensor
    lookahead_dt: torch.Tensor
    voltage: torch.Tensor
    torque_constant: torch.Tensor
    cot_v_min: torch.Tensor
    sigma: torch.Tensor
    mean_velocity_alpha: torch.Tensor
    mean_velocity_sigma: torch.Tensor
    mean_velocity_band: torch.Tensor
    gait_cot_v_min: torch.Tensor
    yaw_rate_sigma: torch.Tensor
    weights: torch.Tensor


class RewardStep(NamedTuple):
    """:func:`reward_step`'s outputs: ``values [B, R]`` float32 (the terms in :data:`TERM_NAMES` order, then
    :data:`INFO_COLUMNS`), ``flags [B, 3]`` bool (:data:`FLAG_NAMES`), ``reward [B, 1]`` float32 (Σ w_i term_i)
    and the next :class:`RewardState`."""

    values: torch.Tensor
    flags: torch.Tensor
    reward: torch.Tensor
    state: RewardState


def initial_state(
    foot_pos: torch.Tensor, foot_contact: torch.Tensor, default_step_duration: float
) -> RewardState:
    """The reward state after a reset ``[B]``: the support diagonal of the reset pose (diagonal 0 unless only
    diagonal 1 has both feet down), its feet as the previous line, the clock at 0, T_b at the default, v̄ 0."""
    batch = foot_contact.shape[:-1]
    diag, _ = select_support_diagonal(foot_contact, torch.zeros(batch, dtype=torch.long, device=foot_pos.device))
    a, b = diagonal_feet(foot_pos.to(torch.float32), diag)
    zeros = torch.zeros(batch, dtype=torch.float32, device=foot_pos.device)
    return RewardState(diag, torch.stack([a, b], -2), zeros, zeros + default_step_duration,
                       torch.zeros(batch, dtype=torch.bool, device=foot_pos.device),
                       torch.zeros(*batch, 3, dtype=torch.float32, device=foot_pos.device))


def reward_step(
    obs: dict[str, torch.Tensor],
    previous: dict[str, torch.Tensor],
    state: RewardState,
    c: RewardConstants,
    kinematics: MePedKinematics | None = None,
    lookahead: torch.Tensor | None = None,
    omega: torch.Tensor | None = None,
) -> RewardStep:
    """Every reward term of the transition into ``obs`` (the next state's keys, ``[B, ...]``).

    ``obs``: ``com_pos``, ``com_vel``, ``angular_momentum``, ``foot_pos [B, 4, 3]``, ``foot_contact``,
    ``base_pos``, ``base_quat``, ``base_lin_vel``, ``base_ang_vel``, ``command``, ``actuator_force``, ``joint_vel``,
    ``reward`` (the env's own, the ``task`` term), optionally ``com_acc`` and ``angular_momentum_rate``; without them
    they are backward differences against ``previous`` (``com_vel``, ``angular_momentum`` of the step's
    input) over the control step. ``lookahead [B, H, 8]`` (with ``kinematics``) predicts the next support
    line (:func:`meped_rl.kinematics.predict_foot_positions`), else it is the other diagonal's feet now;
    ``omega [B]`` (the actor's ω0) gives T_b = π/ω0, else the measured T_b of the state.

    Terms (SPEC §4–5): ``stability`` M_stability (eq. 4.29); ``energy`` −COT (eq. 4.37, v the CoM's horizontal
    speed clipped at ``cot_v_min``); ``velocity`` exp(−‖v − v_d‖²/σ²) of the instant base velocity;
    ``mean_velocity`` the band tracking of the gait-averaged heading-frame velocity (v̄_forward, v̄_left)
    against (v_forward, 0); ``gait_cot`` −P/(m g v̄_forward); ``yaw_rate`` exp(−(ω̄_z − ω_d)²/σ²) of the
    gait-averaged yaw rate; ``task`` the env's reward. v_d is the command's v_forward along the heading.
    """
    f64 = torch.float64
    com_pos, com_vel = obs["com_pos"].to(f64), obs["com_vel"].to(f64)
    angular_momentum = obs["angular_momentum"].to(f64)
    if "com_acc" in obs:
        com_acc = obs["com_acc"].to(f64)
    else:
        com_acc = (com_vel - previous["com_vel"].to(f64)) / c.control_dt
    if "angular_momentum_rate" in obs:
        d_l = obs["angular_momentum_rate"].to(f64)
    else:
        d_l = (angular_momentum - previous["angular_momentum"].to(f64)) / c.control_dt
    foot_pos = obs["foot_pos"].to(f64)
    base_quat, base_vel = obs["base_quat"].to(f64), obs["base_lin_vel"].to(f64)

    # support lines: the hysteresis rule, the previous line and the clock (kinematics.support, eq. 4.14, 4.27)
    current = state.diagonal
    diag, supported = select_support_diagonal(obs["foot_contact"], current)
    switched = diag != current
    old_a, old_b = diagonal_feet(foot_pos, current)
    a, b = diagonal_feet(foot_pos, diag)
    keep = ~switched.unsqueeze(-1)
    prev_a = torch.where(keep, state.previous_line[..., 0, :].to(f64), old_a)
    prev_b = torch.where(keep, state.previous_line[..., 1, :].to(f64), old_b)
    t, measured, timed = support_clock(state.support_time.to(f64), state.step_duration.to(f64), state.timed,
                                       switched, c.control_dt)
    step_duration = measured if omega is None else math.pi / omega.to(f64)
    if lookahead is None or kinematics is None:
        next_feet = foot_pos
    else:
        next_feet = predict_foot_positions(lookahead, obs["base_pos"], base_quat, com_vel, c.lookahead_dt, kinematics)
    a_next, b_next = diagonal_feet(next_feet.to(f64), 1 - diag)

    # the command [v_forward, yaw_rate] (meped_rl.envs.command): v_d is v_forward along the heading
    command = obs["command"].to(f64)
    desired = heading_to_world(torch.nn.functional.pad(command[..., :1], (0, 1)), base_quat)
    forward = heading_to_world(torch.tensor([1.0, 0.0], dtype=f64, device=base_quat.device), base_quat)
    stab = stability_terms(com_pos, com_vel, com_acc, d_l, SupportLines(a, b, prev_a, prev_b, a_next, b_next), t,
                           step_duration, desired, c.stability, forward)

    torque, joint_vel = obs["actuator_force"].to(f64), obs["joint_vel"].to(f64)
    p_mech, p_elec = servo_power(torque, joint_vel, c.voltage, c.torque_constant)
    speed = torch.linalg.vector_norm(com_vel[..., :2], dim=-1)  # [choose] the speed of transport, any direction
    mass = c.stability.mass
    cot = cost_of_transport(torque, joint_vel, mass, speed, c.gravity_norm, c.voltage, c.torque_constant, c.cot_v_min)
    rate = yaw_rate(obs["base_ang_vel"].to(f64), base_quat)
    mean = mean_velocity_step(state.mean_velocity.to(f64), planar_twist(base_vel, rate, base_quat),
                              c.mean_velocity_alpha)
    desired_heading = torch.nn.functional.pad(command[..., :1], (0, 1))  # (v_forward, 0) in the heading frame
    batch = com_pos.shape[:-1]
    terms = torch.stack([
        stab.m_stability,
        -cot,
        velocity_tracking(base_vel, desired, c.sigma),
        band_tracking(mean[..., :2], desired_heading, c.mean_velocity_sigma, c.mean_velocity_band),
        -gait_cost_of_transport(p_mech + p_elec, mean[..., :2], desired_heading, mass * c.gravity_norm,
                                c.gait_cot_v_min),
        yaw_rate_tracking(mean[..., 2], command[..., 1], c.yaw_rate_sigma),
        obs["reward"].to(f64).reshape(batch),
    ], -1)
    reward = (terms * c.weights).sum(-1, keepdim=True)
    info = torch.cat([stab.zmp, stab.zmp_o, torch.stack([stab.d_edge, stab.sin_tau, stab.d_spt, cot,
                                                          p_mech + p_elec], -1)], -1)
    flags = torch.stack([~supported, stab.zmp_singular, stab.frame.degenerate], -1)
    new_state = RewardState(diag, torch.stack([prev_a, prev_b], -2).float(), t.float(),
                            measured.float(), timed, mean.float())
    return RewardStep(torch.cat([terms, info], -1).float(), flags, reward.float(), new_state)
