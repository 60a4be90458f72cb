"""Off-policy training checkpoints (:mod:`meped_rl.training.loop`): everything needed to resume
(docs/ARCHITECTURE.md, "Replay"), in formats that cannot execute code, checked before use.

A checkpoint (format :data:`FORMAT`) is a directory::

    <dir>/state.pt       torch.save of plain containers of tensors/numbers/strings, read back with
                         torch.load(weights_only=True): format tag, config, module state_dicts (loss
                         module = actor, critic and both targets; exploration noise; BC reference),
                         optimiser state_dicts, counters, RNG states (torch, Python, each env task's)
                         and the replay buffer's layout (rows, writer cursor, write count, the dtype
                         and row shape of every column)
    <dir>/replay.pt      the replay buffer's filled rows: torch.save of {"columns": {"next/reward":
                         tensor, ...}}, read with weights_only=True (absent while the buffer is empty)
    <dir>/manifest.json  the format and the SHA-256 of each file above, written last

Nothing is unpickled beyond plain containers and tensors (TorchRL's own ``ReplayBuffer.loads`` is not
used: its memmap format unpickles non-tensor entries). A checkpoint is *complete* when its manifest
names exactly its files and every hash matches; a deleted, truncated or altered file is a
:class:`CheckpointError` naming it. Every field of ``state.pt`` is validated (config against the
recipe's schema, counters against that config, RNG states by type and length, weights finite) before
anything is built from it, so a broken or hostile checkpoint fails with a message naming the field.

Writing goes to ``<dir>.tmp``; when its manifest is written, ``<dir>`` is renamed to ``<dir>.old``,
``<dir>.tmp`` to ``<dir>`` and ``<dir>.old`` removed. A stop anywhere in this leaves at least one
complete checkpoint: :func:`find_checkpoint` takes the newest complete one, in the order
``<dir>.tmp`` (written last), ``<dir>``, ``<dir>.old``. A save refuses to start when any of the three
is a symlink or not a directory (nothing is renamed or removed through a link, no file is replaced by
a directory).

Loading checks the weights as :func:`meped_rl.training.pretrain.load_weights` does (finite, of a trained
size, the entries derived from the action bounds equal to the built model's) and every optimiser's
hyper-parameters against those the config built (:func:`check_optimizer_hyperparameters`): a state
cannot change the learning rate, betas or weight decay the run trains with.

Resuming is allowed only with the config that wrote the checkpoint, except the keys of
:data:`RESUMABLE_KEYS` (:func:`check_resumable`).

Which recipe's config a checkpoint holds, and how its counters follow from that config, is a :class:`RunKind`:
:data:`DDPG_RUN` (``recipes/train_ddpg.py``, the default of every reader here) or a behaviour recipe's.

Env RNG states are those of each dm-control task (``task.random``) of a single-process env (of the MePed env
a behaviour env steps, its ``inner``); with
TorchRL's multi-process collector the envs live in other processes, their states are not captured
and a resumed run re-seeds them (``seed + iteration``): it continues correctly but not bit-for-bit.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import random
import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer
from torchrl.envs import EnvBase, TransformedEnv

from meped_rl.modules.weights import check_weights_target, missing_path, path_kind
from meped_rl.training.config import ConfigError, validate
from meped_rl.training.ddpg import SCHEMA, frames_per_batch
from meped_rl.training.pretrain import load_weights

FORMAT = "meped_rl.ddpg/2"
OLD_FORMATS = ("meped_rl.ddpg/1",)
STATE, REPLAY, MANIFEST = "state.pt", "replay.pt", "manifest.json"
MODULES = ("loss", "noise", "bc_reference")
OPTIMIZERS = ("actor", "critic")

#: Config keys added to the recipe after checkpoints of this format were first written, with the value those
#: checkpoints ran with (filled in where absent, so they still resume): TD3's options as DDPG's.
ADDED_KEYS: dict[tuple[str, str], Any] = {("critic", "twin"): False, ("optim", "policy_delay"): 1,
                                          ("optim", "target_noise"): 0.0, ("optim", "noise_clip"): 0.1}

#: Config keys that may differ between the run that wrote a checkpoint and the one resuming from it:
#: where outputs go, CPU threads, the run's length, progress bar, evaluation and checkpoint periods.
#: Every other key shapes the model, the data or the optimisation, and a change is refused.
RESUMABLE_KEYS = frozenset({"run", "resume", "threads", "collector.total_frames", "logger.progress",
                            "logger.eval_every", "logger.checkpoint_every"})


class CheckpointError(ValueError):
    """A missing, corrupt, incomplete or foreign checkpoint (the message says which file or field and why)."""


def _check_ddpg_counters(counters: Mapping[str, Any], where: str) -> None:
    """The locomotion recipe's own counters: the model selection's baseline and the criterion's wall time."""
    baseline = _mapping(counters["baseline"], where, "counters.baseline", ("stability", "cot"))
    for key, value in baseline.items():
        _float(value, where, f"counters.baseline.{key}")
    if "criterion_wall_time_s" in counters:
        crit = _float(counters["criterion_wall_time_s"], where, "counters.criterion_wall_time_s", low=0.0)
        if crit > counters["wall_time_s"]:
            raise _fail(where, "counters.criterion_wall_time_s",
                        f"({crit}) must be <= counters.wall_time_s ({counters['wall_time_s']})")


def _single_process(config: Mapping[str, Any]) -> bool:
    collector = config["collector"]
    return collector.get("backend", "local") == "local" and collector.get("num_workers", 1) == 1


@dataclass(frozen=True)
class RunKind:
    """What the checkpoints of one training recipe are checked against.

    ``name``: the recipe (in messages); ``schema``: its config schema (a stored config must validate);
    ``frames_per_batch(config)``: the frames of one collector iteration of a (validated) config;
    ``counters`` / ``optional_counters``: the recipe's own counters beyond the loop's (iteration, frames, updates,
    checkpoint_updates, wall_time_s, best_score), checked by ``check_counters(counters, where)``;
    ``added_keys``: config keys added after checkpoints were first written, with the value they ran with;
    ``resumable_keys``: the keys a resumed run may change; ``single_process(config)``: whether the training env
    steps in this process (its RNG states are then in the checkpoint).
    """

    name: str
    schema: Mapping[str, Any]
    frames_per_batch: Callable[[Mapping[str, Any]], int]
    counters: tuple[str, ...] = ()
    optional_counters: tuple[str, ...] = ()
    check_counters: Callable[[Mapping[str, Any], str], None] | None = None
    added_keys: Mapping[tuple[str, str], Any] = field(default_factory=dict)
    resumable_keys: frozenset[str] = RESUMABLE_KEYS
    single_process: Callable[[Mapping[str, Any]], bool] = _single_process


#: The locomotion recipe's checkpoints (``recipes/train_ddpg.py``, :mod:`meped_rl.training.ddpg_run`).
DDPG_RUN = RunKind("train_ddpg", SCHEMA, frames_per_batch, counters=("baseline",),
                   optional_counters=("criterion_wall_time_s",), check_counters=_check_ddpg_counters,
                   added_keys=ADDED_KEYS)


# ---- RNG states as weights_only-loadable values ------------------------------------------------------
def _np_state_to_dict(state: tuple) -> dict[str, Any]:
    name, keys, pos, has_gauss, cached = state
    return {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}


def _np_state_from_dict(d: dict[str, Any]) -> tuple:
    return d["name"], d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached_gaussian"]


def _task_randoms(env: EnvBase) -> list[np.random.RandomState]:
    """Every RandomState a MePed env draws from (each robot's task RNG, then the observation noise's)."""
    from meped_rl.envs import MePedEnv

    env = getattr(env, "inner", env)  # a behaviour env steps a MePed env of its own
    base = env.base_env if isinstance(env, TransformedEnv) else env
    if not isinstance(base, MePedEnv):
        raise TypeError(f"cannot find the task RNGs of a {type(base).__name__}: a MePed env is needed")
    return base.randoms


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
    """Inverse of :func:`capture_rng` (``state`` as checked by :func:`check_rng`)."""
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py["version"], tuple(py["state"]), py["gauss"]))
    if env is not None and "env" in state:
        randoms = _task_randoms(env)
        if len(randoms) != len(state["env"]):
            raise CheckpointError(f"checkpoint holds {len(state['env'])} env RNG states, the env has {len(randoms)}")
        for r, s in zip(randoms, state["env"], strict=True):
            r.set_state(_np_state_from_dict(s))


# ---- field checks ------------------------------------------------------------------------------------
def _fail(where: str, field: str, why: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {where!r}: {field} {why}")


def _int(value: Any, where: str, field: str, low: int = 0, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(where, field, f"must be an integer, got {type(value).__name__} {value!r}")
    if value < low or (high is not None and value > high):
        raise _fail(where, field, f"must be in [{low}, {high if high is not None else 'inf'}], got {value}")
    return value


def _float(value: Any, where: str, field: str, *, low: float = -math.inf, allow_neg_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(where, field, f"must be a number, got {type(value).__name__} {value!r}")
    if not (math.isfinite(value) or (allow_neg_inf and value == -math.inf)) or value < low:
        raise _fail(where, field, f"must be a finite number >= {low}, got {value}")
    return float(value)


def _mapping(value: Any, where: str, field: str, required: tuple[str, ...] = (),
             optional: tuple[str, ...] = (), exact: bool = True) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise _fail(where, field, f"must be a mapping, got {type(value).__name__}")
    missing = [k for k in required if k not in value]
    if missing:
        raise _fail(where, field, f"lacks {missing}")
    extra = sorted(str(k) for k in value if k not in required and k not in optional)
    if exact and extra:
        raise _fail(where, field, f"has unknown entries {extra}")
    return value


def check_counters(counters: Any, config: Mapping[str, Any], where: str, kind: RunKind = DDPG_RUN) -> None:
    """The training counters against the (validated) config that wrote them.

    A checkpoint is written after a complete collector iteration, each of exactly ``kind.frames_per_batch(config)``
    frames, with at most ``max(1, round(fpb x utd))`` updates, and the run stops at the first iteration reaching
    ``collector.total_frames``. ``best_score`` is a number or a list of numbers (``-inf`` allowed: nothing
    selected yet).
    """
    keys = ("iteration", "frames", "updates", "checkpoint_updates", "wall_time_s", "best_score", *kind.counters)
    _mapping(counters, where, "counters", keys, optional=kind.optional_counters)
    fpb = kind.frames_per_batch(config)
    total = config["collector"]["total_frames"]
    iteration = _int(counters["iteration"], where, "counters.iteration", 1, -(-total // fpb))
    frames = _int(counters["frames"], where, "counters.frames")
    if frames != iteration * fpb:
        raise _fail(where, "counters.frames", f"must be iteration x frames per batch = {iteration * fpb}, got {frames}")
    per_iteration = max(1, round(fpb * config["optim"]["utd_ratio"]))
    updates = _int(counters["updates"], where, "counters.updates", 0, iteration * per_iteration)
    if _int(counters["checkpoint_updates"], where, "counters.checkpoint_updates") != updates:
        raise _fail(where, "counters.checkpoint_updates", f"must equal counters.updates ({updates})")
    _float(counters["wall_time_s"], where, "counters.wall_time_s", low=0.0)
    best = counters["best_score"]
    if isinstance(best, list | tuple):
        if not 1 <= len(best) <= 8:
            raise _fail(where, "counters.best_score", f"must be a number or a list of 1 to 8 numbers, got {best!r}")
        for i, value in enumerate(best):
            _float(value, where, f"counters.best_score[{i}]", allow_neg_inf=True)
    else:
        _float(best, where, "counters.best_score", allow_neg_inf=True)
    if kind.check_counters is not None:
        kind.check_counters(counters, where)


def check_rng(rng: Any, where: str, single_process: bool) -> None:
    """RNG states of the right type and length; env RNG states only from a ``single_process`` collector
    (how many the env has is checked by :func:`restore_rng`)."""
    _mapping(rng, where, "rng", ("torch", "python"), optional=("env",))
    t = rng["torch"]
    n = torch.get_rng_state().numel()
    if not isinstance(t, torch.Tensor) or t.dtype != torch.uint8 or tuple(t.shape) != (n,):
        raise _fail(where, "rng.torch", f"must be a uint8 tensor of {n} bytes")
    py = _mapping(rng["python"], where, "rng.python", ("version", "state", "gauss"))
    version, internal, _ = random.getstate()
    if py["version"] != version:
        raise _fail(where, "rng.python.version", f"must be {version}, got {py['version']!r}")
    state = py["state"]
    if not isinstance(state, list | tuple) or len(state) != len(internal):
        raise _fail(where, "rng.python.state", f"must be a list of {len(internal)} integers")
    for i, v in enumerate(state):
        _int(v, where, f"rng.python.state[{i}]", 0, 2**32 - 1)
    if py["gauss"] is not None:
        _float(py["gauss"], where, "rng.python.gauss")
    if not single_process:
        if "env" in rng:
            raise _fail(where, "rng.env", "must be absent for a multi-process collector")
        return
    if not isinstance(rng.get("env"), list) or not 1 <= len(rng["env"]) <= 4096:
        raise _fail(where, "rng.env", "must be a list of 1 to 4096 env RNG states")
    for i, s in enumerate(rng["env"]):
        f = f"rng.env[{i}]"
        _mapping(s, where, f, ("name", "keys", "pos", "has_gauss", "cached_gaussian"))
        if s["name"] != "MT19937":
            raise _fail(where, f"{f}.name", f"must be 'MT19937', got {s['name']!r}")
        k = s["keys"]
        if not isinstance(k, torch.Tensor) or k.dtype != torch.int64 or tuple(k.shape) != (624,) \
                or bool(((k < 0) | (k >= 2**32)).any()):
            raise _fail(where, f"{f}.keys", "must be an int64 tensor of 624 values in [0, 2**32)")
        _int(s["pos"], where, f"{f}.pos", 0, 624)
        _int(s["has_gauss"], where, f"{f}.has_gauss", 0, 1)
        _float(s["cached_gaussian"], where, f"{f}.cached_gaussian")


def _check_tensors(state: Any, where: str, field: str) -> None:
    """A state_dict-like mapping whose leaves are finite tensors or plain numbers/strings/bools/None."""
    if isinstance(state, Mapping):
        for k, v in state.items():
            _check_tensors(v, where, f"{field}.{k}")
    elif isinstance(state, list | tuple):
        for i, v in enumerate(state):
            _check_tensors(v, where, f"{field}[{i}]")
    elif isinstance(state, torch.Tensor):
        if (state.is_floating_point() or state.is_complex()) and not bool(torch.isfinite(state).all()):
            raise _fail(where, field, "holds NaN or inf")
    elif isinstance(state, float) and not math.isfinite(state):
        raise _fail(where, field, f"must be finite, got {state}")
    elif state is not None and not isinstance(state, int | float | str | bool):
        raise _fail(where, field, f"has an unexpected {type(state).__name__}")


def check_replay_layout(layout: Any, counters: Mapping[str, Any], config: Mapping[str, Any], where: str) -> None:
    """The replay buffer's rows, cursor and write count against the frames collected (``None``: empty)."""
    frames, size = counters["frames"], config["replay_buffer"]["size"]
    if layout is None:
        if frames:
            raise _fail(where, "replay", f"is missing, but {frames} frames were collected")
        return
    _mapping(layout, where, "replay", ("rows", "max_size", "cursor", "write_count", "columns"))
    expected = {"rows": min(frames, size), "max_size": size, "cursor": frames % size, "write_count": frames}
    for key, value in expected.items():
        if _int(layout[key], where, f"replay.{key}") != value:
            raise _fail(where, f"replay.{key}", f"must be {value} ({frames} frames in a buffer of {size}), "
                                                f"got {layout[key]}")
    columns = _mapping(layout["columns"], where, "replay.columns", exact=False)
    if not columns:
        raise _fail(where, "replay.columns", "is empty")
    for name, col in columns.items():
        _mapping(col, where, f"replay.columns[{name!r}]", ("dtype", "shape"))
        if not isinstance(col["dtype"], str) or not isinstance(getattr(torch, col["dtype"], None), torch.dtype):
            raise _fail(where, f"replay.columns[{name!r}].dtype", f"is not a torch dtype: {col['dtype']!r}")
        if not isinstance(col["shape"], list) or len(col["shape"]) > 8:
            raise _fail(where, f"replay.columns[{name!r}].shape", "must be a list of at most 8 sizes")
        for i, s in enumerate(col["shape"]):
            _int(s, where, f"replay.columns[{name!r}].shape[{i}]", 1, 2**20)


def check_payload(payload: Any, where: str, kind: RunKind = DDPG_RUN) -> dict[str, Any]:
    """Every field of a ``state.pt`` payload of a ``kind`` run (see the module docstring); returns it."""
    fields = ("format", "config", "modules", "optimizers", "counters", "rng", "replay")
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else None
        if found in OLD_FORMATS:
            raise CheckpointError(_old_format_message(where, found))
        raise CheckpointError(f"{where!r} is not a meped_rl DDPG checkpoint (format {FORMAT!r})")
    _mapping(payload, where, "state", fields)
    if isinstance(payload["config"], dict):
        for (section, key), value in kind.added_keys.items():
            if isinstance(payload["config"].get(section), dict):
                payload["config"][section].setdefault(key, value)
    try:
        config = validate(payload["config"], kind.schema)
    except ConfigError as err:
        raise _fail(where, "config", f"is not a valid {kind.name} config: {err}") from None
    check_counters(payload["counters"], config, where, kind)
    check_rng(payload["rng"], where, kind.single_process(config))
    for group, names in (("modules", MODULES), ("optimizers", OPTIMIZERS)):
        _mapping(payload[group], where, group, names)
        for name in names:
            _mapping(payload[group][name], where, f"{group}.{name}", exact=False)
            _check_tensors(payload[group][name], where, f"{group}.{name}")
    for name in OPTIMIZERS:
        _mapping(payload["optimizers"][name], where, f"optimizers.{name}", ("state", "param_groups"))
    check_replay_layout(payload["replay"], payload["counters"], config, where)
    return payload


# ---- files and hashes --------------------------------------------------------------------------------
def _sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def check_complete(path: str | Path) -> dict[str, str]:
    """The manifest's ``{file: sha256}`` of the checkpoint ``path`` after checking every file's hash.

    Raises :class:`CheckpointError` naming the file that is missing, extra, truncated or altered.
    """
    path = Path(path)
    manifest = path / MANIFEST
    if not manifest.is_file():
        if (path / STATE).is_file() or (path / "replay").is_dir():
            _old_format_error(path)
        raise CheckpointError(f"no complete DDPG checkpoint at {str(path)!r} (missing {MANIFEST})")
    try:
        data = json.loads(manifest.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CheckpointError(f"{str(manifest)!r} is not a readable manifest ({err})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{str(manifest)!r} is not a meped_rl DDPG checkpoint manifest (format {FORMAT!r})")
    files = data.get("files")
    if not isinstance(files, dict) or STATE not in files or not set(files) <= {STATE, REPLAY} \
            or not all(isinstance(h, str) for h in files.values()):
        raise CheckpointError(f"{str(manifest)!r}: 'files' must map {STATE} (and {REPLAY}) to SHA-256 hashes")
    present = {p.name for p in path.iterdir()} - {MANIFEST}
    if present - set(files):
        extra = sorted(present - set(files))
        raise CheckpointError(f"checkpoint {str(path)!r} holds files its manifest does not list: {extra}")
    for name, digest in files.items():
        file = path / name
        if not file.is_file():
            raise CheckpointError(f"checkpoint file {str(file)!r} is missing")
        if _sha256(file) != digest:
            raise CheckpointError(f"checkpoint file {str(file)!r} is truncated or altered (SHA-256 does not match "
                                  f"the manifest)")
    return files


def _old_format_error(path: Path) -> None:
    """Raise the error for a directory without a manifest: an old-format checkpoint or an interrupted write."""
    found = None
    try:
        payload = torch.load(path / STATE, map_location="cpu", weights_only=True)
        found = payload.get("format") if isinstance(payload, dict) else None
    except Exception:  # missing or unreadable: an interrupted write
        pass
    if found in OLD_FORMATS:
        raise CheckpointError(_old_format_message(str(path), found))
    raise CheckpointError(f"no complete DDPG checkpoint at {str(path)!r} (missing {MANIFEST}: an interrupted write)")


def _old_format_message(where: str, found: str) -> str:
    return (f"checkpoint {where!r} has the old format {found!r} (its replay buffer is read by unpickling); this "
            f"version reads {FORMAT!r}: start a new run (resume=false) or resume with the version that wrote it")


def _not_a_directory(path: Path) -> str:
    return f"{str(path)!r} {path_kind(path)}, not a DDPG checkpoint (a directory of {STATE}, {MANIFEST})"


def _load(file: Path, mmap: bool = False) -> Any:
    try:
        return torch.load(file, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # torch raises many types for corrupt or foreign files
        raise CheckpointError(f"{str(file)!r} is not a readable checkpoint ({type(err).__name__}: {err})") from err


def find_checkpoint(path: str | Path) -> Path:
    """The newest complete checkpoint among ``<path>.tmp``, ``<path>`` and ``<path>.old`` (see the module
    docstring); :class:`CheckpointError` listing why each candidate was refused when none is complete."""
    path = Path(path)
    candidates = [path.with_name(path.name + ".tmp"), path, path.with_name(path.name + ".old")]
    problems = []
    for candidate in candidates:
        if not candidate.exists():
            continue
        if not candidate.is_dir():
            problems.append(_not_a_directory(candidate))
            continue
        try:
            check_complete(candidate)
            return candidate
        except CheckpointError as err:
            problems.append(str(err))
    if not problems:
        raise CheckpointError(f"no DDPG checkpoint at {str(path)!r}")
    if len(problems) == 1:
        raise CheckpointError(problems[0])
    raise CheckpointError("no complete DDPG checkpoint: " + "; ".join(problems))


# ---- save / load -------------------------------------------------------------------------------------
def _columns(rows: TensorDictBase) -> dict[str, torch.Tensor]:
    """The leaves of ``rows`` as plain tensors named by their joined keys ("next/reward")."""
    columns = {}
    for key, value in rows.items(include_nested=True, leaves_only=True):
        parts = (key,) if isinstance(key, str) else key
        name = "/".join(parts)
        if not isinstance(value, torch.Tensor) or any("/" in p for p in parts):
            raise TypeError(f"replay buffer entry {name!r} cannot be checkpointed: only tensors under keys "
                            "without '/' are saved")
        columns[name] = value.as_subclass(torch.Tensor).contiguous()
    return columns


def check_replay_columns(layout: Mapping[str, Any] | None, batch: TensorDictBase, where: str) -> None:
    """:class:`CheckpointError` unless the restored replay buffer's ``layout`` has exactly the columns,
    dtypes and row shapes of ``batch``, a flat batch of transitions the resumed run collected."""
    if layout is None:
        return
    found = {n: {"dtype": str(c.dtype).removeprefix("torch."), "shape": list(c.shape[1:])}
             for n, c in _columns(batch).items()}
    found["index"] = {"dtype": "int64", "shape": []}  # each row's storage index, added by TensorDictReplayBuffer
    if found != layout["columns"]:
        wrong = sorted(n for n in set(found) | set(layout["columns"]) if found.get(n) != layout["columns"].get(n))
        raise CheckpointError(f"checkpoint {where!r}: the replay buffer's columns {wrong} do not match the "
                              "transitions this run collects")


def save_checkpoint(path: str | Path, *, config: dict[str, Any], modules: dict[str, torch.nn.Module],
                    optimizers: dict[str, torch.optim.Optimizer], replay_buffer: ReplayBuffer | None,
                    counters: dict[str, int | float], rng: dict[str, Any]) -> Path:
    """Write the checkpoint directory ``path`` atomically (see the module docstring); :class:`CheckpointError`
    naming the path, before anything is written, if ``path``, ``<path>.tmp`` or ``<path>.old`` is a symlink or
    not a directory (:func:`meped_rl.modules.weights.check_weights_target`)."""
    path = Path(path)
    tmp, old = path.with_name(path.name + ".tmp"), path.with_name(path.name + ".old")
    for target in (path, tmp, old):
        check_weights_target(target, directory=True, error=CheckpointError)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    layout = None
    files: dict[str, str] = {}
    if replay_buffer is not None and len(replay_buffer) > 0:
        columns = _columns(replay_buffer.storage.get(torch.arange(len(replay_buffer))))
        writer = replay_buffer.writer.state_dict()
        layout = {"rows": len(replay_buffer), "max_size": replay_buffer.storage.max_size,
                  "cursor": int(writer["_cursor"]), "write_count": int(writer["_write_count"]),
                  "columns": {n: {"dtype": str(c.dtype).removeprefix("torch."), "shape": list(c.shape[1:])}
                              for n, c in columns.items()}}
        torch.save({"columns": columns}, tmp / REPLAY)
        files[REPLAY] = _sha256(tmp / REPLAY)
    payload = {
        "format": FORMAT,
        "config": json.loads(json.dumps(config)),
        "modules": {name: m.state_dict() for name, m in modules.items()},
        "optimizers": {name: o.state_dict() for name, o in optimizers.items()},
        "counters": dict(counters),
        "rng": rng,
        "replay": layout,
    }
    torch.save(payload, tmp / STATE)
    files[STATE] = _sha256(tmp / STATE)
    for name in files:
        _fsync(tmp / name)
    (tmp / MANIFEST).write_text(json.dumps({"format": FORMAT, "files": files}, indent=1))
    _fsync(tmp / MANIFEST)
    _fsync(tmp)
    if path.exists():
        if old.exists():
            shutil.rmtree(old)
        path.rename(old)
    tmp.rename(path)
    _fsync(path.parent)
    if old.exists():
        shutil.rmtree(old)
    return path


def read_checkpoint(path: str | Path, kind: RunKind = DDPG_RUN) -> dict[str, Any]:
    """The checkpoint's ``state.pt`` payload (``torch.load(weights_only=True)``) after checking the
    manifest's hashes and every field (:func:`check_payload`) against ``kind``.

    Raises :class:`CheckpointError` for a missing (or dangling link), incomplete, corrupt, invalid or old-format
    checkpoint, and one naming what ``path`` is when it is no directory (a file, a pipe).
    """
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no DDPG checkpoint at {missing_path(path)}")
    if not path.is_dir():
        raise CheckpointError(_not_a_directory(path))
    files = check_complete(path)
    payload = check_payload(_load(path / STATE), str(path), kind)
    if (payload["replay"] is None) != (REPLAY not in files):
        raise CheckpointError(f"checkpoint {str(path)!r}: the manifest and state.pt disagree on the replay buffer")
    return payload


def check_resumable(saved: Mapping[str, Any], config: Mapping[str, Any], where: str,
                    may_change: frozenset[str] = RESUMABLE_KEYS) -> None:
    """:class:`CheckpointError` naming each key of ``config`` that differs from the checkpoint's ``saved``
    config, unless it is one of ``may_change``."""
    def flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
        out = {}
        for k, v in d.items():
            out.update(flat(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {f"{prefix}{k}": v})
        return out

    a, b = flat(saved), flat(json.loads(json.dumps(dict(config))))
    changed = [k for k in sorted(set(a) | set(b)) if k not in may_change and a.get(k) != b.get(k)]
    if changed:
        diff = ", ".join(f"{k} ({a.get(k)!r} -> {b.get(k)!r})" for k in changed)
        raise CheckpointError(f"cannot resume from {where!r} with a different config: {diff}; only "
                              f"{sorted(may_change)} may change on resume")


def _same_hyperparameter(stored: Any, built: Any) -> bool:
    if isinstance(stored, list | tuple) and isinstance(built, list | tuple):
        return len(stored) == len(built) and all(map(_same_hyperparameter, stored, built))
    return type(stored) is type(built) and stored == built


def check_optimizer_hyperparameters(stored: Mapping[str, Any], optimizer: torch.optim.Optimizer, where: str,
                                    name: str) -> None:
    """:class:`CheckpointError` naming the checkpoint ``where``, the optimiser ``name``, the hyper-parameter and
    both values unless the stored optimiser state ``stored`` has ``optimizer``'s parameter groups with the same
    hyper-parameters (every entry but ``params``: lr, betas, eps, weight_decay, amsgrad, fused, ...), of the
    same type; one ``stored`` lacks (written by a torch release without that option) is filled in from
    ``optimizer``'s. ``optimizer`` was built from the config; ``load_state_dict`` replaces its hyper-parameters
    by the stored ones (a stored lr of 1e6 would train with it), and resuming must not change them."""
    groups = stored["param_groups"]
    field = f"optimizers.{name}.param_groups"
    if not isinstance(groups, list) or len(groups) != len(optimizer.param_groups):
        raise _fail(where, field, f"must be a list of the {len(optimizer.param_groups)} parameter groups of the "
                                  f"config's {type(optimizer).__name__}")
    for i, (saved, built) in enumerate(zip(groups, optimizer.param_groups, strict=True)):
        _mapping(saved, where, f"{field}[{i}]", ("params",), exact=False)
        for key in sorted((set(saved) | set(built)) - {"params"}, key=str):
            if key not in built:
                raise _fail(where, f"{field}[{i}].{key}", f"of optimiser {name!r} is not a hyper-parameter of the "
                                                          f"config's {type(optimizer).__name__}")
            if key not in saved:  # a torch release that had not this option: it loads with the config's
                saved[key] = built[key]
            elif not _same_hyperparameter(saved[key], built[key]):
                raise _fail(where, f"{field}[{i}].{key}", f"of optimiser {name!r} is {saved[key]!r}, the config "
                                                          f"gives {built[key]!r}")


def _load_replay(path: Path, layout: Mapping[str, Any], replay_buffer: ReplayBuffer) -> None:
    """Fill the empty ``replay_buffer`` from ``path/replay.pt``, checked against ``layout``."""
    file = path / REPLAY
    data = _load(file, mmap=True)  # the tensors are copied into the storage below
    _mapping(data, str(file), "contents", ("columns",))
    columns = _mapping(data["columns"], str(file), "columns", exact=False)
    expected = layout["columns"]
    if set(columns) != set(expected):
        raise CheckpointError(f"{str(file)!r}: columns {sorted(set(expected) - set(columns))} missing, "
                              f"{sorted(set(columns) - set(expected))} unexpected")
    rows = layout["rows"]
    for name, col in expected.items():
        t = columns[name]
        shape = [rows, *col["shape"]]
        if not isinstance(t, torch.Tensor) or str(t.dtype).removeprefix("torch.") != col["dtype"] \
                or list(t.shape) != shape:
            what = f"{t.dtype} {list(t.shape)}" if isinstance(t, torch.Tensor) else type(t).__name__
            raise CheckpointError(f"{str(file)!r}: column {name!r} must be {col['dtype']} {shape}, got {what}")
    if len(replay_buffer) or replay_buffer.storage.max_size != layout["max_size"]:
        raise CheckpointError(f"{str(file)!r}: the replay buffer to fill must be empty and hold {layout['max_size']} "
                              f"rows (has {len(replay_buffer)} of {replay_buffer.storage.max_size})")
    td = TensorDict(batch_size=[rows])
    for name, t in columns.items():
        td.set(tuple(name.split("/")), t)
    # write in round-robin order so that the storage's last-written index is the writer's cursor - 1
    if rows == layout["max_size"]:
        order = (torch.arange(rows) + layout["cursor"]) % rows
        replay_buffer.storage.set(order, td[order])
    else:
        replay_buffer.storage.set(torch.arange(rows), td)
    replay_buffer.writer.load_state_dict({"_cursor": layout["cursor"], "_write_count": layout["write_count"]})


def load_checkpoint(path: str | Path, *, modules: dict[str, torch.nn.Module],
                    optimizers: dict[str, torch.optim.Optimizer] | None = None,
                    replay_buffer: ReplayBuffer | None = None, kind: RunKind = DDPG_RUN) -> dict[str, Any]:
    """Load the checkpoint ``path`` of a ``kind`` run (:func:`read_checkpoint`) into ``modules`` / ``optimizers`` /
    the empty ``replay_buffer``; return the payload.

    A :class:`CheckpointError` names the file and the part otherwise: weights that do not fit the built modules
    or that :func:`meped_rl.training.pretrain.load_weights` refuses (naming the tensor's key: non-finite, beyond
    a trained weight's size, action bounds other than the built model's), optimiser hyper-parameters other than
    the config's (:func:`check_optimizer_hyperparameters`), optimiser states that do not fit the parameters.
    """
    path = Path(path)
    payload = read_checkpoint(path, kind)
    for name, module in modules.items():
        if name not in payload["modules"]:
            raise CheckpointError(f"checkpoint {str(path)!r} has no {name!r} weights")
        load_weights(module, payload["modules"][name], path, f"modules.{name}", CheckpointError)
    for name, opt in (optimizers or {}).items():
        state = payload["optimizers"][name]
        check_optimizer_hyperparameters(state, opt, str(path), name)
        params = [p for g in opt.param_groups for p in g["params"]]
        try:
            opt.load_state_dict(state)
        except (KeyError, ValueError, TypeError) as err:
            raise CheckpointError(f"checkpoint {str(path)!r}: optimiser {name!r} state does not fit: {err}") from err
        for i, p in enumerate(params):
            for key, value in opt.state.get(p, {}).items():
                if not isinstance(value, torch.Tensor) or (value.dim() and value.shape != p.shape):
                    raise CheckpointError(f"checkpoint {str(path)!r}: optimizers.{name}.state[{i}].{key} does not "
                                          f"fit its parameter {list(p.shape)}")
    if replay_buffer is not None and payload["replay"] is not None:
        _load_replay(path, payload["replay"], replay_buffer)
    return payload
