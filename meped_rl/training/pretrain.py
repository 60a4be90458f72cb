"""Supervised pre-training of the DNN-CPG on ideal gaits (SPEC §3, report sec. 3.3.2).

Two families of runs, each selectable by name:

- ``id1`` .. ``id4``: the simple DNN-CPG of Fig. 3.7 (Table 3.2), at dt = 1 ms, on the report's
  T_st / T_sw. Its input is (omega_0, mu) with omega_0 from the FFT of the FR hip trajectory (as the
  report) and mu from :func:`meped_rl.gaits.mu_target`. **[fix]** Table 3.2's "Timesteps" column of
  ID 4 (400, 530, 665, 800, 930, 500) is five periods of each gait, listed in another order than the
  T_st / T_sw columns; each gait gets round(5 T / dt) steps here (the same six numbers).
  **[choose]** theta_h = theta_k = 30 deg (0.5236 rad), the author's public code's first set.
- ``exp5`` .. ``exp10``: the full DNN-CPG of Fig. 3.8 (no vision) under procedures 1–4 (SPEC §3),
  on the env's control period (0.02 s) over the gait schedule of :func:`meped_rl.gaits.gait_schedule`
  (the command determines the gait); held-out gaits are the midpoints between the training points.
  The trained core is the checkpoint the DDPG recipe starts from (:func:`load_pretrained_core`).

Losses (**[choose]** normalisations, so that the terms are comparable and the numbers mean something):
trajectory MSE divided by the variance of the ideal trajectories (the "normalised MSE"),
omega and mu as mean squared relative errors (0.0025 is 5 %), so slow and fast gaits count alike.
"MSE(omega, mu)" is the sum of those two.

Procedures (SPEC §3) as phases of (parameter group, loss terms) updates, each with its own Adam
optimiser (**[choose]** Adam, the report names none) and learning-rate schedule:
1. ``all <- omega_mu + trajectory``;
2. ``motion_encoder <- omega_mu`` for ``encoder_iterations``, then ``all <- omega_mu + trajectory``;
3. ``motion_encoder <- omega_mu`` and, simultaneously, ``all <- trajectory``;
4. ``motion_encoder <- omega_mu`` and, simultaneously, ``complex_mlp <- trajectory``.

Robot state during pre-training (**[choose]**): random plausible proprioception drawn afresh every
iteration, independent of the target (joint angles uniform in the actuator ranges, small joint
changes, a near-upright orientation, small angular velocity, gravity plus noise). The supervised
gait is an open-loop function of the command and the CPG phase; feeding the ideal trajectory's own
joint angles would let the network copy its input instead of using the CPG, a shortcut that breaks
on the real robot. The robot-state pathway (zero-initialised output) thus learns to stay quiet, and
RL gives it its job.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from meped_rl.assets import ACTUATOR_NAMES, VARIANTS, actuator_ranges
from meped_rl.gaits import (
    GaitDataset,
    GaitParams,
    build_gait_dataset,
    gait_schedule,
    library_dataset,
    schedule_positions,
    select_library_gaits,
)
from meped_rl.modules import DNNCPG, ROBOT_STATE_DIM, SimpleDNNCPG
from meped_rl.modules.actor import INPUT_SCALES
from meped_rl.modules.keys import DEFAULT_MOTION_KEYS, DEFAULT_ROBOT_STATE_KEYS
from meped_rl.modules.weights import FORMAT, load, load_state, save_weights

CHECKPOINT_FORMAT = FORMAT  # the one weights format (meped_rl.modules.weights)
LEGACY_FORMAT = "meped_rl.pretrain/1"  # the format before it: still read (:func:`read_pretrained`)
BOUND_TOLERANCE = 1e-6  # rad: stored action bounds may exceed the actuator ranges by float32 rounding only
#: State-dict entries derived from the action bounds (a key ending in one of these): the DNN-CPG's output
#: squashing, the critic's action normalisation. :func:`load_weights` refuses a loaded one that differs.
BOUND_KEYS = ("action_center", "action_half_range", "action_norm.center", "action_norm.scale")


# ------------------------------------------------------------------------------------------------
# Run definitions
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SimpleRun:
    """A Table 3.2 row: gaits (ms), oscillators, hidden neurons."""

    t_stance_ms: tuple[float, ...]
    t_swing_ms: tuple[float, ...]
    num_oscillators: int
    hidden: int


TABLE_3_2: dict[str, SimpleRun] = {
    "id1": SimpleRun((60,), (20,), 20, 50),
    "id2": SimpleRun((60,), (20,), 40, 200),
    "id3": SimpleRun((60,), (20,), 20, 200),
    "id4": SimpleRun((60, 100, 80, 120, 140, 75), (20, 33, 26, 40, 46, 25), 8, 16),
}
TABLE_3_2_PERIODS = 5  # Table 3.2's "Timesteps" = 5 gait periods at dt = 1 ms ([fix], see above)


@dataclass(frozen=True)
class FullRun:
    """An experiment of sec. 3.3.2: procedure, initial learning rate, decay x0.95 every 20 steps."""

    procedure: int
    lr: float
    decay: bool


EXPERIMENTS: dict[str, FullRun] = {
    "exp5": FullRun(3, 0.1, True),
    "exp6": FullRun(4, 0.1, True),
    "exp7": FullRun(1, 0.01, False),
    "exp8": FullRun(3, 0.01, False),
    "exp9": FullRun(2, 0.01, True),
    "exp10": FullRun(2, 0.01, False),
}
RUNS: tuple[str, ...] = (*TABLE_3_2, *EXPERIMENTS)

# procedure -> phases; a phase is a tuple of (parameter group, loss terms) updates; phase 0 of
# procedure 2 runs for ``encoder_iterations``, every other phase for ``iterations``.
Update = tuple[str, tuple[str, ...]]
PROCEDURES: dict[int, tuple[tuple[Update, ...], ...]] = {
    1: ((("all", ("omega_mu", "trajectory")),),),
    2: ((("motion_encoder", ("omega_mu",)),), (("all", ("omega_mu", "trajectory")),)),
    3: ((("motion_encoder", ("omega_mu",)), ("all", ("trajectory",))),),
    4: ((("motion_encoder", ("omega_mu",)), ("complex_mlp", ("trajectory",))),),
}


def parameter_group(core: DNNCPG, name: str) -> list[nn.Parameter]:
    """Parameters of ``"all"``, ``"motion_encoder"`` or ``"complex_mlp"``."""
    modules = {"all": core, "motion_encoder": core.motion_encoder, "complex_mlp": core.mlp}
    if name not in modules:
        raise ValueError(f"unknown parameter group {name!r}; valid: {sorted(modules)}")
    return list(modules[name].parameters())


# ------------------------------------------------------------------------------------------------
# Data
# ------------------------------------------------------------------------------------------------
def random_robot_states(shape: Sequence[int], ranges: Tensor, generator: torch.Generator) -> Tensor:
    """Plausible proprioception ``(*shape, 26)`` carrying no information about the target (see above).

    joint_pos uniform in ``ranges`` ``[8, 2]``; joint_pos_delta N(0, 0.05 rad); orientation a unit
    quaternion (w-first) within a few degrees of upright; angular_velocity N(0, 0.5 rad/s);
    linear_acceleration (0, 0, 9.81) + N(0, 1 m/s^2).
    """
    shape = tuple(shape)

    def normal(*size: int) -> Tensor:
        return torch.randn(*shape, *size, generator=generator)

    low, high = ranges[:, 0].float(), ranges[:, 1].float()
    joint_pos = low + (high - low) * torch.rand(*shape, 8, generator=generator)
    quat = torch.cat((torch.ones(*shape, 1), 0.03 * normal(3)), -1)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    accel = torch.tensor([0.0, 0.0, 9.81]) + normal(3)
    state = torch.cat((joint_pos, 0.05 * normal(8), quat, 0.5 * normal(3), accel), -1)
    assert state.shape[-1] == ROBOT_STATE_DIM
    return state


def full_datasets(cfg: Any) -> tuple[GaitDataset, GaitDataset]:
    """(training, held-out) gait sets, ``cfg`` the ``full`` config section: ``source: library`` the measured
    gait library of ``cfg.library.variant`` (:func:`meped_rl.gaits.library_dataset`; held out: every gait at
    the schedule positions ``cfg.library.held_out_positions``, between the training positions), or
    ``source: schedule`` the eq. 3.12-labelled schedule (held out: the midpoints)."""
    if cfg.source == "library":
        from meped_rl.gaits.library import load_gait_library

        lib = cfg.library
        rows, _ = load_gait_library(lib.variant)
        held_positions = tuple(lib.held_out_positions)
        train_rows = select_library_gaits(rows, tuple(lib.patterns), lib.min_forward_speed, lib.max_yaw_rate,
                                          exclude_positions=held_positions)
        held_rows = [m for m in select_library_gaits(rows, tuple(lib.patterns), lib.min_forward_speed,
                                                     lib.max_yaw_rate)
                     if m.gait.pattern != "stand" and any(abs(m.gait.position - p) < 1e-9 for p in held_positions)]
        if not held_rows:
            raise ValueError(f"config key 'full.library.held_out_positions': no selected gait at "
                             f"{list(held_positions)}")
        return (library_dataset(train_rows, cfg.dt, cfg.window, cfg.theta_ref),
                library_dataset(held_rows, cfg.dt, cfg.window, cfg.theta_ref))
    sched = cfg.schedule
    kwargs = {
        "period": tuple(sched.period),
        "duty_factor": tuple(sched.duty_factor),
        "theta_hip": tuple(sched.theta_hip),
        "theta_knee": tuple(sched.theta_knee),
    }
    sets = []
    for held_out in (False, True):
        params = gait_schedule(schedule_positions(cfg.train_points, held_out=held_out), **kwargs)
        sets.append(build_gait_dataset(params, cfg.dt, cfg.window, theta_ref=cfg.theta_ref))
    return sets[0], sets[1]


def simple_dataset(run: SimpleRun, cfg: Any) -> GaitDataset:
    """The Table 3.2 gaits at ``cfg.dt`` (the ``simple`` section), omega_0 from the FFT."""
    n = len(run.t_stance_ms)
    params = GaitParams(
        torch.tensor(run.t_stance_ms) / 1000.0,
        torch.tensor(run.t_swing_ms) / 1000.0,
        torch.full((n,), cfg.theta_hip),
        torch.full((n,), cfg.theta_knee),
    )
    steps = [round(TABLE_3_2_PERIODS * float(p) / cfg.dt) for p in params.period]
    if n == 1:
        steps = [cfg.steps]
    return build_gait_dataset(params, cfg.dt, steps, omega_source="fft", require_unique_commands=False)


# ------------------------------------------------------------------------------------------------
# Losses and metrics
# ------------------------------------------------------------------------------------------------
def normalised_mse(pred: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Masked MSE / masked variance of ``target`` (``[N, L, 8]``, ``mask [N, L]``)."""
    m = mask[..., None].to(pred.dtype).expand_as(pred)
    count = m.sum()
    mean = (target * m).sum() / count
    var = (((target - mean) ** 2) * m).sum() / count
    return (((pred - target) ** 2) * m).sum() / count / var


def relative_mse(pred: Tensor, target: Tensor) -> Tensor:
    """Mean squared relative error, mean(((pred - target) / target)^2) (0.0025: 5 % everywhere)."""
    return (((pred - target) / target) ** 2).mean()


def full_losses(
    core: DNNCPG, data: GaitDataset, targets: Tensor, robot_states: Tensor
) -> tuple[dict[str, Tensor], Tensor, Tensor, Tensor]:
    """Loss terms of the full DNN-CPG on ``data`` and (actions, omega0, mu)."""
    zero = torch.zeros(len(data), core.num_oscillators, 2)
    actions, _, omega0, mu = core.trajectory(data.command.float(), robot_states, zero)
    terms = {
        "trajectory": normalised_mse(actions, targets.float(), data.mask),
        "omega": relative_mse(omega0[..., 0], data.omega0.float()),
        "mu": relative_mse(mu[..., 0], data.mu.float()),
    }
    terms["omega_mu"] = terms["omega"] + terms["mu"]
    return terms, actions, omega0[..., 0], mu[..., 0]


@torch.no_grad()
def evaluate_full(core: DNNCPG, data: GaitDataset, ranges: Tensor, seed: int = 1234) -> dict[str, float]:
    """Held-out figures: normalised trajectory MSE, max relative omega_0 and mu errors."""
    gen = torch.Generator().manual_seed(seed)
    states = random_robot_states((len(data), data.steps), ranges, gen)
    terms, _, omega0, mu = full_losses(core, data, data.targets, states)
    return {
        "trajectory_nmse": float(terms["trajectory"]),
        "omega_max_rel_error": float(((omega0 - data.omega0) / data.omega0).abs().max()),
        "mu_max_rel_error": float(((mu - data.mu) / data.mu).abs().max()),
    }


# ------------------------------------------------------------------------------------------------
# Training loops
# ------------------------------------------------------------------------------------------------
@dataclass
class RunResult:
    """What a run returns: the model, its metrics, the logged history and the figure data."""

    name: str
    model: nn.Module
    metrics: dict[str, Any]
    history: dict[str, list[float]]
    figure: dict[str, Tensor]


Logger = Callable[[str, float, int], None]


def _no_log(name: str, value: float, step: int) -> None:
    return None


def _progress(total: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, disable=not enabled, dynamic_ncols=True, leave=False)


def train_simple(name: str, cfg: Any, log: Logger = _no_log, progress: bool = True) -> RunResult:
    """Train a Table 3.2 run (``cfg`` the whole config: ``cfg.simple`` and ``cfg.log_every``)."""
    run = TABLE_3_2[name]
    sc = cfg.simple
    data = simple_dataset(run, sc)
    targets = data.targets.float()
    model = SimpleDNNCPG(run.num_oscillators, [run.hidden], sc.dt, activation=sc.activation)
    opt = torch.optim.Adam(model.parameters(), lr=sc.lr)
    omega0, mu = data.omega0.float()[:, None], data.mu.float()[:, None]
    history: dict[str, list[float]] = {"step": [], "trajectory": []}
    start = time.perf_counter()
    best = math.inf
    with _progress(sc.iterations, name, progress) as bar:
        for it in range(sc.iterations):
            loss = normalised_mse(model.trajectory(omega0, mu, data.steps), targets, data.mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
            value = float(loss.detach())
            best = min(best, value)
            if it % cfg.log_every == 0 or it == sc.iterations - 1:
                history["step"].append(it)
                history["trajectory"].append(value)
                log(f"{name}/trajectory_nmse", value, it)
                bar.set_postfix(nmse=f"{value:.2e}")
            bar.update()
    wall = time.perf_counter() - start
    with torch.no_grad():
        pred = model.trajectory(omega0, mu, data.steps)
        final = float(normalised_mse(pred, targets, data.mask))
        raw = float((((pred - targets) ** 2) * data.mask[..., None]).sum() / (data.mask.sum() * 8))
    metrics = {
        "kind": "simple",
        "iterations": sc.iterations,
        "dt": sc.dt,
        "num_oscillators": run.num_oscillators,
        "hidden": run.hidden,
        "final": {"trajectory_nmse": final, "trajectory_mse": raw},
        "best": {"trajectory_nmse": best},
        "omega0_fft": data.omega0.tolist(),
        "omega0_fft_rel_error": ((data.omega0 * data.params.period / (2 * math.pi)) - 1).abs().max().item(),
        "wall_time_s": wall,
    }
    figure = {"time": (torch.arange(data.steps) + 1) * data.dt, "ideal": targets[0], "pred": pred[0]}
    return RunResult(name, model, metrics, history, figure)


def build_full_core(cfg: Any, ranges: Tensor) -> DNNCPG:
    """The full DNN-CPG core for the env: ``cfg.full.model`` widths, bounded by ``ranges`` ``[8, 2]``."""
    mc = cfg.full.model
    return DNNCPG(
        num_oscillators=mc.num_oscillators,
        dt=cfg.full.dt,
        motion_hidden=mc.motion_hidden,
        motion_embedding=mc.motion_embedding,
        robot_hidden=mc.robot_hidden,
        robot_embedding=mc.robot_embedding,
        mlp_hidden=mc.mlp_hidden,
        activation=mc.activation,
        omega_range=mc.omega_range,
        mu_range=mc.mu_range,
        motion_input_scale=[s for k in DEFAULT_MOTION_KEYS for s in INPUT_SCALES[k]],
        robot_input_scale=[s for k in DEFAULT_ROBOT_STATE_KEYS for s in INPUT_SCALES[k]],
        action_low=ranges[:, 0].tolist(),
        action_high=ranges[:, 1].tolist(),
    )


def train_full(name: str, cfg: Any, ranges: Tensor, log: Logger = _no_log, progress: bool = True) -> RunResult:
    """Train experiment ``name`` (exp5..exp10) and evaluate it on the held-out gaits."""
    exp = EXPERIMENTS[name]
    fc = cfg.full
    train, held = full_datasets(fc)
    targets = train.targets
    core = build_full_core(cfg, ranges)
    gen = torch.Generator().manual_seed(cfg.seed)
    phases = PROCEDURES[exp.procedure]
    lengths = [fc.encoder_iterations if (exp.procedure == 2 and i == 0) else fc.iterations for i in range(len(phases))]
    history: dict[str, list[float]] = {"step": [], "trajectory": [], "omega": [], "mu": []}
    best = {"trajectory": math.inf, "omega": math.inf, "mu": math.inf}
    start = time.perf_counter()
    step = 0
    with _progress(sum(lengths), name, progress) as bar:
        for phase, length in zip(phases, lengths, strict=True):
            updates = []
            for group, terms in phase:
                params = parameter_group(core, group)
                opt = torch.optim.Adam(params, lr=exp.lr)
                gamma = fc.lr_decay if exp.decay else 1.0
                sched = torch.optim.lr_scheduler.StepLR(opt, step_size=fc.lr_decay_every, gamma=gamma)
                updates.append((params, terms, opt, sched))
            for it in range(length):
                states = random_robot_states((len(train), train.steps), ranges, gen)
                losses, *_ = full_losses(core, train, targets, states)
                grads = [
                    torch.autograd.grad(sum(losses[t] for t in terms), params, retain_graph=True, allow_unused=True)
                    for params, terms, _, _ in updates
                ]
                for (params, _, opt, sched), g in zip(updates, grads, strict=True):
                    for p, gp in zip(params, g, strict=True):
                        p.grad = gp
                    opt.step()
                    sched.step()
                values = {k: float(losses[k].detach()) for k in ("trajectory", "omega", "mu")}
                for k, v in values.items():
                    best[k] = min(best[k], v)
                if step % cfg.log_every == 0 or it == length - 1:
                    history["step"].append(step)
                    for k, v in values.items():
                        history[k].append(v)
                        log(f"{name}/train_{k}", v, step)
                    bar.set_postfix(traj=f"{values['trajectory']:.2e}", omega=f"{values['omega']:.1e}")
                step += 1
                bar.update()
    wall = time.perf_counter() - start
    held_metrics = evaluate_full(core, held, ranges)
    train_metrics = evaluate_full(core, train, ranges)
    for k, v in held_metrics.items():
        log(f"{name}/heldout_{k}", v, step)
    with torch.no_grad():
        gen_fig = torch.Generator().manual_seed(7)
        idx = len(held) // 2
        states = random_robot_states((1, held.steps), ranges, gen_fig)
        _, pred, _, _ = full_losses(core, _subset(held, idx), held.targets[idx : idx + 1], states)
    metrics = {
        "kind": "full",
        "procedure": exp.procedure,
        "lr": exp.lr,
        "lr_decay": exp.decay,
        "iterations": sum(lengths),
        "dt": fc.dt,
        "final": {f"{k}_{suffix}": values[k] for k, suffix in _METRIC_NAMES},
        "best": {f"{k}_{suffix}": best[k] for k, suffix in _METRIC_NAMES},
        "train": train_metrics,
        "heldout": held_metrics,
        "data": {"source": fc.source, "train_gaits": len(train), "heldout_gaits": len(held),
                 "heldout_names": list(held.names)},
        "wall_time_s": wall,
    }
    figure = {
        "time": (torch.arange(held.steps) + 1) * held.dt,
        "ideal": held.targets[idx].float(),
        "pred": pred[0],
        "gait": held.params.stacked()[idx],
    }
    return RunResult(name, core, metrics, history, figure)


_METRIC_NAMES = (("trajectory", "nmse"), ("omega", "rel_mse"), ("mu", "rel_mse"))


def _subset(data: GaitDataset, i: int) -> GaitDataset:
    p = data.params
    params = GaitParams(p.t_stance[i : i + 1], p.t_swing[i : i + 1], p.theta_hip[i : i + 1], p.theta_knee[i : i + 1])
    return GaitDataset(
        params,
        data.command[i : i + 1],
        data.omega0[i : i + 1],
        data.mu[i : i + 1],
        data.trajectories[i : i + 1],
        data.mask[i : i + 1],
        data.dt,
        data.targets[i : i + 1],
        data.names[i : i + 1],
    )


# ------------------------------------------------------------------------------------------------
# Checkpoints: the one weights format of meped_rl.modules.weights, kind "DNNCPG" / "SimpleDNNCPG"
# ------------------------------------------------------------------------------------------------
def _from_pretrain_v1(payload: dict[str, Any]) -> dict[str, Any]:
    """A :data:`LEGACY_FORMAT` payload (format, kind, experiment, config, state_dict, metrics: the layout of
    :data:`CHECKPOINT_FORMAT` already) in the current format."""
    return {**payload, "format": CHECKPOINT_FORMAT}


#: The formats :func:`read_pretrained` reads besides :data:`CHECKPOINT_FORMAT`, and how.
LEGACY_READERS = {LEGACY_FORMAT: _from_pretrain_v1}
CORE_NAME = "pre-trained DNN-CPG"  # what the messages call the file


def save_checkpoint(path: str | Path, result: RunResult) -> Path:
    """Save ``result.model`` in the weights format (:func:`meped_rl.modules.weights.save_weights`: atomic,
    refused on a symlink or a directory; loadable with ``weights_only=True``): kind (the class name), config,
    state_dict, metrics, and ``experiment`` (``result.name``: where the weights come from)."""
    model = result.model
    return save_weights(path, model, type(model).__name__, dict(model.config),
                        metrics=json.loads(json.dumps(result.metrics)), extra={"experiment": result.name})


def _is_bound_key(key: str) -> bool:
    return any(key == k or key.endswith("." + k) for k in BOUND_KEYS)


def bound_problem(key: str, stored: Tensor, own: Tensor) -> str | None:
    """Why the loaded tensor ``stored`` of ``key`` is refused when it is an entry derived from the action bounds
    (:data:`BOUND_KEYS`) that differs from the model's own ``own`` by more than :data:`BOUND_TOLERANCE`
    (``None``: not such an entry, or equal): the model was built from checked bounds and a loaded entry must
    not widen, scale or shift them. A :data:`meped_rl.modules.weights.TensorCheck`."""
    if not _is_bound_key(key):
        return None
    wrong = (stored.double() - own.double()).abs() > BOUND_TOLERANCE
    if not bool(wrong.any()):
        return None
    i = int(wrong.flatten().nonzero()[0, 0])
    joint = f" (joint {ACTUATOR_NAMES[i]})" if own.numel() == len(ACTUATOR_NAMES) else ""
    return f"[{i}]{joint} is {float(stored.flatten()[i])!r}, the model's action bounds give {float(own.flatten()[i])!r}"


def load_weights(module: nn.Module, state: Any, path: str | Path, field: str = "state_dict",
                 error: type[ValueError] = ValueError) -> None:
    """:func:`meped_rl.modules.weights.load_state` (finite, within ``MAX_ABS_WEIGHT``, the model's dtypes, a
    fit) with the robot's check :func:`bound_problem`: every entry derived from the action bounds
    (:data:`BOUND_KEYS`) equals ``module``'s own, built from checked bounds (a pre-training checkpoint's
    :func:`action_bounds_problem`, the env's action spec). ``error`` naming the file and the tensor's key."""
    load_state(module, state, path, field, error, check=bound_problem)


def action_bounds_problem(config: dict[str, Any], variant: str | None = None) -> str | None:
    """Why the action bounds of a stored DNN-CPG ``config`` are unfit for the robot (``None``: they are fit).

    The bounds (``action_low`` / ``action_high``: the joint ranges the core's output is squashed into) must be
    present, one pair per actuator of :data:`meped_rl.assets.ACTUATOR_NAMES`, and lie inside the MuJoCo model's
    actuator ranges (:func:`meped_rl.assets.actuator_ranges`) of ``variant`` (``None``: of every variant), to
    :data:`BOUND_TOLERANCE` rad. **[choose]** Inside, not equal: narrower bounds still never command a joint
    past its servo's range; wider, scaled or shifted ones would.
    """
    low, high = config.get("action_low"), config.get("action_high")
    if low is None or high is None:
        return "has no action bounds (action_low / action_high): its raw output would reach the servos unbounded"
    if not (isinstance(low, list | tuple) and isinstance(high, list | tuple)
            and len(low) == len(high) == len(ACTUATOR_NAMES)):
        return f"must bound {len(ACTUATOR_NAMES)} joints ({', '.join(ACTUATOR_NAMES)}) with action_low / action_high"
    for v in (VARIANTS if variant is None else (variant,)):
        ranges = actuator_ranges(v)
        for joint, lo, hi, (r_lo, r_hi) in zip(ACTUATOR_NAMES, low, high, ranges, strict=True):
            if not (isinstance(lo, int | float) and isinstance(hi, int | float)) or math.isnan(lo) or math.isnan(hi) \
                    or lo < r_lo - BOUND_TOLERANCE or hi > r_hi + BOUND_TOLERANCE:
                return (f"action bounds of joint {joint} are [{lo!r}, {hi!r}] rad, outside the {v} model's actuator "
                        f"range [{float(r_lo)!r}, {float(r_hi)!r}] rad")
    return None


def read_pretrained(path: str | Path, variant: str | None = None) -> tuple[DNNCPG, dict[str, Any]]:
    """The :class:`DNNCPG` core saved at ``path`` and the file's whole payload (format, kind, experiment,
    config, state_dict, metrics): a file of kind "DNNCPG" in the weights format, whoever wrote it (the
    pre-training recipe, the calibration, the DDPG recipe's ``export_actor``: ``experiment`` says which), or
    of :data:`LEGACY_FORMAT`.

    :func:`meped_rl.modules.weights.load` with the robot's checks: ``FileNotFoundError`` for a missing file
    and ``ValueError`` naming the file (and the entry or tensor key) for anything else wrong: a directory or
    non-regular file, not a torch file or corrupt, another format, a Table 3.2 simple DNN-CPG (kind
    "SimpleDNNCPG"), a missing or mistyped ``config`` / ``state_dict``, stored sizes beyond
    :data:`~meped_rl.modules.weights.MAX_STORED_SIZE`, an invalid config, action bounds outside the actuator
    ranges of ``variant`` (``None``: every variant; :func:`action_bounds_problem`), or weights
    :func:`load_weights` refuses
    (non-finite or absurd, action-bound buffers ``action_center`` / ``action_half_range`` that differ from the
    stored bounds, tensors that do not fit the stored architecture).
    """
    core, payload = load(path, lambda config: DNNCPG(**config), "DNNCPG", CORE_NAME, legacy=LEGACY_READERS,
                         hint=": not the full DNN-CPG actor core; pre-train one of the experiments exp5..exp10",
                         check_network=lambda core: action_bounds_problem(dict(core.config), variant),
                         check_tensor=bound_problem, label="DNN-CPG")
    return core, payload


def load_pretrained_core(path: str | Path, variant: str | None = None) -> DNNCPG:
    """The :class:`DNNCPG` core saved at ``path`` (pre-trained, calibrated or exported from DDPG), checked as
    :func:`read_pretrained` says (the same errors)."""
    return read_pretrained(path, variant)[0]
