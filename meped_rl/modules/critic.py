"""DDPG critics of the DNN-CPG (SPEC §6, report sec. 5.2.4): the recurrent critic and a plain MLP baseline.

:class:`RecurrentCritic` (sec. 5.2.4): an *intermediate state generator* (an MLP on the motion state,
the robot state and the oscillator output) produces the initial hidden state of a GRU, which then reads
the last ``K`` actions and, as its final input, the action being valued; a linear head on the GRU's
last hidden state gives Q(s, a). The action history is kept in the tensordict by TorchRL transforms
(:func:`make_action_history_transform`: ``LastAction`` then ``CatFrames``), so every stored transition
carries its own history and a ``(B,)`` batch of transitions is enough to train it; the GRU runs over
the history *inside* one transition, never across transitions.

:class:`MLPCritic`: Q = MLP([state, action]), the baseline.

Both are plain ``nn.Module`` cores on tensors; :class:`CriticModule` reads their inputs from a
tensordict of any batch shape (``(B,)`` transitions or ``(B, T)`` slices: every element is valued on
its own) and writes ``state_action_value``, the key ``DDPGLoss`` expects. :class:`TwinCritic` holds two
independently initialised critics of one kind (``critic.twin``: TD3's clipped double-Q, Fujimoto et al.
2018) and values with both. :func:`make_critic` sizes them from env specs; :class:`CriticConfig`
is their architecture (the DDPG recipe's ``critic`` section) and
:class:`InputNormalisation` their fixed input scaling.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.data import Bounded, Composite
from torchrl.envs import CatFrames, Compose, LastAction

from meped_rl.checks import check_finite, check_last_dims, eager
from meped_rl.modules.actor import INPUT_SCALES, STATE_KEY, env_specs
from meped_rl.modules.encoders import mlp

HISTORY_KEY = "action_history"
LAST_ACTION_KEY = "last_action"
VALUE_KEY = "state_action_value"
CRITIC_KINDS = ("recurrent", "mlp")
#: Input divisors of the keys the critic may read besides the actor's (typical magnitudes).
CRITIC_INPUT_SCALES: dict[str, float] = {"base_lin_vel": 0.1, "com_vel": 0.1, "foot_contact": 1.0}


def _widths(name: str, value: Sequence[int]) -> tuple[int, ...]:
    widths = tuple(value)
    if not widths or not all(isinstance(w, int) and not isinstance(w, bool) and w >= 1 for w in widths):
        raise ValueError(f"{name} must be one or more integers >= 1, got {value!r}")
    return widths


@dataclass(frozen=True)
class CriticConfig:
    """Architecture of the critic (SPEC §6, report sec. 5.2.4), plain values: the DDPG recipe's ``critic`` section.

    Attributes:
        kind: ``"recurrent"`` (:class:`RecurrentCritic`) or ``"mlp"`` (:class:`MLPCritic`).
        history: K, the past actions the recurrent critic reads (the env's
            :func:`make_action_history_transform` ``(K)``; :func:`make_critic` checks that they agree).
        extra_keys: observation keys appended to the default state (**[choose]** e.g. ``base_lin_vel``,
            ``foot_contact``: the critic only runs in training and may read privileged simulator quantities).
        state_hidden: widths of the recurrent critic's intermediate state generator (ELU MLP, tanh output = h_0).
        hidden_size: its GRU hidden size.
        head_hidden: widths of its MLP head on the GRU's last hidden state.
        mlp_hidden: widths of the MLP critic.
        twin: two critics of this architecture, independently initialised (:class:`TwinCritic`): the TD3
            update takes the smaller of their target values (clipped double-Q, Fujimoto et al. 2018).
    """

    kind: str = "recurrent"
    history: int = 8
    extra_keys: tuple[str, ...] = ()
    state_hidden: tuple[int, ...] = (128,)
    hidden_size: int = 64
    head_hidden: tuple[int, ...] = (64,)
    mlp_hidden: tuple[int, ...] = (256, 256)
    twin: bool = False

    def __post_init__(self) -> None:
        if self.kind not in CRITIC_KINDS:
            raise ValueError(f"unknown critic kind {self.kind!r}; valid: {', '.join(CRITIC_KINDS)}")
        if not isinstance(self.twin, bool):
            raise ValueError(f"twin must be true or false, got {self.twin!r}")
        for name in ("history", "hidden_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        for name in ("state_hidden", "head_hidden", "mlp_hidden"):
            object.__setattr__(self, name, _widths(name, getattr(self, name)))
        object.__setattr__(self, "extra_keys", tuple(self.extra_keys))


@dataclass(frozen=True)
class InputNormalisation:
    """A critic's fixed input scaling: the state divided by ``state_scale`` (None: 1), the action mapped from
    ``[action_low, action_high]`` onto [-1, 1] (None: as it is)."""

    state_scale: Sequence[float] | None = None
    action_low: Sequence[float] | None = None
    action_high: Sequence[float] | None = None


def make_action_history_transform(history_length: int, action_key: NestedKey = "action") -> Compose:
    """Env transforms keeping the last ``history_length`` actions under ``action_history``.

    ``LastAction`` copies each step's action into the next observation (zeros at reset), ``CatFrames``
    stacks the last ``K`` of them (padding with the reset value) into ``action_history``
    ``(..., K * A)``, oldest first.
    """
    if history_length < 1:
        raise ValueError(f"history_length must be >= 1, got {history_length}")
    return Compose(
        LastAction(in_keys=[action_key], out_keys=[LAST_ACTION_KEY]),
        CatFrames(N=history_length, dim=-1, in_keys=[LAST_ACTION_KEY], out_keys=[HISTORY_KEY]),
    )


class _Normalise(nn.Module):
    """``(x - center) / scale`` with fixed buffers (saved with the weights)."""

    def __init__(self, center: Tensor, scale: Tensor):
        super().__init__()
        if center.shape != scale.shape or not bool((scale > 0).all()) or not bool(torch.isfinite(center).all()):
            raise ValueError(f"need finite center and positive scale of one shape, got {center}, {scale}")
        self.register_buffer("center", center.float())
        self.register_buffer("scale", scale.float())

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.center) / self.scale


def _action_norm(action_dim: int, low: Sequence[float] | None, high: Sequence[float] | None) -> _Normalise:
    if low is None or high is None:
        return _Normalise(torch.zeros(action_dim), torch.ones(action_dim))
    low_t, high_t = torch.as_tensor(list(low)), torch.as_tensor(list(high))
    if low_t.shape != (action_dim,) or high_t.shape != (action_dim,) or not bool((high_t > low_t).all()):
        raise ValueError(f"action_low/high must be {action_dim} values with low < high")
    return _Normalise(0.5 * (high_t + low_t), 0.5 * (high_t - low_t))


def _state_norm(state_dim: int, scale: Sequence[float] | None) -> _Normalise:
    s = torch.ones(state_dim) if scale is None else torch.as_tensor(list(scale), dtype=torch.float32)
    if s.shape != (state_dim,):
        raise ValueError(f"state_scale must have {state_dim} values, got {s.numel()}")
    return _Normalise(torch.zeros(state_dim), s)


class RecurrentCritic(nn.Module):
    """Q(s, a) of sec. 5.2.4: intermediate state generator -> GRU over [a_{t-K} .. a_{t-1}, a_t] -> Q.

    Args:
        state_dim: size of the concatenated state (motion state, robot state, oscillator output, ...).
        action_dim: A.
        config: the sizes (``state_hidden``, ``hidden_size``, ``head_hidden``) and K (``history``).
        norm: the input scaling (actions enter the GRU mapped onto [-1, 1] when their bounds are given).
    """

    def __init__(self, state_dim: int, action_dim: int, config: CriticConfig = CriticConfig(),
                 norm: InputNormalisation = InputNormalisation()):
        super().__init__()
        for name, value in (("state_dim", state_dim), ("action_dim", action_dim)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        self.state_dim, self.action_dim, self.history_length = int(state_dim), int(action_dim), config.history
        self.state_norm = _state_norm(state_dim, norm.state_scale)
        self.action_norm = _action_norm(action_dim, norm.action_low, norm.action_high)
        self.state_generator = nn.Sequential(mlp(state_dim, list(config.state_hidden), config.hidden_size), nn.Tanh())
        self.gru = GRU(action_dim, config.hidden_size)
        self.head = mlp(config.hidden_size, list(config.head_hidden), 1)

    def forward(self, state: Tensor, action_history: Tensor, action: Tensor) -> Tensor:
        """``state (..., S)``, ``action_history (..., K * A)`` or ``(..., K, A)``, ``action (..., A)``
        -> Q ``(..., 1)``."""
        check_last_dims("state", state, self.state_dim)
        check_last_dims("action", action, self.action_dim)
        lead = action.shape[:-1]
        history = action_history.reshape(*lead, self.history_length, self.action_dim)
        if eager():
            for name, x in (("state", state), ("action_history", history), ("action", action)):
                check_finite(name, x)
        h0 = self.state_generator(self.state_norm(state))
        return self.head(self.gru(self.action_norm(torch.cat((history, action.unsqueeze(-2)), dim=-2)), h0))

    def value_pair(self, state: Tensor, action_history: Tensor, action: Tensor,
                   policy_action: Tensor) -> tuple[Tensor, Tensor]:
        """``(Q(s, a), Q(s, a_pi))`` of a flat ``(N,)`` batch, the two critic values of a DDPG update.

        The first carries gradients to the critic's parameters (the TD loss); the second is computed with
        the parameters held (gradient to ``policy_action`` only, the actor loss). The state generator and
        the GRU over the K past actions, common to both, run once; only the last GRU step (the valued
        action) and the head run twice. Equal to :meth:`forward` on each action.
        """
        n = action.shape[0]
        h0 = self.state_generator(self.state_norm(state))
        h_hist = self.gru(self.action_norm(action_history.reshape(n, self.history_length, self.action_dim)), h0)
        q = self.head(self.gru(self.action_norm(action).unsqueeze(-2), h_hist))
        h_pi = self.gru(self.action_norm(policy_action).unsqueeze(-2), h_hist.detach(), held=True)
        head = {k: v.detach() for k, v in self.head.named_parameters()}
        return q, torch.func.functional_call(self.head, head, (h_pi,))


class GRU(nn.Module):
    """One-layer GRU (PyTorch's equations, gate order r, z, n) returning the last hidden state.

    It has ``nn.GRU``'s parameters, initialisation and state-dict names (``weight_ih_l0``, ...; it takes
    them from an ``nn.GRU`` it builds), so checkpoints of either load into the other; the recurrence is
    written out (one input matmul for all steps, then one matmul per step) because ``torch.compile``
    does not trace ``nn.GRU``. ``tests/test_critic.py`` checks it against ``nn.GRU``.
    """

    def __init__(self, input_size: int, hidden_size: int):
        super().__init__()
        for name, param in nn.GRU(input_size, hidden_size, batch_first=True).named_parameters():
            self.register_parameter(name, param)
        self.hidden_size = int(hidden_size)

    def forward(self, inputs: Tensor, h: Tensor, held: bool = False) -> Tensor:
        """Hidden state after ``inputs (..., T, I)`` from ``h (..., H)``; ``held``: the parameters detached
        (no gradient to them)."""
        w_ih, b_ih, w_hh, b_hh = self.weight_ih_l0, self.bias_ih_l0, self.weight_hh_l0, self.bias_hh_l0
        if held:
            w_ih, b_ih, w_hh, b_hh = w_ih.detach(), b_ih.detach(), w_hh.detach(), b_hh.detach()
        # the hidden biases of r and z add to the input gates; that of n is scaled by r, so stays per step
        # (a bias-free matmul per step: a broadcast bias in the matmul costs as much as a third of it on CPU)
        b_hr, b_hz, b_hn = b_hh.chunk(3)
        gates_in = nn.functional.linear(inputs, w_ih, b_ih + torch.cat((b_hr, b_hz, torch.zeros_like(b_hn))))
        # one unbind, not a slice per step: the backward of T slices allocates T zero tensors of the whole input
        for x_t in gates_in.unbind(-2):
            x_r, x_z, x_n = x_t.chunk(3, dim=-1)
            h_r, h_z, h_n = torch.matmul(h, w_hh.t()).chunk(3, dim=-1)
            r = torch.sigmoid(x_r + h_r)
            z = torch.sigmoid(x_z + h_z)
            n = torch.tanh(x_n + r * (h_n + b_hn))
            h = n + z * (h - n)
        return h


class MLPCritic(nn.Module):
    """Baseline Q(s, a) = MLP([state / scale, normalised action]) (ELU hidden layers of ``config.mlp_hidden``,
    linear output)."""

    def __init__(self, state_dim: int, action_dim: int, config: CriticConfig = CriticConfig(kind="mlp"),
                 norm: InputNormalisation = InputNormalisation()):
        super().__init__()
        if state_dim < 1 or action_dim < 1:
            raise ValueError(f"state_dim and action_dim must be >= 1, got {state_dim}, {action_dim}")
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.state_norm = _state_norm(state_dim, norm.state_scale)
        self.action_norm = _action_norm(action_dim, norm.action_low, norm.action_high)
        self.net = mlp(state_dim + action_dim, list(config.mlp_hidden), 1)

    def forward(self, state: Tensor, action: Tensor) -> Tensor:
        """``state (..., S)``, ``action (..., A)`` -> Q ``(..., 1)``."""
        check_last_dims("state", state, self.state_dim)
        check_last_dims("action", action, self.action_dim)
        if eager():
            check_finite("state", state)
            check_finite("action", action)
        return self.net(torch.cat((self.state_norm(state), self.action_norm(action)), dim=-1))

    def value_pair(self, state: Tensor, action_history: Tensor | None, action: Tensor,
                   policy_action: Tensor) -> tuple[Tensor, Tensor]:
        """``(Q(s, a), Q(s, a_pi))``, the second with the parameters held (see
        :meth:`RecurrentCritic.value_pair`); ``action_history`` is unused."""
        held = {k: v.detach() for k, v in self.named_parameters()}
        return self(state, action), torch.func.functional_call(self, held, (state, policy_action))


class TwinCritic(nn.Module):
    """Two critics of one kind valuing the same inputs: Q ``(..., 2)``, ``[Q_1, Q_2]`` (TD3's twin critics,
    Fujimoto et al. 2018, sec. 4.1).

    Each member keeps its own parameters and initialisation (``members.0.*``, ``members.1.*`` in the state
    dict); the update trains both on one TD target, the smaller of their target values (clipped double-Q),
    and the actor on ``Q_1`` alone, as in the paper.
    """

    def __init__(self, members: Sequence[RecurrentCritic | MLPCritic]):
        super().__init__()
        members = list(members)
        kinds = {type(m) for m in members}
        if len(members) != 2 or len(kinds) != 1 or not kinds <= {RecurrentCritic, MLPCritic}:
            raise ValueError(f"TwinCritic needs two critics of one kind (RecurrentCritic or MLPCritic), got "
                             f"{[type(m).__name__ for m in members]}")
        dims = {(m.state_dim, m.action_dim) for m in members}
        if len(dims) != 1:
            raise ValueError(f"TwinCritic's members must read the same state and action sizes, got {sorted(dims)}")
        self.members = nn.ModuleList(members)
        self.recurrent = isinstance(members[0], RecurrentCritic)
        self.state_dim, self.action_dim = members[0].state_dim, members[0].action_dim

    def forward(self, *inputs: Tensor) -> Tensor:
        """The members' inputs (``state, action_history, action`` or ``state, action``) -> ``(..., 2)``."""
        return torch.cat([m(*inputs) for m in self.members], dim=-1)

    def value_pair(self, state: Tensor, action_history: Tensor | None, action: Tensor,
                   policy_action: Tensor) -> tuple[Tensor, Tensor]:
        """``([Q_1(s, a), Q_2(s, a)], Q_1(s, a_pi))``: both values for the TD loss, the first critic's value
        of the policy's action, parameters held, for the actor loss (see :meth:`RecurrentCritic.value_pair`)."""
        first, second = self.members
        q1, q1_pi = first.value_pair(state, action_history, action, policy_action)
        q2 = second(state, action_history, action) if self.recurrent else second(state, action)
        return torch.cat((q1, q2), dim=-1), q1_pi


class CriticModule(TensorDictModuleBase):
    """TensorDict wrapper of a critic core: reads ``state_keys`` (flattened, concatenated in order),
    ``action_history`` (recurrent critic only) and ``action``; writes ``state_action_value`` (``(..., 1)``, or
    ``(..., 2)`` for a :class:`TwinCritic`).

    Every element of the tensordict's batch (``(B,)`` or ``(B, T)``) is valued on its own.
    """

    def __init__(self, core: RecurrentCritic | MLPCritic | TwinCritic, state_keys: Sequence[NestedKey],
                 history_key: NestedKey = HISTORY_KEY, action_key: NestedKey = "action"):
        super().__init__()
        if not state_keys:
            raise ValueError("state_keys must name at least one key")
        self.core = core
        self.state_keys = list(state_keys)
        self.recurrent = isinstance(core, RecurrentCritic) or (isinstance(core, TwinCritic) and core.recurrent)
        self.history_key = history_key
        self.action_key = action_key
        self.in_keys = [*self.state_keys, *([history_key] if self.recurrent else []), action_key]
        self.out_keys = [VALUE_KEY]

    def _get(self, td: TensorDictBase, key: NestedKey) -> Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(f"the critic needs the key {key!r}; the tensordict has {list(td.keys(True, True))}")
        return value.reshape(*td.batch_size, -1).to(torch.float32)

    def state_inputs(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor | None]:
        """The core's inputs besides the action: (state, action history or ``None`` for the MLP critic)."""
        state = torch.cat([self._get(tensordict, k) for k in self.state_keys], dim=-1)
        return state, self._get(tensordict, self.history_key) if self.recurrent else None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state, history = self.state_inputs(tensordict)
        action = self._get(tensordict, self.action_key)
        value = self.core(state, history, action) if history is not None else self.core(state, action)
        tensordict.set(VALUE_KEY, value)
        return tensordict


def default_state_keys(observation_spec: Composite) -> list[NestedKey]:
    """The critic's default state keys.

    On a MePed env (one with ``command``): the motion state, the robot state
    (``meped_rl.modules.ROBOT_STATE_KEYS``) and the oscillator state ``("cpg", "z")``, in that order. On any
    other env: every floating-point observation key but the action history.
    """
    from meped_rl.modules import MOTION_STATE_KEYS, ROBOT_STATE_KEYS

    available = list(observation_spec.keys(True, True))
    if "command" not in available:
        skip = {HISTORY_KEY, LAST_ACTION_KEY}
        return [k for k in available if k not in skip and observation_spec[k].dtype.is_floating_point]
    keys: list[NestedKey] = [k for k, _ in (*MOTION_STATE_KEYS, *ROBOT_STATE_KEYS) if k in available]
    if STATE_KEY in available:
        keys.append(STATE_KEY)
    return keys


def make_critic(env_or_specs: Any, config: CriticConfig = CriticConfig(),
                state_keys: Sequence[NestedKey] | None = None, history_key: NestedKey = HISTORY_KEY) -> CriticModule:
    """The critic of ``config`` sized from an env's (or given) specs.

    Args:
        env_or_specs: an ``EnvBase`` (with the actor's primer and, for ``kind="recurrent"``, the
            :func:`make_action_history_transform` ``(config.history)`` appended), a mapping
            ``{"observation", "action"}`` or a tuple of the two specs.
        config: kind, sizes and extra state keys (:class:`CriticConfig`).
        state_keys: observation keys of the state before ``config.extra_keys``; default :func:`default_state_keys`.
        history_key: the ``CatFrames`` output holding the last K actions (recurrent only).
    """
    obs_spec, action_spec = env_specs(env_or_specs, "make_critic")
    batch_dims = len(obs_spec.shape)
    available = list(obs_spec.keys(True, True))
    if state_keys is None:
        state_keys = default_state_keys(obs_spec)
    keys = [*state_keys, *config.extra_keys]
    missing = [k for k in keys if k not in available]
    if missing:
        raise ValueError(f"observation spec lacks critic keys {missing}; it has {available}")

    def size(key: NestedKey) -> int:
        return math.prod(obs_spec[key].shape[batch_dims:])

    scale: list[float] = []
    for k in keys:
        name = k if isinstance(k, str) else None
        if name in INPUT_SCALES and len(INPUT_SCALES[name]) == size(k):
            scale += list(INPUT_SCALES[name])
        else:
            scale += [CRITIC_INPUT_SCALES.get(name, 1.0)] * size(k)
    action_dim = math.prod(action_spec.shape[len(action_spec.shape) - 1:])
    low = high = None
    if isinstance(action_spec, Bounded):
        lo = action_spec.space.low.reshape(-1, action_dim)[0]
        hi = action_spec.space.high.reshape(-1, action_dim)[0]
        if bool(torch.isfinite(lo).all() & torch.isfinite(hi).all()):
            low, high = lo.tolist(), hi.tolist()
    state_dim = sum(size(k) for k in keys)
    norm = InputNormalisation(scale, low, high)
    if config.kind == "recurrent":
        if history_key not in available:
            raise ValueError(f"the recurrent critic needs {history_key!r} in the observation spec: append "
                             "make_action_history_transform(K) to the env")
        history = size(history_key)
        if history != config.history * action_dim:
            raise ValueError(f"{history_key!r} has {history} values, not critic history {config.history} x the "
                             f"action size {action_dim}: append make_action_history_transform({config.history})")
    kind = RecurrentCritic if config.kind == "recurrent" else MLPCritic
    if config.twin:
        twin = TwinCritic([kind(state_dim, action_dim, config, norm) for _ in range(2)])
        return CriticModule(twin, keys, history_key)
    return CriticModule(kind(state_dim, action_dim, config, norm), keys, history_key)
