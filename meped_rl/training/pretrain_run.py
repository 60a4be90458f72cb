"""The pre-training job: config schema, running runs, and what it leaves on disk.

Layout under ``<out>`` (the recipe uses ``outputs/<run>/pretrain``):

- ``<name>/checkpoint.pt`` per run (:func:`meped_rl.training.pretrain.save_checkpoint`), and
  ``checkpoint.pt`` at the top, the file the DDPG recipe loads with
  :func:`~meped_rl.training.pretrain.load_pretrained_core`, for the full run :func:`selected_run`
  names (``select``; by default the experiment a single run trains, Experiment 9 with ``--all``);
- ``<name>/loss.png`` (loss curves, as Fig. 3.12/3.13) and ``<name>/trajectories.png`` (predicted
  vs ideal joint trajectories, as Fig. 3.14–3.17);
- ``metrics.json``: per run final and best MSE of trajectories, omega and mu, held-out figures for
  the full DNN-CPG, wall time (merged with an existing file, so runs can be added one at a time);
- ``logs/``: TorchRL ``CSVLogger`` scalars;
- ``comparison.md`` / ``comparison.csv`` with ``--all``: one table over every run.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from meped_rl.assets import VARIANTS
from meped_rl.gaits import gait_schedule, mu_target
from meped_rl.modules.complex import ACTIVATIONS
from meped_rl.training.config import Config, Field
from meped_rl.training.plotting import pyplot, save_figure
from meped_rl.training.pretrain import (
    EXPERIMENTS,
    RUNS,
    TABLE_3_2,
    RunResult,
    save_checkpoint,
    train_full,
    train_simple,
)

_pos_float = Field(float, gt=0.0)
_activation = Field(str, choices=tuple(ACTIVATIONS))
_widths = Field(list, item=int, low=1, min_length=1)

SCHEMA: dict[str, Any] = {
    "run": Field(str, help="output folder name: outputs/<run>/pretrain"),
    "experiment": Field(str, choices=RUNS, help="run to train when --all is not given"),
    "select": Field(
        str, choices=tuple(EXPERIMENTS), nullable=True,
        help="full run copied to checkpoint.pt for DDPG (null: the experiment run; exp9 with --all)",
    ),
    "seed": Field(int, low=0),
    "threads": Field(int, low=1, high=256),
    "log_every": Field(int, low=1),
    "progress": Field(bool),
    "figures": Field(bool),
    "simple": {
        "dt": _pos_float,
        "steps": Field(int, low=2, help="trajectory length of IDs 1-3 (Table 3.2: 500)"),
        "lr": _pos_float,
        "iterations": Field(int, low=1),
        "theta_hip": Field(float, gt=0.0, high=0.7854),
        "theta_knee": Field(float, gt=0.0, high=1.0472),
        "activation": _activation,
    },
    "full": {
        "dt": Field(float, gt=0.0, high=0.1, help="CPG step = the env's control period"),
        "window": Field(int, low=2, help="steps per gait sequence"),
        "source": Field(str, choices=("library", "schedule"),
                        help="the measured gait library (command = measured speed, yaw rate) or the eq. 3.12 schedule"),
        "library": {
            "variant": Field(str, choices=VARIANTS, help="whose measured library"),
            "patterns": Field(list, item=str, min_length=1, help="gait patterns taken (walk, trot, stand)"),
            "held_out_positions": Field(list, item=float, low=0.0, high=1.0, help="schedule positions held out"),
            "min_forward_speed": Field(float, help="m/s: gaits walking slower (backwards) are left out"),
            "max_yaw_rate": Field(float, gt=0.0, help="rad/s: gaits turning faster are left out"),
        },
        "train_points": Field(int, low=2, help="schedule points; held-out = the midpoints"),
        "theta_ref": _pos_float,
        "schedule": {
            "period": Field(list, item=float, gt=0.0, length=2),
            "duty_factor": Field(list, item=float, gt=0.0, high=0.95, length=2, help="beta, slowest -> fastest"),
            "max_joint_speed": Field(float, gt=0.0, help="servo no-load speed (rad/s) the ideal gait must respect"),
            "theta_hip": Field(list, item=float, gt=0.0, high=0.7854, length=2),
            "theta_knee": Field(list, item=float, gt=0.0, high=1.0472, length=2),
        },
        "encoder_iterations": Field(int, low=0, help="procedure 2's encoder-only phase"),
        "iterations": Field(int, low=1),
        "lr_decay": Field(float, gt=0.0, high=1.0),
        "lr_decay_every": Field(int, low=1),
        "model": {
            "num_oscillators": Field(int, low=1, high=256),
            "motion_hidden": _widths,
            "motion_embedding": Field(int, low=1),
            "robot_hidden": _widths,
            "robot_embedding": Field(int, low=1),
            "mlp_hidden": _widths,
            "activation": _activation,
            "omega_range": Field(list, item=float, gt=0.0, length=2),
            "mu_range": Field(list, item=float, gt=0.0, length=2),
        },
    },
}


def check_consistency(cfg: Config) -> None:
    """Cross-key checks the per-key schema cannot express (``ValueError`` naming the keys)."""
    m = cfg.full.model
    for key in ("omega_range", "mu_range"):
        if not m[key][0] < m[key][1]:
            raise ValueError(f"config key 'full.model.{key}': low must be < high, got {m[key]}")
    theta_ref = cfg.full.theta_ref
    if cfg.full.source == "library":  # the library's schedules (meped_rl.gaits.library.SCHEDULES) and stand
        from meped_rl.gaits.library import SCHEDULES, Gait

        unknown = set(cfg.full.library.patterns) - {"walk", "trot", "stand"}
        if unknown:
            raise ValueError(f"config key 'full.library.patterns': unknown patterns {sorted(unknown)}; "
                             "valid: stand, trot, walk")
        gaits = [SCHEDULES[p] for p in cfg.full.library.patterns if p != "stand"]
        period = [t for g in gaits for t in g["period"]]
        theta_hip = [t for g in gaits for t in g["theta_hip"]]
        if "stand" in cfg.full.library.patterns:
            stand = Gait("stand").parameters()
            period.append(stand["t_stance"] + stand["t_swing"])
        source = "the library's"
    else:
        period, theta_hip, source = list(cfg.full.schedule.period), list(cfg.full.schedule.theta_hip), "the schedule's"
    omegas = [2 * math.pi / p for p in period]
    if not (m.omega_range[0] < min(omegas) and max(omegas) < m.omega_range[1]):
        raise ValueError(
            f"config key 'full.model.omega_range' {m.omega_range} must contain {source} omega_0 "
            f"{sorted(omegas)} (periods {period} s)"
        )
    mus = [float(mu_target(torch.tensor(t), theta_ref)) for t in theta_hip]
    if theta_hip and not (m.mu_range[0] < min(mus) and max(mus) < m.mu_range[1]):
        raise ValueError(
            f"config key 'full.model.mu_range' {m.mu_range} must contain {source} mu targets "
            f"(theta_hip / full.theta_ref)^2 = {[round(x, 3) for x in sorted(mus)]} (full.theta_ref {theta_ref}, "
            f"theta_hip {theta_hip}): the bounded motion encoder could never reach them"
        )
    if cfg.full.source == "schedule":
        check_servo_speed(cfg.full.schedule)
    longest = max(period) / cfg.full.dt
    if cfg.full.window < longest:
        raise ValueError(
            f"config key 'full.window' ({cfg.full.window} steps) must cover the longest gait period "
            f"({longest:.0f} steps of full.dt)"
        )


def peak_joint_speeds(schedule: Any, points: int = 101) -> tuple[float, float]:
    """Peak hip and knee speeds (rad/s) of the ideal gait over the schedule (``full.schedule``).

    Within the swing of duration T_sw = (1 - beta) T the hip sweeps -theta_h -> +theta_h and the knee
    lifts 0 -> theta_k -> 0, each a half sine (SPEC §3), so their peak speeds are pi theta_h / T_sw and
    pi theta_k / T_sw; evaluated on ``points`` schedule positions (every parameter is linear in s).
    """
    params = gait_schedule(
        torch.linspace(0.0, 1.0, points, dtype=torch.float64), tuple(schedule.period), tuple(schedule.duty_factor),
        tuple(schedule.theta_hip), tuple(schedule.theta_knee),
    )
    hip = math.pi * params.theta_hip / params.t_swing
    knee = math.pi * params.theta_knee / params.t_swing
    return float(hip.max()), float(knee.max())


def check_servo_speed(schedule: Any) -> None:
    """``ValueError`` naming the keys if the ideal gait asks a joint to move faster than the servo can."""
    hip, knee = peak_joint_speeds(schedule)
    limit = schedule.max_joint_speed
    if max(hip, knee) > limit:
        raise ValueError(
            f"the schedule's ideal gait needs a peak hip speed of {hip:.2f} rad/s and knee speed of {knee:.2f} "
            f"rad/s, above 'full.schedule.max_joint_speed' ({limit} rad/s): shorten 'full.schedule.theta_hip' / "
            "'full.schedule.theta_knee', lengthen 'full.schedule.period', or lower the fast end of "
            "'full.schedule.duty_factor' (a longer swing)"
        )


def selected_run(cfg: Config, names: Sequence[str]) -> str | None:
    """The full run whose core becomes the top-level ``checkpoint.pt`` (DDPG's), or None.

    ``select`` if set; otherwise the experiment of a single-run job (none for a Table 3.2 run, which
    DDPG cannot load) and Experiment 9 for a job over several runs.
    """
    if cfg.select is not None:
        return cfg.select
    if len(names) == 1:
        return names[0] if names[0] in EXPERIMENTS else None
    return "exp9"


def ddpg_checkpoint_note(out: Path) -> str:
    """One line saying which file DDPG will load from ``out`` and which experiment it holds."""
    path = out / "checkpoint.pt"
    if not path.is_file():
        return f"no DDPG checkpoint in {out} (train one of {', '.join(EXPERIMENTS)})"
    try:
        experiment = torch.load(path, map_location="cpu", weights_only=True).get("experiment")
    except Exception as err:  # a corrupt file: say so instead of crashing the summary
        return f"DDPG checkpoint {path} is unreadable ({type(err).__name__})"
    return f"DDPG checkpoint: {path} ({experiment})"


def run_one(name: str, cfg: Config, ranges: torch.Tensor, out: Path, logger: Any | None) -> RunResult:
    """Train run ``name`` and write its checkpoint and figures under ``out/<name>``."""
    torch.manual_seed(cfg.seed)

    def log(key: str, value: float, step: int) -> None:
        if logger is not None:
            logger.log_scalar(key, value, step=step)

    if name in TABLE_3_2:
        result = train_simple(name, cfg, log, cfg.progress)
    else:
        result = train_full(name, cfg, ranges, log, cfg.progress)
    save_checkpoint(out / name / "checkpoint.pt", result)
    if cfg.figures:
        plot_losses(result, out / name / "loss.png")
        plot_trajectories(result, out / name / "trajectories.png")
    return result


def run_pretraining(cfg: Config, names: Sequence[str], out: Path, ranges: torch.Tensor) -> dict[str, Any]:
    """Run ``names`` in order, write ``metrics.json`` (merged), and return the metrics of these runs.

    The run named by :func:`selected_run` also becomes ``out/checkpoint.pt``, the DDPG recipe's input.
    """
    from torchrl.record.loggers.csv import CSVLogger

    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    logger = CSVLogger(exp_name="scalars", log_dir=str(out / "logs"), video_format="pt")
    metrics_path = out / "metrics.json"
    all_metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    done: dict[str, Any] = {}
    select = selected_run(cfg, names)
    for name in names:
        result = run_one(name, cfg, ranges, out, logger)
        done[name] = result.metrics
        all_metrics[name] = result.metrics
        metrics_path.write_text(json.dumps(all_metrics, indent=2))
        if name == select:
            save_checkpoint(out / "checkpoint.pt", result)
    (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    return done


def comparison_rows(metrics: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per run: the numbers the report only shows as plots."""
    rows = []
    for name, m in metrics.items():
        row = {
            "run": name,
            "network": "simple (Fig. 3.7)" if m["kind"] == "simple" else f"full (Fig. 3.8), procedure {m['procedure']}",
            "iterations": m["iterations"],
            "final_traj_nmse": m["final"]["trajectory_nmse"],
            "best_traj_nmse": m["best"]["trajectory_nmse"],
            "final_omega_rel_mse": m["final"].get("omega_rel_mse"),
            "final_mu_rel_mse": m["final"].get("mu_rel_mse"),
            "heldout_traj_nmse": m.get("heldout", {}).get("trajectory_nmse"),
            "heldout_omega_max_rel_err": m.get("heldout", {}).get("omega_max_rel_error"),
            "wall_time_s": m["wall_time_s"],
        }
        rows.append(row)
    return rows


def write_comparison(metrics: dict[str, Any], out: Path) -> str:
    """Write ``comparison.md`` and ``comparison.csv``; return the markdown table."""
    rows = comparison_rows(metrics)
    cols = list(rows[0])

    def fmt(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, float):
            return f"{v:.3g}"
        return str(v)

    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for r in rows]
    text = "\n".join(md) + "\n"
    (out / "comparison.md").write_text(text)
    csv = [",".join(cols)] + [",".join("" if r[c] is None else str(r[c]) for c in cols) for r in rows]
    (out / "comparison.csv").write_text("\n".join(csv) + "\n")
    return text


def plot_losses(result: RunResult, path: Path) -> None:
    """Training loss curves (log scale), as the report's Fig. 3.12 / 3.13."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    labels = {"trajectory": "trajectory (normalised MSE)", "omega": "omega (rel. MSE)", "mu": "mu (rel. MSE)"}
    for key, label in labels.items():
        if key in result.history:
            ax.semilogy(result.history["step"], result.history[key], label=label)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.set_title(f"{result.name}: training loss")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    save_figure(fig, path, dpi=110)


def plot_trajectories(result: RunResult, path: Path) -> None:
    """Predicted vs ideal joint trajectories, as the report's Fig. 3.14–3.17."""
    from meped_rl.assets import ACTUATOR_NAMES

    plt = pyplot()
    fig, axes = plt.subplots(4, 2, figsize=(9, 8), sharex=True)
    t = result.figure["time"].numpy()
    ideal, pred = result.figure["ideal"].numpy(), result.figure["pred"].numpy()
    for j, name in enumerate(ACTUATOR_NAMES):
        ax = axes[j // 2, j % 2]
        ax.plot(t, ideal[:, j], "k--", lw=1.2, label="ideal")
        ax.plot(t, pred[:, j], "C0", lw=1.0, label="DNN-CPG")
        ax.set_ylabel(f"{name} (rad)")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    axes[0, 0].legend(loc="upper right", fontsize=8)
    title = f"{result.name}: predicted vs ideal"
    if "gait" in result.figure:
        ts, tw, th, tk = result.figure["gait"].tolist()
        title += f" (held-out gait T_st={ts:.3f} s, T_sw={tw:.3f} s, θ_h={th:.2f}, θ_k={tk:.2f} rad)"
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path, dpi=110)
