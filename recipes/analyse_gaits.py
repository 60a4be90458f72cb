"""Gait transition and efficient gait: speed sweep, duty factor and phase pattern, COT
curves, a 20 s speed ramp and footfall diagrams, for the scripted gait controller and DNN-CPG checkpoints.

    .venv/bin/python recipes/analyse_gaits.py                                  # scripted + pretrained
    .venv/bin/python recipes/analyse_gaits.py --policies scripted --episodes 2 --seconds 4 --sweep 4

For each policy (``recipes/evaluate.py``'s: ``scripted`` the gait controller, ``pretrained`` / ``calibrated`` /
``ddpg`` checkpoints), on flat ground (``walk``) without randomisation:

1. **speed sweep**: ``--sweep`` straight commands from 0.02 m/s to the fastest straight gait of the measured
   library, ``--episodes`` episodes of ``--seconds`` each (one batched env); per command, after ``--warmup`` s
   (the window of the library's own labels, which leave out 1.5 s), the achieved speed, COT
   (``meped_rl.training.evaluation``), duty factor, phase offsets and gait class of the foot contacts
   (``meped_rl.training.gait_analysis``); the transition speed if the class changes; the COT
   against the best library gait's at the same speed (walk-only / trot-only curves, open loop);
2. **speed ramp**: 0.02 -> fastest -> 0.02 m/s over 20 s (a ``sequence`` command: 0.5 s at 0.02, a 9.5 s
   ramp up, 0.5 s at the top, a 9.5 s ramp down), ``--episodes`` episodes: falls, the gait-cycle-mean speed
   against the command, the gait class in 2 s windows against the commanded speed, a footfall diagram.

Writes outputs/<run>/gait_analysis/: analysis.json (printed as a summary) and the plots.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np
import torch

from meped_rl.envs import CONTROL_TIMESTEP
from meped_rl.envs.command import forward_speed
from meped_rl.envs.seeds import GAIT_ANALYSIS_SEED
from meped_rl.training.config import ConfigError
from meped_rl.training.console import quiet_libraries
from meped_rl.training.evaluation import episode_metrics, summarize
from meped_rl.training.gait_analysis import (
    classify_gait,
    cot_at_speed,
    duty_factors,
    library_cot_curves,
    phase_offsets,
    plot_cot_curves,
    plot_footfall,
    plot_gait_vs_speed,
    transition_speed,
)
from meped_rl.training.grid import fastest_speed, load_evaluate_config, rollout
from meped_rl.training.plotting import pyplot, save_figure

EVALUATE_CONFIG = Path(__file__).resolve().parent / "configs" / "evaluate.yaml"
RAMP_LOW = 0.02  # m/s
WINDOW = 2.0  # s, the ramp's gait-class windows


def circular_mean(offsets: np.ndarray) -> np.ndarray:
    """Mean phase fraction over the first axis of ``offsets [N, 4]`` (on the unit circle)."""
    z = np.exp(2j * np.pi * offsets).mean(axis=0)
    return np.remainder(np.angle(z) / (2 * np.pi), 1.0)


def gait_of(contact: np.ndarray) -> dict[str, Any]:
    """Duty factor (legs' mean and each), phase offsets and class of ``contact [E, T, 4]`` (E episodes)."""
    duty = duty_factors(contact)  # [E, 4]
    offsets = phase_offsets(contact, CONTROL_TIMESTEP)  # [E, 4]
    finite = np.isfinite(offsets).all(axis=1)
    mean_offsets = circular_mean(offsets[finite]) if finite.any() else np.full(4, np.nan)
    classes = classify_gait(offsets, duty)
    return {"duty_factor": float(duty.mean()), "duty_factors": duty.mean(axis=0).tolist(),
            "phase_offsets": mean_offsets.tolist(), "gait": max(set(classes), key=classes.count),
            "gait_per_episode": classes}


def speed_sweep(cfg: Any, name: str, speeds: list[float], args: argparse.Namespace,
                out: Path) -> dict[str, Any]:
    """Part 1 of the module docstring for policy ``name``."""
    commands = [(v, 0.0) for v in speeds for _ in range(args.episodes)]
    td, _ = rollout(name, cfg, "walk", args.variant, False, commands, args.seed, args.seconds)
    metrics = episode_metrics(td, args.variant, settle=args.warmup)  # after the warm-up, as the library's labels
    start = int(round(args.warmup / CONTROL_TIMESTEP))
    contact = td["next", "foot_contact"][:, start:].numpy()
    library = library_cot_curves(args.variant)
    rows = []
    for c, v in enumerate(speeds):
        part = slice(c * args.episodes, (c + 1) * args.episodes)
        summary = summarize({k: value[part] for k, value in metrics.items()})
        row = {"command": [v, 0.0], "forward_speed": summary["forward_speed"], "speed_error": summary["speed_error"],
               "falls": summary["falls"], "episodes": summary["episodes"], "cot": summary["cot"],
               **gait_of(contact[part])}
        best = [cot_at_speed(library[p], row["forward_speed"]) for p in library]
        best = [b for b in best if math.isfinite(b)]
        row["best_library_cot"] = min(best) if best else None
        row["cot_ratio"] = row["cot"] / row["best_library_cot"] if best else None
        rows.append(row)
    transition = transition_speed(speeds, [r["gait"] for r in rows])
    plot_gait_vs_speed(speeds, np.array([r["duty_factor"] for r in rows]), np.array([r["phase_offsets"] for r in rows]),
                       out / f"{name}_gait_vs_speed.png", f"{name}: duty factor and phase pattern vs command",
                       transition)
    k = int(np.argmin(np.abs(np.array(speeds) - 0.1)))
    plot_footfall(td["next", "foot_contact"][k * args.episodes].numpy(), CONTROL_TIMESTEP,
                  out / f"{name}_footfall_{speeds[k]:.3f}.png", f"{name} at {speeds[k]:.3f} m/s")
    return {"sweep": rows, "transition_speed": transition}


def speed_ramp(cfg: Any, name: str, top: float, args: argparse.Namespace,
               out: Path) -> dict[str, Any]:
    """Part 2 of the module docstring for policy ``name``."""
    sequence = [[0.5, RAMP_LOW, 0.0], [10.0, top, 0.0], [10.0, RAMP_LOW, 0.0]]
    cfg["path"]["ramp_duration"] = 9.5
    seconds = 20.0
    td, _ = rollout(name, cfg, "walk", args.variant, False, [(RAMP_LOW, 0.0)] * args.episodes, args.seed,
                             seconds, sequence=sequence)
    metrics = episode_metrics(td, args.variant)
    nxt = td["next"]
    command = nxt["command"][..., 0].double().numpy()  # [E, T]
    speed = forward_speed(nxt["base_lin_vel"].double().numpy(), nxt["base_quat"].double().numpy())
    k = int(round(1.0 / CONTROL_TIMESTEP))
    kernel = np.ones(k) / k
    smooth = np.stack([np.convolve(s, kernel, mode="same") for s in speed])
    inner = slice(k, speed.shape[1] - k)
    error = np.abs(smooth[:, inner] - command[:, inner])
    w = int(round(WINDOW / CONTROL_TIMESTEP))
    contact = nxt["foot_contact"].numpy()
    windows = []
    for s in range(0, contact.shape[1] - w + 1, w):
        g = gait_of(contact[:, s:s + w])
        windows.append({"t": (s + w / 2) * CONTROL_TIMESTEP, "command": float(command[:, s:s + w].mean()),
                        "forward_speed": float(speed[:, s:s + w].mean()), "gait": g["gait"],
                        "duty_factor": g["duty_factor"]})
    up = [x for x in windows if x["t"] <= 10.5]
    plt = pyplot()
    t = (np.arange(command.shape[1]) + 1) * CONTROL_TIMESTEP
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(t, command[0], "k--", label="command")
    for e in range(smooth.shape[0]):
        ax.plot(t, smooth[e], f"C{e}", lw=1, label=f"episode {e} (1 s mean)")
    for x in windows:
        ax.text(x["t"], 0.0, x["gait"], ha="center", fontsize=7)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("forward speed (m/s)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"{name}: 20 s speed ramp {RAMP_LOW} -> {top:.3f} -> {RAMP_LOW} m/s")
    save_figure(fig, out / f"{name}_ramp.png")
    plot_footfall(contact[0], CONTROL_TIMESTEP, out / f"{name}_ramp_footfall.png", f"{name}, speed ramp",
                  nxt["command"][0].numpy())
    return {"ramp": {"top_speed": top, "falls": int(metrics["fell"].sum()), "episodes": int(metrics["fell"].numel()),
                     "mean_abs_speed_error": float(error.mean()), "max_abs_speed_error": float(error.max()),
                     "windows": windows,
                     "transition_speed_up": transition_speed([x["command"] for x in up], [x["gait"] for x in up])}}


def main(argv: list[str] | None = None) -> int:
    quiet_libraries()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", default=["scripted", "pretrained"],
                        choices=("scripted", "pretrained", "calibrated", "ddpg"))
    parser.add_argument("--pretrained-checkpoint", default="outputs/default/pretrain/checkpoint.pt")
    parser.add_argument("--calibrated-checkpoint", default="outputs/default/calibrate/checkpoint.pt")
    parser.add_argument("--ddpg-checkpoint", default="outputs/default/ddpg/actor_best.pt")
    parser.add_argument("--variant", default="simplified", choices=("simplified", "meped"))
    parser.add_argument("--sweep", type=int, default=10, help="commanded speeds from 0.02 m/s to the fastest")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=8.0)
    parser.add_argument("--warmup", type=float, default=2.0,
                        help="s left out of the speed, COT and contact analysis")
    parser.add_argument("--no-ramp", action="store_true", help="skip the 20 s ramp")
    parser.add_argument("--seed", type=int, default=GAIT_ANALYSIS_SEED)
    parser.add_argument("--run", default="default")
    parser.add_argument("--out", default="outputs")
    args = parser.parse_args(argv)
    if args.sweep < 2 or args.episodes < 1 or not 0.0 <= args.warmup < args.seconds - 1.0:
        print("analyse_gaits: need --sweep >= 2, --episodes >= 1 and 0 <= --warmup < --seconds - 1", file=sys.stderr)
        return 2
    try:
        cfg = load_evaluate_config(EVALUATE_CONFIG, [
            f"seed={args.seed}", f"variants=[{args.variant}]", f"pretrained_checkpoint={args.pretrained_checkpoint}",
            f"calibrated_checkpoint={args.calibrated_checkpoint}", f"ddpg_checkpoint={args.ddpg_checkpoint}",
            "video.enabled=false"])
    except ConfigError as err:
        print(f"analyse_gaits: {err}", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    out = Path(args.out) / args.run / "gait_analysis"
    out.mkdir(parents=True, exist_ok=True)
    top = fastest_speed(args.variant)
    speeds = [round(float(v), 4) for v in np.linspace(RAMP_LOW, top, args.sweep)]
    library = library_cot_curves(args.variant)
    report: dict[str, Any] = {"variant": args.variant, "library_cot": library, "policies": {}}
    try:
        for name in args.policies:
            result = speed_sweep(cfg, name, speeds, args, out)
            if not args.no_ramp:
                result.update(speed_ramp(cfg, name, top, args, out))
            report["policies"][name] = result
    except (FileNotFoundError, ValueError) as err:
        print(f"analyse_gaits: {err}", file=sys.stderr)
        return 2
    plot_cot_curves(library, {n: [(r["forward_speed"], r["cot"]) for r in p["sweep"]]
                              for n, p in report["policies"].items()}, out / "cot_vs_speed.png",
                    f"COT against speed ({args.variant}, flat)")
    (out / "analysis.json").write_text(json.dumps(_clean(report), indent=1))
    for name, p in report["policies"].items():
        print(f"== {name}: transition speed {p['transition_speed']}")
        for r in p["sweep"]:
            ratio = "–" if r["cot_ratio"] is None else f"{r['cot_ratio']:.2f}"
            print(f"  v_cmd {r['command'][0]:.3f}  v {r['forward_speed']:.3f}  falls {r['falls']}/{r['episodes']}  "
                  f"COT {r['cot']:.1f} (x{ratio} best library)  beta {r['duty_factor']:.2f}  "
                  f"offsets {np.round(r['phase_offsets'], 2).tolist()}  {r['gait']}")
        if "ramp" in p:
            ramp = p["ramp"]
            print(f"  ramp to {ramp['top_speed']:.3f} m/s: falls {ramp['falls']}/{ramp['episodes']}, mean |v error| "
                  f"{ramp['mean_abs_speed_error']:.3f} m/s, gaits {[x['gait'] for x in ramp['windows']]}")
    print(f"outputs in {out}")
    return 0


def _clean(value: Any) -> Any:
    """``value`` with non-finite floats as None (strict JSON)."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


if __name__ == "__main__":
    raise SystemExit(main())
