"""Gait analysis from foot contacts and energy: duty factor, phase pattern, gait class, transition speed,
footfall diagrams and cost-of-transport curves (SPEC §3 gaits, §5 cost of transport).

From a rollout's ``foot_contact [..., T, 4]`` (legs FR, BR, FL, BL; the touch sensors, 1 = down):

- **duty factor** beta: the fraction of the steps a foot is down, per leg and averaged over the legs
  (the drive function's t_stance / T, SPEC §3);
- **phase pattern**: the gait frequency is the peak of the contact signals' summed power spectrum (DC
  left out); each leg's phase is the argument of its contact signal's Fourier coefficient at that
  frequency, and leg i's offset is how far (fraction of a period, in [0, 1)) it lags leg 0 (FR) -- the
  convention of ``meped_rl.gaits.drive.PHASE_PATTERNS`` (walk 0, 1/4, 1/2, 3/4; trot 0, 1/2, 1/2, 0);
- **gait class**: ``stand`` when the feet barely lift (every leg down at least :data:`STAND_DUTY` of the
  time), otherwise the pattern of ``PHASE_PATTERNS`` nearest in circular distance (mean over the legs
  of the shortest distance on the unit circle of offsets), ``other`` when none is within
  :data:`MATCH_TOLERANCE` of a period;
- **transition speed**: the midpoint between adjacent commanded speeds where the class changes between
  walk and trot (``stand`` and ``other`` points left out).

COT curves: the gait library's walk-only and trot-only gaits (straight, no falls) give (measured speed,
COT) per schedule position (``meped_rl.gaits.library``: mean servo power / (m g max(|v|, 0.01 m/s)));
the closed-loop figures come from ``meped_rl.training.evaluation`` (episode energy / (m g max(d, 0.02
m/s x t))), the same quantity above 0.02 m/s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from meped_rl.assets import LEGS
from meped_rl.gaits.drive import PHASE_PATTERNS
from meped_rl.training.plotting import pyplot, save_figure

STAND_DUTY = 0.97  # every foot down for at least this fraction of the steps: standing (or shuffling)
MATCH_TOLERANCE = 0.1  # fraction of a period: farther than this from every pattern is "other"


def _check_contact(contact: np.ndarray) -> np.ndarray:
    contact = np.asarray(contact)
    if contact.ndim < 2 or contact.shape[-1] != len(LEGS) or contact.shape[-2] < 2:
        raise ValueError(f"foot contacts must have shape [..., T >= 2, {len(LEGS)}] (legs {', '.join(LEGS)}), "
                         f"got {contact.shape}")
    return contact.astype(np.float64) > 0.5


def duty_factors(contact: np.ndarray) -> np.ndarray:
    """Fraction of the steps each foot is down: ``[..., 4]`` of ``contact [..., T, 4]``."""
    return _check_contact(contact).mean(axis=-2)


def gait_frequency(contact: np.ndarray, dt: float) -> np.ndarray:
    """Gait frequency (Hz) ``[...]``: the peak of the summed power spectrum of the legs' contact signals
    ``[..., T, 4]`` sampled every ``dt`` s (0 where no foot's contact changes)."""
    down = _check_contact(contact)
    signal = down - down.mean(axis=-2, keepdims=True)
    power = (np.abs(np.fft.rfft(signal, axis=-2)) ** 2).sum(axis=-1)  # [..., F]
    power[..., 0] = 0.0
    freqs = np.fft.rfftfreq(down.shape[-2], dt)
    peak = power.argmax(axis=-1)
    return np.where(power.max(axis=-1) > 0.0, freqs[peak], 0.0)


def phase_offsets(contact: np.ndarray, dt: float) -> np.ndarray:
    """How far each leg lags leg 0 (FR), fractions of a gait period in [0, 1): ``[..., 4]`` of
    ``contact [..., T, 4]`` (NaN where the gait frequency is 0). See the module docstring."""
    down = _check_contact(contact)
    freq = gait_frequency(down, dt)
    t = np.arange(down.shape[-2]) * dt
    signal = down - down.mean(axis=-2, keepdims=True)
    basis = np.exp(-2j * np.pi * freq[..., None] * t)  # [..., T]
    coeff = (signal * basis[..., None]).sum(axis=-2)  # [..., 4]
    angle = np.angle(coeff)
    lag = np.remainder((angle[..., :1] - angle) / (2 * np.pi), 1.0)
    return np.where((freq > 0.0)[..., None], lag, np.nan)


def circular_distance(a: np.ndarray, b: Sequence[float] | np.ndarray) -> np.ndarray:
    """Mean over the last axis of the shortest distance between phase fractions on the unit circle."""
    d = np.abs(np.remainder(np.asarray(a) - np.asarray(b) + 0.5, 1.0) - 0.5)
    return d.mean(axis=-1)


def classify_gait(offsets: np.ndarray, duty: np.ndarray) -> list[str]:
    """Gait class of each of ``offsets [N, 4]`` and ``duty [N, 4]`` (module docstring): ``stand``, a name
    of ``PHASE_PATTERNS`` or ``other``."""
    offsets, duty = np.atleast_2d(offsets), np.atleast_2d(duty)
    names = list(PHASE_PATTERNS)
    out = []
    for off, beta in zip(offsets, duty, strict=True):
        if np.all(beta >= STAND_DUTY) or not np.all(np.isfinite(off)):
            out.append("stand")
            continue
        dist = [float(circular_distance(off, PHASE_PATTERNS[n])) for n in names]
        best = int(np.argmin(dist))
        out.append(names[best] if dist[best] <= MATCH_TOLERANCE else "other")
    return out


def transition_speed(speeds: Sequence[float], classes: Sequence[str]) -> float | None:
    """The commanded speed of the first change between walk and trot along ``speeds`` (sorted ascending):
    the midpoint of the two speeds around it; None if there is none. ``stand`` and ``other`` points are
    left out (a phase pattern drifting off the trot is no gait transition)."""
    order = np.argsort(speeds)
    gaits = [(float(speeds[i]), classes[i]) for i in order if classes[i] in ("walk", "trot")]
    for (v0, k0), (v1, k1) in zip(gaits[:-1], gaits[1:], strict=True):
        if k0 != k1:
            return 0.5 * (v0 + v1)
    return None


def library_cot_curves(variant: str = "simplified") -> dict[str, list[dict[str, float]]]:
    """The measured library's straight (steer 0), fall-free walk and trot gaits: per pattern, rows of
    ``position``, ``forward_speed`` (m/s) and ``cot``, slowest schedule position first."""
    from meped_rl.gaits.library import load_gait_library

    rows, _ = load_gait_library(variant)
    curves: dict[str, list[dict[str, float]]] = {}
    for pattern in ("walk", "trot"):
        picked = sorted((m for m in rows if m.gait.pattern == pattern and m.gait.steer == 0.0 and m.falls == 0),
                        key=lambda m: m.gait.position)
        curves[pattern] = [{"position": m.gait.position, "forward_speed": m.forward_speed, "cot": m.cot}
                           for m in picked]
    return curves


def cot_at_speed(curve: Sequence[dict[str, float]], speed: float) -> float:
    """COT of a library curve at ``speed`` (linear in speed between its gaits, sorted by speed); NaN
    outside the speeds it reaches."""
    pts = sorted((r["forward_speed"], r["cot"]) for r in curve)
    v = np.array([p[0] for p in pts])
    c = np.array([p[1] for p in pts])
    if len(v) == 0 or not v[0] <= speed <= v[-1]:
        return math.nan
    return float(np.interp(speed, v, c))


# ------------------------------------------------------------------------------------------------
# Plots
# ------------------------------------------------------------------------------------------------
def plot_footfall(contact: np.ndarray, dt: float, path: str | Path, title: str,
                  command: np.ndarray | None = None) -> Path:
    """Footfall diagram of one robot: a bar per leg where its foot is down (``contact [T, 4]``), with the
    commanded forward speed (``command [T, 2]``) under it if given."""
    plt = pyplot()
    down = _check_contact(contact)
    t = np.arange(down.shape[0]) * dt
    rows = 2 if command is not None else 1
    fig, axes = plt.subplots(rows, 1, figsize=(9, 2.6 + 1.4 * (rows - 1)), sharex=True, squeeze=False,
                             gridspec_kw={"height_ratios": [2, 1][:rows]})
    ax = axes[0, 0]
    for leg in range(down.shape[1]):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], down[:, leg].astype(int), [0]])))
        spans = [(t[a], (b - a) * dt) for a, b in zip(edges[::2], edges[1::2], strict=True)]
        ax.broken_barh(spans, (leg - 0.4, 0.8), color=f"C{leg}")
    ax.set_yticks(range(len(LEGS)), LEGS)
    ax.invert_yaxis()
    ax.set_title(f"{title}: footfalls (bars: foot down)")
    ax.grid(alpha=0.3, axis="x")
    if command is not None:
        axes[1, 0].plot(t, np.asarray(command)[:, 0], "k-")
        axes[1, 0].set_ylabel("v command (m/s)")
        axes[1, 0].grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    return save_figure(fig, path)


def plot_cot_curves(library: dict[str, list[dict[str, float]]],
                    closed_loop: dict[str, Sequence[tuple[float, float]]], path: str | Path, title: str) -> Path:
    """COT against forward speed: the library's walk-only and trot-only curves (open loop) and each
    ``closed_loop`` name's (achieved speed, COT) points."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, (pattern, rows) in enumerate(library.items()):
        rows = sorted(rows, key=lambda r: r["forward_speed"])  # the walk's speed is not monotonic in position
        ax.plot([r["forward_speed"] for r in rows], [r["cot"] for r in rows], f"C{k}o-",
                label=f"{pattern} only (library, open loop)")
    for k, (name, pts) in enumerate(closed_loop.items()):
        pts = sorted(pts)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], f"C{k + 2}s--", label=f"{name} (closed loop)")
    ax.set_xlabel("forward speed (m/s)")
    ax.set_ylabel("COT (servo energy / m g d)")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return save_figure(fig, path)


def plot_gait_vs_speed(speeds: Sequence[float], duty: np.ndarray, offsets: np.ndarray, path: str | Path,
                       title: str, transition: float | None = None) -> Path:
    """Mean duty factor and each leg's phase offset (``duty [N]``, ``offsets [N, 4]``) against the commanded
    speed, the walk / trot templates dotted and the transition speed as a vertical line."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    axes[0].plot(speeds, duty, "k.-")
    axes[0].axhline(0.75, color="C0", ls=":", label="walk beta 0.75")
    axes[0].axhline(0.5, color="C1", ls=":", label="trot beta 0.5")
    axes[0].set_ylabel("duty factor")
    axes[0].legend(fontsize=8)
    for leg in range(1, len(LEGS)):
        axes[1].plot(speeds, np.asarray(offsets)[:, leg], f"C{leg}o-", label=f"{LEGS[leg]} lag behind FR")
    axes[1].set_ylabel("phase offset (period)")
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].legend(fontsize=8)
    axes[1].set_xlabel("commanded forward speed (m/s)")
    for ax in axes:
        ax.grid(alpha=0.3)
        if transition is not None:
            ax.axvline(transition, color="r", lw=1)
    fig.suptitle(title)
    return save_figure(fig, path)
