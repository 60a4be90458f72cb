"""MePed physics: a dm-control ``Physics`` with named accessors for everything the tasks and rewards read.

Frames follow MuJoCo: world quantities are in the world frame, ``base_quat`` is w-first and maps body to
world, the free joint's linear velocity is in the world frame. Index arrays are computed once per model
(the accessors are on the hot path of every control step).
"""

from __future__ import annotations

import functools

import numpy as np
from dm_control import mujoco

from meped_rl.assets import ACTUATOR_NAMES, FOOT_SITES, LEGS

RANGE_MIN = 0.02  # m, ultrasonic sensor's closest reading (SPEC §1)
RANGE_MAX = 4.50  # m, farthest reading; no echo reads as this value
RANGE_RAYS = ("range", "range_0", "range_1", "range_2", "range_3")


class MePedPhysics(mujoco.Physics):
    """Physics of either MePed variant with named, batched-index accessors."""

    # ---- indices (computed once per compiled model) -------------------------------------------
    @functools.cached_property
    def _idx(self) -> dict[str, np.ndarray | int]:
        m = self.model.ptr
        joint_ids = [m.actuator(name).trnid[0] for name in ACTUATOR_NAMES]

        def sensor_slice(name: str) -> np.ndarray:
            s = m.sensor(name)
            return np.arange(s.adr[0], s.adr[0] + s.dim[0])

        return {
            "qpos": np.array([m.jnt_qposadr[j] for j in joint_ids]),
            "qvel": np.array([m.jnt_dofadr[j] for j in joint_ids]),
            "foot_sites": np.array([m.site(name).id for name in FOOT_SITES]),
            "touch": np.concatenate([sensor_slice(f"{leg}_touch") for leg in LEGS]),
            "range": np.concatenate([sensor_slice(name) for name in RANGE_RAYS]),
            "orientation": sensor_slice("orientation"),
            "gyro": sensor_slice("angular_velocity"),
            "accel": sensor_slice("linear_acceleration"),
            "local_vel": sensor_slice("local_linear_velocity"),
            "com_pos": sensor_slice("com_pos"),
            "com_vel": sensor_slice("com_vel"),
            "angmom": sensor_slice("angular_momentum"),
            "base": m.body("base").id,
            # contiguous sensor blocks (the MJCF declares them in this order)
            "imu": np.concatenate([sensor_slice(n) for n in ("orientation", "angular_velocity",
                                                             "linear_acceleration")]),
            "whole_body": np.concatenate([sensor_slice(n) for n in ("com_pos", "com_vel", "angular_momentum")]),
        }

    # ---- proprioception -----------------------------------------------------------------------
    def joint_pos(self) -> np.ndarray:
        """Actuated joint angles [8] (rad) in actuator order."""
        return self.data.ptr.qpos[self._idx["qpos"]]

    def joint_vel(self) -> np.ndarray:
        """Actuated joint velocities [8] (rad/s) in actuator order."""
        return self.data.ptr.qvel[self._idx["qvel"]]

    def actuator_force(self) -> np.ndarray:
        """Servo torques [8] (N m), after the force-range clamp."""
        return self.data.actuator_force.copy()

    # ---- IMU, contacts, range -----------------------------------------------------------------
    def orientation(self) -> np.ndarray:
        """IMU quaternion [4] (w-first, body to world)."""
        return self.data.sensordata[self._idx["orientation"]]

    def angular_velocity(self) -> np.ndarray:
        """IMU gyro [3] (rad/s, body frame)."""
        return self.data.sensordata[self._idx["gyro"]]

    def linear_acceleration(self) -> np.ndarray:
        """IMU accelerometer [3] (m/s^2, body frame; +9.81 along body up at rest)."""
        return self.data.sensordata[self._idx["accel"]]

    def local_linear_velocity(self) -> np.ndarray:
        """Base linear velocity in the body frame [3] (m/s)."""
        return self.data.ptr.sensordata[self._idx["local_vel"]]

    def foot_forces(self) -> np.ndarray:
        """Normal force on each foot's touch sensor [4] (N)."""
        return self.data.sensordata[self._idx["touch"]]

    def foot_contact(self) -> np.ndarray:
        """Bump sensors [4]: 1.0 where a foot touches something, else 0.0."""
        return (self.foot_forces() > 0.0).astype(np.float64)

    def range(self) -> np.ndarray:
        """Ultrasonic range [1] (m): nearest hit of the cone's rays, clamped to 2 cm .. 4.5 m."""
        rays = self.data.ptr.sensordata[self._idx["range"]].tolist()  # -1 where a ray hits nothing
        nearest = min((r for r in rays if r >= 0.0), default=RANGE_MAX)
        return np.array([min(max(nearest, RANGE_MIN), RANGE_MAX)])

    # ---- base and whole body (world frame) ----------------------------------------------------
    def base_pos(self) -> np.ndarray:
        return self.data.qpos[0:3].copy()

    def base_quat(self) -> np.ndarray:
        return self.data.qpos[3:7].copy()

    def base_lin_vel(self) -> np.ndarray:
        return self.data.qvel[0:3].copy()

    def base_rotation(self) -> np.ndarray:
        """Body-to-world rotation matrix [3, 3]."""
        return self.data.xmat[self._idx["base"]].reshape(3, 3)

    def upright(self) -> float:
        """Cosine of the tilt: body z axis dotted with world z (1 upright, -1 on its back)."""
        return float(self.data.ptr.xmat[self._idx["base"], 8])

    def com_pos(self) -> np.ndarray:
        """Whole-body centre of mass [3]."""
        return self.data.sensordata[self._idx["com_pos"]]

    def com_vel(self) -> np.ndarray:
        """Whole-body centre-of-mass velocity [3]."""
        return self.data.sensordata[self._idx["com_vel"]]

    def angular_momentum(self) -> np.ndarray:
        """Whole-body angular momentum about the centre of mass [3] (kg m^2/s)."""
        return self.data.sensordata[self._idx["angmom"]]

    def foot_pos(self) -> np.ndarray:
        """Foot site positions [4, 3]."""
        return self.data.site_xpos[self._idx["foot_sites"]].copy()

    def total_mass(self) -> float:
        return float(self.model.body_subtreemass[self._idx["base"]])
