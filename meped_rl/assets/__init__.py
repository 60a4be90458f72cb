"""The MePed MJCF models and the facts read from them (the single source of geometry and masses).

Two variants (SPEC §1):

- ``"simplified"``: ``meped_simplified.xml``, 12 hinge DoF (hip, knee, ankle per leg, the ankle held
  at ``-0.01 * knee`` by an equality constraint), 8 position actuators.
- ``"meped"``: ``meped.xml``, the real 8-actuator robot whose knee is a four-bar linkage closed by an
  equality ``connect`` (passive joints ``<leg>_coupler`` and ``<leg>_shin``).

Both share actuator, sensor, site and camera names; ``scene*.xml`` adds the floor and light.
"""

from __future__ import annotations

import functools
from pathlib import Path

import mujoco
import numpy as np

ASSET_DIR = Path(__file__).resolve().parent / "meped"

VARIANTS: tuple[str, ...] = ("simplified", "meped")
LEGS: tuple[str, ...] = ("FR", "BR", "FL", "BL")  # SPEC Table 3.1: leg index 0..3
ACTUATOR_NAMES: tuple[str, ...] = tuple(f"{leg}_{j}" for leg in LEGS for j in ("hip", "knee"))
FOOT_SITES: tuple[str, ...] = tuple(f"{leg}_foot" for leg in LEGS)

_ROBOT_FILES = {"simplified": "meped_simplified.xml", "meped": "meped.xml"}
_SCENE_FILES = {"simplified": "scene_simplified.xml", "meped": "scene.xml"}


def check_variant(variant: str) -> str:
    """Return ``variant`` or raise ``ValueError`` listing the valid names."""
    if variant not in VARIANTS:
        raise ValueError(f"unknown MePed variant {variant!r}; valid variants: {', '.join(VARIANTS)}")
    return variant


def model_path(variant: str = "simplified", scene: bool = True) -> Path:
    """Path of the MJCF for ``variant``: the scene (floor + robot) or the robot alone."""
    check_variant(variant)
    return ASSET_DIR / (_SCENE_FILES if scene else _ROBOT_FILES)[variant]


@functools.cache
def load_model(variant: str = "simplified", scene: bool = True) -> mujoco.MjModel:
    """Compiled ``MjModel`` of ``variant`` (cached; treat it as read-only)."""
    return mujoco.MjModel.from_xml_path(str(model_path(variant, scene)))


def actuator_ranges(variant: str = "simplified") -> np.ndarray:
    """Control ranges ``[8, 2]`` (rad) of the position actuators, in ``ACTUATOR_NAMES`` order."""
    model = load_model(variant)
    return np.stack([model.actuator(name).ctrlrange for name in ACTUATOR_NAMES]).copy()


def thigh_length(variant: str = "simplified") -> float:
    """Thigh length L_T (m): hip axis to knee (shin pivot) axis, read from the MJCF (used by eq. 3.12)."""
    model = load_model(variant)
    return float(np.linalg.norm(model.body("FR_shin").pos))


def total_mass(variant: str = "simplified") -> float:
    """Total robot mass (kg) from the compiled model."""
    model = load_model(variant)
    return float(model.body_subtreemass[model.body("base").id])


def ankle_ratio(model: mujoco.MjModel | None = None) -> float:
    """θ_ankle / θ_knee of the simplified model's ankle coupling (SPEC §1, report sec. 2.3.3: -0.01) in
    ``model`` (None: the simplified model), the one reader of it (gait ankle angles, loop closer, FK chain).

    Read from the equality constraints ``<leg>_ankle_coupling``: ``polycoef`` (``eq_data[:5]``) with joint1
    the ankle and joint2 the knee, of which ``eq_data[1]`` is the linear coefficient. ``ValueError`` if a
    leg's coupling is missing, not a joint equality ankle <- knee, not linear through zero, or differs from
    the other legs'.
    """
    model = load_model("simplified", scene=False) if model is None else model
    ratios = []
    for leg in LEGS:
        try:
            eq = model.equality(f"{leg}_ankle_coupling")
        except KeyError:
            raise ValueError(f"the model has no equality {leg}_ankle_coupling (not the simplified MePed?)") from None
        joints = (model.joint(int(eq.obj1id[0])).name, model.joint(int(eq.obj2id[0])).name)
        coef = [float(c) for c in eq.data[:5]]
        if int(eq.type[0]) != mujoco.mjtEq.mjEQ_JOINT or joints != (f"{leg}_ankle", f"{leg}_knee"):
            raise ValueError(f"{leg}_ankle_coupling must be a joint equality ankle <- knee, got {joints}")
        if any(coef[k] != 0.0 for k in (0, 2, 3, 4)):
            raise ValueError(f"{leg}_ankle_coupling polycoef {coef} is not linear through zero")
        ratios.append(coef[1])
    if len(set(ratios)) != 1:
        raise ValueError(f"the legs' ankle couplings differ: {dict(zip(LEGS, ratios, strict=True))}")
    return ratios[0]
