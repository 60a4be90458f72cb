"""Builders of the DDPG fine-tuning (SPEC §6, report ch. 5), in the style of TorchRL's sota ``ddpg/utils.py``;
the behaviour recipes build their learners with them too, and every recipe runs them in
:func:`meped_rl.training.loop.train_off_policy`.

Each builder does one thing and takes its section of a validated recipe config (:data:`SCHEMA`,
``recipes/configs/train_ddpg.yaml``; the behaviour recipes' sections of the same names) or plain arguments (the
env builders of the locomotion recipe take its whole config): the env (an ``EnvSpec`` with the locomotion reward,
the actor's primer and the critic's action history), the DNN-CPG actor (pre-trained or from scratch),
the critic (:func:`meped_rl.modules.critic.make_critic`), exploration noise (Gaussian or OU, annealed,
projected into the joint ranges), the collector (``Collector``, ``MultiSyncCollector`` for
``collector.num_workers > 1``, or TorchRL's ``RayCollector`` for ``collector.backend=ray``), the replay
buffer (``LazyTensorStorage`` or ``LazyMemmapStorage``; random transitions or trajectory slices),
``DDPGLoss``, the soft target update and the fused Adam optimisers, and one update step (:func:`update`:
the DDPG losses as tensor code, optionally ``torch.compile``-d) with gradient clipping and a NaN guard.

**TD3** (Fujimoto et al. 2018) is the same update with three options: twin critics and the
smaller of their target values (``critic.twin``), target-policy smoothing noise (``optim.target_noise``,
``optim.noise_clip``: :class:`TargetSmoothing`) and delayed actor and target updates (``optim.policy_delay``:
:func:`update_schedule`). With ``twin: false``, ``target_noise: 0`` and ``policy_delay: 1`` it is DDPG,
number for number.

**Episodes = collector iterations.** Each collector iteration resets every env and runs
``env.episode_steps`` control steps (the env's time limit, so the last step is marked ``truncated``); an
episode ended by a fall restarts inside the batch. An iteration boundary is therefore a state from
which nothing but RNG states carries over, which is what makes a checkpoint there resume exactly
(:mod:`meped_rl.training.checkpoint`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    RandomSampler,
    SliceSampler,
    TensorDictReplayBuffer,
)
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.modules import AdditiveGaussianModule, OrnsteinUhlenbeckProcessModule, recurrent_mode
from torchrl.objectives import DDPGLoss, SoftUpdate
from torchrl.objectives.utils import distance_loss

from meped_rl.assets import VARIANTS
from meped_rl.envs import CONTROL_TIMESTEP, EnvSpec
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS, CommandConfig
from meped_rl.envs.config import RANDOMIZATION_KEYS, DomainRandomization, TaskConfig
from meped_rl.envs.seeds import MAX_RUN_SEED, SELECTION_SEEDS, WORKER_SEED_STRIDE
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.modules.actor import DNNCPGActor, make_dnn_cpg_actor
from meped_rl.modules.critic import (
    CriticConfig,
    CriticModule,
    make_action_history_transform,
    make_critic,
)
from meped_rl.training.config import Config, Field, Section, build, builds, dataclass_fields, dataclass_section

_pos = Field(float, gt=0.0)
#: ``env`` keys that are fields of the env's ``CommandConfig`` (recipe name: field), and of its ``TaskConfig``;
#: ``env.randomization`` keys that are its ``DomainRandomization``'s; ``critic``: every ``CriticConfig`` field
COMMAND_KEYS = {"speed_range": "forward_range", "yaw_rate_range": "yaw_rate_range"}
TASK_KEYS = ("init_joint_noise",)
CRITIC_KEYS = tuple(f.name for f in dataclasses.fields(CriticConfig))

SCHEMA: dict[str, Any] = {
    "run": Field(str, help="outputs go to outputs/<run>/ddpg"),
    "seed": Field(int, low=0, high=MAX_RUN_SEED, help=f"robot i of worker w is seeded seed + {WORKER_SEED_STRIDE} w + "
                  f"i; the periodic evaluation seed + {SELECTION_SEEDS} + k, both inside the training seed range "
                  "(meped_rl.envs.seeds)"),
    "threads": Field(int, low=1, high=256, help="torch CPU threads"),
    "resume": Field(bool, help="continue from outputs/<run>/ddpg/checkpoint"),
    "env": Section({
        "task": Field(str, choices=LOCOMOTION_TASKS),
        "variant": Field(str, choices=VARIANTS),
        "num_envs": Field(int, low=1, high=1024, help="robots stepped together in one batched env"),
        "episode_steps": Field(int, low=2, help="control steps per episode = per collector iteration"),
        "reward": Field(str, choices=("task", "locomotion")),
        "reward_weights": {
            "stability": Field(float), "energy": Field(float), "velocity": Field(float), "task": Field(float),
            "mean_velocity": Field(float, help="weight of the gait-averaged velocity tracking term"),
            "gait_cot": Field(float, help="weight of the gait-averaged cost-of-transport term (-COT)"),
            "yaw_rate": Field(float, help="weight of the gait-averaged yaw-rate tracking term"),
        },
        "mean_velocity": {
            "sigma": Field(float, gt=0.0, help="m/s, width of the mean-velocity tracking kernel"),
            "time_constant": Field(float, gt=0.0, help="s, of the exponential average of the base velocity"),
            "band": Field(float, low=0.0, high=1.0, help="fraction of the commanded speed scored 1 (flat top)"),
            "yaw_rate_sigma": Field(float, gt=0.0, help="rad/s, width of the gait-averaged yaw-rate kernel"),
        },
        # the env's TaskConfig: its command ranges, initial joint noise and randomisation, checked by it
        **dataclass_fields(CommandConfig, COMMAND_KEYS, speed_range="commanded forward speeds (m/s)",
                           yaw_rate_range="commanded yaw rates (rad/s)"),
        **dataclass_fields(TaskConfig, TASK_KEYS, init_joint_noise="rad, uniform around the zero pose"),
        "randomization": dataclass_section(
            DomainRandomization, RANDOMIZATION_KEYS, {"enabled": Field(bool, help="domain randomisation of the "
                                                                       "training episodes")},
            friction="x the nominal sliding friction", mass_scale="x each body's mass and inertia",
            payload="load on the base, fraction of the robot's mass", servo_gain_scale="x each servo's position gain",
            action_delay="control steps of action latency"),
    }, builds(CommandConfig, COMMAND_KEYS), builds(TaskConfig, TASK_KEYS)),
    "actor": {
        "init": Field(str, choices=("pretrained", "scratch")),
        "checkpoint": Field(str, nullable=True, help="pre-training checkpoint (init=pretrained)"),
        "horizon": Field(int, low=0, high=100, help="lookahead actions for the stability reward (0: none)"),
        "trainable": Field(str, choices=("all", "feedback", "robot_encoder"),
                           help="parts of the DNN-CPG DDPG trains (feedback: all but the motion encoder)"),
    },
    "critic": dataclass_section(CriticConfig, CRITIC_KEYS, kind="recurrent or mlp (meped_rl.modules.critic)",
                                history="K past actions in the recurrent critic",
                                extra_keys="privileged observation keys added to the critic's state",
                                twin="two critics, TD target from the smaller target value (TD3's clipped "
                                     "double-Q)"),
    "exploration": {
        "kind": Field(str, choices=("gaussian", "ou")),
        "sigma_init": Field(float, low=0.0, help="rad (Gaussian std / OU sigma)"),
        "sigma_end": Field(float, low=0.0),
        "annealing_iterations": Field(int, low=1, help="collector iterations from sigma_init to sigma_end"),
        "ou_theta": _pos,
    },
    "collector": {
        "total_frames": Field(int, low=1, help="env frames of the whole run (warm-up included)"),
        "backend": Field(str, choices=("local", "ray"), help="local processes, or TorchRL's RayCollector"),
        "num_workers": Field(int, low=1, high=64, help="local: > 1 MultiSyncCollector processes; ray: Ray actors"),
        "ray_address": Field(str, nullable=True, help="backend=ray: ray.init address (auto, ray://head:10001; "
                                                      "null: the running cluster, or a new local one)"),
        "warmup_frames": Field(int, low=0, help="frames collected before the first update"),
        "warmup_policy": Field(str, choices=("policy", "random"), help="warm-up by the (noisy) actor or random"),
    },
    "replay_buffer": {
        "size": Field(int, low=1),
        "memmap": Field(bool, help="LazyMemmapStorage on disk instead of LazyTensorStorage in memory"),
        "sampler": Field(str, choices=("random", "slice"), help="transitions, or trajectory slices"),
        "slice_len": Field(int, low=2, help="steps per slice (sampler=slice)"),
    },
    "optim": {
        "batch_size": Field(int, low=1),
        "utd_ratio": Field(float, gt=0.0, help="gradient updates per collected frame"),
        "actor_lr": _pos,
        "critic_lr": _pos,
        "weight_decay": Field(float, low=0.0),
        "gamma": Field(float, gt=0.0, high=1.0),
        "tau": Field(float, gt=0.0, high=1.0, help="SoftUpdate rate of the target networks"),
        "max_grad_norm": _pos,
        "loss_function": Field(str, choices=("l2", "smooth_l1", "l1")),
        "critic_warmup_updates": Field(int, low=0, help="critic-only updates before the actor learns"),
        "policy_delay": Field(int, low=1, high=100, help="TD3: the actor and the target networks step every "
                                                         "policy_delay-th update (1: every update, DDPG)"),
        "target_noise": Field(float, low=0.0, high=1.0, help="TD3: rad, std of the Gaussian noise added to the "
                                                             "target actor's action in the TD target (0: none)"),
        "noise_clip": Field(float, low=0.0, high=1.0, help="TD3: rad, that noise clipped to +-noise_clip"),
        "bc_weight": Field(float, low=0.0, help="weight of the mean squared deviation (rad^2) from the "
                                                "initial actor's actions added to the actor loss (0: off)"),
        "compile": Field(bool, help="torch.compile the update's losses (same numbers; ~25 s of compilation at the "
                                    "start of the run)"),
    },
    "logger": {
        "backend": Field(str, choices=("csv", "tensorboard", "wandb")),
        "eval_every": Field(int, low=1, help="collector iterations between deterministic evaluations"),
        "eval_episodes": Field(int, low=1),
        "eval_seconds": _pos,
        "eval_speeds": Field(list, item=float, min_length=1, low=FORWARD_LIMITS[0], high=FORWARD_LIMITS[1],
                             help="v_forward of each evaluation command (m/s), paired with eval_yaw_rates"),
        "eval_yaw_rates": Field(list, item=float, min_length=1, low=YAW_RATE_LIMITS[0], high=YAW_RATE_LIMITS[1],
                                help="yaw rate of each evaluation command (rad/s), paired with eval_speeds"),
        "checkpoint_every": Field(int, low=1, help="gradient updates between checkpoints"),
        "progress": Field(bool),
    },
}


def check_consistency(cfg: Config) -> None:
    """Cross-key checks (``ValueError`` naming the keys) across sections; each section's own values are checked
    while the config loads (the env's and the critic's by their dataclasses)."""
    if len(cfg.logger.eval_speeds) != len(cfg.logger.eval_yaw_rates):
        raise ValueError(f"config keys 'logger.eval_speeds' ({len(cfg.logger.eval_speeds)} items) and "
                         f"'logger.eval_yaw_rates' ({len(cfg.logger.eval_yaw_rates)}) must pair up: same length")
    if cfg.exploration.sigma_end > cfg.exploration.sigma_init:
        raise ValueError("config key 'exploration.sigma_end' must be <= exploration.sigma_init")
    if cfg.optim.target_noise > 0 and cfg.optim.noise_clip <= 0:
        raise ValueError(f"config key 'optim.noise_clip' must be > 0 when optim.target_noise > 0 (got "
                         f"{cfg.optim.noise_clip}: the clipped noise would be 0)")
    if cfg.actor.init == "pretrained" and not cfg.actor.checkpoint:
        raise ValueError("config key 'actor.checkpoint' must name a pre-training checkpoint when actor.init=pretrained")
    if cfg.replay_buffer.size < cfg.optim.batch_size:
        raise ValueError(f"config key 'replay_buffer.size' ({cfg.replay_buffer.size}) must be >= optim.batch_size "
                         f"({cfg.optim.batch_size})")
    if cfg.replay_buffer.sampler == "slice":
        if cfg.replay_buffer.slice_len > cfg.env.episode_steps:
            raise ValueError("config key 'replay_buffer.slice_len' must be <= env.episode_steps")
        if cfg.optim.batch_size % cfg.replay_buffer.slice_len:
            raise ValueError("config key 'optim.batch_size' must be a multiple of replay_buffer.slice_len")


def frames_per_batch(cfg: Config) -> int:
    """Frames of one collector iteration: every env of every worker runs one episode."""
    return cfg.env.num_envs * cfg.env.episode_steps * cfg.collector.num_workers


# ------------------------------------------------------------------------------------------------
# Environment, actor, critic, exploration
# ------------------------------------------------------------------------------------------------
def reward_weights(env_cfg: Config) -> dict[str, float]:
    """Every term's weight for ``env_cfg``: the ``reward_weights`` (``reward=locomotion``), or the task's own
    reward plus the gait-averaged terms, the others 0 (``reward=task``)."""
    weights = dict(env_cfg.reward_weights.items())
    if env_cfg.reward == "task":
        kept = ("mean_velocity", "gait_cot", "yaw_rate")
        return {k: 1.0 if k == "task" else (v if k in kept else 0.0) for k, v in weights.items()}
    return weights


def task_config(env_cfg: Config) -> TaskConfig:
    """The env's ``TaskConfig`` of the recipe's ``env`` section (checked by it when the config loaded): the command
    ranges, the initial joint noise and, when ``randomization.enabled``, the randomisation ranges."""
    command = build(CommandConfig, env_cfg, COMMAND_KEYS, "env.")
    randomization = (build(DomainRandomization, env_cfg.randomization, RANDOMIZATION_KEYS, "env.randomization.")
                     if env_cfg.randomization.enabled else DomainRandomization())
    return build(TaskConfig, env_cfg, TASK_KEYS, "env.", command=command, randomization=randomization)


def reward_options(env_cfg: Config) -> dict[str, float]:
    """The reward's options of ``env_cfg`` (its ``mean_velocity`` section): the gait-averaged velocity and
    yaw-rate terms' widths, time constant and band, as :class:`meped_rl.rewards.RewardOptions` names them."""
    mv = env_cfg.mean_velocity
    return {"mean_velocity_sigma": mv.sigma, "mean_velocity_time_constant": mv.time_constant,
            "mean_velocity_band": mv.band, "yaw_rate_sigma": mv.yaw_rate_sigma}


def env_spec(env_cfg: Config, speed_range: tuple[float, float] | None = None, num_envs: int | None = None,
             episode_seconds: float | None = None) -> EnvSpec:
    """The :class:`meped_rl.envs.EnvSpec` of ``env_cfg`` (the ``env`` section): episodes of ``episode_steps``
    control steps, domain randomisation ``env.randomization`` when enabled, the locomotion reward with
    :func:`reward_weights` and :func:`reward_options`."""
    task = task_config(env_cfg)
    command = task.command if speed_range is None else dataclasses.replace(task.command, forward_range=speed_range)
    seconds = episode_seconds if episode_seconds is not None else env_cfg.episode_steps * CONTROL_TIMESTEP
    return EnvSpec(env_cfg.task, env_cfg.variant, num_envs or env_cfg.num_envs, seconds, "locomotion",
                   reward_weights(env_cfg), reward_options(env_cfg),
                   {"command": command, "init_joint_noise": task.init_joint_noise,
                    "randomization": task.randomization})  # fmt: skip


def make_base_env(env_cfg: Config, seed: int, speed_range: tuple[float, float] | None = None,
                  num_envs: int | None = None, episode_seconds: float | None = None) -> TransformedEnv:
    """The env of :func:`env_spec`, robot ``i`` seeded ``seed + i``, without the policy's transforms."""
    return env_spec(env_cfg, speed_range, num_envs, episode_seconds).build(seed)


def add_policy_transforms(env: TransformedEnv, actor: DNNCPGActor, history: int) -> TransformedEnv:
    """Append the actor's primer (its oscillator state) and the critic's action history to ``env``."""
    env.append_transform(actor.make_tensordict_primer())
    env.append_transform(make_action_history_transform(history))
    return env


def make_actor(actor_cfg: Config, env: EnvBase) -> DNNCPGActor:
    """The DNN-CPG actor, from the pre-training checkpoint (``init=pretrained``) or freshly initialised.

    The checkpoint is read by :func:`meped_rl.training.pretrain.load_pretrained_core`: ``FileNotFoundError`` for
    a missing one, ``ValueError`` naming the file for one it refuses (action bounds outside the actuator ranges,
    non-finite weights, ...)."""
    core = None
    if actor_cfg.init == "pretrained":
        from meped_rl.training.pretrain import load_pretrained_core

        core = load_pretrained_core(actor_cfg.checkpoint)
    return make_dnn_cpg_actor(env, core=core, horizon=actor_cfg.horizon)


#: Sub-modules of the DNN-CPG core frozen by ``actor.trainable``.
FROZEN_PARTS: dict[str, tuple[str, ...]] = {
    "all": (), "feedback": ("motion_encoder",), "robot_encoder": ("motion_encoder", "mlp"),
}


def freeze_actor_parts(actor: DNNCPGActor, trainable: str) -> list[str]:
    """Freeze (``requires_grad=False``) the core's sub-modules outside ``trainable``; return their names.

    ``feedback`` keeps the motion encoder (omega_0, mu: the rhythm and amplitude the pre-training fitted)
    and trains the robot-state pathway and the complex MLP, the part the pre-training left for RL.
    """
    if trainable not in FROZEN_PARTS:
        raise ValueError(f"unknown actor.trainable {trainable!r}; valid: {sorted(FROZEN_PARTS)}")
    for name in FROZEN_PARTS[trainable]:
        for p in getattr(actor.core, name).parameters():
            p.requires_grad_(False)
    return list(FROZEN_PARTS[trainable])


def make_train_env(env_cfg: Config, seed: int, history: int, actor: DNNCPGActor, worker: int = 0) -> TransformedEnv:
    """The training env of ``env_cfg`` (the ``env`` section) for worker ``worker``: robot ``i`` seeded
    ``seed + WORKER_SEED_STRIDE worker + i``, with the actor's primer and the critic's ``history`` last actions."""
    return env_spec(env_cfg).build(seed + WORKER_SEED_STRIDE * worker, actor.make_tensordict_primer(), history)


def make_ddpg_critic(critic_cfg: Config, env: EnvBase) -> CriticModule:
    """The critic of ``critic_cfg`` sized from ``env`` (extra keys the env lacks are an error)."""
    return make_critic(env, build(CriticConfig, critic_cfg, CRITIC_KEYS, "critic."))


def make_exploration(expl_cfg: Config, actor: TensorDictModuleBase, action_spec: Any,
                     iterations: int | None = None) -> TensorDictSequential:
    """``actor`` followed by annealed Gaussian or Ornstein-Uhlenbeck noise, projected into ``action_spec``'s
    bounds (the joint ranges); deterministic exploration (evaluation) skips the noise.

    Call ``policy[-1].step()`` once per collector iteration: sigma (Gaussian) or the noise scale (OU)
    goes linearly from ``sigma_init`` to ``sigma_end`` over ``annealing_iterations``.
    """
    spec = action_spec.clone().to(torch.float32)
    n = iterations or expl_cfg.annealing_iterations
    if expl_cfg.kind == "gaussian":
        noise = AdditiveGaussianModule(spec, sigma_init=float(expl_cfg.sigma_init), sigma_end=float(expl_cfg.sigma_end),
                                       annealing_num_steps=n, safe=True)
    else:
        eps_end = expl_cfg.sigma_end / expl_cfg.sigma_init if expl_cfg.sigma_init > 0 else 1.0
        noise = OrnsteinUhlenbeckProcessModule(spec, eps_init=1.0, eps_end=eps_end, annealing_num_steps=n,
                                               theta=expl_cfg.ou_theta, sigma=expl_cfg.sigma_init,
                                               dt=CONTROL_TIMESTEP, safe=True)
    return TensorDictSequential(actor, noise)


# ------------------------------------------------------------------------------------------------
# Collector, replay buffer
# ------------------------------------------------------------------------------------------------
def make_collector(collector_cfg: Config, frames_per_batch: int, env_factory: Callable[[int], EnvBase],
                   policy: TensorDictModuleBase, env: EnvBase | None = None, warmup_done: int = 0) -> Any:
    """An endless collector of ``frames_per_batch`` frames per iteration (one episode of every env of every worker:
    :func:`frames_per_batch`), resetting each iteration, for the ``collector`` section ``collector_cfg``.

    ``backend=local`` (or no ``backend`` key): a ``Collector`` in this process (``num_workers = 1``, or no
    ``num_workers`` key) or a ``MultiSyncCollector`` of ``num_workers`` processes; ``ray``:
    :func:`make_ray_collector`. ``env_factory(worker)`` builds a worker's env (must pickle for ``num_workers > 1``
    and for Ray); ``env`` is used as it is by the single-process collector when given. Random warm-up frames
    (``warmup_policy=random``, uniform in the action spec's bounds) are those of ``warmup_frames`` not yet
    collected (``warmup_done``, for a resumed run).
    """
    backend, workers = collector_cfg.get("backend", "local"), collector_cfg.get("num_workers", 1)
    random_frames = 0
    if collector_cfg.warmup_policy == "random":
        fpb = frames_per_batch
        random_frames = -(-max(0, collector_cfg.warmup_frames - warmup_done) // fpb) * fpb
    if backend == "ray":
        return make_ray_collector(collector_cfg, frames_per_batch, env_factory, policy, random_frames)
    kwargs = dict(frames_per_batch=frames_per_batch, total_frames=-1, reset_at_each_iter=True,
                  init_random_frames=random_frames or None, trust_policy=True)
    if workers == 1:
        return Collector(env if env is not None else env_factory(0), policy, **kwargs)
    from torchrl.weight_update import SharedMemWeightSyncScheme

    factories = [functools.partial(env_factory, w) for w in range(workers)]
    # workers keep their own copy of the weights and take new ones at update_policy_weights_()
    schemes = {"policy": SharedMemWeightSyncScheme(atomic=True)}
    return MultiSyncCollector(factories, policy, weight_sync_schemes=schemes, **kwargs)


class RayWorkerCollector(Collector):
    """TorchRL's ``Collector`` as a Ray worker, with a one-line ``repr``: Ray prints each actor's ``repr`` when
    it starts and prefixes its log lines with it, and a ``Collector``'s is its env's and policy's whole
    description (about 115 lines a worker)."""

    def __repr__(self) -> str:
        return "Collector"


def make_ray_collector(collector_cfg: Config, frames_per_batch: int, env_factory: Callable[[int], EnvBase],
                       policy: TensorDictModuleBase, random_frames: int = 0) -> Any:
    """TorchRL's ``RayCollector`` (``collector.backend=ray``): ``collector.num_workers`` Ray actors, each a
    ``Collector`` of one env of ``env.num_envs`` robots (``env_factory(worker)``, seeds
    ``seed + WORKER_SEED_STRIDE worker``),
    one CPU each, anywhere on the cluster; each iteration gathers one episode per robot from every worker
    (``sync=True``, ``frames_per_batch`` frames in all) and ``update_policy_weights_()`` sends the learner's
    weights (and the exploration noise's annealed scale, a buffer) to all of them.

    Joins the running Ray cluster (``ray.init()`` already called, or ``collector.ray_address``: ``"auto"``,
    ``"ray://head:10001"``), or starts a local one on this machine (``ray_address: null``). Every node
    needs this package and its dependencies installed (the ``distributed`` extra for Ray itself).
    """
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise ImportError("collector.backend=ray needs Ray: pip install -e '.[distributed]'")
    from torchrl.collectors.distributed import RayCollector

    workers = collector_cfg.num_workers
    collector = RayCollector(
        [functools.partial(env_factory, w) for w in range(workers)], policy,
        frames_per_batch=frames_per_batch, total_frames=collector_cfg.total_frames, reset_at_each_iter=True,
        init_random_frames=random_frames, trust_policy=True, sync=True, num_collectors=workers,
        collector_class=RayWorkerCollector, ray_init_config={"address": collector_cfg.ray_address},
        remote_configs={"num_cpus": 1},
    )
    collector.update_policy_weights_(policy)  # the weight sync starts from the learner's policy
    return collector


def make_replay_buffer(rb_cfg: Config, batch_size: int,
                       scratch_dir: str | Path | None = None) -> TensorDictReplayBuffer:
    """``TensorDictReplayBuffer`` over ``LazyTensorStorage`` (or ``LazyMemmapStorage`` in ``scratch_dir``) for the
    ``replay_buffer`` section ``rb_cfg`` (``size``; without ``memmap`` / ``sampler`` keys: in memory, random).

    ``sampler=random``: ``batch_size`` independent transitions ``(B,)``; ``sampler=slice``:
    ``batch_size / slice_len`` trajectory slices of ``slice_len`` steps, returned flat (reshape with
    :func:`as_slices`), cut at episode ends (``("collector", "traj_ids")``).
    """
    if rb_cfg.get("memmap", False):
        storage = LazyMemmapStorage(rb_cfg.size, scratch_dir=None if scratch_dir is None else str(scratch_dir))
    else:
        storage = LazyTensorStorage(rb_cfg.size)
    if rb_cfg.get("sampler", "random") == "random":
        sampler = RandomSampler()
    else:
        sampler = SliceSampler(slice_len=rb_cfg.slice_len, traj_key=("collector", "traj_ids"), strict_length=True)
    return TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=batch_size)


def as_slices(batch: TensorDictBase, slice_len: int) -> TensorDictBase:
    """A flat slice sample ``(B * T,)`` as ``(B, T)`` (time last, what the recurrent actor expects)."""
    return batch.reshape(-1, slice_len)


# ------------------------------------------------------------------------------------------------
# Loss, target networks, optimisers, one update
# ------------------------------------------------------------------------------------------------
class ForeachSoftUpdate(SoftUpdate):
    """TorchRL's ``SoftUpdate`` (target <- (1 - tau) target + tau online) as one ``torch._foreach_lerp_``
    over every target tensor, instead of a ``TensorDict`` operation per network (0.6 ms -> 0.05 ms an
    update on this 2-core machine)."""

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError("ForeachSoftUpdate must be initialised (init_()) before step()")
        pairs = self.__dict__.get("_pairs")
        if pairs is None:
            targets, sources = [], []
            for key, source in self._sources.items(True, True):
                key = key if isinstance(key, tuple) else (key,)
                targets.append(self._targets.get(("target_" + key[0], *key[1:])).data)
                sources.append(source.data)
            pairs = self.__dict__["_pairs"] = (targets, sources)
        torch._foreach_lerp_(pairs[0], pairs[1], 1.0 - self.eps)


def make_loss(optim_cfg: Config, actor: DNNCPGActor, critic: CriticModule) -> tuple[DDPGLoss, SoftUpdate]:
    """``DDPGLoss`` (target actor and target critic) with a TD(0) estimator at ``gamma``, and its soft
    target update (:class:`ForeachSoftUpdate`)."""
    loss = DDPGLoss(actor, critic, loss_function=optim_cfg.loss_function, delay_actor=True, delay_value=True)
    loss.make_value_estimator(gamma=optim_cfg.gamma)
    return loss, ForeachSoftUpdate(loss, tau=optim_cfg.tau)


def make_optimizers(optim_cfg: Config, loss: DDPGLoss) -> dict[str, torch.optim.Adam]:
    """Adam over the actor's and over the critic's parameters (as TorchRL's sota DDPG), the fused kernel
    (one call for all tensors: 0.23 ms a step instead of 1.1 ms for the DDPG networks on one CPU core)."""
    actor_params = [p for p in loss.actor_network_params.flatten_keys().values() if p.requires_grad]
    critic_params = list(loss.value_network_params.flatten_keys().values())
    kwargs = {"weight_decay": optim_cfg.weight_decay, "fused": True}
    return {
        "actor": torch.optim.Adam(actor_params, lr=optim_cfg.actor_lr, **kwargs),
        "critic": torch.optim.Adam(critic_params, lr=optim_cfg.critic_lr, **kwargs),
    }


@dataclasses.dataclass(frozen=True)
class TargetSmoothing:
    """TD3's target-policy smoothing (Fujimoto et al. 2018, eq. 14): the TD target values
    ``a' = clip(pi'(s') + clip(eps, -noise_clip, noise_clip), low, high)``, ``eps ~ N(0, sigma^2)`` per action
    element, instead of ``pi'(s')``, so that the critic cannot fit a narrow peak of Q at the target
    action. ``low``/``high`` are the joint ranges (rad) of the action spec.

    The noise is drawn eagerly from torch's global generator (:meth:`noise`) and passed into the losses,
    so the compiled and the eager update draw the same numbers and a checkpoint's RNG state resumes them.
    """

    sigma: float
    noise_clip: float
    low: torch.Tensor
    high: torch.Tensor

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"target smoothing sigma must be a finite number > 0, got {self.sigma}")
        if not (math.isfinite(self.noise_clip) and self.noise_clip > 0):
            raise ValueError(f"target smoothing noise_clip must be a finite number > 0, got {self.noise_clip}")
        if self.low.shape != self.high.shape or self.low.ndim != 1 or not bool((self.high > self.low).all()):
            raise ValueError(f"target smoothing needs action bounds low < high of one shape (A,), got "
                             f"{self.low} and {self.high}")

    def noise(self, shape: torch.Size | tuple[int, ...]) -> torch.Tensor:
        """``clip(eps, -noise_clip, noise_clip)`` of ``shape``, ``eps ~ N(0, sigma^2)``."""
        return (torch.randn(shape) * self.sigma).clamp_(-self.noise_clip, self.noise_clip)


def make_target_smoothing(optim_cfg: Config, action_spec: Any) -> TargetSmoothing | None:
    """The :class:`TargetSmoothing` of ``optim.target_noise`` / ``noise_clip`` within ``action_spec``'s bounds
    (one robot's row of a batched spec); ``None`` when ``target_noise`` is 0 (DDPG's target)."""
    if optim_cfg.target_noise == 0:
        return None
    action_dim = action_spec.shape[-1]
    low = action_spec.space.low.reshape(-1, action_dim)[0].to(torch.float32).clone()
    high = action_spec.space.high.reshape(-1, action_dim)[0].to(torch.float32).clone()
    return TargetSmoothing(float(optim_cfg.target_noise), float(optim_cfg.noise_clip), low, high)


def update_schedule(updates: int, optim_cfg: Config) -> tuple[bool, bool]:
    """``(train_actor, step_targets)`` of the update after ``updates`` earlier ones (TD3's delayed
    policy updates, Fujimoto et al. 2018 sec. 5.2): the actor and the soft target update step every
    ``optim.policy_delay``-th update (``updates % policy_delay == 0``), the actor only once the
    ``optim.critic_warmup_updates`` critic-only updates are done. ``policy_delay: 1`` is DDPG's schedule: the
    targets every update, the actor every update after the warm-up."""
    due = updates % optim_cfg.policy_delay == 0
    return due and updates >= optim_cfg.critic_warmup_updates, due


class NonFiniteLossError(RuntimeError):
    """A loss or gradient became NaN/inf: training stops, the last good checkpoint stays."""


class BehaviourCloning(torch.nn.Module):
    """``weight`` x mean squared difference (rad^2) between the actor's actions and a frozen reference
    actor's (the pre-trained one) on the same states: a trust region that keeps fine-tuning near the
    gait the pre-training fitted (as TD3+BC regularises the DDPG actor toward the data)."""

    def __init__(self, actor: DNNCPGActor, weight: float):
        super().__init__()
        import copy

        self.reference = copy.deepcopy(actor).requires_grad_(False)
        self.weight = float(weight)

    def forward(self, action: torch.Tensor, inputs: tuple[torch.Tensor | None, ...]) -> torch.Tensor:
        """The term for the actor's ``action`` on the states ``inputs`` (``DNNCPGActor.transition_inputs``)."""
        with torch.no_grad():
            target = self.reference.core(*inputs)[0]
        return self.weight * ((action - target) ** 2).mean()


def _core_params(params: TensorDictBase) -> dict[str, torch.Tensor]:
    """A ``DDPGLoss`` parameter set of a wrapper (``DNNCPGActor`` / ``CriticModule``) as its core's names."""
    return dict(params.get("core").flatten_keys(".").items())


def _critic_value(core: torch.nn.Module, state: torch.Tensor, history: torch.Tensor | None,
                  action: torch.Tensor, params: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
    args = (state, action) if history is None else (state, history, action)
    return core(*args) if params is None else torch.func.functional_call(core, params, args)


def _ddpg_losses(actor: DNNCPGActor, critic: CriticModule, target_actor: dict[str, torch.Tensor],
                 target_critic: dict[str, torch.Tensor], behaviour_cloning: BehaviourCloning | None,
                 gamma: float, loss_function: str, train_actor: bool, batch: tuple,
                 smoothing: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, ...]:
    """The DDPG / TD3 losses of a flat batch of transitions on tensors (what ``DDPGLoss`` computes, SPEC §6;
    with twin critics and ``smoothing``, what TorchRL's ``TD3Loss`` computes, Fujimoto et al. 2018).

    TD(0) target ``r + gamma (1 - terminated) min_i Q'_i(s', a')`` from the target actor and critic(s), with
    ``a' = pi'(s')``, or ``clip(pi'(s') + noise, low, high)`` given ``smoothing = (noise, low, high)``
    (:class:`TargetSmoothing`); the min is over the twin critics (one critic: its value). Value loss: the
    sum over the critics of ``mean distance(Q_i(s, a), target)``; actor loss ``-Q_1(s, pi(s))`` with the
    critic held, plus the behaviour-cloning term. One actor pass with gradients (shared by the actor loss
    and the BC term, which ``DDPGLoss`` would run twice) and one critic history pass for both critic values
    (:meth:`~meped_rl.modules.critic.RecurrentCritic.value_pair`). Returns (loss_value, loss_actor, loss_bc,
    Q(s, a) ``(N, critics)``, target).
    """
    obs, next_obs, state, next_state, action, reward, terminated = batch
    with torch.no_grad():
        next_action = torch.func.functional_call(actor.core, target_actor, next_obs)[0]
        if smoothing is not None:
            noise, low, high = smoothing
            next_action = torch.clamp(next_action + noise, low, high)
        next_value = _critic_value(critic.core, *next_state, next_action, target_critic).amin(-1, keepdim=True)
        target = reward + gamma * (~terminated).to(reward.dtype) * next_value
    zero = torch.zeros((), dtype=reward.dtype)
    loss_actor = loss_bc = zero
    if train_actor:
        policy_action = actor.core(*obs)[0]
        value, policy_value = critic.core.value_pair(*state, action, policy_action)
        loss_actor = -policy_value.mean()
        if behaviour_cloning is not None and behaviour_cloning.weight > 0:
            loss_bc = behaviour_cloning(policy_action, obs)
    else:
        value = _critic_value(critic.core, *state, action)
    # the mean over (N, critics) x critics: the sum of each critic's mean (for one critic the DDPG loss, bit for bit)
    loss_value = distance_loss(value, target.expand_as(value), loss_function=loss_function).mean() * value.shape[-1]
    return loss_value, loss_actor + loss_bc, loss_bc, value.detach(), target


def transition_tensors(actor: DNNCPGActor, critic: CriticModule, batch: TensorDictBase) -> tuple:
    """The tensors :func:`_ddpg_losses` reads from a batch of transitions (flattened): the actor's inputs at
    ``s`` and ``s'``, the critic's at ``s`` and ``s'``, the action, the reward and ``terminated``."""
    flat = batch.reshape(-1)
    nxt = flat.get("next")
    return (actor.transition_inputs(flat), actor.transition_inputs(nxt), critic.state_inputs(flat),
            critic.state_inputs(nxt), flat.get("action"), nxt.get("reward"), nxt.get("terminated"))


@functools.cache
def _compiled_ddpg_losses() -> Callable[..., tuple[torch.Tensor, ...]]:
    """:func:`_ddpg_losses` under ``torch.compile`` (made on first use: importing this module stays cheap)."""
    return torch.compile(_ddpg_losses, dynamic=False)


def update(loss: DDPGLoss, batch: TensorDictBase, optimizers: dict[str, torch.optim.Optimizer],
           max_grad_norm: float, train_actor: bool = True,
           behaviour_cloning: BehaviourCloning | None = None, compile: bool = False,
           smoothing: TargetSmoothing | None = None) -> dict[str, float]:
    """One DDPG update of ``loss``'s actor and critic on a replay sample: the losses (:func:`_ddpg_losses`,
    ``torch.compile``-d when ``compile``), one backward pass, gradient-norm clipping of each network, then
    the critic's and (``train_actor``) the actor's Adam steps; ``behaviour_cloning`` adds its term to the
    actor loss. Every element of ``batch`` (``(B,)`` transitions or ``(B, T)`` slices) is one transition.
    A twin critic (:class:`~meped_rl.modules.critic.TwinCritic`) and ``smoothing`` make it TD3's critic
    update; the delay of its actor and target updates is the caller's (:func:`update_schedule`).

    Nothing is stepped if a loss or a gradient norm is not finite (:class:`NonFiniteLossError`).
    Returns the losses, gradient norms and mean predicted / target Q.
    """
    actor, critic = loss.actor_network, loss.value_network
    # a DNNCPGActor, or any actor with its interface: a ``core`` returning (action, ...) and transition_inputs
    # (the behaviour networks of meped_rl.behaviours.policy)
    actor_ok = isinstance(actor, DNNCPGActor) or (callable(getattr(actor, "transition_inputs", None))
                                                  and isinstance(getattr(actor, "core", None), torch.nn.Module))
    if not actor_ok or not isinstance(critic, CriticModule):
        raise TypeError(f"update needs a DDPGLoss of a DNNCPGActor (or an actor with its core / transition_inputs "
                        f"interface) and a CriticModule, got {type(actor).__name__} and {type(critic).__name__}")
    written = set(actor.out_keys) - {actor.action_key}
    if written & set(critic.state_keys):
        raise ValueError(f"the critic reads {sorted(written & set(critic.state_keys))}, which the actor writes: "
                         "update values the stored ones and cannot recompute them for the actor loss")
    if recurrent_mode() and batch.ndim >= 2:
        raise ValueError("update treats every element as one transition; in recurrent mode the DNN-CPG actor "
                         "re-integrates (B, T) slices instead (set_recurrent_mode(False) around the update)")
    tensors = transition_tensors(actor, critic, batch)
    smooth = None
    if smoothing is not None:
        smooth = (smoothing.noise(tensors[4].shape), smoothing.low, smoothing.high)
    losses = _compiled_ddpg_losses() if compile else _ddpg_losses
    loss_value, loss_actor, bc, q_pred, q_target = losses(
        actor, critic, _core_params(loss.target_actor_network_params), _core_params(loss.target_value_network_params),
        behaviour_cloning, float(loss.value_estimator.gamma), loss.loss_function, train_actor, tensors, smooth)
    if not (torch.isfinite(loss_value) and torch.isfinite(loss_actor)):
        raise NonFiniteLossError(
            f"non-finite DDPG loss: loss_value={float(loss_value.detach())}, loss_actor={float(loss_actor.detach())}")
    critic_opt, actor_opt = optimizers["critic"], optimizers["actor"]
    critic_opt.zero_grad(set_to_none=True)
    actor_opt.zero_grad(set_to_none=True)
    (loss_value + loss_actor).backward() if train_actor else loss_value.backward()
    critic_params = [p for g in critic_opt.param_groups for p in g["params"]]
    critic_norm = torch.nn.utils.clip_grad_norm_(critic_params, max_grad_norm)
    actor_norm = torch.zeros(())
    if train_actor:
        actor_params = [p for g in actor_opt.param_groups for p in g["params"]]
        actor_norm = torch.nn.utils.clip_grad_norm_(actor_params, max_grad_norm)
    if not (torch.isfinite(critic_norm) and torch.isfinite(actor_norm)):
        raise NonFiniteLossError(f"non-finite gradient norm: critic={float(critic_norm)}, actor={float(actor_norm)}")
    critic_opt.step()
    if train_actor:
        actor_opt.step()
    return {
        "loss_value": float(loss_value.detach()), "loss_actor": float(loss_actor.detach()),
        "grad_norm_critic": float(critic_norm), "grad_norm_actor": float(actor_norm),
        "loss_bc": float(bc.detach()), "q_pred": float(q_pred.mean()), "q_target": float(q_target.mean()),
    }


def make_logger(backend: str, log_dir: str | Path, exp_name: str = "ddpg"):
    """A TorchRL logger: ``CSVLogger`` (built directly, ``video_format="pt"``: TorchRL's ``get_logger("csv")``
    forces mp4 videos, which need ``torchcodec``), or TensorBoard / W&B when their packages are installed
    (an ``ImportError`` naming the package otherwise)."""
    if backend == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir), video_format="pt")
    if backend == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
    if backend == "wandb":
        from torchrl.record.loggers.wandb import WandbLogger

        return WandbLogger(exp_name=exp_name, save_dir=str(log_dir), offline=True)
    raise ValueError(f"unknown logger backend {backend!r}; valid: csv, tensorboard, wandb")


def export_actor(path: str | Path, actor: DNNCPGActor, metrics: dict[str, Any] | None = None) -> Path:
    """Save the actor's network, its :class:`~meped_rl.modules.DNNCPG` core, as a DNN-CPG core weights file:
    the weights format of kind "DNNCPG" (:func:`meped_rl.modules.weights.save_weights`), the same as a
    pre-trained core's, with ``experiment`` "ddpg" and ``metrics``; what the actor adds to its core (the
    TensorDict keys) is rebuilt by the reader. ``meped_rl.training.pretrain.load_pretrained_core`` (evaluation,
    export, a next DDPG run) reads it. Atomic; ``ValueError`` if ``path`` is a symlink or a directory."""
    import json

    from meped_rl.modules.weights import save_weights

    core = actor.core
    return save_weights(path, core, type(core).__name__, dict(core.config),
                        metrics=json.loads(json.dumps(metrics or {})), extra={"experiment": "ddpg"})
