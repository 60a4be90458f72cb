"""Observation keys of the MePed env the DNN-CPG reads, in the order it concatenates them (README key table).

A leaf module (no imports from the package), so that every other module, ``actor.py`` included, can
take the key lists from here without an import cycle.
"""

from __future__ import annotations

#: Motion state: ``command`` (2: ``[v_forward (m/s), yaw_rate (rad/s)]``, heading frame, meped_rl.envs.command).
MOTION_STATE_KEYS: tuple[tuple[str, int], ...] = (("command", 2),)
#: Robot state, (key, size): joint angles, their change since the last control step, orientation
#: (quaternion w-first), body-frame angular velocity and linear acceleration: 26 values.
ROBOT_STATE_KEYS: tuple[tuple[str, int], ...] = (
    ("joint_pos", 8),
    ("joint_pos_delta", 8),
    ("orientation", 4),
    ("angular_velocity", 3),
    ("linear_acceleration", 3),
)
MOTION_STATE_DIM: int = sum(size for _, size in MOTION_STATE_KEYS)
ROBOT_STATE_DIM: int = sum(size for _, size in ROBOT_STATE_KEYS)
#: The key names alone, the actor's defaults.
DEFAULT_MOTION_KEYS: tuple[str, ...] = tuple(key for key, _ in MOTION_STATE_KEYS)
DEFAULT_ROBOT_STATE_KEYS: tuple[str, ...] = tuple(key for key, _ in ROBOT_STATE_KEYS)
