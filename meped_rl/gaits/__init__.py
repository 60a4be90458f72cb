"""Ideal drive-function gaits (SPEC §3) and the supervised data sets built from them."""

from meped_rl.gaits.dataset import (
    DEFAULT_THETA_REF,
    GaitDataset,
    GaitParams,
    build_gait_dataset,
    check_command_separation,
    check_unique_commands,
    gait_grid,
    gait_schedule,
    library_dataset,
    mu_target,
    schedule_positions,
    select_library_gaits,
)
from meped_rl.gaits.drive import (
    HIP_SIGN,
    ankle_angles,
    drive_function,
    fundamental_frequency,
    gait_speed,
    leg_phase,
)

__all__ = [
    "DEFAULT_THETA_REF",
    "HIP_SIGN",
    "GaitDataset",
    "GaitParams",
    "ankle_angles",
    "build_gait_dataset",
    "check_command_separation",
    "check_unique_commands",
    "drive_function",
    "fundamental_frequency",
    "gait_grid",
    "gait_schedule",
    "gait_speed",
    "leg_phase",
    "library_dataset",
    "mu_target",
    "schedule_positions",
    "select_library_gaits",
]
