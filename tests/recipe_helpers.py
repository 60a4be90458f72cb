"""Helpers the recipe tests share: load a recipe script as a module, the DDPG recipe's tiny settings, a
pre-training checkpoint with forged action bounds (every loader of one must refuse it), and the comparison of an
uninterrupted training run with a stopped and resumed one."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from types import ModuleType

import torch

ROOT = Path(__file__).resolve().parents[1]

#: Overrides that make a `recipes/train_ddpg.py` run take seconds: a scratch actor, 2 robots, tiny networks.
TINY_DDPG = ["actor.init=scratch", "env.num_envs=2", "env.episode_steps=10", "optim.batch_size=8",
             "optim.utd_ratio=0.1", "optim.critic_warmup_updates=2", "critic.history=2", "critic.state_hidden=[8]",
             "critic.hidden_size=8", "critic.head_hidden=[8]", "collector.warmup_frames=20",
             "replay_buffer.size=500", "logger.eval_every=100", "logger.eval_episodes=1", "logger.eval_seconds=0.1",
             "logger.eval_speeds=[0.1]", "logger.eval_yaw_rates=[0.0]", "logger.checkpoint_every=1",
             "logger.progress=false", "optim.bc_weight=1.0", "actor.trainable=all",
             "optim.compile=false",
             # DDPG (the recipe's default is TD3): the checkpoint tests change these keys on purpose
             "critic.twin=false", "optim.policy_delay=1", "optim.target_noise=0.0"]


def load_recipe(name: str) -> ModuleType:
    """``recipes/<name>.py`` imported as a module (the recipes are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def forge_action_bounds(source: Path, dest: Path, scale: float = 1.0, shift: float = 0.0) -> Path:
    """A copy at ``dest`` of the pre-training checkpoint ``source`` whose action bounds are scaled by ``scale``
    about zero, then shifted by ``shift`` rad, consistently: the config's ``action_low`` / ``action_high`` and the
    core's ``action_center`` / ``action_half_range`` buffers agree, so only the actuator-range check can tell."""
    payload = torch.load(source, weights_only=True)
    config, state = payload["config"], payload["state_dict"]
    config["action_low"] = [scale * x + shift for x in config["action_low"]]
    config["action_high"] = [scale * x + shift for x in config["action_high"]]
    state["action_center"] = scale * state["action_center"] + shift
    state["action_half_range"] = scale * state["action_half_range"]
    torch.save(payload, dest)
    return dest


def assert_same_run(full: Path, split: Path, actors: tuple[str, ...]) -> None:
    """The training outputs ``full`` (an uninterrupted run) and ``split`` (stopped, then resumed) hold the same
    evaluation rows (wall times aside), the same ``actors`` files' tensors, and checkpoints of the same weights,
    optimiser states and replay buffer (trajectory ids aside: the collector numbers them anew on resume)."""
    def rows(out: Path) -> list[dict]:
        return [{k: v for k, v in json.loads(line).items() if k != "wall_time_s"}
                for line in (out / "eval.jsonl").read_text().splitlines()]

    assert rows(full) == rows(split)
    for name in actors:
        a = torch.load(full / name, weights_only=True)["state_dict"]
        b = torch.load(split / name, weights_only=True)["state_dict"]
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    a, b = (torch.load(out / "checkpoint" / "state.pt", weights_only=True) for out in (full, split))
    assert {k: a["counters"][k] for k in ("iteration", "frames", "updates", "best_score")} == \
        {k: b["counters"][k] for k in ("iteration", "frames", "updates", "best_score")}
    for name, state in a["modules"].items():
        assert state.keys() == b["modules"][name].keys()
        assert all(torch.equal(state[k], b["modules"][name][k]) for k in state), name
    for name, opt in a["optimizers"].items():
        for i, entry in opt["state"].items():
            for k, v in entry.items():
                assert torch.equal(torch.as_tensor(v), torch.as_tensor(b["optimizers"][name]["state"][i][k])), (name, k)
    ra, rb = (torch.load(out / "checkpoint" / "replay.pt", weights_only=True)["columns"] for out in (full, split))
    assert ra.keys() == rb.keys()
    for key in ra.keys() - {"collector/traj_ids"}:
        assert torch.equal(ra[key], rb[key]), key
