"""TorchRL reward transforms: ZMP stability, cost of transport, velocity tracking, and their weighted sum.

Each term transform writes its value under ``("reward_terms", name)`` (shape ``[*batch, 1]``, float32)
and its weighted value to ``reward``; :class:`LocomotionReward` computes several terms and writes
``reward = Σ w_i term_i (+ w_task · the env's own reward)``. Diagnostics go under ``("reward_info", k)``
and degenerate-geometry flags (bool ``[*batch, 1]``) under ``("reward_flags", k)``; all are declared in
the observation spec and zero at reset.

Env keys read (``meped_rl.envs`` conventions, world frame): ``com_pos``, ``com_vel``, ``angular_momentum``,
``foot_pos`` ``[4, 3]``, ``foot_contact``, ``base_pos``, ``base_quat`` (w-first), ``base_lin_vel``,
``command`` (heading 2 + desired velocity 2, body frame), ``actuator_force``, ``joint_vel``; optionally
``("cpg", "lookahead")`` ``[H, 8]`` and ``("cpg", "omega")`` ``[1]`` from the actor, and ``com_acc`` /
``angular_momentum_rate`` if the env provides them (else they are backward differences of ``com_vel`` /
``angular_momentum`` over the control step, between the step's input and output tensordicts).

The per-step arithmetic runs in the float64 NumPy kernels of :mod:`meped_rl.rewards.kernels` (the same
equations as the torch functions of :mod:`.zmp`, :mod:`.stability` and :mod:`.energy`, ~10x fewer
microseconds per step); each transition's inputs are converted once (:class:`RewardInputs`) and its
outputs are written from one float32 buffer.

**Limitation: nominal mass.** The stability and energy terms use the model's nominal total mass
(:func:`meped_rl.assets.total_mass`). Domain randomisation (``DomainRandomization.mass_scale``) scales each
body's mass (up to ±10 %), and the env does not expose the randomised mass, so under randomisation the
total mass used here is off by up to that factor: COT = P / (m g v) by the same ratio, and in the ZMP,
P = C − (n·(C − p) / n·W) W + (n × N) / n·W with W = m (g − a_C), the force term does not depend on m
and only the angular-momentum term (n × N) / n·W (N = −dL/dt, measured by MuJoCo) and the ZMP's
normal-force floor are scaled by it. The CoM, its velocity and the angular momentum are MuJoCo's, of the
randomised robot.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform

from meped_rl.assets import check_variant, load_model, total_mass
from meped_rl.envs.suite import CONTROL_TIMESTEP
from meped_rl.kinematics.chain import base_dimensions
from meped_rl.kinematics.support import diagonal_feet, predict_next_support_line, select_support_diagonal
from meped_rl.rewards import kernels
from meped_rl.rewards.energy import SG90_TORQUE_CONSTANT, SG90_VOLTAGE

TERMS, INFO, FLAGS = "reward_terms", "reward_info", "reward_flags"
LOOKAHEAD_KEY = ("cpg", "lookahead")
OMEGA_KEY = ("cpg", "omega")


def _reset_mask(tensordict: TensorDictBase | None, batch: torch.Size) -> torch.Tensor:
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch, dtype=torch.bool)
    return mask.reshape(batch)


class RewardInputs:
    """One transition's tensors as float64 NumPy arrays ``[F, B]`` (:mod:`.kernels` layout), each converted once.

    ``B`` is the flattened batch. :meth:`next` reads the step's output tensordict, :meth:`prev` its input;
    the heading and the world desired velocity are shared by the terms that need them.
    """

    def __init__(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        self.tensordict, self.next_tensordict = tensordict, next_tensordict
        self.batch = next_tensordict.batch_size
        self.n = self.batch.numel()
        self._cache: dict = {}

    def _convert(self, tensor: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(tensor.detach().cpu().numpy().reshape(self.n, -1).T, dtype=np.float64)

    def next(self, key: str, optional: bool = False) -> np.ndarray | None:
        """``next_tensordict[key]`` as ``[F, B]`` (``None`` for a missing ``optional`` key, else ``KeyError``)."""
        if key not in self._cache:
            tensor = self.next_tensordict.get(key, None) if optional else self.next_tensordict.get(key)
            self._cache[key] = None if tensor is None else self._convert(tensor)
        return self._cache[key]

    def prev(self, key: str) -> np.ndarray:
        """``tensordict[key]`` (the step's input) as ``[F, B]``."""
        if ("prev", key) not in self._cache:
            self._cache["prev", key] = self._convert(self.tensordict.get(key))
        return self._cache["prev", key]

    def heading(self) -> tuple[np.ndarray, np.ndarray]:
        """cos, sin ``[B]`` of the base's yaw (:func:`meped_rl.rewards.kernels.heading`)."""
        if "heading" not in self._cache:
            self._cache["heading"] = kernels.heading(self.next("base_quat"))
        return self._cache["heading"]

    def desired_velocity(self) -> np.ndarray:
        """The next state's commanded velocity in the world, ``[3, B]`` (:func:`.kernels.desired_velocity`)."""
        if "v_d" not in self._cache:
            self._cache["v_d"] = kernels.desired_velocity(self.next("command"), *self.heading())
        return self._cache["v_d"]


class TermOutput(NamedTuple):
    """A term's value ``[B]`` (float64), diagnostics (name → ``[k, B]`` or ``[B]``), flags (name → bool ``[B]``)."""

    value: np.ndarray
    info: dict[str, np.ndarray]
    flags: dict[str, np.ndarray]


def _write(
    next_tensordict: TensorDictBase, batch: torch.Size, floats: list[tuple], flags: list[tuple]
) -> np.ndarray:
    """Write ``(key, array [k, B] or [B])`` as float32 ``[*batch, k]`` and ``(key, bool [B])`` as ``[*batch, 1]``.

    All floats go through one float32 buffer (one cast, one tensor; each key is a view of it). Returns
    that buffer ``[R, B]`` (rows in ``floats`` order).
    """
    n = batch.numel()
    rows = np.concatenate([np.reshape(value, (-1, n)) for _, value in floats]).astype(np.float32)
    buffer = rows.T.reshape(*batch, -1)  # [*batch, R]: each key a view of its columns
    device = next_tensordict.device
    moved = device is not None and device.type != "cpu"
    i = 0
    for key, value in floats:
        k = value.size // n
        tensor = torch.from_numpy(buffer[..., i:i + k])
        next_tensordict.set(key, tensor.to(device) if moved else tensor)
        i += k
    if flags:
        bits = np.array([value for _, value in flags]).T.reshape(*batch, -1)
        for j, (key, _) in enumerate(flags):
            tensor = torch.from_numpy(bits[..., j:j + 1])
            next_tensordict.set(key, tensor.to(device) if moved else tensor)
    return rows


def _term_rows(name: str, out: TermOutput) -> tuple[list[tuple], list[tuple]]:
    floats = [((TERMS, name), out.value), *(((INFO, k), v) for k, v in out.info.items())]
    return floats, [((FLAGS, k), v) for k, v in out.flags.items()]


class RewardTerm(Transform):
    """One reward term as a TorchRL transform: writes ``("reward_terms", name)`` and ``reward``.

    ``reward`` becomes ``weight · term``; with ``accumulate=True`` it is added to the reward already in
    the tensordict instead. Subclasses implement :meth:`evaluate` (and per-env state in
    :meth:`reset_state`, :meth:`extra_specs` for their diagnostics).
    """

    name: str = ""

    def __init__(self, weight: float = 1.0, accumulate: bool = False):
        super().__init__(in_keys=[], out_keys=[])
        self.weight, self.accumulate = float(weight), accumulate

    def evaluate(self, inputs: RewardInputs) -> TermOutput:
        """The term ``[B]``, its diagnostics and flags for the transition held by ``inputs``."""
        raise NotImplementedError

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        """The term ``[*batch]`` (float64) for ``tensordict`` → ``next_tensordict``; writes its info and flags."""
        inputs = RewardInputs(tensordict, next_tensordict)
        out = self.evaluate(inputs)
        floats, flags = _term_rows(self.name, out)
        _write(next_tensordict, inputs.batch, floats[1:], flags)
        return torch.from_numpy(out.value).reshape(inputs.batch)

    def reset_state(self, tensordict_reset: TensorDictBase, mask: torch.Tensor) -> None:
        """Re-initialise per-env state where ``mask [*batch]`` is true, from the reset observation."""

    def extra_specs(self, batch: torch.Size) -> dict:
        """Specs of the diagnostics and flags this term writes (key → spec)."""
        return {}

    def specs(self, batch: torch.Size) -> dict:
        return {(TERMS, self.name): Unbounded(shape=(*batch, 1), dtype=torch.float32), **self.extra_specs(batch)}

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        inputs = RewardInputs(tensordict, next_tensordict)
        with torch.no_grad():
            floats, flags = _term_rows(self.name, self.evaluate(inputs))
            _write(next_tensordict, inputs.batch, floats, flags)
        term = next_tensordict.get((TERMS, self.name))
        reward = self.weight * term
        old = next_tensordict.get("reward", None)
        if self.accumulate and old is not None:
            reward = old + reward.reshape(old.shape)
        next_tensordict.set("reward", reward if old is None else reward.reshape(old.shape).to(old.dtype))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        with torch.no_grad():
            self.reset_state(tensordict_reset, _reset_mask(tensordict, batch))
        for key, spec in self.specs(batch).items():
            tensordict_reset.set(key, spec.zero())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self.specs(observation_spec.shape).items():
            observation_spec[key] = spec
        return observation_spec


class ZMPStabilityReward(RewardTerm):
    """M_stability (SPEC §4, eq. 4.1–4.32) of the transition's next state, as term ``"stability"``.

    Per-env state (batched, reset with the env): the support diagonal, the previous support line
    A_F B_F (the feet of the old diagonal at the moment it was replaced), the time since the current
    line appeared and the measured T_b (below). Support lines: :mod:`meped_rl.kinematics.support`
    (hysteresis rule for three or four feet down). The next line: ``next_line="lookahead"`` predicts it
    from ``("cpg", "lookahead")`` through FK (error if the key is missing), ``"current"`` takes the other
    diagonal's feet where they are now (the fallback), ``"auto"`` uses the lookahead when present. The
    real velocity of eq. 4.19–4.20 is the CoM velocity.

    **[choose] T_b**, the time between two adjacent steps (eq. 4.14, 4.27), per env and per step:

    1. π/ω0 from ``("cpg", "omega")`` ``[*batch, 1]`` when the step's tensordict has it (the DNN-CPG actor
       writes its fundamental ω0 = 2π/T; with the legs a quarter period apart a support line lasts T/2,
       :func:`meped_rl.rewards.stability.step_duration_from_omega`), so μ_b and ω_C follow the commanded
       gait, whose step time spans 0.3–0.8 s (T = 0.6–1.6 s); a non-finite or non-positive ω0 raises;
    2. else the measured duration of the last complete support phase of that env (from one line change
       to the next, :func:`meped_rl.rewards.stability.support_clock`; reset with the env);
    3. else, before a phase has been measured since the reset, ``step_duration`` (default 0.4 s: half
       the 0.8 s period of the walk that reaches the task's commanded speeds).

    A fixed T_b would let μ_b and ω_C reach 0 long before the support line changes in a slow gait.

    The mass m of W = m (g − a_C) is the nominal one (see *Limitation* in the module docstring).

    Flags: ``unsupported`` (no diagonal has both feet down: one foot, airborne, on its back — the last
    line is kept at its feet's current positions), ``zmp_singular`` (normal force below 5 % of the
    weight, see :func:`meped_rl.rewards.zmp.zero_moment_point`), ``support_degenerate`` (coincident
    feet or no support normal). The value stays finite in all of them.

    Computed by :func:`meped_rl.rewards.kernels.stability` (T_b by :func:`.kernels.step_duration_from_omega`
    and :func:`.kernels.support_clock`), the NumPy forms of :func:`meped_rl.rewards.stability.stability_terms`,
    :func:`~meped_rl.rewards.stability.step_duration_from_omega` and
    :func:`~meped_rl.rewards.stability.support_clock`.
    """

    name = "stability"

    def __init__(
        self,
        variant: str = "simplified",
        step_duration: float = 0.4,
        control_dt: float = CONTROL_TIMESTEP,
        next_line: str = "auto",
        lookahead_dt: float | None = None,
        v_min: float = 0.01,
        weight: float = 1.0,
        accumulate: bool = False,
    ):
        super().__init__(weight, accumulate)
        self.variant = check_variant(variant)
        if next_line not in ("auto", "lookahead", "current"):
            raise ValueError(f"next_line must be 'auto', 'lookahead' or 'current', got {next_line!r}")
        for name, value in (("step_duration", step_duration), ("control_dt", control_dt), ("v_min", v_min)):
            if not 0 < value < float("inf"):
                raise ValueError(f"{name} must be finite and > 0, got {value}")
        self.step_duration, self.control_dt, self.next_line, self.v_min = step_duration, control_dt, next_line, v_min
        self.lookahead_dt = control_dt if lookahead_dt is None else lookahead_dt
        self.mass = total_mass(variant)
        self.gravity = tuple(float(g) for g in load_model(variant).opt.gravity)
        self.base_length, self.base_width = base_dimensions(variant)
        self._constants = kernels.stability_constants(self.mass, self.gravity, self.base_length, self.base_width, v_min)
        self._state: dict[str, torch.Tensor] | None = None

    def extra_specs(self, batch: torch.Size) -> dict:
        info = {(INFO, k): Unbounded(shape=(*batch, 3), dtype=torch.float32) for k in ("zmp", "zmp_o")}
        info.update({(INFO, k): Unbounded(shape=(*batch, 1), dtype=torch.float32)
                     for k in ("d_edge", "sin_tau", "d_spt")})
        flags = {(FLAGS, k): Binary(n=1, shape=(*batch, 1), dtype=torch.bool)
                 for k in ("unsupported", "zmp_singular", "support_degenerate")}
        return {**info, **flags}

    def reset_state(self, tensordict_reset: TensorDictBase, mask: torch.Tensor) -> None:
        foot_pos = tensordict_reset.get("foot_pos").double()
        contact = tensordict_reset.get("foot_contact")
        diag, _ = select_support_diagonal(contact, torch.zeros(mask.shape, dtype=torch.long))
        a, b = diagonal_feet(foot_pos, diag)
        fresh = {
            "diag": diag, "prev_a": a, "prev_b": b, "t": torch.zeros(mask.shape, dtype=torch.float64),
            "t_b": torch.full(mask.shape, self.step_duration, dtype=torch.float64),  # measured T_b, default
            "timed": torch.zeros(mask.shape, dtype=torch.bool),  # the current phase began at a line change
        }
        if self._state is None or self._state["diag"].shape != mask.shape:
            self._state = fresh
            return
        for k, v in fresh.items():
            m = mask.reshape(mask.shape + (1,) * (v.ndim - mask.ndim))  # a 1-env batch has shape ()
            self._state[k] = torch.where(m, v, self._state[k])

    def _lookahead_line(self, inputs: RewardInputs, diag: np.ndarray) -> np.ndarray | None:
        """The next line's feet ``[3, 2, B]`` from ``("cpg", "lookahead")`` through FK, or ``None`` for the fallback."""
        lookahead = inputs.tensordict.get(LOOKAHEAD_KEY, None)
        if lookahead is None:
            lookahead = inputs.next_tensordict.get(LOOKAHEAD_KEY, None)
        if self.next_line == "lookahead" and lookahead is None:
            raise KeyError(f"ZMPStabilityReward(next_line='lookahead') needs {LOOKAHEAD_KEY} in the tensordict")
        if lookahead is None or self.next_line == "current":
            return None
        nxt, batch = inputs.next_tensordict, inputs.batch
        com_vel = torch.from_numpy(np.ascontiguousarray(inputs.next("com_vel").T)).reshape(*batch, 3)
        a, b = predict_next_support_line(
            lookahead.double(), nxt.get("base_pos").double(), nxt.get("base_quat").double(),
            com_vel, torch.from_numpy(diag).reshape(batch), self.lookahead_dt, self.variant,
        )
        return np.stack([inputs._convert(a), inputs._convert(b)], 1)

    def _omega_step_duration(self, inputs: RewardInputs) -> np.ndarray | None:
        """T_b = π/ω0 ``[B]`` from ``("cpg", "omega")`` (step input, else output), ``None`` when absent."""
        omega = inputs.tensordict.get(OMEGA_KEY, None)
        if omega is None:
            omega = inputs.next_tensordict.get(OMEGA_KEY, None)
        if omega is None:
            return None
        if omega.numel() != inputs.n:
            raise ValueError(f"{OMEGA_KEY} must have shape {(*inputs.batch, 1)}, got {tuple(omega.shape)}")
        return kernels.step_duration_from_omega(inputs._convert(omega)[0])

    def evaluate(self, inputs: RewardInputs) -> TermOutput:
        nxt, batch, n = inputs.next_tensordict, inputs.batch, inputs.n
        if self._state is None or self._state["diag"].shape != batch:
            self.reset_state(nxt, torch.ones(batch, dtype=torch.bool))
        s = self._state
        com_vel, ang_mom = inputs.next("com_vel"), inputs.next("angular_momentum")
        com_acc = inputs.next("com_acc", optional=True)
        if com_acc is None:
            com_acc = (com_vel - inputs.prev("com_vel")) / self.control_dt
        d_l = inputs.next("angular_momentum_rate", optional=True)
        if d_l is None:
            d_l = (ang_mom - inputs.prev("angular_momentum")) / self.control_dt
        foot_pos = inputs.next("foot_pos").reshape(4, 3, n).transpose(1, 0, 2)  # [3, 4, B]
        current = s["diag"].numpy().reshape(n)
        diag, supported = kernels.select_support(inputs.next("foot_contact"), current)
        switched = diag != current
        # feet [3, line, (A, B), B] of the old line, the new current one and the other diagonal
        feet = kernels.diagonal_feet(foot_pos, np.stack([current, diag, 1 - diag]))
        prev = np.where(switched, feet[:, 0], np.stack([s["prev_a"].numpy().reshape(n, 3).T,
                                                        s["prev_b"].numpy().reshape(n, 3).T], 1))
        t, measured, timed = kernels.support_clock(
            s["t"].numpy().reshape(n), s["t_b"].numpy().reshape(n), s["timed"].numpy().reshape(n), switched,
            self.control_dt,
        )
        step_duration = self._omega_step_duration(inputs)
        if step_duration is None:
            step_duration = measured
        upcoming = self._lookahead_line(inputs, diag)
        if upcoming is None:
            upcoming = feet[:, 2]
        self._state = {
            "diag": torch.from_numpy(diag).reshape(batch),
            "prev_a": torch.from_numpy(np.ascontiguousarray(prev[:, 0].T)).reshape(*batch, 3),
            "prev_b": torch.from_numpy(np.ascontiguousarray(prev[:, 1].T)).reshape(*batch, 3),
            "t": torch.from_numpy(t).reshape(batch),
            "t_b": torch.from_numpy(measured).reshape(batch),
            "timed": torch.from_numpy(timed).reshape(batch),
        }
        cos, sin = inputs.heading()
        terms = kernels.stability(
            inputs.next("com_pos"), com_vel, com_acc, d_l, feet[:, 1], np.concatenate([prev, upcoming], 1), t,
            step_duration, inputs.desired_velocity(), np.stack([cos, sin, np.zeros_like(cos)]), self._constants,
        )
        info = {"zmp": terms.zmp, "zmp_o": terms.zmp_o, "d_edge": terms.d_edge, "sin_tau": terms.sin_tau,
                "d_spt": terms.d_spt}
        flags = {"unsupported": ~supported, "zmp_singular": terms.zmp_singular,
                 "support_degenerate": terms.degenerate}
        return TermOutput(terms.m_stability, info, flags)


class CostOfTransportReward(RewardTerm):
    """−COT (SPEC §5, eq. 4.35–4.37) of the next state, as term ``"energy"``.

    P from ``actuator_force`` and ``joint_vel`` (the actuated joints, in actuator order) with the SG90's
    k_m and V (:mod:`meped_rl.rewards.energy`); v = the CoM's horizontal speed (**[choose]**: the speed of
    transport, in any direction), clipped from below at ``v_min`` (default 1 cm/s, half the slowest
    commanded speed), so COT ≤ P / (m g v_min); m is the nominal mass (see *Limitation* in the module
    docstring). Info: ``cot``, ``power``. Computed by
    :func:`meped_rl.rewards.kernels.cost_of_transport`, the NumPy form of
    :func:`meped_rl.rewards.energy.servo_power` and :func:`meped_rl.rewards.energy.cost_of_transport`.
    """

    name = "energy"

    def __init__(
        self,
        variant: str = "simplified",
        v_min: float = 0.01,
        voltage: float = SG90_VOLTAGE,
        torque_constant: float = SG90_TORQUE_CONSTANT,
        weight: float = 1.0,
        accumulate: bool = False,
    ):
        super().__init__(weight, accumulate)
        if not v_min > 0 or not voltage > 0 or not torque_constant > 0:
            raise ValueError(f"v_min, voltage, torque_constant must be > 0, got {v_min}, {voltage}, {torque_constant}")
        self.mass = total_mass(check_variant(variant))
        self.gravity = float(-load_model(variant).opt.gravity[2])
        self.v_min, self.voltage, self.torque_constant = v_min, voltage, torque_constant

    def extra_specs(self, batch: torch.Size) -> dict:
        return {(INFO, k): Unbounded(shape=(*batch, 1), dtype=torch.float32) for k in ("cot", "power")}

    def evaluate(self, inputs: RewardInputs) -> TermOutput:
        torque, joint_vel = inputs.next("actuator_force"), inputs.next("joint_vel")
        if torque.shape != joint_vel.shape:
            raise ValueError(f"actuator_force {torque.shape[0]} and joint_vel {joint_vel.shape[0]} entries must match")
        cot, power = kernels.cost_of_transport(
            torque, joint_vel, inputs.next("com_vel"), self.mass * self.gravity, self.v_min,
            self.voltage / self.torque_constant,
        )
        return TermOutput(-cot, {"cot": cot, "power": power}, {})


class VelocityTrackingReward(RewardTerm):
    """exp(−‖v − v_d‖² / σ²) of the base's horizontal velocity against the command, term ``"velocity"``.

    v_d is the command's desired velocity turned from the body's heading frame into the world; σ
    (default 0.025 m/s) is about a third of the top commanded speed. In [0, 1].
    """

    name = "velocity"

    def __init__(self, sigma: float = 0.025, weight: float = 1.0, accumulate: bool = False):
        super().__init__(weight, accumulate)
        if not sigma > 0:
            raise ValueError(f"sigma must be > 0 (m/s), got {sigma}")
        self.sigma = sigma

    def evaluate(self, inputs: RewardInputs) -> TermOutput:
        value = kernels.velocity_tracking(inputs.next("base_lin_vel"), inputs.desired_velocity(), self.sigma)
        return TermOutput(value, {}, {})


class LocomotionReward(Transform):
    """``reward = Σ_i w_i term_i + w_task · reward_task`` over the given terms; every term is logged.

    ``terms`` are :class:`RewardTerm` instances (their own ``weight``/``accumulate`` are ignored here);
    ``weights`` maps each term's name, and optionally ``"task"`` (the env's own reward, default 0), to a
    weight. A term with weight 0 is still computed and written under ``("reward_terms", name)``. The sum
    is taken in float32 over the float32 terms, in the order of ``terms``.
    """

    def __init__(self, terms: list[RewardTerm], weights: Mapping[str, float]):
        super().__init__(in_keys=[], out_keys=[])
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate reward terms: {names}")
        unknown = set(weights) - {*names, "task"}
        if unknown:
            raise ValueError(f"unknown reward weights {sorted(unknown)}; valid: {sorted({*names, 'task'})}")
        self.terms = torch.nn.ModuleList(terms)
        self.weights = {name: float(weights.get(name, 0.0)) for name in [*names, "task"]}

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        inputs = RewardInputs(tensordict, next_tensordict)
        with torch.no_grad():
            outs = [term.evaluate(inputs) for term in self.terms]
        values = [((TERMS, term.name), out.value) for term, out in zip(self.terms, outs, strict=True)]
        floats, flags = list(values), []
        for term, out in zip(self.terms, outs, strict=True):
            rows = _term_rows(term.name, out)
            floats += rows[0][1:]
            flags += rows[1]
        rows = _write(next_tensordict, inputs.batch, floats, flags)
        total = np.float32(0.0)
        for i, term in enumerate(self.terms):
            total = total + np.float32(self.weights[term.name]) * rows[i]
        reward = torch.from_numpy(np.asarray(total, dtype=np.float32)).reshape(*inputs.batch, 1)
        old = next_tensordict.get("reward", None)
        if old is not None:
            reward = reward.to(old.device)
            reward = (reward + self.weights["task"] * old.reshape(reward.shape)).reshape(old.shape).to(old.dtype)
        next_tensordict.set("reward", reward)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        for term in self.terms:
            tensordict_reset = term._reset(tensordict, tensordict_reset)
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for term in self.terms:
            observation_spec = term.transform_observation_spec(observation_spec)
        return observation_spec


REWARD_KINDS = ("locomotion", "task", "stability", "energy", "velocity")
DEFAULT_WEIGHTS = {"stability": 10.0, "energy": 0.01, "velocity": 1.0, "task": 0.0}
_TERM_OPTIONS = {
    "stability": {"step_duration", "control_dt", "next_line", "lookahead_dt", "v_min"},
    "energy": {"cot_v_min", "voltage", "torque_constant"},
    "velocity": {"sigma"},
}


def _build_terms(variant: str, options: dict) -> list[RewardTerm]:
    allowed = set().union(*_TERM_OPTIONS.values())
    unknown = set(options) - allowed
    if unknown:
        raise ValueError(f"unknown reward options {sorted(unknown)}; valid: {sorted(allowed)}")
    stab = {k: options[k] for k in _TERM_OPTIONS["stability"] if k in options}
    energy = {k: options[k] for k in ("voltage", "torque_constant") if k in options}
    if "cot_v_min" in options:
        energy["v_min"] = options["cot_v_min"]
    return [
        ZMPStabilityReward(variant, **stab),
        CostOfTransportReward(variant, **energy),
        VelocityTrackingReward(**{k: options[k] for k in ("sigma",) if k in options}),
    ]


def make_reward_transform(
    kind: str = "locomotion",
    variant: str = "simplified",
    weights: Mapping[str, float] | None = None,
    **options,
) -> Transform:
    """The reward transform the env factory appends (after ``DoubleToFloat``/``InitTracker``).

    ``kind``:

    - ``"locomotion"``: :class:`LocomotionReward` over stability, energy and velocity with
      :data:`DEFAULT_WEIGHTS` (``{"stability": 10, "energy": 0.01, "velocity": 1, "task": 0}``) updated
      by ``weights``;
    - ``"task"``: the same terms logged, ``reward`` left as the env's own (weights ``{"task": 1}``);
    - ``"stability"`` / ``"energy"`` / ``"velocity"``: that one term, ``reward = weight · term``
      (``weights[kind]``, default 1).

    ``options``: ``step_duration`` (the default T_b, see :class:`ZMPStabilityReward`), ``control_dt``,
    ``next_line``, ``lookahead_dt``, ``v_min`` (stability), ``cot_v_min``, ``voltage``, ``torque_constant``
    (energy), ``sigma`` (velocity). Bad names or values raise ``ValueError`` naming them.
    """
    if kind not in REWARD_KINDS:
        raise ValueError(f"unknown reward kind {kind!r}; valid kinds: {', '.join(REWARD_KINDS)}")
    weights = dict(weights or {})
    for name, value in weights.items():
        if not isinstance(value, int | float) or value != value or abs(value) == float("inf"):
            raise ValueError(f"reward weight {name!r} must be a finite number, got {value!r}")
    terms = _build_terms(check_variant(variant), options)
    if kind in ("stability", "energy", "velocity"):
        unknown = set(weights) - {kind}
        if unknown:
            raise ValueError(f"unknown reward weights {sorted(unknown)} for kind {kind!r}; valid: [{kind!r}]")
        term = next(t for t in terms if t.name == kind)
        term.weight = float(weights.get(kind, 1.0))
        return term
    base = dict(DEFAULT_WEIGHTS) if kind == "locomotion" else {"task": 1.0}
    unknown = set(weights) - set(DEFAULT_WEIGHTS)
    if unknown:
        raise ValueError(f"unknown reward weights {sorted(unknown)}; valid: {sorted(DEFAULT_WEIGHTS)}")
    base.update(weights)
    return LocomotionReward(terms, base)
