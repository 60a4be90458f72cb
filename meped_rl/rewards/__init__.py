"""Rewards of the MePed: ZMP stability, cost of transport, velocity tracking (SPEC §4–5).

Pure torch reference functions (:mod:`.zmp`, :mod:`.stability`, :mod:`.energy`, checked against physics in
the tests), TorchRL transforms (:mod:`.transforms`) that run the same equations as float64 NumPy kernels
(:mod:`.kernels`, kept equal to the reference by ``tests/test_rewards_kernels.py``);
:func:`make_reward_transform` is what ``meped_rl.envs.make_env`` appends; :mod:`.gait_average` adds
terms on the gait-averaged velocity that the DDPG recipe appends after it.
"""

from meped_rl.rewards.energy import (
    REPORT_TORQUE_CONSTANT,
    SG90_TORQUE_CONSTANT,
    SG90_VOLTAGE,
    cost_of_transport,
    servo_power,
)
from meped_rl.rewards.gait_average import MEAN_VELOCITY_KEY, GaitCostOfTransport, MeanVelocityReward
from meped_rl.rewards.stability import (
    StabilityTerms,
    edge_distance,
    modified_zmp,
    sin_tau,
    stability_terms,
    stability_weights,
    support_line_weights,
    zmp_gain,
)
from meped_rl.rewards.transforms import (
    DEFAULT_WEIGHTS,
    REWARD_KINDS,
    CostOfTransportReward,
    LocomotionReward,
    RewardTerm,
    VelocityTrackingReward,
    ZMPStabilityReward,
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
    "CostOfTransportReward",
    "GaitCostOfTransport",
    "LocomotionReward",
    "MeanVelocityReward",
    "RewardTerm",
    "StabilityTerms",
    "SupportFrame",
    "VelocityTrackingReward",
    "ZMPStabilityReward",
    "cost_of_transport",
    "edge_distance",
    "make_reward_transform",
    "modified_zmp",
    "servo_power",
    "sin_tau",
    "stability_terms",
    "stability_weights",
    "support_line_weights",
    "virtual_support_frame",
    "zero_moment_point",
    "zmp_gain",
]
