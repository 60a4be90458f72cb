"""The DDPG / TD3 critic against measured returns, and its push on the actor's speed and turning.

For a ``recipes/train_ddpg.py`` run and copies of its checkpoint's ``state.pt`` taken during the run (the
weights after iteration k; the final checkpoint's replay buffer holds every frame, in the order collected),
on the transitions collected in iteration k:

- ``q_mean`` (each critic), ``q_min_mean`` and ``return_mean``: the critic's Q(s, a) against the measured
  discounted return G_t = sum_j gamma^j r_{t+j} of the same transitions (exact at a fall; each 200-step
  episode is cut by the time limit, so only steps t < T - 100 are used: the missing tail is at most
  ``tail_bound`` = gamma^100 x mean G); ``overestimation`` = mean(min_i Q_i) - mean G;
- ``yaw_push`` / ``speed_push``: dQ_1(s, pi(s))/dc through the actor only, c the yaw-rate or forward-speed
  element of the command the actor reads (central differences of 0.05 rad/s, 0.01 m/s): the direction in
  which the actor loss moves the actor's response to the command. ``*_straight`` is over states commanded
  |yaw rate| < 0.05 rad/s, ``*_slow`` over v_forward < 0.08 m/s.

Prints one JSON line: the run and one row per state file.

    .venv/bin/python benchmarks/ddpg_critic_diagnostics.py outputs/<run>/ddpg outputs/<run>/states/*.pt
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from meped_rl.training.config import validate
from meped_rl.training.ddpg import (
    SCHEMA,
    add_policy_transforms,
    frames_per_batch,
    make_actor,
    make_base_env,
    make_ddpg_critic,
    make_loss,
    transition_tensors,
)


def discounted_returns(reward: torch.Tensor, terminated: torch.Tensor, gamma: float) -> torch.Tensor:
    """G_t of each row of ``reward`` ``(E, T)`` (one episode segment a row), 0 after a termination and past T."""
    g = torch.zeros_like(reward)
    nxt = torch.zeros(reward.shape[0])
    for t in reversed(range(reward.shape[1])):
        nxt = reward[:, t] + gamma * (1 - terminated[:, t]) * nxt
        g[:, t] = nxt
    return g


def diagnose(run: Path, states: list[Path]) -> list[dict[str, Any]]:
    """One row of figures (module docstring) per state file of ``run`` (``outputs/<run>/ddpg``)."""
    torch.set_num_threads(1)
    final = torch.load(run / "checkpoint" / "state.pt", weights_only=True)
    cfg = validate(final["config"], SCHEMA)
    cols = torch.load(run / "checkpoint" / "replay.pt", weights_only=True, mmap=True)["columns"]
    fpb, steps, gamma = frames_per_batch(cfg), cfg.env.episode_steps, cfg.optim.gamma
    env = make_base_env(cfg.env, cfg.seed, num_envs=1)
    actor = make_actor(cfg.actor, env)
    add_policy_transforms(env, actor, cfg.critic.history)
    critic = make_ddpg_critic(cfg.critic, env)
    loss, _ = make_loss(cfg.optim, actor, critic)

    def q_of(state: torch.Tensor, history: torch.Tensor | None, action: torch.Tensor) -> torch.Tensor:
        return critic.core(state, history, action) if history is not None else critic.core(state, action)

    rows = []
    for path in states:
        payload = torch.load(path, weights_only=True)
        loss.load_state_dict(payload["modules"]["loss"])
        k = payload["counters"]["iteration"]
        td = TensorDict(batch_size=[fpb])
        for name, t in cols.items():
            td.set(tuple(name.split("/")), t[(k - 1) * fpb:k * fpb].clone())
        obs, _, (state, history), _, action, reward, terminated = transition_tensors(actor, critic, td)
        with torch.no_grad():
            q = q_of(state, history, action)
        g = discounted_returns(reward.reshape(-1, steps), terminated.reshape(-1, steps).float(), gamma)
        keep = (torch.arange(steps) < steps - 100).expand_as(g).reshape(-1)
        qk, gk = q[keep], g.reshape(-1)[keep]
        motion = obs[0]
        pushes = {}
        with torch.no_grad():
            for name, index, eps in (("speed", 0, 0.01), ("yaw", 1, 0.05)):
                up, down = motion.clone(), motion.clone()
                up[:, index] += eps
                down[:, index] -= eps
                pushes[name] = (actor.core(up, *obs[1:])[0] - actor.core(down, *obs[1:])[0]) / (2 * eps)
            policy_action = actor.core(*obs)[0]
        policy_action.requires_grad_(True)
        dq_da, = torch.autograd.grad(q_of(state, history, policy_action)[:, 0].sum(), policy_action)
        yaw, speed = (dq_da * pushes["yaw"]).sum(-1), (dq_da * pushes["speed"]).sum(-1)
        straight, slow = motion[:, 1].abs() < 0.05, motion[:, 0] < 0.08
        rows.append({
            "state": path.name, "iteration": k, "q_mean": [float(x) for x in qk.mean(0)],
            "q_min_mean": float(qk.min(-1).values.mean()), "return_mean": float(gk.mean()),
            "overestimation": float(qk.min(-1).values.mean() - gk.mean()),
            "tail_bound": float(gamma ** 100 * gk.abs().mean()),
            "yaw_push": float(yaw.mean()), "yaw_push_straight": float(yaw[straight].mean()),
            "speed_push": float(speed.mean()), "speed_push_slow": float(speed[slow].mean()),
            "speed_push_slow_positive": float((speed[slow] > 0).float().mean()),
            "transitions": int(keep.sum()), "straight": int(straight.sum()), "slow": int(slow.sum()),
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="outputs/<run>/ddpg of a finished run (its checkpoint holds the replay)")
    parser.add_argument("states", nargs="+", help="state.pt copies taken during the run, in order")
    args = parser.parse_args(argv)
    print(json.dumps({"run": args.run, "rows": diagnose(Path(args.run), [Path(p) for p in args.states])}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
