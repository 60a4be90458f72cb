"""How much cheaper can a drive-function trot walk at the same speed? Open-loop variants of the library's trot
against the trot itself, in MuJoCo.

The calibrated DNN-CPG reproduces the gait library's trot (its cost of transport is 0.97-0.99x the library's at
0.2 m/s, docs/RESULTS.md "Gait transition and efficient gait"), so the gait family bounds what re-training on
cheaper gaits could buy. Each variant changes one schedule position of the trot (``SCHEDULES["trot"]``) by a knee
lift scale, a period scale (the hip amplitude scaled with it, capped at 0.7 rad, so the stride keeps the speed)
and a duty factor; it walks open loop (batched env, simplified model, ``--episodes`` robots from the training seed
``--seed``, 6 s, the first 1.5 s left out) on flat and rough ground. The reference is the unchanged trot at
positions 0.5-1.0 in steps of 1/16, measured in the same run; a variant's ratio is its COT over the reference's at
the variant's own speed, the reference's power (COT x speed) interpolated linearly between its neighbours (COT
itself falls like 1 / speed, and a straight line through it would flatter every variant between two points).

    .venv/bin/python benchmarks/gait_energy.py

Prints one JSON line: per task the lowest ratio with its variant and speed among the fall-free variants at
0.1-0.2 m/s, how many of them reach <= 0.85, and the lowest ratio per knee-lift scale.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import numpy as np
import torch

from meped_rl.envs import CONTROL_TIMESTEP, make_env
from meped_rl.gaits.dataset import gait_schedule
from meped_rl.gaits.drive import TROT_OFFSETS, drive_function
from meped_rl.gaits.library import SCHEDULES
from meped_rl.training.evaluation import episode_metrics

REFERENCE = [0.5 + k / 16 for k in range(9)]
POSITIONS = (0.625, 0.6875, 0.75, 0.8125, 0.875)
KNEE_SCALES = (0.4, 0.6, 0.8, 1.0)
PERIOD_SCALES = (0.8, 1.0, 1.25)
DUTY_FACTORS = (0.5, 0.6)
SECONDS, WARMUP = 6.0, 1.5


def targets(position: float, knee: float, period: float, duty: float, steps: int) -> torch.Tensor:
    """Joint targets ``[steps, 8]`` of the trot at ``position`` with the variant's scales."""
    g = gait_schedule([position], **SCHEDULES["trot"])
    t_cycle = float(g.t_stance + g.t_swing) * period
    t = torch.arange(1, steps + 1, dtype=torch.float64) * CONTROL_TIMESTEP
    return drive_function(t, t_cycle * duty, t_cycle * (1 - duty), min(float(g.theta_hip) * period, 0.7),
                          float(g.theta_knee) * knee, phase_offsets=TROT_OFFSETS)


def measure(task: str, gaits: list[tuple[float, float, float, float]], episodes: int, seed: int) -> list[dict]:
    """Speed, COT and falls of each gait, ``episodes`` robots each, one batched env."""
    steps = int(round(SECONDS / CONTROL_TIMESTEP))
    plan = torch.stack([targets(*g, steps) for g in gaits]).float().repeat_interleave(episodes, 0)
    env = make_env(task, "simplified", seed=seed, num_envs=plan.shape[0], time_limit=SECONDS, reward="locomotion",
                   command={"fixed": (0.1, 0.0)})
    step = [0]

    def policy(td):
        td["action"] = plan[:, min(step[0], steps - 1)]
        step[0] += 1
        return td

    with torch.no_grad():
        td = env.rollout(steps, policy, break_when_any_done=False)
    env.close()
    m = episode_metrics(td, "simplified", WARMUP)
    rows = []
    for i, (position, knee, period, duty) in enumerate(gaits):
        part = slice(i * episodes, (i + 1) * episodes)
        rows.append({"position": position, "knee": knee, "period": period, "duty": duty,
                     "speed": float(m["forward_speed"][part].mean()), "cot": float(m["cot"][part].mean()),
                     "falls": int(m["fell"][part].sum())})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--seed", type=int, default=5000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    start = time.perf_counter()
    reference = [(p, 1.0, 1.0, 0.5) for p in REFERENCE]
    variants = [g for g in itertools.product(POSITIONS, KNEE_SCALES, PERIOD_SCALES, DUTY_FACTORS)
                if g[1:] != (1.0, 1.0, 0.5)]
    out = {}
    for task in ("walk", "rough"):
        rows = measure(task, reference + variants, args.episodes, args.seed)
        ref = sorted(rows[:len(reference)], key=lambda r: r["speed"])
        ref_v, ref_cot = np.array([r["speed"] for r in ref]), np.array([r["cot"] for r in ref])
        band = []
        for r in rows[len(reference):]:
            if r["falls"] == 0 and 0.1 <= r["speed"] <= 0.2 and ref_v[0] <= r["speed"] <= ref_v[-1]:
                ref_at = float(np.interp(r["speed"], ref_v, ref_cot * ref_v)) / r["speed"]
                band.append({**r, "ratio": r["cot"] / ref_at})
        best = min(band, key=lambda r: r["ratio"])
        out[task] = {
            "reference": [{"speed": round(v, 4), "cot": round(c, 2)} for v, c in zip(ref_v, ref_cot, strict=True)],
            "variants_in_band": len(band), "at_or_below_0.85": sum(r["ratio"] <= 0.85 for r in band),
            "best": {k: round(v, 4) if isinstance(v, float) else v for k, v in best.items()},
            "best_ratio_per_knee_scale": {str(k): round(min((r["ratio"] for r in band if r["knee"] == k),
                                                             default=float("nan")), 3) for k in KNEE_SCALES},
            "falls": sum(r["falls"] for r in rows)}
    print(json.dumps({"benchmark": "gait_energy", "episodes": args.episodes, "seed": args.seed, "tasks": out,
                      "seconds": round(time.perf_counter() - start, 1)}))


if __name__ == "__main__":
    main()
