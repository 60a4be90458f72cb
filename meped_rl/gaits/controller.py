"""A scripted controller that follows the motion command ``[v_forward, yaw_rate]`` with library gaits.

The baseline of commandable locomotion and the locomotion layer under the scripted
behaviours (``meped_rl.behaviours``): it reads ``command`` (``meped_rl.envs.command``: m/s along the
heading, rad/s about world z) and writes ``action``, the joint targets of the drive function (SPEC §3,
eq. 3.6–3.11) of the gait the measured library (``meped_rl.gaits.library``) says walks at that command.

**[choose] Inverting the library.** Only the trot family and ``stand`` are used: the trot's measured
speed rises monotonically along its schedule (the walk's plateaus, so its position does not follow
from a speed) and steering turns it up to 1.3–1.5 rad/s in place. The measured (v, yaw rate) of the trot
at every schedule position and steering value of the library are bilinearly interpolated onto a fine
(position, steer) grid
(:data:`FINE_POSITIONS` x :data:`FINE_STEERS`); a command maps to the grid point whose interpolated
(v, yaw rate) is nearest (a search, not an inverse: at position 1.0 a steered trot turns less than at
0.875, and the search simply finds the turn elsewhere; the straight trot at 1.0 is the library's fastest,
0.24 m/s) in the metric ``(dv / 0.05 m/s)^2 + (dw / 0.25 rad/s)^2``. A command with
``|v| < STAND_SPEED`` and ``|yaw_rate| < STAND_YAW_RATE`` (about half of the slowest trot's speed and of
the smallest steered yaw rate; ``meped_rl.command_limits``) stands: hip and knee amplitudes 0.

**Smooth changes.** Each robot keeps a phase accumulator ``phi`` in [0, 1) (``phi += dt / T``, so a
period change never jumps the phase) and its current gait ``(position, steer, amplitude)`` slews toward
the commanded one at :data:`SLEW_RATES` per second (amplitude 0 -> 1 when it starts walking); the
joint targets are the drive function at time ``phi T`` of the current gait, and a last clamp keeps
every target within ``SERVO_SPEED * dt`` of the previous one (the SG90's speed, SPEC §1 [choose]:
0.1 s per 60 deg = 10.47 rad/s), so no change of command asks a servo to move faster than it can.

The state is per robot, kept in the module (a policy of a batched env), and restarted for the robots
whose ``is_init`` is set (``InitTracker``, which ``make_env`` adds) or on :meth:`GaitController.reset`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from meped_rl.command_limits import STAND_SPEED, STAND_YAW_RATE
from meped_rl.gaits.dataset import gait_schedule
from meped_rl.gaits.drive import TROT_OFFSETS, drive_function, steering_hip_scale
from meped_rl.gaits.library import SCHEDULES, load_gait_library

SERVO_SPEED = math.pi / 3.0 / 0.1  # rad/s, SG90 (SPEC §1 [choose]: 0.1 s per 60 deg)
MAX_POSITION = 1.0  # the fastest trot position used (see the module docstring)
FINE_POSITIONS = 57  # interpolation grid: positions 0 .. MAX_POSITION
FINE_STEERS = 81  # steering values -1 .. 1
METRIC = (0.05, 0.25)  # (m/s, rad/s): the scale of a speed and a yaw-rate error in the nearest-gait search
#: per second: schedule position, steering, amplitude (a full stop-to-walk ramp takes 0.5 s, about a period)
SLEW_RATES = (1.0, 4.0, 2.0)


def _bilinear(grid: np.ndarray, rows: np.ndarray, cols: np.ndarray, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of ``grid [R, C, ...]`` sampled at ``rows [R]`` x ``cols [C]``, at points (r, c)."""
    i = np.clip(np.searchsorted(rows, r, side="right") - 1, 0, len(rows) - 2)
    j = np.clip(np.searchsorted(cols, c, side="right") - 1, 0, len(cols) - 2)
    fr = ((r - rows[i]) / (rows[i + 1] - rows[i]))[..., None]
    fc = ((c - cols[j]) / (cols[j + 1] - cols[j]))[..., None]
    return ((1 - fr) * (1 - fc) * grid[i, j] + fr * (1 - fc) * grid[i + 1, j]
            + (1 - fr) * fc * grid[i, j + 1] + fr * fc * grid[i + 1, j + 1])


class GaitInverse:
    """The (position, steer) of the trot that walks at a command, from the measured library (module docstring)."""

    def __init__(self, variant: str = "simplified") -> None:
        rows, _ = load_gait_library(variant)
        trot = {(m.gait.position, m.gait.steer): (m.forward_speed, m.yaw_rate) for m in rows
                if m.gait.pattern == "trot" and m.gait.position <= MAX_POSITION + 1e-9}
        positions = np.array(sorted({p for p, _ in trot}))
        steers = np.array(sorted({s for _, s in trot}))
        if len(positions) < 2 or len(steers) < 2 or len(trot) != len(positions) * len(steers):
            raise ValueError(f"the gait library of {variant!r} has no full trot (position x steer) grid")
        measured = np.array([[trot[(p, s)] for s in steers] for p in positions])  # [P, S, 2]
        fp, fs = np.meshgrid(np.linspace(0.0, MAX_POSITION, FINE_POSITIONS), np.linspace(-1.0, 1.0, FINE_STEERS),
                             indexing="ij")
        self.positions, self.steers = fp.ravel(), fs.ravel()
        self.velocities = _bilinear(measured, positions, steers, self.positions, self.steers)  # [N, 2]
        self._scaled = self.velocities / np.array(METRIC)

    def __call__(self, command: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``command [B, 2]`` -> (position, steer, walking) ``[B]`` each; ``walking`` is False to stand."""
        command = command.to(torch.float64)
        scaled = (command / torch.tensor(METRIC, dtype=torch.float64)).numpy()
        best = torch.as_tensor(np.square(scaled[:, None, :] - self._scaled[None]).sum(axis=-1).argmin(axis=1))
        position = torch.as_tensor(self.positions)[best]
        steer = torch.as_tensor(self.steers)[best]
        walking = (command[:, 0].abs() >= STAND_SPEED) | (command[:, 1].abs() >= STAND_YAW_RATE)
        return position, steer, walking


class GaitController(TensorDictModuleBase):
    """``command [B, 2]`` -> ``action [B, 8]`` (joint targets, rad, actuator order): see the module docstring.

    ``dt`` is the control period (s) it is called at; ``num_envs`` the batch it holds a state for.
    """

    in_keys = ["command", "is_init"]
    out_keys = ["action"]

    def __init__(self, num_envs: int, variant: str = "simplified", dt: float = 0.02) -> None:
        super().__init__()
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        self.num_envs, self.dt = num_envs, float(dt)
        self.inverse = GaitInverse(variant)
        self.phase = torch.zeros(num_envs, dtype=torch.float64)
        self.gait = torch.zeros(num_envs, 3, dtype=torch.float64)  # position, steer, amplitude
        self.previous = torch.zeros(num_envs, 8, dtype=torch.float64)
        self._command = torch.full((num_envs, 2), math.nan)
        self._chosen = self.inverse(torch.zeros(num_envs, 2))

    def reset(self, mask: Tensor | None = None) -> None:
        """Restart the gait (phase 0, standing, targets 0) of the robots in ``mask [B]`` (default: all)."""
        rows = slice(None) if mask is None else mask.reshape(self.num_envs).bool()
        self.phase[rows] = 0.0
        self.gait[rows] = 0.0
        self.previous[rows] = 0.0

    def targets(self, command: Tensor) -> Tensor:
        """One control step: advance every robot's gait toward ``command [B, 2]``; joint targets ``[B, 8]``."""
        if tuple(command.shape) != (self.num_envs, 2) or not bool(torch.isfinite(command).all()):
            raise ValueError(f"command must be finite [v_forward, yaw_rate] of shape ({self.num_envs}, 2), "
                             f"got shape {tuple(command.shape)}")
        # the nearest-gait search only when a command changes (a behaviour writes it at a few Hz)
        if command.dtype != self._command.dtype or not torch.equal(command, self._command):
            self._command = command.clone()
            self._chosen = self.inverse(command)
        position, steer, walking = self._chosen
        goal = torch.stack((torch.where(walking, position, self.gait[:, 0]),
                            torch.where(walking, steer, self.gait[:, 1]), walking.to(torch.float64)), dim=1)
        step = torch.tensor(SLEW_RATES, dtype=torch.float64) * self.dt
        self.gait += (goal - self.gait).clamp(-step, step)
        p = gait_schedule(self.gait[:, 0], **SCHEDULES["trot"])
        period = p.t_stance + p.t_swing
        amplitude = self.gait[:, 2]
        self.phase = torch.remainder(self.phase + self.dt / period.to(torch.float64), 1.0)
        t = (self.phase * period.to(torch.float64))[:, None]
        joint = drive_function(t, p.t_stance.double(), p.t_swing.double(), amplitude * p.theta_hip.double(),
                               amplitude * p.theta_knee.double(), phase_offsets=TROT_OFFSETS,
                               hip_scale=steering_hip_scale(self.gait[:, 1]))[:, 0]
        limit = SERVO_SPEED * self.dt
        self.previous = self.previous + (joint - self.previous).clamp(-limit, limit)
        return self.previous.clone()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        if is_init is not None and bool(is_init.any()):
            self.reset(is_init)
        command = tensordict.get("command")
        tensordict.set("action", self.targets(command).to(command.dtype))
        return tensordict
