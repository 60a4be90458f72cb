"""Batched, differentiable forward kinematics of the MePed from its MJCF (pytorch-kinematics).

The chain is built from the robot's own MJCF (``model_path(variant, scene=False)``), rooted at body
``base``: pytorch-kinematics does not support the free joint, so the base pose (``base_pos``,
``base_quat`` w-first body→world, the env's physics keys) is applied here. The 8 actuated angles
(``ACTUATOR_NAMES`` order) are expanded to every hinge of the tree from the model itself:

- ``simplified``: the ankle follows the knee through the joint equality ``<leg>_ankle_coupling``
  (its polynomial coefficients are read from the compiled model: θ_ankle = −0.01 θ_knee);
- ``meped``: the passive coupler and shin hinges of the four-bar come from
  :func:`meped_rl.kinematics.fourbar.passive_joint_angles` (geometry read from the same model).

Masses and centres of mass are not in the chain: they come from ``MjModel.body_mass`` / ``body_ipos``.
"""

from __future__ import annotations

import functools

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch
from pytorch_kinematics import mjcf as _pk_mjcf
from pytorch_kinematics.transforms import quaternion_to_matrix

from meped_rl.assets import ACTUATOR_NAMES, FOOT_SITES, LEGS, ankle_ratio, check_variant, load_model, model_path
from meped_rl.checks import check_finite, check_last_dims
from meped_rl.kinematics.fourbar import fourbar_geometry, passive_joint_angles

# pytorch-kinematics 0.10.0 keys its MuJoCo joint-type map by ``mjtJoint`` enum members, but looks it up
# with ``MjModel.joint(i).type[0]`` (a numpy int32); with mujoco >= 3.x enums no longer hash like ints,
# so every hinge raises ``KeyError``. Re-key the map by ``int`` once. ``UPSTREAM_JOINT_TYPE_MAP`` keeps
# the map as shipped so that tests/test_kinematics.py notices when upstream fixes it (then drop this).
UPSTREAM_JOINT_TYPE_MAP = dict(_pk_mjcf.JOINT_TYPE_MAP)
_pk_mjcf.JOINT_TYPE_MAP = {int(k): v for k, v in UPSTREAM_JOINT_TYPE_MAP.items()}


class MePedKinematics:
    """Forward kinematics of one MePed variant: foot sites, body frames and the whole-body CoM.

    All methods take ``joint_pos [..., 8]`` (actuated angles, ``ACTUATOR_NAMES`` order) with any leading
    shape, and optionally ``base_pos [..., 3]`` and ``base_quat [..., 4]`` (w-first, body→world) with the
    same leading shape; without a base pose the results are in the base frame. Everything is
    differentiable with respect to the angles and the pose.
    """

    def __init__(self, variant: str = "simplified", dtype: torch.dtype = torch.float32, device: str = "cpu"):
        self.variant = check_variant(variant)
        self.dtype, self.device = dtype, torch.device(device)
        model = load_model(variant, scene=False)
        if model.jnt_pos[model.jnt_type == mujoco.mjtJoint.mjJNT_HINGE].any():
            # pytorch-kinematics rotates a hinge about its body origin; MuJoCo about the joint anchor.
            raise ValueError(f"{variant}: hinges with a non-zero joint pos are not supported by the FK chain")
        self.chain = pk.build_chain_from_mjcf(model_path(variant, scene=False).read_text(), body="base")
        self.chain = self.chain.to(dtype=dtype, device=self.device)
        self.joint_names: list[str] = self.chain.get_joint_parameter_names()
        index = {name: i for i, name in enumerate(self.joint_names)}
        act_joints = [model.joint(model.actuator(a).trnid[0]).name for a in ACTUATOR_NAMES]
        self._act_index = torch.tensor([index[j] for j in act_joints], device=self.device)
        self._knee_cols = torch.tensor([2 * i + 1 for i in range(len(LEGS))], device=self.device)
        if variant == "simplified":
            self._ankle_index = torch.tensor([index[f"{leg}_ankle"] for leg in LEGS], device=self.device)
            self._ankle_ratio = ankle_ratio(model)
        else:
            self._fourbar = fourbar_geometry(variant)
            self._coupler_index = torch.tensor([index[f"{leg}_coupler"] for leg in LEGS], device=self.device)
            self._shin_index = torch.tensor([index[f"{leg}_shin"] for leg in LEGS], device=self.device)
        # the chain's root carries the base body's default pose in the world: undo it
        zero = torch.zeros(1, len(self.joint_names), dtype=dtype, device=self.device)
        root = self.chain.get_frame_indices("base")
        self._root_inv = torch.linalg.inv(self.chain.forward_kinematics_tensor(zero)[root][0, 0])
        self._foot_frames = self.chain.get_frame_indices(*FOOT_SITES)
        bodies = [i for i in range(model.nbody) if model.body_rootid[i] == model.body("base").id]
        self.body_names = [model.body(i).name for i in bodies]
        self._body_frames = self.chain.get_frame_indices(*self.body_names)
        self.body_mass = torch.tensor(model.body_mass[bodies], dtype=dtype, device=self.device)
        self._body_ipos = torch.tensor(model.body_ipos[bodies], dtype=dtype, device=self.device)
        self.total_mass = float(model.body_mass[bodies].sum())

    def full_joint_angles(self, joint_pos: torch.Tensor) -> torch.Tensor:
        """Every hinge angle of the chain ``[..., n]`` (``self.joint_names`` order) from the 8 actuated ones."""
        check_last_dims("joint_pos", joint_pos, len(ACTUATOR_NAMES))
        joint_pos = joint_pos.to(self.dtype)
        full = joint_pos.new_zeros(*joint_pos.shape[:-1], len(self.joint_names))
        full = full.index_copy(-1, self._act_index, joint_pos)
        knee = joint_pos.index_select(-1, self._knee_cols)
        if self.variant == "simplified":
            full = full.index_copy(-1, self._ankle_index, self._ankle_ratio * knee)  # qpos0 = 0 for every hinge
        else:
            coupler, shin = passive_joint_angles(knee, self._fourbar)
            full = full.index_copy(-1, self._coupler_index, coupler).index_copy(-1, self._shin_index, shin)
        return full

    def _transforms(
        self, joint_pos: torch.Tensor, frames: torch.Tensor, base_pos: torch.Tensor | None,
        base_quat: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rotations ``[..., F, 3, 3]`` and origins ``[..., F, 3]`` of ``frames`` (world or base frame)."""
        check_last_dims("joint_pos", joint_pos, len(ACTUATOR_NAMES))
        check_finite("joint_pos", joint_pos)
        lead = joint_pos.shape[:-1]
        th = self.full_joint_angles(joint_pos).reshape(-1, len(self.joint_names))
        mats = self.chain.forward_kinematics_tensor(th)[frames]  # [F, B, 4, 4] in the chain's root frame
        mats = (self._root_inv @ mats).transpose(0, 1)  # [B, F, 4, 4] in the base frame
        rot, pos = mats[..., :3, :3], mats[..., :3, 3]
        if (base_pos is None) != (base_quat is None):
            raise ValueError("give both base_pos and base_quat, or neither")
        if base_pos is not None:
            check_last_dims("base_pos", base_pos, 3)
            check_last_dims("base_quat", base_quat, 4)
            if base_pos.shape[:-1] != lead or base_quat.shape[:-1] != lead:
                raise ValueError(
                    f"base_pos/base_quat must have leading shape {tuple(lead)} like joint_pos, got "
                    f"{tuple(base_pos.shape)} and {tuple(base_quat.shape)}"
                )
            check_finite("base_pos", base_pos)
            check_finite("base_quat", base_quat)
            quat = base_quat.to(self.dtype).reshape(-1, 1, 4)
            r_base = quaternion_to_matrix(quat / torch.linalg.vector_norm(quat, dim=-1, keepdim=True))
            rot = r_base @ rot
            pos = (r_base @ pos.unsqueeze(-1)).squeeze(-1) + base_pos.to(self.dtype).reshape(-1, 1, 3)
        n = frames.shape[0]
        return rot.reshape(*lead, n, 3, 3), pos.reshape(*lead, n, 3)

    def foot_positions(
        self, joint_pos: torch.Tensor, base_pos: torch.Tensor | None = None,
        base_quat: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Foot sites ``[..., 4, 3]`` in ``LEGS`` order (world frame with a base pose, else base frame)."""
        return self._transforms(joint_pos, self._foot_frames, base_pos, base_quat)[1]

    def body_com(
        self, joint_pos: torch.Tensor, base_pos: torch.Tensor | None = None,
        base_quat: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Centre of mass of each robot body ``[..., n_bodies, 3]`` (``self.body_names`` order)."""
        rot, pos = self._transforms(joint_pos, self._body_frames, base_pos, base_quat)
        return pos + (rot @ self._body_ipos.unsqueeze(-1)).squeeze(-1)

    def center_of_mass(
        self, joint_pos: torch.Tensor, base_pos: torch.Tensor | None = None,
        base_quat: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Whole-body centre of mass ``[..., 3]``: Σ m_i c_i / Σ m_i over the robot's bodies."""
        com = self.body_com(joint_pos, base_pos, base_quat)
        return (self.body_mass.unsqueeze(-1) * com).sum(-2) / self.total_mass


@functools.cache
def get_kinematics(variant: str = "simplified", dtype: torch.dtype = torch.float32, device: str = "cpu"):
    """Cached :class:`MePedKinematics` for ``variant``, ``dtype`` and ``device``."""
    return MePedKinematics(variant, dtype=dtype, device=device)


def foot_positions(
    joint_pos: torch.Tensor, base_pos: torch.Tensor | None = None, base_quat: torch.Tensor | None = None,
    variant: str = "simplified",
) -> torch.Tensor:
    """Foot positions ``[..., 4, 3]`` from the 8 actuated angles (world frame when a base pose is given).

    Batched over any leading shape and differentiable; computed in ``joint_pos``'s dtype when it is
    float64, else float32.
    """
    dtype = torch.float64 if torch.is_tensor(joint_pos) and joint_pos.dtype == torch.float64 else torch.float32
    device = str(joint_pos.device) if torch.is_tensor(joint_pos) else "cpu"
    return get_kinematics(variant, dtype, device).foot_positions(joint_pos, base_pos, base_quat)


def center_of_mass(
    joint_pos: torch.Tensor, base_pos: torch.Tensor | None = None, base_quat: torch.Tensor | None = None,
    variant: str = "simplified",
) -> torch.Tensor:
    """Whole-body centre of mass ``[..., 3]`` from FK and the model's masses (see :func:`foot_positions`)."""
    dtype = torch.float64 if torch.is_tensor(joint_pos) and joint_pos.dtype == torch.float64 else torch.float32
    device = str(joint_pos.device) if torch.is_tensor(joint_pos) else "cpu"
    return get_kinematics(variant, dtype, device).center_of_mass(joint_pos, base_pos, base_quat)


@functools.cache
def base_dimensions(variant: str = "simplified") -> tuple[float, float]:
    """Length L (along base x) and width W (along base y) of the base (m): its collision outline.

    The L and W of SPEC §4 (eq. 4.21, 4.31–4.32), read from the compiled model: the extent of the
    colliding geoms of body ``base`` (the plates' box and the shield, 122 × 122 mm), each bounding box
    placed by the geom's pose in the body frame.
    """
    model = load_model(variant, scene=False)
    base = model.body("base").id
    corners = []
    signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
    colliding = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    for g in np.flatnonzero((model.geom_bodyid == base) & colliding):
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        local = model.geom_aabb[g, :3] + signs * model.geom_aabb[g, 3:]
        corners.append(model.geom_pos[g] + local @ rot.reshape(3, 3).T)
    pts = np.concatenate(corners)
    extent = pts.max(0) - pts.min(0)
    return float(extent[0]), float(extent[1])


@functools.cache
def model_gravity(variant: str = "simplified") -> tuple[float, float, float]:
    """The model's gravity vector (m/s², world frame), ``MjModel.opt.gravity``: what every reward reads."""
    return tuple(float(g) for g in load_model(variant, scene=False).opt.gravity)
