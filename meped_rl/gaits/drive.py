"""The ideal walk gait of the MePed: the sinusoidal drive function of SPEC §3 (report eq. 3.6–3.12).

All functions are batched: gait parameters may be Python floats or tensors of any batch shape ``P``,
times are ``[T]`` or ``[*P, T]``; joint angles come back as ``[*P, T, 8]`` in actuator order
(``meped_rl.assets.ACTUATOR_NAMES``: FR_hip, FR_knee, BR_hip, BR_knee, FL_hip, FL_knee, BL_hip,
BL_knee), in radians.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

NUM_LEGS = 4
HIP_SIGN = (1.0, 1.0, -1.0, -1.0)  # eq. 3.8 / 3.9: the left hips (legs 2, 3) are mirrored

#: Phase offsets of legs FR, BR, FL, BL as fractions of the period (leg i lags leg 0 by offset_i T).
#: The report's walk (eq. 3.6): a quarter period apart, FR -> BR -> FL -> BL.
WALK_OFFSETS = (0.0, 0.25, 0.5, 0.75)
#: **[choose]** trot: the diagonal pairs FR+BL and BR+FL in phase, the pairs half a period apart.
TROT_OFFSETS = (0.0, 0.5, 0.5, 0.0)
PHASE_PATTERNS = {"walk": WALK_OFFSETS, "trot": TROT_OFFSETS}


def as_tensor(value: float | Tensor, name: str, *, positive: bool = False, dtype=None) -> Tensor:
    """``value`` as a floating tensor; ``ValueError`` naming ``name`` if non-finite (or non-positive)."""
    if dtype is None:
        is_float_tensor = isinstance(value, Tensor) and value.is_floating_point()
        dtype = value.dtype if is_float_tensor else torch.get_default_dtype()
    t = torch.as_tensor(value, dtype=dtype)
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not bool((t > 0).all()):
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return t


def leg_phase(t: Tensor, t_stance: Tensor, t_swing: Tensor, offsets: Tensor | None = None) -> Tensor:
    """Shifted phase tau = (t - offset_i T) mod T of each leg i (SPEC §3 [fix]: branches apply to tau).

    ``t`` is ``[..., T]``, the periods broadcast against ``t``'s batch dims; ``offsets`` ``[..., 4]``
    (fractions of the period, default :data:`WALK_OFFSETS`: i / 4); returns ``[..., T, 4]``.
    """
    period = (t_stance + t_swing)[..., None, None]
    if offsets is None:
        offsets = torch.tensor(WALK_OFFSETS, dtype=t.dtype)
    return torch.remainder(t[..., :, None] - offsets[..., None, :] * period, period)


def drive_function(
    t: Tensor,
    t_stance: float | Tensor,
    t_swing: float | Tensor,
    theta_hip: float | Tensor,
    theta_knee: float | Tensor,
    phase_offsets: Sequence[float] | Tensor | None = None,
    hip_scale: Sequence[float] | Tensor | None = None,
) -> Tensor:
    """Ideal joint angles ``[*P, T, 8]`` (rad) of the walk gait, eq. 3.6–3.11 with SPEC §3's fixes.

    Hip of a right leg over the shifted phase tau: 0 -> -theta_hip over the first half of stance,
    -theta_hip -> +theta_hip over the swing (a fast half sine), +theta_hip -> 0 over the second half
    of stance; left hips are the negative (eq. 3.9). The knee is a half-sine lift
    ``theta_knee * sin(pi tau / ((1-beta) T) - beta pi / (2 (1-beta)))`` while the leg swings
    (beta T / 2 <= tau < T (2 - beta) / 2, the interval on which the right hip rises and the left hip
    falls, eq. 3.10–3.11) and 0 in stance. Legs are a quarter period apart.

    Args:
        t: times (s), ``[T]`` or ``[*P, T]``.
        t_stance, t_swing: stance and swing durations (s), > 0, scalars or ``[*P]``.
        theta_hip, theta_knee: hip and knee amplitudes (rad), scalars or ``[*P]``.
        phase_offsets: leg phase offsets ``[4]`` or ``[*P, 4]`` in periods (default
            :data:`WALK_OFFSETS`; :data:`TROT_OFFSETS` for the trot). The report's gait is the default.
        hip_scale: per-leg factor ``[4]`` or ``[*P, 4]`` on ``theta_hip`` (default 1): the steering of
            :func:`steering_hip_scale`; a negative factor runs that leg's stroke backwards.
    """
    t = as_tensor(t, "t")
    dtype = t.dtype
    t_stance = as_tensor(t_stance, "t_stance", positive=True, dtype=dtype)
    t_swing = as_tensor(t_swing, "t_swing", positive=True, dtype=dtype)
    theta_hip = as_tensor(theta_hip, "theta_hip", dtype=dtype)
    theta_knee = as_tensor(theta_knee, "theta_knee", dtype=dtype)
    offsets = as_tensor(WALK_OFFSETS if phase_offsets is None else phase_offsets, "phase_offsets", dtype=dtype)
    scale = as_tensor(1.0 if hip_scale is None else hip_scale, "hip_scale", dtype=dtype)
    for name, value in (("phase_offsets", offsets), ("hip_scale", scale)):
        if value.dim() and value.shape[-1] != NUM_LEGS:
            raise ValueError(f"{name} must have shape [..., {NUM_LEGS}] (legs FR, BR, FL, BL), "
                             f"got {tuple(value.shape)}")
    batch = torch.broadcast_shapes(t_stance.shape, t_swing.shape, theta_hip.shape, theta_knee.shape,
                                   offsets.shape[:-1], scale.shape[:-1] if scale.dim() else ())
    t_stance, t_swing = t_stance.expand(batch), t_swing.expand(batch)
    offsets = offsets.expand(*batch, NUM_LEGS)
    t = t.expand(*batch, t.shape[-1]) if t.dim() == 1 else t

    period = (t_stance + t_swing)[..., None, None]  # eq. 3.6
    beta = t_stance[..., None, None] / period  # eq. 3.7
    tau = leg_phase(t, t_stance, t_swing, offsets)
    pi = math.pi
    stance_rate = pi / (beta * period)
    swing_rate = pi / ((1.0 - beta) * period)
    first_stance = torch.sin(stance_rate * tau + pi)
    swing = torch.sin(swing_rate * tau + (3.0 - 4.0 * beta) * pi / (2.0 * (1.0 - beta)))
    second_stance = torch.sin(stance_rate * tau + (beta - 1.0) * pi / beta)
    in_swing = (tau >= beta * period / 2) & (tau < period * (2.0 - beta) / 2)
    in_first_stance = tau < beta * period / 2
    hip_unit = torch.where(in_first_stance, first_stance, torch.where(in_swing, swing, second_stance))
    hip_amplitude = theta_hip[..., None] * torch.tensor(HIP_SIGN, dtype=dtype) * scale  # [*P, 4]
    hip = hip_amplitude[..., None, :] * hip_unit
    lift = torch.sin(swing_rate * tau - beta * pi / (2.0 * (1.0 - beta)))
    knee = torch.where(in_swing, theta_knee[..., None, None] * lift, torch.zeros_like(lift))
    return torch.stack((hip, knee), dim=-1).flatten(-2)


def steering_hip_scale(steer: float | Tensor) -> Tensor:
    """Per-leg hip factors ``[..., 4]`` (FR, BR, FL, BL) that steer a gait by ``steer`` in [-1, 1].

    **[choose]** differential stride: ``steer > 0`` turns left (counter-clockwise seen from above,
    positive yaw rate) by shortening the left legs' stride, ``1 - 2 steer``, the right legs keeping
    theirs; ``steer < 0`` mirrors it. ``|steer| = 0.5`` pivots on one side (its hips stand still,
    its feet still lift), ``|steer| = 1`` turns in place (that side strokes backwards as far as
    the other forwards). Stride lengths, hence the hips' peak speeds, never exceed the straight
    gait's, so a gait inside the SG90's speed limit stays inside it when steered.
    """
    steer = as_tensor(steer, "steer")
    if bool((steer.abs() > 1.0).any()):
        raise ValueError(f"steer must lie in [-1, 1], got {steer.tolist()}")
    left = 1.0 - 2.0 * steer.clamp_min(0.0)
    right = 1.0 + 2.0 * steer.clamp_max(0.0)
    return torch.stack((right, right, left, left), dim=-1)


def ankle_angles(joint_angles: Tensor) -> Tensor:
    """Ankle angles ``[..., 4]`` of the simplified model: :func:`meped_rl.assets.ankle_ratio` (-0.01, read
    from the MJCF on first use) x each knee."""
    from meped_rl.assets import ankle_ratio

    if joint_angles.shape[-1] != 2 * NUM_LEGS:
        raise ValueError(f"joint_angles must have shape [..., 8], got {tuple(joint_angles.shape)}")
    return ankle_ratio() * joint_angles[..., 1::2]


def gait_speed(
    t_stance: float | Tensor,
    t_swing: float | Tensor,
    theta_hip: float | Tensor,
    thigh_length: float | None = None,
) -> Tensor:
    """Mean forward speed v = 2 L_T theta_hip / (T_st + T_sw) (m/s), eq. 3.12.

    ``thigh_length`` defaults to the MJCF's L_T (``meped_rl.assets.thigh_length()``), the single
    source of the number.
    """
    if thigh_length is None:
        from meped_rl.assets import thigh_length as model_thigh_length

        thigh_length = model_thigh_length()
    length = as_tensor(thigh_length, "thigh_length", positive=True)
    t_stance = as_tensor(t_stance, "t_stance", positive=True)
    t_swing = as_tensor(t_swing, "t_swing", positive=True)
    theta_hip = as_tensor(theta_hip, "theta_hip")
    return 2.0 * length * theta_hip / (t_stance + t_swing)


def fundamental_frequency(signal: Tensor, dt: float, pad_factor: int = 16) -> Tensor:
    """Fundamental angular frequency omega_0 (rad/s) of ``signal [..., T]`` from its FFT (report 3.3.2).

    The mean is removed, a Hann window applied, the signal zero-padded ``pad_factor`` times and the
    strongest non-DC bin refined by a parabola through the log magnitudes of it and its two
    neighbours (Gaussian interpolation, exact for a Gaussian peak, the Hann window's main lobe to
    first order). For the drive function the strongest line is the gait frequency 2 pi / T: the hip is
    a smooth odd-symmetric wave whose harmonics fall off as 1/k^2.
    """
    dt_t = as_tensor(dt, "dt", positive=True)
    signal = as_tensor(signal, "signal")
    if signal.shape[-1] < 4:
        raise ValueError(f"signal needs at least 4 samples along its last dim, got {tuple(signal.shape)}")
    if pad_factor < 1:
        raise ValueError(f"pad_factor must be >= 1, got {pad_factor}")
    n = signal.shape[-1]
    window = torch.hann_window(n, periodic=False, dtype=signal.dtype)
    x = (signal - signal.mean(-1, keepdim=True)) * window
    nfft = pad_factor * (1 << (n - 1).bit_length())
    mag = torch.fft.rfft(x, n=nfft).abs()
    mag[..., 0] = 0.0
    k = mag[..., 1:-1].argmax(-1, keepdim=True) + 1
    log_mag = torch.log(mag.clamp_min(torch.finfo(mag.dtype).tiny))
    left, mid, right = (log_mag.gather(-1, k + d).squeeze(-1) for d in (-1, 0, 1))
    curvature = left - 2.0 * mid + right
    shift = torch.where(curvature < 0, 0.5 * (left - right) / curvature, torch.zeros_like(curvature))
    freq = (k.squeeze(-1).to(signal.dtype) + shift) / (nfft * dt_t)
    return 2.0 * math.pi * freq
