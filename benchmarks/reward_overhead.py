"""Reward overhead: env steps/s with and without the locomotion reward, and FK forward/backward times.

Prints one JSON line. For each configuration (variant, ``num_envs`` = 1, 16, 64) the same env is built
twice, with ``reward="task"`` and ``reward="locomotion"``, both step the same scripted walk, and their
rates are measured in alternating short windows, each figure the best of ``--repeats`` windows, so that
other processes on the machine bias neither side of the ratio (as ``benchmarks/env_throughput.py``).
Rates are robot-steps per second (batch size x batched steps); ``reward_cost_fraction`` is
1 − locomotion / task, the share of an env step the reward transforms take. Goal (issue 4): <= 0.10.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from meped_rl.envs import make_env
from meped_rl.gaits.drive import drive_function
from meped_rl.kinematics import get_kinematics

CONFIGS = (("simplified", 1), ("simplified", 16), ("simplified", 64), ("meped", 1))


class Stepper:
    """An env stepping a scripted walk (episodes that end are reset, as in collection)."""

    def __init__(self, reward: str, variant: str, num_envs: int):
        self.env = make_env("walk", variant, seed=0, num_envs=num_envs, reward=reward)
        t = torch.arange(1, 41) * 0.02
        self.actions = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
        self.batch = max(1, self.env.batch_size.numel())
        self.td, self.k = self.env.reset(), 0
        self.window(0.0)  # warm-up: one step

    def window(self, seconds: float) -> float:
        """Robot-steps per second over one window of ``seconds`` (at least one step)."""
        n, start = 0, time.perf_counter()
        while True:
            self.td["action"] = self.actions[self.k % len(self.actions)].expand(*self.env.batch_size, 8)
            self.td = self.env.step_and_maybe_reset(self.td)[1]
            self.k, n = self.k + 1, n + self.batch
            if time.perf_counter() - start >= seconds:
                return n / (time.perf_counter() - start)


def paired_rates(variant: str, num_envs: int, seconds: float, repeats: int) -> tuple[float, float]:
    """Best task and locomotion rates over ``repeats`` alternating windows."""
    task, loco = Stepper("task", variant, num_envs), Stepper("locomotion", variant, num_envs)
    best_task = best_loco = 0.0
    for _ in range(repeats):
        best_task = max(best_task, task.window(seconds))
        best_loco = max(best_loco, loco.window(seconds))
    return best_task, best_loco


def fk_times(batch: int, variant: str = "simplified", repeats: int = 50) -> tuple[float, float]:
    kin = get_kinematics(variant)
    q = torch.zeros(batch, 8, requires_grad=True)
    pos, quat = torch.zeros(batch, 3), torch.tensor([1.0, 0, 0, 0]).expand(batch, 4)
    with torch.no_grad():
        kin.foot_positions(q, pos, quat)
    start = time.perf_counter()
    with torch.no_grad():
        for _ in range(repeats):
            kin.foot_positions(q, pos, quat)
    fwd = (time.perf_counter() - start) / repeats
    start = time.perf_counter()
    for _ in range(repeats):
        kin.foot_positions(q, pos, quat).sum().backward()
    return fwd, (time.perf_counter() - start) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seconds", type=float, default=0.4, help="length of one measuring window")
    parser.add_argument("--repeats", type=int, default=5, help="windows per figure (the best counts)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = {"benchmark": "reward_overhead", "device": "cpu", "threads": 1, "window_s": args.seconds,
           "repeats": args.repeats}
    for variant, num_envs in CONFIGS:
        base, loco = paired_rates(variant, num_envs, args.seconds, args.repeats)
        tag = f"{variant}_n{num_envs}"
        out[f"{tag}_steps_per_s_task"] = round(base, 1)
        out[f"{tag}_steps_per_s_locomotion"] = round(loco, 1)
        out[f"{tag}_reward_cost_fraction"] = round(1.0 - loco / base, 3)
    for batch in (1, 1024):
        fwd, fwd_bwd = fk_times(batch)
        out[f"fk_forward_ms_b{batch}"] = round(1e3 * fwd, 3)
        out[f"fk_forward_backward_ms_b{batch}"] = round(1e3 * fwd_bwd, 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
