"""The TorchRL env of the MePed tasks: ``MePedEnv``, B robots stepped together, for every B (1 included).

Physics runs in one ``mujoco.batch.Batch`` (persistent: one ``MjData`` per robot, its integration state
-- warm start and controls included -- kept between calls, so a control step is bit-identical to
``mj_step`` on one ``MjData``), each robot on its own ``MjModel`` (per-robot domain randomisation and
terrain), the control step's substeps in one call with the GIL released, on ``threads`` threads; the
numbers do not depend on the thread count. The step is vectorised over the batch: the observation is
gathered from ``sensordata`` (the robot's sensors of SPEC §1 -- IMU, bump switches as touch sensors, the
ultrasonic cone of rangefinders -- and for the rewards subtree CoM / velocity / momentum, actuator
forces, foot positions and the base z axis) and the state rows (joint and base ``qpos`` / ``qvel``);
the command (every robot's schedule, ``meped_rl.envs.command``, evaluated at its episode time), the task
reward, falls, time limits and physics divergence are array expressions (no per-robot Python).

Resets are per robot and reuse the dm-control ``Task`` of ``meped_rl.envs.tasks`` (``load``): each robot
owns a ``MePedEnvironment`` whose ``reset`` draws the episode (domain randomisation, terrain, command
schedule, action delay, initial pose with closed loops, standing on the ground) from the robot's RNG (robot ``i``
seeded ``seed + i``); its state is then copied into the batch. The dm-control env stays the single-robot
reference: with the same seed and actions both produce bit-identical observations and task rewards
(``tests/test_torchrl_env.py``). ``benchmarks/physics_backend.py`` is why this is ``mujoco.batch`` and not
``mujoco.rollout``: the rollout's state rows carry no solver warm start, so it drifts from ``mj_step``.

Divergence: a step during which MuJoCo raises a warning (dm-control's ``PhysicsError``) or whose state is
not finite ends that robot's episode as ``terminated``, with ``diverged`` set, reward 0 and the last good
observation (the state MuJoCo reset to is not one the robot reached); every env built by
``meped_rl.envs.spec`` keeps the reward of a diverged step at 0 after the reward transforms too
(:class:`ZeroRewardOnDivergence`).

Observation noise (``randomization.obs_noise_std``) is drawn for the whole batch from one extra RNG
(seeded from ``seed`` and the batch size), so it differs from the dm-control task's own draws.
"""

from __future__ import annotations

import math
from typing import Any

import mujoco
import numpy as np
import torch
from mujoco import batch as mjbatch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, Transform, TransformedEnv

from meped_rl.assets import ACTUATOR_NAMES, FOOT_SITES, LEGS
from meped_rl.envs.command import forward_speed, schedule_command, yaw_rate
from meped_rl.envs.config import check_seed, is_integer
from meped_rl.envs.physics import RANGE_MAX, RANGE_MIN, RANGE_RAYS, MePedPhysics
from meped_rl.envs.suite import CONTROL_TIMESTEP, MePedEnvironment, check_time_limit, load
from meped_rl.envs.tasks import (
    _NOISY,
    _OFFSETS,
    _QUAT,
    OBSERVATION_LAYOUT,
    OBSERVATION_SIZE,
    Rough,
    heightfield_height,
    tracking_reward,
)

DEFAULT_PIXELS_SIZE = (64, 64)  # (height, width) of the onboard camera image when asked for
_INTEGRATION = mujoco.mjtState.mjSTATE_INTEGRATION.value
_STAGE_VEL = mujoco.mjtStage.mjSTAGE_VEL.value
_SLOT = {key: slice(int(_OFFSETS[i]), int(_OFFSETS[i + 1])) for i, (key, _) in enumerate(OBSERVATION_LAYOUT)}
_KEYS = tuple(key for key, _ in OBSERVATION_LAYOUT)
_SIZES = tuple(_SLOT[key].stop - _SLOT[key].start for key in _KEYS)


def _check_count(name: str, value: Any, minimum: int) -> int:
    if not is_integer(value) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class _SensorLayout:
    """Column indices of every observed quantity in ``sensordata`` and the state arrays of one model."""

    def __init__(self, physics: MePedPhysics) -> None:
        m = physics.model.ptr

        def cols(*names: str) -> np.ndarray:
            return np.concatenate([np.arange(m.sensor(n).adr[0], m.sensor(n).adr[0] + m.sensor(n).dim[0])
                                   for n in names])

        joints = [m.actuator(name).trnid[0] for name in ACTUATOR_NAMES]
        self.qpos = m.jnt_qposadr[joints]
        self.qvel = m.jnt_dofadr[joints]
        self.imu = cols("orientation", "angular_velocity", "linear_acceleration")
        self.touch = cols(*(f"{leg}_touch" for leg in LEGS))
        self.range = cols(*RANGE_RAYS)
        self.whole_body = cols("com_pos", "com_vel", "angular_momentum")
        self.force = cols(*(f"{name}_force" for name in ACTUATOR_NAMES))
        self.feet = cols(*(f"{site}_pos" for site in FOOT_SITES))
        self.upright = cols("base_zaxis")[2]  # world z of the body's z axis: xmat[base, 8]
        # one gather from the row [qpos | qvel | sensordata] fills every observation column read directly;
        # joint_pos_delta, foot_contact (touch > 0 in place), range and command are filled in after it
        nq, nv = m.nq, m.nv
        parts = {
            "joint_pos": self.qpos, "joint_vel": nq + self.qvel, "joint_pos_delta": np.zeros(8, dtype=int),
            "orientation": nq + nv + self.imu[:4], "angular_velocity": nq + nv + self.imu[4:7],
            "linear_acceleration": nq + nv + self.imu[7:], "foot_contact": nq + nv + self.touch,
            "range": np.zeros(1, dtype=int), "command": np.zeros(2, dtype=int), "base_pos": np.arange(3),
            "base_quat": np.arange(3, 7), "base_lin_vel": nq + np.arange(3), "base_ang_vel": nq + np.arange(3, 6),
            "com_pos": nq + nv + self.whole_body[:3], "com_vel": nq + nv + self.whole_body[3:6],
            "angular_momentum": nq + nv + self.whole_body[6:], "actuator_force": nq + nv + self.force,
            "foot_pos": nq + nv + self.feet,
        }
        self.gather = np.concatenate([parts[key] for key, _ in OBSERVATION_LAYOUT])


class MePedEnv(EnvBase):
    """``num_envs`` MePed robots of one ``task`` and ``variant``, batch size ``(num_envs,)`` (see the module
    docstring). Observations, actions and rewards are float32 (the physics runs in float64).

    Done robots must be reset (TorchRL's collectors and ``rollout`` do it through ``_reset`` masks) before
    they are stepped again. ``batch`` is the ``mujoco.batch.Batch``: write its state fields
    (``env.batch.qvel[i] = ...``) to change a robot's state before the next step.
    """

    def __init__(self, task: str = "walk", variant: str = "simplified", num_envs: int = 1, threads: int = 1,
                 from_pixels: bool = False, pixels_size: tuple[int, int] = DEFAULT_PIXELS_SIZE,
                 time_limit: float | None = None, **task_kwargs: Any) -> None:
        num_envs = _check_count("num_envs", num_envs, 1)
        threads = _check_count("threads", threads, 1)
        if len(pixels_size) != 2 or not all(is_integer(s) and s > 0 for s in pixels_size):
            raise ValueError(f"pixels_size must be (height, width) positive integers, got {pixels_size!r}")
        limit = {} if time_limit is None else {"time_limit": check_time_limit(time_limit)}  # else the task's own
        super().__init__(batch_size=torch.Size([num_envs]))
        self.robots: list[MePedEnvironment] = [load(task, variant, **limit, **task_kwargs) for _ in range(num_envs)]
        physics = self.robots[0].physics
        self.config = self.robots[0].task.config
        self.from_pixels = bool(from_pixels)
        self.pixels_size = (int(pixels_size[0]), int(pixels_size[1]))
        self._layout = _SensorLayout(physics)
        self._nsub = int(round(CONTROL_TIMESTEP / physics.timestep()))
        self._step_limit = self.robots[0]._step_limit  # dm-control's: time_limit / control_timestep, or inf
        self.batch = mjbatch.Batch(physics.model.ptr, num_envs, nthread=threads, persistent=True)
        self.batch.set_models([robot.physics.model.ptr for robot in self.robots])
        self._qpos, self._qvel = self.batch.bind("qpos"), self.batch.bind("qvel")
        self._ctrl, self._sensordata = self.batch.bind("ctrl"), self.batch.bind("sensordata")
        self._rough = isinstance(self.robots[0].task, Rough)
        if self._rough:
            m = physics.model.ptr
            self._hfield = m.hfield("terrain").id
            self._hfield_size = m.hfield_size[self._hfield].copy()
            self._heights = np.zeros((num_envs, int(m.hfield_nrow[self._hfield]), int(m.hfield_ncol[self._hfield])))
        depth = self.config.randomization.action_delay[1] + 1
        self._rows = np.arange(num_envs)
        self._history = np.zeros((num_envs, depth, 8))  # [:, k]: the action of k control steps ago
        self._delay = np.zeros(num_envs, dtype=np.int64)
        self._command = np.zeros((num_envs, 2))
        knots = self.config.command.max_knots(self.robots[0].task.episode_duration)
        self._knot_times = np.zeros((num_envs, knots))  # every robot's command schedule (padded knots)
        self._knot_values = np.zeros((num_envs, knots, 2))
        self._prev_joint_pos = np.zeros((num_envs, 8))
        self._last_target = np.zeros((num_envs, 8))  # joint_feedback "targets": the targets sent last
        self._targets = self.config.joint_feedback == "targets"
        self._obs = np.zeros((num_envs, OBSERVATION_SIZE))
        self._step_count = np.zeros(num_envs, dtype=np.int64)
        self._done = np.zeros(num_envs, dtype=bool)
        self._noise_random = np.random.RandomState()
        self._watched: set[int] = set()  # robots whose dm-control physics mirrors the batch (get_physics)
        self._warnings = np.zeros(self.batch.warning.shape[:2], dtype=self.batch.warning.dtype)
        self._physics_errors = np.zeros(1, dtype=np.int64)
        self._make_specs()

    # ---- specs ----------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        n = self.batch_size[0]
        obs = {key: Unbounded(shape=(n, *shape), dtype=torch.float32) for key, shape in OBSERVATION_LAYOUT}
        obs["diverged"] = Categorical(n=2, shape=(n, 1), dtype=torch.bool)
        if self.from_pixels:
            obs["pixels"] = Bounded(0, 255, shape=(n, *self.pixels_size, 3), dtype=torch.uint8)
        self.observation_spec = Composite(obs, shape=(n,))
        lo, hi = self.robots[0].physics.model.actuator_ctrlrange.T
        self.action_spec = Bounded(low=torch.tensor(np.broadcast_to(lo, (n, 8)), dtype=torch.float32),
                                   high=torch.tensor(np.broadcast_to(hi, (n, 8)), dtype=torch.float32),
                                   shape=(n, 8), dtype=torch.float32)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32)
        done = Categorical(n=2, shape=(n, 1), dtype=torch.bool)
        self.done_spec = Composite(done=done.clone(), terminated=done.clone(), truncated=done.clone(), shape=(n,))

    # ---- dm-control physics of one robot (rendering, inspection) ---------------------------------
    def physics(self, index: int) -> MePedPhysics:
        """Robot ``index``'s dm-control physics, holding the batch's state and derived fields, kept so
        after every step and reset from now on; state written into it reaches the batch at the next step."""
        n = self.batch_size[0]
        if not is_integer(index) or not 0 <= index < n:
            raise IndexError(f"robot index {index!r} out of range for an env of {n} robot(s)")
        index = int(index)
        self._watched.add(index)
        physics = self.robots[index].physics
        self.batch.get_data(index, physics.data.ptr)
        return physics

    def _push_watched(self) -> None:
        for i in self._watched:
            physics = self.robots[i].physics
            mujoco.mj_getState(physics.model.ptr, physics.data.ptr, self.batch.state[i], _INTEGRATION)

    def _pull_watched(self) -> None:
        for i in self._watched:
            self.batch.get_data(i, self.robots[i].physics.data.ptr)

    def _pixels(self) -> torch.Tensor:
        h, w = self.pixels_size
        frames = []
        for i, robot in enumerate(self.robots):
            self.batch.get_data(i, robot.physics.data.ptr)
            frames.append(robot.physics.render(height=h, width=w, camera_id="head"))
        return torch.from_numpy(np.stack(frames))

    # ---- vectorised observation ----------------------------------------------------------------
    def _observe(self, rows: np.ndarray | slice, joint_pos_delta: np.ndarray) -> np.ndarray:
        """The observation ``[len(rows), OBSERVATION_SIZE]`` (float64) of ``rows`` from the batch's arrays."""
        lay, sd = self._layout, self._sensordata[rows]
        out = np.concatenate([self._qpos[rows], self._qvel[rows], sd], axis=1)[:, lay.gather]
        out[:, _SLOT["joint_pos_delta"]] = joint_pos_delta
        contact = out[:, _SLOT["foot_contact"]]
        np.greater(contact, 0.0, out=contact)
        rays = sd[:, lay.range]  # -1 where a ray hits nothing
        nearest = np.where(rays >= 0.0, rays, RANGE_MAX).min(axis=1)
        out[:, _SLOT["range"].start] = np.clip(nearest, RANGE_MIN, RANGE_MAX)
        out[:, _SLOT["command"]] = self._command[rows]
        return out

    def _add_noise(self, obs: np.ndarray) -> None:
        std = self.config.randomization.obs_noise_std
        if std > 0.0:
            obs[:, _NOISY] += self._noise_random.normal(0.0, std, size=(obs.shape[0], _NOISY.size))
            quat = obs[:, _QUAT] + self._noise_random.normal(0.0, std, size=(obs.shape[0], 4))
            obs[:, _QUAT] = quat / np.linalg.norm(quat, axis=1, keepdims=True)

    def _ground_height(self, xy: np.ndarray) -> np.ndarray:
        if not self._rough:
            return np.zeros(xy.shape[0])
        return heightfield_height(self._heights, self._hfield_size, xy[:, None, :])[:, 0]

    def _output(self, extra: dict[str, torch.Tensor]) -> TensorDictBase:
        n = self.batch_size[0]
        out = dict(zip(_KEYS, torch.from_numpy(self._obs.astype(np.float32)).split(_SIZES, dim=1), strict=True))
        out["foot_pos"] = out["foot_pos"].view(n, 4, 3)
        out.update(extra)
        if self.from_pixels:
            out["pixels"] = self._pixels()
        # the keys and shapes are the specs' by construction: skip TensorDict's per-entry checks (a
        # fifth of the step's TorchRL overhead)
        return TensorDict._new_unsafe(out, batch_size=self.batch_size)

    # ---- EnvBase API ----------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        n = self.batch_size[0]
        mask = None if tensordict is None else tensordict.get("_reset", None)
        rows = self._rows if mask is None else np.flatnonzero(mask.reshape(n).cpu().numpy())
        self._push_watched()
        for i in rows:
            robot = self.robots[i]
            robot.reset()
            m, d = robot.physics.model.ptr, robot.physics.data.ptr
            mujoco.mj_getState(m, d, self.batch.state[i], _INTEGRATION)
            self._command[i] = robot.task.command
            self._knot_times[i], self._knot_values[i] = robot.task.command_schedule.padded(self._knot_times.shape[1])
            self._delay[i] = robot.task.action_delay
            self._history[i] = robot.physics.joint_pos()
            if self._rough:
                nrow, ncol = self._heights.shape[1:]
                adr = m.hfield_adr[self._hfield]
                self._heights[i] = m.hfield_data[adr:adr + nrow * ncol].reshape(nrow, ncol)
        if len(rows):
            self.batch.forward(rows)
            obs = self._observe(rows, np.zeros((len(rows), 8)))
            self._prev_joint_pos[rows] = obs[:, _SLOT["joint_pos"]]
            self._last_target[rows] = obs[:, _SLOT["joint_pos"]]  # the reset pose is the first target
            self._add_noise(obs)
            self._obs[rows] = obs
            self._step_count[rows] = 0
            self._done[rows] = False
        self._pull_watched()
        done = torch.from_numpy(self._done.copy()).unsqueeze(-1)
        return self._output({"done": done, "terminated": done.clone(), "truncated": torch.zeros_like(done),
                             "diverged": torch.zeros_like(done)})

    def _check_action(self, action: torch.Tensor) -> np.ndarray:
        """``action`` as float64 ``[n, 8]``; ``ValueError`` for another shape, a non-floating dtype (bool,
        integer, complex: no silent cast) or a non-finite entry, ``RuntimeError`` while a robot is done."""
        n = self.batch_size[0]
        if not action.dtype.is_floating_point:
            raise ValueError(f"MePed action (key 'action') must be floating point (float32, shape ({n}, 8): joint "
                             f"targets, rad), got dtype {action.dtype}")
        if tuple(action.shape) != (n, 8):
            raise ValueError(f"MePed action must have shape ({n}, 8) (per robot: shape (8,) joint targets, rad, "
                             f"actuator order), got shape {tuple(action.shape)}")
        a = action.detach().cpu().to(torch.float64).numpy()
        if not np.isfinite(a.sum()):  # any NaN or inf makes the sum non-finite (a cheap first check)
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
            if bad:
                raise ValueError(f"MePed action contains NaN or inf for robot(s) {bad}")
        if self._done.any():
            raise RuntimeError(f"robot(s) {np.flatnonzero(self._done).tolist()} ended their episode: "
                               "reset them before stepping again")
        return a

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        # no attribute is assigned here: EnvBase is an nn.Module, whose __setattr__ costs more than the
        # array operations; the per-robot state arrays are updated in place
        action = self._check_action(tensordict.get("action"))
        self._push_watched()  # before the controls: the pushed state carries ctrl too
        if self._history.shape[1] > 1:
            history = self._history
            history[:, 1:] = history[:, :-1]
            history[:, 0] = action
            self._ctrl[:] = history[self._rows, self._delay]
        else:
            self._ctrl[:] = action
        warnings = self.batch.warning[:, :, 1]
        np.copyto(self._warnings, warnings)
        failed = None
        try:
            self.batch.step(nstep=self._nsub, stage=_STAGE_VEL)
        except mjbatch.SimulationError as error:  # a MuJoCo error in some robots: they keep their state
            failed = np.isin(self._rows, error.ids)
        qpos, sd, cmd, lay = self._qpos, self._sensordata, self._command, self._layout
        # a MuJoCo warning (what dm-control raises PhysicsError for) or a non-finite state
        diverged = (warnings > self._warnings).any(axis=1) | ~np.isfinite(qpos.sum(axis=1) + self._qvel.sum(axis=1))
        if failed is not None:
            diverged |= failed
        # every robot's command at its episode time after this step (the task's schedule, as arrays)
        cmd[:] = schedule_command(self._knot_times, self._knot_values, (self._step_count + 1) * CONTROL_TIMESTEP)
        joint_pos = qpos[:, lay.qpos]
        obs = self._observe(slice(None), joint_pos - self._prev_joint_pos)
        self._prev_joint_pos[:] = joint_pos
        if self._targets:  # what the robot has: the targets it sent (TaskConfig.joint_feedback)
            obs[:, _SLOT["joint_pos_delta"]] = action - self._last_target
            obs[:, _SLOT["joint_pos"]] = action
            self._last_target[:] = action
        upright = sd[:, lay.upright]
        quat, qvel = qpos[:, 3:7], self._qvel
        reward = tracking_reward(cmd, forward_speed(qvel[:, 0:3], quat), yaw_rate(qvel[:, 3:6], quat), upright)
        term = self.config.termination
        fall = (upright < math.cos(term.max_tilt)) | (qpos[:, 2] - self._ground_height(qpos[:, 0:2]) < term.min_height)
        self._step_count[:] += 1
        truncated = (self._step_count >= self._step_limit) & ~diverged
        terminated = diverged | (fall & ~truncated)
        if diverged.any():
            self._physics_errors[0] += int(diverged.sum())
            obs[diverged] = self._obs[diverged]
            reward[diverged] = 0.0
        self._add_noise(obs)
        self._obs[:] = obs
        np.logical_or(terminated, truncated, out=self._done)
        self._pull_watched()
        return self._output({
            "reward": torch.from_numpy(reward[:, None].astype(np.float32)),
            "terminated": torch.from_numpy(terminated[:, None]), "truncated": torch.from_numpy(truncated[:, None]),
            "done": torch.from_numpy(self._done[:, None].copy()), "diverged": torch.from_numpy(diverged[:, None]),
        })

    @property
    def physics_errors(self) -> int:
        """Robot-steps that diverged since the env was made."""
        return int(self._physics_errors[0])

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        n = self.batch_size[0]
        seed = check_seed("seed", seed, n)
        for i, robot in enumerate(self.robots):
            robot.task._random = np.random.RandomState(int(seed) + i)
        self._noise_random = np.random.RandomState([int(seed) % 2**32, n, 0x6E6F6973])  # "nois"
        self.reset()

    @property
    def randoms(self) -> list[np.random.RandomState]:
        """Every RNG the env draws from: each robot's task RNG, then the observation-noise RNG."""
        return [robot.task.random for robot in self.robots] + [self._noise_random]

    def close(self, *, raise_if_closed: bool = True) -> None:
        self.__dict__.pop("batch", None)  # the batch's threads and per-robot MjData go with it
        super().close(raise_if_closed=raise_if_closed)


class ZeroRewardOnDivergence(Transform):
    """Sets the reward of a diverged step (``diverged``) to 0 after every reward transform, so no reward is
    computed from the stale observation such a step returns."""

    def __init__(self) -> None:
        super().__init__(in_keys=["reward", "diverged"], out_keys=["reward"])

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        diverged = next_tensordict.get("diverged")
        if diverged.any():
            reward = next_tensordict.get("reward")
            next_tensordict.set("reward", reward.masked_fill(diverged.reshape(reward.shape), 0.0))
        return next_tensordict


def get_physics(env: EnvBase, index: int = 0) -> MePedPhysics:
    """The dm-control physics of robot ``index`` inside an env built by ``make_env`` (for rendering and
    inspection; see ``MePedEnv.physics``)."""
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, MePedEnv):
        raise TypeError(f"get_physics needs a MePed env, got a {type(base).__name__}")
    return base.physics(index)
