"""Reward overhead: the locomotion reward's time per step ÷ the env's step time, measured in the same run.

Prints one JSON line. For ``num_envs`` = 1, 16 and 64 (simplified model) an env without the reward
(``reward="task"``) steps a scripted walk; its batched step time is the baseline. The reward transform
(:class:`meped_rl.rewards.LocomotionReward`, everything it does in a step: reading the keys, the compiled
step, writing terms, diagnostics and state) then runs over transitions recorded from that env, in
alternating short windows with the env so that other processes on the machine bias neither side; each
figure is the best of ``--repeats`` windows. Three reward configurations:

- ``compiled``: the default (``torch.compile``), next support line from the other diagonal's feet;
- ``compiled_lookahead``: the same with an 8-step ``("cpg", "lookahead")`` (the DDPG recipe's default),
  the next line through the pytorch-kinematics FK;
- ``eager``: ``compile=False``, the same torch functions op by op (what compiling saves).

``*_fraction`` = reward time ÷ env step time; target: <= 0.10 at 16 robots. Also the FK
(forward and forward + backward) times of one batch.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from meped_rl.envs import make_env
from meped_rl.gaits.drive import drive_function
from meped_rl.kinematics import get_kinematics
from meped_rl.rewards import LocomotionReward, RewardOptions
from meped_rl.rewards.transforms import LOOKAHEAD_KEY

ROBOTS = (1, 16, 64)
HORIZON = 8


def time_window(step, seconds: float) -> float:
    """Seconds per call of ``step`` over one window of ``seconds`` (at least one call)."""
    n, start = 0, time.perf_counter()
    while True:
        step()
        n += 1
        if time.perf_counter() - start >= seconds:
            return (time.perf_counter() - start) / n


class Stepper:
    """An env without the reward stepping a scripted walk (episodes that end are reset, as in collection)."""

    def __init__(self, num_envs: int):
        self.env = make_env("walk", "simplified", seed=0, num_envs=num_envs, reward="task")
        t = torch.arange(1, 41) * 0.02
        self.actions = drive_function(t.double(), 0.6, 0.2, 0.35, 0.6).float()
        self.td, self.k = self.env.reset(), 0

    def step(self) -> tuple:
        self.td["action"] = self.actions[self.k % len(self.actions)].expand(*self.env.batch_size, 8)
        self.k += 1
        step, self.td = self.env.step_and_maybe_reset(self.td)
        return step

    def window(self, seconds: float) -> float:
        """Seconds per batched env step over one window of ``seconds`` (at least one step)."""
        return time_window(self.step, seconds)


class RewardRunner:
    """The reward transform over transitions recorded from ``stepper``'s env, state carried by the tds."""

    def __init__(self, stepper: Stepper, compile: bool, lookahead: bool, count: int = 40):
        self.transform = LocomotionReward({"stability": 10.0, "energy": 0.01, "mean_velocity": 4.0}, "simplified",
                                          RewardOptions(compile=compile))
        self.pairs = []
        for _ in range(count):
            step = stepper.step()
            inp, nxt = step.exclude("next"), step["next"]
            if lookahead:
                inp[LOOKAHEAD_KEY] = nxt["joint_pos"][:, None, :].expand(-1, HORIZON, 8).clone()
            self.pairs.append((inp, nxt))
        self.state = self.transform._reset(None, stepper.env.reset())
        self.k = 0
        self.window(0.0)  # compiles (when compiled) outside the windows

    def step(self) -> None:
        inp, nxt = self.pairs[self.k % len(self.pairs)]
        self.k += 1
        inp = inp.clone(False).update(self.state.select("reward_state", "mean_velocity"))
        self.state = self.transform._step(inp, nxt.clone(False))

    def window(self, seconds: float) -> float:
        """Seconds per reward step over one window of ``seconds`` (at least one step)."""
        return time_window(self.step, seconds)


def fk_times(batch: int, repeats: int = 50) -> tuple[float, float]:
    kin = get_kinematics("simplified")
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
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=0.3, help="length of one measuring window")
    parser.add_argument("--repeats", type=int, default=5, help="windows per figure (the best counts)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = {"benchmark": "reward_overhead", "device": "cpu", "threads": 1, "window_s": args.seconds,
           "repeats": args.repeats, "variant": "simplified"}
    configs = {"compiled": (True, False), "compiled_lookahead": (True, True), "eager": (False, False)}
    for n in ROBOTS:
        stepper = Stepper(n)
        runners = {name: RewardRunner(stepper, *flags) for name, flags in configs.items()}
        env_best = float("inf")
        best = dict.fromkeys(configs, float("inf"))
        for _ in range(args.repeats):
            env_best = min(env_best, stepper.window(args.seconds))
            for name, runner in runners.items():
                best[name] = min(best[name], runner.window(args.seconds))
        out[f"n{n}_env_step_ms"] = round(1e3 * env_best, 4)
        for name in configs:
            out[f"n{n}_reward_{name}_ms"] = round(1e3 * best[name], 4)
            out[f"n{n}_reward_{name}_fraction"] = round(best[name] / env_best, 4)
    for batch in (1, 1024):
        fwd, fwd_bwd = fk_times(batch)
        out[f"fk_forward_ms_b{batch}"] = round(1e3 * fwd, 3)
        out[f"fk_forward_backward_ms_b{batch}"] = round(1e3 * fwd_bwd, 3)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
