"""One builder for every MePed TorchRL env: :class:`EnvSpec` holds what defines an env except its seed, and
:meth:`EnvSpec.build` assembles it the same way for every caller (training, evaluation, calibration, the
export's closed-loop check, the behaviours).

The transforms, in order (each present only when the spec asks for it):

1. ``InitTracker`` (``is_init``) and ``StepCounter`` (``step_count``);
2. ``ArenaObservations`` for the arena tasks (``obstacles``, ``search``: beacon, privileged object, success
   and collision keys; ``meped_rl.envs.arena``);
3. the reward: ``reward="task"`` keeps the task's own [0, 1] tracking reward; ``reward="locomotion"`` replaces
   it by the composed ZMP-stability / cost-of-transport / velocity-tracking reward
   (:func:`meped_rl.rewards.make_reward_transform`) of ``reward_weights`` over its ``DEFAULT_WEIGHTS`` and
   ``reward_options`` over the :class:`~meped_rl.rewards.RewardOptions` defaults -- the one place those
   defaults live;
4. ``ZeroRewardOnDivergence``: a step during which the physics diverged gets reward 0 after every reward
   transform (the env ends that robot's episode with the last good observation, so no reward may be computed
   from it);
5. the policy's transforms, when :meth:`EnvSpec.build` is given them: the actor's primer (its recurrent state
   in the env's specs) and the critic's action history (``meped_rl.modules.critic``).

Seeds: robot ``i`` is seeded ``seed + i`` (numpy seeds, ``0 .. 2**32 - 1``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from torchrl.envs import Compose, InitTracker, StepCounter, Transform, TransformedEnv

from meped_rl.envs.config import check_seed, is_integer
from meped_rl.envs.torchrl_env import DEFAULT_PIXELS_SIZE, MePedEnv, ZeroRewardOnDivergence

REWARDS: tuple[str, ...] = ("task", "locomotion")
ARENA_TASKS: tuple[str, ...] = ("obstacles", "search")


@dataclass(frozen=True)
class EnvSpec:
    """A MePed env without its seed: ``num_envs`` robots (batch ``(num_envs,)``) of ``task`` and ``variant``,
    episodes of ``time_limit`` s (None: the task's), the ``reward`` (``task`` or ``locomotion``, with
    ``reward_weights`` and ``reward_options``, module docstring), ``task_options`` for the task config
    (``command``, ``termination``, ``randomization``, ``init_joint_noise``, ``roughness``: see
    :class:`~meped_rl.envs.config.TaskConfig`), physics on ``threads`` threads, the onboard camera's
    ``pixels_size`` image when ``from_pixels``.

    ``reward`` and the names of ``reward_options`` are checked here (``ValueError`` naming them); the rest
    when the env is built, by the env and the reward transform.
    """

    task: str = "walk"
    variant: str = "simplified"
    num_envs: int = 1
    time_limit: float | None = None
    reward: str = "task"
    reward_weights: Mapping[str, float] | None = None
    reward_options: Mapping[str, Any] = field(default_factory=dict)
    task_options: Mapping[str, Any] = field(default_factory=dict)
    threads: int = 1
    from_pixels: bool = False
    pixels_size: tuple[int, int] = DEFAULT_PIXELS_SIZE

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ValueError(f"unknown reward {self.reward!r}; valid rewards: {', '.join(REWARDS)}")
        if self.reward_options and self.reward != "locomotion":
            raise ValueError(f"reward_options {sorted(self.reward_options)} need reward='locomotion' (the task's "
                             f"own reward has no options), got reward={self.reward!r}")
        if self.reward_options:
            from meped_rl.rewards import RewardOptions

            fields = {f.name for f in dataclasses.fields(RewardOptions)}
            unknown = sorted(set(self.reward_options) - fields)
            if unknown:
                raise ValueError(f"unknown reward options {unknown}; valid: {sorted(fields)}")

    def replace(self, **changes: Any) -> EnvSpec:
        """A copy with ``changes`` (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def build(self, seed: int = 0, primer: Transform | None = None, history: int = 0) -> TransformedEnv:
        """The env of this spec, robot ``i`` seeded ``seed + i``, with the transforms of the module docstring;
        ``primer`` (an actor's ``make_tensordict_primer()``) and ``history`` (the critic's action history
        length, 0: none) append the policy's transforms."""
        check_seed("seed", seed, self.num_envs if is_integer(self.num_envs) and self.num_envs >= 1 else 1)
        if not is_integer(history) or history < 0:
            raise ValueError(f"history must be an integer >= 0 (the critic's action history length), got "
                             f"{history!r}")
        base = MePedEnv(self.task, self.variant, self.num_envs, self.threads, self.from_pixels, self.pixels_size,
                        self.time_limit, **self.task_options)
        transforms: list[Transform] = [InitTracker(), StepCounter()]
        if self.task in ARENA_TASKS:
            from meped_rl.envs.arena import ArenaObservations

            transforms.append(ArenaObservations(self.task))
        if self.reward == "locomotion":
            from meped_rl.rewards import make_reward_transform

            weights = None if self.reward_weights is None else dict(self.reward_weights)
            transforms.append(make_reward_transform("locomotion", self.variant, weights, **self.reward_options))
        transforms.append(ZeroRewardOnDivergence())  # the task's own reward of a diverged step is 0 already
        if primer is not None:
            transforms.append(primer)
        if history:
            from meped_rl.modules.critic import make_action_history_transform

            transforms.append(make_action_history_transform(history))
        env = TransformedEnv(base, Compose(*transforms))
        env.set_seed(int(seed))
        return env


def make_env(task: str = "walk", variant: str = "simplified", seed: int = 0, num_envs: int = 1,
             from_pixels: bool = False, pixels_size: tuple[int, int] = DEFAULT_PIXELS_SIZE,
             time_limit: float | None = None, reward: str = "task", reward_weights: Mapping[str, float] | None = None,
             threads: int = 1, reward_options: Mapping[str, Any] | None = None,
             **task_options: Any) -> TransformedEnv:
    """``EnvSpec(...).build(seed)``: a TorchRL env of ``num_envs`` robots of the MePed ``task``
    (``walk``, ``rough``, ``obstacles``, ``search``) and ``variant``, robot ``i`` seeded ``seed + i``.

    ``reward="task"`` keeps the task's own [0, 1] tracking reward; ``reward="locomotion"`` replaces it by the
    composed reward of ``meped_rl.rewards`` (``reward_weights``, ``reward_options``: module docstring).
    ``task_options`` go to the task config (``command``, ``termination``, ``randomization``,
    ``init_joint_noise``, ``roughness``).
    """
    spec = EnvSpec(task, variant, num_envs, time_limit, reward, reward_weights, dict(reward_options or {}),
                   task_options, threads, from_pixels, pixels_size)
    return spec.build(seed)
