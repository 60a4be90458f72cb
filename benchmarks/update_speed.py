"""DDPG gradient updates/s of the default recipe config, of the unfused and the fused update.

The default ``recipes/configs/train_ddpg.yaml`` (DNN-CPG actor, recurrent critic with its K = 8 action
history, target networks, behaviour cloning, batch 256), on a replay buffer filled by a rollout of the
actor in the default env, one torch thread. Each mode runs in its own process, one after the other in
this run, and times what the recipe's update phase does per update: sample, ``update``, ``SoftUpdate``.

- ``baseline``: the unfused update (``--baseline``, default ``/tmp/meped_baseline``, a checkout of the commit
  before the fused update: ``DDPGLoss`` forward, two backward passes), skipped if absent;
- ``eager``: the fused update (``optim.compile=false``);
- ``compiled``: the fused update with ``torch.compile`` of its losses (``optim.compile=true``); its
  compile time (the first updates) is reported apart.

Prints one JSON line: updates/s of each by the wall clock and by the process's CPU time (the steadier
figure on a loaded machine: the modes run one after the other, so a change in load between them moves
the wall-clock ratios), the ratios to the baseline (and compiled / eager, the one ratio available
without the baseline checkout), the compile time and the load average.

And the update's arithmetic floor: its floating-point operations (``torch.utils.flop_counter``: the matrix
products of the forward and backward passes, of an actor update), the rate of one thread's matrix product
at the update's most frequent shape (the GRU's recurrent step, 256 x 64 by 64 x 192), and the updates/s that
rate allows if the update did nothing but its matrix products (``floor_updates_per_s``).

    .venv/bin/python benchmarks/update_speed.py                 # ~2 min on 2 cores
    .venv/bin/python benchmarks/update_speed.py --updates 100 --critic-only
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def measure(root: Path, mode: str, updates: int, warmup: int, train_actor: bool) -> dict[str, float]:
    """updates/s of ``mode`` with the package under ``root`` (run in a fresh process)."""
    import torch

    from meped_rl.training.config import load_config
    from meped_rl.training.ddpg import (
        SCHEMA,
        BehaviourCloning,
        add_policy_transforms,
        make_actor,
        make_base_env,
        make_ddpg_critic,
        make_loss,
        make_optimizers,
        make_replay_buffer,
        update,
    )

    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = load_config(root / "recipes" / "configs" / "train_ddpg.yaml", SCHEMA, ["actor.init=scratch"])
    env = make_base_env(cfg.env, cfg.seed)
    actor = make_actor(cfg.actor, env)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    behaviour_cloning = BehaviourCloning(actor, cfg.optim.bc_weight)
    loss, target_updater = make_loss(cfg.optim, actor, critic)
    optimizers = make_optimizers(cfg.optim, loss)
    replay = make_replay_buffer(cfg.replay_buffer, cfg.optim.batch_size)
    with torch.no_grad():
        replay.extend(env.rollout(100, actor, break_when_any_done=False).reshape(-1))
    kwargs = {"compile": mode == "compiled"} if "compile" in inspect.signature(update).parameters else {}
    if mode not in ("baseline", "flops") and not kwargs:
        raise RuntimeError(f"{root} has no update(compile=...): not the fused update")

    def one() -> None:
        update(loss, replay.sample(), optimizers, cfg.optim.max_grad_norm, train_actor, behaviour_cloning, **kwargs)
        target_updater.step()

    if mode == "flops":
        from torch.utils.flop_counter import FlopCounterMode

        counter = FlopCounterMode(display=False)
        with counter:
            one()
        return {"flops": float(counter.get_total_flops()), "matmul_flops_per_s": matmul_rate()}

    tick = time.perf_counter()
    for _ in range(warmup):
        one()
    warm = time.perf_counter() - tick
    tick, cpu = time.perf_counter(), time.process_time()
    for _ in range(updates):
        one()
    return {"updates_per_s": updates / (time.perf_counter() - tick),
            "updates_per_cpu_s": updates / (time.process_time() - cpu), "warmup_s": warm}


def matmul_rate(shape: tuple[int, int, int] = (256, 64, 192), seconds: float = 1.0) -> float:
    """Floating-point operations per second of one thread's ``(m, k) @ (k, n)`` float32 product."""
    import torch

    m, k, n = shape
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(20):
        a @ b
    count, tick = 0, time.perf_counter()
    while time.perf_counter() - tick < seconds:
        for _ in range(50):
            a @ b
        count += 50
    return 2.0 * m * k * n * count / (time.perf_counter() - tick)


def run_mode(root: Path, mode: str, args: argparse.Namespace) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--worker", mode, "--root", str(root), "--updates", str(args.updates),
           "--warmup", str(args.warmup)] + (["--critic-only"] if args.critic_only else [])
    env = {**os.environ, "PYTHONPATH": str(root)}
    out = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, check=False)
    if out.returncode:
        raise RuntimeError(f"{mode} run failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default="/tmp/meped_baseline", help="checkout of the code before the change")
    parser.add_argument("--updates", type=int, default=300, help="timed updates per mode")
    parser.add_argument("--warmup", type=int, default=10, help="untimed first updates (compilation)")
    parser.add_argument("--critic-only", action="store_true", help="critic-only updates (critic warm-up phase)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--root", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        print(json.dumps(measure(Path(args.root), args.worker, args.updates, args.warmup, not args.critic_only)))
        return 0
    load_start = os.getloadavg()[0]
    baseline = Path(args.baseline)
    result: dict[str, object] = {"config": "recipes/configs/train_ddpg.yaml", "batch_size": 256, "torch_threads": 1,
                                 "train_actor": not args.critic_only, "updates": args.updates}
    runs = {}
    if (baseline / "meped_rl" / "training" / "ddpg.py").exists():
        runs["baseline"] = run_mode(baseline, "baseline", args)
    runs["eager"] = run_mode(ROOT, "eager", args)
    runs["compiled"] = run_mode(ROOT, "compiled", args)
    for mode, r in runs.items():
        result[f"{mode}_updates_per_s"] = round(r["updates_per_s"], 1)
        result[f"{mode}_updates_per_cpu_s"] = round(r["updates_per_cpu_s"], 1)
    result["compile_warmup_s"] = round(runs["compiled"]["warmup_s"], 1)
    flops = run_mode(ROOT, "flops", args)
    result["gflop_per_update"] = round(flops["flops"] / 1e9, 3)
    result["matmul_gflop_per_s"] = round(flops["matmul_flops_per_s"] / 1e9, 1)
    result["floor_updates_per_s"] = round(flops["matmul_flops_per_s"] / flops["flops"], 1)
    result["compiled_over_floor"] = round(runs["compiled"]["updates_per_s"] / result["floor_updates_per_s"], 2)
    for rate in ("updates_per_s", "updates_per_cpu_s"):
        suffix = "" if rate == "updates_per_s" else "_cpu"
        result[f"compiled_over_eager{suffix}"] = round(runs["compiled"][rate] / runs["eager"][rate], 2)
        if "baseline" in runs:
            for mode in ("eager", "compiled"):
                result[f"{mode}_over_baseline{suffix}"] = round(runs[mode][rate] / runs["baseline"][rate], 2)
    result["load_average_1min"] = {"start": round(load_start, 2), "end": round(os.getloadavg()[0], 2)}
    result["cpu_count"] = os.cpu_count()
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
