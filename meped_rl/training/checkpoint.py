"""DDPG training checkpoints: everything needed to resume, in safe formats.

A checkpoint is a directory::

    <dir>/state.pt      torch.save of plain containers of tensors/numbers/strings, read back with
                        torch.load(weights_only=True): format tag, config, module state_dicts (loss
                        module = actor, critic and both targets; exploration noise), optimiser
                        state_dicts, counters, RNG states (torch, Python, each env task's)
    <dir>/replay/       the replay buffer (``ReplayBuffer.dumps``: memory-mapped tensors + JSON)

It is written to ``<dir>.tmp`` and renamed over ``<dir>`` only when complete, so a crash (or a NaN
stop) never leaves a half-written checkpoint in place of the last good one.

Env RNG states are those of each dm-control task (``task.random``) of a single-process env; with
TorchRL's multi-process collector the envs live in other processes, their states are not captured
and a resumed run re-seeds them (``seed + iteration``): it continues correctly but not bit-for-bit.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase, TransformedEnv

FORMAT = "meped_rl.ddpg/1"
_UNSAFE_REPLAY_FILES = ("prefetch.pkl", "transform.t")  # pickled extras ReplayBuffer.loads would read


class CheckpointError(ValueError):
    """A missing, corrupt or foreign checkpoint (the message says which and why)."""


# ---- RNG states as weights_only-loadable values ------------------------------------------------------
def _np_state_to_dict(state: tuple) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = state
    return {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _np_state_from_dict(d: dict[str, Any]) -> tuple:
    return d["name"], d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached_gaussian"]


def _task_randoms(env: EnvBase) -> list[np.random.RandomState]:
    """The RandomState of each dm-control task inside a MePed (or any DMControlWrapper) env."""
    from meped_rl.envs import MePedBatchEnv

    base = env.base_env if isinstance(env, TransformedEnv) else env
    if isinstance(base, MePedBatchEnv):
        return [e.task.random for e in base.envs]
    dm_env = getattr(base, "_env", None)
    task = getattr(dm_env, "task", None)
    if task is None:
        raise TypeError(f"cannot find the dm-control task RNG of a {type(base).__name__}")
    return [task.random]


def capture_rng(env: EnvBase | None = None) -> dict[str, Any]:
    """torch, Python and (given ``env``) every env task's RNG state (nothing here draws from numpy's global one)."""
    version, internal, gauss = random.getstate()
    out: dict[str, Any] = {
        "torch": torch.get_rng_state(),
        "python": {"version": version, "state": list(internal), "gauss": gauss},
    }
    if env is not None:
        out["env"] = [_np_state_to_dict(r.get_state()) for r in _task_randoms(env)]
    return out


def restore_rng(state: dict[str, Any], env: EnvBase | None = None) -> None:
    """Inverse of :func:`capture_rng`."""
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    if env is not None and "env" in state:
        randoms = _task_randoms(env)
        if len(randoms) != len(state["env"]):
            raise CheckpointError(f"checkpoint holds {len(state['env'])} env RNG states, the env has {len(randoms)}")
        for r, s in zip(randoms, state["env"], strict=True):
            r.set_state(_np_state_from_dict(s))


# ---- save / load -------------------------------------------------------------------------------------
def save_checkpoint(path: str | Path, *, config: dict[str, Any], modules: dict[str, torch.nn.Module],
                    optimizers: dict[str, torch.optim.Optimizer], replay_buffer: ReplayBuffer | None,
                    counters: dict[str, int | float], rng: dict[str, Any]) -> Path:
    """Write the checkpoint directory ``path`` atomically (see the module docstring)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    payload = {
        "format": FORMAT,
        "config": json.loads(json.dumps(config)),
        "modules": {name: m.state_dict() for name, m in modules.items()},
        "optimizers": {name: o.state_dict() for name, o in optimizers.items()},
        "counters": dict(counters),
        "rng": rng,
        "has_replay": replay_buffer is not None and len(replay_buffer) > 0,
    }
    torch.save(payload, tmp / "state.pt")
    if payload["has_replay"]:
        replay_buffer.dumps(tmp / "replay")
        for name in _UNSAFE_REPLAY_FILES:  # ours hold no prefetch queue or transform: never keep pickles
            (tmp / "replay" / name).unlink(missing_ok=True)
    old = path.with_name(path.name + ".old")
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        path.rename(old)
    tmp.rename(path)
    if old.exists():
        shutil.rmtree(old)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint's ``state.pt`` payload (``torch.load(weights_only=True)``), checked.

    Raises :class:`CheckpointError` for a missing directory or file, an unreadable/corrupt file or
    another format.
    """
    path = Path(path)
    state = path / "state.pt"
    if not state.is_file():
        raise CheckpointError(f"no DDPG checkpoint at {str(path)!r} (missing {state.name})")
    try:
        payload = torch.load(state, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for corrupt or foreign files
        raise CheckpointError(f"{str(state)!r} is not a readable checkpoint ({type(err).__name__}: {err})") from err
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{str(state)!r} is not a meped_rl DDPG checkpoint (format {FORMAT!r})")
    for key in ("config", "modules", "optimizers", "counters", "rng"):
        if key not in payload:
            raise CheckpointError(f"{str(state)!r} lacks the {key!r} entry")
    return payload


def load_checkpoint(path: str | Path, *, modules: dict[str, torch.nn.Module],
                    optimizers: dict[str, torch.optim.Optimizer] | None = None,
                    replay_buffer: ReplayBuffer | None = None) -> dict[str, Any]:
    """Load a checkpoint into ``modules`` / ``optimizers`` / ``replay_buffer``; return the payload.

    Shapes or names that do not fit the built modules are a :class:`CheckpointError` naming the part.
    """
    path = Path(path)
    payload = read_checkpoint(path)
    for name, module in modules.items():
        if name not in payload["modules"]:
            raise CheckpointError(f"checkpoint {str(path)!r} has no {name!r} weights")
        try:
            module.load_state_dict(payload["modules"][name])
        except (RuntimeError, KeyError) as err:
            raise CheckpointError(f"checkpoint {str(path)!r}: {name!r} weights do not fit the model: {err}") from err
    for name, opt in (optimizers or {}).items():
        try:
            opt.load_state_dict(payload["optimizers"][name])
        except (KeyError, ValueError) as err:
            raise CheckpointError(f"checkpoint {str(path)!r}: optimiser {name!r} state does not fit: {err}") from err
    if replay_buffer is not None and payload.get("has_replay"):
        replay = path / "replay"
        unsafe = [f for f in _UNSAFE_REPLAY_FILES if (replay / f).exists()]
        if unsafe:
            raise CheckpointError(f"checkpoint {str(path)!r}: refusing pickled replay-buffer files {unsafe}")
        try:
            replay_buffer.loads(replay)
        except Exception as err:
            raise CheckpointError(f"checkpoint {str(path)!r}: replay buffer unreadable ({err})") from err
    return payload
