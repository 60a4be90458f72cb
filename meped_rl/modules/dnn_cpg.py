"""The DNN-CPG cores (SPEC §2, report Fig. 3.7, 3.8 and sec. 5.2.2): plain modules, tensors in and out.

:class:`SimpleDNNCPG` (Fig. 3.7): given omega_0 and mu, the Hopf bank's harmonics go through the
complex MLP to 8 joint activations (the Table 3.2 runs).

:class:`DNNCPG` (Fig. 3.8 / 5.2): the motion encoder turns the motion state into (omega_0, mu) and an
embedding; the robot-state encoder (and optionally the vision encoder) add theirs; the oscillator
state is advanced one step and the new harmonics, concatenated with the embeddings lifted to complex
(imaginary part 0), go through the complex MLP; the real part of its output is the action. The
oscillator state is an explicit input and output (``forward(..., cpg_state) -> (action,
next_cpg_state, omega0, mu)``), so the module scripts (``torch.jit.script``) and exports
(``torch.export.export``, dynamic batch) as it is.

Timing convention: the action of a step is read from the harmonics *after* the step, i.e. the step
that starts at t drives toward the ideal angle at t + dt; from a fresh start (zero state, replaced by
the on-cycle initial state at phase 0, :class:`~meped_rl.modules.hopf.HopfOscillator`) the k-th action
(k = 1, 2, ...) is the gait at t = k dt.

**[choose] bounded actions**: with ``action_low`` / ``action_high`` (the actuator ranges), the raw
output r becomes ``c + h tanh((r - c) / h)``, c and h the range's centre and half-width: the identity
(slope 1) at the centre, smooth, never outside the range, so DDPG's actor gradient never dies at a
hard clip.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, Optional

import torch
from torch import Tensor, nn

from meped_rl.checks import check_finite, check_last_dims, eager
from meped_rl.modules.complex import ComplexMLP
from meped_rl.modules.encoders import MotionEncoder, RobotStateEncoder, VisionEncoder
from meped_rl.modules.hopf import HopfOscillator
from meped_rl.modules.keys import MOTION_STATE_DIM, ROBOT_STATE_DIM


class _FieldMapping(Mapping):
    """Read-only mapping view of a config dataclass: ``dict(config)`` is ``dataclasses.asdict(config)``
    (the plain values a checkpoint stores), ``Core(**config)`` rebuilds the architecture, ``config[name]``
    reads a field, and a config equals the dict of its fields."""

    def __getitem__(self, name: str) -> Any:
        if name not in self._names():
            raise KeyError(name)
        return getattr(self, name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    def _names(self) -> tuple[str, ...]:
        return tuple(f.name for f in fields(self))


def _ints(name: str, values: Sequence[int]) -> list[int]:
    out = [int(v) for v in values]
    if any(v < 1 for v in out):
        raise ValueError(f"{name} must be widths >= 1, got {out}")
    return out


def _floats(values: Sequence[float] | None) -> list[float] | None:
    return None if values is None else [float(v) for v in values]


@dataclass(frozen=True, eq=False)
class SimpleDNNCPGConfig(_FieldMapping):
    """Architecture of :class:`SimpleDNNCPG` (Fig. 3.7): n harmonics, complex MLP widths, oscillator step (s),
    outputs, complex activation."""

    num_oscillators: int = 20
    hidden: list[int] = field(default_factory=lambda: [50])
    dt: float = 0.001
    out_features: int = 8
    activation: str = "split_tanh"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "num_oscillators", int(self.num_oscillators))
        set_(self, "hidden", _ints("hidden", self.hidden))
        set_(self, "dt", float(self.dt))
        set_(self, "out_features", int(self.out_features))


class SimpleDNNCPG(nn.Module):
    """Fig. 3.7: Hopf bank at k omega_0 -> complex MLP -> real part, 8 joint activations.

    ``SimpleDNNCPG(config)``, or ``SimpleDNNCPG(*values, **fields)`` of :class:`SimpleDNNCPGConfig`.
    """

    def __init__(self, *args: Any, **fields: Any):
        super().__init__()
        self.config: SimpleDNNCPGConfig = _resolve(SimpleDNNCPGConfig, args, fields)
        cfg = self.config
        self.oscillator = HopfOscillator(cfg.num_oscillators, cfg.dt)
        self.mlp = ComplexMLP(cfg.num_oscillators, list(cfg.hidden), cfg.out_features, cfg.activation)

    def forward(self, omega0: Tensor, mu: Tensor, cpg_state: Tensor) -> tuple[Tensor, Tensor]:
        """One step: ``omega0, mu (..., 1)``, ``cpg_state (..., n, 2)`` -> (output (..., 8), next state)."""
        z = self.oscillator.step(self.oscillator.resolve(cpg_state, mu), omega0, mu)
        return self.mlp.real(z), z

    def trajectory(self, omega0: Tensor, mu: Tensor, steps: int) -> Tensor:
        """Outputs ``(..., steps, 8)`` of the first ``steps`` steps from the initial state."""
        z0 = self.oscillator.initial_state(mu)
        return self.mlp.real(self.oscillator.unroll(z0, omega0, mu, steps))


@dataclass(frozen=True, eq=False)
class DNNCPGConfig(_FieldMapping):
    """Architecture of :class:`DNNCPG` (Fig. 3.8), plain values (what a checkpoint stores, ``dict(config)``).

    Attributes:
        num_oscillators: n harmonics of the CPG.
        dt: oscillator step (s): the env's control period (0.02 s).
        motion_dim, robot_state_dim, action_dim: input and output sizes (defaults: the MePed env's
            :data:`~meped_rl.modules.keys.MOTION_STATE_DIM` and :data:`~meped_rl.modules.keys.ROBOT_STATE_DIM`,
            8 joints).
        motion_hidden, motion_embedding: motion encoder widths and embedding size.
        robot_hidden, robot_embedding: robot-state encoder widths and embedding size.
        mlp_hidden: hidden widths of the complex MLP.
        activation: complex activation (:data:`meped_rl.modules.complex.ACTIVATIONS`).
        omega_range, mu_range: bounds of the motion encoder's omega_0 (rad/s) and mu.
        motion_input_scale, robot_input_scale: per-feature input divisors (None: 1).
        action_low, action_high: per-joint bounds of the action (both or neither).
        vision_channels: image channels of the optional vision encoder (0: none).
        vision_embedding: its embedding size.
        integrator, substeps: see :class:`~meped_rl.modules.hopf.HopfOscillator`.
    """

    num_oscillators: int = 12
    dt: float = 0.02
    motion_dim: int = MOTION_STATE_DIM
    robot_state_dim: int = ROBOT_STATE_DIM
    action_dim: int = 8
    motion_hidden: list[int] = field(default_factory=lambda: [64, 64])
    motion_embedding: int = 16
    robot_hidden: list[int] = field(default_factory=lambda: [64])
    robot_embedding: int = 16
    mlp_hidden: list[int] = field(default_factory=lambda: [64])
    activation: str = "split_tanh"
    omega_range: list[float] = field(default_factory=lambda: [1.0, 20.0])
    mu_range: list[float] = field(default_factory=lambda: [0.1, 5.0])
    motion_input_scale: list[float] | None = None
    robot_input_scale: list[float] | None = None
    action_low: list[float] | None = None
    action_high: list[float] | None = None
    vision_channels: int = 0
    vision_embedding: int = 16
    integrator: str = "exact"
    substeps: int = 1

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("num_oscillators", "motion_dim", "robot_state_dim", "action_dim", "motion_embedding",
                     "robot_embedding", "vision_channels", "vision_embedding", "substeps"):
            set_(self, name, int(getattr(self, name)))
        for name in ("num_oscillators", "motion_dim", "robot_state_dim", "action_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("motion_hidden", "robot_hidden", "mlp_hidden"):
            set_(self, name, _ints(name, getattr(self, name)))
        for name in ("omega_range", "mu_range", "motion_input_scale", "robot_input_scale", "action_low",
                     "action_high"):
            set_(self, name, _floats(getattr(self, name)))
        set_(self, "dt", float(self.dt))
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError("action_low and action_high must be given together")


def _resolve(kind: type, args: tuple[Any, ...], fields_: dict[str, Any]) -> Any:
    """The config of a core built as ``Core(config)``, or as ``Core(*values, **fields)`` in the config's field
    order (the constructor's arguments before the dataclass)."""
    if len(args) == 1 and isinstance(args[0], kind):
        if fields_:
            raise TypeError(f"pass a {kind.__name__} or its fields, not both (got {sorted(fields_)})")
        return args[0]
    return kind(*args, **fields_)


class DNNCPG(nn.Module):
    """The full DNN-CPG core (Fig. 3.8), the actor of DDPG.

    ``DNNCPG(config)`` with a :class:`DNNCPGConfig`, or ``DNNCPG(*values, **fields)``. :attr:`config`
    is that dataclass; ``dict(core.config)`` (``dataclasses.asdict``) is what a checkpoint stores, and
    ``DNNCPG(**stored)`` rebuilds the architecture (checkpoints written before the dataclass store the same
    dict).
    """

    def __init__(self, *args: Any, **fields: Any):
        super().__init__()
        self.config: DNNCPGConfig = _resolve(DNNCPGConfig, args, fields)
        cfg = self.config
        num_oscillators, dt, integrator, substeps = cfg.num_oscillators, cfg.dt, cfg.integrator, cfg.substeps
        motion_dim, motion_hidden, motion_embedding = cfg.motion_dim, cfg.motion_hidden, cfg.motion_embedding
        robot_state_dim, robot_hidden, robot_embedding = cfg.robot_state_dim, cfg.robot_hidden, cfg.robot_embedding
        action_dim, mlp_hidden, activation = cfg.action_dim, cfg.mlp_hidden, cfg.activation
        vision_channels, vision_embedding = cfg.vision_channels, cfg.vision_embedding
        action_low, action_high = cfg.action_low, cfg.action_high
        self.num_oscillators = num_oscillators
        self.motion_dim = motion_dim
        self.robot_state_dim = robot_state_dim
        self.action_dim = action_dim
        self.oscillator = HopfOscillator(num_oscillators, dt, integrator, substeps)
        self.motion_encoder = MotionEncoder(
            motion_dim, motion_hidden, motion_embedding, cfg.omega_range, cfg.mu_range, cfg.motion_input_scale
        )
        self.robot_encoder = RobotStateEncoder(robot_state_dim, robot_hidden, robot_embedding, cfg.robot_input_scale)
        self.vision_encoder = VisionEncoder(vision_channels, vision_embedding) if vision_channels > 0 else None
        self.has_vision = vision_channels > 0
        embed = motion_embedding + robot_embedding + (vision_embedding if self.has_vision else 0)
        self.mlp = ComplexMLP(num_oscillators + embed, list(mlp_hidden), action_dim, activation)

        self.bounded = action_low is not None or action_high is not None
        low = torch.zeros(action_dim)
        high = torch.zeros(action_dim)
        if action_low is not None and action_high is not None:
            low = torch.as_tensor(list(action_low), dtype=torch.float32)
            high = torch.as_tensor(list(action_high), dtype=torch.float32)
            if low.shape != (action_dim,) or high.shape != (action_dim,):
                raise ValueError(f"action_low and action_high must have {action_dim} values each")
            if not bool(torch.isfinite(low).all() & torch.isfinite(high).all() & (high > low).all()):
                raise ValueError(f"need finite action_low < action_high, got {low.tolist()}, {high.tolist()}")
        self.register_buffer("action_center", 0.5 * (high + low))
        self.register_buffer("action_half_range", 0.5 * (high - low))

    # -- pieces ---------------------------------------------------------------------------------------
    def _check_inputs(
        self, motion_state: Tensor, robot_state: Tensor, cpg_state: Tensor, pixels: Optional[Tensor]  # noqa: UP045
    ) -> None:
        check_last_dims("motion_state", motion_state, self.motion_dim)
        check_last_dims("robot_state", robot_state, self.robot_state_dim)
        check_last_dims("cpg_state", cpg_state, self.num_oscillators, 2)
        check_finite("motion_state", motion_state)
        check_finite("robot_state", robot_state)
        check_finite("cpg_state", cpg_state)
        if self.has_vision and pixels is None:
            raise ValueError("this DNN-CPG has a vision encoder: pixels (..., C, H, W) are required")
        if pixels is not None:
            check_finite("pixels", pixels)

    def encode(
        self, motion_state: Tensor, robot_state: Tensor, pixels: Optional[Tensor] = None  # noqa: UP045
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(omega0 (..., 1), mu (..., 1), embedding (..., E)) of the encoders."""
        omega0, mu, motion_embedding = self.motion_encoder(motion_state)
        parts = [motion_embedding, self.robot_encoder(robot_state)]
        vision = self.vision_encoder
        if vision is not None and pixels is not None:
            parts.append(vision(pixels))
        return omega0, mu, torch.cat(parts, dim=-1)

    def readout(self, harmonics: Tensor, embedding: Tensor) -> Tensor:
        """Complex MLP on [harmonics, lifted embedding] -> real part -> bounded action ``(..., A)``."""
        # [Re | Im] of [harmonics, embedding lifted to complex]: the flat layout of the complex MLP
        flat = torch.cat((harmonics[..., 0], embedding, harmonics[..., 1], torch.zeros_like(embedding)), dim=-1)
        raw = self.mlp.forward_flat(flat)[..., : self.action_dim]
        if self.bounded:
            return self.action_center + self.action_half_range * torch.tanh(
                (raw - self.action_center) / self.action_half_range
            )
        return raw

    @torch.jit.export
    def initial_state(self, motion_state: Tensor) -> Tensor:
        """The oscillator state a fresh start uses, ``(..., n, 2)`` (on the cycle, phase 0)."""
        return self.oscillator.initial_state(self.motion_encoder(motion_state)[1])

    # -- entry points ---------------------------------------------------------------------------------
    def forward(
        self,
        motion_state: Tensor,
        robot_state: Tensor,
        cpg_state: Tensor,
        pixels: Optional[Tensor] = None,  # noqa: UP045 (TorchScript needs typing.Optional)
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One control step -> (action (..., A), next_cpg_state (..., n, 2), omega0 (..., 1), mu (..., 1)).

        ``cpg_state`` all zero for a batch element means "start" (see the module docstring).
        """
        if not torch.jit.is_scripting():
            if eager():
                self._check_inputs(motion_state, robot_state, cpg_state, pixels)
        omega0, mu, embedding = self.encode(motion_state, robot_state, pixels)
        z = self.oscillator.step(self.oscillator.resolve(cpg_state, mu), omega0, mu)
        return self.readout(z, embedding), z, omega0, mu

    @torch.jit.export
    def trajectory(
        self,
        motion_state: Tensor,
        robot_states: Tensor,
        cpg_state: Tensor,
        pixels: Optional[Tensor] = None,  # noqa: UP045
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Open-loop steps under a constant motion state, all at once (the exact step composes).

        Args:
            motion_state: ``(..., m)``, held over the horizon.
            robot_states: ``(..., L, r)``, one per step (the horizon L is its second-last dim).
            cpg_state: ``(..., n, 2)`` before the first step.
            pixels: ``(..., C, H, W)``, held over the horizon.

        Returns: actions ``(..., L, A)``, states after each step ``(..., L, n, 2)``, omega0, mu
        ``(..., 1)``. Equal to L calls of :meth:`forward` with the same motion state.
        """
        if not torch.jit.is_scripting():
            if eager():
                self._check_inputs(motion_state, robot_states, cpg_state, pixels)
                if robot_states.dim() < 2:
                    raise ValueError(f"robot_states must have shape [..., L, r], got {list(robot_states.shape)}")
        omega0, mu, motion_embedding = self.motion_encoder(motion_state)
        steps = robot_states.shape[-2]
        lead = list(robot_states.shape[:-1])
        parts = [motion_embedding.unsqueeze(-2).expand(lead + [motion_embedding.shape[-1]])]
        parts.append(self.robot_encoder(robot_states))
        vision = self.vision_encoder
        if vision is not None and pixels is not None:
            vis = vision(pixels)
            parts.append(vis.unsqueeze(-2).expand(lead + [vis.shape[-1]]))
        states = self.oscillator.unroll(self.oscillator.resolve(cpg_state, mu), omega0, mu, steps)
        return self.readout(states, torch.cat(parts, dim=-1)), states, omega0, mu

    @torch.jit.export
    def lookahead(
        self,
        motion_state: Tensor,
        robot_state: Tensor,
        cpg_state: Tensor,
        horizon: int,
        pixels: Optional[Tensor] = None,  # noqa: UP045
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Actor RNN (sec. 5.2.2): the next ``horizon`` actions ``(..., H, A)`` with inputs held.

        The first equals :meth:`forward`'s action and drives the robot; the others feed the stability
        reward's next support line. Returns (actions, next_cpg_state after the first step, omega0, mu).
        """
        if not torch.jit.is_scripting():
            if eager() and horizon < 1:
                raise ValueError(f"horizon must be >= 1, got {horizon}")
        held = robot_state.unsqueeze(-2).expand(list(robot_state.shape[:-1]) + [horizon, robot_state.shape[-1]])
        actions, states, omega0, mu = self.trajectory(motion_state, held, cpg_state, pixels)
        return actions, states[..., 0, :, :], omega0, mu

    @torch.jit.export
    def sequence(
        self,
        motion_states: Tensor,
        robot_states: Tensor,
        cpg_state: Tensor,
        reset: Tensor,
        pixels: Optional[Tensor] = None,  # noqa: UP045
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Closed-loop steps over a recorded sequence (recurrent mode), time the second-last input dim.

        Args:
            motion_states: ``(..., T, m)``; robot_states ``(..., T, r)``; pixels ``(..., T, C, H, W)``.
            cpg_state: ``(..., n, 2)``, the state before the first step.
            reset: ``(..., T)`` bool, True where an episode starts (the state restarts there).

        Returns: actions ``(..., T, A)``, states after each step ``(..., T, n, 2)``, omega0 and mu
        ``(..., T, 1)``. Equal to T calls of :meth:`forward` (with the state zeroed where ``reset``).
        """
        if not torch.jit.is_scripting():
            if eager():
                self._check_inputs(motion_states, robot_states, cpg_state, pixels)
                if reset.shape != motion_states.shape[:-1]:
                    raise ValueError(
                        f"reset must have shape {list(motion_states.shape[:-1])}, got {list(reset.shape)}"
                    )
        omega0, mu, embedding = self.encode(motion_states, robot_states, pixels)
        z = cpg_state
        states = []
        # one unbind per input, not a slice per step (the backward of a slice allocates the whole input's zeros)
        for r_t, omega_t, mu_t in zip(reset.unbind(-1), omega0.unbind(-2), mu.unbind(-2), strict=True):
            z = torch.where(r_t[..., None, None], torch.zeros_like(z), z)
            z = self.oscillator.step(self.oscillator.resolve(z, mu_t), omega_t, mu_t)
            states.append(z)
        stacked = torch.stack(states, dim=-3)
        return self.readout(stacked, embedding), stacked, omega0, mu
