"""Closed-loop command calibration of a DNN-CPG's motion encoder: each gait paired with the command
it really achieves.

The command ``[v_forward, yaw_rate]`` reaches the DNN-CPG only through its motion encoder ME: c ↦ (ω0, μ, e)
(:class:`meped_rl.modules.encoders.MotionEncoder`); the oscillators, the complex MLP and the robot-state
encoder never see it. Pre-training on the measured gait library teaches c ↦ gait, but the network's gait at c
does not achieve exactly c in MuJoCo: the fit is approximate (held-out trajectory nMSE ~0.03), the robot-state
feedback changes the gait, and the library's speeds are not linear in the drive-function parameters. Measured
on unseen seeds, the pre-trained network walked 12–30 % faster than commanded from 0.03 to 0.15 m/s and turned
half as fast as commanded at 0.2 m/s.

Calibration applies the gait library's principle to the network itself (**[choose]**, this module), as
iterative learning control on the command:

1. **measure** the map A: c ↦ achieved(c) of the current network on a grid of commands, in MuJoCo, from the
   base's own displacement and heading after a settling time (:func:`measure_command_map`), and interpolate
   it between the grid's commands (:func:`interpolate_command_map`: a smoothed thin-plate spline, axes scaled
   to the grid's spans);
2. **correct** each command by the error it leaves: g(c) = c + λ (c − Â(c)), clipped to the grid's command
   box. A global inverse of A was tried first and rejected: the measured map is not monotone everywhere (the
   pre-trained network's fastest commands walk slower than its middle ones), and the inverse then jumped
   between branches (mean speed error 18 % → 25 % after two rounds); the damped correction (λ = 0.7) only ever
   moves a command by a fraction of its own error. Letting the corrected commands leave the box up to the
   command's hard limits (0.3 m/s, ±1 rad/s) was tried too: the encoder then has to serve commands far outside
   what pre-training showed it, its fit failed (loss 0.13 against 0.01) and the grid's mean speed error rose
   16 % → 23 % in three rounds;
3. **re-train the motion encoder alone** so that ME'(c) = ME(g(c)) on a dense set of commands
   (:func:`fit_motion_encoder`): the network, commanded c, now produces the gait that came closer to c.
   Nothing else changes, so the gaits themselves (and what DDPG or the export see of them) are the network's own.

Each round re-measures the calibrated network (:func:`calibrate`); the history of every round's measured
errors is returned, so that what calibration bought is on record in ``metrics.json``.

**The command envelope** (``envelope=True``, the default; ``meped_rl.envs.command.SUPPORTED_ENVELOPE``):
steering costs the gaits forward speed, and no measured gait turns at 0.25-0.5 rad/s faster than 0.188 m/s
(0.24 m/s straight ahead). The uncapped grid's fast turning corners ([0.235, +-0.5], [0.235, +-0.25], ...) were
infeasible targets: their corrections ran into the box's corner whatever the network did, and the spline through
them bent the map of their feasible neighbours. With the envelope, **[choose]** (a) each grid column (one yaw
rate) keeps the speeds more than 0.02 m/s below the envelope's cap at its yaw rate and ends at the cap itself, so
every measured command is feasible and the fastest one of every yaw rate is measured; (b) every fit command
above the envelope is served the corrected gait of its nearest supported command
(:meth:`meped_rl.envs.command.CommandConfig.nearest_supported`: the yaw rate kept, the speed lowered to the cap),
so an infeasible command asks the calibrated network for the fastest gait that turns as commanded instead of
dragging the encoder fit.

**Not past the map's peak** (``past_peak=False``, the default). The damped correction assumes that a faster
command walks faster. Above 0.2 m/s the pre-trained network's map is not monotone: measured on training seeds
(3 robots a command, straight ahead), commands 0.16 / 0.2 / 0.22 / 0.235 / 0.25 / 0.27 m/s walked 0.192 /
0.223 / 0.178 / 0.125 / 0.207 / 0.173 m/s. Its motion encoder's frequency at 0.24 m/s is 15.1 rad/s (a period
of 0.417 s) where the fastest library trot, 0.240 m/s, has 0.35 s: the pre-training fit falls short at the
library's edge. There a slow top command was corrected ever faster, into the box's edge and the fit's
extrapolation, and stayed slow (0.24 m/s commanded walked -18 % on unseen seeds). **[choose]** A correction's
forward speed is capped at the command its yaw rate's grid column walks fastest at (:func:`peak_speeds`): a
command the network cannot reach is served the network's fastest gait, never one past it. In a column that
still rises at its top (the envelope's cap) that is the top itself, so no correction leaves the measured map,
where the spline would extrapolate (``past_peak=True``: up to the box, as before the envelope).

What the two bought (the demo's pre-trained network, grid speeds up to 0.24 m/s): on the training grid after
three rounds the envelope alone left a mean speed error of 8.6 % and 0.24 m/s straight at -27 %; with the peak cap
5.2 % and -9 %. On unseen seeds (10^9 on, 5 episodes x 8 s, flat, 0.03-0.2 m/s and 0.24 x 0, +-0.2, +-0.4 rad/s),
against the earlier calibration on the same seeds: within 10 % in 25/25 cells at 0.03-0.15 m/s (22/25), 0.24 m/s
straight -11 % (-10 %) with a heading drift of 4.2 deg/m (20.0), and at 0.2-0.24 m/s every turn in the commanded
direction (the earlier one turned left at -0.4 rad/s); the yaw-rate error at 0.03-0.15 m/s and |yaw rate| >= 0.2
rad/s rose 5.2 % -> 7.5 % (18/20 cells within 15 % in both). Four episodes a command instead of two (less seed
noise in the map) gave 25/25 and 8.3 %: not better, so ``episodes`` stays 2.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.envs.command import FORWARD_LIMITS, YAW_RATE_LIMITS, CommandConfig
from meped_rl.envs.config import JOINT_FEEDBACK, DomainRandomization
from meped_rl.envs.seeds import check_training_seeds
from meped_rl.envs.suite import LOCOMOTION_TASKS
from meped_rl.modules.actor import make_dnn_cpg_actor
from meped_rl.modules.dnn_cpg import DNNCPG
from meped_rl.modules.weights import save_weights, weight_problem
from meped_rl.training.evaluation import heading_steps, set_fixed_commands
from meped_rl.training.plotting import pyplot, save_figure
from meped_rl.training.pretrain import read_pretrained

#: m/s: with the envelope, a grid speed this close below its column's cap is left out (the cap replaces it).
ENVELOPE_MARGIN = 0.02


@dataclass(frozen=True)
class CalibrationConfig:
    """The calibration's grid, episodes and fit (validated here, ``ValueError`` naming the field).

    ``speeds`` (m/s) x ``yaw_rates`` (rad/s): the measured grid; the calibrated network is asked for commands in
    ``[0, max(speeds)] x [min(yaw_rates), max(yaw_rates)]``. ``episodes`` robots per command (seeds
    ``seed + k``), ``seconds`` per episode, of which the first ``settle`` are not measured (the start from
    standing). ``rounds`` measure-correct-fit rounds, ``gain`` λ of the correction; ``smoothing`` of the
    spline fit (in the grid's scaled units); ``samples`` random commands added to the grid for the encoder
    fit, ``iterations`` Adam steps at ``lr`` (cosine-annealed). ``seed``: the first robot's seed; every robot's
    seed is a training seed (:data:`meped_rl.envs.seeds.TRAINING_SEEDS`: the evaluation's, from 10^9, stay
    unseen). ``task``/``variant``: the measuring env, a locomotion task (``walk``: flat ground, nominal robot;
    ``rough``). ``randomization``: the measuring robots' domain randomisation, drawn per robot from its seed (the
    default: none, the nominal robot); with the training ranges the map is the randomised robots' mean, and the
    calibrated network tracks on average over them rather than on the nominal robot. ``joint_feedback``: what the
    network's ``joint_pos`` observes while it is measured (:attr:`meped_rl.envs.config.TaskConfig.joint_feedback`:
    ``measured``, MuJoCo's angles, or ``targets``, the last targets sent, what the robot has). ``envelope``: cap the
    grid and the served commands at the supported command envelope; ``past_peak``: let a correction ask for a faster
    command than the one the measured map walks fastest at (module docstring: false, the default, stops it there).
    """

    speeds: tuple[float, ...] = (0.0, 0.03, 0.06, 0.1, 0.14, 0.18, 0.21, 0.24)
    yaw_rates: tuple[float, ...] = (-0.5, -0.25, 0.0, 0.25, 0.5)
    episodes: int = 2
    seconds: float = 6.0
    settle: float = 2.0
    rounds: int = 3
    gain: float = 0.7
    smoothing: float = 1e-2
    samples: int = 2000
    iterations: int = 1000
    lr: float = 3e-3
    seed: int = 0
    task: str = "walk"
    variant: str = "simplified"
    envelope: bool = True
    past_peak: bool = False
    randomization: DomainRandomization = DomainRandomization()
    joint_feedback: str = "measured"

    def __post_init__(self) -> None:
        for name, values, (lo, hi) in (("speeds", self.speeds, FORWARD_LIMITS),
                                       ("yaw_rates", self.yaw_rates, YAW_RATE_LIMITS)):
            values = tuple(float(v) for v in values)
            if len(values) < 2 or len(set(values)) != len(values) or not all(lo <= v <= hi for v in values):
                raise ValueError(f"calibration.{name} must be >= 2 distinct values in [{lo}, {hi}], got {values}")
            object.__setattr__(self, name, values)
        for name in ("episodes", "rounds", "samples", "iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "samples" else 1):
                raise ValueError(f"calibration.{name} must be a positive integer, got {value!r}")
        if not (math.isfinite(self.seconds) and math.isfinite(self.settle) and 0 <= self.settle < self.seconds):
            raise ValueError(f"calibration.settle must be in [0, seconds), got settle={self.settle}, "
                             f"seconds={self.seconds}")
        if self.seconds - self.settle < 1.0:
            raise ValueError("calibration.seconds - settle must leave at least 1 s (a gait cycle) to measure")
        if not (isinstance(self.gain, int | float) and 0 < self.gain <= 1):
            raise ValueError(f"calibration.gain must be in (0, 1], got {self.gain!r}")
        for name in ("smoothing", "lr"):
            value = getattr(self, name)
            positive = value > 0 if name == "lr" else value >= 0
            if not (isinstance(value, int | float) and math.isfinite(value) and positive):
                raise ValueError(f"calibration.{name} must be finite and {'> 0' if name == 'lr' else '>= 0'}, "
                                 f"got {value!r}")
        if not isinstance(self.randomization, DomainRandomization):
            raise ValueError(f"calibration.randomization must be a DomainRandomization, got {self.randomization!r}")
        if self.joint_feedback not in JOINT_FEEDBACK:
            raise ValueError(f"calibration.joint_feedback must be one of {', '.join(JOINT_FEEDBACK)}, got "
                             f"{self.joint_feedback!r}")
        for name in ("envelope", "past_peak"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"calibration.{name} must be true or false, got {getattr(self, name)!r}")
        try:
            self.commands()
        except ValueError as err:
            raise ValueError(f"calibration.speeds / yaw_rates with envelope={self.envelope}: {err}") from None
        if not isinstance(self.task, str) or self.task not in LOCOMOTION_TASKS:
            raise ValueError(f"calibration.task must be a locomotion task ({', '.join(LOCOMOTION_TASKS)}: the "
                             f"DNN-CPG walking under a command), got {self.task!r}")
        check_calibration_seeds(self, self.grid().shape[0] * self.episodes)

    def commands(self) -> CommandConfig:
        """The commands the calibrated network serves: the grid's box, below the envelope when ``envelope``."""
        return CommandConfig(forward_range=(0.0, max(self.speeds)), yaw_rate_range=(min(self.yaw_rates),
                                                                                     max(self.yaw_rates)),
                             envelope=self.envelope)

    def grid(self) -> torch.Tensor:
        """The measured commands ``[N, 2]``: every speed x every yaw rate, speed-major; with ``envelope``, each
        yaw rate's speeds up to :data:`ENVELOPE_MARGIN` below the envelope's cap, then the cap (module
        docstring)."""
        if not self.envelope:
            v, w = torch.meshgrid(torch.tensor(self.speeds), torch.tensor(self.yaw_rates), indexing="ij")
            return torch.stack([v.reshape(-1), w.reshape(-1)], -1)
        caps = {w: float(self.commands().max_forward_speed(w)) for w in self.yaw_rates}
        rows = [(v, w) for v in sorted(self.speeds) for w in self.yaw_rates if v < caps[w] - ENVELOPE_MARGIN]
        rows += [(caps[w], w) for w in self.yaw_rates]
        return torch.tensor(sorted(rows, key=lambda c: (c[0], self.yaw_rates.index(c[1]))))

    def box(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(low, high) ``[2]`` of the commands the calibrated network serves."""
        return (torch.tensor([0.0, min(self.yaw_rates)]), torch.tensor([max(self.speeds), max(self.yaw_rates)]))


def check_calibration_seeds(config: CalibrationConfig, robots: int) -> None:
    """``ValueError`` naming ``calibration.seed`` unless the seeds ``config.seed .. config.seed + robots - 1`` of
    a measurement's robots are all training seeds (:func:`meped_rl.envs.seeds.check_training_seeds`)."""
    try:
        check_training_seeds(config.seed, robots)
    except ValueError as err:
        raise ValueError(f"calibration.seed {config.seed!r} ({robots} measuring robots, seeded seed + 0 .. "
                         f"{robots - 1}): {err}") from None


def measure_command_map(core: DNNCPG, commands: torch.Tensor, config: CalibrationConfig) -> dict[str, torch.Tensor]:
    """What ``core`` achieves at each command of ``commands [N, 2]``: ``forward_speed`` and ``yaw_rate`` ``[N]``
    (means over ``config.episodes`` robots), ``fell [N]`` (any of them fell).

    One batched env of N x episodes robots (randomised by ``config.randomization``), robot ``k * episodes + i``
    seeded ``config.seed + k * episodes + i`` and holding command k (training seeds, else ``ValueError``:
    :func:`check_calibration_seeds`); from MuJoCo's base pose after ``config.settle`` seconds: the displacement
    along the heading (each step's, projected on the heading halfway through it) and the unwrapped heading
    change, over the measured time.
    """
    if commands.ndim != 2 or commands.shape[-1] != 2 or not bool(torch.isfinite(commands).all()):
        raise ValueError(f"commands must be finite [N, 2], got shape {tuple(commands.shape)}")
    per = torch.repeat_interleave(commands.double(), config.episodes, dim=0)
    check_calibration_seeds(config, per.shape[0])
    env = make_env(config.task, config.variant, seed=config.seed, num_envs=per.shape[0], time_limit=config.seconds,
                   reward="task", command={"forward_range": FORWARD_LIMITS, "yaw_rate_range": YAW_RATE_LIMITS,
                                           "fixed": tuple(map(float, per[0]))}, randomization=config.randomization,
                   joint_feedback=config.joint_feedback)
    set_fixed_commands(env, per.tolist())  # each robot its own command
    actor = make_dnn_cpg_actor(env, core=core)
    env.append_transform(actor.make_tensordict_primer())
    steps = int(round(config.seconds / CONTROL_TIMESTEP))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.rollout(steps, actor, break_when_any_done=False)
    env.close()
    start = int(round(config.settle / CONTROL_TIMESTEP))
    along, turn, _, _ = (x[:, start:] for x in heading_steps(td))
    seconds = (steps - start) * CONTROL_TIMESTEP
    fell = td["next", "terminated"].reshape(td.shape).any(-1)
    shape = (commands.shape[0], config.episodes)
    return {"forward_speed": (along.sum(-1) / seconds).reshape(shape).mean(-1),
            "yaw_rate": (turn.sum(-1) / seconds).reshape(shape).mean(-1), "fell": fell.reshape(shape).any(-1)}


def interpolate_command_map(commands: torch.Tensor, achieved: torch.Tensor, queries: torch.Tensor,
                            low: torch.Tensor, high: torch.Tensor, smoothing: float = 1e-2) -> torch.Tensor:
    """Â(queries) ``[M, 2]``: what the commands ``queries [M, 2]`` achieve, interpolated from the measured pairs
    (``commands [N, 2]`` achieved ``achieved [N, 2]``) by a smoothed thin-plate spline with a linear part,
    both axes divided by the grid's spans ``high - low``."""
    from scipy.interpolate import RBFInterpolator

    span = (high - low).double().clamp_min(1e-9)
    fit = RBFInterpolator((commands.double() / span).numpy(), (achieved.double() / span).numpy(),
                          kernel="thin_plate_spline", smoothing=smoothing)
    return (torch.from_numpy(fit((queries.double() / span).numpy())) * span).to(queries.dtype)


def corrected_commands(queries: torch.Tensor, predicted: torch.Tensor, gain: float, low: torch.Tensor,
                       high: torch.Tensor) -> torch.Tensor:
    """g(c) = clip(c + λ (c − Â(c)), low, high) ``[M, 2]``: each command moved against the error it leaves."""
    out = queries + gain * (queries - predicted)
    return torch.maximum(torch.minimum(out, high.to(out.dtype)), low.to(out.dtype))


def _encoder_outputs(core: DNNCPG, commands: torch.Tensor) -> torch.Tensor:
    """(ω0, μ) scaled to [0, 1] over their ranges, then the embedding: the motion encoder's output ``[M, 2+E]``."""
    omega, mu, embedding = core.motion_encoder(commands)
    me = core.motion_encoder
    scaled = (torch.cat([omega, mu], -1) - me.low) / me.span
    return torch.cat([scaled, embedding], -1)


def fit_motion_encoder(core: DNNCPG, inputs: torch.Tensor, sources: torch.Tensor, iterations: int,
                       lr: float) -> tuple[DNNCPG, float]:
    """A copy of ``core`` whose motion encoder maps ``inputs [M, 2]`` to what ``core``'s maps ``sources [M, 2]``
    to (mean squared error over the scaled outputs, Adam); (new core, final loss)."""
    new = copy.deepcopy(core)
    with torch.no_grad():
        target = _encoder_outputs(core, sources.float())
    optimiser = torch.optim.Adam(new.motion_encoder.parameters(), lr=lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, iterations)
    loss = torch.zeros(())
    for _ in range(iterations):
        optimiser.zero_grad()
        loss = torch.nn.functional.mse_loss(_encoder_outputs(new, inputs.float()), target)
        loss.backward()
        optimiser.step()
        schedule.step()
    return new, float(loss.detach())


def _errors(commands: torch.Tensor, measured: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The grid's tracking figures: mean |relative speed error| (commands of at least 0.03 m/s), mean
    |yaw-rate error| (rad/s), worst of each, falls."""
    moving = commands[:, 0] >= 0.03
    rel = ((measured["forward_speed"] - commands[:, 0]) / commands[:, 0].clamp_min(1e-9))[moving].abs()
    yaw = (measured["yaw_rate"] - commands[:, 1]).abs()
    return {"speed_error_mean": float(rel.mean()), "speed_error_max": float(rel.max()),
            "yaw_rate_error_abs_mean": float(yaw.mean()), "yaw_rate_error_abs_max": float(yaw.max()),
            "falls": int(measured["fell"].sum())}


def fit_sources(config: CalibrationConfig, grid: torch.Tensor, measured: dict[str, torch.Tensor],
                inputs: torch.Tensor) -> torch.Tensor:
    """The commands ``[M, 2]`` whose current gaits the calibrated encoder must serve at ``inputs [M, 2]``: the
    damped correction g of each input's nearest supported command (itself without the envelope; module
    docstring), from the map ``measured`` on ``grid`` (its fall-free commands)."""
    low, high = config.box()
    served = torch.from_numpy(config.commands().nearest_supported(inputs.double().numpy()))
    ok = ~measured["fell"]
    achieved = torch.stack([measured["forward_speed"], measured["yaw_rate"]], -1)[ok].double()
    predicted = interpolate_command_map(grid.double()[ok], achieved, served, low, high, config.smoothing)
    sources = corrected_commands(served, predicted, config.gain, low, high)
    if not config.past_peak:
        sources[:, 0] = torch.minimum(sources[:, 0], peak_speeds(grid[ok], achieved, sources[:, 1]))
    return sources


def peak_speeds(grid: torch.Tensor, achieved: torch.Tensor, yaw_rates: torch.Tensor) -> torch.Tensor:
    """The commanded speed ``[M]`` at which the measured map walks fastest, at each of ``yaw_rates [M]``: in each
    grid column (one commanded yaw rate) the command of the highest achieved forward speed, linear in the yaw
    rate between columns (the end columns held beyond them)."""
    rates = sorted(set(grid[:, 1].tolist()))
    peaks = []
    for w in rates:
        column = grid[:, 1] == w
        peaks.append(float(grid[column, 0][achieved[column, 0].argmax()]))
    return torch.from_numpy(np.interp(yaw_rates.double().numpy(), rates, peaks)).to(yaw_rates.dtype)


Measure = Callable[[DNNCPG, torch.Tensor, CalibrationConfig], dict[str, torch.Tensor]]


def calibrate(core: DNNCPG, config: CalibrationConfig,
              measure: Measure = measure_command_map) -> tuple[DNNCPG, list[dict[str, Any]]]:
    """``config.rounds`` rounds of measure, correct, fit (module docstring); (calibrated core, history).

    ``history[r]`` holds round r's measured grid errors before its fit (``history[-1]``: the calibrated
    network's, measured once more after the last round) and the encoder fit's loss. ``measure`` is
    :func:`measure_command_map` (MuJoCo), or any function of the same signature.
    """
    grid = config.grid()
    low, high = config.box()
    generator = torch.Generator().manual_seed(config.seed)
    extra = low + (high - low) * torch.rand(config.samples, 2, generator=generator, dtype=torch.float64)
    inputs = torch.cat([grid.double(), extra])
    history: list[dict[str, Any]] = []
    current = core
    for r in range(config.rounds + 1):
        measured = measure(current, grid, config)
        row: dict[str, Any] = {"round": r, **_errors(grid.double(), measured),
                               "achieved": torch.stack([measured["forward_speed"], measured["yaw_rate"]], -1).tolist()}
        if r < config.rounds:
            sources = fit_sources(config, grid, measured, inputs)
            current, row["fit_loss"] = fit_motion_encoder(current, inputs, sources, config.iterations, config.lr)
        history.append(row)
    return current, history


def grid_summary(history: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """``history`` without the per-command achieved lists (for printing)."""
    return [{k: v for k, v in row.items() if k != "achieved"} for row in history]


def save_calibrated(source: str | Path, core: DNNCPG, history: Sequence[dict[str, Any]], config: CalibrationConfig,
                    path: str | Path) -> Path:
    """The pre-training checkpoint ``source`` with ``core``'s weights and the calibration's ``history`` and
    ``config`` under ``metrics["calibration"]``, saved at ``path`` in the weights format of kind "DNNCPG"
    (:func:`meped_rl.modules.weights.save_weights`, atomically; DDPG, the evaluation and the export load it
    like any pre-training checkpoint), ``experiment`` "<source's>+calibration".

    ``source`` is checked as :func:`meped_rl.training.pretrain.read_pretrained` checks it (action bounds inside
    the actuator ranges among the rest); ``ValueError`` naming the file if it fails, if ``core``'s config
    (architecture, action bounds) is not ``source``'s, if a weight of ``core`` is non-finite or absurd (a
    diverged fit), or if ``path`` is a symlink or a directory
    (:func:`meped_rl.modules.weights.write_weights_file`): nothing is written then.
    """
    stored, payload = read_pretrained(source)
    ours, theirs = dict(core.config), dict(stored.config)
    if ours != theirs:
        changed = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
        raise ValueError(f"the calibrated core's config differs from that of {str(source)!r} in {changed}: "
                         "calibrate the checkpoint's own core")
    problem = weight_problem(core.state_dict())
    if problem is not None:
        raise ValueError(f"the calibrated core's {problem[0]!r} {problem[1]}: refusing to save it as "
                         f"{str(path)!r}")
    metrics = {**payload["metrics"], "calibration": {
        "config": dataclasses.asdict(config), "rounds": json.loads(json.dumps(list(history)))}}
    return save_weights(path, core, "DNNCPG", ours, metrics=metrics,
                        extra={"experiment": f"{payload.get('experiment')}+calibration"})


def plot_command_map(history: Sequence[dict[str, Any]], config: CalibrationConfig, path: str | Path) -> Path:
    """Commanded against achieved forward speed and yaw rate on the grid, before (round 0) and after
    calibration (the last round): one line per yaw rate (speeds) and per speed (yaw rates)."""
    plt = pyplot()
    grid = config.grid().numpy()
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    for row, (r, name) in enumerate(((history[0], "pre-trained"), (history[-1], "calibrated"))):
        achieved = np.asarray(r["achieved"])
        for k, w in enumerate(config.yaw_rates):
            sel = np.isclose(grid[:, 1], w)
            axes[row, 0].plot(grid[sel, 0], achieved[sel, 0], f"C{k}o-", ms=3, label=f"yaw rate {w:+.2f}")
        for k, v in enumerate(config.speeds):
            sel = np.isclose(grid[:, 0], v)
            if not sel.any():
                continue
            axes[row, 1].plot(grid[sel, 1], achieved[sel, 1], f"C{k}o-", ms=3, label=f"{v:.3f} m/s")
        for col, (what, unit) in enumerate((("forward speed", "m/s"), ("yaw rate", "rad/s"))):
            ax = axes[row, col]
            lo, hi = grid[:, col].min(), grid[:, col].max()
            ax.plot([lo, hi], [lo, hi], "k--", lw=1)
            ax.set_xlabel(f"commanded {what} ({unit})")
            ax.set_ylabel(f"achieved {what} ({unit})")
            ax.set_title(f"{name}: mean |speed error| {r['speed_error_mean']:.0%}, mean |yaw error| "
                         f"{r['yaw_rate_error_abs_mean']:.3f} rad/s", fontsize=9)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=6)
    capped = ", grid capped at the command envelope" if config.envelope else ""
    fig.suptitle(f"Command calibration ({config.rounds} rounds, {config.task}, {config.variant} model, "
                 f"seeds {config.seed}+{capped})")
    return save_figure(fig, path)
