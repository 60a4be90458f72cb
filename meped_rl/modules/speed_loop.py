"""A speed loop for a robot without odometry: a learned estimate of the forward speed from what the robot senses,
fed back into the forward command the DNN-CPG receives (torch only, like :mod:`meped_rl.modules.heading_hold`).

Why: the DNN-CPG's command map is calibrated on one robot; a heavier or more slippery one walks another speed at
the same command (under the training ranges of randomisation, 1.17x the command on average: docs/RESULTS.md
"What the actor can sense of the randomised robot"). The robot has no odometry, but its IMU and its own joint
targets over one gait period carry the speed (a regression reads it back), so the loop closes on an estimate.

**Features** (:func:`step_features`), one row per control step s, all of it on the robot: the IMU at s
(orientation quaternion w, x, y, z; angular velocity, rad/s; linear acceleration, m/s^2: 10 values), the joint
targets sent at s - 1 and their change from s - 2 (rad, 8 + 8: the servos give no position feedback, the
targets are what the robot knows) and the command the DNN-CPG received at s - 1 ([v_forward m/s, yaw_rate rad/s]).

**Estimator** (:class:`SpeedEstimator`): the mean and the standard deviation over the last ``window`` rows
(**[choose]** 30 steps, 0.6 s: one gait period at 0.1 m/s), standardised by fixed statistics of its training
data, through a tanh MLP to the forward speed (m/s) along the heading over that window. It is fitted by
:mod:`meped_rl.training.speed_estimation` on simulated rollouts (**[choose]** an MLP: a linear read-out of the same
statistics left twice as many held-out robots with an estimate biased by more than 10 %, docs/RESULTS.md).

**Loop** (:class:`SpeedLoop`): the command to the DNN-CPG is ``[g v, w]`` for the asked ``[v, w]``; the gain
``g`` (1 at an episode's start) integrates the relative speed error,
``g <- clip(g + dt / tau (v - v_hat) / max(v, v_floor), g_min, g_max)``, once the window is full and while
``v >= v_min``. **[choose]** ``tau`` = 1.5 s (slower than the estimate's 0.6 s window, so the gait settles between
corrections), ``[g_min, g_max]`` = [0.75, 1.25] (the randomised robots' speed spread; beyond it the estimator has
seen no data), ``v_floor`` = 0.06 m/s (the error of a slow command is not magnified into large steps of g),
``v_min`` = 0.02 m/s (below it the robot stands or creeps and there is no speed to hold). With an ``envelope``
(the calibrated command envelope's knots ``(|yaw rate|, fastest speed)``, e.g.
:data:`meped_rl.envs.command.SUPPORTED_ENVELOPE`) the corrected speed is capped at the envelope's speed for the
commanded yaw rate (or at the asked speed, if that is faster), and the gain does not grow while the cap holds
(anti-windup): past the envelope the network's gaits walk slower, not faster (:mod:`meped_rl.training.calibration`),
so a loop asking for more there would slow the robot down.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from meped_rl.checks import is_finite_real
from meped_rl.modules.weights import load

#: Values of one step's row (:func:`step_features`): IMU 10, targets 8, their change 8, command 2.
STEP_FEATURES = 28
#: **[choose]** rows the estimator averages over (30 control steps of 20 ms: one gait period at 0.1 m/s).
DEFAULT_WINDOW = 30


def step_features(orientation: Tensor, angular_velocity: Tensor, linear_acceleration: Tensor, last_action: Tensor,
                  action_before: Tensor, last_command: Tensor) -> Tensor:
    """One step's row ``[..., 28]`` (module docstring): ``[orientation (4), angular_velocity (3),
    linear_acceleration (3), last_action (8), last_action - action_before (8), last_command (2)]``."""
    return torch.cat((orientation, angular_velocity, linear_acceleration, last_action, last_action - action_before,
                      last_command), dim=-1)


def window_statistics(window: Tensor) -> Tensor:
    """``[mean, standard deviation]`` over the rows of ``window [..., W, F]`` -> ``[..., 2F]`` (the population
    standard deviation, so one row gives 0)."""
    mean = window.mean(-2)
    return torch.cat((mean, (window - mean.unsqueeze(-2)).square().mean(-2).sqrt()), dim=-1)


class SpeedEstimator(nn.Module):
    """Forward speed (m/s) from a window of :func:`step_features` rows (module docstring).

    Args:
        window: rows averaged (W).
        hidden: widths of the tanh MLP.
        center, scale: the statistics' standardisation ``(x - center) / scale``, ``[2 * 28]`` each (None: 0, 1;
            :func:`meped_rl.training.speed_estimation.fit_speed_estimator` sets them from the training data).
    """

    def __init__(self, window: int = DEFAULT_WINDOW, hidden: Sequence[int] = (64, 64),
                 center: Sequence[float] | None = None, scale: Sequence[float] | None = None) -> None:
        super().__init__()
        if isinstance(window, bool) or not isinstance(window, int) or window < 2:
            raise ValueError(f"SpeedEstimator: window must be an integer >= 2 (rows), got {window!r}")
        widths = [int(h) for h in hidden]
        if not widths or any(h < 1 for h in widths):
            raise ValueError(f"SpeedEstimator: hidden must be one or more widths >= 1, got {list(hidden)}")
        size = 2 * STEP_FEATURES
        c = torch.zeros(size) if center is None else torch.as_tensor(list(center), dtype=torch.float32)
        s = torch.ones(size) if scale is None else torch.as_tensor(list(scale), dtype=torch.float32)
        if c.shape != (size,) or s.shape != (size,) or not bool(torch.isfinite(c).all() & (s > 0).all()):
            raise ValueError(f"SpeedEstimator: center and scale must be {size} finite values, scale > 0")
        self.window, self.hidden = window, widths
        self.register_buffer("center", c)
        self.register_buffer("scale", s)
        layers: list[nn.Module] = []
        width = size
        for h in widths:
            layers += [nn.Linear(width, h), nn.Tanh()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    @property
    def config(self) -> dict[str, object]:
        """The constructor's arguments but the statistics (in the state dict): what a weights file stores."""
        return {"window": self.window, "hidden": list(self.hidden)}

    def forward(self, window: Tensor) -> Tensor:
        """``window [..., W, 28]`` -> the estimated forward speed ``[...]`` (m/s)."""
        if window.shape[-2:] != (self.window, STEP_FEATURES):
            raise ValueError(f"SpeedEstimator: window must have shape [..., {self.window}, {STEP_FEATURES}], "
                             f"got {list(window.shape)}")
        return self.net((window_statistics(window) - self.center) / self.scale).squeeze(-1)


def advance(estimator: SpeedEstimator, loop: SpeedLoop, command: Tensor, row: Tensor, window: Tensor, gain: Tensor,
            filled: Tensor, first: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One control step of the speed loop: ``(command for what follows [..., 2], window [..., W, 28], gain [...],
    rows filled [...])`` after appending ``row [..., 28]`` to ``window`` and updating ``gain``; where ``first`` (an
    episode's first step) the window restarts empty (``row`` not appended: no target has been sent yet), the gain
    at 1 and no row is counted. The estimate is used once ``filled`` reaches W."""
    size = window.shape[-2]
    shifted = torch.cat((window[..., 1:, :], row.unsqueeze(-2)), dim=-2)
    window = torch.where(first[..., None, None], torch.zeros_like(window), shifted)
    filled = torch.where(first, torch.zeros_like(filled), (filled + 1).clamp(max=size))
    gain = torch.where(first, torch.ones_like(gain), gain)
    out, gain = loop(command, estimator(window), gain, filled >= size)
    return out, window, gain, filled


class SpeedLoop(nn.Module):
    """The gain update of the module docstring on ``[..., 2]`` commands.

    Args:
        dt: control period (s).
        tau: the integral's time constant (s).
        gain_range: ``(g_min, g_max)`` of the gain, ``0 < g_min <= 1 <= g_max``.
        v_floor: the smallest speed (m/s) the error is divided by.
        v_min: commanded speeds below this (m/s) leave the gain as it is.
        envelope: ``((|yaw rate|, fastest speed), ...)`` knots, |yaw rate| increasing from 0, linear between them
            and held beyond the last; ``None``: no cap.
    """

    def __init__(self, dt: float, tau: float = 1.5, gain_range: tuple[float, float] = (0.75, 1.25),
                 v_floor: float = 0.06, v_min: float = 0.02,
                 envelope: Sequence[tuple[float, float]] | None = None) -> None:
        super().__init__()
        for name, value in (("dt", dt), ("tau", tau), ("v_floor", v_floor)):
            if not is_finite_real(value) or value <= 0:
                raise ValueError(f"SpeedLoop: {name} must be a finite number > 0, got {value!r}")
        if not is_finite_real(v_min) or v_min < 0:
            raise ValueError(f"SpeedLoop: v_min must be a finite number >= 0, got {v_min!r}")
        if (not isinstance(gain_range, (tuple, list)) or len(gain_range) != 2
                or not all(map(is_finite_real, gain_range)) or not 0 < gain_range[0] <= 1 <= gain_range[1]):
            raise ValueError(f"SpeedLoop: gain_range must be (g_min, g_max) with 0 < g_min <= 1 <= g_max, "
                             f"got {gain_range!r}")
        self.dt, self.tau, self.v_floor, self.v_min = float(dt), float(tau), float(v_floor), float(v_min)
        self.low, self.high = float(gain_range[0]), float(gain_range[1])
        knots = [(0.0, 1.0)] if envelope is None else [tuple(k) for k in envelope]
        well_formed = bool(knots) and all(len(k) == 2 and all(map(is_finite_real, k)) and k[1] > 0 for k in knots)
        if not well_formed or knots[0][0] != 0 or any(b[0] <= a[0] for a, b in zip(knots, knots[1:], strict=False)):
            raise ValueError(f"SpeedLoop: envelope must be (|yaw rate|, speed > 0) knots from |yaw rate| 0, "
                             f"increasing, got {envelope!r}")
        self.capped = envelope is not None
        rates = torch.tensor([k[0] for k in knots], dtype=torch.float32)
        speeds = torch.tensor([k[1] for k in knots], dtype=torch.float32)
        # the piecewise-linear cap, segment by segment: first speed + slope_i x clip(|w| - rate_i, 0, width_i)
        self.register_buffer("first_speed", speeds[0])
        self.segments = [(float(x0), float(x1 - x0), float((y1 - y0) / (x1 - x0)))
                         for x0, x1, y0, y1 in zip(rates[:-1], rates[1:], speeds[:-1], speeds[1:], strict=True)]

    def cap(self, yaw_rate: Tensor) -> Tensor:
        """The envelope's fastest speed ``[...]`` at each ``yaw_rate [...]`` (linear in |yaw rate| between the
        knots, the last one's beyond it)."""
        w = yaw_rate.abs()
        speed = self.first_speed.expand_as(w)
        for start, width, slope in self.segments:
            speed = speed + slope * (w - start).clamp(min=0).clamp(max=width)
        return speed

    def forward(self, command: Tensor, estimate: Tensor, gain: Tensor, active: Tensor) -> tuple[Tensor, Tensor]:
        """``(command [..., 2] for the DNN-CPG, next gain [...])`` from the asked ``command [..., 2]``, the speed
        ``estimate [...]`` (m/s), the ``gain [...]`` and ``active [...]`` (bool: the estimator's window is full).
        The command's forward speed is scaled by the *updated* gain."""
        v = command[..., 0]
        error = (v - estimate) / v.clamp_min(self.v_floor)
        adapt = active & (v >= self.v_min)
        limit = torch.maximum(self.cap(command[..., 1]), v) if self.capped else torch.full_like(v, math.inf)
        adapt = adapt & ~((gain * v >= limit) & (error > 0))  # anti-windup at the cap
        gain = torch.where(adapt, (gain + self.dt / self.tau * error).clamp(self.low, self.high), gain)
        return torch.stack((torch.minimum(gain * v, limit), command[..., 1]), dim=-1), gain


def load_speed_estimator(path: str | Path) -> SpeedEstimator:
    """The estimator saved by :func:`meped_rl.training.speed_estimation.save_speed_estimator` (the weights format,
    kind "SpeedEstimator"); ``FileNotFoundError`` / ``ValueError`` naming the file
    (:func:`meped_rl.modules.weights.load`). Torch only: the robot's runner loads it."""
    estimator, _ = load(path, lambda config: SpeedEstimator(**config), "SpeedEstimator", "speed estimator",
                        spec={"window": "size", "hidden": "sizes"})
    return estimator
