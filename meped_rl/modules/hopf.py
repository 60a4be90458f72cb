"""Hopf oscillators and the harmonic bank of the CPG (SPEC §2, report eq. 3.1–3.5).

State layout: ``(..., n, 2)`` real, the last dim (x, y) = (Re z, Im z) of each oscillator.

**[choose] integrator: the exact step** (SPEC §2). In polar form r' = (mu - r^2) r, theta' = omega;
for mu, omega held over a step h, u = r^2 follows the logistic solution

    u_new = mu u / (u + (mu - u) e^{-2 mu h}),

so (x, y) is scaled by sqrt(u_new / u) = (e^{-2 mu h} + u (1 - e^{-2 mu h}) / mu)^{-1/2} (no division
by u, finite at u = 0; (1 - e^{-2 mu h}) / mu -> 2h as mu -> 0) and rotated by omega h. It is exact for
any h, so it also gives a whole constant-parameter horizon in one parallel shot (:meth:`unroll`:
m steps of h equal one step of m h). Measured against the analytic solution over 1 s from
z0 = (0.4, 0.2), mu = 1 (``tests/test_modules_hopf.py``), max error in float32:

    ==========================================  =======  =========  =========  ===========  ============
    case                                        exact    RK4 x1     RK4 x4     Euler x100   Euler x1000
    ==========================================  =======  =========  =========  ===========  ============
    dt = 1 ms, 20th harmonic of 12.5 Hz (1571)  1.6e-4   0.72       0.23       2.8          0.55
    dt = 20 ms, 12th harmonic of 0.6 s (126)    7.7e-6   0.79       0.12       0.74         0.079
    ==========================================  =======  =========  =========  ===========  ============

(radius 1; "x4" = 4 sub-steps per dt; the exact step's error is float32 round-off of the phase).
RK4 and sub-stepped Euler stay selectable (``integrator="rk4"|"euler"``, ``substeps``) for that
comparison.

**Initial state**: zero is a fixed point (the oscillator would never start), so the state
``(sqrt(mu), 0)`` for every oscillator (on the limit cycle, all harmonics at phase 0, i.e. leg 0 at
the start of its stance) replaces any oscillator row that is exactly zero (:meth:`resolve`). TorchRL's
primer fills zeros and the actor zeros the state where ``is_init`` is set, so a reset and a fresh
start are the same thing. The dynamics never reach exact zero from a non-zero state (u_new > 0).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from meped_rl.checks import check_last_dims, check_positive, eager

INTEGRATORS: tuple[str, ...] = ("exact", "rk4", "euler")


def hopf_exact_step(z: Tensor, omega: Tensor, mu: Tensor, h: Tensor) -> Tensor:
    """Exact Hopf step of length ``h`` (SPEC §2): ``z (..., n, 2)``, ``omega (..., n)``, ``mu (..., 1|n)``."""
    x, y = z[..., 0], z[..., 1]
    u = x * x + y * y
    decay = torch.exp(-2.0 * mu * h)
    growth = -torch.expm1(-2.0 * mu * h) / mu  # (1 - e^{-2 mu h}) / mu, -> 2 h as mu -> 0
    scale = torch.rsqrt(decay + u * growth)
    angle = omega * h
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack((scale * (c * x - s * y), scale * (s * x + c * y)), dim=-1)


def hopf_vector_field(z: Tensor, omega: Tensor, mu: Tensor) -> Tensor:
    """Right-hand side of eq. 3.2–3.3: (-omega y + x (mu - r^2), omega x + y (mu - r^2))."""
    x, y = z[..., 0], z[..., 1]
    radial = mu - (x * x + y * y)
    return torch.stack((-omega * y + x * radial, omega * x + y * radial), dim=-1)


def hopf_rk4_step(z: Tensor, omega: Tensor, mu: Tensor, h: float) -> Tensor:
    """One classical Runge–Kutta step of eq. 3.2–3.3."""
    k1 = hopf_vector_field(z, omega, mu)
    k2 = hopf_vector_field(z + 0.5 * h * k1, omega, mu)
    k3 = hopf_vector_field(z + 0.5 * h * k2, omega, mu)
    k4 = hopf_vector_field(z + h * k3, omega, mu)
    return z + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def hopf_euler_step(z: Tensor, omega: Tensor, mu: Tensor, h: float) -> Tensor:
    """One explicit Euler step of eq. 3.2–3.3."""
    return z + h * hopf_vector_field(z, omega, mu)


class HopfOscillator(nn.Module):
    """Bank of ``n`` Hopf oscillators at the harmonics omega_k = k omega_0, k = 1..n (eq. 3.4–3.5).

    Args:
        num_oscillators: n.
        dt: step (s), > 0.
        integrator: ``"exact"`` (default, see the module docstring), ``"rk4"`` or ``"euler"``.
        substeps: sub-steps per ``dt`` for ``"rk4"`` / ``"euler"`` (ignored by ``"exact"``).

    ``omega0`` and ``mu`` are ``(..., 1)`` tensors (> 0) shared by the bank.
    """

    def __init__(self, num_oscillators: int, dt: float, integrator: str = "exact", substeps: int = 1):
        super().__init__()
        if int(num_oscillators) < 1:
            raise ValueError(f"num_oscillators must be >= 1, got {num_oscillators}")
        if not (float(dt) > 0 and float(dt) < float("inf")):
            raise ValueError(f"dt must be a finite number > 0, got {dt}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        if int(substeps) < 1:
            raise ValueError(f"substeps must be >= 1, got {substeps}")
        self.num_oscillators = int(num_oscillators)
        self.dt = float(dt)
        self.integrator = integrator
        self.substeps = int(substeps)
        self.register_buffer(
            "harmonics", torch.arange(1, self.num_oscillators + 1, dtype=torch.float32), persistent=False
        )

    def extra_repr(self) -> str:
        return f"n={self.num_oscillators}, dt={self.dt}, integrator={self.integrator}, substeps={self.substeps}"

    def frequencies(self, omega0: Tensor) -> Tensor:
        """omega_k = k omega_0, ``(..., n)`` from ``omega0 (..., 1)``."""
        return omega0 * self.harmonics.to(omega0.dtype)

    def initial_state(self, mu: Tensor) -> Tensor:
        """``(sqrt(mu), 0)`` for every oscillator: on the limit cycle, phase 0, ``(..., n, 2)``."""
        ones = torch.ones_like(self.harmonics, dtype=mu.dtype).unsqueeze(-1)
        radius = torch.sqrt(mu).unsqueeze(-2) * ones
        return torch.cat((radius, torch.zeros_like(radius)), dim=-1)

    def resolve(self, z: Tensor, mu: Tensor) -> Tensor:
        """``z`` with every exactly-zero state (an unstarted bank) replaced by :meth:`initial_state`."""
        unstarted = (z == 0).flatten(-2).all(-1, keepdim=True).unsqueeze(-1)
        return torch.where(unstarted, self.initial_state(mu).to(z.dtype), z)

    def _check(self, z: Tensor, omega0: Tensor, mu: Tensor) -> None:
        check_last_dims("cpg_state", z, self.num_oscillators, 2)
        check_last_dims("omega0", omega0, 1)
        check_last_dims("mu", mu, 1)
        check_positive("omega0", omega0)
        check_positive("mu", mu)
        if not bool(torch.isfinite(z).all()):
            raise ValueError("cpg_state contains non-finite values (NaN or inf)")

    def _advance(self, z: Tensor, omega: Tensor, mu: Tensor, h: float) -> Tensor:
        if self.integrator == "exact":
            return hopf_exact_step(z, omega, mu, torch.full_like(mu, h))
        sub = h / self.substeps
        for _ in range(self.substeps):
            if self.integrator == "rk4":
                z = hopf_rk4_step(z, omega, mu, sub)
            else:
                z = hopf_euler_step(z, omega, mu, sub)
        return z

    def step(self, z: Tensor, omega0: Tensor, mu: Tensor) -> Tensor:
        """Advance ``z (..., n, 2)`` by one ``dt`` with ``omega0, mu (..., 1)`` held over the step."""
        if not torch.jit.is_scripting():
            if eager():
                self._check(z, omega0, mu)
        return self._advance(z, self.frequencies(omega0), mu, self.dt)

    def unroll(self, z: Tensor, omega0: Tensor, mu: Tensor, steps: int) -> Tensor:
        """States after 1..``steps`` steps with constant ``omega0, mu``: ``(..., steps, n, 2)``.

        With the exact integrator all steps are computed at once (m steps of dt = one step of m dt).
        """
        if not torch.jit.is_scripting():
            if eager():
                self._check(z, omega0, mu)
                if steps < 1:
                    raise ValueError(f"steps must be >= 1, got {steps}")
        omega = self.frequencies(omega0)
        if self.integrator == "exact":
            span = torch.arange(1, steps + 1, dtype=z.dtype, device=z.device) * self.dt
            h = span.reshape([steps, 1])
            return hopf_exact_step(z.unsqueeze(-3), omega.unsqueeze(-2), mu.unsqueeze(-2), h)
        states = []
        for _ in range(steps):
            z = self._advance(z, omega, mu, self.dt)
            states.append(z)
        return torch.stack(states, dim=-3)
