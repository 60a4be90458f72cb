"""MePed dm-control tasks: ``Walk`` on flat ground and ``Rough`` on a seeded heightfield.

Style of ``dm_control.suite.quadruped``: the Task draws everything random from ``self.random`` (which
TorchRL's wrapper reseeds), so one seed gives one trajectory.
"""

from __future__ import annotations

import collections
import math
from collections import deque

import mujoco
import numpy as np
from dm_control.suite import base

from meped_rl.envs.assembly import LoopCloser, place_on_ground
from meped_rl.envs.command import CommandSchedule, forward_speed, schedule_command, yaw_rate
from meped_rl.envs.config import TaskConfig, check_random
from meped_rl.envs.physics import MePedPhysics

CONTROL_TIMESTEP = 0.02  # s, the control period (50 Hz; meped_rl.envs.suite says why)

#: Observation keys in the order the task writes them, with their shapes (README lists their units).
OBSERVATION_LAYOUT: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("joint_pos", (8,)), ("joint_vel", (8,)), ("joint_pos_delta", (8,)), ("orientation", (4,)),
    ("angular_velocity", (3,)), ("linear_acceleration", (3,)), ("foot_contact", (4,)), ("range", (1,)),
    ("command", (2,)), ("base_pos", (3,)), ("base_quat", (4,)), ("base_lin_vel", (3,)), ("base_ang_vel", (3,)),
    ("com_pos", (3,)), ("com_vel", (3,)), ("angular_momentum", (3,)), ("actuator_force", (8,)), ("foot_pos", (4, 3)),
)
PROPRIOCEPTION_KEYS = tuple(k for k, _ in OBSERVATION_LAYOUT[:9])
PHYSICS_KEYS = tuple(k for k, _ in OBSERVATION_LAYOUT[9:])
_OFFSETS = np.cumsum([0] + [int(np.prod(shape)) for _, shape in OBSERVATION_LAYOUT])
OBSERVATION_SIZE = int(_OFFSETS[-1])
_NOISY_KEYS = ("joint_pos", "joint_vel", "angular_velocity", "linear_acceleration")
_NOISY = np.concatenate([np.arange(_OFFSETS[i], _OFFSETS[i + 1])
                         for i, (k, _) in enumerate(OBSERVATION_LAYOUT) if k in _NOISY_KEYS])
_QUAT = slice(int(_OFFSETS[3]), int(_OFFSETS[4]))
_JOINT_POS = slice(int(_OFFSETS[0]), int(_OFFSETS[1]))
_JOINT_POS_DELTA = slice(int(_OFFSETS[2]), int(_OFFSETS[3]))
_GAUSSIAN_SCALE = math.sqrt(-2.0 * math.log(0.1))  # dm-control's gaussian tolerance at value_at_margin=0.1


def split_observation(vector: np.ndarray) -> collections.OrderedDict:
    """Views of a flat observation ``[..., OBSERVATION_SIZE]`` as the named keys of ``OBSERVATION_LAYOUT``."""
    lead = vector.shape[:-1]
    return collections.OrderedDict(
        (key, vector[..., _OFFSETS[i]:_OFFSETS[i + 1]].reshape(*lead, *shape))
        for i, (key, shape) in enumerate(OBSERVATION_LAYOUT)
    )


#: Floors of the tracking tolerances' margins: m/s for the forward speed, rad/s for the yaw rate.
SPEED_MARGIN, YAW_RATE_MARGIN = 0.02, 0.1


def _tolerance(value: np.ndarray, target: np.ndarray, margin_floor: float) -> np.ndarray:
    """dm_control.utils.rewards.tolerance(value, (0.8 c, 1.2 c) sorted, max(0.5 |c|, floor), "gaussian",
    value_at_margin=0.1) for a batch of targets ``c``, written out."""
    size = np.abs(target)
    distance = np.maximum(np.maximum(target - 0.2 * size - value, value - target - 0.2 * size), 0.0)
    distance = distance / np.maximum(0.5 * size, margin_floor)
    return np.exp(-0.5 * (distance * _GAUSSIAN_SCALE) ** 2)


def tracking_reward(command: np.ndarray, forward_speed: np.ndarray, yaw_rate: np.ndarray,
                    upright: np.ndarray) -> np.ndarray:
    """The task reward of ``Walk`` for a batch, in [0, 1]: ``command [..., 2]`` (``meped_rl.envs.command``),
    the base's velocity along its heading ``forward_speed [...]`` (m/s), its yaw rate about world z
    ``yaw_rate [...]`` (rad/s) and ``upright [...]`` (cosine of the tilt).

    The product of two tolerances, each 1 within ±20 % of its commanded value and a Gaussian outside
    over max(50 % of it, :data:`SPEED_MARGIN` / :data:`YAW_RATE_MARGIN`), times ``(1 + upright) / 2``."""
    return (_tolerance(forward_speed, command[..., 0], SPEED_MARGIN)
            * _tolerance(yaw_rate, command[..., 1], YAW_RATE_MARGIN) * 0.5 * (1.0 + upright))


def heightfield_height(heights: np.ndarray, size: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Height (m) of MuJoCo's heightfield surface under ``xy [B, K, 2]`` for ``heights [B, nrow, ncol]`` (the
    normalised ``hfield_data`` of each of B heightfields) of half-size ``size = (sx, sy, sz)``: ``[B, K]``.

    MuJoCo splits each cell into two triangles along the diagonal from (row, col) to (row+1, col+1)."""
    nrow, ncol = heights.shape[-2:]
    sx, sy, sz = size[:3]
    c = np.clip((xy[..., 0] + sx) / (2 * sx) * (ncol - 1), 0, ncol - 1.000001)
    r = np.clip((xy[..., 1] + sy) / (2 * sy) * (nrow - 1), 0, nrow - 1.000001)
    r0, c0 = r.astype(int), c.astype(int)
    fr, fc = r - r0, c - c0
    b = np.arange(heights.shape[0])[:, None]
    h00, h11 = heights[b, r0, c0], heights[b, r0 + 1, c0 + 1]
    h10, h01 = heights[b, r0 + 1, c0], heights[b, r0, c0 + 1]
    lower = h00 + (h10 - h00) * fr + (h11 - h10) * fc  # triangle fr >= fc
    upper = h00 + (h01 - h00) * fc + (h11 - h01) * fr
    return np.where(fr >= fc, lower, upper) * sz


class Walk(base.Task):
    """Walk on flat ground following the command ``[v_forward, yaw_rate]`` (``meped_rl.envs.command``).

    The command follows the episode's schedule (drawn at the episode's start from the task's RNG for
    ``episode_duration`` seconds, which the suite sets to the time limit); after control step ``n`` it
    is the schedule's value at ``n * CONTROL_TIMESTEP``, and the step's reward scores that command.
    Reward (in [0, 1], the task's own, usable before the ZMP/COT transforms): :func:`tracking_reward`
    of the base's velocity along its heading and its yaw rate.

    Episodes start from the zero pose plus uniform joint noise (``init_joint_noise``), loops closed,
    feet 1 mm above the ground. An episode terminates (discount 0) on a fall: tilt above
    ``termination.max_tilt`` or base lower than ``termination.min_height`` above the ground, or on a
    non-finite state.
    """

    def __init__(self, config: TaskConfig | None = None, random: int | np.random.RandomState | None = None):
        check_random(random)  # before numpy sees it: its errors name no parameter
        super().__init__(random=random)
        self.config = config or TaskConfig()
        self._command = np.zeros(2)
        self._schedule = np.zeros((1, 2)), np.zeros((1, 2, 2))  # knot times [1, K], values [1, K, 2]
        self._steps = 0
        self.episode_duration = math.inf  # s, the schedule's length (the suite sets the time limit)
        self._prev_joint_pos = np.zeros(8)
        self._joint_pos_delta = np.zeros(8)
        self._actions: deque[np.ndarray] = deque()
        self._nominal: dict[str, np.ndarray] | None = None
        self._loops: LoopCloser | None = None
        self.last_observation: collections.OrderedDict | None = None
        self.last_vector: np.ndarray | None = None

    # ---- episode set-up ---------------------------------------------------------------------------
    @property
    def command(self) -> np.ndarray:
        """The current command ``[v_forward, yaw_rate]``."""
        return self._command.copy()

    @property
    def command_schedule(self) -> CommandSchedule:
        """This episode's command schedule."""
        return CommandSchedule(self._schedule[0][0].copy(), self._schedule[1][0].copy())

    def _update_command(self) -> None:
        t = np.array([self._steps * CONTROL_TIMESTEP])
        self._command = schedule_command(*self._schedule, t)[0]

    @property
    def action_delay(self) -> int:
        """Control steps between an action and the servo receiving it, this episode."""
        return len(self._actions)

    def ground_height(self, physics: MePedPhysics, xy: np.ndarray) -> np.ndarray:
        """Height of the ground under positions ``xy [..., 2]`` (flat: 0), shape ``[...]``."""
        return np.zeros(np.shape(xy)[:-1])

    def initialize_episode(self, physics: MePedPhysics) -> None:
        self._randomize_physics(physics)
        schedule = self.config.command.schedule(self.random, self.episode_duration)
        self._schedule = schedule.times[None], schedule.values[None]
        self._steps = 0
        self._update_command()
        m, d = physics.model, physics.data
        lo, hi = m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]
        noise = self.config.init_joint_noise
        joint_pos = np.clip(self.random.uniform(-noise, noise, size=8), lo, hi)
        with physics.reset_context():
            d.qpos[3:7] = (1.0, 0.0, 0.0, 0.0)
            d.qpos[physics._idx["qpos"]] = joint_pos
            if self._loops is None or self._loops.model is not m.ptr:
                self._loops = LoopCloser(m.ptr)
            self._loops.close(d.ptr)
            foot_radius = float(m.geom_size[m.ptr.geom("FR_foot_collision").id, 0])
            place_on_ground(m.ptr, d.ptr, physics._idx["foot_sites"], foot_radius,
                            lambda xy: self.ground_height(physics, xy))
            d.ctrl[:] = joint_pos
        self._prev_joint_pos = physics.joint_pos().copy()
        self._joint_pos_delta = np.zeros(8)
        self._last_target = joint_pos.copy()
        self._target_delta = np.zeros(8)
        lo_delay, hi_delay = self.config.randomization.action_delay
        delay = int(self.random.randint(lo_delay, hi_delay + 1))
        self._actions = deque([joint_pos.copy() for _ in range(delay)], maxlen=delay + 1)
        super().initialize_episode(physics)

    def _randomize_physics(self, physics: MePedPhysics) -> None:
        """Domain randomisation (SPEC-free, sim-to-real): rescale from the nominal model each episode."""
        m = physics.model
        if self._nominal is None or self._nominal["model"] is not m.ptr:
            self._nominal = {
                "model": m.ptr,
                "geom_friction": m.geom_friction.copy(),
                "body_mass": m.body_mass.copy(),
                "body_inertia": m.body_inertia.copy(),
                "gain": m.actuator_gainprm[:, 0].copy(),
                "bias": m.actuator_biasprm[:, 1].copy(),
                "forcerange": m.actuator_forcerange.copy(),
            }
        nom, dr = self._nominal, self.config.randomization
        m.geom_friction[:] = nom["geom_friction"]
        m.body_mass[:] = nom["body_mass"]
        m.body_inertia[:] = nom["body_inertia"]
        m.actuator_gainprm[:, 0] = nom["gain"]
        m.actuator_biasprm[:, 1] = nom["bias"]
        m.actuator_forcerange[:] = nom["forcerange"]
        if dr.friction is not None:
            m.geom_friction[:, 0] = nom["geom_friction"][:, 0] * self.random.uniform(*dr.friction)
        if dr.mass_scale is not None:
            scale = self.random.uniform(*dr.mass_scale, size=m.nbody)
            m.body_mass[:] = nom["body_mass"] * scale
            m.body_inertia[:] = nom["body_inertia"] * scale[:, None]
        if dr.servo_gain_scale is not None:
            scale = self.random.uniform(*dr.servo_gain_scale, size=m.nu)
            m.actuator_gainprm[:, 0] = nom["gain"] * scale
            m.actuator_biasprm[:, 1] = nom["bias"] * scale
        if dr.torque_limit_scale is not None:
            m.actuator_forcerange[:] = nom["forcerange"] * self.random.uniform(*dr.torque_limit_scale, size=(m.nu, 1))
        if dr.payload is not None:
            base = m.ptr.body("base").id
            factor = 1.0 + self.random.uniform(*dr.payload) * nom["body_mass"].sum() / m.body_mass[base]
            m.body_mass[base] *= factor
            m.body_inertia[base] *= factor
        if dr.mass_scale is not None or dr.payload is not None:
            mujoco.mj_setConst(m.ptr, physics.data.ptr)

    # ---- stepping ---------------------------------------------------------------------------------
    def before_step(self, action: np.ndarray, physics: MePedPhysics) -> None:
        """Queue ``action`` (8 joint targets, rad, a floating dtype) and send the servos the one due now;
        ``ValueError`` for another shape or dtype, or a non-finite entry."""
        action = np.asarray(action)
        if action.dtype.kind != "f":  # bool, integer, complex or object: not joint angles (no silent cast)
            raise ValueError(f"MePed action must be floating point (float64 joint targets, rad, shape (8,)), "
                             f"got dtype {action.dtype}")
        action = action.astype(np.float64, copy=False)
        if action.shape != (8,):
            raise ValueError(f"MePed action must have shape (8,) (joint targets, rad, actuator order), "
                             f"got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"MePed action contains NaN or inf: {action.tolist()}")
        self._target_delta = action - self._last_target
        self._last_target = action.copy()
        self._actions.append(action)  # the queue holds `delay` actions before this one
        physics.set_control(self._actions.popleft())
        self._steps += 1  # counted here: dm-control's Task.initialize_episode calls after_step too

    def after_step(self, physics: MePedPhysics) -> None:
        joint_pos = physics.joint_pos()
        self._joint_pos_delta = joint_pos - self._prev_joint_pos
        self._prev_joint_pos = joint_pos.copy()
        self._update_command()

    def observation_vector(self, physics: MePedPhysics) -> np.ndarray:
        """The observation as one flat float64 vector in ``OBSERVATION_LAYOUT`` order (one gather per
        source array: this runs every control step)."""
        idx = physics._idx
        d = physics.data.ptr  # the raw MjData: dm-control's wrapper adds a call per attribute
        sd, qpos, qvel = d.sensordata, d.qpos, d.qvel
        vector = np.concatenate([
            qpos[idx["qpos"]], qvel[idx["qvel"]], self._joint_pos_delta, sd[idx["imu"]],
            sd[idx["touch"]] > 0.0, physics.range(), self._command, qpos[0:7],
            qvel[0:6], sd[idx["whole_body"]], d.actuator_force, d.site_xpos[idx["foot_sites"]].ravel(),
        ])
        if self.config.joint_feedback == "targets":
            vector[_JOINT_POS] = self._last_target
            vector[_JOINT_POS_DELTA] = self._target_delta
        self.last_vector = vector
        std = self.config.randomization.obs_noise_std
        if std > 0.0:
            vector[_NOISY] += self.random.normal(0.0, std, size=_NOISY.size)
            quat = vector[_QUAT] + self.random.normal(0.0, std, size=4)
            vector[_QUAT] = quat / np.linalg.norm(quat)
        return vector

    def observation_from_vector(self, vector: np.ndarray) -> collections.OrderedDict:
        self.last_observation = split_observation(vector)
        return self.last_observation

    def get_observation(self, physics: MePedPhysics) -> collections.OrderedDict:
        return self.observation_from_vector(self.observation_vector(physics))

    def get_reward(self, physics: MePedPhysics) -> float:
        d = physics.data.ptr
        quat = d.qpos[None, 3:7]
        return float(tracking_reward(self._command[None], forward_speed(d.qvel[None, 0:3], quat),
                                     yaw_rate(d.qvel[None, 3:6], quat), np.float64(physics.upright()))[0])

    def get_termination(self, physics: MePedPhysics) -> float | None:
        d = physics.data.ptr
        if not math.isfinite(d.qpos.sum() + d.qvel.sum()):  # any NaN/inf makes the sum non-finite
            return 0.0
        term = self.config.termination
        if physics.upright() < math.cos(term.max_tilt):
            return 0.0
        if d.qpos[2] - float(self.ground_height(physics, d.qpos[0:2])) < term.min_height:
            return 0.0
        return None


class Rough(Walk):
    """``Walk`` on a heightfield drawn per episode from the task's RNG (reproducible per seed).

    The terrain is smooth noise: uniform heights on a coarse grid (one value per ``_CELL`` metres)
    bilinearly interpolated onto the heightfield and scaled to ``roughness`` metres peak to peak. It is
    flat within ``_FLAT_RADIUS`` of the start (the feet stand 0.126 m from the centre; 0.2 m leaves a
    heightfield cell and a foot of margin) and blends in linearly over the next ``_RAMP`` metres, so
    episodes begin standing on level ground and the terrain has no cliff at the patch's edge.
    """

    _CELL = 0.08
    _FLAT_RADIUS = 0.2
    _RAMP = 0.1

    def initialize_episode(self, physics: MePedPhysics) -> None:
        self._generate_terrain(physics)
        super().initialize_episode(physics)

    def _generate_terrain(self, physics: MePedPhysics) -> None:
        m = physics.model
        hid = m.ptr.hfield("terrain").id
        nrow, ncol = int(m.hfield_nrow[hid]), int(m.hfield_ncol[hid])
        size_x, size_y = m.hfield_size[hid, 0], m.hfield_size[hid, 1]
        coarse_r = max(2, int(2 * size_y / self._CELL) + 1)
        coarse_c = max(2, int(2 * size_x / self._CELL) + 1)
        coarse = self.random.uniform(0.0, 1.0, size=(coarse_r, coarse_c))
        rows = np.linspace(0, coarse_r - 1, nrow)
        cols = np.linspace(0, coarse_c - 1, ncol)
        r0 = np.minimum(rows.astype(int), coarse_r - 2)
        c0 = np.minimum(cols.astype(int), coarse_c - 2)
        fr, fc = (rows - r0)[:, None], (cols - c0)[None, :]
        grid = ((1 - fr) * (1 - fc) * coarse[r0][:, c0] + fr * (1 - fc) * coarse[r0 + 1][:, c0]
                + (1 - fr) * fc * coarse[r0][:, c0 + 1] + fr * fc * coarse[r0 + 1][:, c0 + 1])
        y = np.linspace(-size_y, size_y, nrow)[:, None]
        x = np.linspace(-size_x, size_x, ncol)[None, :]
        grid *= np.clip((np.hypot(x, y) - self._FLAT_RADIUS) / self._RAMP, 0.0, 1.0)
        m.hfield_data[m.hfield_adr[hid]:m.hfield_adr[hid] + nrow * ncol] = grid.ravel()
        scale = self.config.roughness / max(m.hfield_size[hid, 2], 1e-9)
        m.hfield_data[m.hfield_adr[hid]:m.hfield_adr[hid] + nrow * ncol] *= min(scale, 1.0)
        # only a physics that already renders needs the new terrain uploaded: dm-control's ``contexts`` property
        # *creates* the EGL and MuJoCo rendering contexts when there are none (~110 MB a robot with software
        # rendering: 256 rough robots of the evaluation grid ran out of 24 GB), so it is read only when they exist
        contexts = getattr(physics, "_contexts", None)
        if contexts:
            with contexts.gl.make_current() as ctx:
                ctx.call(mujoco.mjr_uploadHField, m.ptr, contexts.mujoco.ptr, hid)

    def ground_height(self, physics: MePedPhysics, xy: np.ndarray) -> np.ndarray:
        """Terrain height (m) under positions ``xy [..., 2]``, ``[...]``: MuJoCo's own surface."""
        m = physics.model
        hid = m.ptr.hfield("terrain").id
        nrow, ncol = int(m.hfield_nrow[hid]), int(m.hfield_ncol[hid])
        data = m.hfield_data[m.hfield_adr[hid]:m.hfield_adr[hid] + nrow * ncol].reshape(1, nrow, ncol)
        xy = np.asarray(xy, dtype=np.float64)
        return heightfield_height(data, m.hfield_size[hid], xy.reshape(1, -1, 2)).reshape(xy.shape[:-1])
