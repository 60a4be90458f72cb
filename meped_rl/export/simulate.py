"""The simulator loop around the deployed policy, and the export-time closed-loop check.

``simulate(runner, env, steps)`` drives a MePed env (``meped_rl.envs.make_env``, one robot) with
the policy exactly as the robot would: the observation vector is assembled from the env's keys in
the artefact's layout, the command is the env's ``command``, and the CPG state is carried from
step to step (restarted when an episode ends). With ``reference`` (the eager policy), the same
observations also go through it, with its own CPG state, and the largest action difference over
the rollout is reported: the closed-loop check that ``check_closed_loop`` turns into a verdict.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from meped_rl.export.runner import PolicyRunner

Policy = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]


class ExportValidationError(RuntimeError):
    """The exported program does not reproduce the eager policy in closed loop."""


@dataclass
class SimulationResult:
    actions: Tensor  # [steps, 8] the actions applied
    rewards: Tensor  # [steps]
    episodes: int  # episodes started (1 + resets)
    max_abs_diff: float = float("nan")  # max |runner - reference| over all steps and joints
    diff_per_step: Tensor = field(default_factory=lambda: torch.empty(0))


def observation_vector(td: Any, layout: list[dict[str, Any]]) -> Tensor:
    """Concatenate the env keys named by ``layout`` into the observation vector ``[..., D]``."""
    parts = []
    for f in layout:
        x = td[f["name"]]
        if x.shape[-1] != int(f["size"]):
            raise ValueError(f"env key {f['name']!r} has size {x.shape[-1]}, the policy layout says {f['size']}")
        parts.append(x)
    return torch.cat(parts, dim=-1).to(torch.float32)


def simulate(
    runner: PolicyRunner,
    env: Any,
    steps: int,
    reference: Policy | None = None,
    reference_initial_state: Tensor | None = None,
) -> SimulationResult:
    """Run ``steps`` control steps of ``env`` under ``runner`` (see the module docstring)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    td = env.reset()
    if td.batch_size != torch.Size([1]):
        raise ValueError(f"simulate drives one robot; the env has batch size {tuple(td.batch_size)}, not (1,)")
    state = runner.initial_state(1)
    ref_state = reference_initial_state.clone() if reference_initial_state is not None else state.clone()
    actions, rewards, diffs, episodes = [], [], [], 1
    for _ in range(steps):
        obs = observation_vector(td, runner.obs_layout)
        cmd = td["command"]
        action, state = runner(obs, cmd, state)
        if reference is not None:
            with torch.no_grad():
                ref_action, ref_state = reference(obs, cmd, ref_state)
            diffs.append((action - ref_action).abs().max())
        td["action"] = action
        td = env.step(td)
        actions.append(action[0])
        rewards.append(td["next", "reward"].reshape(()))
        td = env.step_mdp(td)
        if bool(td["done"].any()):
            td = env.reset()
            state = runner.initial_state(1)
            ref_state = reference_initial_state.clone() if reference_initial_state is not None else state.clone()
            episodes += 1
    diff = torch.stack(diffs) if diffs else torch.empty(0)
    return SimulationResult(
        actions=torch.stack(actions),
        rewards=torch.stack(rewards),
        episodes=episodes,
        max_abs_diff=float(diff.max()) if diffs else float("nan"),
        diff_per_step=diff,
    )


def check_closed_loop(
    runner: PolicyRunner, env: Any, reference: Policy, steps: int = 1000, tol: float = 1e-5,
    reference_initial_state: Tensor | None = None,
) -> dict[str, Any]:
    """Closed-loop rollout of ``steps`` steps; ``ExportValidationError`` unless the runner's actions
    equal the reference's within ``tol`` at every step. Returns the figures for the metadata."""
    res = simulate(runner, env, steps, reference, reference_initial_state)
    report = {"closed_loop_steps": steps, "episodes": res.episodes, "max_abs_action_diff": res.max_abs_diff,
              "tolerance": tol, "mean_reward": float(res.rewards.mean())}  # fmt: skip
    if not res.max_abs_diff <= tol:  # also catches NaN
        first = int(torch.nonzero(~(res.diff_per_step <= tol))[0])
        raise ExportValidationError(
            f"{runner.source}: exported actions differ from the eager policy by up to {res.max_abs_diff:.3g} "
            f"(tolerance {tol:g}), first at step {first} of {steps}; the artefact was not written"
        )
    return report
