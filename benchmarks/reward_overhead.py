"""Reward overhead: env steps/s with and without the locomotion reward, and FK forward/backward times.

Prints one JSON line. Same env construction, same actions, same process; the reward's cost is the
difference. Goal (issue 4): the rewards cost <= 10 % of an env step.
"""

from __future__ import annotations

import json
import time

import torch

from meped_rl.envs import make_env
from meped_rl.gaits.drive import drive_function
from meped_rl.kinematics import get_kinematics


def steps_per_second(reward: str, variant: str, num_envs: int, steps: int) -> float:
    env = make_env("walk", variant, seed=0, num_envs=num_envs, reward=reward)
    actions = drive_function((torch.arange(1, steps + 1) * 0.02).double(), 0.6, 0.2, 0.35, 0.6).float()
    td = env.reset()
    for a in actions[:10]:  # warm-up
        td["action"] = a.expand(*env.batch_size, 8)
        td = env.step_mdp(env.step(td))
    start = time.perf_counter()
    for a in actions:
        td["action"] = a.expand(*env.batch_size, 8)
        step = env.step(td)
        td = env.step_mdp(step)
        if bool(step["next", "done"].any()):
            td = env.reset()
    return steps * num_envs / (time.perf_counter() - start)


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
    torch.set_num_threads(1)
    out = {"benchmark": "reward_overhead", "device": "cpu", "threads": 1}
    for variant, num_envs in (("simplified", 1), ("simplified", 8), ("meped", 1)):
        base = steps_per_second("task", variant, num_envs, 200)
        loco = steps_per_second("locomotion", variant, num_envs, 200)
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
