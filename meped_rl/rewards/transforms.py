"""The locomotion reward as one TorchRL transform: one dict of terms, one dict of weights, one sum.

:class:`LocomotionReward` computes every term of :data:`meped_rl.rewards.step.TERM_NAMES` each step
(:func:`meped_rl.rewards.step.reward_step`, compiled) and writes

- ``reward = Σ_i w_i term_i`` (``weights``; ``task`` is the env's own reward, weight 0 by default);
- each term under ``("reward_terms", name)`` (``[B, 1]`` float32), weight 0 or not, for logging and model
  selection; diagnostics under ``("reward_info", k)`` and degenerate-geometry flags under
  ``("reward_flags", k)`` (bool);
- the per-robot reward state (:class:`meped_rl.rewards.step.RewardState`) under ``("reward_state", k)``
  and ``mean_velocity`` (the gait-averaged heading-frame twist ``[v̄_forward, v̄_left, ω̄_z]``, which the critic
  may read): declared observation specs, initialised at
  reset for the robots the ``_reset`` mask names and kept for the others, read back from the step's input
  tensordict (the way a primer carries recurrent state). Nothing about an episode lives in the transform,
  so a rollout split in two equals one rollout, and any robot's state can be stored and restored.

The env's batch is ``(num_envs,)`` (1 included).

Env keys read (``meped_rl.envs`` conventions, world frame): ``com_pos``, ``com_vel``, ``angular_momentum``,
``foot_pos`` ``[4, 3]``, ``foot_contact``, ``base_pos``, ``base_quat`` (w-first), ``base_lin_vel``,
``base_ang_vel`` (body frame), ``command`` (``[v_forward, yaw_rate]``, heading frame), ``actuator_force``,
``joint_vel``, ``reward``;
``com_acc`` / ``angular_momentum_rate`` if the env provides them (else backward differences of ``com_vel`` /
``angular_momentum`` against the step's input); from the actor, when present, ``("cpg", "lookahead")``
``[H, 8]`` (the next support line through FK, SPEC §4 eq. 4.8–4.17) and ``("cpg", "omega")`` ``[1]`` (T_b).

**Limitation: nominal mass.** The stability and energy terms use the model's nominal total mass
(:func:`meped_rl.assets.total_mass`). Domain randomisation scales each body's mass
(``DomainRandomization.mass_scale``, ×0.8–1.2 in the DDPG recipe's defaults) and adds a payload (up to +50 %
of the robot's mass there), and the env does not expose the randomised mass, so under randomisation the total
mass used here is off by up to that factor (the real robot up to about 1.7× the nominal mass): COT = P / (m g
v) by the same ratio, and in the ZMP, P = C − (n·(C − p) / n·W) W + (n × N) / n·W with W = m (g − a_C), the
force term does not depend on m and only the angular-momentum term (n × N) / n·W (N = −dL/dt, measured by
MuJoCo) and the ZMP's normal-force floor are scaled by it. The CoM, its velocity and the angular momentum are
MuJoCo's, of the randomised robot.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import types
from collections.abc import Callable, Mapping

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs import Transform

from meped_rl.assets import check_variant, total_mass
from meped_rl.envs.suite import CONTROL_TIMESTEP
from meped_rl.kinematics.chain import base_dimensions, get_kinematics, model_gravity
from meped_rl.rewards.energy import SG90_TORQUE_CONSTANT, SG90_VOLTAGE
from meped_rl.rewards.stability import StabilityConstants
from meped_rl.rewards.step import (
    FLAG_NAMES,
    INFO_COLUMNS,
    TERM_NAMES,
    RewardConstants,
    RewardState,
    initial_state,
    reward_step,
)
from meped_rl.rewards.tracking import average_rate

TERMS, INFO, FLAGS, STATE = "reward_terms", "reward_info", "reward_flags", "reward_state"
MEAN_VELOCITY_KEY = "mean_velocity"
LOOKAHEAD_KEY = ("cpg", "lookahead")
OMEGA_KEY = ("cpg", "omega")
#: The reward state's keys under ``"reward_state"`` (``mean_velocity`` is a top-level key), RewardState order.
STATE_NAMES = ("support_diagonal", "previous_line", "support_time", "step_duration", "timed")
_OBS_KEYS = ("com_pos", "com_vel", "angular_momentum", "foot_pos", "foot_contact", "base_pos", "base_quat",
             "base_lin_vel", "base_ang_vel", "command", "actuator_force", "joint_vel")
_OPTIONAL_KEYS = ("com_acc", "angular_momentum_rate")

REWARD_KINDS = ("locomotion", "task", *TERM_NAMES[:-1])
DEFAULT_WEIGHTS = {"stability": 10.0, "energy": 0.01, "velocity": 1.0, "mean_velocity": 0.0, "gait_cot": 0.0,
                   "yaw_rate": 0.0, "task": 0.0}


@dataclasses.dataclass(frozen=True)
class RewardOptions:
    """The reward's settings besides the weights (every one validated here, ``ValueError`` naming it).

    Stability (SPEC §4): ``step_duration`` the default T_b before a support phase has been measured (s; see
    :class:`LocomotionReward`), ``control_dt`` (s), ``next_line`` (``"auto"``: the actor's lookahead when the
    tensordict has it, else the other diagonal's feet now; ``"lookahead"``: required; ``"current"``: never),
    ``lookahead_dt`` (s per lookahead row, default ``control_dt``), ``v_min`` η's speed floor (m/s).
    Energy (SPEC §5): ``cot_v_min`` (m/s), ``voltage`` (V), ``torque_constant`` (N·m/A). Tracking: ``sigma``
    (m/s) of the instant term; ``mean_velocity_sigma`` (m/s), ``mean_velocity_time_constant`` (s) and
    ``mean_velocity_band`` (fraction of the command scored 1) of the gait-averaged one (the DDPG recipe's
    defaults); ``gait_cot_v_min`` (m/s); ``yaw_rate_sigma`` (rad/s) of the (gait-averaged) yaw-rate term.
    ``compile``: run the step through ``torch.compile``.
    """

    step_duration: float = 0.4
    control_dt: float = CONTROL_TIMESTEP
    next_line: str = "auto"
    lookahead_dt: float | None = None
    v_min: float = 0.01
    cot_v_min: float = 0.01
    voltage: float = SG90_VOLTAGE
    torque_constant: float = SG90_TORQUE_CONSTANT
    sigma: float = 0.025
    mean_velocity_sigma: float = 0.02
    mean_velocity_time_constant: float = 0.6
    mean_velocity_band: float = 0.1
    gait_cot_v_min: float = 0.02
    yaw_rate_sigma: float = 0.2
    compile: bool = True

    def __post_init__(self) -> None:
        if self.next_line not in ("auto", "lookahead", "current"):
            raise ValueError(f"next_line must be 'auto', 'lookahead' or 'current', got {self.next_line!r}")
        positive = [f.name for f in dataclasses.fields(self) if f.name not in ("next_line", "compile",
                                                                                 "mean_velocity_band")]
        for name in positive:
            value = getattr(self, name)
            if value is None and name == "lookahead_dt":
                continue
            if not isinstance(value, int | float) or not 0 < value < math.inf:
                raise ValueError(f"reward option {name} must be finite and > 0, got {value!r}")
        if not 0 <= self.mean_velocity_band < math.inf:
            raise ValueError(f"reward option mean_velocity_band must be >= 0, got {self.mean_velocity_band!r}")


@functools.cache
def _compiled_step(signature: tuple) -> Callable:
    """``torch.compile(reward_step)`` for one input ``signature``, built once per process.

    Dynamo counts recompilations per code object and gives up after ``recompile_limit`` (8): one compiled
    ``reward_step`` shared by every transform of a process that builds many envs (variants, batch size 1
    and larger, with or without the actor's lookahead and omega) ran out of recompilations in the test
    suite. Each signature gets its own copy of the code object, so its cache holds only the one or two
    graphs of its batch sizes (size 1 is specialised, larger ones share a dynamic graph).
    """
    code = reward_step.__code__.replace(co_name=f"{reward_step.__name__}_{next(_COPIES)}")
    step = types.FunctionType(code, reward_step.__globals__, code.co_name, reward_step.__defaults__,
                              reward_step.__closure__)
    return torch.compile(step, fullgraph=True)


_COPIES = itertools.count()  # names the code copies: reward_step_0, reward_step_1, ...


class LocomotionReward(Transform):
    """``reward = Σ_i w_i term_i`` over :data:`~meped_rl.rewards.step.TERM_NAMES`; every term is logged.

    ``weights`` maps term names to weights (missing ones are 0; a term with weight 0 is still computed and
    logged). ``variant`` picks the robot's constants (mass, gravity, base size, FK chain), ``options`` the
    rest (:class:`RewardOptions`).

    **[choose] T_b**, the time between two adjacent steps (eq. 4.14, 4.27), per robot and per step:

    1. π/ω0 from ``("cpg", "omega")`` ``[B, 1]`` when the step's tensordict has it (the DNN-CPG actor writes
       its fundamental ω0 = 2π/T; with the legs a quarter period apart a support line lasts T/2,
       :func:`meped_rl.rewards.stability.step_duration_from_omega`); a non-finite or non-positive ω0 raises;
    2. else the measured duration of the robot's last complete support phase (from one line change to the
       next, :func:`meped_rl.rewards.stability.support_clock`; reset with the robot);
    3. else, before a phase has been measured since the reset, ``options.step_duration`` (default 0.4 s:
       half the 0.8 s period of the report's Table 3.2 walk, T_st 0.6 s + T_sw 0.2 s; the actor's ω0 replaces it).

    Support lines: :mod:`meped_rl.kinematics.support` (hysteresis rule for three or four feet down); the
    previous line is the old diagonal's feet at the moment it was replaced. Flags: ``unsupported`` (no
    diagonal has both feet down — the last line is kept at its feet's current positions),
    ``zmp_singular`` (normal force below 5 % of the weight, :func:`meped_rl.rewards.zmp.zero_moment_point`),
    ``support_degenerate`` (coincident feet or no support normal). Every value stays finite.
    """

    def __init__(self, weights: Mapping[str, float] | None = None, variant: str = "simplified",
                 options: RewardOptions | None = None):
        super().__init__(in_keys=[], out_keys=[])
        self.weights = check_weights(weights or {})
        self.variant = check_variant(variant)
        self.options = options or RewardOptions()
        o = self.options
        f64 = torch.float64
        mass, gravity = total_mass(self.variant), model_gravity(self.variant)
        length, width = base_dimensions(self.variant)
        g_norm = math.sqrt(sum(g * g for g in gravity))

        def scalar(x: float) -> torch.Tensor:
            return torch.tensor(float(x), dtype=f64)

        self.constants = RewardConstants(
            StabilityConstants(scalar(mass), torch.tensor(gravity, dtype=f64), scalar(length), scalar(width),
                               scalar(o.v_min)),
            scalar(g_norm), scalar(o.control_dt), scalar(o.control_dt if o.lookahead_dt is None else o.lookahead_dt),
            scalar(o.voltage), scalar(o.torque_constant), scalar(o.cot_v_min), scalar(o.sigma),
            scalar(average_rate(o.control_dt, o.mean_velocity_time_constant)), scalar(o.mean_velocity_sigma),
            scalar(o.mean_velocity_band), scalar(o.gait_cot_v_min), scalar(o.yaw_rate_sigma),
            torch.tensor([self.weights[name] for name in TERM_NAMES], dtype=f64),
        )
        self._kinematics = get_kinematics(self.variant, f64) if o.next_line != "current" else None

    # ---- specs ----
    @staticmethod
    def _specs(batch: torch.Size) -> dict:
        specs: dict = {(TERMS, name): Unbounded(shape=(*batch, 1), dtype=torch.float32) for name in TERM_NAMES}
        specs.update({(INFO, name): Unbounded(shape=(*batch, k), dtype=torch.float32) for name, k in INFO_COLUMNS})
        specs.update({(FLAGS, name): Binary(n=1, shape=(*batch, 1), dtype=torch.bool) for name in FLAG_NAMES})
        specs[STATE, "support_diagonal"] = Bounded(0, 1, shape=(*batch, 1), dtype=torch.int64)
        specs[STATE, "previous_line"] = Unbounded(shape=(*batch, 2, 3), dtype=torch.float32)
        specs[STATE, "support_time"] = Unbounded(shape=(*batch, 1), dtype=torch.float32)
        specs[STATE, "step_duration"] = Unbounded(shape=(*batch, 1), dtype=torch.float32)
        specs[STATE, "timed"] = Binary(n=1, shape=(*batch, 1), dtype=torch.bool)
        specs[MEAN_VELOCITY_KEY] = Unbounded(shape=(*batch, 3), dtype=torch.float32)
        return specs

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        for group in (TERMS, INFO, FLAGS, STATE):
            if group not in observation_spec.keys():
                observation_spec[group] = Composite(shape=batch)
        for key, spec in self._specs(batch).items():
            observation_spec[key] = spec
        return observation_spec

    # ---- the state in the tensordict ----
    @staticmethod
    def read_state(tensordict: TensorDictBase) -> RewardState | None:
        """The :class:`RewardState` ``[B]`` stored in ``tensordict``, or ``None`` when it has none."""
        group = tensordict.get(STATE, None)
        if group is None:
            return None
        diag, line, t, t_b, timed = (group.get(name) for name in STATE_NAMES)
        return RewardState(diag.reshape(-1), line, t.reshape(-1), t_b.reshape(-1), timed.reshape(-1),
                           tensordict.get(MEAN_VELOCITY_KEY))

    @staticmethod
    def _write_state(tensordict: TensorDictBase, state: RewardState) -> None:
        batch = tensordict.batch_size
        values = (state.diagonal, state.previous_line, state.support_time, state.step_duration, state.timed)
        source = {name: v.reshape(*batch, *v.shape[1:]) if v.ndim > 1 else v.reshape(*batch, 1)
                  for name, v in zip(STATE_NAMES, values, strict=True)}
        tensordict.set(STATE, TensorDict._new_unsafe(source=source, batch_size=batch))
        tensordict.set(MEAN_VELOCITY_KEY, state.mean_velocity)

    def _fresh_state(self, tensordict: TensorDictBase) -> RewardState:
        return initial_state(tensordict.get("foot_pos"), tensordict.get("foot_contact"), self.options.step_duration)

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        _check_batch(batch)
        fresh = self._fresh_state(tensordict_reset)
        old = None if tensordict is None else self.read_state(tensordict)
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if old is not None and mask is not None:
            mask = mask.reshape(-1)
            fresh = RewardState(*(torch.where(mask.reshape(-1, *[1] * (f.ndim - 1)), f, o)
                                  for f, o in zip(fresh, old, strict=True)))
        self._write_state(tensordict_reset, fresh)
        for key, spec in self._specs(batch).items():
            if key[0] in (TERMS, INFO, FLAGS):
                tensordict_reset.set(key, spec.zero())
        return tensordict_reset

    # ---- one step ----
    def _actor_inputs(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase, n: int):
        lookahead = omega = None
        if self.options.next_line != "current":
            lookahead = tensordict.get(LOOKAHEAD_KEY, None)
            if lookahead is None:
                lookahead = next_tensordict.get(LOOKAHEAD_KEY, None)
            if lookahead is None and self.options.next_line == "lookahead":
                raise KeyError(f"LocomotionReward(next_line='lookahead') needs {LOOKAHEAD_KEY} in the tensordict")
        omega = tensordict.get(OMEGA_KEY, None)
        if omega is None:
            omega = next_tensordict.get(OMEGA_KEY, None)
        if omega is not None:
            if omega.numel() != n:
                raise ValueError(f"{OMEGA_KEY} must have shape ({n}, 1), got {tuple(omega.shape)}")
            omega = omega.reshape(n)
            if not bool((torch.isfinite(omega) & (omega > 0)).all()):
                raise ValueError(f"{OMEGA_KEY} must be finite and > 0 (rad/s), got {omega.tolist()}")
        return lookahead, omega

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        batch = next_tensordict.batch_size
        _check_batch(batch)
        n = batch[0]
        # contiguous copies: the env's keys are views of one observation row, a stacked or cloned td's are
        # not, and the compiled step would recompile for every new combination of strides
        obs = {key: next_tensordict.get(key).contiguous() for key in _OBS_KEYS}
        for key in _OPTIONAL_KEYS:
            value = next_tensordict.get(key, None)
            if value is not None:
                obs[key] = value.contiguous()
        reward = next_tensordict.get("reward", None)
        obs["reward"] = torch.zeros(n, 1) if reward is None else reward.contiguous()
        previous = {key: tensordict.get(key).contiguous() for key in ("com_vel", "angular_momentum")}
        state = self.read_state(tensordict)
        if state is None:  # used without a reset (a bare transform): start from the step's input state
            state = self._fresh_state(tensordict)
        state = type(state)(*(None if x is None else x.contiguous() for x in state))
        lookahead, omega = self._actor_inputs(tensordict, next_tensordict, n)
        if self.options.compile:
            signature = (self.variant, self._kinematics is None, n == 1, omega is None, tuple(obs),
                         tuple(x is None for x in state), None if lookahead is None else tuple(lookahead.shape[1:]))
            step = _compiled_step(signature)
        else:
            step = reward_step
        with torch.no_grad():
            out = step(obs, previous, state, self.constants, self._kinematics,
                       None if lookahead is None else lookahead.contiguous(), omega)
        values, i = out.values, 0
        terms, info = {}, {}
        for name in TERM_NAMES:
            terms[name], i = values[:, i:i + 1], i + 1
        for name, k in INFO_COLUMNS:
            info[name], i = values[:, i:i + k], i + k
        flags = {name: out.flags[:, j:j + 1] for j, name in enumerate(FLAG_NAMES)}
        for group, source in ((TERMS, terms), (INFO, info), (FLAGS, flags)):
            next_tensordict.set(group, TensorDict._new_unsafe(source=source, batch_size=batch))
        self._write_state(next_tensordict, out.state)
        next_tensordict.set("reward", out.reward if reward is None else out.reward.to(reward.dtype))
        return next_tensordict


def _check_batch(batch: torch.Size) -> None:
    if len(batch) != 1:
        raise ValueError(f"LocomotionReward needs a batch of robots (num_envs,), got batch size {tuple(batch)}")


def check_weights(weights: Mapping[str, float]) -> dict[str, float]:
    """``weights`` completed with 0 for every term of :data:`TERM_NAMES`; ``ValueError`` naming a bad one."""
    unknown = set(weights) - set(TERM_NAMES)
    if unknown:
        raise ValueError(f"unknown reward weights {sorted(unknown)}; valid: {sorted(TERM_NAMES)}")
    for name, value in weights.items():
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise ValueError(f"reward weight {name!r} must be a finite number, got {value!r}")
    return {name: float(weights.get(name, 0.0)) for name in TERM_NAMES}


def make_reward_transform(
    kind: str = "locomotion",
    variant: str = "simplified",
    weights: Mapping[str, float] | None = None,
    **options,
) -> LocomotionReward:
    """The reward transform the env factory appends (after ``InitTracker``).

    ``kind``:

    - ``"locomotion"``: :data:`DEFAULT_WEIGHTS` (stability 10, energy 0.01, velocity 1, the rest 0) updated
      by ``weights``;
    - ``"task"``: every term logged, ``reward`` the env's own (``{"task": 1}`` updated by ``weights``);
    - a term's name (``"stability"``, ``"energy"``, ...): ``reward = weight · term`` (``weights[kind]``,
      default 1).

    ``options``: the fields of :class:`RewardOptions`. Bad names or values raise ``ValueError`` naming them.
    """
    if kind not in REWARD_KINDS:
        raise ValueError(f"unknown reward kind {kind!r}; valid kinds: {', '.join(REWARD_KINDS)}")
    weights = dict(weights or {})
    check_weights(weights)
    fields = {f.name for f in dataclasses.fields(RewardOptions)}
    unknown = set(options) - fields
    if unknown:
        raise ValueError(f"unknown reward options {sorted(unknown)}; valid: {sorted(fields)}")
    if kind == "locomotion":
        base = dict(DEFAULT_WEIGHTS)
    elif kind == "task":
        base = {"task": 1.0}
    else:
        extra = set(weights) - {kind}
        if extra:
            raise ValueError(f"unknown reward weights {sorted(extra)} for kind {kind!r}; valid: [{kind!r}]")
        base = {kind: 1.0}
    base.update(weights)
    return LocomotionReward(base, variant, RewardOptions(**options))
