"""Support-line geometry of the MePed (SPEC §4, report sec. 4.2.2): which feet form the support line.

The support line AB joins a rear foot A and a front foot B of one diagonal (legs ``LEGS`` = FR, BR, FL,
BL = 0..3):

- diagonal 0: A = BL (3), B = FR (0);
- diagonal 1: A = BR (1), B = FL (2).

**[choose] the support line with three or four feet down.** The report's walk (β = 0.75, legs a quarter
period apart) has three feet down most of the time, so exactly one diagonal has both feet in stance and
it is the support line. With four feet down both diagonals qualify, and the line *keeps the diagonal it
had* (hysteresis): the line changes only when its own diagonal loses a foot while the other diagonal
has both feet down. This never switches back and forth within one double-support phase, needs no
prediction of the future contacts, and at the switch the old diagonal is the one that is about to
swing, which is the "diagonal whose feet stay longest" rule of SPEC §4 for a walk or a trot. With fewer
than two diagonal feet down (a single foot, an ipsilateral pair, the robot airborne or on its back)
there is no support line: the last diagonal is kept, its feet's current positions are used, and the
state is flagged ``supported = False``.

The next support line is the other diagonal: predicted from the actor's lookahead through forward
kinematics (:func:`predict_foot_positions`), or, as the fallback, at its feet's current positions.
"""

from __future__ import annotations

import torch

from meped_rl.checks import check_last_dims
from meped_rl.kinematics.chain import MePedKinematics

# (rear foot A, front foot B) of each diagonal, leg indices in LEGS order
SUPPORT_DIAGONALS: tuple[tuple[int, int], tuple[int, int]] = ((3, 0), (1, 2))
_DIAG = torch.tensor(SUPPORT_DIAGONALS)


def select_support_diagonal(
    foot_contact: torch.Tensor, current: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """New support diagonal ``[...]`` (long, 0 or 1) and whether it has both feet down ``[...]`` (bool).

    ``foot_contact [..., 4]`` (any dtype, > 0.5 means down, ``LEGS`` order); ``current [...]`` the
    diagonal in use. Hysteresis rule of the module docstring.
    """
    check_last_dims("foot_contact", foot_contact, 4)
    down = foot_contact > 0.5
    full = down[..., _DIAG[:, 0]] & down[..., _DIAG[:, 1]]  # [..., 2]
    current = current.long()
    keep = torch.gather(full, -1, current.unsqueeze(-1)).squeeze(-1)
    other_full = torch.gather(full, -1, (1 - current).unsqueeze(-1)).squeeze(-1)
    new = torch.where(keep | ~other_full, current, 1 - current)
    return new, keep | other_full


def diagonal_feet(foot_pos: torch.Tensor, diagonal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rear foot A and front foot B ``[..., 3]`` of ``diagonal [...]`` from ``foot_pos [..., 4, 3]``."""
    check_last_dims("foot_pos", foot_pos, 4, 3)
    legs = _DIAG.to(foot_pos.device)[diagonal.long()]  # [..., 2]
    idx = legs.unsqueeze(-1).expand(*legs.shape, 3)
    ab = torch.gather(foot_pos, -2, idx)
    return ab[..., 0, :], ab[..., 1, :]


def predict_foot_positions(
    lookahead: torch.Tensor,
    base_pos: torch.Tensor,
    base_quat: torch.Tensor,
    base_vel: torch.Tensor,
    dt: float | torch.Tensor,
    kinematics: MePedKinematics,
) -> torch.Tensor:
    """The feet ``[..., 4, 3]`` at the end of the actor's lookahead (SPEC §4, eq. 4.8–4.17: A_L, B_L).

    ``lookahead [..., H, 8]`` are the joint targets of the next H control steps (``("cpg", "lookahead")``);
    the feet are where forward kinematics (``kinematics``, :class:`meped_rl.kinematics.MePedKinematics`,
    differentiable) puts them for the last row, with the base moved on at its velocity
    ``base_vel [..., 3]`` and its orientation held (the prediction the report describes: "forward
    kinematics and prediction from the DNN-CPG"). The next support line is the other diagonal's two
    feet of these (:func:`diagonal_feet`).

    Timing convention: the lookahead is written by the actor at time t, and row k is the target applied
    from t + k·dt to t + (k+1)·dt (row 0 is the action of the step t → t + dt), so the last row H−1 is
    reached at t + H·dt. ``base_pos``, ``base_quat`` and ``base_vel`` are those of the step's next state,
    at t + dt, so the base is moved on by (H − 1)·dt (not at all for H = 1).
    """
    if not torch.is_tensor(lookahead) or lookahead.ndim < 2 or lookahead.shape[-1] != 8 or lookahead.shape[-2] < 1:
        got = tuple(lookahead.shape) if torch.is_tensor(lookahead) else type(lookahead).__name__
        raise ValueError(f"lookahead must have shape [..., H, 8] with H >= 1, got {got}")
    horizon = lookahead.shape[-2]
    dtype = kinematics.dtype
    pos = base_pos.to(dtype) + base_vel.to(dtype) * ((horizon - 1) * dt)  # row H-1 reached at t + H dt
    return kinematics.foot_positions(lookahead[..., -1, :].to(dtype), pos, base_quat.to(dtype))
