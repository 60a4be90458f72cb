"""Kinematics of the MePed: FK chain from the MJCF, the four-bar knee, support-line geometry, the heading."""

from meped_rl.kinematics.chain import (
    MePedKinematics,
    base_dimensions,
    center_of_mass,
    foot_positions,
    get_kinematics,
    model_gravity,
)
from meped_rl.kinematics.fourbar import (
    FourBarGeometry,
    fourbar_acceleration,
    fourbar_angles,
    fourbar_geometry,
    fourbar_velocity,
    knee_foot_position,
    loop_residual,
    passive_joint_angles,
)
from meped_rl.kinematics.frames import heading_to_world, world_to_heading, yaw, yaw_rate
from meped_rl.kinematics.support import (
    SUPPORT_DIAGONALS,
    diagonal_feet,
    predict_foot_positions,
    select_support_diagonal,
)

__all__ = [
    "SUPPORT_DIAGONALS",
    "FourBarGeometry",
    "MePedKinematics",
    "base_dimensions",
    "center_of_mass",
    "diagonal_feet",
    "foot_positions",
    "fourbar_acceleration",
    "fourbar_angles",
    "fourbar_geometry",
    "fourbar_velocity",
    "get_kinematics",
    "heading_to_world",
    "world_to_heading",
    "knee_foot_position",
    "loop_residual",
    "model_gravity",
    "passive_joint_angles",
    "predict_foot_positions",
    "select_support_diagonal",
    "yaw",
    "yaw_rate",
]
