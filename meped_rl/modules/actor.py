"""The DNN-CPG as a TorchRL actor: a TensorDict wrapper around :class:`~meped_rl.modules.DNNCPG`.

:class:`HeadingHoldPolicy` (:func:`with_heading_hold`) puts the heading hold of
:mod:`meped_rl.modules.heading_hold` in front of the actor: the actor then reads the loop's command
``("heading_hold", "command")`` instead of the env's ``command``. :func:`with_speed_loop` adds the speed loop of
:mod:`meped_rl.modules.speed_loop` in front of the hold, and :func:`with_stance` the stance gate of
:mod:`meped_rl.modules.stance` after the actor of any of them (a standing command blends the targets into the
stand pose).

Recurrent-state contract (the one TorchRL's ``LSTMModule`` follows):

- reads the oscillator state ``("cpg", "z")`` ``(n, 2)`` and ``is_init``; writes
  ``("next", "cpg", "z")``, ``action``, ``("cpg", "omega")``, ``("cpg", "mu")`` (each ``(1,)``) and,
  with ``horizon >= 1``, ``("cpg", "lookahead")`` ``(H, A)`` (Actor RNN, sec. 5.2.2; row 0 is the
  action);
- :meth:`DNNCPGActor.make_tensordict_primer` registers ``("cpg", "z")`` with the env (zeros at
  reset); where ``is_init`` is True the state is zeroed, and a zero state is replaced by the core's
  on-cycle initial state, so every episode starts the CPG afresh and no state leaks across episodes.
  A tensordict without ``("cpg", "z")`` is accepted only as a first step (``is_init`` present and
  all True); otherwise the actor raises ``KeyError`` naming the primer, instead of silently
  restarting the CPG at every step.
  A ``Collector`` built with ``auto_register_policy_transforms=True`` adds the primer and an
  ``InitTracker`` by itself.

Batches: outside recurrent mode, and in recurrent mode on a 1-D ``(B,)`` batch, every element is an
independent transition that uses its own stored ``("cpg", "z")`` (a replay-buffer sample). In
recurrent mode (``torchrl.modules.set_recurrent_mode(True)``) a batch with two or more dims,
``(..., T)``, is a set of sequences along its **last** dim (a ``SliceSampler`` slice): the state is
taken from the first step and re-integrated through the slice (restarting where ``is_init`` is
set), so gradients flow through the oscillator's dependence on omega_0 and mu.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, TensorDictPrimer
from torchrl.modules import recurrent_mode

from meped_rl.modules.dnn_cpg import DNNCPG
from meped_rl.modules.heading_hold import HeadingHold
from meped_rl.modules.keys import DEFAULT_MOTION_KEYS, DEFAULT_ROBOT_STATE_KEYS
from meped_rl.modules.speed_loop import STEP_FEATURES, advance, step_features
from meped_rl.modules.stance import StanceGate

STATE_KEY: tuple[str, str] = ("cpg", "z")
OMEGA_KEY: tuple[str, str] = ("cpg", "omega")
MU_KEY: tuple[str, str] = ("cpg", "mu")
LOOKAHEAD_KEY: tuple[str, str] = ("cpg", "lookahead")
#: The heading hold's state (target heading, integral) and the command it gives the DNN-CPG.
HOLD_STATE_KEY: tuple[str, str] = ("heading_hold", "state")
HOLD_COMMAND_KEY: tuple[str, str] = ("heading_hold", "command")
#: The speed loop's command to what follows it, and its recurrent state (:class:`SpeedLoopModule`).
SPEED_COMMAND_KEY: tuple[str, str] = ("speed_loop", "command")
SPEED_WINDOW_KEY: tuple[str, str] = ("speed_loop", "window")
SPEED_GAIN_KEY: tuple[str, str] = ("speed_loop", "gain")
SPEED_LAST_COMMAND_KEY: tuple[str, str] = ("speed_loop", "last_command")
SPEED_LAST_ACTION_KEY: tuple[str, str] = ("speed_loop", "last_action")
SPEED_ACTION_BEFORE_KEY: tuple[str, str] = ("speed_loop", "action_before")
#: The stance gate's blend (:class:`StanceGateModule`).
STANCE_BLEND_KEY: tuple[str, str] = ("stance", "blend")


class DNNCPGActor(TensorDictModuleBase):
    """TensorDict actor around a :class:`DNNCPG` core (see the module docstring for the contract).

    Args:
        core: the DNN-CPG.
        motion_keys: observation keys concatenated (flattened, in order) into the motion state.
        robot_state_keys: keys concatenated into the robot state.
        pixels_key: image key for the vision encoder (``None``: no vision).
        horizon: lookahead steps written to ``("cpg", "lookahead")``; 0 writes none.
        action_key: where the action goes.
    """

    def __init__(
        self,
        core: DNNCPG,
        motion_keys: Sequence[NestedKey] = DEFAULT_MOTION_KEYS,
        robot_state_keys: Sequence[NestedKey] = DEFAULT_ROBOT_STATE_KEYS,
        pixels_key: NestedKey | None = None,
        horizon: int = 0,
        action_key: NestedKey = "action",
    ):
        super().__init__()
        if horizon < 0:
            raise ValueError(f"horizon must be >= 0, got {horizon}")
        if not motion_keys or not robot_state_keys:
            raise ValueError("motion_keys and robot_state_keys must each name at least one key")
        if core.has_vision != (pixels_key is not None):
            raise ValueError("pixels_key must be given exactly when the core has a vision encoder")
        self.core = core
        self.motion_keys = list(motion_keys)
        self.robot_state_keys = list(robot_state_keys)
        self.pixels_key = pixels_key
        self.horizon = int(horizon)
        self.action_key = action_key
        self.in_keys = [*self.motion_keys, *self.robot_state_keys, STATE_KEY, "is_init"]
        if pixels_key is not None:
            self.in_keys.append(pixels_key)
        self.out_keys = [action_key, OMEGA_KEY, MU_KEY, ("next", *STATE_KEY)]
        if self.horizon:
            self.out_keys.append(LOOKAHEAD_KEY)

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering ``("cpg", "z")`` ``(n, 2)`` float32 with the env (zeros at reset)."""
        return TensorDictPrimer(
            {STATE_KEY: Unbounded(shape=(self.core.num_oscillators, 2), dtype=torch.float32)},
            expand_specs=True,
        )

    @staticmethod
    def _features(td: TensorDictBase, keys: list[NestedKey]) -> Tensor:
        parts = []
        for key in keys:
            value = td.get(key, None)
            if value is None:
                raise KeyError(f"DNNCPGActor needs the key {key!r}; the tensordict has {list(td.keys(True, True))}")
            parts.append(value.reshape(*td.batch_size, -1).to(torch.float32))
        return torch.cat(parts, dim=-1)

    def _missing_state(self, reset: Tensor, tensordict: TensorDictBase) -> Tensor:
        """The zero state of a first step (``is_init`` all True); otherwise a ``KeyError``.

        Without the state every step would restart the CPG from its initial phase and the robot would
        never walk (docs/ARCHITECTURE.md, "DNN-CPG"): the env must carry ``("cpg", "z")`` from one step to the next.
        """
        if reset.numel() and bool(reset.all()):
            return torch.zeros(*reset.shape, self.core.num_oscillators, 2)
        raise KeyError(
            f"DNNCPGActor needs the oscillator state {STATE_KEY!r} on every step after the first (is_init "
            "True); the tensordict has none, so each step would restart the CPG from phase 0. Append "
            "actor.make_tensordict_primer() to the env, or build the Collector with "
            f"auto_register_policy_transforms=True. Keys present: {list(tensordict.keys(True, True))}"
        )

    def _inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor | None]:
        """(motion state, robot state, stored oscillator state, reset flags ``batch``, pixels) of ``tensordict``."""
        batch = tuple(tensordict.batch_size)
        motion = self._features(tensordict, self.motion_keys)
        robot = self._features(tensordict, self.robot_state_keys)
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            is_init = torch.zeros(*batch, 1, dtype=torch.bool)
        reset = is_init.reshape(batch)
        z = tensordict.get(STATE_KEY, None)
        if z is None:
            z = self._missing_state(reset, tensordict)
        pixels = tensordict.get(self.pixels_key) if self.pixels_key is not None else None
        return motion, robot, z, reset, pixels

    def transition_inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """The core's inputs for independent transitions: (motion state, robot state, oscillator state zeroed
        where ``is_init``, pixels); ``self.core(*inputs)[0]`` is the action :meth:`forward` writes (outside
        recurrent mode). The tensor form the fused DDPG update (:mod:`meped_rl.training.ddpg_update`) uses."""
        motion, robot, z, reset, pixels = self._inputs(tensordict)
        return motion, robot, torch.where(reset[..., None, None], torch.zeros_like(z), z), pixels

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        core = self.core
        batch = tuple(tensordict.batch_size)
        if recurrent_mode() and len(batch) >= 2:
            motion, robot, z, reset, pixels = self._inputs(tensordict)
            actions, states, omega0, mu = core.sequence(motion, robot, z[..., 0, :, :], reset, pixels)
            if self.horizon:
                before = torch.cat((z[..., :1, :, :], states[..., :-1, :, :]), dim=-3)
                before = torch.where(reset[..., None, None], torch.zeros_like(before), before)
                lookahead = core.lookahead(motion, robot, before, self.horizon, pixels)[0]
        else:
            motion, robot, z, pixels = self.transition_inputs(tensordict)
            if self.horizon:
                lookahead, states, omega0, mu = core.lookahead(motion, robot, z, self.horizon, pixels)
                actions = lookahead[..., 0, :]
            else:
                actions, states, omega0, mu = core(motion, robot, z, pixels)
        tensordict.set(self.action_key, actions)
        tensordict.set(OMEGA_KEY, omega0)
        tensordict.set(MU_KEY, mu)
        tensordict.set(("next", *STATE_KEY), states)
        if self.horizon:
            tensordict.set(LOOKAHEAD_KEY, lookahead)
        return tensordict


# Default per-feature input divisors for the MePed env's keys: a typical magnitude of each quantity.
INPUT_SCALES: dict[str, tuple[float, ...]] = {
    "command": (0.1, 0.5),  # v_forward ~0.1 m/s, yaw rate ~0.5 rad/s
    "joint_pos": (1.0,) * 8,  # rad
    "joint_pos_delta": (0.1,) * 8,  # rad per 20 ms step
    "orientation": (1.0,) * 4,  # unit quaternion
    "angular_velocity": (1.0,) * 3,  # rad/s
    "linear_acceleration": (10.0,) * 3,  # m/s^2, gravity at rest
}


def env_specs(env_or_specs: Any, builder: str = "make_dnn_cpg_actor") -> tuple[Composite, Any]:
    """``(observation_spec, action_spec)`` of an ``EnvBase``, a mapping ``{'observation', 'action'}`` or a
    tuple of the two (what the actor and critic factories accept); ``builder`` names the caller in errors."""
    if isinstance(env_or_specs, EnvBase):
        return env_or_specs.observation_spec, env_or_specs.action_spec
    if isinstance(env_or_specs, Mapping):
        return env_or_specs["observation"], env_or_specs["action"]
    if isinstance(env_or_specs, tuple) and len(env_or_specs) == 2:
        return env_or_specs
    raise TypeError(
        f"{builder} needs an EnvBase, a mapping {{'observation': spec, 'action': spec}} or a tuple "
        f"(observation_spec, action_spec), got {type(env_or_specs).__name__}"
    )


def make_dnn_cpg_actor(
    env_or_specs: Any,
    *,
    core: DNNCPG | None = None,
    motion_keys: Sequence[NestedKey] | None = None,
    robot_state_keys: Sequence[NestedKey] | None = None,
    pixels_key: NestedKey | None = None,
    horizon: int = 0,
    bound_actions: bool = True,
    **config: Any,
) -> DNNCPGActor:
    """Build a :class:`DNNCPGActor` sized from an env's (or given) specs.

    Args:
        env_or_specs: an ``EnvBase`` (its ``observation_spec`` / ``action_spec``), a mapping with
            ``"observation"`` and ``"action"`` specs, or a tuple of the two.
        core: an existing core (e.g. ``meped_rl.training.pretrain.load_pretrained_core(path)``); its
            sizes are checked against the specs. Otherwise one is built from ``config``.
        motion_keys: keys of the motion state (default: :data:`~meped_rl.modules.MOTION_STATE_KEYS`'s,
            ``("command",)``).
        robot_state_keys: keys of the robot state (default: those of
            :data:`~meped_rl.modules.ROBOT_STATE_KEYS` the spec has, in that order).
        pixels_key: image key (``(C, H, W)`` spec) to add the vision encoder.
        horizon: lookahead steps (0: none).
        bound_actions: squash actions into a ``Bounded`` action spec's low/high.
        **config: :class:`DNNCPG` arguments (sizes, widths, dt, ...); the input sizes, action size and
            bounds come from the specs, and default input scales from :data:`INPUT_SCALES`.
    """
    obs_spec, action_spec = env_specs(env_or_specs)
    available = list(obs_spec.keys(True, True))
    motion_keys = list(motion_keys) if motion_keys is not None else list(DEFAULT_MOTION_KEYS)
    if robot_state_keys is None:
        robot_state_keys = [k for k in DEFAULT_ROBOT_STATE_KEYS if k in available]
        if not robot_state_keys:
            raise ValueError(
                f"none of the default robot-state keys {DEFAULT_ROBOT_STATE_KEYS} is in the observation "
                f"spec (keys: {available}); pass robot_state_keys"
            )
    robot_state_keys = list(robot_state_keys)
    batch_dims = len(obs_spec.shape)
    missing = [k for k in [*motion_keys, *robot_state_keys] if k not in available]
    if missing:
        raise ValueError(f"observation spec lacks keys {missing}; it has {available}")

    def size(key: NestedKey) -> int:
        return math.prod(obs_spec[key].shape[batch_dims:])

    def scales(keys: list[NestedKey]) -> list[float] | None:
        if not all(isinstance(k, str) and k in INPUT_SCALES and len(INPUT_SCALES[k]) == size(k) for k in keys):
            return None
        return [s for k in keys for s in INPUT_SCALES[k]]

    action_dim = math.prod(action_spec.shape[len(action_spec.shape) - 1 :])
    sized: dict[str, Any] = {
        "motion_dim": sum(size(k) for k in motion_keys),
        "robot_state_dim": sum(size(k) for k in robot_state_keys),
        "action_dim": action_dim,
    }
    if pixels_key is not None:
        sized["vision_channels"] = obs_spec[pixels_key].shape[-3]
    if bound_actions and isinstance(action_spec, Bounded):
        low = action_spec.space.low.reshape(-1, action_dim)[0]
        high = action_spec.space.high.reshape(-1, action_dim)[0]
        if bool(torch.isfinite(low).all() & torch.isfinite(high).all()):
            sized["action_low"], sized["action_high"] = low.tolist(), high.tolist()
    if core is None:
        kwargs = {"motion_input_scale": scales(motion_keys), "robot_input_scale": scales(robot_state_keys)}
        kwargs.update(config)
        kwargs.update(sized)
        core = DNNCPG(**kwargs)
    else:
        if config:
            raise ValueError(f"pass either core or DNNCPG config, not both (got {sorted(config)})")
        for name in ("motion_dim", "robot_state_dim", "action_dim"):
            if core.config[name] != sized[name]:
                raise ValueError(f"core has {name}={core.config[name]} but the specs give {sized[name]}")
    return DNNCPGActor(core, motion_keys, robot_state_keys, pixels_key, horizon)


def recurrent_state(tensordict: TensorDictBase, key: NestedKey, first: Tensor, owner: str) -> Tensor:
    """The state ``[..., S]`` a loop module reads at ``key``: ``first`` (its episode start) where ``is_init`` is set,
    and on a first step that carries none; ``KeyError`` naming ``owner`` and ``key`` when a later step has none (the
    env lacks the module's primer)."""
    state = tensordict.get(key, None)
    is_init = tensordict.get("is_init", None)
    if state is None:
        if is_init is None or not bool(is_init.all()):
            raise KeyError(f"{owner} needs the state {key!r} on every step after the first (is_init True); append "
                           "the policy's make_tensordict_primer() to the env")
        return first
    if is_init is None:
        return state
    return torch.where(is_init.reshape(*tensordict.batch_size, 1), first, state.to(first.dtype))


class HeadingHoldModule(TensorDictModuleBase):
    """TensorDict wrapper of :class:`~meped_rl.modules.heading_hold.HeadingHold`: reads ``command``,
    ``orientation`` and ``("heading_hold", "state")`` (re-initialised to the current heading where ``is_init``), writes
    ``("heading_hold", "command")`` and ``("next", "heading_hold", "state")``. ``command`` itself is left as
    the env wrote it, so the rewards and the evaluation see what was asked, the DNN-CPG what the loop makes of
    it."""

    def __init__(self, hold: HeadingHold, command_key: NestedKey = "command",
                 orientation_key: NestedKey = "orientation", out_key: NestedKey = HOLD_COMMAND_KEY) -> None:
        super().__init__()
        self.hold = hold
        self.in_keys = [command_key, orientation_key, HOLD_STATE_KEY, "is_init"]
        self.out_keys = [out_key, ("next", *HOLD_STATE_KEY)]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering ``("heading_hold", "state")`` ``(2,)`` float32 with the env (zeros at reset)."""
        return TensorDictPrimer({HOLD_STATE_KEY: Unbounded(shape=(2,), dtype=torch.float32)}, expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        command_key, orientation_key = self.in_keys[:2]
        orientation = tensordict.get(orientation_key).to(torch.float32)
        state = recurrent_state(tensordict, HOLD_STATE_KEY, self.hold.initial_state(orientation), "HeadingHoldModule")
        command, state = self.hold(tensordict.get(command_key).to(torch.float32), orientation, state)
        tensordict.set(self.out_keys[0], command)
        tensordict.set(self.out_keys[1], state)
        return tensordict


class HeadingHoldPolicy(TensorDictSequential):
    """:class:`HeadingHoldModule` then a DNN-CPG actor that reads the loop's command; its
    :meth:`make_tensordict_primer` registers both recurrent states."""

    def make_tensordict_primer(self) -> Compose:
        """The hold's primer, then the actor's."""
        return Compose(*(module.make_tensordict_primer() for module in self.module))


def with_heading_hold(core: DNNCPG, hold: HeadingHold, **actor_kwargs: Any) -> HeadingHoldPolicy:
    """A :class:`HeadingHoldPolicy` around ``core``: the actor is a
    :class:`DNNCPGActor` whose motion state is ``("heading_hold", "command")``."""
    actor = DNNCPGActor(core, motion_keys=[HOLD_COMMAND_KEY], **actor_kwargs)
    return HeadingHoldPolicy(HeadingHoldModule(hold), actor)


class SpeedLoopModule(TensorDictModuleBase):
    """TensorDict wrapper of :class:`~meped_rl.modules.speed_loop.SpeedLoop` and its
    :class:`~meped_rl.modules.speed_loop.SpeedEstimator`, the part that runs before the actor.

    Reads ``command``, the IMU keys, ``is_init`` and its state: the window of the last W
    :func:`~meped_rl.modules.speed_loop.step_features` rows ``("speed_loop", "window")`` ``(W, 28)``, the gain and the
    rows filled ``("speed_loop", "gain")`` ``(2,)``, and what :class:`SpeedLoopActionRecord` kept after the actor at
    the step before: the command the DNN-CPG received ``("speed_loop", "last_command")`` and the targets of the two
    steps before. Writes ``("speed_loop", "command")`` for the module after it
    (the heading hold or the actor) and its next state. At an episode's first step (``is_init``) the state restarts:
    gain 1, no rows; the first row is appended at the second step, once a target has been sent. ``command`` is left
    as the env wrote it."""

    def __init__(self, estimator: nn.Module, loop: nn.Module, command_key: NestedKey = "command",
                 imu_keys: Sequence[NestedKey] = ("orientation", "angular_velocity", "linear_acceleration"),
                 action_dim: int = 8) -> None:
        super().__init__()
        self.estimator, self.loop = estimator, loop
        self.window, self.features, self.action_dim = int(estimator.window), STEP_FEATURES, int(action_dim)
        self.imu_keys = list(imu_keys)
        self.in_keys = [command_key, *self.imu_keys, "is_init", SPEED_WINDOW_KEY, SPEED_GAIN_KEY,
                        SPEED_LAST_COMMAND_KEY, SPEED_LAST_ACTION_KEY, SPEED_ACTION_BEFORE_KEY]
        self.out_keys = [SPEED_COMMAND_KEY, ("next", *SPEED_WINDOW_KEY), ("next", *SPEED_GAIN_KEY)]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering the window and the gain (zeros at reset)."""
        return TensorDictPrimer({SPEED_WINDOW_KEY: Unbounded(shape=(self.window, self.features), dtype=torch.float32),
                                 SPEED_GAIN_KEY: Unbounded(shape=(2,), dtype=torch.float32)}, expand_specs=True)

    def _state(self, tensordict: TensorDictBase, key: NestedKey, shape: tuple[int, ...]) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            is_init = tensordict.get("is_init", None)
            if is_init is None or not bool(is_init.all()):
                raise KeyError(f"SpeedLoopModule needs the state {key!r} on every step after the first (is_init "
                               "True); append the policy's make_tensordict_primer() to the env")
            return torch.zeros(*tensordict.batch_size, *shape)
        return value.to(torch.float32)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tuple(tensordict.batch_size)
        command = tensordict.get(self.in_keys[0]).to(torch.float32)
        imu = [tensordict.get(k).to(torch.float32) for k in self.imu_keys]
        is_init = tensordict.get("is_init", None)
        first = torch.zeros(batch, dtype=torch.bool) if is_init is None else is_init.reshape(batch)
        window = self._state(tensordict, SPEED_WINDOW_KEY, (self.window, self.features))
        gain = self._state(tensordict, SPEED_GAIN_KEY, (2,))
        last_command = self._state(tensordict, SPEED_LAST_COMMAND_KEY, (2,))
        last_action = self._state(tensordict, SPEED_LAST_ACTION_KEY, (self.action_dim,))
        action_before = self._state(tensordict, SPEED_ACTION_BEFORE_KEY, (self.action_dim,))
        row = step_features(*imu, last_action, action_before, last_command)
        out, window, g, filled = advance(self.estimator, self.loop, command, row, window, gain[..., 0], gain[..., 1],
                                         first)
        tensordict.set(SPEED_COMMAND_KEY, out)
        tensordict.set(("next", *SPEED_WINDOW_KEY), window)
        tensordict.set(("next", *SPEED_GAIN_KEY), torch.stack((g, filled), dim=-1))
        return tensordict


class SpeedLoopActionRecord(TensorDictModuleBase):
    """The part of the speed loop after the actor: keeps, for the next step's row, the command the DNN-CPG received
    (``command_key``: its motion state, ``("speed_loop", "last_command")``), the targets just sent (``action``,
    ``("speed_loop", "last_action")``) and the ones before them (``("speed_loop", "action_before")``; at an
    episode's first step the action itself)."""

    def __init__(self, action_dim: int = 8, command_key: NestedKey = SPEED_COMMAND_KEY,
                 action_key: NestedKey = "action") -> None:
        super().__init__()
        self.action_dim = int(action_dim)
        self.in_keys = [action_key, command_key, "is_init", SPEED_LAST_ACTION_KEY]
        self.out_keys = [("next", *SPEED_LAST_ACTION_KEY), ("next", *SPEED_ACTION_BEFORE_KEY),
                         ("next", *SPEED_LAST_COMMAND_KEY)]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering the two targets and the command (zeros at reset)."""
        spec = Unbounded(shape=(self.action_dim,), dtype=torch.float32)
        return TensorDictPrimer({SPEED_LAST_ACTION_KEY: spec, SPEED_ACTION_BEFORE_KEY: spec.clone(),
                                 SPEED_LAST_COMMAND_KEY: Unbounded(shape=(2,), dtype=torch.float32)},
                                expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tuple(tensordict.batch_size)
        action = tensordict.get(self.in_keys[0]).to(torch.float32)
        last = tensordict.get(SPEED_LAST_ACTION_KEY, None)
        is_init = tensordict.get("is_init", None)
        first = torch.ones(batch, dtype=torch.bool) if is_init is None else is_init.reshape(batch)
        last = action if last is None else torch.where(first.reshape(*batch, 1), action, last.to(torch.float32))
        tensordict.set(("next", *SPEED_LAST_ACTION_KEY), action)
        tensordict.set(("next", *SPEED_ACTION_BEFORE_KEY), last)
        tensordict.set(("next", *SPEED_LAST_COMMAND_KEY), tensordict.get(self.in_keys[1]).to(torch.float32))
        return tensordict


class SpeedLoopPolicy(HeadingHoldPolicy):
    """:class:`SpeedLoopModule`, optionally the :class:`HeadingHoldModule`, the DNN-CPG actor, then
    :class:`SpeedLoopActionRecord`; its :meth:`make_tensordict_primer` registers every state."""


def with_speed_loop(core: DNNCPG, estimator: nn.Module, loop: nn.Module, hold: HeadingHold | None = None,
                    **actor_kwargs: Any) -> SpeedLoopPolicy:
    """A :class:`SpeedLoopPolicy` around ``core``: the speed loop's command goes to the heading hold (``hold``) and
    the hold's to the actor, or straight to the actor without one."""
    loop_module = SpeedLoopModule(estimator, loop, action_dim=core.action_dim)
    modules: list[TensorDictModuleBase] = [loop_module]
    motion_key: NestedKey = SPEED_COMMAND_KEY
    if hold is not None:
        modules.append(HeadingHoldModule(hold, command_key=SPEED_COMMAND_KEY))
        motion_key = HOLD_COMMAND_KEY
    modules += [DNNCPGActor(core, motion_keys=[motion_key], **actor_kwargs),
                SpeedLoopActionRecord(core.action_dim, command_key=motion_key)]
    return SpeedLoopPolicy(*modules)


class StanceGateModule(TensorDictModuleBase):
    """TensorDict wrapper of :class:`~meped_rl.modules.stance.StanceGate`, after the DNN-CPG actor: reads the env's
    ``command`` (what was asked, not what a heading hold or speed loop made of it), ``action``, the lookahead when
    the actor wrote one, ``("stance", "blend")`` and ``is_init`` (where set, the blend restarts at
    :meth:`~meped_rl.modules.stance.StanceGate.initial_state`); overwrites ``action`` (and the lookahead) with the
    gated targets and writes ``("next", "stance", "blend")``."""

    def __init__(self, gate: StanceGate, command_key: NestedKey = "command", action_key: NestedKey = "action") -> None:
        super().__init__()
        self.gate = gate
        self.in_keys = [command_key, action_key, STANCE_BLEND_KEY, "is_init"]
        self.out_keys = [action_key, ("next", *STANCE_BLEND_KEY)]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering ``("stance", "blend")`` ``(1,)`` float32 with the env (zeros at reset)."""
        return TensorDictPrimer({STANCE_BLEND_KEY: Unbounded(shape=(1,), dtype=torch.float32)}, expand_specs=True)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        command_key, action_key = self.in_keys[:2]
        command = tensordict.get(command_key).to(torch.float32)
        blend = recurrent_state(tensordict, STANCE_BLEND_KEY, self.gate.initial_state(command), "StanceGateModule")
        lookahead = tensordict.get(LOOKAHEAD_KEY, None)
        action, blend, lookahead = self.gate(command, tensordict.get(action_key), blend, lookahead)
        tensordict.set(action_key, action)
        if lookahead is not None:
            tensordict.set(LOOKAHEAD_KEY, lookahead)
        tensordict.set(("next", *STANCE_BLEND_KEY), blend)
        return tensordict


class StancePolicy(HeadingHoldPolicy):
    """A DNN-CPG policy with a :class:`StanceGateModule` right after its actor; :meth:`make_tensordict_primer`
    registers every state."""


def with_stance(policy: TensorDictModuleBase, gate: StanceGate) -> StancePolicy:
    """``policy`` (a :class:`DNNCPGActor`, or a sequence holding one: :class:`HeadingHoldPolicy`,
    :class:`SpeedLoopPolicy`) with the stance gate right after its actor, so that what follows the actor (the speed
    loop's record of the targets sent) sees the gated targets."""
    modules = list(policy.module) if isinstance(policy, TensorDictSequential) else [policy]
    actors = [i for i, module in enumerate(modules) if isinstance(module, DNNCPGActor)]
    if len(actors) != 1:
        raise TypeError(f"with_stance needs a policy with one DNNCPGActor, got {type(policy).__name__} with "
                        f"{len(actors)}")
    modules.insert(actors[0] + 1, StanceGateModule(gate, action_key=modules[actors[0]].action_key))
    return StancePolicy(*modules)
