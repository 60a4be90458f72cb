"""Policy step latency at batch 1 (µs): eager core, TorchScript, torch.export, AOTInductor, and the C export.

Prints one JSON line. Each figure is the median over ``--iters`` calls of the deployment signature
``(observation [1, 26], command [1, 2], cpg_state [1, n, 2]) -> (action, next_state)`` under
``torch.no_grad()``, the state fed back as in a control loop, after a warm-up; ``runner_*`` go through
``PolicyRunner.step`` (numpy in and out, input, command-limit and envelope checks, the clamp to the joint
ranges, the output check), what the robot loop calls, for every format (the AOTInductor package written by
``runner.compile_aoti_package`` and loaded by ``load_policy`` against the digest its build wrote), and
``runner_over_program_*`` is its ratio to the bare program call; ``load_*_ms`` is ``load_policy`` (archive
CRCs, member checks and seal, metadata and weights-hash checks, one probe step). ``c_host_us`` is the C
export's step compiled for this CPU (``meped_rl.export.c.host``, through ctypes).
``runner_torchscript_default_threads_us`` is the TorchScript runner with torch's default thread count, the
setting ``load_policy`` now replaces by ``--threads`` (1). The default DNN-CPG architecture is used
(``--checkpoint`` for a trained one: same cost).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from meped_rl.assets import ACTUATOR_NAMES, actuator_ranges
from meped_rl.export.archive import read_digest_file
from meped_rl.export.pipeline import (
    DeployTarget,
    build_metadata,
    deploy_wrapper,
    load_core,
    observation_layout,
    save_exported,
    save_torchscript,
)
from meped_rl.export.runner import compile_aoti_package, load_policy
from meped_rl.modules import DNNCPG, ROBOT_STATE_KEYS


def _median_us(fn, state, iters: int, warmup: int = 200) -> float:
    times = np.empty(iters)
    with torch.no_grad():
        for _ in range(warmup):
            state = fn(state)
        for i in range(iters):
            t0 = time.perf_counter()
            state = fn(state)
            times[i] = time.perf_counter() - t0
    return float(np.median(times) * 1e6)


def _c_host_us(core: torch.nn.Module, obs: np.ndarray, cmd: np.ndarray, out: Path, iters: int) -> dict[str, object]:
    """The C export's step on this CPU (host build, ctypes), or why it could not be built."""
    from meped_rl.export.c import host, render
    from meped_rl.export.pipeline import COMMAND_LAYOUT

    try:
        d = render.write_c_export(core, out, (obs[None], cmd[None]), observation_layout(ROBOT_STATE_KEYS),
                                  COMMAND_LAYOUT)  # fmt: skip
        policy = host.load_host_policy(d)
    except (FileNotFoundError, OSError, ValueError) as e:
        return {"c_host_us": None, "c_error": f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"}
    return {"c_host_us": _median_us(lambda s: policy.step_q(obs, cmd), None, iters)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None)
    p.add_argument("--iters", type=int, default=3000)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-aoti", action="store_true", help="skip the AOTInductor build (it takes a minute)")
    p.add_argument("--default-threads", type=int, default=None, help="torch's default thread count (this machine's)")
    args = p.parse_args()
    if args.default_threads is None:
        args.default_threads = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    ranges = actuator_ranges("simplified")
    core = load_core(args.checkpoint) if args.checkpoint else DNNCPG(
        action_low=ranges[:, 0].tolist(), action_high=ranges[:, 1].tolist()
    )  # fmt: skip
    policy = deploy_wrapper(core.eval()).eval()
    obs = torch.zeros(1, 26)
    obs[:, 16] = 1.0
    cmd = torch.zeros(1, core.motion_dim)  # the core's command width; 0.05 in the first entry (forward)
    cmd[0, 0] = 0.05
    obs_np, cmd_np = obs[0].numpy(), cmd[0].numpy()
    result: dict[str, object] = {"benchmark": "export_latency", "batch": 1, "unit": "us", "threads": args.threads,
                                 "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
                                 "num_oscillators": core.num_oscillators}  # fmt: skip

    def loop(fn):
        return lambda s: fn(obs, cmd, s)[1]

    result["eager_us"] = _median_us(loop(policy), policy.initial_state(1), args.iters)
    with tempfile.TemporaryDirectory() as d:
        layout = observation_layout(ROBOT_STATE_KEYS)
        paths = {"torchscript": Path(d) / "p.pt", "torch.export": Path(d) / "p.pt2"}
        for kind, path in paths.items():
            meta = build_metadata(policy, kind, layout, DeployTarget(ACTUATOR_NAMES, ranges.tolist(), 0.02),
                                  {"class": "DNNCPG"})
            if kind == "torchscript":
                save_torchscript(policy, path, meta)
            else:
                save_exported(policy, path, meta, 26)
        kinds = [("torchscript", "torchscript", paths["torchscript"]),
                 ("torch.export", "torch_export", paths["torch.export"])]
        if args.no_aoti:
            result["runner_aoti_us"] = None
        else:
            try:
                t0 = time.perf_counter()
                aoti = compile_aoti_package(paths["torch.export"], Path(d) / "p_aoti.pt2")
                result["aoti_build_s"] = round(time.perf_counter() - t0, 1)
                kinds.append(("aotinductor", "aoti", aoti))
            except Exception as e:  # no C++ toolchain, unsupported op, ...: report, do not fail the others
                result["runner_aoti_us"] = None
                result["aoti_error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:200]}"
        for kind, key, path in kinds:
            t0 = time.perf_counter()
            pin = read_digest_file(f"{path}.sha256") if kind == "aotinductor" else None  # native code: pinned
            runner = load_policy(path, threads=args.threads, sha256=pin)  # archive checks, seal, metadata, probe
            result[f"load_{key}_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
            assert runner.metadata["artefact"] == kind
            result[f"{key}_us"] = _median_us(loop(runner.program), runner.initial_state(1), args.iters)
            runner.reset()
            step = lambda s, r=runner: r.step(obs_np, cmd_np)  # noqa: E731
            result[f"runner_{key}_us"] = _median_us(step, None, args.iters)
            # What PolicyRunner.step adds to the program's own call (numpy in/out, input, command-limit
            # and output checks), as a ratio measured in the same run.
            result[f"runner_over_program_{key}"] = round(result[f"runner_{key}_us"] / result[f"{key}_us"], 2)
        # The runner before it set threads: torch's default count on this machine, same run.
        runner = load_policy(paths["torchscript"], threads=args.default_threads)
        result["default_threads"] = args.default_threads
        result["runner_torchscript_default_threads_us"] = _median_us(
            lambda s: runner.step(obs_np, cmd_np), None, max(200, args.iters // 5))
        torch.set_num_threads(args.threads)
        result.update(_c_host_us(core, obs_np, cmd_np, Path(d) / "c", args.iters))
    for k, v in list(result.items()):
        if k.endswith("_us") and isinstance(v, float):
            result[k] = round(v, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
