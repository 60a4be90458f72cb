"""Fitting the speed loop's estimator (:class:`meped_rl.modules.speed_loop.SpeedEstimator`) on simulated rollouts.

**Data** (:func:`collect_windows`): a DNN-CPG network (the one the loop will drive) walks batched envs of each task
of ``tasks``, every robot with its own fixed command drawn uniformly from ``speed_range`` x ``yaw_rate_range``
(wider than the loop's gain range times the commands it serves, so the estimator sees the gaits the loop asks
for), a share ``nominal_share`` of the robots nominal and the rest under ``randomization`` (the training ranges),
training seeds only. Each step's row is what :class:`meped_rl.modules.actor.SpeedLoopModule` appends at that step
(:func:`meped_rl.modules.speed_loop.step_features` of the IMU and of the targets and command of the step before),
so the fitted estimator reads in the loop exactly what it was fitted on. A sample is a window of ``window`` rows
starting after ``settle`` seconds (one every ``stride`` steps); its target is the base's displacement along
its heading over the window's steps (MuJoCo's base pose, :func:`meped_rl.training.evaluation.heading_steps`)
divided by their duration.

**Fit** (:func:`fit_speed_estimator`): the window statistics standardised by their training mean and standard
deviation (stored in the estimator), mean squared error, Adam, seeded; the robots of the last ``holdout`` share are
held out. A statistic that is constant in the data (the standard deviation of the fixed commands) is ignored: in the
loop the command moves, and a standardisation by a near-zero spread would turn that into arbitrary inputs. The
report gives the held-out window RMSE and, per held-out robot, the bias of its mean estimate relative to its mean
speed (what the loop would settle at): the share of robots within 5 % and 10 %.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS
from meped_rl.envs.config import DomainRandomization
from meped_rl.envs.seeds import check_training_seeds
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.modules.dnn_cpg import DNNCPG
from meped_rl.modules.speed_loop import DEFAULT_WINDOW, SpeedEstimator, step_features, window_statistics
from meped_rl.modules.weights import save_weights
from meped_rl.training.evaluation import heading_steps, set_fixed_commands

IMU_KEYS = ("orientation", "angular_velocity", "linear_acceleration")
#: A window statistic whose standard deviation over the training data is below this is constant there ...
CONSTANT_SPREAD = 1e-5
#: ... and is divided by this in the estimator, so that it never moves the estimate.
IGNORED_SCALE = 1e6
#: The training ranges of ``recipes/configs/train_ddpg.yaml``'s ``env.randomization``.
TRAINING_RANDOMIZATION = DomainRandomization(friction=(0.5, 1.25), mass_scale=(0.8, 1.2), payload=(0.0, 0.5),
                                             servo_gain_scale=(0.8, 1.2), action_delay=(1, 2))


@dataclass(frozen=True)
class SpeedEstimationConfig:
    """The data and the fit (module docstring); ``ValueError`` naming the field for a bad value.

    ``robots`` per task, ``seconds`` per episode, ``settle`` seconds before the first window starts (**[choose]** 0:
    the loop runs from the episode's start, so the estimator sees the start from standing too); ``seed``: robot
    ``i`` of task ``k`` is seeded ``seed + k * robots + i`` (training seeds only), and it seeds the fit.
    """

    tasks: tuple[str, ...] = ("walk", "rough")
    variant: str = "simplified"
    robots: int = 384
    seconds: float = 10.0
    settle: float = 0.0
    speed_range: tuple[float, float] = (0.02, 0.3)
    yaw_rate_range: tuple[float, float] = (-0.5, 0.5)
    nominal_share: float = 0.25
    randomization: DomainRandomization = TRAINING_RANDOMIZATION
    window: int = DEFAULT_WINDOW
    stride: int = 5
    hidden: tuple[int, ...] = (64, 64)
    iterations: int = 4000
    batch_size: int = 512
    lr: float = 3e-3
    weight_decay: float = 1e-5
    holdout: float = 0.2
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(self.tasks))
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        if not self.tasks or any(t not in LOCOMOTION_TASKS for t in self.tasks):
            raise ValueError(f"speed_estimation.tasks must be locomotion tasks ({', '.join(LOCOMOTION_TASKS)}), "
                             f"got {list(self.tasks)}")
        for name in ("robots", "window", "stride", "iterations", "batch_size"):
            value = getattr(self, name)
            least = 2 if name == "window" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"speed_estimation.{name} must be an integer >= {least}, got {value!r}")
        for name, (lo, hi), limits in (("speed_range", self.speed_range, FORWARD_LIMITS),
                                       ("yaw_rate_range", self.yaw_rate_range, YAW_RATE_LIMITS)):
            if not (limits[0] <= lo < hi <= limits[1]):
                raise ValueError(f"speed_estimation.{name} must be (low, high) within {list(limits)}, got "
                                 f"{[lo, hi]}")
        if not (math.isfinite(self.settle) and 0 <= self.settle
                and self.settle + self.window * CONTROL_TIMESTEP < self.seconds):
            raise ValueError(f"speed_estimation.settle + window x {CONTROL_TIMESTEP} s must end before seconds "
                             f"({self.seconds}), got settle={self.settle}, window={self.window}")
        for name in ("nominal_share", "holdout"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value < 1):
                raise ValueError(f"speed_estimation.{name} must be in [0, 1), got {value!r}")
        if not (isinstance(self.lr, int | float) and math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"speed_estimation.lr must be a finite number > 0, got {self.lr!r}")
        if not isinstance(self.randomization, DomainRandomization):
            raise ValueError(f"speed_estimation.randomization must be a DomainRandomization, got "
                             f"{self.randomization!r}")
        check_training_seeds(self.seed, len(self.tasks) * self.robots)


def window_rows(td: Any) -> torch.Tensor:
    """The rows ``[E, T, 28]`` :class:`~meped_rl.modules.actor.SpeedLoopModule` appends at each step of a rollout
    ``[E, T]`` of a plain actor (row 0, which the loop never appends, is the step-1 row's copy)."""
    imu = [td[k].to(torch.float32) for k in IMU_KEYS]
    action, command = td["action"].to(torch.float32), td["command"].to(torch.float32)
    last = torch.cat((action[:, :1], action[:, :-1]), dim=1)  # a_{s-1}; a_0 at s = 0
    before = torch.cat((action[:, :1], last[:, :-1]), dim=1)  # a_{s-2}; a_0 at s <= 1
    last_command = torch.cat((command[:, :1], command[:, :-1]), dim=1)
    return step_features(*imu, last, before, last_command)


def collect_windows(core: DNNCPG, config: SpeedEstimationConfig) -> dict[str, torch.Tensor]:
    """``{"statistics" [N, 56], "speed" [N], "robot" [N]}``: every sample's window statistics, target speed (m/s)
    and robot index (``task * robots + i``), from rollouts of ``core`` (module docstring)."""
    generator = np.random.default_rng(config.seed)
    stats, speeds, robots = [], [], []
    steps = int(round(config.seconds / CONTROL_TIMESTEP))
    first_end = int(round(config.settle / CONTROL_TIMESTEP)) + config.window
    nominal = int(round(config.nominal_share * config.robots))
    for k, task in enumerate(config.tasks):
        commands = np.stack([generator.uniform(*config.speed_range, config.robots),
                             generator.uniform(*config.yaw_rate_range, config.robots)], -1)
        for lo, hi, randomization in ((0, nominal, DomainRandomization()),
                                      (nominal, config.robots, config.randomization)):
            if hi <= lo:
                continue
            seed = config.seed + k * config.robots + lo
            env = make_env(task, config.variant, seed=seed, num_envs=hi - lo, time_limit=config.seconds + 1.0,
                           reward="task", command={"forward_range": FORWARD_LIMITS, "yaw_rate_range": YAW_RATE_LIMITS,
                                                   "fixed": tuple(map(float, commands[lo]))},
                           randomization=randomization)
            set_fixed_commands(env, commands[lo:hi].tolist())
            actor = make_dnn_cpg_actor(env, core=core)
            env.append_transform(actor.make_tensordict_primer())
            with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                td = env.rollout(steps, actor, break_when_any_done=False)
            env.close()
            rows = window_rows(td)
            along = heading_steps(td)[0]
            for end in range(first_end, steps, config.stride):
                start = end - config.window + 1  # rows start .. end; the base moves from step start to step end
                stats.append(window_statistics(rows[:, start:end + 1]))
                speeds.append((along[:, start:end].sum(-1) / ((end - start) * CONTROL_TIMESTEP)).float())
                robots.append(torch.arange(lo, hi) + k * config.robots)
    return {"statistics": torch.cat(stats), "speed": torch.cat(speeds), "robot": torch.cat(robots)}


def fit_speed_estimator(data: dict[str, torch.Tensor], config: SpeedEstimationConfig) -> tuple[SpeedEstimator,
                                                                                               dict[str, Any]]:
    """The estimator fitted on ``data`` (:func:`collect_windows`) and its report (module docstring)."""
    robots = len(config.tasks) * config.robots
    held = data["robot"] % config.robots >= int(round((1 - config.holdout) * config.robots))
    x, y = data["statistics"], data["speed"]
    train_x, train_y = x[~held], y[~held]
    # a statistic constant over the training data (the fixed commands' standard deviation) carries nothing and is
    # ignored: its scale is made so large that any value it takes in the loop standardises to ~0
    center, spread = train_x.mean(0), train_x.std(0)
    scale = torch.where(spread > CONSTANT_SPREAD, spread, torch.full_like(spread, IGNORED_SCALE))
    torch.manual_seed(config.seed)
    estimator = SpeedEstimator(config.window, config.hidden, center.tolist(), scale.tolist())
    optimiser = torch.optim.Adam(estimator.net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, config.iterations)
    z = (train_x - estimator.center) / estimator.scale
    generator = torch.Generator().manual_seed(config.seed)
    for _ in range(config.iterations):
        idx = torch.randint(0, z.shape[0], (config.batch_size,), generator=generator)
        loss = (estimator.net(z[idx]).squeeze(-1) - train_y[idx]).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    with torch.no_grad():
        predicted = estimator.net((x - estimator.center) / estimator.scale).squeeze(-1)
    report: dict[str, Any] = {"samples": int(x.shape[0]), "heldout_samples": int(held.sum()),
                              "train_rmse": float((predicted - y)[~held].square().mean().sqrt())}
    if bool(held.any()):
        samples = torch.bincount(data["robot"][held], minlength=robots)
        count = samples.clamp_min(1)
        bias = torch.zeros(robots).index_add_(0, data["robot"][held], (predicted - y)[held]) / count
        speed = torch.zeros(robots).index_add_(0, data["robot"][held], y[held]) / count
        rel = (bias / speed.abs().clamp_min(0.02))[samples > 0].abs()
        report.update(heldout_rmse=float((predicted - y)[held].square().mean().sqrt()),
                      heldout_robots=int(rel.numel()), heldout_bias_within_5pct=float((rel <= 0.05).float().mean()),
                      heldout_bias_within_10pct=float((rel <= 0.1).float().mean()),
                      heldout_bias_median=float(rel.median()))
    return estimator, report


def save_speed_estimator(path: str | Path, estimator: SpeedEstimator, report: dict[str, Any],
                         config: SpeedEstimationConfig) -> Path:
    """Write the estimator in the weights format (kind "SpeedEstimator"), the report and the config as metrics."""
    metrics = {**report, "config": json.loads(json.dumps(dataclasses.asdict(config)))}
    return save_weights(path, estimator, "SpeedEstimator", estimator.config, metrics=metrics)
