"""Write the MePed MJCF files in meped_rl/assets/meped/ from the numbers below.

The XML files are committed; this script is their provenance: every number is set here once, with the
reason beside it (see meped_rl/assets/meped/README.md), and `python tools/make_meped_models.py` rewrites
them. `tests/test_assets.py` checks the committed files equal this script's output.

Frames: base x forward, y left, z up. Each leg's thigh frame has x radially outward along the leg's
diagonal, z up; every knee-plane hinge has axis (0, -1, 0), so positive angles turn counter-clockwise in
the thigh's (x, z) plane (a positive knee angle lifts the foot outward and up).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "meped_rl" / "assets" / "meped"

# ---- Table 2.1 (mass g, bounding box mm) -> (kg, half-sizes m) ----------------------------------
G, MM = 1e-3, 1e-3
PARTS = {
    "bottom_plate": (35.2, (122.0, 122.0, 3.2)),
    "spacer": (4.2, (38.3, 3.2, 25.5)),
    "top_plate": (51.8, (122.0, 122.0, 3.2)),
    "leg_rev": (5.4, (17.1, 17.1, 96.2)),
    "parallel_plate": (3.1, (19.3, 19.3, 42.8)),
    "parallel_linkage": (1.6, (28.2, 28.2, 11.3)),
    "servo_arm": (2.1, (29.9, 29.9, 15.9)),
    "servo_mount": (4.03, (24.8, 24.8, 42.8)),
    "servo_retainer": (2.5, (35.0, 35.0, 3.2)),
    "top_pivot_plate": (4.4, (43.8, 43.8, 3.2)),
    "sensor_shield": (40.0, (100.0, 54.0, 18.0)),
    "arduino_mega": (37.0, (101.5, 53.3, 20.0)),
    "sg90": (9.0, (32.3, 32.3, 30.0)),
}


def mass(part: str) -> float:
    return PARTS[part][0] * G


def half(part: str) -> tuple[float, float, float]:
    return tuple(0.5 * d * MM for d in PARTS[part][1])


# ---- layout choices ---------------------------------------------------------------------------------
PLATE_GAP = 25.5 * MM  # the spacers' height separates the two plates
PLATE_Z = 0.5 * PLATE_GAP + 0.5 * 3.2 * MM  # plate centres at +-PLATE_Z from the base origin
HIP_XY = 0.0454  # hip axes at (+-HIP_XY, +-HIP_XY): author's "base breadth" constant (SPEC §1)
THIGH = 0.062  # L_T, hip axis to knee (shin pivot F): author's constant (SPEC §1)
SHIN_TO_ANKLE = 0.020  # simplified model: ankle 2 cm below the knee on the shin
ANKLE_TO_FOOT = 0.078  # leg rev (96.2 mm) minus its overlap with the knee block
KNEE_TO_FOOT = SHIN_TO_ANKLE + ANKLE_TO_FOOT  # both variants put the foot here (at zero angles)
FOOT_RADIUS = 0.006
# Four-bar (SPEC §1): r0 = O - F straight up (phi = 90 deg), crank r1 horizontal outward at the
# reference pose (theta1 = 0), open branch.
R0, R1, R2, R3 = 0.01738, 0.025677, 0.017849, 0.02550
PHI = math.pi / 2

LEGS = {"FR": (1, -1), "BR": (-1, -1), "FL": (1, 1), "BL": (-1, 1)}
HIP_RANGE = (-0.7854, 0.7854)  # +-45 deg: beyond it neighbouring legs' servo blocks collide
KNEE_RANGE = (-0.5236, 1.0472)  # -30 .. +60 deg: the shin hits the thigh block outside it
ANKLE_RANGE = (-0.02, 0.02)  # follows -0.01 * knee


def fourbar_reference() -> dict[str, np.ndarray]:
    """Points O, A, B relative to F in the thigh's (x, z) plane at the reference pose."""
    F = np.zeros(2)
    O = F + R0 * np.array([math.cos(PHI), math.sin(PHI)])
    A = O + R1 * np.array([1.0, 0.0])
    d = np.linalg.norm(A - F)
    a = (R3**2 - R2**2 + d**2) / (2 * d)
    h = math.sqrt(R3**2 - a**2)
    u = (A - F) / d
    n = np.array([-u[1], u[0]])
    B = F + a * u - h * n  # open branch: B just below F's level
    return {"O": O, "A": A, "B": B}


def f(x: float) -> str:
    return f"{x:.6g}"


def v(*xs: float) -> str:
    return " ".join(f(x) for x in xs)


def box(name: str, part: str, pos: tuple[float, float, float], cls: str = "inertial", **kw: str) -> str:
    extra = "".join(f' {k}="{val}"' for k, val in kw.items())
    return (
        f'<geom name="{name}" class="{cls}" type="box" size="{v(*half(part))}" pos="{v(*pos)}" '
        f'mass="{f(mass(part))}"{extra}/>'
    )


def base_body(body_inner: str) -> str:
    bp = half("bottom_plate")
    spacer_pos = [(0.0, 0.050), (0.0, -0.050)]
    spacers = [box(f"spacer_{i}", "spacer", (x, y, 0.0)) for i, (x, y) in enumerate(spacer_pos)]
    spacers += [
        box(f"spacer_{i + 2}", "spacer", (x, 0.0, 0.0), euler="0 0 1.5708") for i, x in enumerate((0.056, -0.056))
    ]
    hip_servos = [
        box(f"{leg}_hip_servo", "sg90", (HIP_XY * sx, HIP_XY * sy, 0.0)) for leg, (sx, sy) in LEGS.items()
    ]
    shield_z = PLATE_Z + 0.5 * 3.2 * MM + half("sensor_shield")[2]
    lines = [
        '<body name="base" pos="0 0 0.125" childclass="meped">',
        '  <freejoint name="root"/>',
        '  <site name="imu" class="sensor" pos="0 0 0.012"/>',
        f'  <site name="range" class="sensor" pos="{v(0.062, 0, 0)}" zaxis="1 0 0"/>',
        *(
            f'  <site name="range_{i}" class="sensor" pos="{v(0.062, 0, 0)}" '
            f'zaxis="{v(math.cos(math.radians(a)), math.sin(math.radians(a)), 0)}"/>'
            for i, a in enumerate((-7.5, -3.75, 3.75, 7.5))
        ),
        f'  <camera name="head" pos="{v(0.064, 0, 0.01)}" xyaxes="0 -1 0 0 0 1" fovy="50"/>',
        '  <camera name="track" mode="trackcom" pos="0.25 -0.45 0.3" xyaxes="0.87 0.5 0 -0.22 0.38 0.9"/>',
        "  " + box("bottom_plate", "bottom_plate", (0, 0, -PLATE_Z)),
        "  " + box("top_plate", "top_plate", (0, 0, PLATE_Z)),
        *("  " + s for s in spacers),
        "  " + box("arduino_mega", "arduino_mega", (0, 0, 0)),
        "  " + box("sensor_shield", "sensor_shield", (0, 0, shield_z)),
        *("  " + s for s in hip_servos),
        f'  <geom name="base_collision" class="collision" type="box" size="{v(bp[0], bp[1], PLATE_Z + bp[2])}"/>',
        f'  <geom name="shield_collision" class="collision" type="box" size="{v(*half("sensor_shield"))}" '
        f'pos="{v(0, 0, shield_z)}"/>',
        body_inner,
        "</body>",
    ]
    return "\n".join(lines)


def thigh_open(leg: str, sx: int, sy: int) -> list[str]:
    yaw = math.degrees(math.atan2(sy, sx))
    return [
        f'<body name="{leg}_thigh" pos="{v(HIP_XY * sx, HIP_XY * sy, 0)}" euler="0 0 {f(yaw)}">',
        f'  <joint name="{leg}_hip" class="hip"/>',
        "  " + box(f"{leg}_top_pivot_plate", "top_pivot_plate", (0.022, 0, PLATE_Z + 0.0032)),
        "  " + box(f"{leg}_servo_mount", "servo_mount", (0.045, 0, 0.0)),
        "  " + box(f"{leg}_knee_servo", "sg90", (0.042, 0, 0.0)),
        "  " + box(f"{leg}_servo_retainer", "servo_retainer", (0.045, 0, -0.0230)),
        f'  <geom name="{leg}_thigh_collision" class="collision" type="capsule" size="0.006" '
        f'fromto="{v(0.012, 0, 0, THIGH - 0.01, 0, 0)}"/>',
    ]


def foot_lines(leg: str, z: float) -> list[str]:
    return [
        f'<geom name="{leg}_foot_collision" class="foot" pos="{v(0, 0, z)}"/>',
        f'<site name="{leg}_foot" class="foot_site" pos="{v(0, 0, z)}"/>',
    ]


def simplified_leg(leg: str, sx: int, sy: int) -> str:
    shin_geoms = [
        box(f"{leg}_servo_arm", "servo_arm", (0, 0, 0.004)),
        box(f"{leg}_parallel_linkage", "parallel_linkage", (0, 0, -0.006)),
        box(f"{leg}_parallel_plate", "parallel_plate", (0, 0, -0.002)),
    ]
    lower_z = -ANKLE_TO_FOOT
    lines = thigh_open(leg, sx, sy) + [
        f'  <body name="{leg}_shin" pos="{v(THIGH, 0, 0)}">',
        f'    <joint name="{leg}_knee" class="knee"/>',
        *("    " + g for g in shin_geoms),
        f'    <body name="{leg}_lower" pos="{v(0, 0, -SHIN_TO_ANKLE)}">',
        f'      <joint name="{leg}_ankle" class="ankle"/>',
        "      " + box(f"{leg}_leg_rev", "leg_rev", (0, 0, 0.5 * lower_z)),
        f'      <geom name="{leg}_shin_collision" class="collision" type="capsule" size="0.005" '
        f'fromto="{v(0, 0, 0, 0, 0, lower_z + FOOT_RADIUS)}"/>',
        *("      " + s for s in foot_lines(leg, lower_z)),
        "    </body>",
        "  </body>",
        "</body>",
    ]
    return "\n".join(lines)


def fourbar_leg(leg: str, sx: int, sy: int) -> str:
    p = fourbar_reference()
    O, A, B = p["O"], p["A"], p["B"]
    F3 = np.array([THIGH, 0.0, 0.0])
    O3 = F3 + np.array([O[0], 0.0, O[1]])
    A_rel = np.array([A[0] - O[0], 0.0, A[1] - O[1]])
    B_rel_coupler = np.array([B[0] - A[0], 0.0, B[1] - A[1]])
    B_rel_shin = np.array([B[0], 0.0, B[1]])
    foot_z = -KNEE_TO_FOOT
    lines = thigh_open(leg, sx, sy) + [
        f'  <body name="{leg}_crank" pos="{v(*O3)}">',
        f'    <joint name="{leg}_knee" class="knee"/>',
        "    " + box(f"{leg}_servo_arm", "servo_arm", tuple(0.5 * A_rel), cls="inertial_link"),
        f'    <geom class="link" fromto="{v(0, 0, 0, *A_rel)}"/>',
        f'    <body name="{leg}_coupler" pos="{v(*A_rel)}">',
        f'      <joint name="{leg}_coupler" class="passive"/>',
        "      " + box(f"{leg}_parallel_linkage", "parallel_linkage", tuple(0.5 * B_rel_coupler),
                       cls="inertial_link"),
        f'      <geom class="link" fromto="{v(0, 0, 0, *B_rel_coupler)}"/>',
        "    </body>",
        "  </body>",
        f'  <body name="{leg}_shin" pos="{v(*F3)}">',
        f'    <joint name="{leg}_shin" class="passive"/>',
        f'    <site name="{leg}_rocker_tip" class="sensor" pos="{v(*B_rel_shin)}"/>',
        f'    <geom class="link" fromto="{v(0, 0, 0, *B_rel_shin)}"/>',
        "    " + box(f"{leg}_parallel_plate", "parallel_plate", (0.5 * B_rel_shin[0], 0, -0.01),
                     cls="inertial_link"),
        "    " + box(f"{leg}_leg_rev", "leg_rev", (0, 0, 0.5 * foot_z)),
        f'    <geom name="{leg}_shin_collision" class="collision" type="capsule" size="0.005" '
        f'fromto="{v(0, 0, -SHIN_TO_ANKLE, 0, 0, foot_z + FOOT_RADIUS)}"/>',
        *("    " + s for s in foot_lines(leg, foot_z)),
        "  </body>",
        "</body>",
    ]
    return "\n".join(lines)


def defaults(variant: str) -> str:
    lo_h, hi_h = HIP_RANGE
    lo_k, hi_k = KNEE_RANGE
    return f"""  <default>
    <default class="meped">
      <!-- SG90 back-EMF damping: stall torque / no-load speed = 0.147 / 10.47 = 0.014 N m s/rad;
           armature: reflected rotor inertia, about 1.2e-9 kg m^2 (6 mm coreless motor) * 288^2 (gear ratio) -->
      <joint type="hinge" damping="0.014" armature="1e-4" frictionloss="0.002"/>
      <!-- SG90 as a position servo: proportional gain 2.0 N m/rad saturating at the stall torque
           0.147 N m (1.5 kg cm) from about 4 deg of error -->
      <position kp="2.0" forcerange="-0.147 0.147" inheritrange="1"/>
      <default class="hip">
        <joint axis="0 0 1" range="{f(lo_h)} {f(hi_h)}"/>
      </default>
      <default class="knee">
        <joint axis="0 -1 0" range="{f(lo_k)} {f(hi_k)}"/>
      </default>
      <default class="ankle">
        <joint axis="0 -1 0" range="{f(ANKLE_RANGE[0])} {f(ANKLE_RANGE[1])}" damping="0.001"/>
      </default>
      <default class="passive">
        <joint axis="0 -1 0" damping="0.0005" armature="1e-5" frictionloss="0" limited="false"/>
      </default>
      <default class="inertial">
        <geom contype="0" conaffinity="0" group="2" rgba="0.85 0.85 0.8 1"/>
      </default>
      <default class="inertial_link">
        <geom contype="0" conaffinity="0" group="4" rgba="0.85 0.85 0.8 1"/>
      </default>
      <default class="link">
        <geom type="capsule" size="0.0015" contype="0" conaffinity="0" group="2" mass="0"
              rgba="0.2 0.2 0.25 1"/>
      </default>
      <default class="collision">
        <geom contype="2" conaffinity="1" group="3" density="0" rgba="0.4 0.6 0.9 0.4"/>
      </default>
      <default class="foot">
        <geom type="sphere" size="{f(FOOT_RADIUS)}" contype="2" conaffinity="1" group="3" density="0"
              friction="1.0 0.02 0.001" priority="1" condim="3" rgba="0.1 0.1 0.1 1"/>
      </default>
      <default class="foot_site">
        <site type="sphere" size="{f(FOOT_RADIUS + 0.002)}" group="4" rgba="1 0.3 0.3 0.3"/>
      </default>
      <default class="sensor">
        <site type="sphere" size="0.003" group="4" rgba="0.3 1 0.3 1"/>
      </default>
    </default>
  </default>"""


def sensors() -> str:
    touch = "\n".join(f'    <touch name="{leg}_touch" site="{leg}_foot"/>' for leg in LEGS)
    rays = "\n".join(
        ['    <rangefinder name="range" site="range"/>']
        + [f'    <rangefinder name="range_{i}" site="range_{i}"/>' for i in range(4)]
    )
    forces = "\n".join(f'    <actuatorfrc name="{leg}_{j}_force" actuator="{leg}_{j}"/>'
                       for leg in LEGS for j in ("hip", "knee"))
    feet = "\n".join(f'    <framepos name="{leg}_foot_pos" objtype="site" objname="{leg}_foot"/>' for leg in LEGS)
    return f"""  <sensor>
    <framequat name="orientation" objtype="site" objname="imu"/>
    <gyro name="angular_velocity" site="imu"/>
    <accelerometer name="linear_acceleration" site="imu"/>
    <velocimeter name="local_linear_velocity" site="imu"/>
{touch}
{rays}
    <subtreecom name="com_pos" body="base"/>
    <subtreelinvel name="com_vel" body="base"/>
    <subtreeangmom name="angular_momentum" body="base"/>
    <framezaxis name="base_zaxis" objtype="xbody" objname="base"/>
{forces}
{feet}
  </sensor>"""


def actuators() -> str:
    return "  <actuator>\n" + "\n".join(
        f'    <position name="{leg}_{j}" joint="{leg}_{j}" class="meped"/>' for leg in LEGS for j in ("hip", "knee")
    ) + "\n  </actuator>"


def robot_xml(variant: str) -> str:
    legs = "\n".join(
        (simplified_leg if variant == "simplified" else fourbar_leg)(leg, sx, sy) for leg, (sx, sy) in LEGS.items()
    )
    legs = "\n".join("  " + line for line in legs.splitlines())
    if variant == "simplified":
        eq = "\n".join(
            f'    <joint name="{leg}_ankle_coupling" joint1="{leg}_ankle" joint2="{leg}_knee" '
            'polycoef="0 -0.01 0 0 0" solref="0.004 1" solimp="0.9999 0.9999 0.0001"/>'
            for leg in LEGS
        )
        title = "MePed v2, simplified 12-DoF description (report sec. 2.3.3)"
    else:
        p = fourbar_reference()
        anchor = v(p["B"][0] - p["A"][0], 0.0, p["B"][1] - p["A"][1])
        eq = "\n".join(
            f'    <connect name="{leg}_fourbar" body1="{leg}_coupler" body2="{leg}_shin" anchor="{anchor}" '
            'solref="0.004 1" solimp="0.9999 0.9999 0.0001"/>'
            for leg in LEGS
        )
        title = "MePed v2, 8 actuated DoF with four-bar knee linkages closed by equality connects (report sec. 2.4.1)"
    body = base_body(legs)
    body = "\n".join("    " + line for line in body.splitlines())
    return f"""<!-- {title}.
     Generated by tools/make_meped_models.py; provenance of every number: README.md beside this file. -->
<mujoco model="meped_{variant}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
{defaults(variant)}
  <worldbody>
{body}
  </worldbody>
  <equality>
{eq}
  </equality>
{actuators()}
{sensors()}
</mujoco>
"""


def scene_xml(robot_file: str) -> str:
    return f"""<!-- MePed scene: floor, light and the robot. Generated by tools/make_meped_models.py. -->
<mujoco model="meped_scene">
  <include file="{robot_file}"/>
  <statistic center="0 0 0.08" extent="0.4"/>
  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global azimuth="120" elevation="-20" offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512" height="3072"/>
    <texture type="2d" name="groundplane" builtin="checker" mark="edge" rgb1="0.2 0.3 0.4"
             rgb2="0.1 0.2 0.3" markrgb="0.8 0.8 0.8" width="300" height="300"/>
    <material name="groundplane" texture="groundplane" texuniform="true" texrepeat="5 5" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="groundplane" contype="1" conaffinity="2"
          friction="1.0 0.02 0.001"/>
  </worldbody>
</mujoco>
"""


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "meped_simplified.xml").write_text(robot_xml("simplified"))
    (OUT / "meped.xml").write_text(robot_xml("meped"))
    (OUT / "scene_simplified.xml").write_text(scene_xml("meped_simplified.xml"))
    (OUT / "scene.xml").write_text(scene_xml("meped.xml"))


if __name__ == "__main__":
    main()
