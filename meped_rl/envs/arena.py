"""The behaviour tasks: ``obstacles`` (reach a beacon through obstacles) and ``search`` (find a
red ball with the camera), as dm-control Tasks on a seeded arena, and their batched-env observations.

**The arena** (:func:`make_arena_physics`): the MePed scene plus a static body ``arena`` holding four
boundary walls (the square :data:`ARENA_HALF` m from the start, 0.3 m tall) and a fixed pool of obstacle
bodies (:data:`OBSTACLE_POOL`: four boxes, two walls, three cylinders, all 0.3 m tall so the ultrasonic
cone, 0.1 m above the ground, sees them), plus a static body ``target`` with a green goal site (seen by
no sensor, in no default rendering) and a red ball ``object`` (radius 4 cm, no collision: success is
measured, the ball is not pushed). Every layout moves the same bodies (``body_pos`` / ``body_quat`` of
the robot's own ``MjModel``): the model's structure is the same for every layout, so the per-robot models
stay one ``mujoco.batch.Batch``. Unused pool bodies are parked 100 m away, beyond the range finder's 4.5
m. Obstacles are static geoms with ``contype 1, conaffinity 2``, like the floor: they collide with the
robot's collision geoms and with nothing else.

**Layouts** are drawn at every episode start from the task's RNG (so from the env's seed): training draws from
:data:`meped_rl.envs.seeds.TRAINING_SEEDS`, ``recipes/evaluate_behaviours.py`` from the disjoint
:data:`meped_rl.envs.seeds.EVALUATION_SEEDS` (the seed policy, :mod:`meped_rl.envs.seeds`; both names and
:func:`~meped_rl.envs.seeds.check_training_seeds` are importable from here too). The robot starts at the origin
facing +x.

- ``obstacles``: a goal 2-3 m away in a uniform direction; five obstacles near the straight path (along
  it at 20-80 %, up to 0.4 m beside it; anywhere if no such place is free), the other four anywhere;
  every obstacle clears the start by 0.35 m and the goal by 0.25 m and overlaps no other. The policy sees ``beacon`` =
  ``[cos b, sin b, d]``: the goal's bearing ``b`` in the body's heading frame (rad, positive to the
  left) and its distance ``d`` (m). Success: ``d <= SUCCESS_RADIUS`` (0.15 m).
- ``search``: four obstacles of the pool (drawn), the ball 1.0-2.5 m away at a bearing of 60-180 deg
  either side, out of the head camera's view (half-width 32 deg at 64x48, fovy 50 deg) at the start.
  The policy sees the camera, ``range`` and proprioception; ``object_privileged`` (the ball's
  ``[cos b, sin b, d]``) is for a critic only. Success: ``d <= SUCCESS_RADIUS`` and ``|b| <=
  FACING_ANGLE`` (30 deg).

**Search arena families** (:data:`ARENA_FAMILIES`, :attr:`ArenaTask.family`, :func:`set_arena_family`; the
obstacles task has only ``open``):

- ``open`` (the default): the search layout above, the pool in its own colours.
- ``occluded``: where looking matters. The ball 1.6-2.6 m away at a bearing of 60-180 deg either side; with
  probability :data:`OCCLUDED_FRACTION` (0.75) the 1.2 m wall ``wall_1`` stands across the line of sight, its
  centre 45-65 % of the way to the ball and up to 0.2 m beside the line, so the ball is behind it from the
  start (and from anywhere within ~0.5 m of it); otherwise that wall stands anywhere. Every other pool body is
  active: ``wall_0`` and the grey-blue ``box_0``, ``box_3``, ``cylinder_2`` anywhere, and the four
  **distractors** (:data:`DISTRACTORS`: a red box -- the ball's colour, not its shape --, a yellow box, an
  orange and a magenta cylinder, each coloured so in every robot's model) 0.7-2.5 m from the start in a
  uniform direction, where a colour threshold or a careless detector takes them for the ball. All clear the
  start by 0.35 m, the ball by 0.25 m and each other. Measured (``tests/test_search_arena.py``, MuJoCo's
  ``mj_ray`` from the head camera at the start, turned toward the ball): the ball is hidden in 312 of 400
  seeded layouts (78 %), 301 of them behind the wall.

**Collision**: any contact between the arena's geoms (walls, obstacles) and a robot geom other than a
foot: contact sensors ``arena_contacts`` (the robot's subtree against the arena's) minus
``<leg>_foot_arena`` (each foot against the arena), all ``data="found"`` (the number of contacts).

Observation keys added by :class:`ArenaObservations` (``make_env`` appends it for these tasks) and by
the dm-control Tasks' observation dicts: ``beacon`` (obstacles) or ``object_privileged`` (search),
``success`` and ``collision``. The control step's ``reward`` stays the locomotion tracking reward of the
task's command (fixed at 0 here); the behaviour's reward, per behaviour step
(``meped_rl.behaviours.env.BehaviourEnv``), is :func:`behaviour_reward`.

**[choose] Behaviour reward** (obstacles), the sum of six terms per behaviour step (:class:`RewardWeights`):

- ``progress``: ``10 x`` the decrease of the goal distance (m) over the step: dense, and summing to 10 x the
  start distance along any path that reaches the goal, so detours cost nothing but time (discounting);
  at 0.1 m/s a 0.2 s step earns at most 0.2;
- ``success``: ``+10`` at the step that reaches the goal (``SUCCESS_RADIUS``), as much as 1 m of progress:
  worth finishing instead of hovering near the goal;
- ``collision``: ``-5`` for a step with any non-foot contact with the arena (half a metre of progress);
  training ends the episode there (``BehaviourEnv(collision_ends_episode=True)``), so it is paid once;
- ``fall``: ``-10`` when the locomotion policy falls (the episode ends): the behaviour must not steer the
  gait into one (the command box is the one the DNN-CPG tracks without falls);
- ``proximity``: ``-0.5 x max(0, 1 - range / PROXIMITY_RANGE)`` (0.3 m) of the range finder at the step's end:
  a warning before the contact, from the sensor the actor reads (a contact is rarer and comes later);
- ``clearance``: ``-0.5 x clip((CLEARANCE_FAR - c) / (CLEARANCE_FAR - CLEARANCE_NEAR), 0, 1)`` of the
  nearest obstacle's clearance ``c`` (m, base centre to footprint, :func:`nearest_obstacles`; 0 when the
  caller passes none): the warning on the sides the range finder does not see. [choose] 0.10 m (a
  splayed front shin reaches 0.09-0.13 m from the centre, so ~0.1 m is a contact) to 0.30 m, at most 0.5
  a step: a pass 0.2 m beside an obstacle for 2 s costs 2.5 (a quarter of a success, or of a metre of
  progress), the same pass 0.3 m off costs nothing. The diagnosis (``meped_rl.behaviours.env``): 285 of
  325 contacts of the baseline were front shins touching an obstacle to the side, where ``proximity`` is
  blind. The reward may read privileged state (only the actor may not): the critic sees the same obstacles.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
import torch
from dm_control.mujoco import wrapper
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import Transform

from meped_rl.assets import LEGS, check_variant, model_path
from meped_rl.envs.command import heading_yaw
from meped_rl.envs.physics import MePedPhysics
from meped_rl.envs.seeds import EVALUATION_SEEDS, TRAINING_SEEDS, check_training_seeds  # noqa: F401 -- re-exported
from meped_rl.envs.tasks import Walk

ARENA_HALF = 3.6  # m, half-width of the square inside the boundary walls
OBSTACLE_HALF_HEIGHT = 0.15  # m: 0.3 m tall
SUCCESS_RADIUS = 0.15  # m, base centre to goal / ball centre
FACING_ANGLE = math.radians(30.0)  # rad, |bearing| of the ball at a search success
OBJECT_RADIUS = 0.04  # m
PARKED = 100.0  # m, where unused pool bodies wait
BEHAVIOUR_TIME_LIMIT = 60.0  # s, the default episode of both tasks (the search's 60 s target)

#: The obstacle pool: (name, geom type, size) -- box and wall half-sizes (x, y), cylinder radius.
OBSTACLE_POOL: tuple[tuple[str, str, tuple[float, ...]], ...] = (
    ("box_0", "box", (0.10, 0.10)), ("box_1", "box", (0.15, 0.08)), ("box_2", "box", (0.08, 0.08)),
    ("box_3", "box", (0.12, 0.12)), ("wall_0", "box", (0.40, 0.02)), ("wall_1", "box", (0.60, 0.02)),
    ("cylinder_0", "cylinder", (0.05,)), ("cylinder_1", "cylinder", (0.08,)), ("cylinder_2", "cylinder", (0.12,)),
)
#: The four boundary walls: centre (x, y) and half-sizes (x, y), m.
BOUNDARY: tuple[tuple[float, float, float, float], ...] = (
    (ARENA_HALF + 0.05, 0.0, 0.05, ARENA_HALF + 0.1), (-ARENA_HALF - 0.05, 0.0, 0.05, ARENA_HALF + 0.1),
    (0.0, ARENA_HALF + 0.05, ARENA_HALF + 0.1, 0.05), (0.0, -ARENA_HALF - 0.05, ARENA_HALF + 0.1, 0.05),
)
#: Radius (m) of the disc each pool obstacle covers in the ground plane, whatever its yaw.
POOL_RADII = np.array([math.hypot(*size) if kind == "box" else size[0] for _, kind, size in OBSTACLE_POOL])
START_CLEARANCE, GOAL_CLEARANCE, GAP = 0.35, 0.25, 0.05  # m
#: The search arena families (module docstring); the first is the default.
ARENA_FAMILIES: tuple[str, ...] = ("open", "occluded")
OCCLUDED_FRACTION = 0.75  # of occluded-family layouts with the wall across the line of sight
OCCLUDER = "wall_1"
#: The occluded family's distractors: pool body -> rgba (the other bodies keep :data:`POOL_RGBA`'s colours).
DISTRACTORS: dict[str, tuple[float, float, float, float]] = {
    "box_1": (0.9, 0.05, 0.05, 1.0), "box_2": (0.9, 0.8, 0.1, 1.0),
    "cylinder_0": (0.95, 0.45, 0.05, 1.0), "cylinder_1": (0.85, 0.1, 0.55, 1.0),
}
#: Each pool body's own colour (boxes and walls grey-blue, cylinders ochre).
POOL_RGBA: tuple[tuple[float, float, float, float], ...] = tuple(
    (0.35, 0.45, 0.6, 1.0) if kind == "box" else (0.6, 0.55, 0.3, 1.0) for _, kind, _ in OBSTACLE_POOL)
_GEOM_TYPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}


def make_arena_physics(variant: str = "simplified") -> MePedPhysics:
    """The arena scene of ``variant`` (module docstring): walls, the obstacle pool, goal, ball, sensors."""
    check_variant(variant)
    spec = mujoco.MjSpec.from_file(str(model_path(variant)))
    arena = spec.worldbody.add_body(name="arena")
    grey = [0.55, 0.5, 0.45, 1.0]
    for k, (x, y, hx, hy) in enumerate(BOUNDARY):
        arena.add_geom(name=f"boundary_{k}", type=mujoco.mjtGeom.mjGEOM_BOX, pos=[x, y, OBSTACLE_HALF_HEIGHT],
                       size=[hx, hy, OBSTACLE_HALF_HEIGHT], contype=1, conaffinity=2, rgba=grey)
    for k, (name, kind, size) in enumerate(OBSTACLE_POOL):
        body = arena.add_body(name=name, pos=[PARKED + 2 * k, PARKED, OBSTACLE_HALF_HEIGHT])
        full = [*size, OBSTACLE_HALF_HEIGHT] if kind == "box" else [size[0], OBSTACLE_HALF_HEIGHT, 0.0]
        body.add_geom(name=f"{name}_geom", type=_GEOM_TYPES[kind], size=full, contype=1, conaffinity=2,
                      rgba=list(POOL_RGBA[k]))
    target = spec.worldbody.add_body(name="target", pos=[PARKED, -PARKED, 0.0])
    target.add_site(name="goal", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[SUCCESS_RADIUS, 0.002, 0],
                    rgba=[0.1, 0.8, 0.2, 0.6], group=5)  # group 5: not drawn by default (no camera cue)
    target.add_geom(name="object", type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[OBJECT_RADIUS, 0, 0],
                    pos=[0.0, 0.0, OBJECT_RADIUS], contype=0, conaffinity=0, rgba=[0.9, 0.05, 0.05, 1.0])
    found = 1  # mjtConDataField: the number of matching contacts
    spec.add_sensor(name="arena_contacts", type=mujoco.mjtSensor.mjSENS_CONTACT, objtype=mujoco.mjtObj.mjOBJ_XBODY,
                    objname="base", reftype=mujoco.mjtObj.mjOBJ_XBODY, refname="arena", intprm=[found, 0, 1])
    for leg in LEGS:
        spec.add_sensor(name=f"{leg}_foot_arena", type=mujoco.mjtSensor.mjSENS_CONTACT,
                        objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=f"{leg}_foot_collision",
                        reftype=mujoco.mjtObj.mjOBJ_XBODY, refname="arena", intprm=[found, 0, 1])
    return MePedPhysics.from_model(wrapper.MjModel(spec.compile()))  # compiled once, no XML round trip


def sensor_columns(model: mujoco.MjModel) -> tuple[int, np.ndarray]:
    """``sensordata`` columns of the robot-arena contact count and of the four feet-arena counts."""
    feet = np.array([int(model.sensor(f"{leg}_foot_arena").adr[0]) for leg in LEGS])
    return int(model.sensor("arena_contacts").adr[0]), feet


def collisions(sensordata: np.ndarray, columns: tuple[int, np.ndarray]) -> np.ndarray:
    """True where a non-foot robot geom touches the arena: ``sensordata [..., nsensordata]`` -> ``[...]``."""
    total, feet = columns
    return sensordata[..., total] > sensordata[..., feet].sum(axis=-1)


def body_frame_beacon(base_pos: np.ndarray, base_quat: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``[cos b, sin b, d]`` ``[..., 3]`` of ``target [..., 2]`` (world xy) seen from a base at ``base_pos
    [..., 3]`` with ``base_quat [..., 4]`` (w first): bearing ``b`` in the heading frame, distance ``d``."""
    delta = np.asarray(target, dtype=np.float64) - np.asarray(base_pos, dtype=np.float64)[..., :2]
    distance = np.hypot(delta[..., 0], delta[..., 1])
    bearing = np.arctan2(delta[..., 1], delta[..., 0]) - heading_yaw(np.asarray(base_quat, dtype=np.float64))
    return np.stack((np.cos(bearing), np.sin(bearing), distance), axis=-1)


#: The behaviour reward's terms, in the order of :func:`behaviour_reward`'s dict (every behaviour's) ...
REWARD_TERMS: tuple[str, ...] = ("progress", "success", "collision", "fall", "proximity")
#: ... and with the clearance term (the obstacles behaviour's: its caller passes the clearance).
OBSTACLE_REWARD_TERMS: tuple[str, ...] = (*REWARD_TERMS, "clearance")
PROXIMITY_RANGE = 0.3  # m, the range below which the proximity term counts
CLEARANCE_NEAR, CLEARANCE_FAR = 0.10, 0.30  # m, the clearance term's full and zero penalty


@dataclass(frozen=True)
class RewardWeights:
    """Weights of the behaviour reward's terms (module docstring): per m of progress, per success, per step in
    collision, per fall, per step at range 0, per step at clearance ``CLEARANCE_NEAR`` (the last four enter
    negated)."""

    progress: float = 10.0
    success: float = 10.0
    collision: float = 5.0
    fall: float = 10.0
    proximity: float = 0.5
    clearance: float = 0.5

    def __post_init__(self) -> None:
        for name in REWARD_TERMS:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"reward weight {name!r} must be a finite number >= 0, got {value!r}")


def behaviour_reward(progress: np.ndarray, success: np.ndarray, collision: np.ndarray, fall: np.ndarray,
                     range_: np.ndarray, weights: RewardWeights,
                     clearance: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The behaviour step's reward ``[B]`` and its weighted terms (:data:`REWARD_TERMS`, and
    :data:`OBSTACLE_REWARD_TERMS` with ``clearance``) from ``progress [B]`` (m the goal distance fell), the
    step's ``success``, ``collision`` (any contact) and ``fall`` flags, the range finder's reading ``range_``
    (m) and the nearest obstacle's ``clearance`` (m; ``None``: no such term) at its end."""
    terms = {"progress": weights.progress * np.asarray(progress, dtype=np.float64),
             "success": weights.success * np.asarray(success, dtype=np.float64),
             "collision": -weights.collision * np.asarray(collision, dtype=np.float64),
             "fall": -weights.fall * np.asarray(fall, dtype=np.float64),
             "proximity": -weights.proximity * np.clip(1.0 - np.asarray(range_, dtype=np.float64) / PROXIMITY_RANGE,
                                                       0.0, None)}
    if clearance is not None:
        near = (CLEARANCE_FAR - np.asarray(clearance, dtype=np.float64)) / (CLEARANCE_FAR - CLEARANCE_NEAR)
        terms["clearance"] = -weights.clearance * np.clip(near, 0.0, 1.0)
    return sum(terms.values()), terms


def is_success(task: str, beacon: np.ndarray) -> np.ndarray:
    """Success of ``task`` (``obstacles`` / ``search``) for ``beacon [..., 3]`` of the goal or ball."""
    near = beacon[..., 2] <= SUCCESS_RADIUS
    if task == "search":
        near &= beacon[..., 0] >= math.cos(FACING_ANGLE)
    return near


def obstacle_shapes(layout: Layout) -> dict[str, tuple[float, float, float, str, tuple[float, ...]]]:
    """Every obstacle of ``layout`` by geom name (``boundary_k``, active ``<pool name>_geom``): its footprint
    ``(x, y, yaw, kind, size)`` (kind ``box`` with half-sizes or ``cylinder`` with the radius)."""
    shapes = {f"boundary_{k}": (x, y, 0.0, "box", (hx, hy)) for k, (x, y, hx, hy) in enumerate(BOUNDARY)}
    shapes |= {f"{name}_geom": (*(float(v) for v in layout.obstacles[k]), kind, size)
               for k, (name, kind, size) in enumerate(OBSTACLE_POOL) if layout.active[k]}
    return shapes


def footprint_nearest(shape: tuple[float, float, float, str, tuple[float, ...]], xy: np.ndarray) -> np.ndarray:
    """The point ``[2]`` of the footprint ``shape`` (:func:`obstacle_shapes`) nearest the ground point ``xy``."""
    x, y, angle, kind, size = shape
    delta = np.asarray(xy, dtype=np.float64) - (x, y)
    if kind == "box":
        c, s = math.cos(angle), math.sin(angle)
        local = np.array([c * delta[0] + s * delta[1], -s * delta[0] + c * delta[1]])
        nearest_local = np.clip(local, -np.asarray(size), np.asarray(size))
        return np.array([x, y]) + np.array([c * nearest_local[0] - s * nearest_local[1],
                                            s * nearest_local[0] + c * nearest_local[1]])
    norm = max(float(np.hypot(*delta)), 1e-9)
    return np.array([x, y]) + delta / norm * min(size[0], norm)


def nearest_obstacles(layout: Layout, base_pos: np.ndarray, base_quat: np.ndarray, count: int = 3) -> np.ndarray:
    """``[count, 3]``: ``[cos b, sin b, c]`` of the ``count`` nearest obstacles of ``layout`` (active pool
    bodies and boundary walls), nearest first: ``c`` the ground-plane clearance (m) from the base centre to
    the obstacle's footprint (box: rotated rectangle, cylinder: disc), ``b`` the bearing of its nearest
    point in the heading frame. Privileged (a critic's input: the robot's one range finder sees ahead only)."""
    xy = np.asarray(base_pos, dtype=np.float64)[:2]
    yaw = float(heading_yaw(np.asarray(base_quat, dtype=np.float64)))
    rows = []
    for shape in obstacle_shapes(layout).values():
        gap = footprint_nearest(shape, xy) - xy
        rows.append((float(np.hypot(*gap)), math.atan2(gap[1], gap[0]) - yaw))
    rows.sort()
    rows += [(PARKED, 0.0)] * max(0, count - len(rows))
    return np.array([[math.cos(b), math.sin(b), c] for c, b in rows[:count]])


@dataclass(frozen=True)
class Layout:
    """One arena: ``obstacles [N, 3]`` (x, y, yaw) of the pool (parked ones at ``PARKED``), ``active [N]``,
    the ``target [2]`` (goal or ball, world xy) and the arena ``family`` (:data:`ARENA_FAMILIES`: the pool's
    colours)."""

    obstacles: np.ndarray
    active: np.ndarray
    target: np.ndarray
    family: str = "open"


def _place(k: int, sample, placed: list[int], xy: np.ndarray, target: np.ndarray) -> bool:
    """Put pool obstacle ``k`` at the first of 100 ``sample()`` points that clears the start, the target,
    the walls and the ``placed`` obstacles; False (it stays parked) if none does."""
    for _ in range(100):
        p = sample()
        r = POOL_RADII[k]
        if (abs(p[0]) > ARENA_HALF - r or abs(p[1]) > ARENA_HALF - r or np.hypot(*p) < r + START_CLEARANCE
                or np.hypot(*(p - target)) < r + GOAL_CLEARANCE):
            continue
        if all(np.hypot(*(p - xy[j])) >= r + POOL_RADII[j] + GAP for j in placed):
            xy[k] = p
            placed.append(k)
            return True
    return False


def check_family(task: str, family: str) -> str:
    """``family`` if ``task`` has it (:data:`ARENA_FAMILIES` for ``search``, ``open`` for ``obstacles``), else
    ``ValueError`` naming the valid ones."""
    valid = ARENA_FAMILIES if task == "search" else ARENA_FAMILIES[:1]
    if family not in valid:
        raise ValueError(f"unknown arena family {family!r} for the {task} task; valid: {', '.join(valid)}")
    return family


def _draw_occluded(random: np.random.RandomState) -> Layout:
    """An ``occluded``-family search layout drawn from ``random`` (module docstring)."""
    n = len(OBSTACLE_POOL)
    names = [name for name, _, _ in OBSTACLE_POOL]
    angle = random.choice([-1.0, 1.0]) * random.uniform(math.radians(60.0), math.pi)
    direction = np.array([math.cos(angle), math.sin(angle)])
    target = random.uniform(1.6, 2.6) * direction
    yaw = random.uniform(-math.pi, math.pi, size=n)
    xy = np.zeros((n, 2))
    placed: list[int] = []
    wall = names.index(OCCLUDER)
    if random.uniform() < OCCLUDED_FRACTION:  # across the line of sight, its long axis along the normal
        normal = np.array([-direction[1], direction[0]])
        xy[wall] = random.uniform(0.45, 0.65) * target + random.uniform(-0.2, 0.2) * normal
        yaw[wall] = angle + math.pi / 2.0
        placed.append(wall)

    def anywhere():
        return random.uniform(-ARENA_HALF, ARENA_HALF, size=2)

    def around():
        a = random.uniform(-math.pi, math.pi)
        return random.uniform(0.7, 2.5) * np.array([math.cos(a), math.sin(a)])

    for k in random.permutation(n):
        k = int(k)
        if k not in placed:
            _place(k, around if names[k] in DISTRACTORS else anywhere, placed, xy, target)
    active = np.zeros(n, dtype=bool)
    active[placed] = True
    parked = np.stack([PARKED + 2.0 * np.arange(n), np.full(n, PARKED)], axis=1)
    obstacles = np.concatenate([np.where(active[:, None], xy, parked), yaw[:, None]], axis=1)
    return Layout(obstacles=obstacles, active=active, target=target, family="occluded")


def draw_layout(task: str, random: np.random.RandomState, family: str = "open") -> Layout:
    """The layout of ``task`` in the arena ``family`` drawn from ``random`` (module docstring); the ``open``
    family's draws are those of every earlier version."""
    if task == "search" and check_family(task, family) == "occluded":
        return _draw_occluded(random)
    n = len(OBSTACLE_POOL)
    xy = np.zeros((n, 2))
    if task == "obstacles":
        angle, distance = random.uniform(-math.pi, math.pi), random.uniform(2.0, 3.0)
        target = distance * np.array([math.cos(angle), math.sin(angle)])
        normal = np.array([-target[1], target[0]]) / distance
        order = random.permutation(n)
        near_path = {int(k) for k in order[:5]}
        chosen = order
    elif task == "search":
        angle = random.choice([-1.0, 1.0]) * random.uniform(math.radians(60.0), math.pi)
        target = random.uniform(1.0, 2.5) * np.array([math.cos(angle), math.sin(angle)])
        chosen, near_path, normal = random.permutation(n)[:4], set(), np.zeros(2)
    else:
        raise ValueError(f"unknown arena task {task!r}; valid: obstacles, search")
    check_family(task, family)
    placed: list[int] = []

    def near():
        return random.uniform(0.2, 0.8) * target + random.uniform(-0.4, 0.4) * normal

    def anywhere():
        return random.uniform(-ARENA_HALF, ARENA_HALF, size=2)

    for k in chosen:
        k = int(k)
        if not (k in near_path and _place(k, near, placed, xy, target)):
            _place(k, anywhere, placed, xy, target)
    active = np.zeros(n, dtype=bool)
    active[placed] = True
    yaw = random.uniform(-math.pi, math.pi, size=n)
    parked = np.stack([PARKED + 2.0 * np.arange(n), np.full(n, PARKED)], axis=1)
    obstacles = np.concatenate([np.where(active[:, None], xy, parked), yaw[:, None]], axis=1)
    return Layout(obstacles=obstacles, active=active, target=target)


def apply_layout(model: mujoco.MjModel, layout: Layout) -> None:
    """Move the pool bodies and the target of ``model`` (an arena model) to ``layout`` and colour the pool as
    its family does (:data:`DISTRACTORS` in the ``occluded`` family, :data:`POOL_RGBA` otherwise)."""
    for k, (name, _, _) in enumerate(OBSTACLE_POOL):
        body = model.body(name)
        x, y, yaw = layout.obstacles[k]
        body.pos[:] = (x, y, OBSTACLE_HALF_HEIGHT)
        body.quat[:] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        rgba = DISTRACTORS.get(name, POOL_RGBA[k]) if layout.family == "occluded" else POOL_RGBA[k]
        model.geom(f"{name}_geom").rgba[:] = rgba
    model.body("target").pos[:] = (*layout.target, 0.0)


class ArenaTask(Walk):
    """``Walk`` in the arena of ``kind`` (``obstacles`` / ``search``) and ``family`` (:data:`ARENA_FAMILIES`):
    module docstring.

    The command stays the task's (fixed ``[0, 0]`` by default): a behaviour writes it for the
    locomotion controller. ``layout`` is the episode's :class:`Layout`; ``family`` may be changed between
    episodes (:func:`set_arena_family`)."""

    def __init__(self, kind: str, config=None, random: int | np.random.RandomState | None = None,
                 family: str = "open") -> None:
        if kind not in ("obstacles", "search"):
            raise ValueError(f"unknown arena task {kind!r}; valid: obstacles, search")
        super().__init__(config, random=random)
        self.kind = kind
        self.family = check_family(kind, family)
        self.layout: Layout | None = None
        self._columns: tuple[int, np.ndarray] | None = None
        self._physics: MePedPhysics | None = None

    @property
    def target(self) -> np.ndarray:
        """World xy of this episode's goal (obstacles) or ball (search)."""
        if self.layout is None:
            raise RuntimeError("no episode yet: reset the environment first")
        return self.layout.target.copy()

    def initialize_episode(self, physics: MePedPhysics) -> None:
        self.layout = draw_layout(self.kind, self.random, self.family)
        apply_layout(physics.model.ptr, self.layout)
        self._columns = sensor_columns(physics.model.ptr)
        self._physics = physics
        super().initialize_episode(physics)

    def extra_observation(self, physics: MePedPhysics) -> dict[str, np.ndarray]:
        """``beacon`` or ``object_privileged``, ``success`` and ``collision`` of the current state."""
        d = physics.data.ptr
        beacon = body_frame_beacon(d.qpos[0:3], d.qpos[3:7], self.target)
        key = "beacon" if self.kind == "obstacles" else "object_privileged"
        return {key: beacon, "success": np.array([is_success(self.kind, beacon)]),
                "collision": np.array([collisions(d.sensordata, self._columns)])}

    def observation_from_vector(self, vector: np.ndarray) -> collections.OrderedDict:
        observation = super().observation_from_vector(vector)
        observation.update(self.extra_observation(self._physics))
        return observation


def set_arena_family(env: Any, family: str | Sequence[str], seed: int) -> None:
    """Make the robots of the search env ``env`` (a ``make_env("search", ...)`` env, transformed or not) draw
    their layouts from the arena ``family`` (:data:`ARENA_FAMILIES`; or one family per robot), reseeded with
    ``seed`` (robot ``i``: ``seed + i``, as ``make_env`` seeds) so their layouts are those of that seed from the
    first episode on. All ``open`` leaves ``env`` untouched (its draws are a fresh env's). ``ValueError`` for an
    unknown family, a family list of another length or a non-search env."""
    base = env.base_env if hasattr(env, "base_env") else env
    task = base.robots[0].task
    if not isinstance(task, ArenaTask) or task.kind != "search":
        raise ValueError("set_arena_family: arena families are the search task's")
    families = [family] * len(base.robots) if isinstance(family, str) else list(family)
    if len(families) != len(base.robots):
        raise ValueError(f"set_arena_family: {len(families)} families for {len(base.robots)} robots")
    for name in families:
        check_family("search", name)
    if all(name == robot.task.family == "open" for name, robot in zip(families, base.robots, strict=True)):
        return
    for name, robot in zip(families, base.robots, strict=True):
        robot.task.family = name
    env.set_seed(int(seed))


class ArenaObservations(Transform):
    """Adds the arena keys (module docstring) to a ``MePedEnv`` of an arena task, per robot, from the
    batch's state: the base pose in the observation, each robot's target (read at its reset) and the
    contact sensors in the batch's ``sensordata``."""

    def __init__(self, kind: str) -> None:
        if kind not in ("obstacles", "search"):
            raise ValueError(f"unknown arena task {kind!r}; valid: obstacles, search")
        self.kind = kind
        self.key = "beacon" if kind == "obstacles" else "object_privileged"
        super().__init__(in_keys=["base_pos", "base_quat"], out_keys=[self.key, "success", "collision"])
        self._targets: np.ndarray | None = None
        self._columns: tuple[int, np.ndarray] | None = None

    def _base(self) -> Any:
        return self.parent.base_env

    def _add(self, tensordict: TensorDictBase) -> TensorDictBase:
        base = self._base()
        pos = base.batch.bind("qpos")[:, 0:3]
        quat = base.batch.bind("qpos")[:, 3:7]
        beacon = body_frame_beacon(pos, quat, self._targets)
        sensordata = base.batch.bind("sensordata")
        if self._columns is None:  # every robot's model has the same sensors
            self._columns = sensor_columns(base.robots[0].physics.model.ptr)
        columns = self._columns
        tensordict.set(self.key, torch.as_tensor(beacon, dtype=torch.float32))
        tensordict.set("success", torch.as_tensor(is_success(self.kind, beacon))[:, None])
        tensordict.set("collision", torch.as_tensor(collisions(sensordata, columns))[:, None])
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        self._targets = np.stack([robot.task.target for robot in self._base().robots])
        return self._add(tensordict_reset)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._add(next_tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        n = observation_spec.shape[0]
        observation_spec[self.key] = Unbounded(shape=(n, 3), dtype=torch.float32)
        observation_spec["success"] = Categorical(n=2, shape=(n, 1), dtype=torch.bool)
        observation_spec["collision"] = Categorical(n=2, shape=(n, 1), dtype=torch.bool)
        return observation_spec
