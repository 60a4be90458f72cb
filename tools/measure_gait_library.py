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
"""

from __future__ import annotations

import argparse
import time

from meped_rl.assets import VARIANTS
from meped_rl.gaits.library import (
    default_gait_library,
    envelope_gaits,
    envelope_path,
    library_path,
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variant", choices=VARIANTS, action="append", help="default: every variant")
    parser.add_argument("--episodes", type=int, default=DEFAULT_SETTINGS["episodes"])
    parser.add_argument("--seconds", type=float, default=DEFAULT_SETTINGS["seconds"])
    parser.add_argument("--envelope", action="store_true",
                        help="measure the command envelope's finer grid of fast trots instead of the library")
    args = parser.parse_args(argv)
    settings = DEFAULT_SETTINGS | {"episodes": args.episodes, "seconds": args.seconds}
    gaits, where = (envelope_gaits(), envelope_path) if args.envelope else (default_gait_library(), library_path)
    for variant in args.variant or VARIANTS:
        start = time.perf_counter()
        path = save_gait_library(measure_library(variant, settings, gaits), where(variant), settings)
        print(f"wrote {path} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
