"""The behaviour layer of issue 11 item 2 (report §3.2.4, Fig. 3.9): a TorchRL env whose action is the
motion command of the frozen locomotion DNN-CPG, held for :data:`HOLD_STEPS` control steps.

One behaviour step of :class:`BehaviourEnv`:

1. the action ``a`` in ``[-1, 1]^2`` is mapped affinely onto the command box ``[low, high]``
   (:func:`command_from_action`; default ``v_forward`` 0..0.1 m/s, ``yaw_rate`` -0.5..0.5 rad/s, the
   range the pre-trained DNN-CPG tracks: ``meped_rl.envs.command``, README's locomotion table), so the
   behaviour can only ask for what the locomotion policy supports;
2. for ``hold_steps`` control steps (50 Hz) the command is written into the locomotion env's
   ``command`` and the frozen DNN-CPG actor (no gradient, ``requires_grad=False``) turns it into the
   joint targets of the arena env (``make_env("obstacles" | "search")``);
3. the episode of a robot ends at its first success (``terminated``), fall (``terminated``), collision
   (``terminated``, only with ``collision_ends_episode``) or time limit (``truncated``) inside the hold;
   its observation and reward stop there (a robot that fell or timed out is restarted by the locomotion
   env at once, and again by this env's reset).

**[choose] Training ends an episode at its first collision** (``collision_ends_episode``, the recipe's
default): with the penalty paid once instead of at every step against a wall, walking toward the goal is
worth more than standing still from any start (10 per m of progress against 5 for the contact), where
with per-step penalties a 10-minute run learnt to stand still (no progress, no collision). The evaluation
(``meped_rl.behaviours.evaluation``) lets episodes run on after contacts and counts them.

**[choose] hold_steps = 10 (0.2 s, 5 Hz)**: the scripted baselines' rate (``baselines.BEHAVIOUR_RATE``),
a third of a trot period at 0.6 s, so one command lasts long enough for the CPG's rhythm and amplitude to
follow it (the DNN-CPG's omega/mu respond within a step, the base's speed within about a gait period),
and below the OV7670's 15 frames/s at 64x48, so a camera behaviour reads a fresh frame at every
decision. At 0.1 m/s the base moves 2 cm per behaviour step, small against the range finder's
0.45 m avoidance distance. A 60 s episode is 300 behaviour steps.

Observations (the behaviour actor reads :data:`ACTOR_KEYS`): ``range_history`` ``[B, K]`` (the range
finder at the last ``K`` = :data:`HISTORY` behaviour steps, 3.2 s, oldest first, the reset reading
repeated at the start) and ``action_history`` ``[B, 2 K]`` (the last ``K`` actions, zeros at reset): the
sensor sees only ahead, so these are the memory of what was ahead and of how the robot turned since --
what the scripted baseline keeps in its state machine (a turn of 1 s, then 3 s walking on); ``beacon``
(``[cos b, sin b, d]`` of the goal, obstacles task) and ``angular_velocity`` (gyro, body frame).
For a critic only: ``obstacle_privileged`` ``[B, 9]``, the nearest three obstacles (walls included) as
``[cos b, sin b, clearance]`` (:func:`meped_rl.envs.arena.nearest_obstacles`). And ``success``,
``collision`` (any control step of the hold in contact), ``progress`` (m the goal distance fell over the
step) for logging.
The reward is :func:`meped_rl.envs.arena.behaviour_reward` (``reward_terms`` holds its terms).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.arena import (
    BEHAVIOUR_TIME_LIMIT,
    REWARD_TERMS,
    RewardWeights,
    behaviour_reward,
    nearest_obstacles,
)
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor

HOLD_STEPS = 10  # control steps per behaviour step (module docstring)
_LATCHED = ("beacon", "angular_velocity", "range", "base_pos", "base_quat")
HISTORY = 16  # behaviour steps of range readings and of actions in the observation (3.2 s)
COMMAND_LOW = (0.0, -0.5)  # (m/s, rad/s)
COMMAND_HIGH = (0.1, 0.5)
ACTOR_KEYS: tuple[str, ...] = ("range_history", "action_history", "beacon", "angular_velocity")
PRIVILEGED_KEYS: tuple[str, ...] = ("obstacle_privileged",)
NEAREST = 3  # obstacles in obstacle_privileged


def check_command_box(low: Sequence[float], high: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """The command box ``low``/``high`` (``[v_forward, yaw_rate]``) as arrays, ``ValueError`` unless
    ``low < high`` inside ``FORWARD_LIMITS`` / ``YAW_RATE_LIMITS``."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != (2,) or hi.shape != (2,):
        raise ValueError(f"command low/high must be [v_forward, yaw_rate] pairs, got {list(lo)} and {list(hi)}")
    for k, (name, (a, b)) in enumerate((("v_forward", FORWARD_LIMITS), ("yaw_rate", YAW_RATE_LIMITS))):
        if not (a <= lo[k] < hi[k] <= b):
            raise ValueError(f"command {name} range [{lo[k]}, {hi[k]}] must satisfy {a} <= low < high <= {b}")
    return lo, hi


def command_from_action(action: torch.Tensor, low: np.ndarray, high: np.ndarray) -> torch.Tensor:
    """``[..., 2]`` actions in ``[-1, 1]`` (clamped) -> commands in ``[low, high]`` (affine)."""
    lo = torch.as_tensor(low, dtype=torch.float32)
    hi = torch.as_tensor(high, dtype=torch.float32)
    return lo + (action.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo)


def load_locomotion(env: EnvBase, checkpoint: str | Path) -> DNNCPGActor:
    """The frozen locomotion DNN-CPG of ``checkpoint`` (a pre-training or ``export_actor`` file) sized for
    ``env``, in eval mode with ``requires_grad=False``."""
    from meped_rl.training.pretrain import load_pretrained_core

    actor = make_dnn_cpg_actor(env, core=load_pretrained_core(checkpoint))
    actor.eval()
    actor.requires_grad_(False)
    return actor


class BehaviourEnv(EnvBase):
    """Behaviour steps over the frozen locomotion DNN-CPG (module docstring).

    Args:
        task: ``obstacles`` (the learned behaviour of this module's keys).
        locomotion: the locomotion checkpoint path, or a ready ``DNNCPGActor`` (any module reading the
            arena env's keys and writing ``action``, e.g. a step counter in a test).
        num_envs: robots, robot ``i`` seeded ``seed + i``.
        hold_steps: control steps per behaviour step.
        time_limit: s, a multiple of ``hold_steps`` control steps.
        command_low, command_high: the command box the action maps onto.
        weights: :class:`~meped_rl.envs.arena.RewardWeights` (or a mapping of its fields).
    """

    def __init__(self, task: str = "obstacles", locomotion: str | Path | torch.nn.Module = "",
                 num_envs: int = 1, seed: int = 0, variant: str = "simplified", hold_steps: int = HOLD_STEPS,
                 time_limit: float = BEHAVIOUR_TIME_LIMIT, command_low: Sequence[float] = COMMAND_LOW,
                 command_high: Sequence[float] = COMMAND_HIGH,
                 weights: RewardWeights | Mapping[str, float] | None = None, collision_ends_episode: bool = False,
                 threads: int = 1) -> None:
        if task != "obstacles":
            raise ValueError(f"BehaviourEnv learns the 'obstacles' task (beacon + range), got {task!r}")
        if not isinstance(hold_steps, int) or hold_steps < 1:
            raise ValueError(f"hold_steps must be an integer >= 1, got {hold_steps!r}")
        steps = time_limit / CONTROL_TIMESTEP
        if abs(steps - round(steps)) > 1e-6 or round(steps) % hold_steps:
            raise ValueError(f"time_limit {time_limit} s must be a multiple of hold_steps x {CONTROL_TIMESTEP} s "
                             f"= {hold_steps * CONTROL_TIMESTEP} s")
        super().__init__(batch_size=torch.Size([num_envs]))
        self.task, self.hold_steps, self.variant = task, hold_steps, variant
        self.collision_ends_episode = bool(collision_ends_episode)
        self.episode_steps = int(round(steps)) // hold_steps
        self.low, self.high = check_command_box(command_low, command_high)
        self.weights = weights if isinstance(weights, RewardWeights) else RewardWeights(**(weights or {}))
        self.inner = make_env(task, variant, seed=seed, num_envs=num_envs, time_limit=time_limit, threads=threads)
        if isinstance(locomotion, torch.nn.Module):
            self.locomotion = locomotion
        else:
            if not str(locomotion):
                raise ValueError("locomotion must name a locomotion DNN-CPG checkpoint (or be a module)")
            self.locomotion = load_locomotion(self.inner, locomotion)
        if isinstance(self.locomotion, DNNCPGActor):
            self.inner.append_transform(self.locomotion.make_tensordict_primer())
        n = num_envs
        self._inner_td: TensorDictBase | None = None
        self._range = np.zeros((n, HISTORY), dtype=np.float32)
        self._actions = np.zeros((n, HISTORY, 2), dtype=np.float32)
        self._distance = np.zeros(n)
        self.observation_spec = Composite(
            range_history=Unbounded(shape=(n, HISTORY)), action_history=Bounded(-1.0, 1.0, shape=(n, 2 * HISTORY)),
            beacon=Unbounded(shape=(n, 3)), angular_velocity=Unbounded(shape=(n, 3)),
            obstacle_privileged=Unbounded(shape=(n, 3 * NEAREST)),
            progress=Unbounded(shape=(n, 1)),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool),
            collision=Categorical(2, shape=(n, 1), dtype=torch.bool),
            reward_terms=Composite({k: Unbounded(shape=(n, 1)) for k in REWARD_TERMS}, shape=(n,)),
            shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 2))
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,))
        self.reward_spec = Unbounded(shape=(n, 1))

    # ---- helpers ---------------------------------------------------------------------------------
    def _observation(self, extra: dict[str, torch.Tensor], layouts: list) -> TensorDictBase:
        inner = self._inner_obs
        pos, quat = inner["base_pos"].double().numpy(), inner["base_quat"].double().numpy()
        nearest = np.stack([nearest_obstacles(layout, p, q, NEAREST).reshape(-1)
                            for layout, p, q in zip(layouts, pos, quat, strict=True)])
        out = {"range_history": torch.from_numpy(self._range.copy()),
               "action_history": torch.from_numpy(self._actions.reshape(len(pos), -1).copy()),
               "beacon": inner["beacon"].clone(), "angular_velocity": inner["angular_velocity"].clone(),
               "obstacle_privileged": torch.as_tensor(nearest, dtype=torch.float32)}
        out.update(extra)
        return TensorDict(out, batch_size=self.batch_size)

    def _set_obs(self, rows: np.ndarray, source: TensorDictBase) -> None:
        """Latch the inner observation of ``rows`` from ``source`` (one control step's output)."""
        for key in _LATCHED:
            self._inner_obs[key][rows] = source[key][rows]

    # ---- EnvBase API -----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or self._inner_td is None:
            rows = np.arange(n)
            self._inner_td = self.inner.reset()
        else:
            rows = np.flatnonzero(mask.reshape(n).numpy())
            request = self._inner_td.clone(False)
            request.set("_reset", mask.reshape(n, 1).clone())
            self._inner_td = self.inner.reset(request)
        self._inner_obs = {k: self._inner_td[k].clone() for k in _LATCHED}
        reading = self._inner_obs["range"].numpy()
        self._range[rows] = reading[rows]
        self._actions[rows] = 0.0
        self._distance[rows] = self._inner_obs["beacon"][rows, 2].double().numpy()
        zeros = torch.zeros((n, 1), dtype=torch.bool)
        return self._observation({"progress": torch.zeros((n, 1)), "success": zeros, "collision": zeros.clone(),
                                  "reward_terms": TensorDict({k: torch.zeros((n, 1)) for k in REWARD_TERMS}, [n]),
                                  "done": zeros.clone(), "terminated": zeros.clone(), "truncated": zeros.clone()},
                                 self._layouts())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        action = tensordict.get("action").reshape(n, 2).to(torch.float32)
        if not bool(torch.isfinite(action).all()):
            raise ValueError("behaviour action contains NaN or inf")
        command = command_from_action(action, self.low, self.high)
        ended = np.zeros(n, dtype=bool)
        success, fell, truncated = ended.copy(), ended.copy(), ended.copy()
        contact_steps = np.zeros(n)
        layouts = self._layouts()  # a robot restarted inside the hold keeps its episode's layout here
        inner = self._inner_td
        for _ in range(self.hold_steps):
            inner.set("command", command.clone())
            with torch.no_grad():
                inner = self.locomotion(inner)
            out, inner = self.inner.step_and_maybe_reset(inner)
            nxt = out["next"]
            live = ~ended
            hit = nxt["collision"][:, 0].numpy() & live
            contact_steps += hit
            won = nxt["success"][:, 0].numpy() & live
            fall = nxt["terminated"][:, 0].numpy() & live & ~won
            timeout = nxt["truncated"][:, 0].numpy() & live & ~won & ~fall
            newly = won | fall | timeout | (hit & self.collision_ends_episode)
            self._set_obs(np.flatnonzero(live), nxt)  # the last observation of every robot still running
            success |= won
            fell |= fall
            truncated |= timeout
            ended |= newly
        self._inner_td = inner
        self._range[:, :-1] = self._range[:, 1:]
        self._range[:, -1] = self._inner_obs["range"][:, 0].numpy()
        self._actions[:, :-1] = self._actions[:, 1:]
        self._actions[:, -1] = action.clamp(-1.0, 1.0).numpy()
        distance = self._inner_obs["beacon"][:, 2].double().numpy()
        progress = self._distance - distance
        self._distance = distance
        reward, terms = behaviour_reward(progress, success, contact_steps > 0, fell, self._range[:, -1], self.weights)
        terminated = success | fell | ((contact_steps > 0) & self.collision_ends_episode)
        as_col = lambda x, dtype=torch.float32: torch.as_tensor(x[:, None], dtype=dtype)  # noqa: E731
        return self._observation({
            "progress": as_col(progress), "success": as_col(success, torch.bool),
            "collision": as_col(contact_steps > 0, torch.bool),
            "reward_terms": TensorDict({k: as_col(v) for k, v in terms.items()}, [n]),
            "reward": as_col(reward), "terminated": as_col(terminated, torch.bool),
            "truncated": as_col(truncated & ~terminated, torch.bool),
            "done": as_col(terminated | truncated, torch.bool)}, layouts)

    def _layouts(self) -> list:
        return [robot.task.layout for robot in self.inner.base_env.robots]

    def _set_seed(self, seed: int | None) -> None:
        self.inner.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.inner.close(raise_if_closed=raise_if_closed)
        super().close(raise_if_closed=raise_if_closed)
