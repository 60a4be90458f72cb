"""Rewards of the MePed: ZMP stability, cost of transport, velocity tracking (SPEC §4–5).

One implementation of each equation, in batched torch functions (:mod:`.zmp`, :mod:`.stability`,
:mod:`.energy`, :mod:`.tracking`), checked against physics in the tests; :func:`.step.reward_step` composes
them into one control step, which :class:`LocomotionReward` (:mod:`.transforms`) runs compiled, with one
dict of terms and one of weights, the per-robot reward state carried in the tensordict.
:func:`make_reward_transform` is what ``meped_rl.envs.make_env`` appends.
"""

from meped_rl.rewards.energy import (
    REPORT_TORQUE_CONSTANT,
    SG90_TORQUE_CONSTANT,
    SG90_VOLTAGE,
    cost_of_transport,
    servo_power,
)
from meped_rl.rewards.stability import (
    StabilityConstants,
    StabilityTerms,
    SupportLines,
    edge_distance,
    modified_zmp,
    sin_tau,
    stability_terms,
    stability_weights,
    support_line_weights,
    zmp_gain,
)
from meped_rl.rewards.step import TERM_NAMES, RewardState, reward_step
from meped_rl.rewards.tracking import band_tracking, gait_cost_of_transport, mean_velocity_step, velocity_tracking
from meped_rl.rewards.transforms import (
    DEFAULT_WEIGHTS,
    MEAN_VELOCITY_KEY,
    REWARD_KINDS,
    LocomotionReward,
    RewardOptions,
    make_reward_transform,
)
from meped_rl.rewards.zmp import SupportFrame, virtual_support_frame, zero_moment_point

__all__ = [
    "DEFAULT_WEIGHTS",
    "MEAN_VELOCITY_KEY",
    "REPORT_TORQUE_CONSTANT",
    "REWARD_KINDS",
    "SG90_TORQUE_CONSTANT",
    "SG90_VOLTAGE",
    "TERM_NAMES",
    "LocomotionReward",
    "RewardOptions",
    "RewardState",
    "StabilityConstants",
    "StabilityTerms",
    "SupportFrame",
    "SupportLines",
    "band_tracking",
    "cost_of_transport",
    "edge_distance",
    "gait_cost_of_transport",
    "make_reward_transform",
    "mean_velocity_step",
    "modified_zmp",
    "reward_step",
    "servo_power",
    "sin_tau",
    "stability_terms",
    "stability_weights",
    "support_line_weights",
    "velocity_tracking",
    "virtual_support_frame",
    "zero_moment_point",
    "zmp_gain",
]
