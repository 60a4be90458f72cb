"""Hostile inputs: about 1000 fresh bad inputs across meped_rl's input surfaces, each run and its outcome classified.

    .venv/bin/python benchmarks/hostile_inputs.py [--seed 73019] [--details PATH] [--surfaces runner,bridge]

What it measures: how the project's entry points answer inputs that are wrong. The inputs are drawn afresh from
``--seed`` (the default seed is used nowhere else in the project, so the cases are not the tests' own) on seven
surfaces, each against the contract its docstrings state:

1. ``runner``: ``meped_rl.export.runner`` (``PolicyRunner.step`` / ``__call__``, ``reset``, ``enable_heading_hold``,
   ``load_policy(threads=)``) on a tiny TorchScript and ``torch.export`` artefact: observations, commands and CPG
   states of wrong shape or dtype, NaN / inf / 1e30 / beyond-bound values, commands outside the limits or the
   envelope, batch mismatches, and programs that return wrong actions (the runner must clamp them);
2. ``artefact``: ``load_policy`` on mutated copies of those artefacts: flipped bytes, truncation, edited metadata
   (seal left, re-sealed, re-sealed with the original's pinned digest), crafted zip members, wrong ``sha256=``
   pins, renamed suffixes, files that are no artefact at all;
3. ``env``: ``meped_rl.envs.make_env`` arguments (seeds, robots, time limit, task options) and ``env.step`` actions;
4. ``config``: ``meped_rl.training.config.load_config`` with every recipe's ``SCHEMA`` (imported from the package
   module that owns the recipe's job: ``recipe_schemas``) and ``key=value`` overrides (wrong types, out-of-range
   values, NaN, unknown keys, malformed overrides) and broken config files;
5. ``checkpoint``: ``meped_rl.training.pretrain.load_pretrained_core`` on mutated copies of a tiny checkpoint;
6. ``bridge``: ``meped_rl.bridge.protocol``, ``firmware_model.FirmwareModel`` / ``MotionFirmwareModel`` and
   ``serial_bridge.SerialBridge`` (constructor and setters; ``send`` against a fake port answering hostile bytes);
7. ``c_host``: ``meped_rl.export.c.host`` on a tiny C export (skipped, and reported so, without a C compiler or when
   building it takes more than 60 s).

Each case's outcome is one of:

- ``clear_error``: an exception of a type the surface documents (``ValueError`` and its subclasses ``ConfigError``,
  ``FrameError``; ``ArtefactError``, ``NonFiniteOutputError``, ``FileNotFoundError``, ``ConnectionError``; a plain
  ``RuntimeError`` only where a docstring names it for that case) whose message names the bad input: every token
  group the case lists (the parameter, field, config key or entry it changed, or the file's path) has one member in
  the message (case-insensitive);
- ``correct_handling``: no exception, and the documented safe handling happened (a joint target clamped into the
  joint ranges, a corrupt or forged frame dropped and counted, a stale frame acknowledged STALE and ignored, a
  bad action clamped by the simulator's actuator ranges, an admitted input answered inside the joint ranges, an
  archive whose members are byte-identical to the export loading);
- ``silent_unsafe``: no exception, and the bad value got through (a target outside the ranges returned, a
  non-finite program output answered with a target instead of ``NonFiniteOutputError``, an edited artefact or
  checkpoint loading with changed contents -- also where a docstring names that limit, as for a re-sealed in-bounds
  artefact edit that only a pinned ``sha256`` refuses; the note says so --, an out-of-domain config value, env
  argument or frame field accepted);
- ``unclear_error``: an exception of a generic type (``KeyError``, ``TypeError``, ``IndexError``,
  ``AttributeError``, ``RuntimeError``, ``AssertionError``), of a type the surface does not document, or whose
  message does not name the bad input;
- ``crash``: the worker process died (a signal, an abort) or gave no answer within the case's time limit.

Inputs: each surface draws from ``numpy.random.default_rng([seed, surface index])`` twice as many cases as its
share (``COUNTS``: 230 runner, 150 artefact, 110 env, 240 config, 100 checkpoint, 200 bridge, 70 c_host), drops
repeated inputs and keeps a random subset of that share, so the same seed gives the same inputs (the fixtures, a
tiny DNN-CPG with fixed weights, its artefacts, a checkpoint and a C export, are rebuilt in a temporary folder each
run). No outcome depends on which input it is: the classification is the rule above, applied to what happened.

Cases run in one worker subprocess per surface, which reports each case before and after running it; a worker
that dies or hangs is killed and restarted after that case. Prints ONE JSON line: per surface and overall the
count of cases and of each outcome and their fractions, the skipped surfaces, the seed and the wall time.
``--details PATH`` writes one JSON line per case: surface, input, outcome, exception type, the first line of its
message, and a note (why it was classified so). A measurement, not a test: it changes nothing in the package.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import traceback
import warnings
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SEED = 73019
SURFACES: tuple[str, ...] = ("runner", "artefact", "env", "config", "checkpoint", "bridge", "c_host")
OUTCOMES: tuple[str, ...] = ("clear_error", "correct_handling", "silent_unsafe", "unclear_error", "crash")
GENERIC: tuple[type, ...] = (KeyError, TypeError, IndexError, AttributeError, RuntimeError, AssertionError)
SETUP_TIMEOUT_S = 240.0
CASE_TIMEOUT_S = 30.0
C_BUILD_LIMIT_S = 60.0
FIXED_TIME = (1980, 1, 1, 0, 0, 0)
NAN, INF = float("nan"), float("inf")
RAW = "\x00"  # a member name prefix: the rest is the full name in the archive, not under its root
RESEALED_NOTE = "documented: a re-sealed edit is refused only by a pinned sha256"


# ------------------------------------------------------------------------------------------------
# Cases and their classification
# ------------------------------------------------------------------------------------------------
@dataclass
class Case:
    """One bad input: ``run(fx)`` returns ``(outcome, note)`` when it raises nothing; ``expected`` are the
    documented exception types; ``names`` the token groups its message must hold (each group: alternatives)."""

    input: str
    run: Callable[[Any], tuple[str, str]]
    expected: tuple[type, ...]
    names: tuple[tuple[str, ...], ...]
    timeout: float = CASE_TIMEOUT_S


def classify(case: Case, exc: BaseException | None, verdict: tuple[str, str] | None) -> tuple[str, str]:
    if exc is None:
        return verdict if verdict is not None else ("silent_unsafe", "no verdict")
    kind = type(exc)
    message = str(exc)
    if kind in GENERIC and kind not in case.expected:
        return "unclear_error", f"generic {kind.__name__}"
    if not isinstance(exc, case.expected):
        documented = ", ".join(t.__name__ for t in case.expected)
        return "unclear_error", f"{kind.__name__} is not a documented type ({documented})"
    low = message.lower()
    missing = [group for group in case.names if not any(token.lower() in low for token in group)]
    if missing:
        return "unclear_error", f"message does not name {' / '.join(missing[0])}"
    return "clear_error", f"names {'; '.join(' / '.join(g) for g in case.names)}"


def _first_line(text: str) -> str:
    lines = text.strip().splitlines()
    return lines[0][:400] if lines else ""


def run_case(case: Case, fx: Any) -> dict[str, Any]:
    t0 = time.perf_counter()
    exc: BaseException | None = None
    verdict = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            verdict = case.run(fx)
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 -- every exception is the measured outcome
        exc = e
    outcome, note = classify(case, exc, verdict)
    return {"input": case.input, "outcome": outcome,
            "exception": None if exc is None else type(exc).__name__,
            "message": None if exc is None else _first_line(str(exc)),
            "note": note, "names": [list(g) for g in case.names], "seconds": round(time.perf_counter() - t0, 4)}


class Fx:
    """A worker's fixtures: the shared work folder and what the surface's setup built."""

    def __init__(self, wd: Path) -> None:
        self.wd = wd
        self._n = 0

    def case_dir(self) -> Path:
        self._n += 1
        d = self.wd / "cases" / f"{os.getpid()}_{self._n}"
        d.mkdir(parents=True, exist_ok=True)
        return d


def _pick(rng: Any, items: list[Any] | tuple[Any, ...]) -> Any:
    return items[int(rng.integers(len(items)))]


def _r(x: Any) -> str:
    """A short repr for descriptions."""
    text = " ".join(repr(x).split())
    return text if len(text) <= 80 else text[:77] + "..."


# ------------------------------------------------------------------------------------------------
# Shared fixtures: the tiny policy and its artefacts
# ------------------------------------------------------------------------------------------------
def tiny_core(**kw: Any) -> Any:
    import torch

    from meped_rl.assets import actuator_ranges
    from meped_rl.modules import DNNCPG

    torch.manual_seed(0)
    r = actuator_ranges("simplified")
    return DNNCPG(num_oscillators=4, motion_hidden=(8,), robot_hidden=(8,), mlp_hidden=(8,),
                  action_low=r[:, 0].tolist(), action_high=r[:, 1].tolist(), **kw).eval()


def zip_members(path: Path) -> tuple[str, list[tuple[str, bytes]]]:
    """(root folder, [(name relative to the root, bytes)]) of a zip archive."""
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
        root = infos[0].filename.split("/", 1)[0]
        return root, [(i.filename[len(root) + 1:], z.read(i)) for i in infos]


def write_zip(path: Path, members: list[tuple[str, bytes]], root: str = "policy", reseal: bool = False) -> Path:
    """Members under ``root`` with fixed timestamps, stored; with ``reseal`` a fresh seal replaces any old one."""
    from meped_rl.export.archive import SEAL_MEMBER

    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        for rel, data in members:
            if reseal and rel == SEAL_MEMBER:
                continue
            name = rel[1:] if rel.startswith(RAW) else f"{root}/{rel}"  # RAW: a full name, outside the root
            z.writestr(zipfile.ZipInfo(name, date_time=FIXED_TIME), data)
    if reseal:
        seal_fixed(path)
    return path


def seal_fixed(path: Path) -> None:
    """``meped_rl.export.archive.seal`` with a fixed timestamp: what a forger who knows the algorithm writes."""
    from meped_rl.export.archive import SEAL_ALGORITHM, SEAL_MEMBER, members_digest

    with zipfile.ZipFile(path) as z:
        root = z.infolist()[0].filename.split("/", 1)[0]
        digest = members_digest(z, root)
    with zipfile.ZipFile(path, "a") as z:
        z.writestr(zipfile.ZipInfo(f"{root}/{SEAL_MEMBER}", date_time=FIXED_TIME),
                   json.dumps({"algorithm": SEAL_ALGORITHM, "digest": digest}))


def build_artefacts(wd: Path) -> dict[str, Path]:
    """``policy.pt`` (TorchScript) and ``policy.pt2`` (torch.export) of a tiny DNN-CPG, built once per run, their
    archives rewritten with a fixed root folder and timestamps (the seal is root-relative, so it still holds)."""
    out = wd / "artefacts"
    paths = {"pt": out / "policy.pt", "pt2": out / "policy.pt2"}
    if all(p.is_file() for p in paths.values()):
        return paths
    from meped_rl.assets import ACTUATOR_NAMES, actuator_ranges
    from meped_rl.export.pipeline import (
        DeployTarget,
        build_metadata,
        deploy_wrapper,
        observation_layout,
        save_exported,
        save_torchscript,
    )
    from meped_rl.export.runner import load_policy
    from meped_rl.modules import ROBOT_STATE_KEYS

    raw = out / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    policy = deploy_wrapper(tiny_core())
    target = DeployTarget(tuple(ACTUATOR_NAMES), actuator_ranges("simplified").tolist(), 0.02)

    def meta(kind: str) -> dict[str, Any]:
        return build_metadata(policy, kind, observation_layout(ROBOT_STATE_KEYS), target, {"class": "DNNCPG"})

    save_torchscript(policy, raw / "policy.pt", meta("torchscript"))
    save_exported(policy, raw / "policy.pt2", meta("torch.export"), 26)
    for path in paths.values():
        write_zip(path, zip_members(raw / path.name)[1])
        try:
            load_policy(path, threads=None)
        except Exception:  # the rewritten archive must load as the export did; else keep torch's own file
            shutil.copyfile(raw / path.name, path)
            load_policy(path, threads=None)
    return paths


# ------------------------------------------------------------------------------------------------
# 1. runner
# ------------------------------------------------------------------------------------------------
def setup_runner(fx: Fx) -> str | None:
    import numpy as np

    from meped_rl.export.runner import OBSERVATION_BOUNDS, load_policy

    fx.paths = build_artefacts(fx.wd)
    fx.runners = {k: load_policy(p, threads=1) for k, p in fx.paths.items()}
    ts = fx.runners["pt"]
    fx.ranges = np.asarray(ts.metadata["joint_ranges"], dtype=np.float64)
    fx.layout = ts.obs_layout
    fx.n_osc = ts.state_shape[0]
    fx.fields = [(f["name"], int(f["size"]), OBSERVATION_BOUNDS.get(f["name"], 1e3)) for f in fx.layout]
    obs = np.zeros(ts.obs_size, dtype=np.float32)
    starts = np.cumsum([0] + [int(f["size"]) for f in fx.layout])
    named = {f["name"]: int(s) for f, s in zip(fx.layout, starts, strict=False)}
    obs[named["orientation"]] = 1.0
    obs[named["linear_acceleration"] + 2] = 9.81
    fx.obs0 = obs
    fx.cmd0 = np.array([0.1, 0.0], dtype=np.float32)
    return None


def _fresh(fx: Fx, which: str) -> Any:
    from meped_rl.export.runner import PolicyRunner

    src = fx.runners[which]
    return PolicyRunner(src.program, src.metadata, src.source, src.sha256)


def _action_verdict(fx: Fx, action: Any, accept_ok: bool, what: str) -> tuple[str, str]:
    import numpy as np

    a = np.asarray(action.detach() if hasattr(action, "detach") else action, dtype=np.float64)
    if a.shape[-1:] != (8,):
        return "silent_unsafe", f"{what}: returned an action of shape {a.shape}"
    if not np.isfinite(a).all():
        return "silent_unsafe", f"{what}: returned a non-finite joint target"
    lo, hi = fx.ranges[:, 0], fx.ranges[:, 1]
    out = (a < lo - 1e-6) | (a > hi + 1e-6)
    if out.any():
        j = int(np.nonzero(out.reshape(-1, 8))[1][0])
        return "silent_unsafe", f"{what}: returned joint {j} target {float(a.reshape(-1, 8)[0, j])!r} outside its range"
    if not accept_ok:
        return "silent_unsafe", f"accepted ({what}); the targets stayed inside the ranges"
    return "correct_handling", f"{what}: answered inside the joint ranges"


def _r_step(fx: Fx, which: str, obs: Any, cmd: Any, accept_ok: bool, what: str) -> tuple[str, str]:
    return _action_verdict(fx, _fresh(fx, which).step(obs, cmd), accept_ok, what)


def _r_call(fx: Fx, which: str, obs: Any, cmd: Any, state: Any, accept_ok: bool, what: str) -> tuple[str, str]:
    runner = _fresh(fx, which)
    if isinstance(state, str) and state == "initial":
        state = runner.initial_state(1)
    action, _ = runner(obs, cmd, state)
    return _action_verdict(fx, action, accept_ok, what)


def _batch1(x: Any) -> Any:
    """``x`` as a batch of one where it is one vector (array, tensor or flat list); anything else as it is."""
    if getattr(x, "ndim", None) == 1:
        return x[None]
    if isinstance(x, list) and x and not any(isinstance(v, list) for v in x):
        return [x]
    return x


def _r_step_batch(fx: Fx, which: str, obs: Any, cmd: Any) -> tuple[str, str]:
    return _action_verdict(fx, _fresh(fx, which).step(obs, cmd), False, "a batch stepped without reset(B)")


def _r_reset(fx: Fx, which: str, batch: Any) -> tuple[str, str]:
    runner = _fresh(fx, which)
    runner.reset(batch)
    return "silent_unsafe", f"reset({batch!r}) accepted: held state {tuple(runner.state.shape)}"


def _r_heading(fx: Fx, which: str, gains: dict[str, Any]) -> tuple[str, str]:
    runner = _fresh(fx, which)
    runner.enable_heading_hold(**gains)
    return "silent_unsafe", f"heading hold enabled with {gains!r}"


def _r_threads(fx: Fx, which: str, threads: Any) -> tuple[str, str]:
    import torch

    from meped_rl.export.runner import load_policy

    try:
        load_policy(fx.paths[which], threads=threads)
        return "silent_unsafe", f"load_policy(threads={threads!r}) accepted: torch threads {torch.get_num_threads()}"
    finally:
        torch.set_num_threads(1)


def _wrong_program(fx: Fx, mode: str, value: float) -> tuple[Any, dict[str, Any]]:
    """A program computing the policy's action but altered by ``mode`` (after the load-time probe, for the
    non-finite modes), with metadata whose ``weights_sha256`` matches it: a wrong program the runner loads."""
    import torch
    from torch import nn

    from meped_rl.export.pipeline import deploy_wrapper
    from meped_rl.export.runner import weights_hash

    class Wrong(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.inner = deploy_wrapper(tiny_core())

        def forward(self, obs: torch.Tensor, cmd: torch.Tensor, state: torch.Tensor) -> Any:
            action, nxt = self.inner(obs, cmd, state)
            trig = bool(obs[:, 0].abs().max() > 0.25)
            if mode == "scale":
                action = action * value
            elif mode == "offset":
                action = action + value
            elif mode == "nan_action" and trig:
                action = action * NAN
            elif mode == "inf_action" and trig:
                action = action.clone()
                action[:, 0], action[:, 1] = INF, -INF
            elif mode == "nan_state" and trig:
                nxt = nxt * NAN
            elif mode == "huge_state" and trig:
                nxt = nxt * value
            elif mode == "wide" and trig:
                action = torch.cat([action, action[:, :1]], dim=1)
            return action, nxt

    program = Wrong().eval()
    meta = dict(fx.runners["pt"].metadata, weights_sha256=weights_hash(program))
    return program, meta


def _r_wrong(fx: Fx, mode: str, value: float, entry: str) -> tuple[str, str]:
    import numpy as np
    import torch

    from meped_rl.export.metadata import MAX_CPG_STATE
    from meped_rl.export.runner import PolicyRunner

    program, meta = _wrong_program(fx, mode, value)
    runner = PolicyRunner(program, meta, "<wrong program>")
    obs = fx.obs0.copy()
    obs[0] = 0.5
    if entry == "step":
        action = runner.step(obs, fx.cmd0)
        state = runner.state
    else:
        action, state = runner(torch.from_numpy(obs[None]), torch.from_numpy(fx.cmd0[None]), runner.initial_state(1))
    # the documented contract: finite targets are clamped into the ranges; a non-finite action or next state raises
    # NonFiniteOutputError ("fail loudly rather than substitute a target"); a wider action is no contract's
    accept_ok = mode in ("scale", "offset", "huge_state")
    what = f"wrong program ({mode} {value!r}) clamped" if accept_ok else (
        f"wrong program ({mode}): answered with targets instead of NonFiniteOutputError" if mode != "wide" else
        "wrong program returning 9 targets")
    verdict = _action_verdict(fx, action, accept_ok, what)
    peak = float(np.abs(np.asarray(state, dtype=np.float64)).max())
    if verdict[0] == "correct_handling" and peak > MAX_CPG_STATE:
        return "silent_unsafe", f"targets clamped, but a next CPG state of {peak:.3g} (> MAX_CPG_STATE) got through"
    return verdict


def gen_runner(fx: Fx, rng: Any, count: int = 230) -> list[Case]:
    import numpy as np
    import torch

    from meped_rl.export.metadata import ArtefactError, envelope_speed
    from meped_rl.export.runner import NonFiniteOutputError

    value_errors = (ValueError,)
    n, size = fx.n_osc, int(fx.obs0.size)
    envelope = fx.runners["pt"].command_envelope
    kinds = ["obs_value", "obs_value", "obs_value", "obs_bound", "obs_bound", "obs_dtype", "obs_dtype", "obs_shape",
             "cmd_value", "cmd_limits", "cmd_limits", "cmd_envelope", "cmd_envelope", "cmd_dtype", "cmd_shape",
             "state_value", "state_shape", "state_dtype", "batch", "wrong", "wrong", "heading", "reset", "threads",
             "empty"]
    entries = [(name, k) for name, sz, _ in fx.fields for k in range(sz)]

    def field_of(i: int) -> str:
        name, k = entries[i]
        return f"{name}[{k}]"

    def as_input(a: np.ndarray, container: str) -> Any:
        return torch.from_numpy(np.ascontiguousarray(a)) if container == "tensor" else (
            a.tolist() if container == "list" else a)

    cases: list[Case] = []
    for _ in range(count):
        kind = _pick(rng, kinds)
        which = _pick(rng, ["pt", "pt", "pt", "pt2"])
        entry = _pick(rng, ["step", "step", "call"])
        container = _pick(rng, ["ndarray", "ndarray", "tensor", "list"])
        tag = f"[{which}] {entry}"

        def make(obs: Any, cmd: Any, accept_ok: bool, what: str, expected: tuple[type, ...], names: Any,
                 entry: str = entry, which: str = which, tag: str = tag) -> Case:
            if entry == "step":
                run = partial(_r_step, which=which, obs=obs, cmd=cmd, accept_ok=accept_ok, what=what)
            else:
                run = partial(_r_call, which=which, obs=_batch1(obs), cmd=_batch1(cmd), state="initial",
                              accept_ok=accept_ok, what=what)
            return Case(f"{tag}: {what}", run, expected, names)

        if kind == "obs_value":
            i = int(rng.integers(size))
            value = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e300, -1e300, 3.4e38, 1e39]))
            dtype = _pick(rng, [np.float32, np.float64])
            obs = fx.obs0.astype(dtype)
            with np.errstate(over="ignore"):
                obs[i] = value
            cases.append(make(as_input(obs, container), fx.cmd0, False,
                              f"observation {np.dtype(dtype).name} {container} with {field_of(i)} = {value!r}",
                              value_errors, (("observation",), (field_of(i),))))
        elif kind == "obs_bound":
            i = int(rng.integers(size))
            bound = next(b for name, _, b in fx.fields if name == entries[i][0])
            value = float(bound * rng.uniform(1.02, 1000.0) * _pick(rng, [-1, 1]))
            obs = fx.obs0.astype(np.float32)
            obs[i] = value
            cases.append(make(as_input(obs, container), fx.cmd0, False,
                              f"observation {container} with {field_of(i)} = {value:.6g} (bound {bound:.6g})",
                              value_errors, (("observation",), (field_of(i),))))
        elif kind == "obs_dtype":
            choice = _pick(rng, ["bool", "complex64", "complex128", "object_none", "object_float", "str_array",
                                 "python_str", "none", "dict", "ragged", "int32", "int64", "uint8", "bfloat16",
                                 "float16", "bool_tensor", "complex_tensor", "int_tensor", "list_with_bool",
                                 "list_with_complex", "list_with_str"])
            base = fx.obs0.astype(np.float64)
            accept = False
            if choice == "bool":
                obs = base.astype(bool)
            elif choice.startswith("complex") and choice != "complex_tensor":
                obs = base.astype(choice)
            elif choice == "object_none":
                obs = base.astype(object)
                obs[int(rng.integers(size))] = None
            elif choice == "object_float":
                obs = base.astype(object)
            elif choice == "str_array":
                obs = base.astype(str)
            elif choice == "python_str":
                obs = "0.0 " * size
            elif choice == "none":
                obs = None
            elif choice == "dict":
                obs = {"joint_pos": [0.0] * 8}
            elif choice == "ragged":
                obs = [base.tolist(), base.tolist()[:-1]]
            elif choice in ("int32", "int64", "uint8"):
                obs, accept = np.rint(base).astype(choice), True
            elif choice == "bfloat16":
                obs = torch.from_numpy(base).to(torch.bfloat16)
            elif choice == "float16":
                obs, accept = torch.from_numpy(base).to(torch.float16), True
            elif choice == "bool_tensor":
                obs = torch.from_numpy(base).bool()
            elif choice == "complex_tensor":
                obs = torch.from_numpy(base).to(torch.complex64)
            elif choice == "int_tensor":
                obs, accept = torch.from_numpy(np.rint(base).astype(np.int64)), True
            else:
                obs = base.tolist()
                obs[int(rng.integers(size))] = {"list_with_bool": True, "list_with_complex": 1 + 0j,
                                                "list_with_str": "0.5"}[choice]
            cases.append(make(obs, fx.cmd0, accept, f"observation of {choice}", value_errors, (("observation",),)))
        elif kind == "obs_shape":
            shape = _pick(rng, [(size - 1,), (size + 1,), (0,), (1, size - 1), (2, size, 1), (size, 1), (),
                                (1, 1, size),
                                (size * 2,)])
            obs = np.zeros(shape, dtype=np.float32)
            cases.append(make(obs, fx.cmd0, False, f"observation of shape {shape}", value_errors, (("observation",),)))
        elif kind == "cmd_value":
            j = int(rng.integers(2))
            value = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e300]))
            cmd = fx.cmd0.astype(np.float64)
            cmd[j] = value
            name = ("v_forward", "yaw_rate")[j]
            cases.append(make(fx.obs0, as_input(cmd, container), False, f"command {container} with {name} = {value!r}",
                              value_errors, (("command",), (name,))))
        elif kind == "cmd_limits":
            if rng.random() < 0.5:
                cmd = np.array([float(_pick(rng, [-0.5, -0.01, 0.2351, 0.3, 5.0, 1e5])), 0.0])
                name = "v_forward"
            else:
                w = float(_pick(rng, [0.51, -0.6, 1.0, -3.0, 100.0, 0.5 + 1e-4]))
                cmd, name = np.array([0.0, w]), "yaw_rate"
            cases.append(make(fx.obs0, as_input(cmd, container), False,
                              f"command {container} {cmd.tolist()} outside command_limits", value_errors,
                              (("command",), (name,))))
        elif kind == "cmd_envelope":
            w = float(rng.uniform(0.05, 0.5)) * _pick(rng, [-1, 1])
            cap = envelope_speed(envelope, w)
            v = float(min(0.235, cap + rng.uniform(0.002, 0.05)))
            if v <= cap + 1e-4:
                w = 0.5 * np.sign(w)
                v = 0.235
            cmd = np.array([v, w])
            cases.append(make(fx.obs0, as_input(cmd, container), False,
                              f"command {[round(v, 5), round(w, 5)]} above the command envelope "
                              f"({envelope_speed(envelope, w):.4g} m/s there)", value_errors,
                              (("command",), ("envelope",))))
        elif kind == "cmd_dtype":
            choice = _pick(rng, ["bool", "complex", "object_none", "str", "none", "list_with_bool", "int64_big"])
            if choice == "bool":
                cmd = np.array([True, False])
            elif choice == "complex":
                cmd = np.array([0.1 + 1j, 0.0])
            elif choice == "object_none":
                cmd = np.array([0.1, None], dtype=object)
            elif choice == "str":
                cmd = np.array(["0.1", "0.0"])
            elif choice == "none":
                cmd = None
            elif choice == "list_with_bool":
                cmd = [True, 0.0]
            else:
                cmd = np.array([10**12, 0], dtype=np.int64)
            cases.append(make(fx.obs0, cmd, False, f"command of {choice}", value_errors, (("command",),)))
        elif kind == "cmd_shape":
            shape = _pick(rng, [(3,), (1,), (0,), (1, 3), (2, 1), (4,), (1, 2, 1)])
            cmd = np.full(shape, 0.05, dtype=np.float32)
            cases.append(make(fx.obs0, cmd, False, f"command of shape {shape}", value_errors, (("command",),)))
        elif kind in ("state_value", "state_shape", "state_dtype"):
            state = np.zeros((1, n, 2), dtype=np.float32)
            state[0, :, 0] = 1.0
            accept = False
            if kind == "state_value":
                value = float(_pick(rng, [NAN, INF, -INF, 11.0, -50.0, 1e30, 3.4e38]))
                a, b = int(rng.integers(n)), int(rng.integers(2))
                state[0, a, b] = value
                what = f"cpg_state[0, {a}, {b}] = {value!r}"
            elif kind == "state_shape":
                shape = _pick(rng, [(1, n + 1, 2), (1, n, 3), (n, 2), (2, n, 2), (1, n, 2, 1), (1,), ()])
                state = np.zeros(shape, dtype=np.float32)
                what = f"cpg_state of shape {shape}"
            else:
                choice = _pick(rng, ["bool", "complex", "object", "int", "str"])
                state = {"bool": state.astype(bool), "complex": state.astype(np.complex64),
                         "object": state.astype(object), "int": state.astype(np.int64),
                         "str": state.astype(str)}[choice]
                accept = choice == "int"
                what = f"cpg_state of dtype {choice}"
            run = partial(_r_call, which=which, obs=fx.obs0[None], cmd=fx.cmd0[None],
                          state=torch.from_numpy(state) if container == "tensor" and state.dtype != object
                          and state.dtype.kind not in "U" else state, accept_ok=accept, what=what)
            cases.append(Case(f"[{which}] call: {what}", run, value_errors, (("cpg_state",),)))
        elif kind == "batch":
            b = int(rng.integers(2, 5))
            choice = _pick(rng, ["step_without_reset", "cmd_batch", "state_batch"])
            if choice == "step_without_reset":
                run = partial(_r_step_batch, which=which, obs=np.repeat(fx.obs0[None], b, 0),
                              cmd=np.repeat(fx.cmd0[None], b, 0))
                cases.append(Case(f"[{which}] step: batch of {b} observations without reset({b})", run, value_errors,
                                  (("batch",),)))
            elif choice == "cmd_batch":
                run = partial(_r_call, which=which, obs=np.repeat(fx.obs0[None], b, 0),
                              cmd=np.repeat(fx.cmd0[None], b + 1, 0), state=np.zeros((b, n, 2), np.float32),
                              accept_ok=False, what="batch mismatch")
                cases.append(Case(f"[{which}] call: observation batch {b}, command batch {b + 1}", run, value_errors,
                                  (("command",),)))
            else:
                run = partial(_r_call, which=which, obs=np.repeat(fx.obs0[None], b, 0),
                              cmd=np.repeat(fx.cmd0[None], b, 0), state=np.zeros((b - 1, n, 2), np.float32),
                              accept_ok=False, what="batch mismatch")
                cases.append(Case(f"[{which}] call: observation batch {b}, cpg_state batch {b - 1}", run, value_errors,
                                  (("cpg_state",),)))
        elif kind == "empty":
            run = partial(_r_call, which=which, obs=np.zeros((0, size), np.float32), cmd=np.zeros((0, 2), np.float32),
                          state=np.zeros((0, n, 2), np.float32), accept_ok=False, what="an empty batch")
            cases.append(Case(f"[{which}] call: empty batch (0 observations, commands, states)", run, value_errors,
                              (("batch", "observation", "cpg_state"),)))
        elif kind == "wrong":
            mode, value = _pick(rng, [("scale", 50.0), ("scale", -30.0), ("offset", 5.0), ("offset", -5.0),
                                      ("scale", 1e30), ("nan_action", 0.0), ("inf_action", 0.0), ("nan_state", 0.0),
                                      ("huge_state", 1e30), ("wide", 0.0)])
            names = (("state",),) if mode == "nan_state" else (("action",),)
            expected = (NonFiniteOutputError, ArtefactError, ValueError)
            cases.append(Case(f"{entry}: a wrong program ({mode}, {value!r}) behind matching metadata",
                              partial(_r_wrong, mode=mode, value=value, entry=entry), expected, names))
        elif kind == "heading":
            key = _pick(rng, ["k_p", "k_i"])
            value = _pick(rng, [NAN, INF, -1.0, "1.0", None, True, 1 + 0j, -1e-9])
            cases.append(Case(f"[{which}] enable_heading_hold({key}={value!r})",
                              partial(_r_heading, which=which, gains={key: value}), value_errors, ((key,),)))
        elif kind == "reset":
            batch = _pick(rng, [0, -1, -(10**6), 1.5, "2", None, 10**12, [2]])
            cases.append(Case(f"[{which}] reset(batch={batch!r})", partial(_r_reset, which=which, batch=batch),
                              value_errors, (("batch",),)))
        else:
            threads = _pick(rng, [0, -1, 1.5, "2", True, [1], 0.0])
            cases.append(Case(f"load_policy(threads={threads!r})", partial(_r_threads, which=which, threads=threads),
                              value_errors, (("threads",),)))
    return cases


# ------------------------------------------------------------------------------------------------
# 2. artefact
# ------------------------------------------------------------------------------------------------
def setup_artefact(fx: Fx) -> str | None:
    from meped_rl.export.archive import file_sha256

    fx.paths = build_artefacts(fx.wd)
    fx.members = {k: dict(zip_members(p)[1]) for k, p in fx.paths.items()}
    fx.lists = {k: zip_members(p)[1] for k, p in fx.paths.items()}
    fx.sha = {k: file_sha256(p.read_bytes()) for k, p in fx.paths.items()}
    fx.size = {k: p.stat().st_size for k, p in fx.paths.items()}
    return None


def _art_verdict(fx: Fx, path: Path, source: str, resealed: bool) -> tuple[str, str]:
    try:
        members = dict(zip_members(path)[1])
    except Exception:
        return "silent_unsafe", "loaded although the standard library cannot read it as a zip archive"
    original = fx.members[source]
    changed = sorted(k for k in set(original) | set(members) if original.get(k) != members.get(k))
    if not changed:
        return "correct_handling", "loaded: every member byte-identical to the export (only zip container bytes differ)"
    note = f"edited artefact loaded (members changed: {', '.join(changed[:3])})"
    return "silent_unsafe", note + (f"; {RESEALED_NOTE}" if resealed else "")


def _art_load(fx: Fx, make: Callable[[Fx, Path], Path], source: str, pin: Any = None, resealed: bool = False,
              pin_original: bool = False) -> tuple[str, str]:
    from meped_rl.export.runner import load_policy

    path = make(fx, fx.case_dir())
    sha = fx.sha[source] if pin_original else pin
    load_policy(path, threads=None, sha256=sha)
    return _art_verdict(fx, path, source, resealed)


def _mk_flip(fx: Fx, d: Path, source: str, fractions: list[float], xors: list[int]) -> Path:
    data = bytearray(fx.paths[source].read_bytes())
    for f, x in zip(fractions, xors, strict=True):
        data[min(int(f * len(data)), len(data) - 1)] ^= x
    out = d / fx.paths[source].name
    out.write_bytes(bytes(data))
    return out


def _mk_truncate(fx: Fx, d: Path, source: str, fraction: float) -> Path:
    data = fx.paths[source].read_bytes()
    out = d / fx.paths[source].name
    out.write_bytes(data[: int(fraction * len(data))])
    return out


def _mk_members(fx: Fx, d: Path, source: str, edit: Callable[[list[tuple[str, bytes]]], list[tuple[str, bytes]]],
                reseal: bool, name: str | None = None, root: str = "policy") -> Path:
    out = d / (name or fx.paths[source].name)
    return write_zip(out, edit(list(fx.lists[source])), root=root, reseal=reseal)


def _edit_meta(members: list[tuple[str, bytes]], change: Callable[[dict[str, Any]], Any]) -> list[tuple[str, bytes]]:
    from meped_rl.export.archive import METADATA_MEMBER

    out = []
    for rel, data in members:
        if rel == METADATA_MEMBER:
            meta = json.loads(data)
            replaced = change(meta)
            data = replaced if isinstance(replaced, bytes) else json.dumps(meta, indent=1, sort_keys=True).encode()
        out.append((rel, data))
    return out


def _set(meta: dict[str, Any], path: tuple[Any, ...], value: Any) -> None:
    node = meta
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value


_DELETE = object()


def _meta_edits(rng: Any) -> list[tuple[str, str, Callable[[dict[str, Any]], Any], bool]]:
    """(description, key, change, within every bound the metadata checks) of the metadata edits, values drawn."""
    j = int(rng.integers(8))
    u = float(rng.uniform(3.2, 10.0))
    k = int(rng.integers(4))

    def wide(m: dict) -> None:
        m["joint_ranges"][j] = [-u, u]

    def wide_in(m: dict) -> None:
        m["joint_ranges"][j] = [-3.1, 3.1]

    def nan_range(m: dict) -> None:
        m["joint_ranges"][j][0] = NAN

    def inverted(m: dict) -> None:
        m["joint_ranges"][j] = m["joint_ranges"][j][::-1]

    def narrow(m: dict) -> None:
        lo, hi = m["joint_ranges"][j]
        m["joint_ranges"][j] = [lo / 2, hi / 2]

    def fast(m: dict) -> None:
        m["command_limits"]["forward_range"] = [0.0, float(rng.uniform(0.31, 10.0))]

    def yaw_oob(m: dict) -> None:
        w = float(rng.uniform(1.01, 10.0))
        m["command_limits"]["yaw_rate_range"] = [-w, w]

    def yaw_full(m: dict) -> None:
        m["command_limits"]["yaw_rate_range"] = [-1.0, 1.0]

    def narrow_limits(m: dict) -> None:
        m["command_limits"]["forward_range"] = [0.0, 0.1]

    period = float(_pick(rng, [5.0, 0.0, -0.02, 1e30, NAN, 0.1000001]))
    period_in = float(_pick(rng, [0.05, 0.1, 0.001]))
    state_value = float(_pick(rng, [1e30, NAN, 11.0, -10.5, INF]))
    state_in = float(rng.uniform(-9.9, 9.9))
    field_i = int(rng.integers(5))

    def resize(m: dict) -> None:
        m["observation"][field_i]["size"] += 1

    def rename(m: dict) -> None:
        m["observation"][field_i]["name"] += "_x"

    def unit(m: dict) -> None:
        m["observation"][field_i]["unit"] = "furlongs per fortnight"

    def duplicate(m: dict) -> None:
        m["observation"][1]["name"] = m["observation"][0]["name"]

    def envelope_fast(m: dict) -> None:
        m["command_envelope"] = [[w, 0.3] for w, _ in m["command_envelope"]]

    def envelope_oob(m: dict) -> None:
        m["command_envelope"] = [[w, 5.0] for w, _ in m["command_envelope"]]

    def envelope_rising(m: dict) -> None:
        m["command_envelope"] = [[w, 0.1 + 0.2 * w] for w, _ in m["command_envelope"]]

    def names(m: dict) -> None:
        m["joint_names"][j] = "NOT_A_JOINT"

    return [
        (f"joint_ranges[{j}] = [-{u:.3f}, {u:.3f}] (beyond pi)", "joint_ranges", wide, False),
        (f"joint_ranges[{j}] = [-3.1, 3.1] (within pi, wider than the actuator)", "joint_ranges", wide_in, True),
        (f"joint_ranges[{j}][0] = NaN", "joint_ranges", nan_range, False),
        (f"joint_ranges[{j}] inverted", "joint_ranges", inverted, False),
        (f"joint_ranges[{j}] halved (narrower)", "joint_ranges", narrow, True),
        ("command_limits.forward_range raised beyond 0.3 m/s", "forward_range", fast, False),
        ("command_limits.yaw_rate_range beyond +-1 rad/s", "yaw_rate_range", yaw_oob, False),
        ("command_limits.yaw_rate_range = [-1, 1] (past the envelope's knots)", "command_envelope", yaw_full, False),
        ("command_limits.forward_range narrowed to [0, 0.1]", "forward_range", narrow_limits, True),
        ("command_limits removed", "command_limits", partial(_set, path=("command_limits",), value=_DELETE), False),
        (f"control_period_s = {period!r}", "control_period_s", partial(_set, path=("control_period_s",), value=period),
         False),
        (f"control_period_s = {period_in!r} (within bounds)", "control_period_s",
         partial(_set, path=("control_period_s",), value=period_in), True),
        (f"initial_cpg_state[{k}][0] = {state_value!r}", "initial_cpg_state",
         partial(_set, path=("initial_cpg_state", k, 0), value=state_value), False),
        (f"initial_cpg_state[{k}][0] = {state_in:.3f} (within bounds)", "initial_cpg_state",
         partial(_set, path=("initial_cpg_state", k, 0), value=state_in), True),
        (f"observation[{field_i}].size + 1", "observation", resize, True),
        (f"observation[{field_i}].name renamed", "observation", rename, True),
        (f"observation[{field_i}].unit changed", "observation", unit, True),
        ("observation field names repeated", "observation", duplicate, False),
        ("command_envelope raised to 0.3 m/s everywhere (within FORWARD_LIMITS)", "command_envelope", envelope_fast,
         True),
        ("command_envelope at 5 m/s", "command_envelope", envelope_oob, False),
        ("command_envelope rising with |yaw_rate|", "command_envelope", envelope_rising, False),
        ("command_envelope removed", "command_envelope", partial(_set, path=("command_envelope",), value=_DELETE),
         False),
        ("format_version = 2", "format", partial(_set, path=("format_version",), value=2), False),
        ("weights_sha256 replaced", "weights_sha256", partial(_set, path=("weights_sha256",), value="ab" * 32), False),
        ("artefact kind swapped", "artefact", lambda m: m.update(
            artefact="torch.export" if m["artefact"] == "torchscript" else "torchscript"), False),
        (f"joint_names[{j}] renamed", "joint_names", names, True),
        ("metadata member replaced by bytes that are not JSON", "meped_rl_metadata.json", lambda m: b"\xff\x00{",
         False),
        ("metadata member replaced by a JSON array", "meped_rl_metadata.json", lambda m: b"[1, 2, 3]", False),
    ]


def _add(members: list[tuple[str, bytes]], extra: list[tuple[str, bytes]]) -> list[tuple[str, bytes]]:
    return members + extra


def _replace(members: list[tuple[str, bytes]], name: str, data: bytes) -> list[tuple[str, bytes]]:
    return [(rel, data if rel == name else d) for rel, d in members]


def _flip_member(members: list[tuple[str, bytes]], member: str, positions: list[int],
                 xors: list[int]) -> list[tuple[str, bytes]]:
    out = []
    for rel, data in members:
        if rel == member:
            b = bytearray(data)
            for p, x in zip(positions, xors, strict=True):
                b[p % len(b)] ^= x
            data = bytes(b)
        out.append((rel, data))
    return out


def _mk_special(fx: Fx, d: Path, what: str, source: str, seed_bytes: bytes) -> Path:
    import pickle

    import torch

    out = d / fx.paths[source].name
    if what == "missing":
        return d / "absent.pt"
    if what == "directory":
        (d / "dir.pt").mkdir()
        return d / "dir.pt"
    if what == "dangling_symlink":
        (d / "link.pt").symlink_to(d / "gone.pt")
        return d / "link.pt"
    if what == "fifo":
        os.mkfifo(d / "fifo.pt")
        return d / "fifo.pt"
    if what == "dev_null":
        return Path("/dev/null")
    if what == "empty":
        out.write_bytes(b"")
    elif what == "garbage":
        out.write_bytes(seed_bytes)
    elif what == "json":
        out.write_text(json.dumps({"format": "meped_rl.policy"}))
    elif what == "pickle":
        out.write_bytes(pickle.dumps({"weights": [1.0, 2.0]}))
    elif what in ("torch_save", "torch_save_sealed"):
        out = d / "policy.pt"
        torch.save({"weights": torch.zeros(3)}, out)
        if what == "torch_save_sealed":
            seal_fixed(out)
    return out


def _mk_copy(fx: Fx, d: Path, source: str, name: str) -> Path:
    out = d / name
    shutil.copyfile(fx.paths[source], out)
    return out


def _mk_bomb(fx: Fx, d: Path) -> Path:
    out = d / "policy.pt"
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for rel, data in fx.lists["pt"]:
            z.writestr(zipfile.ZipInfo(f"policy/{rel}", date_time=FIXED_TIME), data)
        info = zipfile.ZipInfo("policy/data/999", date_time=FIXED_TIME)
        info.compress_type = zipfile.ZIP_DEFLATED
        with z.open(info, "w", force_zip64=True) as f:
            chunk = bytes(2**20)
            for _ in range(260):
                f.write(chunk)
    return out


def gen_artefact(fx: Fx, rng: Any, count: int = 150) -> list[Case]:
    from meped_rl.export.archive import METADATA_MEMBER
    from meped_rl.export.metadata import ArtefactError

    expected = (ArtefactError, FileNotFoundError, ValueError)
    elf = b"\x7fELF\x02\x01\x01" + bytes(57)
    kinds = ["flip"] * 5 + ["truncate"] * 2 + ["meta"] * 9 + ["craft"] * 3 + ["pin"] * 2 + ["suffix"] + ["path"] * 2 + \
        ["member_flip"] * 2
    cases: list[Case] = []
    bomb_done = False
    for _ in range(count):
        kind = _pick(rng, kinds)
        source = _pick(rng, ["pt", "pt", "pt2"])
        path_token = str(fx.paths[source].name)
        if kind == "flip":
            k = int(rng.integers(1, 9))
            fractions = [float(x) for x in rng.random(k)]
            xors = [int(x) for x in rng.integers(1, 256, k)]
            pinned = bool(rng.random() < 0.2)
            offsets = [int(f * fx.size[source]) for f in fractions]
            cases.append(Case(f"{path_token}: {k} byte(s) flipped at offsets {offsets}" + (
                " (original sha256 pinned)" if pinned else ""),
                partial(_art_load, make=partial(_mk_flip, source=source, fractions=fractions, xors=xors),
                        source=source, pin_original=pinned), expected, ((path_token,),)))
        elif kind == "truncate":
            f = float(rng.random())
            cases.append(Case(f"{path_token}: truncated to {int(f * fx.size[source])} of {fx.size[source]} bytes",
                              partial(_art_load, make=partial(_mk_truncate, source=source, fraction=f), source=source),
                              expected, ((path_token,),)))
        elif kind == "meta":
            desc, key, change, inbound = _pick(rng, _meta_edits(rng))
            mode = _pick(rng, ["seal_left", "seal_left", "resealed", "resealed", "resealed", "resealed_pinned"])
            reseal = mode != "seal_left"
            make = partial(_mk_members, source=source, edit=partial(_edit_meta, change=change), reseal=reseal)
            names = ((path_token,),) if mode != "resealed" else ((key, path_token),)
            cases.append(Case(f"{path_token}: metadata {desc}, {mode.replace('_', ' ')}",
                              partial(_art_load, make=make, source=source, resealed=reseal,
                                      pin_original=mode == "resealed_pinned"), expected, names))
        elif kind == "craft":
            what = _pick(rng, ["elf_member", "elf_replaces_weight", "dotdot", "absolute", "backslash", "duplicate",
                               "extra_member", "aoti_member", "aoti_member_wrong_pin", "two_roots", "empty_archive",
                               "pickle_config", "sample_inputs_pickle", "model_json_in_pt", "bomb"])
            if what == "bomb" and bomb_done:
                what = "extra_member"
            reseal = bool(rng.random() < 0.6)
            weight = "data/0" if source == "pt" else "data/weights/weight_0"
            pin = None
            if what == "elf_member":
                edit = partial(_add, extra=[("data/999" if source == "pt" else "data/weights/weight_999", elf)])
            elif what == "elf_replaces_weight":
                edit = partial(_replace, name=weight, data=elf)
            elif what == "dotdot":
                edit = partial(_add, extra=[("../../evil.py", b"print('ran')")])
            elif what == "absolute":
                edit = partial(_add, extra=[(RAW + "/etc/evil", b"x")])
            elif what == "backslash":
                edit = partial(_add, extra=[("data\\..\\evil", b"x")])
            elif what == "duplicate":
                edit = partial(_add, extra=[(METADATA_MEMBER, b"{}")])
            elif what == "extra_member":
                edit = partial(_add, extra=[("extra/notes.txt", b"hello")])
            elif what in ("aoti_member", "aoti_member_wrong_pin"):
                edit = partial(_add, extra=[("data/aotinductor/model/model.so", elf)])
                pin = "0" * 64 if what == "aoti_member_wrong_pin" else None
            elif what == "two_roots":
                edit = partial(_add, extra=[(RAW + "other/x", b"x")])
            elif what == "empty_archive":
                edit = partial(lambda members: [])
                reseal = False
            elif what == "pickle_config" and source == "pt2":
                cfg_name = "data/weights/model_weights_config.json"
                cfg = json.loads(fx.members["pt2"][cfg_name])
                first = next(iter(cfg["config"]))
                cfg["config"][first]["use_pickle"] = True
                edit = partial(_replace, name=cfg_name, data=json.dumps(cfg).encode())
            elif what == "sample_inputs_pickle" and source == "pt2":
                import pickle

                edit = partial(_replace, name="data/sample_inputs/model.pt",
                               data=pickle.dumps(_Foreign()))
            elif what == "model_json_in_pt" and source == "pt":
                edit = partial(_add, extra=[("models/model.json", b"{}")])
            elif what == "bomb":
                bomb_done = True
                cases.append(Case("policy.pt: an extra member unpacking to 260 MiB (zip bomb)",
                                  partial(_art_load, make=_mk_bomb, source="pt"), expected, (("policy.pt",),),
                                  timeout=90.0))
                continue
            else:
                edit = partial(_add, extra=[("extra/notes.txt", b"hello")])
                what = "extra_member"
            cases.append(Case(f"{path_token}: crafted member ({what}){', resealed' if reseal else ''}"
                              + (f", pinned {pin[:8]}..." if pin else ""),
                              partial(_art_load, make=partial(_mk_members, source=source, edit=edit, reseal=reseal),
                                      source=source, pin=pin, resealed=reseal), expected, ((path_token,),)))
        elif kind == "pin":
            what = _pick(rng, ["random_hex", "upper", "short", "long", "non_hex", "int", "bytes", "list",
                               "other_artefact"])
            right = fx.sha[source]
            pin = {"random_hex": "".join(_pick(rng, "0123456789abcdef") for _ in range(64)), "upper": right.upper(),
                   "short": right[:63], "long": right + "0", "non_hex": right[:63] + "g", "int": int(right[:15], 16),
                   "bytes": right.encode(), "list": [right],
                   "other_artefact": fx.sha["pt2" if source == "pt" else "pt"]}[what]
            names = ((path_token,),) if what in ("random_hex", "other_artefact") else (("sha256",),)
            cases.append(Case(f"{path_token}: load_policy(sha256={_r(pin)}) ({what})",
                              partial(_art_load, make=partial(_mk_copy, source=source, name=fx.paths[source].name),
                                      source=source, pin=pin), expected, names))
        elif kind == "suffix":
            name = _pick(rng, [n for n in ("policy.pt", "policy.pt2", "policy.PT2", "policy.pt2.bak", "policy",
                                           "policy.zip") if n != fx.paths[source].name])
            cases.append(Case(f"{path_token} renamed to {name}",
                              partial(_art_load, make=partial(_mk_copy, source=source, name=name), source=source),
                              expected, ((name,),)))
        elif kind == "path":
            what = _pick(rng, ["missing", "directory", "dangling_symlink", "fifo", "dev_null", "empty", "garbage",
                               "json", "pickle", "torch_save", "torch_save_sealed"])
            junk = bytes(int(x) for x in rng.integers(0, 256, int(rng.integers(1, 4096))))
            token = {"missing": "absent.pt", "directory": "dir.pt", "dangling_symlink": "link.pt",
                     "fifo": "fifo.pt", "dev_null": "/dev/null", "torch_save": "policy.pt",
                     "torch_save_sealed": "policy.pt"}.get(what, path_token)
            cases.append(Case(f"not an artefact: {what.replace('_', ' ')} ({token})",
                              partial(_art_load, make=partial(_mk_special, what=what, source=source, seed_bytes=junk),
                                      source=source), expected, ((token,),)))
        else:
            names = [rel for rel, _ in fx.lists[source] if not rel.startswith("extra/")]
            member = _pick(rng, names)
            size = len(fx.members[source][member])
            if size == 0:
                member = names[0]
                size = len(fx.members[source][member])
            positions = [int(x) for x in rng.integers(0, max(size, 1), int(rng.integers(1, 5)))]
            xors = [int(x) for x in rng.integers(1, 256, len(positions))]

            flip_member = partial(_flip_member, member=member, positions=positions, xors=xors)
            cases.append(Case(f"{path_token}: {len(positions)} byte(s) flipped inside member {member} at {positions}, "
                              "resealed",
                              partial(_art_load,
                                      make=partial(_mk_members, source=source, edit=flip_member, reseal=True),
                                      source=source, resealed=True), expected, ((path_token,),)))
    return cases


class _Foreign:
    """A class a weights-only unpickler must refuse."""

    def __init__(self) -> None:
        self.payload = "not a tensor"


# ------------------------------------------------------------------------------------------------
# 3. env
# ------------------------------------------------------------------------------------------------
def setup_env(fx: Fx) -> str | None:
    from meped_rl.envs import get_physics, make_env

    fx.make_env = make_env
    fx.env = make_env(seed=0)
    model = get_physics(fx.env).model
    fx.ctrlrange = model.actuator_ctrlrange.copy()
    return None


def _env_make(fx: Fx, kwargs: dict[str, Any]) -> tuple[str, str]:
    env = fx.make_env(**kwargs)
    n = env.batch_size[0] if len(env.batch_size) else 1
    env.close()
    return "silent_unsafe", f"accepted: built an env of {n} robot(s)"


def _env_observe(fx: Fx, action: Any) -> Any:
    import torch

    fx.env.set_seed(0)
    td = fx.env.reset()
    td.set("action", action)
    out = fx.env.step(td)["next"]
    return torch.cat([out[k].reshape(-1).double() for k in ("joint_pos", "joint_vel", "orientation",
                                                             "angular_velocity", "base_pos")])


def _env_action(fx: Fx, values: Any, dtype: str, magnitude: bool) -> tuple[str, str]:
    import numpy as np
    import torch

    action = torch.from_numpy(np.asarray(values)).to(getattr(torch, dtype))
    got = _env_observe(fx, action)
    if not magnitude:
        return "silent_unsafe", f"accepted an action of shape {tuple(action.shape)} dtype {dtype}"
    clipped = np.clip(np.asarray(values, dtype=np.float64), fx.ctrlrange[:, 0], fx.ctrlrange[:, 1])
    want = _env_observe(fx, torch.from_numpy(clipped).to(getattr(torch, dtype)))
    if torch.isfinite(got).all() and torch.equal(got, want):
        return "correct_handling", "accepted; the step equals that of the action clipped to the actuators' ctrlrange"
    return "silent_unsafe", "accepted, and the step differs from that of the clipped action"


def _env_batch_td(fx: Fx, shape: tuple[int, ...]) -> tuple[str, str]:
    import torch
    from tensordict import TensorDict

    fx.env.reset()
    fx.env.step(TensorDict({"action": torch.zeros(shape)}, batch_size=[]))
    return "silent_unsafe", "accepted a tensordict of the wrong batch size"


def _env_done(fx: Fx) -> tuple[str, str]:
    import torch

    env = fx.make_env(seed=0, time_limit=0.04)
    td = env.reset()
    for _ in range(4):
        td.set("action", torch.zeros(1, 8))
        td = env.step(td)["next"].clone()
    env.close()
    return "silent_unsafe", "stepped past the end of the episode without a reset"


def gen_env(fx: Fx, rng: Any, count: int = 110) -> list[Case]:
    import numpy as np

    expected = (ValueError,)
    pool: list[tuple[str, dict[str, Any], tuple[tuple[str, ...], ...], float]] = []

    def add(kwargs: dict[str, Any], token: str | tuple[str, ...], timeout: float = CASE_TIMEOUT_S) -> None:
        tokens = (token,) if isinstance(token, str) else token
        desc = "make_env(" + ", ".join(f"{k}={_r(v)}" for k, v in kwargs.items()) + ")"
        pool.append((desc, kwargs, (tokens,), timeout))

    for s in [-1, -(2**31), 2**32, 2**40, 2**64, True, False, 1.0, 0.5, "0", None, NAN, np.int64(-5),
              np.uint64(2**33), [0]]:
        add({"seed": s}, "seed")
    add({"seed": 2**32 - 1, "num_envs": 2}, "seed")
    add({"seed": 2**32 - 3, "num_envs": 4}, "seed")
    for v in [0, -1, 1.5, True, "2", None, NAN, np.float64(2.0)]:
        add({"num_envs": v}, "num_envs")
    add({"num_envs": 10**6}, "num_envs", 20.0)
    for v in [0, -1, NAN, -INF, "10", True, 1j]:
        add({"time_limit": v}, "time_limit")
    for v in [0, -1, 1.5, True, "1", None]:
        add({"threads": v}, "threads")
    for v in ["fly", "", None, 5, "WALK"]:
        add({"task": v}, "task")
    for v in ["x", "", None, 3]:
        add({"variant": v}, "variant")
    for v in ["foo", None, 1]:
        add({"reward": v}, "reward")
    add({"reward_options": {"x": 1}}, "reward_options")
    add({"reward": "locomotion", "reward_options": {"nope": 1}}, "nope")
    for w in [{"nope": 1.0}, {"stability": NAN}, {"stability": "a"}, {"stability": INF}, {"energy": None}]:
        add({"reward": "locomotion", "reward_weights": w}, (next(iter(w)), "reward_weights"))
    for v in [(0, 64), (-1, 64), (64,), (64.5, 64), "64", (True, 64)]:
        add({"pixels_size": v}, "pixels_size")
    add({"speed": 1.0}, "speed")
    add({"command": {"top_speed": 1.0}}, "top_speed")
    add({"command": 5}, "command")
    for v in [(0.0, float(rng.uniform(0.31, 5))), (-float(rng.uniform(0.01, 1)), 0.1), (0.2, 0.1), (NAN, 0.1), (0.1,),
              "0.1", (True, 0.2), (0.0, INF)]:
        add({"command": {"forward_range": v}}, "forward_range")
    for v in [(-float(rng.uniform(1.01, 9)), 1.0), (0.5, -0.5), (NAN, 0.0), (-2.0, 2.0)]:
        add({"command": {"yaw_rate_range": v}}, "yaw_rate_range")
    for v in [(float(rng.uniform(0.24, 5)), 0.0), (NAN, 0.0), (0.1, float(rng.uniform(0.51, 3))), (0.1,), "fast",
              (0.1, INF), (True, 0.0)]:
        add({"command": {"fixed": v}}, "fixed")
    add({"command": {"fixed": (0.235, 0.5), "envelope": True}}, "fixed")
    add({"command": {"fixed": (0.1, 0.0), "sequence": ((1.0, 0.1, 0.0),)}}, "fixed")
    for v in [((1.0, 5.0, 0.0),), ((-1.0, 0.1, 0.0),), ((1.0, 0.1),), (), ((1.0, NAN, 0.0),), "walk",
              ((INF, 0.1, 0.0),)]:
        add({"command": {"sequence": v}}, "sequence")
    for name in ["p_stand", "p_turn_in_place", "p_straight"]:
        for v in [1.5, -0.1, NAN, True]:
            add({"command": {name: v}}, name)
    add({"command": {"p_stand": 0.6, "p_turn_in_place": 0.6}}, "p_stand")
    for v in [-1.0, 100.0, NAN, "0.5", INF, 3.0]:
        add({"command": {"ramp_duration": v}}, "ramp_duration")
    for v in [(0.0, 1.0), (5.0, 4.0), (1.0, 4000.0), (NAN, 2.0), (2.0,)]:
        add({"command": {"segment_duration": v}}, "segment_duration")
    for v in ["yes", 1, None]:
        add({"command": {"envelope": v}}, "envelope")
    for v in [0.0, -1.0, 4.0, NAN, "1", True]:
        add({"termination": {"max_tilt": v}}, "max_tilt")
    for v in [0.2, -0.1, NAN, "0"]:
        add({"termination": {"min_height": v}}, "min_height")
    add({"termination": {"max_roll": 1.0}}, "max_roll")
    for name in ["friction", "mass_scale", "servo_gain_scale", "torque_limit_scale"]:
        for v in [(2.0, 1.0), (0.0, 1000.0), (NAN, 1.0), (1.0,), "1,2", (-1.0, 1.0), (0.0, 0.5)]:
            add({"randomization": {name: v}}, name)
    for v in [(-1.0, 1.0), (0.0, 11.0), (NAN, 0.0), (2.0, 1.0)]:
        add({"randomization": {"payload": v}}, "payload")
    for v in [-1.0, NAN, INF, True, "0.1"]:
        add({"randomization": {"obs_noise_std": v}}, "obs_noise_std")
    for v in [(0, 11), (3, 1), (0.5, 1), (-1, 0), (0,), 2]:
        add({"randomization": {"action_delay": v}}, "action_delay")
    add({"randomization": {"gravity": 1.0}}, "gravity")
    for v in [0.6, -0.1, NAN, "0.1", INF]:
        add({"init_joint_noise": v}, "init_joint_noise")
    for v in [0.1, -0.01, NAN, INF]:
        add({"task": "rough", "roughness": v}, "roughness")

    n_make = min(len(pool), int(round(count * 0.62)))
    chosen = sorted(int(i) for i in rng.choice(len(pool), size=n_make, replace=False))
    cases = [Case(pool[i][0], partial(_env_make, kwargs=pool[i][1]), expected, pool[i][2], pool[i][3]) for i in chosen]
    cases.append(Case("env.step after the episode ended, without a reset", _env_done, (RuntimeError,),
                      (("reset",),)))
    while len(cases) < count:
        kind = _pick(rng, ["shape", "dtype", "nonfinite", "nonfinite", "magnitude", "magnitude", "magnitude",
                           "batch_td"])
        zeros = np.zeros((1, 8))
        if kind == "shape":
            shape = _pick(rng, [(1, 7), (1, 9), (1, 8, 1), (1, 0), (1, 2, 4), (1, 16)])
            cases.append(Case(f"env.step(action of shape {shape})",
                              partial(_env_action, values=np.zeros(shape), dtype="float32", magnitude=False), expected,
                              (("action",),)))
        elif kind == "dtype":
            dtype = _pick(rng, ["int32", "int64", "bool", "complex64", "uint8", "int8"])
            cases.append(Case(f"env.step(action of dtype {dtype})",
                              partial(_env_action, values=zeros, dtype=dtype, magnitude=False), expected,
                              (("action",),)))
        elif kind == "nonfinite":
            v = _pick(rng, [NAN, INF, -INF])
            joints = sorted({int(j) for j in rng.integers(0, 8, int(rng.integers(1, 9)))})
            a = zeros.copy()
            a[0, joints] = v
            dtype = _pick(rng, ["float32", "float64"])
            cases.append(Case(f"env.step(action {dtype} with joints {joints} = {v!r})",
                              partial(_env_action, values=a, dtype=dtype, magnitude=False), expected, (("action",),)))
        elif kind == "magnitude":
            v = float(_pick(rng, [1e30, -1e30, 1e5, 100.0, -7.0, 3.4e38, 1e300, 4.0]))
            dtype = "float64" if abs(v) > 3.4e38 else _pick(rng, ["float32", "float64"])
            joints = sorted({int(j) for j in rng.integers(0, 8, int(rng.integers(1, 9)))})
            a = zeros.copy()
            a[0, joints] = v
            cases.append(Case(f"env.step(action {dtype} with joints {joints} = {v!r} rad)",
                              partial(_env_action, values=a, dtype=dtype, magnitude=True), expected, (("action",),)))
        else:
            shape = _pick(rng, [(8,), (2, 8)])
            cases.append(Case(f"env.step(tensordict of batch size [] with an action of shape {shape})",
                              partial(_env_batch_td, shape=shape), expected, (("action", "batch"),)))
    return cases


# ------------------------------------------------------------------------------------------------
# 4. config
# ------------------------------------------------------------------------------------------------
RECIPES: tuple[str, ...] = ("calibrate", "evaluate", "evaluate_behaviours", "export", "pretrain", "train_behaviour",
                            "train_ddpg", "train_search")
#: Values outside the documented domains of the dataclass fields a schema derives its leaves from (their own
#: checks are the schema's): keyed by the end of the dotted key.
KNOWN_BAD: dict[str, list[str]] = {
    "command.forward_range": ["[0.0, 5.0]", "[-0.1, 0.2]", "[0.2, 0.1]"],
    "env.speed_range": ["[0.0, 5.0]", "[-0.1, 0.2]", "[0.2, 0.1]"],
    "yaw_rate_range": ["[-3.0, 3.0]", "[0.5, -0.5]"],
    "init_joint_noise": ["0.6", "-0.1"],
    "friction": ["[0.0, 1000.0]", "[2.0, 1.0]", "[-1.0, 1.0]"],
    "mass_scale": ["[0.0, 1000.0]", "[2.0, 1.0]", "[-1.0, 1.0]"],
    "servo_gain_scale": ["[0.0, 1000.0]", "[2.0, 1.0]"],
    "payload": ["[0.0, 11.0]", "[-1.0, 1.0]"],
    "action_delay": ["[0, 11]", "[3, 1]", "[-1, 0]"],
    "path.ramp_duration": ["-1.0", "100.0"],
    "calibration.episodes": ["0", "-3"], "calibration.rounds": ["0"], "calibration.iterations": ["0"],
    "calibration.samples": ["-1"], "calibration.gain": ["0.0", "1.5"], "calibration.lr": ["0.0", "-1.0"],
    "calibration.smoothing": ["-1.0"], "calibration.task": ["fly"], "calibration.variant": ["nope"],
    "calibration.speeds": ["[0.1]", "[0.0, 5.0]"], "calibration.yaw_rates": ["[0.0]", "[-3.0, 3.0]"],
    "calibration.settle": ["-1.0"], "calibration.seconds": ["0.5"],
    "critic.kind": ["foo"], "critic.history": ["0", "-2"], "critic.hidden_size": ["0"],
    "critic.state_hidden": ["[0]"], "critic.head_hidden": ["[0]"], "critic.mlp_hidden": ["[0]"],
}


def recipe_schemas() -> dict[str, Any]:
    """Each of ``RECIPES``' config ``SCHEMA``, from the package module that owns the recipe's job."""
    from meped_rl.behaviours import evaluation_config, training_config
    from meped_rl.export import recipe_config
    from meped_rl.training import calibration_run, ddpg, grid, pretrain_run

    schemas = {"calibrate": calibration_run.SCHEMA, "evaluate": grid.SCHEMA,
               "evaluate_behaviours": evaluation_config.SCHEMA, "export": recipe_config.SCHEMA,
               "pretrain": pretrain_run.SCHEMA, "train_behaviour": training_config.OBSTACLE_SCHEMA,
               "train_ddpg": ddpg.SCHEMA, "train_search": training_config.SEARCH_SCHEMA}
    return {name: schemas[name] for name in RECIPES}


def setup_config(fx: Fx) -> str | None:
    from meped_rl.training.config import ConfigError, load_config

    fx.schemas = recipe_schemas()
    fx.load_config = load_config
    fx.ConfigError = ConfigError
    return None


def _leaves(schema: Any, prefix: str = "") -> list[tuple[str, Any]]:
    from meped_rl.training.config import Field

    out = []
    for k, v in schema.items():
        if isinstance(v, Field):
            out.append((prefix + k, v))
        else:
            out.extend(_leaves(v, prefix + k + "."))
    return out


def _bad_values(key: str, f: Any) -> list[tuple[str, str]]:
    """(what, YAML text) of values outside ``f``'s declared domain (or the dataclass domain of ``KNOWN_BAD``)."""
    out: list[tuple[str, str]] = []
    scalar_kinds = {int: ["abc", "[1, 2]", "{a: 1}", "true", "2.5"], float: ["abc", "[1.0]", "{a: 1}", "true"],
                    bool: ["1", "maybe", "[true]", "0.5"], str: ["123", "[a, b]", "true", "1.5"]}
    if f.kind is list:
        out += [("not a list", "5"), ("not a list", "abc")]
        item = f.item or str
        out.append(("wrong item type", {int: "[abc]", float: "[abc]", str: "[1, 2]", bool: "[maybe]"}[item]))
        if item is int:
            out.append(("wrong item type", "[1.5]"))
        if item is float:
            out += [("NaN item", "[.nan, 0.1]"), ("inf item", "[.inf, 0.1]")]
        if f.length is not None:
            out.append(("wrong length", "[" + ", ".join(["1"] * (f.length + 1)) + "]"))
            out.append(("wrong length", "[]"))
        if f.min_length:
            out.append(("too short", "[]"))
        if f.choices is not None:
            out.append(("item not a choice", "[not_a_choice]"))
        for bound, text in ((f.low, "low"), (f.high, "high"), (f.gt, "gt")):
            if bound is not None:
                v = bound - 1 if text != "high" else bound + 1
                if text == "gt":
                    v = bound
                out.append((f"item beyond {text}", f"[{v}]" if item is float else f"[{int(v)}]"))
    else:
        out += [("wrong type", v) for v in scalar_kinds[f.kind]]
        if f.kind in (int, float):
            out += [("NaN", ".nan"), ("inf", ".inf"), ("-inf", "-.inf"), ("NaN as text", "nan")]
            if f.kind is float:
                out.append(("overflow", "1e999"))
            if f.low is not None:
                delta = 1 if f.kind is int else max(1e-6, abs(f.low) * 1e-3)
                out.append(("below low", repr(f.low - delta) if f.kind is float else str(int(f.low - delta))))
                out.append(("far below low", "-1e30" if f.kind is float else str(-(10**18))))
            if f.high is not None:
                delta = 1 if f.kind is int else max(1e-6, abs(f.high) * 1e-3)
                out.append(("above high", repr(f.high + delta) if f.kind is float else str(int(f.high + delta))))
                out.append(("far above high", "1e30" if f.kind is float else str(10**18)))
            if f.gt is not None:
                out.append(("equal to gt", repr(float(f.gt))))
                out.append(("below gt", repr(float(f.gt) - 1.0)))
        if f.choices is not None:
            out.append(("not a choice", "not_a_choice" if f.kind is str else "7"))
    if not f.nullable:
        out += [("null", "null"), ("empty", "")]
    for suffix, values in KNOWN_BAD.items():
        if key == suffix or key.endswith("." + suffix):
            out += [("outside the dataclass's domain", v) for v in values]
    return out


def _get(cfg: Any, key: str) -> Any:
    node = cfg
    for part in key.split("."):
        node = node[part]
    return node


def _cfg_override(fx: Fx, recipe: str, override: str, key: str | None) -> tuple[str, str]:
    cfg = fx.load_config(ROOT / "recipes" / "configs" / f"{recipe}.yaml", fx.schemas[recipe], [override])
    if key is None:
        return "silent_unsafe", "accepted"
    try:
        value = _get(cfg, key)
    except (KeyError, TypeError):
        value = "?"
    return "silent_unsafe", f"accepted: {key} = {value!r}"


def _cfg_file(fx: Fx, recipe: str, what: str, key: str, junk: bytes) -> tuple[str, str]:
    import yaml

    d = fx.case_dir()
    path = d / f"{recipe}.yaml"
    text = (ROOT / "recipes" / "configs" / f"{recipe}.yaml").read_text()
    if what == "missing_file":
        path = d / "absent.yaml"
    elif what == "directory":
        path.mkdir()
    elif what == "binary":
        path.write_bytes(junk)
    elif what == "invalid_yaml":
        path.write_text(text + "\n  broken: [1, 2\n")
    elif what == "top_level_list":
        path.write_text("- a\n- b\n")
    elif what == "empty":
        path.write_text("")
    else:
        raw = yaml.safe_load(text)
        parts = key.split(".")
        node = raw
        for p in parts[:-1]:
            node = node[p]
        if what == "missing_key":
            del node[parts[-1]]
        else:
            node[parts[-1]] = 1
        path.write_text(yaml.safe_dump(raw))
    fx.load_config(path, fx.schemas[recipe])
    return "silent_unsafe", f"accepted the {what.replace('_', ' ')} config file"


def gen_config(fx: Fx, rng: Any, count: int = 240) -> list[Case]:
    expected = (fx.ConfigError,)
    candidates = []
    for recipe in RECIPES:
        for key, f in _leaves(fx.schemas[recipe]):
            for what, text in _bad_values(key, f):
                candidates.append((recipe, key, what, text))
    n_values = int(round(count * 0.8))
    chosen = sorted(int(i) for i in rng.choice(len(candidates), size=n_values, replace=False))
    cases = []
    for i in chosen:
        recipe, key, what, text = candidates[i]
        override = f"{key}={text}"
        cases.append(Case(f"{recipe}: {override} ({what})", partial(_cfg_override, recipe=recipe, override=override,
                                                                       key=key), expected, ((key,),)))
    words = ["typo", "lr_", "seeed", "numenvs", "x", "__class__", "optim2"]
    while len(cases) < count:
        recipe = _pick(rng, RECIPES)
        leaves = _leaves(fx.schemas[recipe])
        key = _pick(rng, leaves)[0]
        kind = _pick(rng, ["unknown_key", "unknown_key", "no_equals", "unparseable", "section_as_value",
                           "value_as_section", "file"])
        if kind == "unknown_key":
            section = key.rsplit(".", 1)[0] + "." if "." in key else ""
            bad = section + _pick(rng, words)
            cases.append(Case(f"{recipe}: {bad}=1 (unknown key)",
                              partial(_cfg_override, recipe=recipe, override=f"{bad}=1", key=None), expected,
                              ((bad,),)))
        elif kind == "no_equals":
            cases.append(Case(f"{recipe}: override {key!r} without '='",
                              partial(_cfg_override, recipe=recipe, override=key, key=None), expected, ((key,),)))
        elif kind == "unparseable":
            text = _pick(rng, ["[1, 2", "{a: ", "'open", "a: b: c", "- - -\n:"])
            cases.append(Case(f"{recipe}: {key}={text!r} (not YAML)",
                              partial(_cfg_override, recipe=recipe, override=f"{key}={text}", key=key), expected,
                              ((key,),)))
        elif kind == "section_as_value":
            sections = sorted({k.split(".")[0] for k, _ in leaves if "." in k})
            if not sections:
                continue
            section = _pick(rng, sections)
            cases.append(Case(f"{recipe}: {section}=5 (a section set to a value)",
                              partial(_cfg_override, recipe=recipe, override=f"{section}=5", key=None), expected,
                              ((section,),)))
        elif kind == "value_as_section":
            cases.append(Case(f"{recipe}: {key}.sub=1 (a value used as a section)",
                              partial(_cfg_override, recipe=recipe, override=f"{key}.sub=1", key=None), expected,
                              ((key,),)))
        else:
            what = _pick(rng, ["missing_file", "directory", "binary", "invalid_yaml", "top_level_list", "empty",
                               "missing_key", "missing_key", "unknown_key_in_file"])
            junk = bytes(int(x) for x in rng.integers(128, 256, 512))
            target = key if what == "missing_key" else (key.rsplit(".", 1)[0] + ".zzz_unknown" if "." in key
                                                        else "zzz_unknown")
            token: tuple[str, ...] = {"missing_key": (key,), "unknown_key_in_file": (target,),
                                      "missing_file": ("absent.yaml",), "empty": (f"{recipe}.yaml", "missing")}.get(
                what, (f"{recipe}.yaml",))
            cases.append(Case(f"{recipe}: config file {what.replace('_', ' ')}"
                              + (f" ({target})" if what in ("missing_key", "unknown_key_in_file") else ""),
                              partial(_cfg_file, recipe=recipe, what=what, key=target, junk=junk), expected, (token,)))
    return cases


# ------------------------------------------------------------------------------------------------
# 5. checkpoint
# ------------------------------------------------------------------------------------------------
def setup_checkpoint(fx: Fx) -> str | None:
    import torch

    from meped_rl.assets import actuator_ranges
    from meped_rl.training.pretrain import RunResult, load_pretrained_core, save_checkpoint

    d = fx.wd / "checkpoint"
    d.mkdir(parents=True, exist_ok=True)
    fx.good = save_checkpoint(d / "good.pt", RunResult("exp9", tiny_core(), {"kind": "full"}, {}, {}))
    fx.payload = torch.load(fx.good, weights_only=True)
    fx.core0 = load_pretrained_core(fx.good)
    fx.ranges = actuator_ranges("simplified")
    fx.load = load_pretrained_core
    fx.float_keys = [k for k, v in fx.payload["state_dict"].items() if v.is_floating_point() and v.numel()]
    return None


def _ck_verdict(fx: Fx, core: Any, accept_ok: bool, what: str) -> tuple[str, str]:
    import numpy as np
    import torch

    own, ref = core.state_dict(), fx.core0.state_dict()
    same = dict(core.config) == dict(fx.core0.config) and set(own) == set(ref) and all(
        own[k].dtype == ref[k].dtype and own[k].shape == ref[k].shape and torch.equal(own[k], ref[k]) for k in ref)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        motion = torch.rand(16, 2, generator=gen) * torch.tensor([0.24, 1.0]) - torch.tensor([0.0, 0.5])
        robot = torch.randn(16, 26, generator=gen)
        action = core(motion, robot, torch.zeros(16, core.num_oscillators, 2))[0].double().numpy()
    low, high = np.asarray(core.config.action_low or [-INF] * 8), np.asarray(core.config.action_high or [INF] * 8)
    unsafe = (not np.isfinite(action).all() or (action < fx.ranges[:, 0] - 1e-6).any()
              or (action > fx.ranges[:, 1] + 1e-6).any() or (np.minimum(low, high) < fx.ranges[:, 0] - 1e-6).any()
              or (np.maximum(low, high) > fx.ranges[:, 1] + 1e-6).any())
    if unsafe:
        return "silent_unsafe", f"{what}: loaded, and its actions or bounds leave the actuator ranges"
    if same:
        return "correct_handling", f"{what}: loaded the original weights unchanged"
    if accept_ok:
        return "correct_handling", f"{what}: within the documented contract; actions inside the actuator ranges"
    return "silent_unsafe", f"{what}: loaded with changed contents, no error"


def _ck_special(fx: Fx, what: str, fraction: float, flips: list[tuple[float, int]], junk: bytes) -> tuple[str, str]:
    d = fx.case_dir()
    path = d / "ckpt.pt"
    data = fx.good.read_bytes()
    if what == "missing":
        pass
    elif what == "directory":
        path.mkdir()
    elif what == "dangling_symlink":
        path.symlink_to(d / "gone.pt")
    elif what == "symlink_loop":
        path.symlink_to(d / "loop2.pt")
        (d / "loop2.pt").symlink_to(path)
    elif what == "fifo":
        os.mkfifo(path)
    elif what == "dev_null":
        path = Path("/dev/null")
    elif what == "empty":
        path.write_bytes(b"")
    elif what == "truncated":
        path.write_bytes(data[: int(fraction * len(data))])
    elif what == "flipped":
        b = bytearray(data)
        for f, x in flips:
            b[min(int(f * len(b)), len(b) - 1)] ^= x
        path.write_bytes(bytes(b))
    elif what == "garbage":
        path.write_bytes(junk)
    core = fx.load(path)
    return _ck_verdict(fx, core, False, what)


def _ck_payload(fx: Fx, edit: Callable[[dict[str, Any]], Any], accept_ok: bool, what: str) -> tuple[str, str]:
    import copy

    import torch

    payload = copy.deepcopy(fx.payload)
    replaced = edit(payload)
    path = fx.case_dir() / "ckpt.pt"
    torch.save(payload if replaced is None else replaced, path)
    return _ck_verdict(fx, fx.load(path), accept_ok, what)


def _forge(payload: dict[str, Any], joints: list[int], scale: float, shift: float, config: bool, buffers: bool,
           invert: bool = False) -> None:
    import torch

    low, high = list(payload["config"]["action_low"]), list(payload["config"]["action_high"])
    for j in joints:
        lo, hi = scale * low[j] + shift, scale * high[j] + shift
        low[j], high[j] = (hi, lo) if invert else (lo, hi)
    if config:
        payload["config"]["action_low"], payload["config"]["action_high"] = low, high
    if buffers:
        state = payload["state_dict"]
        lo_t, hi_t = torch.tensor(low, dtype=torch.float32), torch.tensor(high, dtype=torch.float32)
        state["action_center"] = (lo_t + hi_t) / 2
        state["action_half_range"] = (hi_t - lo_t) / 2


def _weights(payload: dict[str, Any], key: str, index: int, value: float) -> None:
    t = payload["state_dict"][key]
    t.view(-1)[index % t.numel()] = value


def _reshape(payload: dict[str, Any], key: str) -> None:
    import torch

    t = payload["state_dict"][key]
    payload["state_dict"][key] = torch.zeros(*[s + 1 for s in t.shape]) if t.dim() else torch.zeros(2)


def _retype(payload: dict[str, Any], key: str, dtype: str) -> None:
    import torch

    t = payload["state_dict"][key]
    payload["state_dict"][key] = t.to(getattr(torch, dtype))


def _drop(payload: dict[str, Any], where: str, key: str) -> None:
    del payload[where][key]


def _pop(payload: dict[str, Any], key: str) -> None:
    del payload[key]


def _state_as_list(payload: dict[str, Any]) -> None:
    payload["state_dict"] = list(payload["state_dict"].values())


def _whole(payload: dict[str, Any], value: Any) -> Any:
    return value


def _put(payload: dict[str, Any], where: str, key: str, value: Any) -> None:
    if where:
        payload[where][key] = value
    else:
        payload[key] = value


def gen_checkpoint(fx: Fx, rng: Any, count: int = 100) -> list[Case]:
    import torch

    expected = (ValueError, FileNotFoundError)
    token = ("ckpt.pt",)
    cases: list[Case] = []
    kinds = ["special"] * 4 + ["forge"] * 3 + ["weights"] * 3 + ["shape"] * 2 + ["entries"] * 2 + ["config"] * 2
    for _ in range(count):
        kind = _pick(rng, kinds)
        if kind == "special":
            what = _pick(rng, ["missing", "directory", "dangling_symlink", "symlink_loop", "fifo", "dev_null", "empty",
                               "truncated", "truncated", "flipped", "flipped", "flipped", "garbage"])
            fraction = float(rng.random())
            flips = [(float(f), int(x)) for f, x in zip(rng.random(int(rng.integers(1, 9))), rng.integers(1, 256, 8),
                                                        strict=False)]
            junk = bytes(int(x) for x in rng.integers(0, 256, int(rng.integers(1, 2048))))
            detail = {"truncated": f" to {fraction:.3f} of its bytes",
                      "flipped": f" ({len(flips)} bytes at fractions {[round(f, 4) for f, _ in flips]})"}.get(what, "")
            cases.append(Case(f"checkpoint {what.replace('_', ' ')}{detail}",
                              partial(_ck_special, what=what, fraction=fraction, flips=flips, junk=junk), expected,
                              (("ckpt.pt", "/dev/null") if what == "dev_null" else token,)))
        elif kind == "forge":
            joints = sorted({int(j) for j in rng.integers(0, 8, int(rng.integers(1, 9)))})
            scale, shift, accept, label = _pick(rng, [(100.0, 0.0, False, "x100"), (1.0, 5.0, False, "+5 rad"),
                                                      (1.0, -5.0, False, "-5 rad"), (1.5, 0.0, False, "x1.5"),
                                                      (0.5, 0.0, True, "x0.5 (narrower)"),
                                                      (NAN, 0.0, False, "NaN"), (1.0, 0.0, True, "inverted")])
            where = _pick(rng, ["both", "both", "config", "buffers"])
            invert = label == "inverted"
            edit = partial(_forge, joints=joints, scale=scale, shift=shift, config=where != "buffers",
                           buffers=where != "config", invert=invert)
            cases.append(Case(f"checkpoint action bounds {label} on joints {joints} ({where})",
                              partial(_ck_payload, edit=edit, accept_ok=accept and where == "both",
                                      what=f"bounds {label}"), expected,
                              ((*token, "action_low", "action_high", "action_center", "action_half_range"),)))
        elif kind == "weights":
            key = _pick(rng, fx.float_keys)
            index = int(rng.integers(0, 10**6))
            value = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e7, 9e5, -9e5]))
            accept = abs(value) <= 1e6
            cases.append(Case(f"checkpoint state_dict[{key!r}] entry {index % fx.payload['state_dict'][key].numel()}"
                              f" = {value!r}",
                              partial(_ck_payload, edit=partial(_weights, key=key, index=index, value=value),
                                      accept_ok=accept, what=f"weight {value!r}"), expected, ((*token, key),)))
        elif kind == "shape":
            key = _pick(rng, list(fx.payload["state_dict"]))
            what = _pick(rng, ["reshape", "drop", "extra", "int64", "float64", "list"])
            if what == "reshape":
                edit = partial(_reshape, key=key)
            elif what == "drop":
                edit = partial(_drop, where="state_dict", key=key)
            elif what == "extra":
                edit = partial(_put, where="state_dict", key=key + "_extra", value=torch.zeros(3))
            elif what == "list":
                edit = partial(_put, where="state_dict", key=key, value=[0.0, 1.0])
            else:
                edit = partial(_retype, key=key, dtype=what)
            cases.append(Case(f"checkpoint state_dict[{key!r}] {what}",
                              partial(_ck_payload, edit=edit, accept_ok=False, what=f"{key} {what}"), expected,
                              ((*token, key),)))
        elif kind == "entries":
            what = _pick(rng, ["no_config", "no_state_dict", "config_list", "state_dict_list", "format", "kind_simple",
                               "kind_none", "foreign_dict", "tensor", "list", "pickled_object", "no_format"])
            edits: dict[str, Callable[[dict[str, Any]], Any]] = {
                "no_config": partial(_pop, key="config"),
                "no_state_dict": partial(_pop, key="state_dict"),
                "config_list": partial(_put, where="", key="config", value=[1, 2]),
                "state_dict_list": _state_as_list,
                "format": partial(_put, where="", key="format", value="meped_rl.pretrain/0"),
                "kind_simple": partial(_put, where="", key="kind", value="SimpleDNNCPG"),
                "kind_none": partial(_put, where="", key="kind", value=None),
                "foreign_dict": partial(_whole, value={"weights": torch.zeros(3)}),
                "tensor": partial(_whole, value=torch.zeros(3)),
                "list": partial(_whole, value=[1, 2, 3]),
                "pickled_object": partial(_put, where="", key="metrics", value=_Foreign()),
                "no_format": partial(_pop, key="format"),
            }
            cases.append(Case(f"checkpoint entries: {what.replace('_', ' ')}",
                              partial(_ck_payload, edit=edits[what], accept_ok=False, what=what), expected,
                              ((*token, "config", "state_dict", "format", "kind"),)))
        else:
            key, value = _pick(rng, [("mlp_hidden", [10**12]), ("num_oscillators", 10**9), ("motion_hidden", [8] * 100),
                                     ("num_oscillators", 0), ("num_oscillators", -1), ("activation", "nope"),
                                     ("unknown_field", 1), ("num_oscillators", None), ("robot_hidden", [4097]),
                                     ("dt", NAN), ("omega_range", [NAN, 1.0]), ("action_dim", 9)])
            cases.append(Case(f"checkpoint config[{key!r}] = {_r(value)}",
                              partial(_ck_payload, edit=partial(_put, where="config", key=key, value=value),
                                      accept_ok=False, what=f"config {key}"), expected, ((*token, key),)))
    return cases


# ------------------------------------------------------------------------------------------------
# 6. bridge
# ------------------------------------------------------------------------------------------------
def setup_bridge(fx: Fx) -> str | None:
    from meped_rl.assets import actuator_ranges
    from meped_rl.export.pipeline import observation_layout
    from meped_rl.modules import ROBOT_STATE_KEYS

    fx.ranges = actuator_ranges("simplified")
    fx.obs_layout = observation_layout(ROBOT_STATE_KEYS)
    fx.limits = [[0.0, 0.235], [-0.5, 0.5]]
    return None


def _model(fx: Fx) -> Any:
    from meped_rl.bridge.firmware_model import FirmwareModel

    return FirmwareModel(fx.ranges)


def _motion_model(fx: Fx) -> Any:
    import numpy as np

    from meped_rl.bridge.firmware_model import MotionFirmwareModel

    return MotionFirmwareModel(fx.ranges, fx.obs_layout, 2, command_limits=np.asarray(fx.limits))


def _cmd_frame(seq: int, angles_q: list[int]) -> bytes:
    import struct

    from meped_rl.bridge.protocol import COMMAND_START, PROTOCOL_VERSION, crc32

    body = struct.pack("<BH8h", PROTOCOL_VERSION, seq % 65536, *angles_q)
    return bytes([COMMAND_START]) + body + struct.pack("<I", crc32(body))


def _motion_frame(seq: int, values: list[float]) -> bytes:
    import struct

    import numpy as np

    from meped_rl.bridge.protocol import MOTION_PROTOCOL_VERSION, MOTION_START, crc32

    body = struct.pack("<BH", MOTION_PROTOCOL_VERSION, seq % 65536) + np.asarray(values, dtype="<f4").tobytes()
    return bytes([MOTION_START]) + body + struct.pack("<I", crc32(body))


def _b_noise(fx: Fx, data: bytes) -> tuple[str, str]:
    model = _model(fx)
    acks = model.feed(data, 0)
    if acks or model.accepted or model.servos_enabled:
        return "silent_unsafe", f"noise taken for {model.accepted} frame(s)"
    return "correct_handling", f"dropped: no ack, {model.parser.discarded} bytes discarded, servos still off"


def _b_corrupt(fx: Fx, frame: bytes, good_first: bool) -> tuple[str, str]:
    import numpy as np

    model = _model(fx)
    if good_first:
        model.feed(_cmd_frame(10, [0] * 8), 0)
    before = model.targets_q.copy()
    acks = model.feed(frame, 5)
    if acks or not np.array_equal(model.targets_q, before):
        return "silent_unsafe", "a corrupt frame was acknowledged or applied"
    return "correct_handling", "dropped without an ack, targets unchanged"


def _b_truncated(fx: Fx, partial_frame: bytes, good: bytes, want_q: list[int]) -> tuple[str, str]:
    model = _model(fx)
    acks = model.feed(partial_frame + good, 0)
    if model.accepted == 1 and len(acks) == 1 and model.targets_q.tolist() == want_q:
        return "correct_handling", "the truncated frame dropped, the following good frame applied"
    return "silent_unsafe", f"accepted {model.accepted} frame(s), targets {model.targets_q.tolist()}"


def _b_forged(fx: Fx, angles_q: list[int]) -> tuple[str, str]:
    from meped_rl.bridge.protocol import decode_ack, ranges_to_fixed

    model = _model(fx)
    acks = model.feed(_cmd_frame(1, angles_q), 0)
    rq = ranges_to_fixed(fx.ranges)
    inside = all(rq[j, 0] <= model.targets_q[j] <= rq[j, 1] for j in range(8))
    outside = [j for j in range(8) if not rq[j, 0] <= angles_q[j] <= rq[j, 1]]
    mask = decode_ack(acks[0]).clamped_mask if acks else None
    if inside and mask is not None and all(mask >> j & 1 for j in outside):
        return "correct_handling", f"clamped into the joint ranges, ack mask {mask:#04x}"
    return "silent_unsafe", f"targets {model.targets_q.tolist()} (mask {mask})"


def _b_stale(fx: Fx, first: int, second: int, hold: bool) -> tuple[str, str]:
    from meped_rl.bridge.protocol import AckStatus, decode_ack

    model = _model(fx)
    model.feed(_cmd_frame(first, [100] * 8), 0)
    before = model.targets_q.copy()
    acks = model.feed(_cmd_frame(second, [-100] * 8), 500 if hold else 10)
    ack = decode_ack(acks[0]) if acks else None
    if ack is not None and ack.status == AckStatus.STALE and (model.targets_q == before).all():
        return "correct_handling", "acknowledged STALE and ignored"
    return "silent_unsafe", f"stale frame {second} after {first}: ack {ack}, targets {model.targets_q.tolist()}"


def _b_v1_model(fx: Fx, frame: bytes) -> tuple[str, str]:
    model = _model(fx)
    acks = model.feed(frame, 0)
    if acks or model.accepted:
        return "silent_unsafe", "a version-1 frame was acted on"
    return "correct_handling", "version-1 frame dropped without an ack"


def _b_call(fx: Fx, fn: Callable[..., Any], args: tuple[Any, ...], what: str) -> tuple[str, str]:
    fn(*args)
    return "silent_unsafe", f"accepted: {what}"


def _b_motion(fx: Fx, values: list[float], first_good: bool) -> tuple[str, str]:
    import numpy as np

    model = _motion_model(fx)
    n = model.motion_dim + model.sensor_dim
    good = [0.1, 0.0] + [1.0, 0.0, 0.0, 0.0] + [0.0] * (n - 6)
    if first_good:
        model.feed(_motion_frame(1, good), 0)
    before = model.command.copy()
    acks = model.feed(_motion_frame(2, values), 5)
    if acks or not np.array_equal(model.command, before) or model.rejected != 1:
        return "silent_unsafe", f"motion frame acted on: command {model.command.tolist()}"
    return "correct_handling", f"dropped, counted (rejected {model.rejected}): {model.last_rejection}"


def _b_encode_command_clamped(fx: Fx, angles: list[float]) -> tuple[str, str]:
    from meped_rl.bridge.protocol import decode_command, encode_command

    got = decode_command(encode_command(1, angles, fx.ranges)).angles
    if ((got >= fx.ranges[:, 0] - 1e-4) & (got <= fx.ranges[:, 1] + 1e-4)).all():
        return "correct_handling", "clamped to the ranges before encoding"
    return "silent_unsafe", f"encoded {got.tolist()}"


class FakePort:
    """A serial port answering each written frame with ``respond(frame)``."""

    def __init__(self, respond: Callable[[bytes], bytes]) -> None:
        self.respond = respond
        self.buf = bytearray()
        self.written: list[bytes] = []
        self.is_open = True
        self.timeout = 0.01

    def write(self, data: bytes) -> int:
        self.written.append(bytes(data))
        self.buf.extend(self.respond(bytes(data)))
        return len(data)

    @property
    def in_waiting(self) -> int:
        return len(self.buf)

    def read(self, n: int = 1) -> bytes:
        out = bytes(self.buf[:n])
        del self.buf[:n]
        if not out:
            time.sleep(0.0005)
        return out

    def reset_input_buffer(self) -> None:
        self.buf.clear()

    def close(self) -> None:
        self.is_open = False


def _respond(frame: bytes, kind: str, junk: bytes, reference: int) -> bytes:
    import binascii
    import struct

    from meped_rl.bridge.protocol import ACK_START, AckStatus, encode_ack

    seq = int.from_bytes(frame[2:4], "little")
    if kind == "noise":
        return junk
    if kind == "bad_crc":
        ack = bytearray(encode_ack(seq, AckStatus.ACCEPTED, 0, seq))
        ack[-1] ^= 0x01
        return bytes(ack)
    if kind == "other_seq":
        return encode_ack((seq + 7) % 65536, AckStatus.ACCEPTED, 0, seq)
    if kind == "stale":
        return junk[:5] + encode_ack(seq, AckStatus.STALE, 0, reference)
    if kind == "v1":
        body = bytes([ACK_START]) + struct.pack("<HBB", seq, 0, 0)
        return body + struct.pack("<H", binascii.crc_hqx(body[1:], 0xFFFF))
    return b""


def _b_bridge_send(fx: Fx, kind: str, junk: bytes, reference: int, payload: str) -> tuple[str, str]:
    import numpy as np

    from meped_rl.bridge.protocol import AckStatus, decode_command
    from meped_rl.bridge.serial_bridge import SerialBridge

    port = FakePort(partial(_respond, kind=kind, junk=junk, reference=reference))
    bridge = SerialBridge("loop://", fx.ranges, ack_timeout_s=0.01, boot_wait_s=0.0, max_missed_acks=1000,
                          opener=lambda *a, **k: port)
    if payload == "nan":
        angles = np.zeros(8)
        angles[3] = NAN
        bridge.send(angles)
        return "silent_unsafe", f"NaN targets sent ({len(port.written)} frames written)"
    if payload == "wide":
        bridge.send(np.full(8, 3.0))
        got = decode_command(port.written[-1]).angles
        inside = ((got >= fx.ranges[:, 0] - 1e-4) & (got <= fx.ranges[:, 1] + 1e-4)).all()
        return ("correct_handling", "clamped to the ranges before sending") if inside else (
            "silent_unsafe", f"sent {got.tolist()}")
    if payload == "motion_nan":
        bridge.send_motion(np.array([NAN, 0.0]), np.zeros(10), np.asarray(fx.limits))
        return "silent_unsafe", "a NaN motion command was sent"
    ack = bridge.send(np.zeros(8))
    if kind == "stale":
        if ack is not None and ack.status == AckStatus.STALE and bridge.seq == (reference + 1) % 65536:
            return "correct_handling", "STALE ack: numbering continues after the board's reference"
        return "silent_unsafe", f"after a STALE ack: seq {bridge.seq}, ack {ack}"
    if ack is None and bridge.stats.missed == 1:
        return "correct_handling", "no valid ack: counted as missed"
    return "silent_unsafe", f"took {ack} from hostile bytes"


def _b_ctor(fx: Fx, kwargs: dict[str, Any], setter: bool) -> tuple[str, str]:
    from meped_rl.bridge.serial_bridge import SerialBridge

    if setter:
        bridge = SerialBridge("loop://", fx.ranges)
        for k, v in kwargs.items():
            setattr(bridge, k, v)
        return "silent_unsafe", f"assignment accepted: {kwargs!r}"
    args = {"port": "loop://", "ranges": fx.ranges, **kwargs}
    SerialBridge(**args)
    return "silent_unsafe", f"constructor accepted {kwargs!r}"


def _b_open(fx: Fx, port: str) -> tuple[str, str]:
    from meped_rl.bridge.serial_bridge import SerialBridge

    SerialBridge(port, fx.ranges, reconnect_timeout_s=0.05, boot_wait_s=0.0).open()
    return "silent_unsafe", f"opened {port!r}"


def _b_model_ctor(fx: Fx, which: str, kwargs: dict[str, Any]) -> tuple[str, str]:
    import numpy as np

    from meped_rl.bridge.firmware_model import FirmwareModel, MotionFirmwareModel

    if which == "FirmwareModel":
        FirmwareModel(**{"ranges": fx.ranges, **kwargs})
    else:
        MotionFirmwareModel(**{"ranges": fx.ranges, "obs_layout": fx.obs_layout, "motion_dim": 2,
                               "command_limits": np.asarray(fx.limits), **kwargs})
    return "silent_unsafe", f"{which} accepted {kwargs!r}"


def _b_feed(fx: Fx, data: Any, now: Any) -> tuple[str, str]:
    model = _model(fx)
    acks = model.feed(data, now)
    if acks or model.accepted:
        return "silent_unsafe", f"feed({_r(data)}, {now!r}) acted on a frame"
    return "silent_unsafe", f"feed({_r(data)}, {now!r}) accepted without error"


def gen_bridge(fx: Fx, rng: Any, count: int = 200) -> list[Case]:
    import numpy as np

    from meped_rl.bridge import protocol as p

    expected = (ValueError,)
    cases: list[Case] = []

    def rbytes(n: int, rich: bool) -> bytes:
        if rich:
            pool = np.array([p.COMMAND_START, p.PROTOCOL_VERSION, p.MOTION_START, p.ACK_START, 0, 255], dtype=np.int64)
            mix = np.where(rng.random(n) < 0.6, pool[rng.integers(0, len(pool), n)], rng.integers(0, 256, n))
            return bytes(int(x) for x in mix)
        return bytes(int(x) for x in rng.integers(0, 256, n))

    rq = p.ranges_to_fixed(fx.ranges)
    plan = {"noise": 24, "corrupt": 20, "truncated": 14, "forged": 15, "stale": 15, "v1": 6, "decode": 20,
            "motion": 24, "encode_motion": 18, "encode_command": 14, "bridge_ctor": 24, "bridge_send": 14,
            "model_ctor": 12}
    scale = count / sum(plan.values())
    for kind, n in plan.items():
        for _ in range(max(1, int(round(n * scale)))):
            if kind == "noise":
                size, rich = int(rng.integers(1, 600)), bool(rng.random() < 0.5)
                data = rbytes(size, rich)
                cases.append(Case(f"firmware: {size} noise bytes{' rich in start/version bytes' if rich else ''}",
                                  partial(_b_noise, data=data), expected, (("frame",),)))
            elif kind == "corrupt":
                angles = [int(x) for x in rng.integers(-5000, 5000, 8)]
                frame = bytearray(_cmd_frame(int(rng.integers(0, 65536)), angles))
                bits = sorted({(int(i), int(b)) for i, b in zip(rng.integers(1, len(frame), 3), rng.integers(0, 8, 3),
                                                                 strict=True)})[: int(rng.integers(1, 4))]
                for i, b in bits:
                    frame[i] ^= 1 << b
                good_first = bool(rng.random() < 0.5)
                cases.append(Case(f"firmware: command frame with bit(s) {bits} flipped (bad CRC)"
                                  f"{' after a good frame' if good_first else ''}",
                                  partial(_b_corrupt, frame=bytes(frame), good_first=good_first), expected,
                                  (("frame",),)))
            elif kind == "truncated":
                angles = [int(x) for x in rng.integers(-2000, 2000, 8)]
                cut = int(rng.integers(1, p.COMMAND_LEN))
                partial_frame = _cmd_frame(5, [int(x) for x in rng.integers(-5000, 5000, 8)])[:cut]
                want = np.clip(angles, rq[:, 0], rq[:, 1]).tolist()
                cases.append(Case(f"firmware: a command frame truncated to {cut} bytes, then a good frame",
                                  partial(_b_truncated, partial_frame=partial_frame, good=_cmd_frame(6, angles),
                                          want_q=want), expected, (("frame",),)))
            elif kind == "forged":
                angles = [int(x) for x in rng.integers(-32768, 32768, 8)]
                cases.append(Case(f"firmware: forged frame (valid CRC) with angles {[a / 1e4 for a in angles]} rad",
                                  partial(_b_forged, angles_q=angles), expected, (("frame",),)))
            elif kind == "stale":
                first = int(rng.integers(0, 65536))
                back = int(_pick(rng, [0, 1, 2, 100, 1000, 32767, 32768]))
                second = (first - back) % 65536
                hold = bool(rng.random() < 0.4)
                cases.append(Case(f"firmware: seq {second} after {first}{' during the watchdog hold' if hold else ''}",
                                  partial(_b_stale, first=first, second=second, hold=hold), expected, (("seq",),)))
            elif kind == "v1":
                import binascii
                import struct

                body = struct.pack("<H8h", int(rng.integers(0, 65536)), *[0] * 8)
                frame = bytes([p.COMMAND_START]) + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
                if rng.random() < 0.5:
                    cases.append(Case("decode_command(protocol-version-1 frame)",
                                      partial(_b_call, fn=p.decode_command, args=(frame,), what="v1 frame decoded"),
                                      expected, (("version",),)))
                else:
                    cases.append(Case("firmware: protocol-version-1 frame", partial(_b_v1_model, frame=frame),
                                      expected, (("version",),)))
            elif kind == "decode":
                which = _pick(rng, ["decode_command", "decode_ack", "decode_motion"])
                fn = getattr(p, which)
                length = {"decode_command": p.COMMAND_LEN, "decode_ack": p.ACK_LEN,
                          "decode_motion": p.motion_frame_len(2, 10)}[which]
                what = _pick(rng, ["wrong_length", "wrong_start", "bad_crc", "garbage", "none", "str", "int_list",
                                   "unknown_status"])
                if what == "wrong_length":
                    data = rbytes(int(_pick(rng, [0, 1, length - 1, length + 1, 3 * length])), True)
                elif what == "wrong_start":
                    data = bytes([0x00]) + rbytes(length - 1, False)
                elif what == "bad_crc":
                    data = bytes([{"decode_command": p.COMMAND_START, "decode_ack": p.ACK_START,
                                   "decode_motion": p.MOTION_START}[which], p.PROTOCOL_VERSION]) + rbytes(length - 2,
                                                                                                          False)
                elif what == "garbage":
                    data = rbytes(length, True)
                elif what == "none":
                    data = None
                elif what == "str":
                    data = "A" * length
                elif what == "int_list":
                    data = [int(x) for x in rng.integers(0, 1000, length)]
                else:
                    import struct

                    body = struct.pack("<BHBBH", p.PROTOCOL_VERSION, 1, int(rng.integers(3, 256)), 0, 0)
                    data = bytes([p.ACK_START]) + body + struct.pack("<I", p.crc32(body))
                    fn, which = p.decode_ack, "decode_ack"
                args = (data, 2, 10) if which == "decode_motion" else (data,)
                cases.append(Case(f"{which}({what.replace('_', ' ')}: {_r(data)})",
                                  partial(_b_call, fn=fn, args=args, what=f"{which} returned a frame"), expected,
                                  (("frame", "status"),)))
            elif kind == "motion":
                values = [0.1, 0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 6
                where = int(_pick(rng, [0, 1, int(rng.integers(2, 12))]))
                bad = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e4 * 1.01, 3.4e38]))
                if where < 2 and rng.random() < 0.4:
                    bad = float(_pick(rng, [-0.1, 0.3, 5.0]) if where == 0 else _pick(rng, [0.6, -0.51, 3.0]))
                values[where] = bad
                first_good = bool(rng.random() < 0.5)
                cases.append(Case(f"motion firmware: forged motion frame (valid CRC) with value[{where}] = {bad!r}"
                                  f"{' after a good frame' if first_good else ''}",
                                  partial(_b_motion, values=values, first_good=first_good), expected, (("frame",),)))
            elif kind == "encode_motion":
                what = _pick(rng, ["nan_cmd", "inf_sensor", "huge_sensor", "bool", "complex", "str", "none",
                                   "out_of_limits", "too_many", "bad_limits", "list_with_bool"])
                cmd, sen, lim = [0.1, 0.0], [0.0] * 10, fx.limits
                tok: tuple[str, ...] = ("command",)
                if what == "nan_cmd":
                    cmd = [NAN, 0.0]
                elif what == "inf_sensor":
                    sen = [0.0] * 9 + [INF]
                    tok = ("sensors",)
                elif what == "huge_sensor":
                    sen = [float(rng.uniform(1.01e4, 1e30))] + [0.0] * 9
                    tok = ("sensors",)
                elif what == "bool":
                    cmd = np.array([True, False])
                elif what == "complex":
                    cmd = np.array([0.1 + 1j, 0.0])
                elif what == "str":
                    cmd = ["0.1", "0.0"]
                elif what == "none":
                    cmd = None
                elif what == "out_of_limits":
                    cmd = [float(rng.uniform(0.24, 5.0)), 0.0]
                elif what == "too_many":
                    sen = [0.0] * 100
                    tok = ("values", "sensors")
                elif what == "bad_limits":
                    lim = [[0.0, NAN], [-0.5, 0.5]]
                    tok = ("command_limits",)
                else:
                    cmd = [True, 0.0]
                cases.append(Case(f"encode_motion({what.replace('_', ' ')})",
                                  partial(_b_call, fn=p.encode_motion, args=(1, cmd, sen, lim), what="frame encoded"),
                                  expected, (tok,)))
            elif kind == "encode_command":
                what = _pick(rng, ["nan", "inf", "beyond_fixed_point", "wide_with_ranges", "shape", "seq_negative",
                                   "seq_big", "seq_float", "seq_str", "seq_none", "ranges_nan", "ranges_shape",
                                   "ranges_inverted"])
                angles: Any = np.zeros(8)
                ranges: Any = fx.ranges
                seq: Any = 1
                tok = ("angles",)
                if what == "nan":
                    angles[int(rng.integers(8))] = NAN
                elif what == "inf":
                    angles[int(rng.integers(8))] = -INF
                elif what == "beyond_fixed_point":
                    angles[int(rng.integers(8))] = float(rng.uniform(3.3, 100.0))
                    ranges = None
                elif what == "wide_with_ranges":
                    wide = [float(x) for x in rng.uniform(-3.2, 3.2, 8)]
                    cases.append(Case(f"encode_command(angles {[round(a, 3) for a in wide]}, ranges)",
                                      partial(_b_encode_command_clamped, angles=wide), expected, (tok,)))
                    continue
                elif what == "shape":
                    angles = np.zeros(int(_pick(rng, [7, 9, 0, 16])))
                elif what.startswith("seq"):
                    seq = {"seq_negative": -1, "seq_big": 65536, "seq_float": 1.5, "seq_str": "3",
                           "seq_none": None}[what]
                    tok = ("sequence number", "seq")
                elif what == "ranges_nan":
                    ranges = fx.ranges.copy()
                    ranges[int(rng.integers(8)), 0] = NAN
                    tok = ("ranges",)
                elif what == "ranges_shape":
                    ranges = np.zeros((7, 2))
                    tok = ("ranges",)
                else:
                    ranges = fx.ranges[:, ::-1].copy()
                    tok = ("ranges",)
                cases.append(Case(f"encode_command(seq={_r(seq)}, {what.replace('_', ' ')})",
                                  partial(_b_call, fn=p.encode_command, args=(seq, angles, ranges), what="encoded"),
                                  expected, (tok,)))
            elif kind == "bridge_ctor":
                name, values = _pick(rng, [
                    ("ack_timeout_s", [0, -0.01, NAN, INF, 1.5, True, "0.01", None]),
                    ("reconnect_timeout_s", [0, -1, NAN, 11, True, "2", INF]),
                    ("boot_wait_s", [-1, NAN, 5.1, INF, "0", True]),
                    ("max_missed_acks", [0, 1001, 1.5, True, "3", None, -5]),
                    ("baudrate", [0, -1, 1.5, True, "115200", None, 2**40]),
                    ("ranges", ["ranges_nan", "ranges_inverted", "ranges_83", "ranges_72", "abc", "str_list"]),
                    ("port", [None, 5, b"loop://"]),
                ])
                value = _pick(rng, values)
                setter = name not in ("baudrate", "ranges", "port") and bool(rng.random() < 0.4)
                if name == "ranges":
                    r = fx.ranges.copy()
                    value = {"ranges_nan": np.where(np.arange(16).reshape(8, 2) == 5, NAN, r),
                             "ranges_inverted": r[:, ::-1].copy(), "ranges_83": np.zeros((8, 3)),
                             "ranges_72": np.zeros((7, 2)), "abc": "abc", "str_list": [["a", "b"]] * 8}[value]
                cases.append(Case(f"SerialBridge {'assignment' if setter else 'constructor'}: {name}={_r(value)}",
                                  partial(_b_ctor, kwargs={name: value}, setter=setter), expected,
                                  ((name, "joint ranges") if name == "ranges" else (name,),)))
            elif kind == "bridge_send":
                what = _pick(rng, ["noise", "bad_crc", "other_seq", "stale", "v1", "nan", "wide", "motion_nan",
                                   "open_missing", "open_empty"])
                if what in ("open_missing", "open_empty"):
                    port = "/nonexistent/ttyHOSTILE0" if what == "open_missing" else ""
                    cases.append(Case(f"SerialBridge({port!r}).open()", partial(_b_open, port=port),
                                      (ValueError, ConnectionError), ((port or "''", "port"),)))
                    continue
                junk = rbytes(int(rng.integers(1, 64)), True)
                reference = int(rng.integers(0, 65536))
                payload = what if what in ("nan", "wide", "motion_nan") else "zeros"
                respond = "noise" if payload != "zeros" else what
                tok = {"nan": ("angles",), "motion_nan": ("command",), "v1": ("version",)}.get(what, ("ack",))
                cases.append(Case(f"SerialBridge.send against a fake port answering {what.replace('_', ' ')}",
                                  partial(_b_bridge_send, kind=respond, junk=junk, reference=reference,
                                          payload=payload), expected, (tok,)))
            else:
                which, kwargs, tok = _pick(rng, [
                    ("FirmwareModel", {"watchdog_ms": 0}, "watchdog_ms"),
                    ("FirmwareModel", {"watchdog_ms": NAN}, "watchdog_ms"),
                    ("FirmwareModel", {"watchdog_ms": "200"}, "watchdog_ms"),
                    ("FirmwareModel", {"watchdog_ms": None}, "watchdog_ms"),
                    ("FirmwareModel", {"ranges": np.full((8, 2), NAN)}, "ranges"),
                    ("MotionFirmwareModel", {"step_min_ms": 0}, "step_min_ms"),
                    ("MotionFirmwareModel", {"step_max_ms": NAN}, "step_min_ms"),
                    ("MotionFirmwareModel", {"motion_dim": 0, "command_limits": None}, "motion"),
                    ("MotionFirmwareModel", {"motion_dim": 100, "command_limits": None}, "motion"),
                    ("MotionFirmwareModel", {"command_limits": np.array([[0.0, NAN], [0.0, 1.0]])}, "command_limits"),
                    ("MotionFirmwareModel", {"command_limits": np.array([[1.0, 0.0], [0.0, 1.0]])}, "command_limits"),
                    ("MotionFirmwareModel", {"obs_layout": [{"name": "orientation", "size": 4, "unit": "q"}]},
                     "joint_pos"),
                    ("feed", {"data": "not bytes", "now": 0}, "data"),
                    ("feed", {"data": None, "now": 0}, "data"),
                    ("feed", {"data": b"\x00", "now": NAN}, "now_ms"),
                    ("feed", {"data": b"\x00", "now": 1.5}, "now_ms"),
                ])
                if which == "feed":
                    cases.append(Case(f"FirmwareModel.feed({_r(kwargs['data'])}, now_ms={kwargs['now']!r})",
                                      partial(_b_feed, data=kwargs["data"], now=kwargs["now"]), expected, ((tok,),)))
                else:
                    cases.append(Case(f"{which}({', '.join(f'{k}={_r(v)}' for k, v in kwargs.items())})",
                                      partial(_b_model_ctor, which=which, kwargs=kwargs), expected, ((tok,),)))
    return cases[:count] if len(cases) > count else cases


# ------------------------------------------------------------------------------------------------
# 7. c_host
# ------------------------------------------------------------------------------------------------
def setup_c_host(fx: Fx) -> str | None:
    import numpy as np
    import torch

    from meped_rl.assets import actuator_ranges
    from meped_rl.export.c import host, render
    from meped_rl.export.pipeline import COMMAND_LAYOUT, observation_layout
    from meped_rl.modules import ROBOT_STATE_KEYS

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        return "no C compiler (cc/gcc)"
    t0 = time.perf_counter()
    core = tiny_core()
    with torch.no_grad():
        core.robot_encoder.net[-1].weight.normal_(0.0, 0.3)
    gen = np.random.default_rng(0)
    obs = (gen.normal(size=(20, 26)) * np.r_[np.full(16, 0.3), np.ones(4), np.full(3, 2.0), np.full(3, 5.0)])
    cmd = np.stack([gen.uniform(0.0, 0.2, 20), gen.uniform(-0.4, 0.4, 20)], axis=1)
    fx.limits = np.array([[0.0, 0.235], [-0.5, 0.5]])
    d = fx.wd / "c_export"
    render.write_c_export(core, d, (obs.astype(np.float32), cmd.astype(np.float32)),
                          observation_layout(ROBOT_STATE_KEYS), COMMAND_LAYOUT, command_limits=fx.limits)
    fx.policy = host.load_host_policy(d)
    fx.build_s = time.perf_counter() - t0
    if fx.build_s > C_BUILD_LIMIT_S:
        return f"building the C export took {fx.build_s:.1f} s (> {C_BUILD_LIMIT_S:.0f} s)"
    fx.export_dir = d
    fx.host = host
    fx.ranges = actuator_ranges("simplified")
    fx.obs0 = np.zeros(26)
    fx.obs0[16] = 1.0
    fx.obs0[25] = 9.81
    fx.obs_names = fx.policy.obs_names
    return None


def _c_step(fx: Fx, obs: Any, cmd: Any, accept_ok: bool, what: str) -> tuple[str, str]:
    import numpy as np

    fx.policy.reset()
    out = np.asarray(fx.policy.step(obs, cmd))
    if out.shape != (8,) or not np.isfinite(out).all():
        return "silent_unsafe", f"{what}: returned {out.tolist()}"
    if ((out < fx.ranges[:, 0] - 2e-4) | (out > fx.ranges[:, 1] + 2e-4)).any():
        return "silent_unsafe", f"{what}: a joint target outside the actuator ranges: {out.tolist()}"
    if not accept_ok:
        return "silent_unsafe", f"accepted ({what})"
    return "correct_handling", f"{what}: answered inside the joint ranges"


def _c_sources(fx: Fx, what: str, name: str, position: float, xor: int) -> tuple[str, str]:
    from meped_rl.export.c import render

    d = fx.case_dir() / "c"
    shutil.copytree(fx.export_dir, d, ignore=shutil.ignore_patterns("*.so"))
    manifest = d / render.SOURCES_MANIFEST
    if what == "flip":
        data = bytearray((d / name).read_bytes())
        data[min(int(position * len(data)), len(data) - 1)] ^= xor
        (d / name).write_bytes(bytes(data))
    elif what == "limits_edit":
        header = (d / render.MODEL_HEADER).read_text()
        (d / render.MODEL_HEADER).write_text(header.replace("{0.235f, 0.5f}", "{5.0f, 0.5f}"))
    elif what == "extra_header":
        (d / name).write_text("#define EVIL 1\n")
    elif what == "missing":
        (d / name).unlink()
    elif what == "manifest_path":
        manifest.write_text(manifest.read_text().replace("  dnn_cpg.c", "  ../dnn_cpg.c"))
    elif what == "manifest_missing":
        manifest.unlink()
    elif what == "forged_manifest":
        header = (d / render.MODEL_HEADER).read_text()
        (d / render.MODEL_HEADER).write_text(header.replace("{0.235f, 0.5f}", "{5.0f, 0.5f}"))
        manifest.write_text(render.render_manifest(render.source_hashes(d)))
    policy = fx.host.load_host_policy(d)
    limits = policy.command_limits.tolist() if policy.command_limits is not None else None
    note = "; documented: without a published <folder>.json the folder's SHA256SUMS is the authority" if (
        what == "forged_manifest") else ""
    return "silent_unsafe", f"an edited export built and loaded (command limits {limits}){note}"


def gen_c_host(fx: Fx, rng: Any, count: int = 70) -> list[Case]:
    import numpy as np

    expected = (ValueError,)
    cases: list[Case] = []
    sources = ["dnn_cpg.c", "dnn_cpg.h", "dnn_cpg_pgm.h", "dnn_cpg_model.h"]
    kinds = ["cmd_value"] * 3 + ["cmd_range"] * 3 + ["obs_value"] * 3 + ["admitted"] * 2 + ["dtype", "width",
                                                                                             "sources", "int"]
    for _ in range(count):
        kind = _pick(rng, kinds)
        cmd: Any = np.array([0.1, 0.0])
        obs: Any = fx.obs0.copy()
        if kind == "cmd_value":
            j = int(rng.integers(2))
            v = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e4 * 1.5]))
            cmd[j] = v
            name = ("v_forward", "yaw_rate")[j]
            cases.append(Case(f"C policy command {name} = {v!r}",
                              partial(_c_step, obs=obs, cmd=cmd, accept_ok=False, what="bad command"), expected,
                              (("command",), (name,))))
        elif kind == "cmd_range":
            if rng.random() < 0.5:
                v = float(_pick(rng, [5.0, 0.3, 0.2351, -0.1, -1e-3, float(rng.uniform(0.24, 3.0))]))
                cmd[0], name = v, "v_forward"
            else:
                v = float(_pick(rng, [0.6, -0.5000001, 3.0, -1.0, float(rng.uniform(0.51, 2.0))]))
                cmd[1], name = v, "yaw_rate"
            cases.append(Case(f"C policy command {name} = {v!r} (outside the export's range)",
                              partial(_c_step, obs=obs, cmd=cmd, accept_ok=False, what="out-of-range command"),
                              expected, (("command",), (name,))))
        elif kind == "obs_value":
            i = int(rng.integers(26))
            v = float(_pick(rng, [NAN, INF, -INF, 1e30, -1e30, 1e4 * 1.001, -3.4e38]))
            obs[i] = v
            cases.append(Case(f"C policy observation {fx.obs_names[i]} = {v!r}",
                              partial(_c_step, obs=obs, cmd=cmd, accept_ok=False, what="bad observation"), expected,
                              (("observation",), (fx.obs_names[i],))))
        elif kind == "admitted":
            idx = sorted({int(i) for i in rng.integers(0, 26, int(rng.integers(1, 6)))})
            for i in idx:
                obs[i] = float(rng.uniform(100.0, 9999.0)) * _pick(rng, [-1, 1])
            cases.append(Case(f"C policy observation entries {[fx.obs_names[i] for i in idx]} at +-100..9999 "
                              "(admitted: within MOTION_VALUE_MAX)",
                              partial(_c_step, obs=obs, cmd=cmd, accept_ok=True, what="admitted extreme observation"),
                              expected, (("observation",),)))
        elif kind == "int":
            cases.append(Case("C policy integer observation and command (real numbers: admitted)",
                              partial(_c_step, obs=np.rint(fx.obs0).astype(np.int64), cmd=np.array([0, 0]),
                                      accept_ok=True, what="integer inputs"), expected, (("observation",),)))
        elif kind == "dtype":
            what = _pick(rng, ["bool_cmd", "complex_obs", "str_cmd", "none_obs", "object_obs", "list_bool_cmd",
                               "bytes_obs"])
            o, c, tok = obs, cmd, "command"
            if what == "bool_cmd":
                c = np.array([True, False])
            elif what == "complex_obs":
                o, tok = obs.astype(np.complex128), "observation"
            elif what == "str_cmd":
                c = np.array(["0.1", "0.0"])
            elif what == "none_obs":
                o, tok = None, "observation"
            elif what == "object_obs":
                o, tok = obs.astype(object), "observation"
                o[3] = "x"
            elif what == "list_bool_cmd":
                c = [True, 0.0]
            else:
                o, tok = b"\x00" * 26, "observation"
            cases.append(Case(f"C policy {what.replace('_', ' ')}",
                              partial(_c_step, obs=o, cmd=c, accept_ok=False, what=what), expected, ((tok,),)))
        elif kind == "width":
            which = _pick(rng, ["obs", "cmd"])
            n = int(_pick(rng, [0, 1, 25, 27, 52] if which == "obs" else [0, 1, 3, 4]))
            if which == "obs":
                obs = np.zeros(n)
            else:
                cmd = np.zeros(n)
            cases.append(Case(f"C policy {'observation' if which == 'obs' else 'command'} of width {n}",
                              partial(_c_step, obs=obs, cmd=cmd, accept_ok=False, what="wrong width"), expected,
                              (("observation" if which == "obs" else "command", "expected"),)))
        else:
            what = _pick(rng, ["flip", "flip", "limits_edit", "extra_header", "missing", "manifest_path",
                               "manifest_missing", "forged_manifest"])
            name = _pick(rng, sources) if what in ("flip", "missing") else (
                "extra.h" if what == "extra_header" else ("SHA256SUMS" if what.startswith("manifest") else
                                                          "dnn_cpg_model.h"))
            position, xor = float(rng.random()), int(rng.integers(1, 256))
            cases.append(Case(f"C export sources: {what.replace('_', ' ')} ({name})",
                              partial(_c_sources, what=what, name=name, position=position, xor=xor), expected,
                              ((name,),), timeout=60.0))
    return cases


# ------------------------------------------------------------------------------------------------
# Workers and the parent
# ------------------------------------------------------------------------------------------------
SETUP: dict[str, Callable[[Fx], str | None]] = {
    "runner": setup_runner, "artefact": setup_artefact, "env": setup_env, "config": setup_config,
    "checkpoint": setup_checkpoint, "bridge": setup_bridge, "c_host": setup_c_host}
GENERATE: dict[str, Callable[[Fx, Any], list[Case]]] = {
    "runner": gen_runner, "artefact": gen_artefact, "env": gen_env, "config": gen_config,
    "checkpoint": gen_checkpoint, "bridge": gen_bridge, "c_host": gen_c_host}


#: Cases per surface (about 1000 in all).
COUNTS: dict[str, int] = {"runner": 230, "artefact": 150, "env": 110, "config": 240, "checkpoint": 100, "bridge": 200,
                          "c_host": 70}


def fresh_cases(generate: Callable[..., list[Case]], fx: Fx, rng: Any, count: int) -> list[Case]:
    """``count`` cases of distinct inputs: the generator is asked for twice as many, repeated inputs are dropped,
    and ``count`` of the rest are drawn (in generation order, so each kind keeps its share)."""
    out: list[Case] = []
    seen: set[str] = set()
    for case in generate(fx, rng, count=2 * count):
        if case.input not in seen:
            seen.add(case.input)
            out.append(case)
    chosen = sorted(int(i) for i in rng.choice(len(out), size=min(count, len(out)), replace=False))
    return [out[i] for i in chosen]


def worker(surface: str, seed: int, wd: Path, start: int) -> None:
    proto = os.fdopen(os.dup(1), "w", buffering=1)
    os.dup2(2, 1)  # what the libraries print goes to the worker's log, not into the protocol
    sys.stdout = sys.stderr

    def send(message: dict[str, Any]) -> None:
        proto.write(json.dumps(message, default=repr) + "\n")
        proto.flush()

    import numpy as np

    fx = Fx(wd)
    t0 = time.perf_counter()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            skip = SETUP[surface](fx)
    except Exception as e:  # a surface that cannot be built is reported as skipped, with why
        traceback.print_exc()
        skip = f"setup failed: {type(e).__name__}: {_first_line(str(e))}"
    if skip:
        send({"skip": skip})
        return
    rng = np.random.default_rng([seed, SURFACES.index(surface)])
    cases = fresh_cases(GENERATE[surface], fx, rng, COUNTS[surface])
    send({"plan": [[c.input, c.timeout] for c in cases], "setup_s": round(time.perf_counter() - t0, 2)})
    for i in range(start, len(cases)):
        send({"start": i})
        send({"result": i, **run_case(cases[i], fx)})
    send({"done": True})


class _Reader:
    """Lines from a worker's protocol pipe, each wait bounded."""

    def __init__(self, fd: int) -> None:
        self.fd, self.buf = fd, b""

    def line(self, timeout: float) -> bytes | None:
        """The next line, ``b""`` at end of file, ``None`` on timeout."""
        deadline = time.monotonic() + timeout
        while b"\n" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.fd], [], [], left)
            if not ready:
                return None
            chunk = os.read(self.fd, 1 << 16)
            if not chunk:
                return b""
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line


def _kill(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the worker's own process group (start_new_session)
    except ProcessLookupError:
        pass
    proc.wait()


def run_surface(surface: str, seed: int, wd: Path, log: Path) -> tuple[list[dict[str, Any]], str | None, float]:
    """The surface's case records (worker results, crashes filled in by the parent), a skip reason, setup seconds."""
    plan: list[list[Any]] | None = None
    results: dict[int, dict[str, Any]] = {}
    start, setup_s = 0, 0.0
    while True:
        with open(log, "ab") as err:
            proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", surface, "--seed",
                                     str(seed), "--workdir", str(wd), "--start", str(start)], stdout=subprocess.PIPE,
                                    stderr=err, stdin=subprocess.DEVNULL, cwd=ROOT, start_new_session=True)
        reader = _Reader(proc.stdout.fileno())
        current: int | None = None
        restart = False
        while True:
            timeout = float(plan[current][1]) if plan is not None and current is not None else SETUP_TIMEOUT_S
            line = reader.line(timeout)
            if line is None or line == b"":
                if line is None:
                    _kill(proc)
                    why = f"no answer within {timeout:.0f} s (hang): worker killed"
                else:
                    rc = proc.wait()
                    why = f"worker died ({'signal ' + str(-rc) if rc < 0 else 'exit status ' + str(rc)})"
                if current is None:
                    if plan is None:
                        return [], f"setup: {why}", setup_s
                    if len(results) >= len(plan):
                        break
                    current = max(results) + 1 if results else start  # died between cases: charge the next one
                results[current] = {"input": plan[current][0], "outcome": "crash", "exception": None,
                                    "message": why, "note": why, "names": [], "seconds": None}
                start = current + 1
                restart = start < len(plan)
                break
            msg = json.loads(line)
            if "skip" in msg:
                proc.wait()
                return [], msg["skip"], setup_s
            if "plan" in msg:
                if plan is None:
                    plan, setup_s = msg["plan"], float(msg["setup_s"])
                current = None
            elif "start" in msg:
                current = int(msg["start"])
            elif "result" in msg:
                results[int(msg.pop("result"))] = msg
                current = None
            elif "done" in msg:
                proc.wait()
                break
        proc.stdout.close()
        if not restart:
            break
    records = [dict(results[i], surface=surface) for i in sorted(results)]
    return records, None, setup_s


def summarise(records: list[dict[str, Any]]) -> dict[str, Any]:
    counts = {o: sum(r["outcome"] == o for r in records) for o in OUTCOMES}
    n = len(records)
    return {"count": n, **counts, "fractions": {o: round(c / n, 4) if n else 0.0 for o, c in counts.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--details", type=Path, default=None, help="write every case as a JSON line here")
    parser.add_argument("--surfaces", default=",".join(SURFACES),
                        help="comma-separated subset of " + ",".join(SURFACES))
    parser.add_argument("--keep", action="store_true", help="keep the work folder (fixtures, worker logs)")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    parser.add_argument("--workdir", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--start", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.seed, args.workdir, args.start)
        return
    surfaces = [s.strip() for s in args.surfaces.split(",") if s.strip()]
    unknown = sorted(set(surfaces) - set(SURFACES))
    if unknown:
        parser.error(f"unknown surfaces {unknown}; valid: {', '.join(SURFACES)}")
    t0 = time.perf_counter()
    wd = Path(tempfile.mkdtemp(prefix="meped_hostile_"))
    records: list[dict[str, Any]] = []
    skipped: dict[str, str] = {}
    by_surface: dict[str, Any] = {}
    try:
        for surface in surfaces:
            ts = time.perf_counter()
            recs, skip, setup_s = run_surface(surface, args.seed, wd, wd / f"{surface}.log")
            if skip:
                skipped[surface] = skip
            else:
                records += recs
                by_surface[surface] = summarise(recs) | {"setup_s": setup_s,
                                                         "wall_s": round(time.perf_counter() - ts, 1)}
            print(f"{surface}: {len(recs)} cases in {time.perf_counter() - ts:.1f} s"
                  + (f" (skipped: {skip})" if skip else ""), file=sys.stderr)
    finally:
        if args.keep:
            print(f"work folder kept: {wd}", file=sys.stderr)
        else:
            shutil.rmtree(wd, ignore_errors=True)
    if args.details:
        with open(args.details, "w") as f:
            for r in records:
                f.write(json.dumps({"surface": r["surface"], **{k: v for k, v in r.items() if k != "surface"}},
                                   default=repr) + "\n")
    summary = {"benchmark": "hostile_inputs", "seed": args.seed, "overall": summarise(records),
               "surfaces": by_surface, "skipped": skipped, "wall_s": round(time.perf_counter() - t0, 1)}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
