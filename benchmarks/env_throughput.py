"""Env throughput against the raw MuJoCo ceiling of the same model (issue: the MePed in MuJoCo).

Prints one JSON line: raw ``mj_step``/s, the ceiling (that rate / substeps per control step), and env
steps/s (robot-steps: batch size x batched steps) for 1 env (TorchRL's DMControlWrapper), for
``num_envs`` = 4, 16 and 64 in one process (MePedBatchEnv), and for 2 worker processes (ParallelEnv of
two MePedBatchEnv of 16), each also as a ratio to the ceiling.

The raw rate is measured on the same model in the same state as the envs (a standing robot after an
episode reset), and every figure is the best of ``--repeats`` short windows, so that other processes on
the machine bias neither side of the ratio.
"""

from __future__ import annotations

import argparse
import functools
import json
import time

import mujoco
import torch
from torchrl.envs import DoubleToFloat, InitTracker, ParallelEnv, StepCounter, TransformedEnv

from meped_rl.assets import load_model
from meped_rl.envs import CONTROL_TIMESTEP, MePedBatchEnv, load, make_env


def best_rate(run, repeats: int) -> float:
    """Highest of ``repeats`` measurements of ``run() -> (count, seconds)``."""
    return max(count / seconds for count, seconds in (run() for _ in range(repeats)))


def raw_mj_step_rate(variant: str, seconds: float, repeats: int) -> float:
    env = load("walk", variant, random=0)
    env.reset()
    model, data = env.physics.model.ptr, env.physics.data.ptr
    state = mujoco.MjData(model)
    mujoco.mj_copyData(state, model, data)

    def run() -> tuple[int, float]:
        mujoco.mj_copyData(data, model, state)
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / repeats:
            mujoco.mj_step(model, data, 100)
            n += 100
        return n, time.perf_counter() - start

    return best_rate(run, repeats)


def env_rate(env, seconds: float, repeats: int) -> float:
    """Robot-steps per second holding the zero pose (episodes that end are reset as in collection)."""
    td = env.reset()
    batch = max(1, td.batch_size.numel())
    action = torch.zeros(env.action_spec.shape)
    for _ in range(5):
        td = env.step_and_maybe_reset(td.set("action", action))[1]

    def run() -> tuple[int, float]:
        nonlocal td
        n, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds / repeats:
            td = env.step_and_maybe_reset(td.set("action", action))[1]
            n += batch
        return n, time.perf_counter() - start

    return best_rate(run, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--variant", default="simplified")
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per figure")
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.variant)
    substeps = round(CONTROL_TIMESTEP / model.opt.timestep)
    raw = raw_mj_step_rate(args.variant, args.seconds, args.repeats)
    ceiling = raw / substeps
    out = {"benchmark": "env_throughput", "variant": args.variant, "substeps": substeps,
           "raw_mj_step_per_s": round(raw), "ceiling_env_steps_per_s": round(ceiling)}
    rate = env_rate(make_env("walk", args.variant, seed=0), args.seconds, args.repeats)
    out["env_steps_per_s_1"] = round(rate)
    out["ratio_1"] = round(rate / ceiling, 3)
    for n in (4, 16, 64):
        rate = env_rate(make_env("walk", args.variant, seed=0, num_envs=n), args.seconds, args.repeats)
        out[f"env_steps_per_s_{n}"] = round(rate)
        out[f"ratio_{n}"] = round(rate / ceiling, 3)
    parallel = ParallelEnv(2, functools.partial(MePedBatchEnv, variant=args.variant, num_envs=16),
                           mp_start_method="fork")
    env = TransformedEnv(parallel, DoubleToFloat())
    env.append_transform(InitTracker())
    env.append_transform(StepCounter())
    try:
        rate = env_rate(env, args.seconds, args.repeats)
    finally:
        parallel.close()
    out["env_steps_per_s_2workers_x16"] = round(rate)
    out["ratio_2workers_x16"] = round(rate / ceiling, 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
