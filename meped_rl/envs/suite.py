"""MePed tasks registered like ``dm_control.suite``: ``SUITE`` of factories and ``load``.

Control runs at 50 Hz (``CONTROL_TIMESTEP`` = 20 ms) over the model's 2 ms physics step: 10 substeps.
The 2 ms step is the largest at which the four-bar connects stay closed to < 0.1 mm under full-range
servo steps (MuJoCo clamps a constraint's time constant to two steps); 50 Hz is the rate of the
Arduino's servo bus frames and gives the CPG 20+ samples per gait cycle of 0.5 s or longer.
"""

from __future__ import annotations

import dataclasses
import numbers
from typing import Any

import dm_env
import mujoco
import numpy as np
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.utils import containers

from meped_rl.assets import check_variant, model_path
from meped_rl.envs.arena import BEHAVIOUR_TIME_LIMIT, ArenaTask, make_arena_physics
from meped_rl.envs.command import CommandConfig
from meped_rl.envs.config import DomainRandomization, TaskConfig, TerminationConfig
from meped_rl.envs.physics import MePedPhysics
from meped_rl.envs.tasks import CONTROL_TIMESTEP, Rough, Walk

DEFAULT_TIME_LIMIT = 20.0  # s
TERRAIN_SIZE = 3.0  # m, half-width of the rough heightfield
TERRAIN_MAX_HEIGHT = 0.05  # m, heightfield z scale (roughness is a fraction of it)
TERRAIN_RESOLUTION = 121  # samples per side (5 cm spacing)

SUITE = containers.TaggedTasks()


class MePedEnvironment(control.Environment):
    """``control.Environment`` with a flat-vector step and a clean end on physics divergence.

    ``step_vector`` is the control step without building dm-env structures (the batched TorchRL env
    calls it); ``step`` wraps it into the usual ``TimeStep``. dm-control raises ``PhysicsError`` when
    MuJoCo warns of an unstable state; a long training run must not crash on it, so the step returns
    ``LAST`` with discount 0 and the last good observation, and the next ``reset`` starts a clean
    episode. ``physics_errors`` counts them.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.physics_errors = 0

    def step_vector(self, action: np.ndarray) -> tuple[dm_env.StepType, float, float, np.ndarray]:
        """One control step: ``(step_type, reward, discount, flat observation)``.

        Same semantics as ``control.Environment.step`` (time limit -> discount 1, termination -> the
        task's discount); call ``reset`` first when the previous step ended the episode.
        """
        if self._reset_next_step:
            raise RuntimeError("the episode has ended: call reset() before stepping again")
        task, physics = self._task, self._physics
        try:
            task.before_step(action, physics)
            physics.step(self._n_sub_steps)
            task.after_step(physics)
        except control.PhysicsError:
            self.physics_errors += 1
            self._reset_next_step = True
            return dm_env.StepType.LAST, 0.0, 0.0, task.last_vector
        reward = task.get_reward(physics)
        vector = task.observation_vector(physics)
        self._step_count += 1
        discount = 1.0 if self._step_count >= self._step_limit else task.get_termination(physics)
        if discount is None:
            return dm_env.StepType.MID, reward, 1.0, vector
        self._reset_next_step = True
        return dm_env.StepType.LAST, reward, discount, vector

    def step(self, action: np.ndarray) -> dm_env.TimeStep:
        if self._reset_next_step:
            return self.reset()
        step_type, reward, discount, vector = self.step_vector(action)
        return dm_env.TimeStep(step_type, reward, discount, self._task.observation_from_vector(vector))


def make_task_config(**kwargs: Any) -> TaskConfig:
    """``TaskConfig`` from keyword arguments; nested groups may be dicts (``command={...}``)."""
    groups = {"command": CommandConfig, "termination": TerminationConfig, "randomization": DomainRandomization}
    valid = {f.name for f in dataclasses.fields(TaskConfig)}
    unknown = set(kwargs) - valid
    if unknown:
        raise ValueError(f"unknown task option(s) {sorted(unknown)}; valid options: {sorted(valid)}")
    for name, cls in groups.items():
        value = kwargs.get(name)
        if isinstance(value, dict):
            fields = {f.name for f in dataclasses.fields(cls)}
            bad = set(value) - fields
            if bad:
                raise ValueError(f"unknown {name} option(s) {sorted(bad)}; valid: {sorted(fields)}")
            kwargs[name] = cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in value.items()})
    return TaskConfig(**kwargs)


def make_physics(variant: str = "simplified", terrain: bool = False) -> MePedPhysics:
    """Compile the scene of ``variant``; ``terrain`` swaps the floor plane for a heightfield."""
    check_variant(variant)
    if not terrain:
        return MePedPhysics.from_xml_path(str(model_path(variant)))
    spec = mujoco.MjSpec.from_file(str(model_path(variant)))
    spec.add_hfield(name="terrain", nrow=TERRAIN_RESOLUTION, ncol=TERRAIN_RESOLUTION,
                    size=[TERRAIN_SIZE, TERRAIN_SIZE, TERRAIN_MAX_HEIGHT, 0.05],
                    userdata=[0.0] * (TERRAIN_RESOLUTION * TERRAIN_RESOLUTION))
    floor = spec.geom("floor")
    floor.type = mujoco.mjtGeom.mjGEOM_HFIELD
    floor.hfieldname = "terrain"
    return MePedPhysics.from_model(wrapper.MjModel(spec.compile()))  # compiled once, no XML round trip


def check_time_limit(time_limit: float) -> float:
    """Return ``time_limit`` (s) as a float, or raise ``ValueError`` unless it is a number > 0 (inf: none)."""
    if (not isinstance(time_limit, numbers.Real) or isinstance(time_limit, (bool, np.bool_))
            or not float(time_limit) > 0.0):  # also refuses NaN
        raise ValueError(f"time_limit must be a number of seconds > 0 (inf for none), got {time_limit!r}")
    return float(time_limit)


def _environment(task: Walk, physics: MePedPhysics, time_limit: float,
                 environment_kwargs: dict | None) -> MePedEnvironment:
    time_limit = check_time_limit(time_limit)
    task.episode_duration = time_limit  # the length of the command schedules it draws
    kwargs = {"control_timestep": CONTROL_TIMESTEP, **(environment_kwargs or {})}
    return MePedEnvironment(physics, task, time_limit=time_limit, **kwargs)


@SUITE.add("benchmarking")
def walk(variant: str = "simplified", time_limit: float = DEFAULT_TIME_LIMIT,
         random: int | np.random.RandomState | None = None, environment_kwargs: dict | None = None,
         **task_kwargs: Any) -> MePedEnvironment:
    """Walk on flat ground at the commanded heading and velocity."""
    return _environment(Walk(make_task_config(**task_kwargs), random=random), make_physics(variant),
                        time_limit, environment_kwargs)


@SUITE.add("benchmarking")
def rough(variant: str = "simplified", time_limit: float = DEFAULT_TIME_LIMIT,
          random: int | np.random.RandomState | None = None, environment_kwargs: dict | None = None,
          **task_kwargs: Any) -> MePedEnvironment:
    """Walk on a seeded heightfield of ``roughness`` metres peak to peak."""
    return _environment(Rough(make_task_config(**task_kwargs), random=random),
                        make_physics(variant, terrain=True), time_limit, environment_kwargs)


@SUITE.add("behaviours")
def obstacles(variant: str = "simplified", time_limit: float = BEHAVIOUR_TIME_LIMIT,
              random: int | np.random.RandomState | None = None, environment_kwargs: dict | None = None,
              **task_kwargs: Any) -> MePedEnvironment:
    """Reach a goal 2-3 m away through seeded obstacles, seen as a beacon (``meped_rl.envs.arena``)."""
    task_kwargs.setdefault("command", {"fixed": (0.0, 0.0)})  # a behaviour writes the command
    return _environment(ArenaTask("obstacles", make_task_config(**task_kwargs), random=random),
                        make_arena_physics(variant), time_limit, environment_kwargs)


@SUITE.add("behaviours")
def search(variant: str = "simplified", time_limit: float = BEHAVIOUR_TIME_LIMIT,
           random: int | np.random.RandomState | None = None, environment_kwargs: dict | None = None,
           **task_kwargs: Any) -> MePedEnvironment:
    """Find a red ball out of view in a seeded arena, with the camera (``meped_rl.envs.arena``)."""
    task_kwargs.setdefault("command", {"fixed": (0.0, 0.0)})
    return _environment(ArenaTask("search", make_task_config(**task_kwargs), random=random),
                        make_arena_physics(variant), time_limit, environment_kwargs)


#: The suite's tasks by tag: walking under a command (the DNN-CPG's training and evaluation tasks), and the
#: arena behaviours that write the command themselves.
LOCOMOTION_TASKS: tuple[str, ...] = tuple(SUITE.tagged("benchmarking"))
BEHAVIOUR_TASKS: tuple[str, ...] = tuple(SUITE.tagged("behaviours"))


def load(task: str, variant: str = "simplified", random: int | np.random.RandomState | None = None,
         environment_kwargs: dict | None = None, **task_kwargs: Any) -> MePedEnvironment:
    """The dm-control ``Environment`` of ``task`` (``walk``, ``rough``, ``obstacles``, ``search``) for ``variant``."""
    if task not in SUITE:
        raise ValueError(f"unknown MePed task {task!r}; valid tasks: {', '.join(sorted(SUITE))}")
    check_variant(variant)
    return SUITE[task](variant=variant, random=random, environment_kwargs=environment_kwargs, **task_kwargs)
