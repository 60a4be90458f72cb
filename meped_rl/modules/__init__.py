"""DNN-CPG building blocks (SPEC §2): Hopf bank, complex MLP, encoders, the core and its TorchRL actor.

Input conventions of the MePed env (``meped_rl.envs``), in the order the actor concatenates them:

- motion state: :data:`MOTION_STATE_KEYS` = ``command`` (4: heading unit vector 2 + desired velocity
  vector 2, body frame, m/s);
- robot state: :data:`ROBOT_STATE_KEYS` = joint_pos (8), joint_pos_delta (8), orientation (4,
  quaternion w-first), angular_velocity (3), linear_acceleration (3): 26 values.

Both lists live in :mod:`meped_rl.modules.keys`, the single copy every module reads.
"""

from meped_rl.modules.complex import ACTIVATIONS, ComplexActivation, ComplexLinear, ComplexMLP
from meped_rl.modules.dnn_cpg import DNNCPG, SimpleDNNCPG
from meped_rl.modules.encoders import MotionEncoder, RobotStateEncoder, VisionEncoder
from meped_rl.modules.hopf import (
    INTEGRATORS,
    HopfOscillator,
    hopf_euler_step,
    hopf_exact_step,
    hopf_rk4_step,
    hopf_vector_field,
)
from meped_rl.modules.keys import MOTION_STATE_DIM, MOTION_STATE_KEYS, ROBOT_STATE_DIM, ROBOT_STATE_KEYS

__all__ = [
    "ACTIVATIONS",
    "DNNCPG",
    "INTEGRATORS",
    "MOTION_STATE_DIM",
    "MOTION_STATE_KEYS",
    "ROBOT_STATE_DIM",
    "ROBOT_STATE_KEYS",
    "ComplexActivation",
    "ComplexLinear",
    "ComplexMLP",
    "HopfOscillator",
    "MotionEncoder",
    "RobotStateEncoder",
    "SimpleDNNCPG",
    "VisionEncoder",
    "hopf_euler_step",
    "hopf_exact_step",
    "hopf_rk4_step",
    "hopf_vector_field",
]
