"""Put a MePed pose together: close the kinematic loops and stand the robot on the ground.

The simplified model's ankles follow ``ankle = -0.01 knee`` (SPEC §1; the coefficient is read from the
MJCF's joint equality); the four-bar model's passive
``coupler`` and ``shin`` joints are solved from the knee servo angle by Gauss-Newton on MuJoCo's own
``connect`` residual (the anchor points of both bodies, their Jacobians from ``mj_jac``), so the initial
state satisfies the equality constraints exactly instead of being snapped together by the solver in the
first steps.
"""

from __future__ import annotations

from collections.abc import Callable

import mujoco
import numpy as np

from meped_rl.assets import LEGS, ankle_ratio

FOOT_CLEARANCE = 0.001  # m between the lowest foot and the ground when an episode starts


class LoopCloser:
    """Closes the kinematic loops of one compiled model (indices computed once)."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        names = {model.equality(i).name for i in range(model.neq)}
        self.fourbar = all(f"{leg}_fourbar" in names for leg in LEGS)
        if self.fourbar:
            self.eq_ids = np.array([model.equality(f"{leg}_fourbar").id for leg in LEGS])
            passive = [model.joint(f"{leg}_{j}").id for leg in LEGS for j in ("coupler", "shin")]
            self.passive_qpos = model.jnt_qposadr[passive]
            self.passive_dof = model.jnt_dofadr[passive]
        else:
            self.ankle_qpos = model.jnt_qposadr[[model.joint(f"{leg}_ankle").id for leg in LEGS]]
            self.knee_qpos = model.jnt_qposadr[[model.joint(f"{leg}_knee").id for leg in LEGS]]
            self.ankle_ratio = ankle_ratio(model)

    def _anchors(self, data: mujoco.MjData, eq: int) -> tuple[int, int, np.ndarray, np.ndarray]:
        m = self.model
        b1, b2 = m.eq_obj1id[eq], m.eq_obj2id[eq]
        p1 = data.xpos[b1] + data.xmat[b1].reshape(3, 3) @ m.eq_data[eq, 0:3]
        p2 = data.xpos[b2] + data.xmat[b2].reshape(3, 3) @ m.eq_data[eq, 3:6]
        return b1, b2, p1, p2

    def residual(self, data: mujoco.MjData) -> np.ndarray:
        """Loop error [4] at ``data.qpos``: distance (m) between the two anchors of each leg's
        ``connect``, or the ankle coupling error (rad) of the simplified model. Runs ``mj_kinematics``."""
        if not self.fourbar:
            return np.abs(data.qpos[self.ankle_qpos] - self.ankle_ratio * data.qpos[self.knee_qpos])
        mujoco.mj_kinematics(self.model, data)
        return np.array([np.linalg.norm(np.subtract(*self._anchors(data, eq)[2:])) for eq in self.eq_ids])

    def close(self, data: mujoco.MjData, tol: float = 1e-10, max_iter: int = 20) -> None:
        """Set the passive joints in ``data.qpos`` so that every loop constraint holds."""
        if not self.fourbar:
            data.qpos[self.ankle_qpos] = self.ankle_ratio * data.qpos[self.knee_qpos]
            return
        m = self.model
        jac1, jac2 = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        for _ in range(max_iter):
            mujoco.mj_kinematics(m, data)
            mujoco.mj_comPos(m, data)  # mj_jac reads cdof and subtree_com
            residuals, jacobians = [], []
            for eq in self.eq_ids:
                b1, b2, p1, p2 = self._anchors(data, eq)
                mujoco.mj_jac(m, data, jac1, None, p1, b1)
                mujoco.mj_jac(m, data, jac2, None, p2, b2)
                residuals.append(p1 - p2)
                jacobians.append((jac1 - jac2)[:, self.passive_dof])
            r = np.concatenate(residuals)
            if np.max(np.abs(r)) < tol:
                break
            step, *_ = np.linalg.lstsq(np.concatenate(jacobians), -r, rcond=None)
            data.qpos[self.passive_qpos] += step
        mujoco.mj_kinematics(m, data)


def place_on_ground(model: mujoco.MjModel, data: mujoco.MjData, foot_sites: np.ndarray, foot_radius: float,
                    ground_height: Callable[[np.ndarray], np.ndarray]) -> None:
    """Shift the free base vertically so the foot closest to the ground under it rests
    ``FOOT_CLEARANCE`` above it. ``ground_height`` maps ``[k, 2]`` positions to ``[k]`` heights."""
    mujoco.mj_kinematics(model, data)
    feet = data.site_xpos[foot_sites]
    clearance = feet[:, 2] - foot_radius - ground_height(feet[:, :2])
    data.qpos[2] += FOOT_CLEARANCE - clearance.min()
    mujoco.mj_kinematics(model, data)
