"""Scripted behaviour baselines: they write ``command = [v_forward, yaw_rate]`` for the
locomotion layer (``meped_rl.gaits.controller.GaitController``) at :data:`BEHAVIOUR_RATE`.

**[choose] Rate.** 5 Hz (every 10th 50 Hz control step): a tenth of a trot period at its fastest, so a
command lasts long enough to change the gait, and 3x below the OV7670's 15 frames/s, so the search
reads a fresh frame at every decision. Between decisions the last command is held (and written into
every step's ``command``).

:class:`BraitenbergAvoidance` (``obstacles``): head for the beacon -- yaw rate ``K_BEARING`` x bearing,
forward speed ``V_CRUISE`` x ``max(cos b, 0)``, turning in place when the beacon is more than 60 deg
off -- unless the range is below ``AVOID_RANGE`` (0.45 m): then turn in place (toward the beacon's
side) until the range exceeds it by 0.15 m, ``EXTRA_TURN`` (1 s, about 0.6 rad) more so the body
clears the edge, and walk straight on for ``PASS_TIME`` (3 s) before heading for the beacon again. A
reading below the threshold meanwhile turns again the same way, and so does a new avoidance within
``STICKY_SIDE`` (10 s) of the last one: it goes round a wall instead of to and fro in front of it.
The range is the nearest of the sensor's 15 deg cone: it tells "something ahead", not where, so the
side is chosen, not seen, and an obstacle off the cone's axis is seen late or not at all.

:class:`RandomWalkSearch` (``search``): a random walk (straight for 2-5 s at ``V_SEARCH``, then a turn
in place of 1-3 s either way, drawn from its own seeded RNG), turning away from obstacles like the
avoidance; and **[choose] a colour detector**: pixels with ``r > 120, r - g > 70, r - b > 70`` are the
ball; with at least ``MIN_PIXELS`` of them it approaches -- yaw rate proportional to the blob's
horizontal offset, forward speed when it is within 15 % of the image's centre -- ignoring the range
(the ball itself echoes). Close up the ball leaves the bottom of the 64x48 view (about 0.2 m from
the base): after a sighting the approach goes on straight for ``MEMORY`` (1.5 s), then the random walk
resumes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

BEHAVIOUR_RATE = 5.0  # Hz
CONTROL_RATE = 50.0  # Hz, the env's (meped_rl.envs.tasks.CONTROL_TIMESTEP)
EVERY = int(round(CONTROL_RATE / BEHAVIOUR_RATE))  # control steps per behaviour decision
DECISION_DT = 1.0 / BEHAVIOUR_RATE
AVOID_RANGE, CLEAR_MARGIN, EXTRA_TURN, PASS_TIME = 0.45, 0.15, 1.0, 3.0  # m, m, s, s
V_CRUISE, V_PASS, V_SEARCH = 0.2, 0.2, 0.15  # m/s
TURN_RATE = 0.6  # rad/s, turning in place
K_BEARING = 1.0  # rad/s per rad
MAX_YAW_RATE = 0.6  # rad/s
MIN_PIXELS, MEMORY = 3, 1.5  # pixels, s
STICKY_SIDE = 10.0  # s: an avoidance this soon after the last one turns the same way
SEEK, TURN, EXTRA, PASS = 0, 1, 2, 3


class _ScriptedBehaviour(TensorDictModuleBase):
    """Holds a command per robot, decides every :data:`EVERY` calls, restarts robots marked ``is_init``."""

    out_keys = ["command"]

    def __init__(self, num_envs: int) -> None:
        super().__init__()
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.num_envs = num_envs
        self.command = np.zeros((num_envs, 2))
        self.calls = 0

    def restart(self, rows: np.ndarray) -> None:
        self.command[rows] = 0.0

    def decide(self, tensordict: TensorDictBase) -> None:
        raise NotImplementedError

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        is_init = tensordict.get("is_init", None)
        if is_init is not None and bool(is_init.any()):
            self.restart(is_init.reshape(self.num_envs).numpy())
        if self.calls % EVERY == 0:
            self.decide(tensordict)
        self.calls += 1
        tensordict.set("command", torch.as_tensor(self.command, dtype=torch.float32))
        return tensordict


def _avoid(mode: np.ndarray, timer: np.ndarray, side: np.ndarray, since: np.ndarray, distance: np.ndarray,
           preferred_side: np.ndarray) -> np.ndarray:
    """The turn-away state machine on ``mode`` / ``timer`` / ``side`` / ``since`` (in place); rows it commands."""
    blocked = distance < AVOID_RANGE
    start = blocked & (mode == SEEK) & (since > STICKY_SIDE)  # a new avoidance picks its side
    side[start] = preferred_side[start]
    since[:] = np.where(mode == SEEK, since + DECISION_DT, 0.0)
    mode[blocked] = TURN
    clear = (mode == TURN) & (distance > AVOID_RANGE + CLEAR_MARGIN)
    mode[clear] = EXTRA
    timer[clear] = EXTRA_TURN
    timer[mode != SEEK] -= DECISION_DT
    passing = (mode == EXTRA) & (timer <= 0.0)
    mode[passing] = PASS
    timer[passing] = PASS_TIME
    mode[(mode == PASS) & (timer <= 0.0)] = SEEK
    return mode != SEEK


class BraitenbergAvoidance(_ScriptedBehaviour):
    """Obstacle negotiation baseline: reads ``range`` [B, 1] and ``beacon`` [B, 3] (module docstring)."""

    in_keys = ["range", "beacon", "is_init"]

    def __init__(self, num_envs: int) -> None:
        super().__init__(num_envs)
        self.mode = np.full(num_envs, SEEK)
        self.timer = np.zeros(num_envs)
        self.side = np.ones(num_envs)
        self.since = np.full(num_envs, math.inf)  # s since the last avoidance ended

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.mode[rows], self.timer[rows], self.side[rows], self.since[rows] = SEEK, 0.0, 1.0, math.inf

    def decide(self, tensordict: TensorDictBase) -> None:
        distance = tensordict.get("range").reshape(self.num_envs).double().numpy()
        beacon = tensordict.get("beacon").double().numpy()
        bearing = np.arctan2(beacon[:, 1], beacon[:, 0])
        toward_beacon = np.where(bearing >= 0.0, 1.0, -1.0)
        avoiding = _avoid(self.mode, self.timer, self.side, self.since, distance, toward_beacon)
        seek = np.stack((V_CRUISE * np.clip(np.cos(bearing), 0.0, 1.0) * (np.abs(bearing) < math.radians(60.0)),
                         np.clip(K_BEARING * bearing, -MAX_YAW_RATE, MAX_YAW_RATE)), axis=1)
        turn = np.stack((np.zeros(self.num_envs), TURN_RATE * self.side), axis=1)
        passing = np.stack((np.full(self.num_envs, V_PASS), np.zeros(self.num_envs)), axis=1)
        command = np.where(avoiding[:, None], np.where((self.mode == PASS)[:, None], passing, turn), seek)
        self.command[:] = np.where((beacon[:, 2] <= 0.1)[:, None], 0.0, command)  # at the goal: stand


def red_pixels(pixels: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The colour detector on ``pixels`` uint8 ``[B, H, W, 3]``: (count ``[B]``, mean column in [-1, 1] (left
    = -1), mean row in [0, 1] (top = 0)) of the red pixels; offsets are 0 where none are seen."""
    image = pixels.numpy().astype(np.int16)
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    mask = (r > 120) & (r - g > 70) & (r - b > 70)
    count = mask.sum(axis=(1, 2))
    h, w = mask.shape[1:]
    cols = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    rows = (np.arange(h) + 0.5) / h
    safe = np.maximum(count, 1)
    return count, (mask.sum(axis=1) * cols).sum(axis=1) / safe, (mask.sum(axis=2) * rows).sum(axis=1) / safe


class RandomWalkSearch(_ScriptedBehaviour):
    """Search baseline: reads ``range`` [B, 1] and ``pixels`` [B, H, W, 3] (module docstring); ``seed``
    seeds its random walk (robot ``i`` from ``seed + i``)."""

    in_keys = ["range", "pixels", "is_init"]

    def __init__(self, num_envs: int, seed: int = 0) -> None:
        super().__init__(num_envs)
        self.randoms = [np.random.RandomState(seed + i) for i in range(num_envs)]
        self.mode = np.full(num_envs, SEEK)
        self.timer = np.zeros(num_envs)
        self.side = np.ones(num_envs)
        self.since = np.full(num_envs, math.inf)  # s since the last avoidance ended
        self.walk = np.zeros((num_envs, 2))  # the random walk's current command
        self.walk_timer = np.zeros(num_envs)
        self.seen = np.full(num_envs, math.inf)  # time since the ball was last seen (s)

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.mode[rows], self.timer[rows], self.side[rows], self.since[rows] = SEEK, 0.0, 1.0, math.inf
        self.walk[rows], self.walk_timer[rows], self.seen[rows] = 0.0, 0.0, math.inf

    def _next_walk_segment(self, i: int) -> None:
        random = self.randoms[i]
        if self.walk[i, 0] > 0.0:  # after walking straight: turn in place
            self.walk[i] = (0.0, random.choice([-1.0, 1.0]) * TURN_RATE)
            self.walk_timer[i] = random.uniform(1.0, 3.0)
        else:
            self.walk[i] = (V_SEARCH, 0.0)
            self.walk_timer[i] = random.uniform(2.0, 5.0)

    def decide(self, tensordict: TensorDictBase) -> None:
        distance = tensordict.get("range").reshape(self.num_envs).double().numpy()
        count, column, _ = red_pixels(tensordict.get("pixels"))
        seen = count >= MIN_PIXELS
        self.seen = np.where(seen, 0.0, self.seen + DECISION_DT)
        self.walk_timer -= DECISION_DT
        for i in np.flatnonzero(self.walk_timer <= 0.0):
            self._next_walk_segment(int(i))
        sides = np.array([r.choice([-1.0, 1.0]) for r in self.randoms])
        avoiding = _avoid(self.mode, self.timer, self.side, self.since, distance, sides)
        turn = np.stack((np.zeros(self.num_envs), TURN_RATE * self.side), axis=1)
        passing = np.stack((np.full(self.num_envs, V_PASS), np.zeros(self.num_envs)), axis=1)
        wander = np.where(avoiding[:, None], np.where((self.mode == PASS)[:, None], passing, turn), self.walk)
        centred = np.abs(column) < 0.15
        approach = np.stack((np.where(centred, 0.08, 0.0), np.clip(-1.5 * column, -MAX_YAW_RATE, MAX_YAW_RATE)),
                            axis=1)
        approach[~seen] = (0.08, 0.0)  # lost close up: straight on for MEMORY seconds
        homing = self.seen <= MEMORY
        self.mode[homing] = SEEK  # the approach overrides the avoidance state
        self.command[:] = np.where(homing[:, None], approach, wander)
