"""Tables, training curves and the markdown report of a run (``outputs/<run>/report.md``)."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from meped_rl.training.evaluation import walks

COLUMNS: tuple[tuple[str, str], ...] = (
    ("policy", "policy"), ("heading_hold", "heading hold"), ("speed_loop", "speed loop"), ("task", "task"),
    ("randomization", "randomised"), ("command", "command (m/s, rad/s)"),
    ("forward_speed", "speed (m/s)"), ("speed_error", "speed error"), ("yaw_rate", "yaw rate (rad/s)"),
    ("heading_drift", "heading drift (°/m)"), ("falls", "falls"), ("cot", "COT"), ("stability", "stability M (m)"),
    ("lateral_drift", "lateral drift (m, abs)"), ("zmp_inside", "ZMP in polygon"), ("reward", "reward/step"),
    ("walks", "walks"),
)


def _fmt(key: str, value: Any) -> str:
    if key in ("speed_error", "yaw_rate_error"):
        return f"{100 * value:+.1f} %"
    if key == "command" and isinstance(value, list):
        return "[" + ", ".join(f"{v:.3g}" for v in value) + "]"
    if key == "zmp_inside":
        return f"{100 * value:.0f} %"
    if key == "walks":
        return "yes" if value else "no"
    if key in ("heading_hold", "speed_loop") and isinstance(value, bool):
        return "on" if value else "off"
    if key == "randomization" and isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 100 else f"{value:.1f}"
    return str(value)


def comparison_rows(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of the comparison table, each result dict plus its ``walks`` flag (speed within 20 %, 0 falls)."""
    return [{**r, "walks": walks(r)} for r in results]


def markdown_table(results: Sequence[dict[str, Any]]) -> str:
    """The comparison table in markdown (one row per policy x task x commanded speed)."""
    rows = comparison_rows(results)
    lines = ["| " + " | ".join(title for _, title in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(_fmt(k, r.get(k, "")) for k, _ in COLUMNS) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def text_table(results: Sequence[dict[str, Any]]) -> str:
    """The comparison table as aligned plain text (printed by the evaluation recipe)."""
    rows = [[title for _, title in COLUMNS]] + [[_fmt(k, r.get(k, "")) for k, _ in COLUMNS]
                                                 for r in comparison_rows(results)]
    widths = [max(len(row[i]) for row in rows) for i in range(len(COLUMNS))]
    return "\n".join("  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in rows) + "\n"


def read_csv_scalars(log_dir: str | Path) -> dict[str, tuple[list[float], list[float]]]:
    """Scalars a TorchRL ``CSVLogger`` wrote under ``log_dir`` (``<exp>/scalars/<name>.csv``, a ``/`` in a name
    being a sub-folder): name -> (steps, values)."""
    out: dict[str, tuple[list[float], list[float]]] = {}
    for root in sorted(Path(log_dir).rglob("scalars")):
        for path in sorted(root.rglob("*.csv")):
            steps, values = [], []
            with open(path) as f:
                for row in csv.reader(f):
                    try:
                        steps.append(float(row[0]))
                        values.append(float(row[1]))
                    except (ValueError, IndexError):
                        continue
            out[path.relative_to(root).with_suffix("").as_posix()] = (steps, values)
    return out


def plot_training_curves(log_dir: str | Path, path: str | Path, eval_log: str | Path | None = None) -> Path | None:
    """Training curves (reward and terms per step, losses, the periodic evaluations) vs env frames."""
    from meped_rl.training.plotting import pyplot, save_figure

    plt = pyplot()
    scalars = read_csv_scalars(log_dir)
    if not scalars:
        return None
    evals = []
    if eval_log is not None and Path(eval_log).is_file():
        evals = [json.loads(line) for line in Path(eval_log).read_text().splitlines() if line.strip()]
    panels = [
        ("training reward / step", ["train/reward", "train/stability", "train/energy", "train/mean_velocity",
                                    "train/velocity"]),
        ("losses", ["train/loss_value", "train/loss_actor"]),
        ("Q", ["train/q_pred", "train/q_target"]),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (title, names) in zip(axes[0], panels, strict=True):
        for name in names:
            if name in scalars:
                ax.plot(*scalars[name], label=name.split("/")[-1])
        ax.set_title(title)
        ax.set_xlabel("env frames")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    eval_panels = [("eval mean |speed error| (fraction of the command)", "speed_error"),
                   ("eval stability M (m)", "stability"), ("eval COT", "cot")]
    for ax, (title, key) in zip(axes[1], eval_panels, strict=True):
        if evals:
            ax.plot([e["frames"] for e in evals], [e[key] for e in evals], "C0o-", ms=3)
            if key == "speed_error":  # over the evaluation commands (meped_rl.training.evaluation.evaluate_commands)
                ax.axhline(0.1, color="C2", ls="--", label="10 %")
                ax.legend(fontsize=8)
        ax.set_title(title)
        ax.set_xlabel("env frames")
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def write_report(path: str | Path, *, title: str, results: Sequence[dict[str, Any]],
                 sections: Sequence[tuple[str, str]], figures: Sequence[tuple[str, str | Path]],
                 video: str | Path | None = None) -> Path:
    """``report.md``: the comparison table, free-text ``sections`` (heading, markdown), ``figures``
    (caption, path) and the video link; paths are written relative to the report."""
    path = Path(path)
    base = path.parent

    def rel(p: str | Path) -> str:
        return os.path.relpath(Path(p), base)

    lines = [f"# {title}", "", "## Scripted gait vs pre-trained vs calibrated vs fine-tuned", "",
             markdown_table(results)]
    lines.append("*speed*: base displacement along the command over the episode time; *falls*: episodes ended "
                 "by a fall; *COT*: servo energy / (m g distance), eq. 4.37; *stability M*: mean of eq. 4.29; "
                 "*ZMP in polygon*: steps with >= 3 feet down whose ZMP is inside their convex hull; *walks*: "
                 "speed within 20 % of the command and no falls.\n")
    for heading, text in sections:
        lines += [f"## {heading}", "", text.rstrip(), ""]
    if video is not None:
        lines += ["## Video", "", f"[rollout video (mp4)]({rel(video)})", ""]
    if figures:
        lines += ["## Figures", ""]
        for caption, fig in figures:
            lines += [f"**{caption}**", "", f"![{caption}]({rel(fig)})", ""]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines))
    return path
