"""The behaviour layer (report §3.2.4, Fig. 3.9): a TorchRL env whose action is the
motion command of the frozen locomotion DNN-CPG, held for :data:`HOLD_STEPS` control steps.

:class:`BehaviourLayerEnv` is that env for any :class:`Sensor`: the sensor names the arena task, the inner keys it
latches and its observation keys, and keeps the state behind them (histories, memories, a camera); the env holds
the command, ends the episodes, pays the reward and checks the seeds. :class:`BehaviourEnv` is it on a
:class:`RangeSensor` (the obstacle negotiation: the range finder, its echo memory, the goal beacon),
``meped_rl.behaviours.search.SearchEnv`` on a ``CameraSensor`` (the object search: the head camera and its
detector).

One behaviour step:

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

**[choose] The obstacle behaviour's collision penalty is paid per counted collision**, the evaluation's contact
onset (``meped_rl.behaviours.evaluation.CollisionCounter``: a contact after 0.5 s clear), not per step in
contact: with per-step penalties a 10-minute run learnt to stand still (no progress, no collision). (The
search env pays it per behaviour step in contact: ``collision_onsets=False``.)
``collision_ends_episode`` ends the episode at the first contact (the recipe does so for the first part of
training, then lets episodes run on so the actor meets the states after a contact and learns to get
away: ``recipes/train_behaviour.py``'s ``env.contact_curriculum``). The evaluation lets episodes run on
after contacts and counts them the same way.

**[choose] hold_steps = 10 (0.2 s, 5 Hz)**: the scripted baselines' rate (``baselines.BEHAVIOUR_RATE``),
a third of a trot period at 0.6 s, so one command lasts long enough for the CPG's rhythm and amplitude to
follow it (the DNN-CPG's omega/mu respond within a step, the base's speed within about a gait period),
and below the OV7670's 15 frames/s at 64x48, so a camera behaviour reads a fresh frame at every
decision. At 0.1 m/s the base moves 2 cm per behaviour step, small against the range finder's
0.45 m avoidance distance. A 60 s episode is 300 behaviour steps.

The :class:`RangeSensor`'s observations (the behaviour actor reads :data:`ACTOR_KEYS`): ``range_history``
``[B, K]`` (the range finder at the last ``K`` = :data:`HISTORY` behaviour steps, 3.2 s, oldest first, the reset reading
repeated at the start) and ``action_history`` ``[B, 2 K]`` (the last ``K`` actions, zeros at reset): the
sensor sees only ahead, so these are the memory of what was ahead and of how the robot turned since --
what the scripted baseline keeps in its state machine (a turn of 1 s, then 3 s walking on); ``beacon``
(``[cos b, sin b, d]`` of the goal, obstacles task) and ``angular_velocity`` (gyro, body frame).
``echo_memory`` ``[B, 3 N]`` (:class:`EchoMemory`, N = :data:`ECHO_POINTS`): the nearest remembered echoes
of the range finder in the current body frame, ``[x, y, 1]`` each (zeros where fewer are remembered).
For a critic only: ``obstacle_privileged`` ``[B, 9]``, the nearest three obstacles (walls included) as
``[cos b, sin b, clearance]`` (:func:`meped_rl.envs.arena.nearest_obstacles`). And ``success``,
``collision`` (any control step of the hold in contact), ``progress`` (m the goal distance fell over the
step) for logging.
The reward is :func:`meped_rl.envs.arena.behaviour_reward` (``reward_terms`` holds its terms); its
``clearance`` term reads the nearest obstacle's clearance (``obstacle_privileged``'s first row).

**[choose] The echo memory** (from a diagnosis of the contacts): on 50 unseen layouts 285 of 325 contacts of
the Braitenberg baseline over the calibrated DNN-CPG were a front shin touching an obstacle 60-90 deg to the
side -- an obstacle the 15 deg cone had seen or passed seconds earlier and no longer sees. The range
history says when something was ahead, not where it is now. :class:`EchoMemory` dead-reckons each echo
(the range reading's point on the sensor's axis, up to :data:`ECHO_RANGE`) from onboard signals only --
the IMU's heading and the commanded forward speed (the robot has no speed sensor; the calibrated
DNN-CPG tracks it within ~5 %, and it cannot walk backwards: measured 0.0002 m/s for -0.05..-0.1 m/s) --
keeps them :data:`ECHO_STEPS` behaviour steps (12.8 s: passing the 1.2 m wall at 0.1 m/s takes 12 s),
and shows the actor the :data:`ECHO_POINTS` nearest in today's body frame: where the obstacle beside the
leg is.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, TensorSpec, Unbounded
from torchrl.envs import EnvBase

from meped_rl.behaviours.evaluation import CollisionCounter
from meped_rl.behaviours.locomotion import load_locomotion
from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.arena import (
    BEHAVIOUR_TIME_LIMIT,
    OBSTACLE_REWARD_TERMS,
    RewardWeights,
    behaviour_reward,
    nearest_obstacles,
)
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS, heading_yaw
from meped_rl.envs.seeds import check_training_seeds
from meped_rl.modules.actor import DNNCPGActor

HOLD_STEPS = 10  # control steps per behaviour step (module docstring)
HISTORY = 16  # behaviour steps of range readings and of actions in the observation (3.2 s)
COMMAND_LOW = (0.0, -0.5)  # (m/s, rad/s)
COMMAND_HIGH = (0.1, 0.5)
ACTOR_KEYS: tuple[str, ...] = ("range_history", "action_history", "beacon", "angular_velocity")
PRIVILEGED_KEYS: tuple[str, ...] = ("obstacle_privileged",)
NEAREST = 3  # obstacles in obstacle_privileged
ECHO_KEY = "echo_memory"
#: The actor keys with the echo memory (the recipe's default; ACTOR_KEYS stays the key set of older checkpoints).
MEMORY_ACTOR_KEYS: tuple[str, ...] = (*ACTOR_KEYS, ECHO_KEY)
ECHO_POINTS = 8  # remembered echoes in the observation (nearest first)
ECHO_STEPS = 64  # behaviour steps an echo is remembered (12.8 s)
ECHO_RANGE = 1.0  # m: farther readings leave no echo (the avoidance acts within ~0.5 m)
SENSOR_OFFSET = 0.062  # m, the range finder's site ahead of the base centre (both variants' MJCF)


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


class EchoMemory:
    """Dead-reckoned echoes of the range finder (module docstring), per robot, in an odometry frame whose
    origin is the robot's reset position (axes: the IMU's heading reference).

    :meth:`integrate` advances the odometry pose by one control step (``theta`` = the IMU's heading now,
    then ``xy += v dt [cos theta, sin theta]``). [choose] The heading, not the integral of the 50 Hz gyro
    samples: turning in place at 0.5 rad/s those read 13 % low (1.285 against 1.483 rad in 3 s over the
    calibrated DNN-CPG, the free joint's own angular velocity alike) -- likely an aliasing: the gait's 0.6 s
    period is 30 control steps exactly, so the samples keep hitting the same phases of the stride's yaw motion
    (not checked at the 2 ms substep rate); the IMU's orientation output gives the heading itself.
    Translation is the untracked error: turning in place the base drifts ~4 cm in 3 s. :meth:`record` shifts the
    ring of :data:`ECHO_STEPS` echoes by one behaviour step and stores the reading's point ``xy + (SENSOR_OFFSET +
    r) [cos theta, sin theta]`` where ``r <= ECHO_RANGE`` (none otherwise); :meth:`observation` gives the ``points``
    nearest in the current body frame as ``[x, y, 1]`` rows, zeros where fewer are remembered.
    """

    def __init__(self, num_envs: int, points: int = ECHO_POINTS, steps: int = ECHO_STEPS,
                 max_range: float = ECHO_RANGE) -> None:
        if not (points >= 1 and steps >= 1 and max_range > 0.0):
            raise ValueError(f"EchoMemory needs points >= 1, steps >= 1, max_range > 0; got {points}, {steps}, "
                             f"{max_range}")
        self.points, self.max_range = int(points), float(max_range)
        self.pose = np.zeros((num_envs, 3))  # x, y (m), theta (rad) in the odometry frame
        self.echoes = np.full((num_envs, int(steps), 2), np.nan)  # oldest first; NaN: no echo

    def reset(self, rows: np.ndarray, heading: np.ndarray) -> None:
        """Forget robots ``rows`` (an index or boolean array): at the origin with ``heading [len(rows)]`` (rad),
        no echoes."""
        self.pose[rows, :2] = 0.0
        self.pose[rows, 2] = heading
        self.echoes[rows] = np.nan

    def integrate(self, forward_speed: np.ndarray, heading: np.ndarray, dt: float,
                  rows: np.ndarray | None = None) -> None:
        """One control step of ``dt`` s at ``forward_speed`` (m/s, commanded) ending at ``heading`` (rad, the
        IMU's), ``[B]`` each, for ``rows`` (all when ``None``)."""
        rows = slice(None) if rows is None else rows
        theta = np.asarray(heading, dtype=np.float64)[rows]
        step = np.asarray(forward_speed, dtype=np.float64)[rows] * dt
        self.pose[rows, 0] += step * np.cos(theta)
        self.pose[rows, 1] += step * np.sin(theta)
        self.pose[rows, 2] = theta

    def record(self, range_: np.ndarray, rows: np.ndarray | None = None) -> None:
        """Append the echo of ``range_ [B]`` (m) at the current pose of ``rows`` (all when ``None``), dropping
        their oldest."""
        rows = slice(None) if rows is None else rows
        r = np.asarray(range_, dtype=np.float64).reshape(-1)[rows]
        pose = self.pose[rows]
        point = pose[:, :2] + (SENSOR_OFFSET + r)[:, None] * np.stack((np.cos(pose[:, 2]), np.sin(pose[:, 2])), 1)
        point[r > self.max_range] = np.nan
        ring = self.echoes[rows]
        ring[:, :-1] = ring[:, 1:]
        ring[:, -1] = point
        self.echoes[rows] = ring

    def observation(self) -> np.ndarray:
        """``[B, 3 points]`` float32: the nearest echoes in the body frame (x ahead, y left), ``[x, y, 1]``."""
        delta = self.echoes - self.pose[:, None, :2]
        c, s = np.cos(self.pose[:, 2])[:, None], np.sin(self.pose[:, 2])[:, None]
        body = np.stack((c * delta[..., 0] + s * delta[..., 1], -s * delta[..., 0] + c * delta[..., 1]), axis=-1)
        distance = np.where(np.isnan(body[..., 0]), np.inf, np.hypot(body[..., 0], body[..., 1]))
        order = np.argsort(distance, axis=1, kind="stable")[:, :self.points]
        nearest = np.take_along_axis(body, order[..., None], axis=1)
        present = np.isfinite(np.take_along_axis(distance, order, axis=1))
        out = np.concatenate((np.where(present[..., None], nearest, 0.0), present[..., None]), axis=-1)
        return out.reshape(len(out), -1).astype(np.float32)


@dataclass
class HoldOutcome:
    """What happened to each robot ``[n]`` during one behaviour step's hold (:func:`hold_command`): its episode
    ended by a success, a fall or the time limit, the number of control steps in contact, and whether it ended
    at all (any of those, or a contact when contacts end episodes)."""

    success: np.ndarray
    fell: np.ndarray
    truncated: np.ndarray
    contact_steps: np.ndarray
    ended: np.ndarray


def hold_command(inner: EnvBase, inner_td: TensorDictBase, locomotion: nn.Module, command: torch.Tensor,
                 hold_steps: int, collision_ends_episode: bool,
                 on_step: Callable[[TensorDictBase, np.ndarray, np.ndarray], None]) -> tuple[TensorDictBase,
                                                                                          HoldOutcome]:
    """Hold the locomotion ``command [n, 2]`` for ``hold_steps`` control steps of the ``inner`` env from
    ``inner_td``: the frozen ``locomotion`` DNN-CPG acts each step, the inner env restarts a robot whose inner
    episode ends. ``on_step(next, live, hit)`` sees each step's output with the robots whose behaviour step is
    still running (``live``) and those in contact (``hit``), before the step's endings are counted. Returns the
    inner tensordict to go on from and the :class:`HoldOutcome`."""
    n = command.shape[0]
    ended = np.zeros(n, dtype=bool)
    outcome = HoldOutcome(ended.copy(), ended.copy(), ended.copy(), np.zeros(n), ended)
    for _ in range(hold_steps):
        inner_td.set("command", command.clone())
        with torch.no_grad():
            inner_td = locomotion(inner_td)
        out, inner_td = inner.step_and_maybe_reset(inner_td)
        nxt = out["next"]
        live = ~ended
        hit = nxt["collision"][:, 0].numpy() & live
        outcome.contact_steps += hit
        won = nxt["success"][:, 0].numpy() & live
        fall = nxt["terminated"][:, 0].numpy() & live & ~won
        timeout = nxt["truncated"][:, 0].numpy() & live & ~won & ~fall
        on_step(nxt, live, hit)
        outcome.success |= won
        outcome.fell |= fall
        outcome.truncated |= timeout
        ended |= won | fall | timeout | (hit & collision_ends_episode)
    return inner_td, outcome


class Sensor:
    """What a behaviour perceives, for :class:`BehaviourLayerEnv`: the inner arena task it runs on, the inner keys
    it latches, its observation keys and the state behind them. The env calls, per robot batch of ``n``:

    - :meth:`bind` once, with the inner env (built for :attr:`task`);
    - :meth:`reset` when robots ``rows`` (an index array) start an episode, after the env latched every robot's
      inner observation afresh;
    - per behaviour step: :meth:`start_step` before the hold, :meth:`hold_step` after each of its control steps
      (after the env latched the robots still running), :meth:`end_step` after it with the step's action;
    - :meth:`observation` after a reset and after each step, :meth:`clearance` after each step, :meth:`close`.

    ``latched`` is the env's dict of the inner keys :attr:`latched` (and ``range`` and :attr:`goal`): each robot's
    values at its last control step inside its episode. Every method has a no-op default but :meth:`specs`,
    :meth:`observation` and :meth:`reset`.
    """

    #: The inner arena task (``make_env(task)``).
    task: str = ""
    #: Inner keys the observation reads, latched at each robot's last control step inside its episode.
    latched: tuple[str, ...] = ()
    #: The latched inner key whose column 2 is the distance (m) to the goal; progress is the fall of it.
    goal: str = ""
    #: The reward's terms (``meped_rl.envs.arena.REWARD_TERMS``, or ``OBSTACLE_REWARD_TERMS`` with a clearance).
    reward_terms: tuple[str, ...] = ()

    def bind(self, inner: EnvBase) -> None:
        """The inner env (its batch size is the env's)."""

    def specs(self) -> dict[str, TensorSpec]:
        """The specs of the keys :meth:`observation` writes."""
        raise NotImplementedError

    def reset(self, rows: np.ndarray, latched: dict[str, torch.Tensor]) -> None:
        raise NotImplementedError

    def start_step(self) -> None:
        """A behaviour step's hold is about to start."""

    def hold_step(self, nxt: TensorDictBase, live: np.ndarray, command: torch.Tensor) -> None:
        """One control step's inner output ``nxt`` under ``command [n, 2]``, ``live [n]`` the robots whose
        behaviour step still runs."""

    def end_step(self, action: np.ndarray, latched: dict[str, torch.Tensor]) -> None:
        """The hold is over; ``action [n, 2]`` (clamped to ``[-1, 1]``) was the step's."""

    def observation(self, latched: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def clearance(self) -> np.ndarray | None:
        """``[n]`` the nearest obstacle's clearance (m) for the reward's ``clearance`` term, ``None``: no such
        term."""
        return None

    def close(self) -> None:
        """Release what :meth:`bind` acquired."""


class RangeSensor(Sensor):
    """The obstacle negotiation's perception (module docstring) on the ``obstacles`` task: ``range_history``,
    ``action_history``, ``beacon``, ``angular_velocity``, ``echo_memory`` (:class:`EchoMemory`) and, for a critic,
    ``obstacle_privileged`` (whose first clearance is the reward's ``clearance`` term)."""

    task, goal, reward_terms = "obstacles", "beacon", OBSTACLE_REWARD_TERMS
    latched = ("beacon", "angular_velocity", "range", "base_pos", "base_quat", "orientation")

    def bind(self, inner: EnvBase) -> None:
        self.inner = inner
        n = self.n = inner.batch_size[0]
        self.range = np.zeros((n, HISTORY), dtype=np.float32)
        self.actions = np.zeros((n, HISTORY, 2), dtype=np.float32)
        self.memory = EchoMemory(n)
        self.nearest = np.zeros((n, 3 * NEAREST))
        self._layouts = self.layouts()

    def specs(self) -> dict[str, TensorSpec]:
        n = self.n
        return {"range_history": Unbounded(shape=(n, HISTORY)),
                "action_history": Bounded(-1.0, 1.0, shape=(n, 2 * HISTORY)),
                "beacon": Unbounded(shape=(n, 3)), "angular_velocity": Unbounded(shape=(n, 3)),
                "obstacle_privileged": Unbounded(shape=(n, 3 * NEAREST)),
                ECHO_KEY: Unbounded(shape=(n, 3 * ECHO_POINTS))}

    def layouts(self) -> list:
        """Every robot's arena layout now."""
        return [robot.task.layout for robot in self.inner.base_env.robots]

    def _measure_nearest(self, layouts: list, latched: dict[str, torch.Tensor]) -> None:
        """``nearest_obstacles`` of every robot's latched pose in its layout."""
        pos, quat = latched["base_pos"].double().numpy(), latched["base_quat"].double().numpy()
        self.nearest = np.stack([nearest_obstacles(layout, p, q, NEAREST).reshape(-1)
                                 for layout, p, q in zip(layouts, pos, quat, strict=True)])

    def reset(self, rows: np.ndarray, latched: dict[str, torch.Tensor]) -> None:
        reading = latched["range"].numpy()
        self.range[rows] = reading[rows]
        self.actions[rows] = 0.0
        self.memory.reset(rows, heading_yaw(latched["orientation"].double().numpy())[rows])
        self.memory.record(reading[:, 0], rows)
        self._measure_nearest(self.layouts(), latched)

    def start_step(self) -> None:
        self._layouts = self.layouts()  # a robot restarted inside the hold keeps its episode's layout here

    def hold_step(self, nxt: TensorDictBase, live: np.ndarray, command: torch.Tensor) -> None:
        self.memory.integrate(command[:, 0].numpy(), heading_yaw(nxt["orientation"].double().numpy()), CONTROL_TIMESTEP,
                              rows=live)

    def end_step(self, action: np.ndarray, latched: dict[str, torch.Tensor]) -> None:
        self.range[:, :-1] = self.range[:, 1:]
        self.range[:, -1] = latched["range"][:, 0].numpy()
        self.actions[:, :-1] = self.actions[:, 1:]
        self.actions[:, -1] = action
        self.memory.record(self.range[:, -1])
        self._measure_nearest(self._layouts, latched)

    def observation(self, latched: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {"range_history": torch.from_numpy(self.range.copy()),
                "action_history": torch.from_numpy(self.actions.reshape(self.n, -1).copy()),
                "beacon": latched["beacon"].clone(), "angular_velocity": latched["angular_velocity"].clone(),
                "obstacle_privileged": torch.as_tensor(self.nearest, dtype=torch.float32),
                ECHO_KEY: torch.from_numpy(self.memory.observation())}

    def clearance(self) -> np.ndarray:
        return self.nearest[:, 2]


class BehaviourLayerEnv(EnvBase):
    """Behaviour steps over the frozen locomotion DNN-CPG (module docstring) on what ``sensor`` perceives.

    Args:
        sensor: a fresh :class:`Sensor` (the env binds it to its inner env ``make_env(sensor.task)``).
        locomotion: the locomotion checkpoint path, or a ready ``DNNCPGActor`` (any module reading the
            arena env's keys and writing ``action``, e.g. a step counter in a test).
        num_envs: robots, robot ``i`` seeded ``seed + i``.
        seed: the first robot's seed.
        training: the env serves a training run (the default): ``seed .. seed + num_envs - 1``, and every seed
            :meth:`set_seed` is given later, must lie in :data:`~meped_rl.envs.seeds.TRAINING_SEEDS`
            (``ValueError`` otherwise: the evaluation layouts stay unseen). ``False`` for an evaluation, on any
            seeds (:data:`~meped_rl.envs.seeds.EVALUATION_SEEDS` among them).
        hold_steps: control steps per behaviour step.
        time_limit: s, a multiple of ``hold_steps`` control steps.
        command_low, command_high: the command box the action maps onto.
        weights: :class:`~meped_rl.envs.arena.RewardWeights` (or a mapping of its fields).
        collision_ends_episode: a control step in contact ends the robot's episode (``terminated``).
        collision_onsets: the reward's ``collision`` term is paid per counted collision (the evaluation's
            ``CollisionCounter`` onset, module docstring); ``False``: per behaviour step with any contact.

    The output: the sensor's keys, ``progress`` (m the goal distance fell over the step), ``success``,
    ``collision`` (any control step of the hold in contact), ``reward_terms``, ``reward``, ``done``,
    ``terminated``, ``truncated``.
    """

    def __init__(self, sensor: Sensor, locomotion: str | Path | torch.nn.Module = "", num_envs: int = 1,
                 seed: int = 0, variant: str = "simplified", hold_steps: int = HOLD_STEPS,
                 time_limit: float = BEHAVIOUR_TIME_LIMIT, command_low: Sequence[float] = COMMAND_LOW,
                 command_high: Sequence[float] = COMMAND_HIGH,
                 weights: RewardWeights | Mapping[str, float] | None = None, collision_ends_episode: bool = False,
                 threads: int = 1, training: bool = True, collision_onsets: bool = True) -> None:
        if not isinstance(training, bool):
            raise ValueError(f"{type(self).__name__}: training must be true or false, got {training!r}")
        if training:
            check_training_seeds(seed, num_envs)
        if not isinstance(hold_steps, int) or hold_steps < 1:
            raise ValueError(f"hold_steps must be an integer >= 1, got {hold_steps!r}")
        steps = time_limit / CONTROL_TIMESTEP
        if abs(steps - round(steps)) > 1e-6 or round(steps) % hold_steps:
            raise ValueError(f"time_limit {time_limit} s must be a multiple of hold_steps x {CONTROL_TIMESTEP} s "
                             f"= {hold_steps * CONTROL_TIMESTEP} s")
        super().__init__(batch_size=torch.Size([num_envs]))
        self.sensor, self.task, self.hold_steps, self.variant = sensor, sensor.task, hold_steps, variant
        self.for_training = training  # not `training`: nn.Module's train/eval flag
        self.collision_ends_episode = bool(collision_ends_episode)
        self.collision_onsets = bool(collision_onsets)
        self.episode_steps = int(round(steps)) // hold_steps
        self.low, self.high = check_command_box(command_low, command_high)
        self.weights = weights if isinstance(weights, RewardWeights) else RewardWeights(**(weights or {}))
        self.inner = make_env(sensor.task, variant, seed=seed, num_envs=num_envs, time_limit=time_limit,
                              threads=threads)
        if isinstance(locomotion, torch.nn.Module):
            self.locomotion = locomotion
        else:
            if not str(locomotion):
                raise ValueError("locomotion must name a locomotion DNN-CPG checkpoint (or be a module)")
            self.locomotion = load_locomotion(self.inner, locomotion)
        if isinstance(self.locomotion, DNNCPGActor):
            self.inner.append_transform(self.locomotion.make_tensordict_primer())
        sensor.bind(self.inner)
        n = num_envs
        self._latched_keys = tuple(dict.fromkeys(("range", sensor.goal, *sensor.latched)))
        self._inner_td: TensorDictBase | None = None
        self._latched: dict[str, torch.Tensor] = {}
        self._distance = np.zeros(n)
        self._contacts = CollisionCounter(n)
        self.observation_spec = Composite(
            sensor.specs(), progress=Unbounded(shape=(n, 1)),
            success=Categorical(2, shape=(n, 1), dtype=torch.bool),
            collision=Categorical(2, shape=(n, 1), dtype=torch.bool),
            reward_terms=Composite({k: Unbounded(shape=(n, 1)) for k in sensor.reward_terms}, shape=(n,)),
            shape=(n,))
        self.action_spec = Bounded(-1.0, 1.0, shape=(n, 2))
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool)
        self.full_done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,))
        self.reward_spec = Unbounded(shape=(n, 1))

    def _observation(self, extra: dict[str, torch.Tensor]) -> TensorDictBase:
        return TensorDict({**self.sensor.observation(self._latched), **extra}, batch_size=self.batch_size)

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
        self._latched = {k: self._inner_td[k].clone() for k in self._latched_keys}
        self._distance[rows] = self._latched[self.sensor.goal][rows, 2].double().numpy()
        self._contacts.restart(rows)
        self.sensor.reset(rows, self._latched)
        zeros = torch.zeros((n, 1), dtype=torch.bool)
        terms = TensorDict({k: torch.zeros((n, 1)) for k in self.sensor.reward_terms}, [n])
        return self._observation({"progress": torch.zeros((n, 1)), "success": zeros, "collision": zeros.clone(),
                                  "reward_terms": terms,
                                  "done": zeros.clone(), "terminated": zeros.clone(), "truncated": zeros.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.batch_size[0]
        action = tensordict.get("action")
        if not action.dtype.is_floating_point:  # bool, integer, complex: no silent cast
            raise ValueError(f"behaviour action (key 'action') must be floating point (float32 in [-1, 1], shape "
                             f"({n}, 2)), got dtype {action.dtype}")
        action = action.reshape(n, 2).to(torch.float32).detach()
        if not bool(torch.isfinite(action).all()):
            raise ValueError("behaviour action contains NaN or inf")
        command = command_from_action(action, self.low, self.high)
        onsets = self._contacts.onsets.copy()
        self.sensor.start_step()

        def on_step(nxt: TensorDictBase, live: np.ndarray, hit: np.ndarray) -> None:
            self._contacts.update(hit, live)
            rows = np.flatnonzero(live)
            for key in self._latched_keys:  # the last observation of every robot still running
                self._latched[key][rows] = nxt[key][rows]
            self.sensor.hold_step(nxt, live, command)

        self._inner_td, held = hold_command(self.inner, self._inner_td, self.locomotion, command, self.hold_steps,
                                            self.collision_ends_episode, on_step)
        success, fell, truncated, contact_steps = held.success, held.fell, held.truncated, held.contact_steps
        # a robot whose episode ended inside the hold was restarted by the inner env: what the sensor reads of it
        # now (a camera frame) shows the new start, but its episode is over (not read again before the reset)
        self.sensor.end_step(action.clamp(-1.0, 1.0).numpy(), self._latched)
        distance = self._latched[self.sensor.goal][:, 2].double().numpy()
        progress = self._distance - distance
        self._distance = distance
        collision = self._contacts.onsets > onsets if self.collision_onsets else contact_steps > 0
        reward, terms = behaviour_reward(progress, success, collision, fell, self._latched["range"][:, 0].numpy(),
                                         self.weights, clearance=self.sensor.clearance())
        terminated = success | fell | ((contact_steps > 0) & self.collision_ends_episode)
        as_col = lambda x, dtype=torch.float32: torch.as_tensor(x[:, None], dtype=dtype)  # noqa: E731
        return self._observation({
            "progress": as_col(progress), "success": as_col(success, torch.bool),
            "collision": as_col(contact_steps > 0, torch.bool),
            "reward_terms": TensorDict({k: as_col(v) for k, v in terms.items()}, [n]),
            "reward": as_col(reward), "terminated": as_col(terminated, torch.bool),
            "truncated": as_col(truncated & ~terminated, torch.bool),
            "done": as_col(terminated | truncated, torch.bool)})

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None and self.for_training:
            check_training_seeds(seed, self.batch_size[0])
        self.inner.set_seed(seed)

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.sensor.close()
        self.inner.close(raise_if_closed=raise_if_closed)
        super().close(raise_if_closed=raise_if_closed)


class BehaviourEnv(BehaviourLayerEnv):
    """The obstacle behaviour's env: :class:`BehaviourLayerEnv` on a :class:`RangeSensor`, collisions paid per
    onset. ``task``: ``obstacles`` (``ValueError`` otherwise); the other arguments are
    :class:`BehaviourLayerEnv`'s."""

    def __init__(self, task: str = "obstacles", locomotion: str | Path | torch.nn.Module = "",
                 num_envs: int = 1, seed: int = 0, variant: str = "simplified", hold_steps: int = HOLD_STEPS,
                 time_limit: float = BEHAVIOUR_TIME_LIMIT, command_low: Sequence[float] = COMMAND_LOW,
                 command_high: Sequence[float] = COMMAND_HIGH,
                 weights: RewardWeights | Mapping[str, float] | None = None, collision_ends_episode: bool = False,
                 threads: int = 1, training: bool = True) -> None:
        if task != RangeSensor.task:
            raise ValueError(f"BehaviourEnv learns the 'obstacles' task (beacon + range), got {task!r}")
        super().__init__(RangeSensor(), locomotion, num_envs, seed, variant, hold_steps, time_limit, command_low,
                         command_high, weights, collision_ends_episode, threads, training)
