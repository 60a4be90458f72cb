"""DNN-CPG building blocks (SPEC §2): Hopf bank, complex MLP, encoders, the core and its TorchRL actor.

Input conventions of the MePed env (``meped_rl.envs``), in the order the actor concatenates them:

- motion state: :data:`MOTION_STATE_KEYS` = ``command`` (2: ``[v_forward (m/s), yaw_rate
  (rad/s)]``, heading frame);
- robot state: :data:`ROBOT_STATE_KEYS` = joint_pos (8), joint_pos_delta (8), orientation (4,
  quaternion w-first), angular_velocity (3), linear_acceleration (3): 26 values.

Both lists live in :mod:`meped_rl.modules.keys`, the single copy every module reads.

The cores (oscillators, complex MLP, encoders, :class:`DNNCPG`) are imported here and need only torch:
the torch-only runner (``meped_rl.export.runner``) imports this package on the robot's host. The
TensorDict/TorchRL side, :class:`~meped_rl.modules.actor.DNNCPGActor`, :func:`make_dnn_cpg_actor`, the
critics and their factories, is exported lazily: its module is imported on first access of the name
(``meped_rl.modules.DNNCPGActor``), so ``import meped_rl.modules`` alone never loads torchrl or tensordict.
"""

from meped_rl.modules.complex import ACTIVATIONS, ComplexActivation, ComplexLinear, ComplexMLP
from meped_rl.modules.dnn_cpg import DNNCPG, DNNCPGConfig, SimpleDNNCPG, SimpleDNNCPGConfig
from meped_rl.modules.encoders import MotionEncoder, RobotStateEncoder, VisionEncoder
from meped_rl.modules.heading_hold import HeadingHold
from meped_rl.modules.hopf import (
    INTEGRATORS,
    HopfOscillator,
    hopf_euler_step,
    hopf_exact_step,
    hopf_rk4_step,
    hopf_vector_field,
)
from meped_rl.modules.keys import MOTION_STATE_DIM, MOTION_STATE_KEYS, ROBOT_STATE_DIM, ROBOT_STATE_KEYS
from meped_rl.modules.speed_loop import SpeedEstimator, SpeedLoop, load_speed_estimator
from meped_rl.modules.stance import StanceGate

__all__ = [
    "ACTIVATIONS",
    "DNNCPG",
    "DNNCPGConfig",
    "INTEGRATORS",
    "MOTION_STATE_DIM",
    "MOTION_STATE_KEYS",
    "ROBOT_STATE_DIM",
    "ROBOT_STATE_KEYS",
    "ComplexActivation",
    "ComplexLinear",
    "ComplexMLP",
    "HeadingHold",
    "HopfOscillator",
    "MotionEncoder",
    "RobotStateEncoder",
    "SimpleDNNCPG",
    "SimpleDNNCPGConfig",
    "SpeedEstimator",
    "SpeedLoop",
    "StanceGate",
    "VisionEncoder",
    "hopf_euler_step",
    "hopf_exact_step",
    "hopf_rk4_step",
    "hopf_vector_field",
    "load_speed_estimator",
]

#: Names exported from the TorchRL-dependent modules, imported on first access (module ``__getattr__``).
_LAZY: dict[str, str] = {
    **dict.fromkeys(("DNNCPGActor", "make_dnn_cpg_actor", "env_specs", "INPUT_SCALES", "STATE_KEY", "OMEGA_KEY",
                     "MU_KEY", "LOOKAHEAD_KEY", "HeadingHoldModule", "HeadingHoldPolicy", "with_heading_hold",
                     "HOLD_STATE_KEY", "HOLD_COMMAND_KEY", "SpeedLoopModule", "SpeedLoopActionRecord",
                     "SpeedLoopPolicy", "with_speed_loop", "SPEED_COMMAND_KEY", "StanceGateModule",
                     "StancePolicy", "with_stance", "STANCE_BLEND_KEY"), "meped_rl.modules.actor"),
    **dict.fromkeys(("RecurrentCritic", "MLPCritic", "CriticModule", "GRU", "make_critic",
                     "make_action_history_transform", "default_state_keys", "CRITIC_KINDS", "HISTORY_KEY",
                     "VALUE_KEY"), "meped_rl.modules.critic"),
}
__all__ += sorted(_LAZY)


def __getattr__(name: str) -> object:
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
