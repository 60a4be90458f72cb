"""Supervised data sets of ideal gaits (SPEC §3): network inputs, CPG targets and joint trajectories.

A data set is a set of gaits. Each gives

- the motion state, the env's ``command`` (2, ``[v_forward, yaw_rate]``, ``meped_rl.envs.command``):
  for the schedule sets of :func:`build_gait_dataset` (straight walks, the Table 3.2 runs) ``[v, 0]``
  with v from eq. 3.12; for the gait library (:func:`library_dataset`) the command each gait *really*
  achieves in MuJoCo, its measured mean forward speed and yaw rate;
- the CPG targets: omega_0 = 2 pi / T (or its FFT estimate, report sec. 3.3.2) and
  mu = (theta_h / theta_ref)^2, **[choose]** so that the limit-cycle radius sqrt(mu) carries the hip
  amplitude in units of ``theta_ref`` (0.25 rad by default: mu from 0.36 to 4 on the default
  schedule, fast enough that the radius settles within about a gait period, rate 2 mu);
- the joint trajectories of the drive function from t = 0 (leg 0 at phase 0), ``[N, L, 8]``, with a
  validity mask when the gaits have different lengths (Table 3.2, ID 4), and the targets one step
  ahead (t = dt .. L dt: what each action of the DNN-CPG aims at).

**[choose] Which library gaits go in** (:func:`select_library_gaits`): the trot family plus ``stand``.
Measured on the simplified model (``gait_library_simplified.json``), the trot's straight speed rises
monotonically with its schedule position, 0.024 -> 0.24 m/s, and its cost of transport is lower than
the walk's at every speed both reach (e.g. 0.051 m/s: trot COT 31, walk 46; 0.098 m/s: walk 31, trot
between 22 and 17); the walk plateaus near 0.02 m/s over a third of its schedule (T 1.0 -> 0.85 s), so
with both families (or the walk alone) one measured command would name several gaits, and the walk
is never the efficient choice. Between stand ``[0, 0]`` and the slowest trot ``[0.024, 0]`` the network
interpolates (amplitude from mu). Gaits that fell, walk backwards (the fast trots steered at ±1) or
turn faster than ``max_yaw_rate`` are left out, and so is every gait past the point where its steering
family folds back: along the schedule, at one steering value, forward speed and |yaw rate| rise
together up to T = 0.46 s (position 0.875); the fastest trot (T = 0.35 s) steered at ±0.25 or ±0.5
turns *less* than the one before it (e.g. steer +0.5: 0.945 -> 0.54 rad/s), landing on commands
near slower gaits of another period, so the command would not determine the gait.

Because the command only carries the speed, a set whose commands repeat for different gaits is
ill-posed for the full DNN-CPG; :func:`build_gait_dataset` refuses it unless told otherwise.
:func:`gait_schedule` gives the one-parameter family the default pre-training uses (Experiment 9):
faster gaits have a shorter period and a larger stride, the way animals speed up.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, fields

import torch
from torch import Tensor

from meped_rl.gaits.drive import as_tensor, drive_function, fundamental_frequency, gait_speed

DEFAULT_THETA_REF = 0.25  # rad of hip amplitude per unit of oscillator radius (mu target, [choose])


@dataclass(frozen=True)
class GaitParams:
    """Gait parameter points, each field ``[N]``: durations in s, amplitudes in rad."""

    t_stance: Tensor
    t_swing: Tensor
    theta_hip: Tensor
    theta_knee: Tensor

    def __post_init__(self) -> None:
        tensors = {f.name: as_tensor(getattr(self, f.name), f.name).reshape(-1) for f in fields(self)}
        sizes = {name: t.numel() for name, t in tensors.items()}
        if len(set(sizes.values())) != 1:
            raise ValueError(f"GaitParams fields must have the same length, got {sizes}")
        for name in ("t_stance", "t_swing"):
            as_tensor(tensors[name], name, positive=True)
        for name, t in tensors.items():
            object.__setattr__(self, name, t)

    def __len__(self) -> int:
        return self.t_stance.numel()

    @property
    def period(self) -> Tensor:
        """T = T_st + T_sw (eq. 3.6)."""
        return self.t_stance + self.t_swing

    @property
    def duty_factor(self) -> Tensor:
        """beta = T_st / T (eq. 3.7)."""
        return self.t_stance / self.period

    def stacked(self) -> Tensor:
        """``[N, 4]``: (T_st, T_sw, theta_h, theta_k) per point."""
        return torch.stack([self.t_stance, self.t_swing, self.theta_hip, self.theta_knee], -1)


def gait_grid(
    t_stance: Sequence[float],
    t_swing: Sequence[float],
    theta_hip: Sequence[float],
    theta_knee: Sequence[float],
) -> GaitParams:
    """Cartesian product of the four parameter lists."""
    rows = list(itertools.product(t_stance, t_swing, theta_hip, theta_knee))
    if not rows:
        raise ValueError("gait_grid needs at least one value for each parameter")
    return GaitParams(*torch.tensor(rows, dtype=torch.get_default_dtype()).unbind(-1))


def gait_schedule(
    s: Sequence[float] | Tensor,
    period: tuple[float, float] = (1.6, 0.6),
    duty_factor: float | tuple[float, float] = 0.75,
    theta_hip: tuple[float, float] = (0.15, 0.5),
    theta_knee: tuple[float, float] = (0.3, 0.6),
) -> GaitParams:
    """Gaits along a speed schedule: every parameter linear in ``s`` in [0, 1] (slowest to fastest).

    ``duty_factor`` is one beta for the whole schedule or a (slowest, fastest) pair like the others.

    Defaults, **[choose]** for the SG90-driven MePed at the env's 0.02 s control period: T from 1.6 s
    to 0.6 s (30–80 control steps a cycle; at T = 0.6 s a 0.5 rad hip swing takes 0.15 s, about
    two thirds of the SG90's 10.5 rad/s no-load speed), beta = 0.75 (the report's walk, three feet
    down), theta_h from 0.15 to 0.5 rad and theta_k from 0.3 to 0.6 rad (both inside the actuator
    ranges, hips +-0.785, knees -0.52..1.05 rad). Speed (eq. 3.12, L_T = 62 mm) rises monotonically
    from 12 mm/s to 103 mm/s, so the command determines the gait. At beta = 0.75 the peak hip speed
    pi theta_h / T_sw is 2 pi v / L_T whatever T is, so faster gaits need a longer swing: the
    pre-training recipe (``recipes/configs/pretrain.yaml``) lowers beta to 0.70 at the fast end and
    reaches 0.12 m/s at 10.2 rad/s.
    """
    s = as_tensor(s, "s").reshape(-1)
    if bool(((s < 0) | (s > 1)).any()):
        raise ValueError(f"schedule positions s must lie in [0, 1], got {s.tolist()}")
    betas = (duty_factor, duty_factor) if isinstance(duty_factor, int | float) else tuple(duty_factor)
    if len(betas) != 2 or not all(0.0 < b < 1.0 for b in betas):
        raise ValueError(f"duty_factor must be a number or a (slowest, fastest) pair in (0, 1), got {duty_factor}")
    if min(period) <= 0:
        raise ValueError(f"period must be > 0, got {period}")

    def lerp(bounds: tuple[float, float]) -> Tensor:
        return bounds[0] + s * (bounds[1] - bounds[0])

    t, beta = lerp(period), lerp(betas)
    return GaitParams(beta * t, (1.0 - beta) * t, lerp(theta_hip), lerp(theta_knee))


def schedule_positions(num: int, held_out: bool = False) -> Tensor:
    """``num`` evenly spaced training positions on [0, 1], or the ``num - 1`` midpoints between them."""
    if num < 2:
        raise ValueError(f"num must be >= 2, got {num}")
    grid = torch.linspace(0.0, 1.0, num, dtype=torch.get_default_dtype())
    return 0.5 * (grid[1:] + grid[:-1]) if held_out else grid


def mu_target(theta_hip: Tensor, theta_ref: float = DEFAULT_THETA_REF) -> Tensor:
    """CPG amplitude target mu = (theta_h / theta_ref)^2 (see the module docstring, [choose])."""
    theta_ref = float(as_tensor(theta_ref, "theta_ref", positive=True))
    return (theta_hip / theta_ref) ** 2


@dataclass(frozen=True)
class GaitDataset:
    """Ideal-gait supervision, ``N`` gaits of up to ``L`` control steps of ``dt`` seconds.

    Attributes:
        params: the gait points.
        command: ``[N, 4]`` heading unit vector (2) + desired velocity (2), body frame, m/s.
        omega0: ``[N]`` CPG fundamental frequency target (rad/s).
        mu: ``[N]`` CPG amplitude target.
        trajectories: ``[N, L, 8]`` ideal joint angles (rad) at t = 0, dt, ..., actuator order.
        mask: ``[N, L]`` True where a step belongs to the gait's window.
        dt: step (s).
        targets: ``[N, L, 8]`` the joint angles one step ahead, at t = dt, ..., L dt.
        names: one name per gait (the library's), or empty.
    """

    params: GaitParams
    command: Tensor
    omega0: Tensor
    mu: Tensor
    trajectories: Tensor
    mask: Tensor
    dt: float
    targets: Tensor
    names: tuple[str, ...] = ()

    def __len__(self) -> int:
        return len(self.params)

    @property
    def steps(self) -> int:
        """L, the (padded) window length."""
        return self.trajectories.shape[1]


def build_gait_dataset(
    params: GaitParams,
    dt: float,
    steps: int | Sequence[int],
    *,
    omega_source: str = "analytic",
    theta_ref: float = DEFAULT_THETA_REF,
    thigh_length: float | None = None,
    require_unique_commands: bool = True,
) -> GaitDataset:
    """Build the supervised set for ``params`` sampled every ``dt`` seconds.

    Args:
        params: gait points.
        dt: sampling step (s): 0.001 for the Table 3.2 runs, the env's 0.02 s control period for the
            full DNN-CPG.
        steps: window length, one int for all gaits or one per gait (shorter ones are masked).
        omega_source: ``"analytic"`` (2 pi / T) or ``"fft"`` (the report's FFT of the FR hip
            trajectory, :func:`fundamental_frequency`, over the gait's window).
        theta_ref: scale of the mu target (:func:`mu_target`).
        thigh_length: L_T (m) for eq. 3.12; default: the MJCF's.
        require_unique_commands: raise if two different gaits get the same command (the network
            could not tell them apart).
    """
    dt = float(as_tensor(dt, "dt", positive=True))
    n = len(params)
    lengths = torch.as_tensor([steps] * n if isinstance(steps, int) else list(steps), dtype=torch.long)
    if lengths.numel() != n:
        raise ValueError(f"steps must be one int or one per gait ({n}), got {len(lengths)}")
    if bool((lengths < 2).any()):
        raise ValueError(f"steps must be >= 2, got {lengths.tolist()}")
    if omega_source not in ("analytic", "fft"):
        raise ValueError(f"omega_source must be 'analytic' or 'fft', got {omega_source!r}")
    length = int(lengths.max())
    time = torch.arange(length, dtype=torch.get_default_dtype()) * dt
    mask = torch.arange(length)[None, :] < lengths[:, None]
    traj, targets = (torch.where(mask[..., None], drive_function(t, params.t_stance, params.t_swing, params.theta_hip,
                                                                 params.theta_knee), 0.0)
                     for t in (time, time + dt))
    if omega_source == "analytic":
        omega0 = 2.0 * math.pi / params.period
    else:
        omega0 = torch.stack([fundamental_frequency(traj[i, : lengths[i], 0], dt) for i in range(n)])
    speed = gait_speed(params.t_stance, params.t_swing, params.theta_hip, thigh_length)
    command = torch.stack([speed, torch.zeros_like(speed)], dim=-1)
    if require_unique_commands:
        check_unique_commands(command, params)
    return GaitDataset(params, command, omega0, mu_target(params.theta_hip, theta_ref), traj, mask, dt, targets)


def check_unique_commands(command: Tensor, params: GaitParams, tol: float = 1e-6) -> None:
    """Raise ``ValueError`` if two different gait points share a command (an ill-posed data set)."""
    same_cmd = torch.cdist(command, command) <= tol
    same_gait = torch.cdist(params.stacked(), params.stacked()) <= tol
    clash = (same_cmd & ~same_gait).nonzero()
    if clash.numel():
        i, j = clash[0].tolist()
        raise ValueError(
            f"gaits {i} and {j} ({params.stacked()[i].tolist()} vs {params.stacked()[j].tolist()}) have "
            f"the same command {command[i].tolist()}: the motion state cannot determine the gait. Use a "
            "schedule (gait_schedule) or pass require_unique_commands=False"
        )


# ------------------------------------------------------------------------------------------------
# The measured gait library (meped_rl.gaits.library)
# ------------------------------------------------------------------------------------------------
#: Command scales (m/s, rad/s) of :func:`check_command_separation`: the actor's input scales.
COMMAND_SCALE = (0.1, 0.5)


#: Slack of the fold-back test (m/s, rad/s): measurement noise of forward speed and yaw rate.
MONOTONE_SLACK = (0.01, 0.02)


def _monotone(family: list) -> list:
    """The gaits of one (pattern, steer) family, by schedule position, up to the first whose forward speed
    or |yaw rate| falls below the previous one's (beyond :data:`MONOTONE_SLACK`)."""
    kept = []
    for m in sorted(family, key=lambda m: m.gait.position):
        if kept and (m.forward_speed < kept[-1].forward_speed - MONOTONE_SLACK[0]
                     or abs(m.yaw_rate) < abs(kept[-1].yaw_rate) - MONOTONE_SLACK[1]):
            break
        kept.append(m)
    return kept


def select_library_gaits(measurements: Sequence, patterns: Sequence[str] = ("trot", "stand"),
                         min_forward_speed: float = -0.01, max_yaw_rate: float = 1.0,
                         exclude_positions: Sequence[float] = ()) -> list:
    """The ``GaitMeasurement`` s of ``patterns`` that never fell, do not walk backwards (forward speed at
    least ``min_forward_speed``, m/s), turn at most ``max_yaw_rate`` (rad/s), lie before their steering
    family folds back (:func:`_monotone`), and whose schedule position is not in ``exclude_positions``
    (see the module docstring for the choice)."""
    unknown = set(patterns) - {"walk", "trot", "stand"}
    if unknown:
        raise ValueError(f"unknown gait patterns {sorted(unknown)}; valid: stand, trot, walk")
    families: dict = {}
    for m in measurements:
        if m.gait.pattern in patterns and m.falls == 0:
            families.setdefault((m.gait.pattern, m.gait.steer), []).append(m)
    monotone = {id(m) for family in families.values() for m in _monotone(family)}
    kept = [m for m in measurements
            if id(m) in monotone and m.forward_speed >= min_forward_speed and abs(m.yaw_rate) <= max_yaw_rate
            and not any(abs(m.gait.position - p) < 1e-9 for p in exclude_positions if m.gait.pattern != "stand")]
    if not kept:
        raise ValueError(f"no gait of the library passes the selection (patterns {list(patterns)})")
    return kept


def check_command_separation(command: Tensor, names: Sequence[str], min_distance: float = 0.01) -> None:
    """Raise ``ValueError`` if two gaits' commands ``[N, 2]`` lie closer than ``min_distance`` in units of
    :data:`COMMAND_SCALE` (the network could not tell them apart: the command must determine the gait)."""
    scaled = command / torch.tensor(COMMAND_SCALE, dtype=command.dtype)
    dist = torch.cdist(scaled, scaled) + torch.eye(len(command), dtype=command.dtype) * 1e9
    i, j = divmod(int(dist.argmin()), len(command))
    if float(dist[i, j]) < min_distance:
        raise ValueError(f"gaits {names[i]} and {names[j]} have nearly the same measured command "
                         f"({command[i].tolist()} vs {command[j].tolist()}): the command cannot determine the gait")


def library_dataset(measurements: Sequence, dt: float, steps: int, theta_ref: float = DEFAULT_THETA_REF,
                    mu_floor: float = 0.2) -> GaitDataset:
    """The supervised set of library gaits (``meped_rl.gaits.library.GaitMeasurement`` s): each gait's drive
    function (phase pattern and steering included, ``Gait.joint_targets``) over ``steps`` steps of ``dt``,
    paired with the command it achieves in MuJoCo, ``[forward_speed, yaw_rate]``.

    omega_0 = 2 pi / T; mu = (theta_h / theta_ref)^2 (:func:`mu_target`) floored at ``mu_floor``. A gait
    without amplitude (``stand``) has no rhythm of its own: **[choose]** its omega_0 target is the slowest
    other gait's, so that the encoder's omega_0 stays smooth around the command [0, 0] (its neighbours
    are the slowest trots), and its mu target is the floor, which keeps it inside the encoder's bounded
    mu range (the complex MLP, which reads the command, holds the joints still)."""
    dt = float(as_tensor(dt, "dt", positive=True))
    if steps < 2:
        raise ValueError(f"steps must be >= 2, got {steps}")
    gaits = [m.gait for m in measurements]
    names = tuple(g.name for g in gaits)
    command = torch.tensor([[m.forward_speed, m.yaw_rate] for m in measurements], dtype=torch.float64)
    check_command_separation(command, names)
    rows = [g.parameters() for g in gaits]
    params = GaitParams(*(torch.tensor([r[k] for r in rows], dtype=torch.float64)
                          for k in ("t_stance", "t_swing", "theta_hip", "theta_knee")))
    time = torch.arange(steps + 1, dtype=torch.float64) * dt
    angles = torch.stack([g.joint_targets(time) for g in gaits]).to(torch.get_default_dtype())
    omega0 = 2.0 * math.pi / params.period
    still = params.theta_hip == 0.0
    if bool(still.any()) and not bool(still.all()):
        omega0 = torch.where(still, omega0[~still].min(), omega0)
    mu = mu_target(params.theta_hip, theta_ref).clamp_min(mu_floor)
    mask = torch.ones(len(gaits), steps, dtype=torch.bool)
    return GaitDataset(params, command.to(torch.get_default_dtype()), omega0, mu, angles[:, :-1], mask, dt,
                       angles[:, 1:], names)
