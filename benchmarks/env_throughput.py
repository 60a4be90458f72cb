"""Env throughput against the raw MuJoCo ceiling of the same model.

Prints one JSON line: for each configuration the ceiling (raw ``mj_step``/s on one ``MjData`` / substeps
per control step) and env steps/s (robot-steps: batch size x batched steps) of ``make_env`` (the full TransformedEnv
as collectors step it, resets of ended episodes included) at 1, 16 and 64 robots on one thread and 64
robots on 2 threads, each also as a ratio to the one-thread ceiling (wall clock), and for one thread also
as the ratio of the rates per CPU-second of this process (``ratio_cpu_time_*``: what the env costs per
robot-step against ``mj_step``, less sensitive to what else runs); and the machine's load average before
and after (other processes share the cores: a loaded machine lowers the threaded figure most).

The raw rate is measured on the same model in the same state as the envs (a standing robot after an
episode reset), in windows alternating with the env's, and each figure is the best of ``--repeats``
windows, so that other processes on the machine bias neither side of a ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable

import mujoco
import torch

from meped_rl.assets import load_model
from meped_rl.envs import CONTROL_TIMESTEP, load, make_env

CONFIGS = ((1, 1), (16, 1), (64, 1), (64, 2))  # (robots, threads)


def raw_mj_step_window(variant: str, substeps: int) -> Callable[[float], tuple[int, float, float]]:
    """A window of raw ``mj_step`` on one ``MjData`` from the state of a standing robot after a reset."""
    env = load("walk", variant, random=0)
    env.reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    state = mujoco.MjData(model)
    mujoco.mj_copyData(state, model, data)

    def run(seconds: float) -> tuple[int, float, float]:
        mujoco.mj_copyData(data, model, state)
        n, start, cpu = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - start < seconds:
            mujoco.mj_step(model, data, substeps)  # one control step per call, as the env steps
            n += substeps
        return n, time.perf_counter() - start, time.process_time() - cpu

    return run


def env_window(env) -> Callable[[float], tuple[int, float, float]]:
    """A window of robot-steps holding the zero pose (episodes that end are reset as in collection)."""
    td = env.reset()
    batch = td.batch_size.numel()
    action = torch.zeros(env.action_spec.shape)
    for _ in range(5):
        td = env.step_and_maybe_reset(td.set("action", action))[1]

    def run(seconds: float) -> tuple[int, float, float]:
        nonlocal td
        n, start, cpu = 0, time.perf_counter(), time.process_time()
        while time.perf_counter() - start < seconds:
            td = env.step_and_maybe_reset(td.set("action", action))[1]
            n += batch
        return n, time.perf_counter() - start, time.process_time() - cpu

    return run


def best_rates(runs: list[Callable[[float], tuple[int, float, float]]], seconds: float,
               repeats: int) -> list[tuple[float, float]]:
    """Best (wall-clock, CPU-time) rate of each run over ``repeats`` rounds that alternate between them
    (windows of ``seconds``), so a change of the machine's load affects all of them alike."""
    best = [(0.0, 0.0)] * len(runs)
    for _ in range(repeats):
        for k, run in enumerate(runs):
            count, wall, cpu = run(seconds)
            best[k] = (max(best[k][0], count / wall), max(best[k][1], count / max(cpu, 1e-9)))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--variant", default="simplified")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per figure")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    substeps = round(CONTROL_TIMESTEP / load_model(args.variant).opt.timestep)
    load_before = os.getloadavg()[0]
    raw = raw_mj_step_window(args.variant, substeps)
    out = {"benchmark": "env_throughput", "variant": args.variant, "substeps": substeps, "cpus": os.cpu_count(),
           "load_avg_1min_before": round(load_before, 2)}
    for robots, threads in CONFIGS:
        env = make_env("walk", args.variant, seed=0, num_envs=robots, threads=threads)
        (raw_wall, raw_cpu), (env_wall, env_cpu) = best_rates([raw, env_window(env)], args.seconds / args.repeats,
                                                              args.repeats)
        env.close()
        ceiling = raw_wall / substeps  # env steps/s if the env cost nothing but one thread's mj_step
        name = f"{robots}x{threads}thread"
        out[f"ceiling_{name}"] = round(ceiling)
        out[f"env_steps_per_s_{name}"] = round(env_wall)
        out[f"ratio_{name}"] = round(env_wall / ceiling, 3)
        if threads == 1:  # per CPU-second of this process: what the env costs, whatever the others run
            out[f"ratio_cpu_time_{name}"] = round(env_cpu * substeps / raw_cpu, 3)
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
