"""MePed environments: dm-control tasks (``SUITE``, ``load``) and TorchRL envs (``EnvSpec``, ``make_env``)."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede dm_control's GL import

from meped_rl.envs.config import (  # noqa: E402
    CommandConfig,
    DomainRandomization,
    TaskConfig,
    TerminationConfig,
)
from meped_rl.envs.physics import MePedPhysics  # noqa: E402
from meped_rl.envs.spec import EnvSpec, make_env  # noqa: E402
from meped_rl.envs.suite import CONTROL_TIMESTEP, SUITE, MePedEnvironment, load, make_physics  # noqa: E402
from meped_rl.envs.tasks import PHYSICS_KEYS, PROPRIOCEPTION_KEYS, Rough, Walk  # noqa: E402
from meped_rl.envs.torchrl_env import MePedEnv, get_physics  # noqa: E402

__all__ = [
    "CONTROL_TIMESTEP", "PHYSICS_KEYS", "PROPRIOCEPTION_KEYS", "SUITE", "CommandConfig", "DomainRandomization",
    "EnvSpec", "MePedEnv", "MePedEnvironment", "MePedPhysics", "Rough", "TaskConfig", "TerminationConfig", "Walk",
    "get_physics", "load", "make_env", "make_physics",
]
