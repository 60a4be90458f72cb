"""The combined controller (report §3.2.4, Fig. 3.9): subsumption of the search by the
learned obstacle negotiation.

**[choose] Subsumption, not learned arbitration.** Fig. 3.9's multi-loop hierarchy adds behaviours in
parallel, each learnt on its own; a fixed suppression rule keeps them separately trained and testable (a
learned arbiter would need a third training on the combined task, which this 2-core budget does not
hold), and the rule is what the scripted baselines already do inside themselves (turn away below
``AVOID_RANGE``).

:class:`SubsumptionSearch` runs both layers at every decision (5 Hz):

- the search layer, ``RandomWalkSearch`` (the camera's colour detector and a random walk) or the learned
  search (``meped_rl.behaviours.search.LearnedSearchBehaviour``: the detector CNN on the camera and the
  DDPG actor), writes its command, clipped into the obstacle behaviour's command box (what the DNN-CPG
  tracks);
- the obstacle layer, ``LearnedObstacleBehaviour``, reads the range and a *virtual beacon* 1 m straight
  ahead (``[1, 0, 1]``: the search has no goal position; "go on the way you are heading"), so it steers
  round what is in front and then walks on;
- the obstacle layer's command suppresses the search's while the range is below ``threshold`` (the
  baseline's 0.45 m) and for ``hold`` s (3 s, the baseline's pass time) after, except while the search is
  homing on the ball (seen within ``MEMORY``, by the colour detector or the learned detector: each search
  layer's ``seen``, the seconds since its last sighting): close up the ball itself echoes.

Both layers decide at every decision, suppressed or not, so each keeps its own state (the obstacle layer's
range and action histories hold its own last actions, not the search's it was overridden by).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from meped_rl.behaviours.baselines import (
    AVOID_RANGE,
    DECISION_DT,
    EVERY,
    MEMORY,
    PASS_TIME,
    RandomWalkSearch,
    _ScriptedBehaviour,
)
from meped_rl.behaviours.policy import BehaviourActor, LearnedObstacleBehaviour

VIRTUAL_BEACON = (1.0, 0.0, 1.0)  # [cos b, sin b, d]: 1 m straight ahead


class SubsumptionSearch(_ScriptedBehaviour):
    """Search with the learned obstacle behaviour overriding it near obstacles (module docstring); reads
    ``range``, ``pixels``, ``angular_velocity``, ``is_init``; writes ``command``. ``active`` marks the robots
    whose last decision the obstacle layer made."""

    in_keys = ["range", "pixels", "angular_velocity", "is_init"]  # what either search layer reads

    def __init__(self, num_envs: int, actor: BehaviourActor, meta: dict[str, Any], seed: int = 0,
                 threshold: float = AVOID_RANGE, hold: float = PASS_TIME,
                 search: _ScriptedBehaviour | None = None) -> None:
        """``search``: the search layer (``None``: ``RandomWalkSearch`` seeded ``seed``), a module of the
        scripted behaviours' interface with a ``seen`` array (s since its last sighting of the ball)."""
        super().__init__(num_envs)
        if threshold <= 0.0 or hold < 0.0:
            raise ValueError(f"threshold must be > 0 and hold >= 0, got {threshold}, {hold}")
        if search is not None and (getattr(search, "num_envs", None) != num_envs or not hasattr(search, "seen")):
            raise ValueError(f"the search layer must drive {num_envs} robots and report 'seen', got {search!r}")
        self.search = search if search is not None else RandomWalkSearch(num_envs, seed=seed)
        self.obstacle = LearnedObstacleBehaviour(num_envs, actor, meta)
        self.threshold, self.hold = float(threshold), float(hold)
        self.since_blocked = np.full(num_envs, np.inf)  # s since the range was last below threshold
        self.active = np.zeros(num_envs, dtype=bool)

    def restart(self, rows: np.ndarray) -> None:
        super().restart(rows)
        self.since_blocked[rows], self.active[rows] = np.inf, False

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        # the layers keep their own clocks and restarts; this module only arbitrates at their decisions
        decide = self.calls % EVERY == 0
        search_cmd = self.search(tensordict)["command"].double().numpy().copy()
        # the obstacle layer reads the range, the gyro and (an echo-memory actor) the IMU orientation
        inputs = tensordict.select("range", "angular_velocity", "orientation", "is_init", strict=False).clone(False)
        inputs.set("beacon", torch.tensor(VIRTUAL_BEACON).expand(self.num_envs, 3).clone())
        obstacle_cmd = self.obstacle(inputs)["command"].double().numpy()
        is_init = tensordict.get("is_init", None)
        if is_init is not None and bool(is_init.any()):
            self.restart(is_init.reshape(self.num_envs).numpy())
        if decide:
            distance = tensordict.get("range").reshape(self.num_envs).double().numpy()
            self.since_blocked = np.where(distance < self.threshold, 0.0, self.since_blocked + DECISION_DT)
            homing = self.search.seen <= MEMORY
            self.active = (self.since_blocked <= self.hold) & ~homing
            low, high = self.obstacle.low, self.obstacle.high
            self.command[:] = np.where(self.active[:, None], obstacle_cmd, np.clip(search_cmd, low, high))
        self.calls += 1
        tensordict.set("command", torch.as_tensor(self.command, dtype=torch.float32))
        return tensordict

