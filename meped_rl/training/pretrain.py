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
trajectory MSE divided by the variance of the ideal trajectories (the issue's "normalised MSE"),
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
import os
import stat
import time
import zipfile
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

CHECKPOINT_FORMAT = "meped_rl.pretrain/1"
MAX_STORED_SIZE = 4096  # largest width or count a loaded DNN-CPG config may name (the defaults use <= 64)
#: Largest |value| a loaded floating tensor may hold: trained weights and buffers stay below 100 (the largest are
#: the oscillators' harmonic numbers and the encoders' output spans); beyond this a file is forged or diverged.
MAX_ABS_WEIGHT = 1e6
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
# Checkpoints
# ------------------------------------------------------------------------------------------------
def check_weights_target(path: str | Path, directory: bool = False,
                         error: type[ValueError] = ValueError) -> Path:
    """``path`` as a place a checkpoint may be written: nothing yet, or a regular file (a directory when
    ``directory``) that the save replaces. ``error`` (``ValueError`` or a subclass) naming the path if it is a
    symlink (a save never writes or deletes through a link: what it names may belong to anyone) or already
    something else (a directory where a file goes, a file where a directory goes, a pipe)."""
    path = Path(path)
    what = "a checkpoint directory" if directory else "a checkpoint file"
    if path.is_symlink():
        raise error(f"{str(path)!r} is a symlink (to {os.readlink(path)!r}): refusing to write {what} through it; "
                    "save to a real path")
    if path.exists() and not (path.is_dir() if directory else path.is_file()):
        raise error(f"{str(path)!r} {path_kind(path)}, not {what}: refusing to replace it")
    return path


def write_weights_file(path: str | Path, payload: dict[str, Any]) -> Path:
    """``torch.save(payload)`` to ``path`` atomically: into ``<path>.tmp`` (created anew, never through a
    link), then renamed over ``path``, so a stop mid-save leaves the previous file or none, never a truncated
    one. ``path`` must pass :func:`check_weights_target`; a stale ``<path>.tmp`` file or link is removed first
    (a link itself, never what it names), anything else there is refused the same way."""
    path = check_weights_target(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.is_symlink() or tmp.is_file():
        tmp.unlink()  # a stale partial write (or a link, removed itself: its target is not touched)
    check_weights_target(tmp)
    with open(tmp, "xb") as f:
        try:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        except BaseException:
            tmp.unlink(missing_ok=True)  # what this call created, half written
            raise
    os.replace(tmp, path)
    return path


def save_checkpoint(path: str | Path, result: RunResult) -> Path:
    """``torch.save`` a dict loadable with ``weights_only=True``: format, kind, config, state_dict, metrics
    (written by :func:`write_weights_file`: atomic, refused on a symlink or a directory)."""
    model = result.model
    payload = {
        "format": CHECKPOINT_FORMAT,
        "kind": type(model).__name__,
        "experiment": result.name,
        "config": dict(model.config),
        "state_dict": model.state_dict(),
        "metrics": json.loads(json.dumps(result.metrics)),
    }
    return write_weights_file(path, payload)


def path_kind(path: Path) -> str:
    """What the existing ``path`` is, as the end of a sentence: "is a directory", "is a regular file", "is not a
    regular file (a pipe, socket or device)" (a link is followed)."""
    mode = path.stat().st_mode
    if stat.S_ISDIR(mode):
        return "is a directory"
    if stat.S_ISREG(mode):
        return "is a regular file"
    return "is not a regular file (a pipe, socket or device)"


def missing_path(path: Path) -> str:
    """``str(path)!r``, with "(a symlink to the missing ...)" when ``path`` is a dangling link."""
    dangling = f" (a symlink to the missing {os.readlink(path)!r})" if path.is_symlink() else ""
    return f"{str(path)!r}{dangling}"


def _crc_failure(path: Path) -> str | None:
    """The first member of the zip archive ``torch.save`` wrote at ``path`` whose CRC-32 fails (torch's reader
    does not check them: a flipped byte in a tensor loads as a changed weight); ``None`` when every member
    passes or the file is no zip archive (``torch.load`` then says what it is)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as err:
        return None if isinstance(err, zipfile.BadZipFile) else f"unreadable archive ({err})"
    return None if bad is None else f"archive member {bad!r} fails its CRC-32 check"


def read_weights_file(path: str | Path, fmt: str, name: str, kind: str) -> dict[str, Any]:
    """The dict saved at ``path`` (``torch.load(weights_only=True)``: no code runs) whose ``format`` is ``fmt``.

    A symlink is followed (reading through it is harmless; only saving refuses links). ``FileNotFoundError``
    ("no <name> checkpoint at ...") for a missing file or a dangling link, ``ValueError`` naming the file for a
    directory or another non-regular file, an unreadable (corrupt, truncated) file or one whose archive
    members fail their CRC-32 check, or one that is not a dict of format ``fmt`` ("not a <kind> checkpoint").
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {name} checkpoint at {missing_path(path)}")
    if not path.is_file():
        raise ValueError(f"{str(path)!r} {path_kind(path)}, not a {name} checkpoint file")
    corrupt = _crc_failure(path)
    if corrupt is not None:
        raise ValueError(f"{str(path)!r} is corrupt: {corrupt} (the file changed after it was saved)")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt or foreign file
        raise ValueError(f"{str(path)!r} is not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != fmt:
        found = f"; it has format {payload.get('format')!r}" if isinstance(payload, dict) and "format" in payload \
            else ""
        raise ValueError(f"{str(path)!r} is not a {kind} checkpoint (format {fmt!r}{found})")
    return payload


def checkpoint_entry(payload: dict[str, Any], path: str | Path, key: str, types: type | tuple[type, ...]) -> Any:
    """``payload[key]`` of the checkpoint ``path``, a ``types`` instance (``bool`` is no ``int`` here);
    ``ValueError`` naming the file and the entry otherwise."""
    if key not in payload:
        raise ValueError(f"{str(path)!r} lacks the {key!r} entry")
    value = payload[key]
    allowed = types if isinstance(types, tuple) else (types,)
    if (isinstance(value, bool) and bool not in allowed) or not isinstance(value, allowed):
        names = " or ".join("None" if t is type(None) else t.__name__ for t in allowed)
        article = "an" if names[0] in "aeiou" else "a"
        raise ValueError(f"{str(path)!r}: entry {key!r} must be {article} {names}, got {type(value).__name__} "
                         f"{value!r:.80}")
    return value


def checkpoint_sizes(payload: dict[str, Any], path: str | Path, key: str) -> list[int]:
    """``payload[key]`` of the checkpoint ``path``: layer widths, a list of 1 to 64 integers in
    ``[1, MAX_STORED_SIZE]`` (checked before anything is allocated); ``ValueError`` naming the file and the
    entry otherwise."""
    sizes = checkpoint_entry(payload, path, key, list)
    if not 1 <= len(sizes) <= 64 or not all(type(v) is int and 1 <= v <= MAX_STORED_SIZE for v in sizes):
        raise ValueError(f"{str(path)!r}: entry {key!r} must list 1 to 64 widths in [1, {MAX_STORED_SIZE}], got "
                         f"{sizes!r:.80}")
    return sizes


def checkpoint_size(payload: dict[str, Any], path: str | Path, key: str) -> int:
    """``payload[key]`` of the checkpoint ``path``: one width or count, an integer in ``[1, MAX_STORED_SIZE]``;
    ``ValueError`` naming the file and the entry otherwise."""
    size = checkpoint_entry(payload, path, key, int)
    if not 1 <= size <= MAX_STORED_SIZE:
        raise ValueError(f"{str(path)!r}: entry {key!r} must be in [1, {MAX_STORED_SIZE}], got {size!r}")
    return size


def check_stored_sizes(config: dict[str, Any], path: str | Path, what: str) -> None:
    """``ValueError`` naming the file and the key if a stored size (an int, or a list of them) of ``what``
    exceeds :data:`MAX_STORED_SIZE` or a list is longer than 64: checked before anything is allocated."""
    for key, value in config.items():
        sizes = value if isinstance(value, list) else [value]
        if len(sizes) > 64 or any(type(v) is int and v > MAX_STORED_SIZE for v in sizes):
            raise ValueError(f"{str(path)!r}: stored {what} config {key!r} exceeds the size limit {MAX_STORED_SIZE}")


def weight_problem(state: Any, max_abs: float = MAX_ABS_WEIGHT) -> tuple[str, str] | None:
    """The first ``(key, why)`` of a state_dict-like mapping (nested mappings joined by ``.``) whose floating
    tensor holds NaN or inf or a value beyond ``max_abs`` in magnitude; ``None`` when every one is fit."""
    if not isinstance(state, dict):
        return None
    for key, value in state.items():
        if isinstance(value, dict):
            inner = weight_problem(value, max_abs)
            if inner is not None:
                return f"{key}.{inner[0]}", inner[1]
        elif isinstance(value, torch.Tensor) and (value.is_floating_point() or value.is_complex()) and value.numel():
            if not bool(torch.isfinite(value).all()):
                return str(key), "holds NaN or inf"
            peak = float(value.abs().max())
            if peak > max_abs:
                return str(key), f"holds |value| {peak!r}, beyond the bound {max_abs!r} of a trained weight"
    return None


def _is_bound_key(key: str) -> bool:
    return any(key == k or key.endswith("." + k) for k in BOUND_KEYS)


def load_weights(module: nn.Module, state: Any, path: str | Path, field: str = "state_dict",
                 error: type[ValueError] = ValueError) -> None:
    """``module.load_state_dict(state)``, ``state`` being the entry ``field`` of the checkpoint ``path``, after
    checking that

    - every floating tensor is finite and within :data:`MAX_ABS_WEIGHT` (:func:`weight_problem`), and
    - every entry derived from the action bounds (:data:`BOUND_KEYS`) equals ``module``'s own, to
      :data:`BOUND_TOLERANCE`: ``module`` was built from checked bounds (a pre-training checkpoint's
      :func:`action_bounds_problem`, the env's action spec) and a loaded entry must not widen, scale or
      shift them.

    ``error`` (``ValueError`` or a subclass) naming the file and the tensor's key otherwise, or what does not
    fit (a missing, unexpected or wrong-shaped tensor: torch's message, on one line).
    """
    where = str(path)
    if not isinstance(state, dict):
        raise error(f"{where!r}: entry {field!r} must be a dict of tensors, got {type(state).__name__}")
    problem = weight_problem(state)
    if problem is not None:
        raise error(f"{where!r}: {field}[{problem[0]!r}] {problem[1]}")
    for key, own in module.state_dict().items():
        stored = state.get(key)
        if isinstance(stored, torch.Tensor) and stored.dtype != own.dtype and (
                own.is_floating_point() or own.is_complex()):
            # load_state_dict would cast an integer (or other) tensor into the float parameter without a word
            raise error(f"{where!r}: {field}[{key!r}] has dtype {stored.dtype}, the model's is {own.dtype}")
        if not (_is_bound_key(key) and isinstance(stored, torch.Tensor) and stored.shape == own.shape):
            continue  # load_state_dict reports a missing or misshapen entry
        wrong = (stored.double() - own.double()).abs() > BOUND_TOLERANCE
        if bool(wrong.any()):
            i = int(wrong.flatten().nonzero()[0, 0])
            joint = f" (joint {ACTUATOR_NAMES[i]})" if own.numel() == len(ACTUATOR_NAMES) else ""
            raise error(f"{where!r}: {field}[{key!r}][{i}]{joint} is {float(stored.flatten()[i])!r}, the model's "
                        f"action bounds give {float(own.flatten()[i])!r}")
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, ValueError) as err:
        raise error(f"{where!r}: {field} does not fit the model: {' '.join(str(err).split())}") from err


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
    """The pre-trained :class:`DNNCPG` saved at ``path`` (by the pre-training recipe, the DDPG recipe's
    ``export_actor`` or the calibration) and the file's whole payload (format, kind, experiment, config,
    state_dict, metrics).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file (and the entry or
    tensor key) for anything else wrong: a directory or non-regular file, not a torch file or corrupt,
    another format, a Table 3.2 simple DNN-CPG, a missing or mistyped ``config`` / ``state_dict``, stored
    sizes beyond :data:`MAX_STORED_SIZE`, an invalid config, action bounds outside the actuator ranges of
    ``variant`` (``None``: every variant; :func:`action_bounds_problem`), or weights :func:`load_weights`
    refuses (non-finite or absurd, action-bound buffers ``action_center`` / ``action_half_range`` that differ
    from the stored bounds, tensors that do not fit the stored architecture).
    """
    path = Path(path)
    payload = read_weights_file(path, CHECKPOINT_FORMAT, "pre-trained DNN-CPG", "meped_rl pre-training")
    if payload.get("kind") != "DNNCPG":
        raise ValueError(
            f"{str(path)!r} holds a {payload.get('kind')!r} ({payload.get('experiment')}), not the full DNN-CPG "
            "actor core; pre-train one of the experiments exp5..exp10"
        )
    config = checkpoint_entry(payload, path, "config", dict)
    state = checkpoint_entry(payload, path, "state_dict", dict)
    check_stored_sizes(config, path, "DNN-CPG")  # before DNNCPG allocates them
    try:
        core = DNNCPG(**config)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{str(path)!r}: stored DNN-CPG config is invalid: {err}") from err
    problem = action_bounds_problem(dict(core.config), variant)
    if problem is not None:
        raise ValueError(f"{str(path)!r}: the DNN-CPG {problem}")
    load_weights(core, state, path)
    return core, payload


def load_pretrained_core(path: str | Path, variant: str | None = None) -> DNNCPG:
    """The pre-trained :class:`DNNCPG` saved at ``path``, checked as :func:`read_pretrained` says (the same
    errors)."""
    return read_pretrained(path, variant)[0]
