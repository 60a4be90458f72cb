"""Which MuJoCo batch stepper the env core uses: ``mujoco.rollout`` or ``mujoco.batch``.

Prints one JSON line: for B robots (one ``MjModel`` each, as for per-robot domain randomisation) and 1 or 2
threads, control steps/s (B x one call of ``substeps`` substeps) of

- ``loop``: ``mj_step`` from Python over B ``MjData`` (one thread: it holds the GIL);
- ``rollout``: ``mujoco.rollout.Rollout(nthread)``, the state passed in and out as mjSTATE_FULLPHYSICS rows;
- ``batch``: ``mujoco.batch.Batch(persistent=True)``, ``step(substeps, stage=mjSTAGE_VEL)``;

each as a ratio to ``loop`` (alternating windows, best of ``--repeats``), and whether 50 control steps
under random controls end bit-identical to ``loop`` (``rollout`` cannot: its state rows carry no solver
warm start, so each call restarts the constraint solver cold).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import mujoco
import numpy as np
from mujoco import batch as mjbatch
from mujoco import rollout as mjrollout

from meped_rl.envs import CONTROL_TIMESTEP, load

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value


def _robots(variant: str, count: int) -> tuple[list[mujoco.MjModel], list[mujoco.MjData]]:
    models, datas = [], []
    for i in range(count):
        env = load("walk", variant, random=i)
        env.reset()
        models.append(env.physics.model.ptr)
        datas.append(env.physics.data.ptr)
    return models, datas


class Loop:
    def __init__(self, models, datas, substeps):
        self.models, self.substeps = models, substeps
        self.datas = [mujoco.MjData(m) for m in models]
        for m, src, dst in zip(models, datas, self.datas, strict=True):
            mujoco.mj_copyData(dst, m, src)

    def step(self, ctrl: np.ndarray) -> None:
        for m, d, c in zip(self.models, self.datas, ctrl, strict=True):
            d.ctrl[:] = c
            mujoco.mj_step(m, d, self.substeps)

    def qpos(self) -> np.ndarray:
        return np.stack([d.qpos for d in self.datas])


class Rollout:
    def __init__(self, models, datas, substeps, threads):
        self.models, self.substeps = models, substeps
        self.pool = mjrollout.Rollout(nthread=threads)
        self.work = [mujoco.MjData(models[0]) for _ in range(threads)]
        self.state = np.stack([_get_state(m, d) for m, d in zip(models, datas, strict=True)])
        n, ns = self.state.shape
        self.out = np.empty((n, substeps, ns))
        self.sensors = np.empty((n, substeps, models[0].nsensordata))
        self.nq = models[0].nq

    def step(self, ctrl: np.ndarray) -> None:
        control = np.repeat(ctrl[:, None], self.substeps, axis=1)
        self.pool.rollout(self.models, self.work, self.state, control, state=self.out, sensordata=self.sensors,
                          nstep=self.substeps, skip_checks=True)
        self.state[:] = self.out[:, -1]

    def qpos(self) -> np.ndarray:
        return self.state[:, 1:1 + self.nq]  # after the time


class Batch:
    def __init__(self, models, datas, substeps, threads):
        self.substeps = substeps
        self.batch = mjbatch.Batch(models[0], len(models), nthread=threads, persistent=True)
        self.batch.set_models(models)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION.value
        for i, (m, d) in enumerate(zip(models, datas, strict=True)):
            mujoco.mj_getState(m, d, self.batch.state[i], spec)
        self.ctrl, self._qpos = self.batch.bind("ctrl"), self.batch.bind("qpos")

    def step(self, ctrl: np.ndarray) -> None:
        self.ctrl[:] = ctrl
        self.batch.step(nstep=self.substeps, stage=mujoco.mjtStage.mjSTAGE_VEL.value)

    def qpos(self) -> np.ndarray:
        return self._qpos.copy()


def _get_state(m: mujoco.MjModel, d: mujoco.MjData) -> np.ndarray:
    state = np.empty(mujoco.mj_stateSize(m, FULL))
    mujoco.mj_getState(m, d, state, FULL)
    return state


def _window(stepper, ctrl: np.ndarray, seconds: float) -> float:
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        stepper.step(ctrl)
        n += ctrl.shape[0]
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--variant", default="simplified")
    parser.add_argument("--seconds", type=float, default=1.0, help="measuring time per figure")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    models1, _ = _robots(args.variant, 1)
    substeps = round(CONTROL_TIMESTEP / models1[0].opt.timestep)
    out = {"benchmark": "physics_backend", "variant": args.variant, "substeps": substeps, "cpus": os.cpu_count(),
           "load_avg_1min_before": round(os.getloadavg()[0], 2)}
    rng = np.random.default_rng(0)
    for robots in (1, 16, 64):
        models, datas = _robots(args.variant, robots)
        lo, hi = models[0].actuator_ctrlrange.T
        hold = np.zeros((robots, models[0].nu))
        for threads in (1, 2):
            steppers = {"loop": Loop(models, datas, substeps), "rollout": Rollout(models, datas, substeps, threads),
                        "batch": Batch(models, datas, substeps, threads)}
            best = dict.fromkeys(steppers, 0.0)
            for _ in range(args.repeats):
                for name, stepper in steppers.items():
                    best[name] = max(best[name], _window(stepper, hold, args.seconds / args.repeats))
            name = f"{robots}x{threads}thread"
            for kind in ("rollout", "batch"):
                out[f"{kind}_ratio_{name}"] = round(best[kind] / best["loop"], 3)
            out[f"loop_steps_per_s_{name}"] = round(best["loop"])
        # bit-exactness against mj_step over 50 control steps of random targets
        steppers = {"loop": Loop(models, datas, substeps), "rollout": Rollout(models, datas, substeps, 1),
                    "batch": Batch(models, datas, substeps, 1)}
        for _ in range(50):
            ctrl = rng.uniform(lo, hi, size=(robots, len(lo)))
            for stepper in steppers.values():
                stepper.step(ctrl)
        truth = steppers["loop"].qpos()
        for kind in ("rollout", "batch"):
            out[f"{kind}_max_qpos_diff_{robots}"] = float(np.abs(steppers[kind].qpos() - truth).max())
    out["load_avg_1min_after"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
