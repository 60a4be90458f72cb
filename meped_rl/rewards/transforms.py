"""TorchRL reward transforms: ZMP stability, cost of transport, velocity tracking, and their weighted sum.

Each term transform writes its value under ``("reward_terms", name)`` (shape ``[*batch, 1]``, float32)
and its weighted value to ``reward``; :class:`LocomotionReward` computes several terms and writes
``reward = Σ w_i term_i (+ w_task · the env's own reward)``. Diagnostics go under ``("reward_info", k)``
and degenerate-geometry flags (bool ``[*batch, 1]``) under ``("reward_flags", k)``; all are declared in
the observation spec and zero at reset.

Env keys read (``meped_rl.envs`` conventions, world frame): ``com_pos``, ``com_vel``, ``angular_momentum``,
``foot_pos`` ``[4, 3]``, ``foot_contact``, ``base_pos``, ``base_quat`` (w-first), ``base_lin_vel``,
``command`` (heading 2 + desired velocity 2, body frame), ``actuator_force``, ``joint_vel``; optionally
``("cpg", "lookahead")`` ``[H, 8]`` from the actor, and ``com_acc`` / ``angular_momentum_rate`` if the env
provides them (else they are backward differences of ``com_vel`` / ``angular_momentum`` over the control
step, between the step's input and output tensordicts).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Binary, Composite, Unbounded
from torchrl.envs import Transform

from meped_rl.assets import check_variant, load_model, total_mass
from meped_rl.kinematics.chain import base_dimensions
from meped_rl.kinematics.support import diagonal_feet, predict_next_support_line, select_support_diagonal
from meped_rl.rewards.energy import SG90_TORQUE_CONSTANT, SG90_VOLTAGE, servo_power
from meped_rl.rewards.stability import stability_terms

TERMS, INFO, FLAGS = "reward_terms", "reward_info", "reward_flags"
CONTROL_DT = 0.02  # s, the project's control period
LOOKAHEAD_KEY = ("cpg", "lookahead")


def _reset_mask(tensordict: TensorDictBase | None, batch: torch.Size) -> torch.Tensor:
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch, dtype=torch.bool)
    return mask.reshape(batch)


def _heading_frame(base_quat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World unit vectors ``[..., 3]`` of the body's heading (its x axis made horizontal) and its left."""
    w, x, y, z = base_quat.unbind(-1)
    fx, fy = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
    yaw = torch.atan2(fy, fx)  # 0 when the body x axis points straight up or down: finite
    zero = torch.zeros_like(yaw)
    fwd = torch.stack([torch.cos(yaw), torch.sin(yaw), zero], -1)
    left = torch.stack([-torch.sin(yaw), torch.cos(yaw), zero], -1)
    return fwd, left


def desired_velocity_world(command: torch.Tensor, base_quat: torch.Tensor) -> torch.Tensor:
    """The command's desired velocity (body frame, entries 2:4) in the world ``[..., 3]`` (horizontal)."""
    fwd, left = _heading_frame(base_quat)
    return command[..., 2:3] * fwd + command[..., 3:4] * left


class RewardTerm(Transform):
    """One reward term as a TorchRL transform: writes ``("reward_terms", name)`` and ``reward``.

    ``reward`` becomes ``weight · term``; with ``accumulate=True`` it is added to the reward already in
    the tensordict instead. Subclasses implement :meth:`compute` (and per-env state in
    :meth:`reset_state`, :meth:`extra_specs` for their diagnostics).
    """

    name: str = ""

    def __init__(self, weight: float = 1.0, accumulate: bool = False):
        super().__init__(in_keys=[], out_keys=[])
        self.weight, self.accumulate = float(weight), accumulate

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        """The term ``[*batch]`` for the transition ``tensordict`` → ``next_tensordict`` (may add info keys)."""
        raise NotImplementedError

    def reset_state(self, tensordict_reset: TensorDictBase, mask: torch.Tensor) -> None:
        """Re-initialise per-env state where ``mask [*batch]`` is true, from the reset observation."""

    def extra_specs(self, batch: torch.Size) -> dict:
        """Specs of the diagnostics and flags this term writes (key → spec)."""
        return {}

    def specs(self, batch: torch.Size) -> dict:
        return {(TERMS, self.name): Unbounded(shape=(*batch, 1), dtype=torch.float32), **self.extra_specs(batch)}

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad():
            term = self.compute(tensordict, next_tensordict).float().unsqueeze(-1)
        next_tensordict.set((TERMS, self.name), term)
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
    A_F B_F (the feet of the old diagonal at the moment it was replaced) and the time since the current
    line appeared. Support lines: :mod:`meped_rl.kinematics.support` (hysteresis rule for three or four
    feet down). The next line: ``next_line="lookahead"`` predicts it from ``("cpg", "lookahead")`` through
    FK (error if the key is missing), ``"current"`` takes the other diagonal's feet where they are now
    (the fallback), ``"auto"`` uses the lookahead when present. ``step_duration`` is T_b, the time
    between support-line changes (default 0.4 s: half the 0.8 s period of the walk that reaches the
    task's commanded speeds). The real velocity of eq. 4.19–4.20 is the CoM velocity.

    Flags: ``unsupported`` (no diagonal has both feet down: one foot, airborne, on its back — the last
    line is kept at its feet's current positions), ``zmp_singular`` (normal force below 5 % of the
    weight, see :func:`meped_rl.rewards.zmp.zero_moment_point`), ``support_degenerate`` (coincident
    feet or no support normal). The value stays finite in all of them.
    """

    name = "stability"

    def __init__(
        self,
        variant: str = "simplified",
        step_duration: float = 0.4,
        control_dt: float = CONTROL_DT,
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
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        self.step_duration, self.control_dt, self.next_line, self.v_min = step_duration, control_dt, next_line, v_min
        self.lookahead_dt = control_dt if lookahead_dt is None else lookahead_dt
        self.mass = total_mass(variant)
        self.gravity = tuple(float(g) for g in load_model(variant).opt.gravity)
        self.base_length, self.base_width = base_dimensions(variant)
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
        fresh = {"diag": diag, "prev_a": a, "prev_b": b, "t": torch.zeros(mask.shape, dtype=torch.float64)}
        if self._state is None or self._state["diag"].shape != mask.shape:
            self._state = fresh
            return
        for k, v in fresh.items():
            m = mask.reshape(*mask.shape, *([1] * (v.ndim - mask.ndim)))
            self._state[k] = torch.where(m, v, self._state[k])

    def _next_line(self, tensordict, next_td, diag, foot_pos, base_vel):
        lookahead = tensordict.get(LOOKAHEAD_KEY, None)
        if lookahead is None:
            lookahead = next_td.get(LOOKAHEAD_KEY, None)
        if self.next_line == "lookahead" and lookahead is None:
            raise KeyError(f"ZMPStabilityReward(next_line='lookahead') needs {LOOKAHEAD_KEY} in the tensordict")
        if lookahead is None or self.next_line == "current":
            return diagonal_feet(foot_pos, 1 - diag)
        return predict_next_support_line(
            lookahead.double(), next_td.get("base_pos").double(), next_td.get("base_quat").double(),
            base_vel, diag, self.lookahead_dt, self.variant,
        )

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        nxt = next_tensordict
        get = lambda key: nxt.get(key).double()  # noqa: E731
        if self._state is None or self._state["diag"].shape != nxt.batch_size:
            self.reset_state(nxt, torch.ones(nxt.batch_size, dtype=torch.bool))
        s = self._state
        com_vel, ang_mom = get("com_vel"), get("angular_momentum")
        com_acc = nxt.get("com_acc", None)
        if com_acc is None:
            com_acc = (com_vel - tensordict.get("com_vel").double()) / self.control_dt
        d_l = nxt.get("angular_momentum_rate", None)
        if d_l is None:
            d_l = (ang_mom - tensordict.get("angular_momentum").double()) / self.control_dt
        foot_pos = get("foot_pos")
        diag, supported = select_support_diagonal(nxt.get("foot_contact"), s["diag"])
        switched = diag != s["diag"]
        old_a, old_b = diagonal_feet(foot_pos, s["diag"])
        s["prev_a"] = torch.where(switched.unsqueeze(-1), old_a, s["prev_a"])
        s["prev_b"] = torch.where(switched.unsqueeze(-1), old_b, s["prev_b"])
        s["t"] = torch.where(switched, torch.zeros_like(s["t"]), s["t"] + self.control_dt)
        s["diag"] = diag
        base_quat = get("base_quat")
        fwd, _ = _heading_frame(base_quat)
        terms = stability_terms(
            get("com_pos"), com_vel, com_acc.double(), d_l.double(), self.mass,
            diagonal_feet(foot_pos, diag), (s["prev_a"], s["prev_b"]),
            self._next_line(tensordict, nxt, diag, foot_pos, com_vel),
            s["t"], self.step_duration, desired_velocity_world(get("command"), base_quat),
            self.base_length, self.base_width, self.gravity, fwd, self.v_min,
        )
        for k in ("zmp", "zmp_o"):
            nxt.set((INFO, k), getattr(terms, k).float())
        for k in ("d_edge", "sin_tau", "d_spt"):
            nxt.set((INFO, k), getattr(terms, k).float().unsqueeze(-1))
        nxt.set((FLAGS, "unsupported"), (~supported).unsqueeze(-1))
        nxt.set((FLAGS, "zmp_singular"), terms.zmp_singular.unsqueeze(-1))
        nxt.set((FLAGS, "support_degenerate"), terms.frame.degenerate.unsqueeze(-1))
        return terms.m_stability


class CostOfTransportReward(RewardTerm):
    """−COT (SPEC §5, eq. 4.35–4.37) of the next state, as term ``"energy"``.

    P from ``actuator_force`` and ``joint_vel`` (the actuated joints, in actuator order) with the SG90's
    k_m and V (:mod:`meped_rl.rewards.energy`); v = the CoM's horizontal speed (**[choose]**: the speed of
    transport, in any direction), clipped from below at ``v_min`` (default 1 cm/s, half the slowest
    commanded speed), so COT ≤ P / (m g v_min). Info: ``cot``, ``power``.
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

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        nxt = next_tensordict
        p_mech, p_elec = servo_power(
            nxt.get("actuator_force").double(), nxt.get("joint_vel").double(), self.voltage, self.torque_constant
        )
        speed = torch.linalg.vector_norm(nxt.get("com_vel").double()[..., :2], dim=-1)
        cot = (p_mech + p_elec) / (self.mass * self.gravity * speed.clamp_min(self.v_min))
        nxt.set((INFO, "cot"), cot.float().unsqueeze(-1))
        nxt.set((INFO, "power"), (p_mech + p_elec).float().unsqueeze(-1))
        return -cot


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

    def compute(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> torch.Tensor:
        nxt = next_tensordict
        v_d = desired_velocity_world(nxt.get("command").double(), nxt.get("base_quat").double())
        err = nxt.get("base_lin_vel").double()[..., :2] - v_d[..., :2]
        return torch.exp(-(err**2).sum(-1) / self.sigma**2)


class LocomotionReward(Transform):
    """``reward = Σ_i w_i term_i + w_task · reward_task`` over the given terms; every term is logged.

    ``terms`` are :class:`RewardTerm` instances (their own ``weight``/``accumulate`` are ignored here);
    ``weights`` maps each term's name, and optionally ``"task"`` (the env's own reward, default 0), to a
    weight. A term with weight 0 is still computed and written under ``("reward_terms", name)``.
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
        old = next_tensordict.get("reward", None)
        total = 0.0
        with torch.no_grad():
            for term in self.terms:
                value = term.compute(tensordict, next_tensordict).float().unsqueeze(-1)
                next_tensordict.set((TERMS, term.name), value)
                total = total + self.weights[term.name] * value
        if old is not None:
            total = (total + self.weights["task"] * old.reshape(total.shape)).reshape(old.shape).to(old.dtype)
        next_tensordict.set("reward", total)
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

    ``options``: ``step_duration``, ``control_dt``, ``next_line``, ``lookahead_dt``, ``v_min`` (stability),
    ``cot_v_min``, ``voltage``, ``torque_constant`` (energy), ``sigma`` (velocity). Bad names or values
    raise ``ValueError`` naming them.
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
