"""DNN-CPG actor step latency; one JSON line.

The TensorDict actor (``make_dnn_cpg_actor`` on the walk env's specs, default sizes) steps at batch 1
and 1024, without and with a lookahead of ``--horizon`` steps (Actor RNN, sec. 5.2.2); figures are the
median of repeated timed windows, µs per step. The plain core's step at the same batch sizes is the
baseline measured in the same run (``core_us``), so the wrapper's own cost reads as the difference.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from tensordict import TensorDict

from meped_rl.envs import make_env
from meped_rl.modules.actor import make_dnn_cpg_actor


def median_us(fn, iters: int, repeats: int = 5) -> float:
    for _ in range(max(3, iters // 10)):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(iters):
            fn()
        times.append((time.perf_counter() - start) / iters)
    return statistics.median(times) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    env = make_env("walk", seed=0)
    obs = env.reset().exclude("next")
    out: dict[str, float | int | str] = {"benchmark": "actor_latency", "threads": args.threads, "horizon": args.horizon}
    for horizon in (0, args.horizon):
        actor = make_dnn_cpg_actor(env, horizon=horizon)
        for batch in (1, 1024):
            td = obs.expand(batch).clone()
            td["is_init"] = torch.zeros(batch, 1, dtype=torch.bool)
            td = TensorDict(
                {**td.to_dict(), "cpg": {"z": torch.zeros(batch, actor.core.config["num_oscillators"], 2)}},
                batch_size=[batch],
            )
            with torch.no_grad():
                out[f"actor_h{horizon}_b{batch}_us"] = round(
                    median_us(lambda a=actor, t=td: a(t.clone(False)), args.iters), 1
                )
    core = make_dnn_cpg_actor(env).core
    for batch in (1, 1024):
        motion = torch.zeros(batch, core.config["motion_dim"])
        robot = torch.zeros(batch, core.config["robot_state_dim"])
        z = core.initial_state(motion)
        with torch.no_grad():
            out[f"core_b{batch}_us"] = round(median_us(lambda m=motion, r=robot, s=z: core(m, r, s), args.iters), 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
