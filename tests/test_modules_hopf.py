"""Hopf oscillator bank (SPEC §2, eq. 3.1-3.5): limit cycle, harmonics, integrator accuracy."""

import math

import numpy as np
import pytest
import torch

from meped_rl.modules import HopfOscillator, hopf_exact_step, hopf_vector_field


def analytic(x0, y0, omega, mu, t):
    """Closed-form solution of eq. 3.1 in polar form (float64 numpy, independent of the module)."""
    u0 = x0**2 + y0**2
    u = mu * u0 / (u0 + (mu - u0) * np.exp(-2 * mu * t))
    theta = np.arctan2(y0, x0) + omega * t
    r = np.sqrt(u)
    return np.stack([r * np.cos(theta), r * np.sin(theta)], -1)


@pytest.mark.parametrize("z0", [(0.05, 0.0), (0.0, -0.3), (2.5, 1.0), (-1.0, 1.5)])
def test_limit_cycle_radius_and_period(z0):
    mu, omega0 = 1.7, 2 * math.pi * 1.25
    osc = HopfOscillator(1, dt=0.001)
    z = torch.tensor([[z0]], dtype=torch.float64)
    f64 = torch.float64
    states = osc.unroll(z, torch.tensor([[omega0]], dtype=f64), torch.tensor([[mu]], dtype=f64), 12000)
    x, y = states[0, :, 0, 0].numpy(), states[0, :, 0, 1].numpy()
    tail = slice(8000, None)  # after the transient (rate 2 mu)
    radius = np.hypot(x[tail], y[tail])
    assert radius.mean() == pytest.approx(math.sqrt(mu), rel=0.01)
    assert radius.std() < 0.01 * math.sqrt(mu)
    ups = np.nonzero((x[tail][:-1] < 0) & (x[tail][1:] >= 0))[0]  # upward zero crossings of x
    period = np.diff(ups).mean() * 0.001
    assert period == pytest.approx(2 * math.pi / omega0, rel=0.01)


def test_bank_harmonics_are_multiples_of_omega0():
    n, omega0, dt = 6, 7.0, 0.002
    osc = HopfOscillator(n, dt)
    mu = torch.tensor([[1.0]], dtype=torch.float64)
    states = osc.unroll(osc.initial_state(mu), torch.tensor([[omega0]], dtype=torch.float64), mu, 500)
    phase = torch.atan2(states[0, :, :, 1], states[0, :, :, 0])  # [T, n]
    step = torch.remainder(phase[1:] - phase[:-1] + math.pi, 2 * math.pi) - math.pi
    measured = step.mean(0) / dt
    assert torch.allclose(measured, omega0 * torch.arange(1, n + 1, dtype=torch.float64), rtol=1e-9)


def test_exact_step_solves_the_ode():
    """Central differences of an exact trajectory match the vector field of eq. 3.2-3.3."""
    h = 1e-5
    z = torch.tensor([[0.3, -1.1], [2.0, 0.5]], dtype=torch.float64)
    omega = torch.tensor([40.0, 3.0], dtype=torch.float64)
    mu = torch.tensor([0.7], dtype=torch.float64)
    ht = torch.tensor(h, dtype=torch.float64)
    fwd, back = hopf_exact_step(z, omega, mu, ht), hopf_exact_step(z, omega, mu, -ht)
    fd = (fwd - back) / (2 * h)
    assert torch.allclose(fd, hopf_vector_field(z, omega, mu), rtol=1e-7, atol=1e-7)


def trajectory_error(integrator, substeps, dt, omega, duration, mu=1.0, z0=(0.4, 0.2)):
    osc = HopfOscillator(1, dt, integrator=integrator, substeps=substeps)
    steps = round(duration / dt)
    z = torch.tensor([[z0]], dtype=torch.float32)
    states = osc.unroll(z, torch.tensor([[omega]]), torch.tensor([[mu]]), steps)[0, :, 0].double().numpy()
    t = np.arange(1, steps + 1) * dt
    truth = analytic(z0[0], z0[1], omega, mu, t)
    return float(np.abs(states - truth).max())


@pytest.mark.parametrize(
    "dt,omega",
    [(0.001, 20 * 2 * math.pi * 12.5),  # 20th harmonic of a 12.5 Hz gait at 1 ms (Table 3.2)
     (0.02, 12 * 2 * math.pi / 0.6)],  # 12th harmonic of the fastest schedule gait at the control step
)
def test_integrator_accuracy_against_analytic(dt, omega):
    """The [choose]: exact step vs RK4 / Euler at one step per dt (the measurement in hopf.py)."""
    exact = trajectory_error("exact", 1, dt, omega, 1.0)
    rk4 = trajectory_error("rk4", 1, dt, omega, 1.0)
    euler10 = trajectory_error("euler", 10, dt, omega, 1.0)
    assert exact < 1e-3  # float32 round-off of the accumulated phase over a second
    assert rk4 > 100 * exact and euler10 > 100 * exact


def test_unroll_equals_repeated_steps_and_initial_state():
    osc = HopfOscillator(4, 0.02)
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3, 4, 2, generator=gen)
    omega0, mu = torch.rand(3, 1, generator=gen) * 10 + 1, torch.rand(3, 1, generator=gen) + 0.1
    parallel = osc.unroll(z, omega0, mu, 25)
    zz = z
    for k in range(25):
        zz = osc.step(zz, omega0, mu)
        assert torch.allclose(parallel[:, k], zz, atol=1e-5)
    init = osc.initial_state(mu)
    assert torch.allclose(init.norm(dim=-1), mu.sqrt().expand(3, 4))
    assert float(init[..., 1].abs().max()) == 0.0
    resolved = osc.resolve(torch.cat([torch.zeros(1, 4, 2), z[1:]]), mu)
    assert torch.equal(resolved[0], init[0]) and torch.equal(resolved[1:], z[1:])


def test_bad_inputs():
    with pytest.raises(ValueError, match="dt"):
        HopfOscillator(3, 0.0)
    with pytest.raises(ValueError, match="dt"):
        HopfOscillator(3, float("nan"))
    with pytest.raises(ValueError, match="integrator"):
        HopfOscillator(3, 0.01, integrator="leapfrog")
    osc = HopfOscillator(3, 0.01)
    z, one = torch.ones(2, 3, 2), torch.ones(2, 1)
    with pytest.raises(ValueError, match="omega0"):
        osc.step(z, -one, one)
    with pytest.raises(ValueError, match="mu"):
        osc.step(z, one, torch.zeros(2, 1))
    with pytest.raises(ValueError, match="mu"):
        osc.step(z, one, torch.full((2, 1), float("nan")))
    with pytest.raises(ValueError, match=r"cpg_state must have shape \[\.\.\., 3, 2\]"):
        osc.step(torch.ones(2, 4, 2), one, one)
    with pytest.raises(ValueError, match="cpg_state contains non-finite"):
        osc.step(torch.full((2, 3, 2), float("nan")), one, one)
