"""The C policy against the torch core in closed loop in MuJoCo.

``compare_closed_loop(core, host, speed, steps)`` runs two rollouts of one robot, each of ``steps``
control steps on the flat ``walk`` task at a fixed forward command (``meped_rl.training.evaluation``'s
env, metrics and summary, so the figures are those of the rest of the project):

- the C policy (``HostPolicy``) drives the robot; alongside it on the same observations and commands, each
  with its own CPG state, the torch core with its motion encoder tabulated as the C export's
  (``meped_rl.export.c.table.tabulated_core``: what the C computes, up to its fixed-point arithmetic) and the
  torch core itself; the largest joint-target difference from each over the rollout is recorded;
- the torch core drives the robot.

Each rollout reports forward speed, yaw rate (base yaw change over the elapsed time), falls and COT.
``record_inputs`` gives the observations and commands of a torch rollout: the calibration set of the
fixed-point formats and the recorded inputs of the simavr run.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from meped_rl.export.c.host import HostPolicy
from meped_rl.export.simulate import observation_vector
from meped_rl.kinematics import yaw as base_yaw


def _obs_layout() -> list[dict[str, Any]]:
    from meped_rl.export.pipeline import observation_layout
    from meped_rl.modules import ROBOT_STATE_KEYS

    return observation_layout(ROBOT_STATE_KEYS)


class _TorchDriver:
    """The torch core as a rollout policy (state carried, restarted where ``is_init``)."""

    def __init__(self, core: nn.Module) -> None:
        self.core, self.state, self.layout = core.eval(), None, _obs_layout()
        self.inputs: list[tuple[np.ndarray, np.ndarray, bool]] = []

    def act(self, td: Any, command: torch.Tensor | None = None) -> torch.Tensor:
        obs = observation_vector(td, self.layout)
        cmd = td["command"].to(torch.float32) if command is None else command
        init = bool(td.get("is_init", torch.zeros(1, dtype=torch.bool)).any()) or self.state is None
        if init:
            self.state = torch.zeros(obs.shape[0], self.core.num_oscillators, 2)
        with torch.no_grad():
            action, self.state, _, _ = self.core(cmd, obs, self.state)
        self.inputs.append((obs[0].numpy().copy(), cmd[0].numpy().copy(), init))
        return action

    def __call__(self, td: Any) -> Any:
        td["action"] = self.act(td)
        return td


class _CDriver:
    """The C policy as a rollout policy, with its specification (the tabulated core) and the torch core alongside
    on the same observations."""

    def __init__(self, host: HostPolicy, core: nn.Module) -> None:
        from meped_rl.export.c.table import tabulated_core

        if host.motion_table is None:
            raise ValueError("the host policy has no motion table: load it with load_host_policy")
        self.host, self.layout = host, _obs_layout()
        self.spec, self.torch = _TorchDriver(tabulated_core(core, host.motion_table)), _TorchDriver(core)
        self.max_diff = self.max_diff_torch = 0.0

    def __call__(self, td: Any) -> Any:
        obs, cmd = observation_vector(td, self.layout), td["command"].to(torch.float32)
        if bool(td.get("is_init", torch.zeros(1, dtype=torch.bool)).any()):
            self.host.reset()
        action = torch.as_tensor(self.host.step(obs[0].numpy(), cmd[0].numpy()), dtype=torch.float32)[None]
        self.max_diff = max(self.max_diff, float((action - self.spec.act(td)).abs().max()))
        self.max_diff_torch = max(self.max_diff_torch, float((action - self.torch.act(td)).abs().max()))
        td["action"] = action
        return td


def _metrics(td: Any, variant: str) -> dict[str, float]:
    from meped_rl.envs import CONTROL_TIMESTEP
    from meped_rl.training.evaluation import episode_metrics, summarize

    s = summarize(episode_metrics(td, variant))
    yaw = torch.cat([base_yaw(td["base_quat"][0, :1].double()), base_yaw(td["next", "base_quat"][0].double())])
    turned = float(torch.diff(yaw).remainder(2 * math.pi).add(math.pi).remainder(2 * math.pi).sub(math.pi).sum())
    return {"forward_speed": s["forward_speed"], "yaw_rate": turned / (td.shape[1] * CONTROL_TIMESTEP),
            "falls": s["falls"], "cot": s["cot"], "steps": int(td.shape[1])}  # fmt: skip


def _rollout(policy: Any, speed: float, steps: int, seed: int, variant: str) -> Any:
    from meped_rl.envs import CONTROL_TIMESTEP
    from meped_rl.training.evaluation import EvalEpisodes, make_eval_env, run_episodes

    env = make_eval_env(EvalEpisodes("walk", speed, 1, steps * CONTROL_TIMESTEP, seed, variant))
    td, _ = run_episodes(env, policy, steps)
    env.close()
    return td


def record_inputs(core: nn.Module, speed: float, steps: int, seed: int = 0,
                  variant: str = "simplified") -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """(observations [N, D], commands [N, M], episode starts [N]) of a torch closed-loop rollout."""
    driver = _TorchDriver(core)
    _rollout(driver, speed, steps, seed, variant)
    obs, cmd, init = zip(*driver.inputs, strict=True)
    return np.stack(obs), np.stack(cmd), np.asarray(init)


def compare_closed_loop(core: nn.Module, host: HostPolicy, speed: float = 0.06, steps: int = 1000, seed: int = 0,
                        variant: str = "simplified") -> dict[str, Any]:  # fmt: skip
    """Both rollouts (module docstring): ``{"c": metrics, "torch": metrics, "max_joint_target_diff_rad": from the
    tabulated core, "max_joint_target_diff_torch_rad": from the torch core}``."""
    c_driver = _CDriver(host, core)
    host.reset()
    c_td = _rollout(c_driver, speed, steps, seed, variant)
    t_td = _rollout(_TorchDriver(core), speed, steps, seed, variant)
    return {"c": _metrics(c_td, variant), "torch": _metrics(t_td, variant),
            "max_joint_target_diff_rad": c_driver.max_diff,
            "max_joint_target_diff_torch_rad": c_driver.max_diff_torch}  # fmt: skip
