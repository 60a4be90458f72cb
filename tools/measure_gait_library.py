"""Measure the drive-function gait library in MuJoCo and write meped_rl/gaits/gait_library_<variant>.json.

Every gait of ``meped_rl.gaits.library.default_gait_library()`` runs open loop on flat ground
(the ``walk`` task, its initial joint noise seeded per episode) and is labelled with its measured
forward speed, lateral speed, yaw rate, cost of transport and falls. The JSON files are committed;
this script is their provenance, and ``tests/test_gait_library.py`` re-measures a sample of gaits and
checks they equal the committed rows.

    .venv/bin/python tools/measure_gait_library.py            # both variants, the default settings
    .venv/bin/python tools/measure_gait_library.py --variant meped --episodes 5
    .venv/bin/python tools/measure_gait_library.py --envelope  # the envelope's finer grid of fast trots:
                                                               # gait_envelope_<variant>.json
    .venv/bin/python tools/measure_gait_library.py --figure docs/command_envelope.png  # from the committed files
"""

from __future__ import annotations

import argparse
import time

from meped_rl.assets import VARIANTS
from meped_rl.gaits.library import (
    command_envelope,
    default_gait_library,
    envelope_gaits,
    envelope_path,
    library_path,
    load_gait_library,
    measure_gait,
    save_gait_library,
)

DEFAULT_SETTINGS = {"task": "walk", "episodes": 3, "seconds": 6.0, "warmup": 1.5, "seed": 0}


def measure_library(variant: str, settings: dict, gaits: list) -> list:
    rows = []
    for gait in gaits:
        m = measure_gait(gait, variant=variant, **settings)
        print(f"{variant:10s} {gait.name:28s} v {m.forward_speed:+.3f} m/s  yaw {m.yaw_rate:+.3f} rad/s  "
              f"COT {m.cot:7.1f}  falls {m.falls}", flush=True)
        rows.append(m)
    return rows


def plot_envelope(path: str) -> str:
    """The measured gaits (forward speed against yaw rate) of both variants, each variant's fastest speed at
    each yaw rate and the supported envelope (``meped_rl.envs.command.SUPPORTED_ENVELOPE``), from the
    committed files."""
    import numpy as np

    from meped_rl.envs.command import SUPPORTED_ENVELOPE
    from meped_rl.training.plotting import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(1, len(VARIANTS), figsize=(12, 5), sharey=True)
    rates = np.round(np.arange(-0.5, 0.5001, 0.05), 2)
    knots = np.asarray(SUPPORTED_ENVELOPE)
    w_env = np.concatenate([-knots[::-1, 0], knots[:, 0]])
    v_env = np.concatenate([knots[::-1, 1], knots[:, 1]])
    for ax, variant in zip(axes, VARIANTS, strict=True):
        rows = load_gait_library(variant)[0] + load_gait_library(variant, envelope_path(variant))[0]
        for pattern, marker in (("walk", "s"), ("trot", "o")):
            sel = [m for m in rows if m.gait.pattern == pattern and m.falls == 0]
            points = ax.scatter([m.yaw_rate for m in sel], [m.forward_speed for m in sel],
                                c=[m.gait.position for m in sel], cmap="viridis", vmin=0.0, vmax=1.0, s=14,
                                marker=marker, label=f"{pattern} gaits")
        cap = command_envelope(variant, tuple(float(w) for w in rates))
        ax.plot([w for w, _ in cap], [v for _, v in cap], "C3.-", label=f"fastest measured ({variant})")
        ax.plot(w_env, v_env, "k-", lw=2, label="supported envelope (both variants)")
        ax.plot([-0.5, -0.5, 0.5, 0.5], [0.0, 0.235, 0.235, 0.0], "k:", lw=1, label="the command box 0-0.235 x ±0.5")
        ax.set_xlim(-1.0, 1.0)
        ax.set_ylim(-0.11, 0.26)
        ax.set_xlabel("measured yaw rate (rad/s)")
        ax.set_title(f"{variant}: {len(rows)} gaits measured in MuJoCo (3 x 6 s each, flat)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower center")
    axes[0].set_ylabel("measured forward speed (m/s)")
    fig.colorbar(points, ax=axes[-1], label="schedule position (0 slowest, 1 fastest)")
    fig.suptitle("Command envelope: the fastest forward speed the drive-function gaits reach at each yaw rate")
    return str(save_figure(fig, path))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", choices=VARIANTS, action="append", help="default: every variant")
    parser.add_argument("--episodes", type=int, default=DEFAULT_SETTINGS["episodes"])
    parser.add_argument("--seconds", type=float, default=DEFAULT_SETTINGS["seconds"])
    parser.add_argument("--envelope", action="store_true",
                        help="measure the command envelope's finer grid of fast trots instead of the library")
    parser.add_argument("--figure", help="write the envelope figure from the committed files to this path and stop")
    args = parser.parse_args(argv)
    if args.figure:
        print(f"wrote {plot_envelope(args.figure)}")
        return 0
    settings = DEFAULT_SETTINGS | {"episodes": args.episodes, "seconds": args.seconds}
    gaits, where = (envelope_gaits(), envelope_path) if args.envelope else (default_gait_library(), library_path)
    for variant in args.variant or VARIANTS:
        start = time.perf_counter()
        path = save_gait_library(measure_library(variant, settings, gaits), where(variant), settings)
        print(f"wrote {path} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
