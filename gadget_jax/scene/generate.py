"""Seeded scene generators: the three paper-style families (``spheres``, ``bin``, ``shelf``) and the
five task families with grasp goals (``tabletop``, ``tabletop_under``, ``crate``, ``cage``,
``bookshelf``).

All scenes are in the robot base frame (= the MuJoCo world of the arm's MJCF: base at the origin,
z up, the arm facing +x at zero yaw), metres. They are robot-agnostic: the four arms (Panda,
Kinova Gen3 7/6-DoF, UR5) have their base at the origin and a reach of ~0.85-0.9 m from a
shoulder at z = 0.16-0.33 m, so one scene distribution serves all of them.

Every family keeps a **base keep-out** free: no obstacle comes within `BASE_KEEPOUT_RADIUS` of the
vertical segment ``{(0, 0, z): z <= BASE_KEEPOUT_TOP}``. This holds the welded base links (the
Panda's base spheres lie within 0.13 m of the z axis at z = 0.085, the Gen3's within 0.056 m up to
z = 0.22) and the shoulders (up to z = 0.33) clear for every arm.

Generation is host-side numpy (like file I/O): `numpy.random.default_rng` seeded by
``SeedSequence(entropy=seed, spawn_key=(family_tag,))``, so the same ``(family, seed)`` always
gives the identical scene and the families draw from independent streams.

Besides the scene, the ``bin`` and ``shelf`` families return `GoalRegion` boxes (the bin interior,
each shelf compartment) inside which a problem sampler can draw TCP targets.

The task families (`TASK_FAMILIES`) return `GraspTarget` goals instead: one per graspable object
(or, for the cage, per opening), the TCP inside the object `GRASP_DEPTH` (3 cm) behind the face
the hand comes from, the approach from the top ``(0, 0, -1)`` or horizontal (fingers closing
horizontally), every TCP within `GRASP_REACH` (0.80 m) of the shoulder; `gadget_jax.planning.problems`
allows the gripper bodies to touch that object (``allowed_contacts``) and draws half the starts at
random, half ready-like (`start_mode`). Objects are upright boxes (half sizes 2-5 cm) and cylinders
(radius 2-4.5 cm), 2-12 cm half height unless a family caps it, standing on their surface 2 cm apart.
Structures stand on a floor at `FLOOR_Z` (-0.30 m), keep the base keep-out plus 3 cm, and stay
inside the default voxel grid (`GRID_HALF`, `GRID_TOP`). Ranges (the constants below hold them):

* ``tabletop``: a table (top 0.40-0.70 m deep x 0.60-1.20 m wide x 2-5 cm, top surface at z =
  -0.10..0.25 m, near edge 0.26-0.40 m from the z axis, centre within +-30 deg of +x, yaw +-15 deg,
  four 4-8 cm square legs) with 3-12 objects; objects of half height >= 6 cm are grasped from the
  side (approach from the base axis towards them), the others from the top.
* ``tabletop_under``: the table plus a board (1.5-3 cm thick, 0.26-0.42 m clear above the table,
  0.25-0.45 m deep from the far edge, 50-100 % of the width) on four posts (radius 1-2 cm); 1-4
  objects under it, within 18 cm of its near edge, are the targets (side grasps); the rest stand in
  front, outside a 0.30 m lane from the base axis to each target.
* ``crate``: an open crate (outer 0.28-0.56 m square-ish, each wall 0.10-0.35 m tall, walls 0.5-4 cm,
  floor 1-2 cm, floor underside at z = -0.05..0.20 m, random yaw, centre within +-60 deg, far corner
  <= 0.85 m from the axis) with 1-6 objects (half height 2-8 cm), top grasps.
* ``cage``: a stand (top at z = -0.05..0.25 m, centre 0.45-0.62 m away within +-60 deg, front facing
  the robot +-30 deg) with one object (half height 4-8 cm) enclosed by panels (0.5-2 cm) or bars
  (radius 4-10 mm, 3-6 cm apart) on the back, sides and roof, interior 0.28-0.44 m square-ish x
  0.22-0.36 m; one or two of front / top / left / right open; a grasp through each opening along its
  inward normal.
* ``bookshelf``: a shelf 0.40-1.20 m wide (interior), 0.20-0.45 m deep, 1-5 boards (2-6 compartments
  0.18-0.40 m tall, top below 1.33 m), every board 1-4 cm thick, underside at z = -0.30..0.10 m,
  front 0.40-0.60 m from the axis within +-60 deg, facing the robot +-15 deg; 0-4 objects per
  compartment within 18 cm of the front edge (half height >= 4 cm, 10 cm below the next board),
  grasped along the shelf's depth axis.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import Any

import numpy as np

from gadget_jax.errors import SceneError
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.primitives import Box, Cylinder, Obstacle, Scene, Sphere

FAMILIES = ("spheres", "bin", "shelf")  # the paper-style families (Table 1)
TASK_FAMILIES = ("tabletop", "tabletop_under", "crate", "cage", "bookshelf")  # grasp goals (docs/families.md)
COMPOSED_FAMILIES = ("composed",)  # furniture and clutter composed around the arm (gadget_jax.scene.compose)
ALL_FAMILIES = FAMILIES + TASK_FAMILIES + COMPOSED_FAMILIES
# fixed forever: changing one changes every scene of that family
_FAMILY_TAGS = {"spheres": 1, "bin": 2, "shelf": 3, "tabletop": 4, "tabletop_under": 5, "crate": 6, "cage": 7,
                "bookshelf": 8, "composed": 9}

BASE_KEEPOUT_RADIUS = 0.22  # m, horizontal clearance from the z axis ...
BASE_KEEPOUT_TOP = 0.45  # m, ... below this height (above it, clearance from the point (0, 0, top))
SHOULDER = (0.0, 0.0, 0.333)  # m, the Panda's shoulder (highest of the four arms); reach is measured from it

# spheres family
NUM_SPHERES = (10, 16)  # inclusive
SPHERE_RADIUS = (0.05, 0.15)  # m
SPHERE_REACH = (0.30, 0.85)  # m, distance of a centre from SHOULDER
SPHERE_AZIMUTH = 2.0 * math.pi / 3.0  # rad, |atan2(y, x)| of a centre at most this (front 240 deg)
_SPHERE_BOX = ((-0.9, 0.9), (-0.9, 0.9), (0.0, 1.2))  # m, proposal volume for rejection sampling

# bin family
BIN_HALF_WIDTH = (0.125, 0.225)  # m, outer half size along the bin's x and y (0.25-0.45 m wide)
BIN_HEIGHT = (0.15, 0.30)  # m, outer height (floor bottom to rim)
BIN_WALL = (0.01, 0.02)  # m, wall and floor thickness
BIN_BASE_Z = (0.0, 0.15)  # m, height of the floor's underside (on or above the base plane)
BIN_AZIMUTH = math.pi / 3.0  # rad, |azimuth| of the bin centre
BIN_FAR = 0.85  # m, the bin's far edge stays within this horizontal distance of the z axis
BIN_MAX_OBJECTS = 4
_BIN_CLEARANCE = 0.03  # m, extra gap between the keep-out and the bin's footprint

# shelf family
SHELF_WIDTH = (0.45, 0.80)  # m, interior width
SHELF_DEPTH = (0.28, 0.40)  # m, interior depth (>= 0.25 m so the Panda hand fits in)
SHELF_COMPARTMENT_HEIGHT = (0.22, 0.30)  # m, clear height of a compartment (hand ~0.2 m across)
SHELF_BOARD = (0.015, 0.025)  # m, board thickness
SHELF_PLANKS = (2, 4)  # inclusive: intermediate planks, so 3-5 compartments
SHELF_FRONT = (0.36, 0.52)  # m, distance of the front face's centre from the z axis
SHELF_AZIMUTH = math.pi / 3.0  # rad, |azimuth| of the front face's centre
SHELF_YAW_JITTER = math.pi / 12.0  # rad, deviation of the shelf's facing from straight at the robot
SHELF_TCP_Z = (-0.1, 0.9)  # m, compartment centres lie in this height band (horizontal reach)
SHELF_REACH = 0.80  # m, every compartment centre lies within this distance of SHOULDER
SHELF_BASE_Z = (-0.3, 0.3)  # m, height of the shelf's underside (floor-standing below a raised base is fine)

REGION_MARGIN = 0.02  # m, goal regions stay this far inside the free interior they describe
_MAX_TRIES = 10_000

# ---- task families: grasp goals on everyday structures --------------------------------
# shared by every task family
FLOOR_Z = -0.30  # m, the floor that legs, posts and stands rest on (the voxel grid starts at -0.315)
GRID_HALF = 1.0  # m, every obstacle corner stays within |x|, |y| <= this (the voxel grid spans 1.035)
GRID_TOP = 1.33  # m, ... and below this height (the grid ends at 1.365)
STRUCTURE_CLEARANCE = 0.03  # m, extra gap between the base keep-out and a structure's footprint
OBJECT_HALF_WIDTH = (0.02, 0.05)  # m, box object half sizes along its own x and y
OBJECT_RADIUS = (0.02, 0.045)  # m, cylinder object radius
OBJECT_HALF_HEIGHT = (0.02, 0.12)  # m, half height of a standing object (capped per family)
OBJECT_GAP = 0.02  # m, min gap between the footprint circles of two objects (and a post)
OBJECT_EDGE = 0.02  # m, objects stand at least this far inside a surface's edges
TALL_HALF_HEIGHT = 0.06  # m, a tabletop object this tall (half height) or more is grasped from the side
GRASP_DEPTH = 0.03  # m, the TCP lies this far inside the face the hand comes from (or at the centre)
GRASP_BELOW_TOP = 0.04  # m, a side grasp holds the object this far below its top (not below its centre)
GRASP_REACH = 0.80  # m, every grasp TCP lies within this distance of SHOULDER
SIDE_ROLL_JITTER = math.pi / 12.0  # rad, a side grasp's roll: fingers closing horizontally +- this
SIDE_GRASP_LIFT = 0.05  # m, a side grasp's TCP is at least this far above the object's bottom (the hand's
# spheres reach 2.2 cm below it, the wrist more)
SIDE_MIN_HALF_HEIGHT = 0.04  # m, objects that are grasped only from the side are at least this tall (half)

# tabletop / tabletop_under: a table in front of the arm, objects standing on it
TABLE_NEAR = (0.26, 0.40)  # m, distance of the table's near edge (centre) from the z axis
TABLE_DEPTH = (0.40, 0.70)  # m, extent along the direction away from the robot
TABLE_WIDTH = (0.60, 1.20)  # m, extent across it
TABLE_TOP_Z = (-0.10, 0.25)  # m, height of the table's top surface
TABLE_THICKNESS = (0.02, 0.05)  # m, top board thickness
TABLE_LEG = (0.02, 0.04)  # m, half size of the square legs (from FLOOR_Z to the board's underside)
TABLE_AZIMUTH = math.pi / 6.0  # rad, |azimuth| of the table centre
TABLE_YAW_JITTER = math.pi / 12.0  # rad, the table's facing deviates this much from straight at the robot
TABLE_OBJECTS = (3, 12)  # inclusive; objects that do not fit after `_PLACE_TRIES` draws are dropped (>= 3 kept)
# tabletop_under: a shelf board on four posts over the table's far part
UNDER_CLEARANCE = (0.26, 0.42)  # m, clear height between the table top and the board's underside
UNDER_DEPTH = (0.25, 0.45)  # m, board extent along the table depth (from the table's far edge inwards)
UNDER_WIDTH_FRACTION = (0.5, 1.0)  # of the table width
UNDER_BOARD = (0.015, 0.03)  # m, board thickness
UNDER_POST_RADIUS = (0.01, 0.02)  # m, cylinder posts at the board's corners, standing on the table
UNDER_HAND_ROOM = 0.10  # m, an object under the board is at least this much lower than the clearance
UNDER_REACH_IN = 0.18  # m, objects under the board stand within this of its near edge (the wrist stays outside)
UNDER_POST_ROOM = 0.08  # m, objects under the board keep this much more from a post (room for the hand)
UNDER_LANE = 0.15  # m, half width of the lane from the base axis to each object under the board that the
# objects in front of the board keep clear (the arm reaches in along it)

# crate: an open crate, objects standing inside
CRATE_HALF_WIDTH = (0.14, 0.28)  # m, outer half size along the crate's x and y
CRATE_WALL_HEIGHT = (0.10, 0.35)  # m, height of each wall above the floor's top (drawn per wall)
CRATE_WALL = (0.005, 0.04)  # m, wall thickness (one per crate; the floor is 1-2 cm)
CRATE_FLOOR = (0.01, 0.02)  # m
CRATE_BASE_Z = (-0.05, 0.20)  # m, height of the floor's underside
CRATE_AZIMUTH = math.pi / 3.0  # rad, |azimuth| of the crate centre
CRATE_FAR = 0.85  # m, the crate's far corner stays within this horizontal distance of the z axis
CRATE_OBJECTS = (1, 6)  # inclusive (objects that do not fit are dropped, >= 1 kept)
CRATE_OBJECT_HALF_HEIGHT = (0.02, 0.08)  # m

# cage: a stand with one object, panels or bars around it, one or two openings
CAGE_HALF_WIDTH = (0.14, 0.22)  # m, interior half size along the cage's x and y
CAGE_HEIGHT = (0.22, 0.36)  # m, interior height (stand top to the roof's underside)
CAGE_PANEL = (0.005, 0.02)  # m, panel thickness
CAGE_BAR_RADIUS = (0.004, 0.010)  # m
CAGE_BAR_GAP = (0.03, 0.06)  # m, clear gap between neighbouring bars (the hand, ~0.2 m wide, cannot pass)
CAGE_STAND_Z = (-0.05, 0.25)  # m, height of the stand's top (a box from FLOOR_Z)
CAGE_DISTANCE = (0.45, 0.62)  # m, horizontal distance of the cage centre from the z axis
CAGE_AZIMUTH = math.pi / 3.0  # rad, |azimuth| of the cage centre
CAGE_YAW_JITTER = math.pi / 6.0  # rad, deviation of the front opening's facing from straight at the robot
CAGE_OPENINGS = ("front", "top", "left", "right")  # 1 or 2 of these are open (front faces the robot)
CAGE_OBJECT_HALF_HEIGHT = (0.04, 0.08)  # m (side grasps: >= SIDE_MIN_HALF_HEIGHT)
CAGE_OBJECT_OFFSET = 0.03  # m, the object stands within this of the stand's centre (each axis)

# bookshelf: free-standing shelves of any proportion, objects on the boards
BOOKSHELF_WIDTH = (0.40, 1.20)  # m, interior width
BOOKSHELF_DEPTH = (0.20, 0.45)  # m, interior depth
BOOKSHELF_BOARD = (0.01, 0.04)  # m, board thickness (sides, back, boards)
BOOKSHELF_BOARDS = (1, 5)  # inclusive: intermediate boards, so 2-6 compartments
BOOKSHELF_COMPARTMENT_HEIGHT = (0.18, 0.40)  # m, clear height (capped so the shelf stays below GRID_TOP)
BOOKSHELF_BASE_Z = (-0.30, 0.10)  # m, height of the shelf's underside
BOOKSHELF_FRONT = (0.40, 0.60)  # m, distance of the front face's centre from the z axis
BOOKSHELF_AZIMUTH = math.pi / 3.0  # rad
BOOKSHELF_YAW_JITTER = math.pi / 12.0  # rad
BOOKSHELF_OBJECTS = (0, 4)  # inclusive, per compartment (at least one reachable target per shelf)
BOOKSHELF_FRONT_ZONE = 0.18  # m, objects stand within this depth of the front edge
BOOKSHELF_HAND_ROOM = 0.10  # m, an object is at least this much lower than its compartment
_PLACE_TRIES = 200  # draws per object before it is dropped
_SCENE_TRIES = 1000  # whole-structure redraws (reach, grid, at least one target)


@dataclasses.dataclass(frozen=True)
class GoalRegion:
    """An oriented box of TCP targets, e.g. a bin interior or a shelf compartment.

    Attributes:
        name: e.g. ``bin_interior`` or ``shelf_compartment_0``.
        center: (3,) box centre in the scene (robot base) frame, m.
        half_extents: (3,) half sizes along the box's local axes, m.
        quaternion: [w, x, y, z] world-from-region rotation.
        approach: (3,) unit vector in the scene frame along which the hand enters the region
            (from the opening inwards): ``(0, 0, -1)`` for a bin, the shelf's depth axis for a shelf.
    """

    name: str
    center: tuple[float, float, float]
    half_extents: tuple[float, float, float]
    quaternion: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    approach: tuple[float, float, float] = (0.0, 0.0, -1.0)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "center": list(self.center), "half_extents": list(self.half_extents),
                "quaternion": list(self.quaternion), "approach": list(self.approach)}

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether points (..., 3) in the scene frame lie inside the region (bool (...,))."""
        local = (np.asarray(points, float) - np.asarray(self.center)) @ quat_to_mat_np(self.quaternion)
        return np.all(np.abs(local) <= np.asarray(self.half_extents) + 1e-12, axis=-1)

    def sample(self, rng: np.random.Generator, num: int) -> np.ndarray:
        """`num` points drawn uniformly inside the region, (num, 3) in the scene frame, m."""
        local = rng.uniform(-1.0, 1.0, (num, 3)) * np.asarray(self.half_extents)
        return np.asarray(self.center) + local @ quat_to_mat_np(self.quaternion).T


@dataclasses.dataclass(frozen=True)
class GraspTarget:
    """A grasp of one obstacle (the task families' goals): the TCP at `position` with its z axis along
    `approach`, the hand and fingers allowed to touch `obstacle` (`gadget_jax.planning.problems` turns this into
    the problem's ``allowed_contacts``).

    Attributes:
        name: e.g. ``grasp_table_obj_3`` or ``grasp_cage_obj_front``.
        obstacle: name of the grasped obstacle in the scene.
        position: (3,) TCP target in the scene frame, m: inside the object, `GRASP_DEPTH` behind the
            face the hand comes from (at the centre if the object is thinner).
        approach: (3,) unit vector along which the hand moves in: ``(0, 0, -1)`` for a top grasp,
            horizontal for a side grasp.
        rolls: TCP rolls about `approach`, rad, around which a goal is drawn (+- `SIDE_ROLL_JITTER`);
            empty: any roll. Side grasps use (0, pi): the fingers close horizontally.
    """

    name: str
    obstacle: str
    position: tuple[float, float, float]
    approach: tuple[float, float, float]
    rolls: tuple[float, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "obstacle": self.obstacle, "position": list(self.position),
                "approach": list(self.approach), "rolls": list(self.rolls)}

    def sample_roll(self, rng: np.random.Generator) -> float:
        """A TCP roll about the approach axis, rad (see `rolls`)."""
        if not self.rolls:
            return float(rng.uniform(-math.pi, math.pi))
        base = self.rolls[int(rng.integers(len(self.rolls)))]
        return float(base + rng.uniform(-SIDE_ROLL_JITTER, SIDE_ROLL_JITTER))


Target = GoalRegion | GraspTarget


def start_mode(family: str) -> str:
    """How `gadget_jax.planning.problems.sample_problem` draws starts for a family: ``random`` (uniform valid
    configurations: spheres, bin, shelf), ``mixed`` (the task families: half random, half ready-like
    poses near the robot's home configuration, chosen per problem) or ``varied`` (the composed family: a
    third previous-grasp starts, the arm where it grasped another target of the scene, the rest half
    random, half ready-like; `gadget_jax.planning.problems.PREVIOUS_GRASP_SHARE`)."""
    if family not in _FAMILY_TAGS:
        raise SceneError(f"unknown scene family {family!r}; allowed: {ALL_FAMILIES}")
    return "varied" if family in COMPOSED_FAMILIES else "mixed" if family in TASK_FAMILIES else "random"


# ---------------------------------------------------------------------------------------------
# Public API


def generate_scene_with_regions(family: str, seed: int) -> tuple[Scene, tuple[Target, ...]]:
    """Generate a scene of a family and its goal regions (or, for the task families, grasp targets).

    Args:
        family: one of `ALL_FAMILIES`.
        seed: a non-negative integer; the same ``(family, seed)`` gives the identical scene.

    Returns:
        (scene, targets): the obstacles in the robot base frame and the goal targets: `GoalRegion`
        boxes for bin and shelf, `GraspTarget` grasps for the task families, empty for ``spheres``.

    Raises:
        SceneError: unknown family or a seed that is not a non-negative integer.
    """
    rng = _rng(family, seed)
    if family == "spheres":
        return _spheres(rng), ()
    if family == "bin":
        return _bin(rng)
    if family == "shelf":
        return _shelf(rng)
    return _TASK_GENERATORS[family](rng)


def generate_scene(family: str, seed: int) -> Scene:
    """The scene of `generate_scene_with_regions` (see there)."""
    return generate_scene_with_regions(family, seed)[0]


def goal_regions(family: str, seed: int) -> tuple[Target, ...]:
    """The goal regions of `generate_scene_with_regions` (see there)."""
    return generate_scene_with_regions(family, seed)[1]


def base_clearance(o: Obstacle) -> float:
    """A lower bound on the distance (m) of an obstacle from the base keep-out axis segment
    ``{(0, 0, z): z <= BASE_KEEPOUT_TOP}``; generated obstacles have at least `BASE_KEEPOUT_RADIUS`.

    Exact for spheres; for boxes rotated only about z and upright cylinders, the horizontal distance
    from the z axis to their footprint (exact if their bottom is below `BASE_KEEPOUT_TOP`); a bounding
    sphere otherwise.
    """
    p = np.asarray(o.position, float)
    if isinstance(o, Box):
        rot = quat_to_mat_np(o.quaternion)
        half = np.asarray(o.half_extents)
        if np.allclose(rot[2], [0.0, 0.0, 1.0]):
            local = rot[:2, :2].T @ -p[:2]  # the z axis in the box's frame
            return float(np.linalg.norm(np.maximum(np.abs(local) - half[:2], 0.0)))
        radius = float(np.linalg.norm(half))
    elif isinstance(o, Cylinder):
        if abs(quat_to_mat_np(o.quaternion)[2, 2]) >= 1.0 - 1e-12:  # upright: its footprint is a disc
            return max(float(np.linalg.norm(p[:2])) - o.radius, 0.0)
        radius = math.hypot(o.radius, o.half_length)
    else:
        radius = o.radius
    nearest = np.array([0.0, 0.0, min(p[2], BASE_KEEPOUT_TOP)])
    return float(np.linalg.norm(p - nearest) - radius)


# ---------------------------------------------------------------------------------------------
# Families


def _rng(family: str, seed: int) -> np.random.Generator:
    if family not in _FAMILY_TAGS:
        raise SceneError(f"unknown scene family {family!r}; allowed: {ALL_FAMILIES}")
    if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or seed < 0:
        raise SceneError(f"seed must be a non-negative integer, got {seed!r}")
    return np.random.default_rng(np.random.SeedSequence(entropy=int(seed), spawn_key=(_FAMILY_TAGS[family],)))


def _spheres(rng: np.random.Generator) -> Scene:
    """10-16 non-overlapping spheres, radius 0.05-0.15 m, centres 0.30-0.85 m from the shoulder,
    within +-120 deg of the +x axis, resting on or above the base plane, clear of the base keep-out.

    Why these numbers: radii of 5-15 cm are the scale of MPD/MPNet-style sphere worlds relative to a
    ~0.85 m arm. Centres beyond ~0.85 m are out of reach and would only waste obstacles; closer
    than 0.3 m they would sit on the arm's own folded configurations. Non-overlap keeps the count
    meaningful (overlapping spheres merge into fewer, larger blobs). Measured on seeds 0-19 with
    random self-collision-free start/goal pairs: ~70 % (Panda) to ~80 % (Gen3, UR5) of such
    configurations are obstacle-free, the straight joint-space line between two of them collides
    in 50-85 % of pairs, and RRTConnect solves 40/40 queries per arm, so problems stay solvable
    but not trivial. The back sector (|azimuth| > 120 deg) stays free, as behind a real arm.
    """
    num = int(rng.integers(NUM_SPHERES[0], NUM_SPHERES[1] + 1))
    shoulder = np.asarray(SHOULDER)
    lo, hi = np.array([b[0] for b in _SPHERE_BOX]), np.array([b[1] for b in _SPHERE_BOX])
    centres: list[np.ndarray] = []
    radii: list[float] = []
    for _ in range(_MAX_TRIES):
        if len(centres) == num:
            break
        r = float(rng.uniform(*SPHERE_RADIUS))
        c = rng.uniform(lo, hi)
        reach = float(np.linalg.norm(c - shoulder))
        ok = (c[2] - r >= 0.0 and SPHERE_REACH[0] <= reach <= SPHERE_REACH[1]
              and abs(math.atan2(c[1], c[0])) <= SPHERE_AZIMUTH
              and base_clearance(Sphere(tuple(c), r)) >= BASE_KEEPOUT_RADIUS
              and all(np.linalg.norm(c - c2) >= r + r2 for c2, r2 in zip(centres, radii, strict=True)))
        if ok:
            centres.append(c)
            radii.append(r)
    else:
        raise RuntimeError("spheres: could not place the spheres")  # pragma: no cover (volume is ample)
    return Scene(tuple(Sphere(position=_t(c), radius=r, name=f"sphere_{i}") for i, (c, r) in enumerate(zip(centres, radii, strict=True))))


def _bin(rng: np.random.Generator) -> tuple[Scene, tuple[GoalRegion, ...]]:
    """An open box (floor + four walls) with up to four small objects resting on its floor.

    Size 0.25-0.45 m square-ish, 0.15-0.30 m tall with 1-2 cm walls, yawed at random, its centre
    within +-60 deg of +x, as close as the keep-out allows plus 3 cm up to a far edge 0.85 m from
    the z axis (so a top-down TCP reaches the interior), floor underside at z = 0-0.15 m.
    Objects (spheres, yawed boxes, upright or lying cylinders) are at most 40 % of the interior
    height tall so that the goal region's centre stays free.
    """
    hx, hy = (float(v) for v in rng.uniform(*BIN_HALF_WIDTH, size=2))
    height = float(rng.uniform(*BIN_HEIGHT))
    t = float(rng.uniform(*BIN_WALL))
    z0 = float(rng.uniform(*BIN_BASE_Z))
    yaw = float(rng.uniform(-math.pi / 2, math.pi / 2))  # a rectangle is symmetric under a half turn
    footprint = math.hypot(hx, hy)
    near = footprint + BASE_KEEPOUT_RADIUS + _BIN_CLEARANCE
    rho = float(rng.uniform(near, max(near, BIN_FAR - footprint)))
    azimuth = float(rng.uniform(-BIN_AZIMUTH, BIN_AZIMUTH))
    frame = _Frame(np.array([rho * math.cos(azimuth), rho * math.sin(azimuth), z0]), yaw)

    wall_h = (height - t) / 2  # walls stand on the floor
    wall_z = t + wall_h
    parts = [
        frame.box("bin_floor", (0.0, 0.0, t / 2), (hx, hy, t / 2)),
        frame.box("bin_wall_0", (hx - t / 2, 0.0, wall_z), (t / 2, hy, wall_h)),
        frame.box("bin_wall_1", (-(hx - t / 2), 0.0, wall_z), (t / 2, hy, wall_h)),
        frame.box("bin_wall_2", (0.0, hy - t / 2, wall_z), (hx - t, t / 2, wall_h)),
        frame.box("bin_wall_3", (0.0, -(hy - t / 2), wall_z), (hx - t, t / 2, wall_h)),
    ]
    ix, iy, inner_h = hx - t, hy - t, height - t
    parts += _bin_objects(rng, frame, ix, iy, t, 0.4 * inner_h)
    z_lo, z_hi = t + 0.03, height  # TCP a few cm above the floor up to the rim
    region = GoalRegion(
        name="bin_interior",
        center=_t(frame.point((0.0, 0.0, (z_lo + z_hi) / 2))),
        half_extents=(ix - REGION_MARGIN, iy - REGION_MARGIN, (z_hi - z_lo) / 2),
        quaternion=frame.quat, approach=(0.0, 0.0, -1.0))
    return _checked(Scene(tuple(parts))), (region,)


def _bin_objects(rng: np.random.Generator, frame: _Frame, ix: float, iy: float, floor_top: float,
                 max_height: float) -> list[Obstacle]:
    """Up to `BIN_MAX_OBJECTS` non-overlapping objects on the bin floor (bin-frame footprint test)."""
    num = int(rng.integers(0, BIN_MAX_OBJECTS + 1))
    s_max = max(0.025, min(0.05, max_height / 2))  # largest half size
    placed: list[tuple[float, float, float]] = []  # (x, y, footprint radius)
    out: list[Obstacle] = []
    for _ in range(_MAX_TRIES):
        if len(out) == num:
            break
        kind = ("sphere", "box", "cylinder", "cylinder_lying")[int(rng.integers(4))]
        a, b, c = (float(v) for v in rng.uniform(0.02, s_max, size=3))
        obj_yaw = float(rng.uniform(-math.pi, math.pi))
        if kind == "sphere":
            foot, z = a, a
        elif kind == "box":
            foot, z = math.hypot(a, b), c
        elif kind == "cylinder":
            foot, z = a, c  # radius a, half length c
        else:
            foot, z = math.hypot(a, c), a  # lying: radius a, half length c
        if 2 * z > max_height or foot >= min(ix, iy):
            continue
        x, y = (float(v) for v in rng.uniform([-(ix - foot), -(iy - foot)], [ix - foot, iy - foot]))
        if any(math.hypot(x - px, y - py) < foot + pf for px, py, pf in placed):
            continue
        name, pos = f"bin_obj_{len(out)}", _t(frame.point((x, y, floor_top + z)))
        yaw_q = _yaw_quat(frame.yaw + obj_yaw)
        if kind == "sphere":
            out.append(Sphere(position=pos, radius=a, name=name))
        elif kind == "box":
            out.append(Box(position=pos, quaternion=yaw_q, half_extents=(a, b, c), name=name))
        elif kind == "cylinder":
            out.append(Cylinder(position=pos, quaternion=yaw_q, radius=a, half_length=c, name=name))
        else:  # axis along the yawed x: yaw, then a quarter turn about the local y axis
            out.append(Cylinder(position=pos, quaternion=_quat_mul(yaw_q, (math.sqrt(0.5), 0.0, math.sqrt(0.5), 0.0)),
                                radius=a, half_length=c, name=name))
        placed.append((x, y, foot))
    return out


def _shelf(rng: np.random.Generator) -> tuple[Scene, tuple[GoalRegion, ...]]:
    """A bookshelf (two sides, back, top, bottom, 2-4 planks) facing the robot.

    Interior 0.45-0.80 m wide and 0.28-0.40 m deep; compartments 0.22-0.30 m tall (capped so that
    all compartment centres fit the 1 m band `SHELF_TCP_Z` a horizontal TCP reaches); boards
    1.5-2.5 cm. The front face's centre is 0.36-0.52 m from the z axis within +-60 deg of +x,
    the shelf yawed to face the robot +-15 deg; its underside at z = -0.3..0.3 m (a floor-standing
    shelf may reach below the base plane of a raised robot). Placements that put a compartment
    centre more than `SHELF_REACH` from the shoulder are redrawn.
    """
    num_planks = int(rng.integers(SHELF_PLANKS[0], SHELF_PLANKS[1] + 1))
    num_comp = num_planks + 1
    t = float(rng.uniform(*SHELF_BOARD))
    width = float(rng.uniform(*SHELF_WIDTH))
    depth = float(rng.uniform(*SHELF_DEPTH))
    band = SHELF_TCP_Z[1] - SHELF_TCP_Z[0]
    # centre spacing is (h_i + h_{i+1}) / 2 + t, so h <= band / (num_comp - 1) - t keeps the span within the band
    h_max = min(SHELF_COMPARTMENT_HEIGHT[1], band / (num_comp - 1) - t)
    heights = [float(h) for h in rng.uniform(SHELF_COMPARTMENT_HEIGHT[0], h_max, size=num_comp)]
    total = sum(heights) + (num_comp + 1) * t
    z_lo = max(SHELF_BASE_Z[0], SHELF_TCP_Z[0] - (t + heights[0] / 2))
    z_hi = min(SHELF_BASE_Z[1], SHELF_TCP_Z[1] - (total - t - heights[-1] / 2))
    hw, hd, hh = width / 2, depth / 2, total / 2
    floors = [t + sum(heights[:i]) + i * t for i in range(num_comp)]  # top of the board below compartment i
    centres_z = [f + h / 2 for f, h in zip(floors, heights, strict=True)]
    # place the shelf (rejection): every compartment centre within SHELF_REACH of the shoulder
    for _ in range(_MAX_TRIES):
        z0 = float(rng.uniform(z_lo, max(z_lo, z_hi)))
        front = float(rng.uniform(*SHELF_FRONT))
        azimuth = float(rng.uniform(-SHELF_AZIMUTH, SHELF_AZIMUTH))
        yaw = azimuth + float(rng.uniform(-SHELF_YAW_JITTER, SHELF_YAW_JITTER))
        # shelf frame: origin at the front face's bottom centre, x into the shelf, y along its width
        frame = _Frame(np.array([front * math.cos(azimuth), front * math.sin(azimuth), z0]), yaw)
        reach = [np.linalg.norm(frame.point((hd, 0.0, z)) - np.asarray(SHOULDER)) for z in centres_z]
        if max(reach) <= SHELF_REACH:
            break
    else:
        raise RuntimeError("shelf: could not place the shelf within reach")  # pragma: no cover

    parts = [
        frame.box("shelf_side_0", (hd, hw + t / 2, hh), (hd, t / 2, hh)),
        frame.box("shelf_side_1", (hd, -(hw + t / 2), hh), (hd, t / 2, hh)),
        frame.box("shelf_back", (depth + t / 2, 0.0, hh), (t / 2, hw + t, hh)),
        frame.box("shelf_bottom", (hd, 0.0, t / 2), (hd, hw, t / 2)),
        frame.box("shelf_top", (hd, 0.0, total - t / 2), (hd, hw, t / 2)),
    ]
    parts += [frame.box(f"shelf_plank_{i}", (hd, 0.0, floors[i + 1] - t / 2), (hd, hw, t / 2)) for i in range(num_planks)]
    regions = tuple(
        GoalRegion(name=f"shelf_compartment_{i}", center=_t(frame.point((hd, 0.0, z))),
                   half_extents=(hd - REGION_MARGIN, hw - REGION_MARGIN, h / 2 - REGION_MARGIN),
                   quaternion=frame.quat, approach=_t(frame.rot[:, 0]))
        for i, (z, h) in enumerate(zip(centres_z, heights, strict=True)))
    return _checked(Scene(tuple(parts))), regions


# ---------------------------------------------------------------------------------------------
# Task families (grasp goals)


def _structure_ok(parts: list[Obstacle], clearance: float = STRUCTURE_CLEARANCE) -> bool:
    """Whether every part keeps the base keep-out (plus `clearance`) and stays inside the voxel grid."""
    for o in parts:
        if base_clearance(o) < BASE_KEEPOUT_RADIUS + clearance:
            return False
        lo, hi = _aabb(o)
        if max(abs(lo[0]), abs(lo[1]), abs(hi[0]), abs(hi[1])) > GRID_HALF or hi[2] > GRID_TOP:
            return False
    return True


def _aabb(o: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    """World axis-aligned bounding box (lo (3,), hi (3,)) of an obstacle."""
    p = np.asarray(o.position, float)
    if isinstance(o, Sphere):
        ext = np.full(3, o.radius)
    elif isinstance(o, Box):
        ext = np.abs(quat_to_mat_np(o.quaternion)) @ np.asarray(o.half_extents)
    else:
        rot = quat_to_mat_np(o.quaternion)
        axis = np.abs(rot[:, 2])
        ext = axis * o.half_length + o.radius * np.sqrt(np.maximum(1.0 - axis**2, 0.0))
    return p - ext, p + ext


def _half_height(o: Obstacle) -> float:
    """Half height of an upright box or cylinder."""
    return o.half_extents[2] if isinstance(o, Box) else o.half_length


def _standing_objects(rng: np.random.Generator, frame: _Frame, surface_z: float, x_range: tuple[float, float],
                      y_range: tuple[float, float], num: int, half_height: tuple[float, float], prefix: str,
                      avoid: list[tuple[float, float, float]], first_index: int = 0,
                      corridors: tuple[tuple[np.ndarray, np.ndarray, float], ...] = ()) -> list[Obstacle]:
    """Up to `num` upright boxes and cylinders standing on the plane z = `surface_z` of `frame`, their
    footprint discs inside the rectangle `x_range` x `y_range` (frame coordinates, m), `OBJECT_GAP`
    apart from each other and from the discs in `avoid` ((x, y, radius), extended in place), outside the
    `corridors` ((a (2,), b (2,), half width): segments in frame coordinates kept clear for a hand),
    clear of the base keep-out. An object that does not fit in `_PLACE_TRIES` draws is dropped."""
    out: list[Obstacle] = []
    for _ in range(num):
        for _ in range(_PLACE_TRIES):
            make, foot = _draw_object(rng, half_height)
            x = float(rng.uniform(x_range[0] + foot, x_range[1] - foot)) if x_range[1] - x_range[0] > 2 * foot else None
            y = float(rng.uniform(y_range[0] + foot, y_range[1] - foot)) if y_range[1] - y_range[0] > 2 * foot else None
            if x is None or y is None:
                continue
            if any(math.hypot(x - px, y - py) < foot + pr + OBJECT_GAP for px, py, pr in avoid):
                continue
            if any(_segment_distance(np.array([x, y]), a, b) < foot + w for a, b, w in corridors):
                continue
            o = make(frame, (x, y, surface_z), f"{prefix}{first_index + len(out)}")
            if base_clearance(o) < BASE_KEEPOUT_RADIUS:
                continue
            out.append(o)
            avoid.append((x, y, foot))
            break
    return out


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from a 2-D point p to the segment a-b."""
    ab = b - a
    u = float(np.clip((p - a) @ ab / max(float(ab @ ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + u * ab)))


def _draw_object(rng: np.random.Generator, half_height: tuple[float, float]):
    """Draw an upright box (half sizes `OBJECT_HALF_WIDTH`) or cylinder (radius `OBJECT_RADIUS`), half
    height in `half_height`, random yaw. Returns (make, foot): ``make(frame, (x, y, z_bottom), name)``
    builds it standing at that frame point; foot is its footprint radius, m."""
    is_box = bool(rng.uniform() < 0.5)
    if is_box:
        a, b = (float(v) for v in rng.uniform(*OBJECT_HALF_WIDTH, size=2))
        foot = math.hypot(a, b)
    else:
        a = b = float(rng.uniform(*OBJECT_RADIUS))
        foot = a
    h = float(rng.uniform(*half_height))
    obj_yaw = float(rng.uniform(-math.pi, math.pi))

    def make(frame: _Frame, at: tuple[float, float, float], name: str) -> Obstacle:
        pos, quat = _t(frame.point((at[0], at[1], at[2] + h))), _yaw_quat(frame.yaw + obj_yaw)
        if is_box:
            return Box(position=pos, quaternion=quat, half_extents=(a, b, h), name=name)
        return Cylinder(position=pos, quaternion=quat, radius=a, half_length=h, name=name)

    return make, foot


def _grasp(o: Obstacle, name: str, side: np.ndarray | None = None) -> GraspTarget | None:
    """The grasp of an upright box or cylinder: from the top (`side` None) or along the horizontal
    direction `side`; None if its TCP would lie beyond `GRASP_REACH` of the shoulder."""
    c = np.asarray(o.position, float)
    h = _half_height(o)
    top = c[2] + h
    if side is None:
        pos = np.array([c[0], c[1], top - min(h, GRASP_DEPTH)])
        approach, rolls = (0.0, 0.0, -1.0), ()
    else:
        a = np.array([side[0], side[1], 0.0]) / math.hypot(side[0], side[1])
        if isinstance(o, Box):
            rot = quat_to_mat_np(o.quaternion)
            w = abs(float(a @ rot[:, 0])) * o.half_extents[0] + abs(float(a @ rot[:, 1])) * o.half_extents[1]
        else:
            w = o.radius
        pos = c - a * max(0.0, w - GRASP_DEPTH)
        pos[2] = max(c[2], top - GRASP_BELOW_TOP, c[2] - h + SIDE_GRASP_LIFT)
        approach, rolls = _t(a), (0.0, math.pi)
    if np.linalg.norm(pos - np.asarray(SHOULDER)) > GRASP_REACH:
        return None
    return GraspTarget(name=name, obstacle=str(o.name), position=_t(pos), approach=approach, rolls=rolls)


def _radial(o: Obstacle) -> np.ndarray:
    """The horizontal direction from the base axis to an obstacle (a side grasp's approach)."""
    return np.array([o.position[0], o.position[1]])


def _tabletop(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """A table in front of the arm with 3-12 boxes and cylinders standing on it; grasp any reachable one."""
    return _table_scene(rng, under=False)


def _tabletop_under(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """The tabletop plus a board on four posts over the table's far part; grasp (from the side) an object
    standing under the board."""
    return _table_scene(rng, under=True)


def _table_scene(rng: np.random.Generator, under: bool) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """Table: top board 0.40-0.70 m deep, 0.60-1.20 m wide, 2-5 cm thick, its top at z = -0.10..0.25 m,
    near edge 0.26-0.40 m from the z axis, centre within +-30 deg of +x, yawed +-15 deg from facing the
    robot, four square legs (2-4 cm half size) to the floor at `FLOOR_Z`. Objects: upright boxes
    (half sizes 2-5 cm, half height 2-12 cm) and cylinders (radius 2-4.5 cm), 2 cm apart, 2 cm inside
    the edges. Objects at least `TALL_HALF_HEIGHT` tall are grasped from the side (approach from the
    base axis towards them), the others from the top. With ``under``: a board (1.5-3 cm, 0.26-0.42 m
    clear above the table, 0.25-0.45 m deep from the far edge, 50-100 % of the width) on four
    cylinder posts; 1-4 objects under it (at least 10 cm lower than the clearance, within 18 cm of its
    near edge, 8 cm further from the posts, half height >= 4 cm) are the targets, grasped from the
    side; the other objects stand in front of it, outside a 0.30 m wide lane from the base axis to
    each target. Placements where no object is reachable are redrawn."""
    for _ in range(_SCENE_TRIES):
        depth, width = float(rng.uniform(*TABLE_DEPTH)), float(rng.uniform(*TABLE_WIDTH))
        near, top_z = float(rng.uniform(*TABLE_NEAR)), float(rng.uniform(*TABLE_TOP_Z))
        th, leg = float(rng.uniform(*TABLE_THICKNESS)), float(rng.uniform(*TABLE_LEG))
        azimuth = float(rng.uniform(-TABLE_AZIMUTH, TABLE_AZIMUTH))
        yaw = azimuth + float(rng.uniform(-TABLE_YAW_JITTER, TABLE_YAW_JITTER))
        hx, hy = depth / 2, width / 2
        # frame: origin at the top surface's centre, x away from the robot, y along the width
        frame = _Frame(np.array([(near + hx) * math.cos(azimuth), (near + hx) * math.sin(azimuth), top_z]), yaw)
        leg_h = (top_z - th - FLOOR_Z) / 2
        parts: list[Obstacle] = [frame.box("table_top", (0.0, 0.0, -th / 2), (hx, hy, th / 2))]
        parts += [frame.box(f"table_leg_{i}", (sx * (hx - leg), sy * (hy - leg), -th - leg_h), (leg, leg, leg_h))
                  for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))]
        x_lo, x_hi, y_lo, y_hi = -hx + OBJECT_EDGE, hx - OBJECT_EDGE, -hy + OBJECT_EDGE, hy - OBJECT_EDGE
        avoid: list[tuple[float, float, float]] = []
        objects: list[Obstacle] = []
        targets: list[GraspTarget] = []
        num = int(rng.integers(TABLE_OBJECTS[0], TABLE_OBJECTS[1] + 1))
        if under:
            clear, bt = float(rng.uniform(*UNDER_CLEARANCE)), float(rng.uniform(*UNDER_BOARD))
            bd = min(float(rng.uniform(*UNDER_DEPTH)), depth - 0.15)
            bw = float(rng.uniform(*UNDER_WIDTH_FRACTION)) * width
            pr = float(rng.uniform(*UNDER_POST_RADIUS))
            y0 = float(rng.uniform(-(hy - bw / 2), hy - bw / 2))
            bx = hx - bd / 2
            parts.append(frame.box("under_board", (bx, y0, clear + bt / 2), (bd / 2, bw / 2, bt / 2)))
            for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
                px, py = bx + sx * (bd / 2 - pr), y0 + sy * (bw / 2 - pr)
                parts.append(Cylinder(position=_t(frame.point((px, py, clear / 2))), quaternion=frame.quat,
                                      radius=pr, half_length=clear / 2, name=f"under_post_{i}"))
                avoid.append((px, py, pr + UNDER_POST_ROOM))
            if not _structure_ok(parts):
                continue
            num_under = int(rng.integers(1, 5))
            hh = (SIDE_MIN_HALF_HEIGHT, min(OBJECT_HALF_HEIGHT[1], (clear - UNDER_HAND_ROOM) / 2))
            objects = _standing_objects(rng, frame, 0.0, (hx - bd + OBJECT_EDGE, min(x_hi, hx - bd + UNDER_REACH_IN)),
                                        (y0 - bw / 2, y0 + bw / 2),
                                        num_under, hh, "table_obj_", avoid)
            targets = [g for o in objects if (g := _grasp(o, f"grasp_{o.name}", _radial(o))) is not None]
            axis = frame.rot[:2, :2].T @ -frame.origin[:2]  # the base axis in table coordinates
            lanes = tuple((axis, frame.rot[:2, :2].T @ (np.asarray(o.position[:2]) - frame.origin[:2]), UNDER_LANE)
                          for o in objects)
            objects += _standing_objects(rng, frame, 0.0, (x_lo, hx - bd - OBJECT_EDGE), (y_lo, y_hi),
                                         max(num - len(objects), 0), OBJECT_HALF_HEIGHT, "table_obj_", avoid,
                                         first_index=len(objects), corridors=lanes)
        else:
            if not _structure_ok(parts):
                continue
            objects = _standing_objects(rng, frame, 0.0, (x_lo, x_hi), (y_lo, y_hi), num, OBJECT_HALF_HEIGHT,
                                        "table_obj_", avoid)
            for o in objects:
                side = _radial(o) if _half_height(o) >= TALL_HALF_HEIGHT else None
                g = _grasp(o, f"grasp_{o.name}", side)
                if g is not None:
                    targets.append(g)
        if len(objects) >= TABLE_OBJECTS[0] and targets:
            return _checked(Scene(tuple(parts + objects))), tuple(targets)
    raise RuntimeError("tabletop: could not place a table with a reachable object")  # pragma: no cover


def _crate(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """An open crate: floor (1-2 cm) and four walls (0.5-4 cm thick, each 0.10-0.35 m tall), outer
    0.28-0.56 m square-ish, yawed at random, centre within +-60 deg of +x between the keep-out (+3 cm)
    and a far corner 0.85 m from the z axis, floor underside at z = -0.05..0.20 m; 1-6 upright boxes
    and cylinders (half height 2-8 cm) inside, each grasped from the top."""
    for _ in range(_SCENE_TRIES):
        hx, hy = (float(v) for v in rng.uniform(*CRATE_HALF_WIDTH, size=2))
        t, tf = float(rng.uniform(*CRATE_WALL)), float(rng.uniform(*CRATE_FLOOR))
        z0 = float(rng.uniform(*CRATE_BASE_Z))
        heights = [float(v) for v in rng.uniform(*CRATE_WALL_HEIGHT, size=4)]
        yaw = float(rng.uniform(-math.pi / 2, math.pi / 2))
        footprint = math.hypot(hx, hy)
        near = footprint + BASE_KEEPOUT_RADIUS + STRUCTURE_CLEARANCE
        rho = float(rng.uniform(near, max(near, CRATE_FAR - footprint)))
        azimuth = float(rng.uniform(-CRATE_AZIMUTH, CRATE_AZIMUTH))
        frame = _Frame(np.array([rho * math.cos(azimuth), rho * math.sin(azimuth), z0]), yaw)
        parts: list[Obstacle] = [
            frame.box("crate_floor", (0.0, 0.0, tf / 2), (hx, hy, tf / 2)),
            frame.box("crate_wall_0", (hx - t / 2, 0.0, tf + heights[0] / 2), (t / 2, hy, heights[0] / 2)),
            frame.box("crate_wall_1", (-(hx - t / 2), 0.0, tf + heights[1] / 2), (t / 2, hy, heights[1] / 2)),
            frame.box("crate_wall_2", (0.0, hy - t / 2, tf + heights[2] / 2), (hx - t, t / 2, heights[2] / 2)),
            frame.box("crate_wall_3", (0.0, -(hy - t / 2), tf + heights[3] / 2), (hx - t, t / 2, heights[3] / 2)),
        ]
        if not _structure_ok(parts):
            continue
        ix, iy = hx - t, hy - t
        num = int(rng.integers(CRATE_OBJECTS[0], CRATE_OBJECTS[1] + 1))
        objects = _standing_objects(rng, frame, tf, (-ix + OBJECT_EDGE, ix - OBJECT_EDGE),
                                    (-iy + OBJECT_EDGE, iy - OBJECT_EDGE), num, CRATE_OBJECT_HALF_HEIGHT,
                                    "crate_obj_", [])
        targets = [g for o in objects if (g := _grasp(o, f"grasp_{o.name}")) is not None]
        if targets:
            return _checked(Scene(tuple(parts + objects))), tuple(targets)
    raise RuntimeError("crate: could not place a crate with a reachable object")  # pragma: no cover


def cage_walls(frame: _Frame, prefix: str, x0: float, ix: float, iy: float, height: float, t: float, gap: float,
               bars: bool, openings: tuple[str, ...]) -> list[Obstacle]:
    """A cage's walls and roof in `frame` around an interior centred at (x0, 0) of half widths (ix, iy) and `height`
    above the frame's origin: corner posts and bars of radius `t` at most `gap` apart, or panels of thickness `t`,
    on every side of (front = -x, back, left = +y, right, top) not in `openings`; names start with `prefix`."""
    parts: list[Obstacle] = []
    # sides: (name, centre of the side plane in frame (x, y), along-axis half length, axis 0 = x / 1 = y)
    sides = {"front": ((x0 - (ix + t), 0.0), iy, 1), "back": ((x0 + (ix + t), 0.0), iy, 1),
             "left": ((x0, iy + t), ix, 0), "right": ((x0, -(iy + t)), ix, 0)}
    if bars:
        for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
            parts.append(Cylinder(position=_t(frame.point((x0 + sx * (ix + t), sy * (iy + t), height / 2))),
                                  quaternion=frame.quat, radius=t, half_length=height / 2, name=f"{prefix}_post_{i}"))
    for side, ((cx, cy), half, axis) in sides.items():
        if side in openings:
            continue
        if not bars:
            half_ext = (t, half + 2 * t, height / 2) if axis == 1 else (half, t, height / 2)
            parts.append(frame.box(f"{prefix}_panel_{side}", (cx, cy, height / 2), half_ext))
            continue
        n = math.ceil(2 * (half + t) / (2 * t + gap))  # bars between the corner posts, <= gap apart
        for k in range(1, n):
            u = -(half + t) + 2 * (half + t) * k / n
            p = (cx, u) if axis == 1 else (x0 + u, cy)
            parts.append(Cylinder(position=_t(frame.point((p[0], p[1], height / 2))), quaternion=frame.quat,
                                  radius=t, half_length=height / 2, name=f"{prefix}_bar_{side}_{k - 1}"))
    if "top" not in openings:
        if not bars:
            parts.append(frame.box(f"{prefix}_roof", (x0, 0.0, height + t), (ix + 2 * t, iy + 2 * t, t)))
        else:  # bars along the cage's y axis, resting on the side tops
            n = math.ceil(2 * (ix + t) / (2 * t + gap))
            along_y = _quat_mul(frame.quat, (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0))
            for k in range(n + 1):
                u = -(ix + t) + 2 * (ix + t) * k / n
                parts.append(Cylinder(position=_t(frame.point((x0 + u, 0.0, height + t))), quaternion=along_y,
                                      radius=t, half_length=iy + 2 * t, name=f"{prefix}_roof_bar_{k}"))
    return parts


def _cage(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """A stand (a box from the floor, top at z = -0.05..0.25 m) with one upright box or cylinder (half
    height 4-8 cm) near its centre, enclosed by panels (0.5-2 cm) or bars (radius 4-10 mm, 3-6 cm
    apart, corner posts always) on the back, the sides and the roof, interior 0.28-0.44 m square-ish
    and 0.22-0.36 m tall, centre 0.45-0.62 m from the z axis within +-60 deg of +x, the front facing the
    robot +-30 deg. One or two of (front, top, left, right) are open; the goal is a grasp through an
    opening, approach along its inward normal (the object's top grasp for the roof)."""
    for _ in range(_SCENE_TRIES):
        ix, iy = (float(v) for v in rng.uniform(*CAGE_HALF_WIDTH, size=2))
        height, stand_z = float(rng.uniform(*CAGE_HEIGHT)), float(rng.uniform(*CAGE_STAND_Z))
        dist, azimuth = float(rng.uniform(*CAGE_DISTANCE)), float(rng.uniform(-CAGE_AZIMUTH, CAGE_AZIMUTH))
        yaw = azimuth + float(rng.uniform(-CAGE_YAW_JITTER, CAGE_YAW_JITTER))
        bars = bool(rng.uniform() < 0.5)
        t = float(rng.uniform(*(CAGE_BAR_RADIUS if bars else CAGE_PANEL)))
        gap = float(rng.uniform(*CAGE_BAR_GAP))
        num_open = int(rng.integers(1, 3))
        openings = tuple(sorted((CAGE_OPENINGS[int(i)] for i in rng.choice(len(CAGE_OPENINGS), num_open, replace=False)),
                                key=CAGE_OPENINGS.index))
        # frame: origin at the stand top's centre, x away from the robot (the front side is at -x)
        frame = _Frame(np.array([dist * math.cos(azimuth), dist * math.sin(azimuth), stand_z]), yaw)
        stand_h = (stand_z - FLOOR_Z) / 2
        rim = 2 * t
        parts: list[Obstacle] = [frame.box("cage_stand", (0.0, 0.0, -stand_h), (ix + rim, iy + rim, stand_h))]
        parts += cage_walls(frame, "cage", 0.0, ix, iy, height, t, gap, bars, openings)
        if not _structure_ok(parts):
            continue
        hh = (CAGE_OBJECT_HALF_HEIGHT[0], min(CAGE_OBJECT_HALF_HEIGHT[1], (height - UNDER_HAND_ROOM) / 2))
        make, foot = _draw_object(rng, hh)
        at = rng.uniform(-CAGE_OBJECT_OFFSET, CAGE_OBJECT_OFFSET, size=2)
        if foot + CAGE_OBJECT_OFFSET + OBJECT_GAP > min(ix, iy):  # pragma: no cover (0.07 + 0.05 < 0.14)
            continue
        obj = make(frame, (float(at[0]), float(at[1]), 0.0), "cage_obj")
        inward = {"front": frame.rot[:2, 0], "left": -frame.rot[:2, 1], "right": frame.rot[:2, 1]}
        targets = [g for side in openings
                   if (g := _grasp(obj, f"grasp_cage_obj_{side}", None if side == "top" else inward[side])) is not None]
        if targets:
            return _checked(Scene(tuple([*parts, obj]))), tuple(targets)
    raise RuntimeError("cage: could not place a cage with a reachable opening")  # pragma: no cover


def _bookshelf(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """A bookshelf (two sides, back, bottom, top, 1-5 boards; every board 1-4 cm thick), interior
    0.40-1.20 m wide and 0.20-0.45 m deep, compartments 0.18-0.40 m tall (capped so that the top stays
    below `GRID_TOP`), underside at z = -0.30..0.10 m, front face centre 0.40-0.60 m from the z axis
    within +-60 deg of +x, facing the robot +-15 deg. 0-4 upright boxes and cylinders per compartment
    stand on its board within 18 cm of the front edge (half height >= 4 cm, at least 10 cm lower than
    the compartment);
    each reachable one is a target, grasped along the shelf's depth axis."""
    for _ in range(_SCENE_TRIES):
        num_boards = int(rng.integers(BOOKSHELF_BOARDS[0], BOOKSHELF_BOARDS[1] + 1))
        num_comp = num_boards + 1
        t = float(rng.uniform(*BOOKSHELF_BOARD))
        width, depth = float(rng.uniform(*BOOKSHELF_WIDTH)), float(rng.uniform(*BOOKSHELF_DEPTH))
        z0 = float(rng.uniform(*BOOKSHELF_BASE_Z))
        h_max = min(BOOKSHELF_COMPARTMENT_HEIGHT[1], (GRID_TOP - z0 - (num_comp + 1) * t) / num_comp)
        if h_max < BOOKSHELF_COMPARTMENT_HEIGHT[0]:
            continue
        heights = [float(h) for h in rng.uniform(BOOKSHELF_COMPARTMENT_HEIGHT[0], h_max, size=num_comp)]
        total = sum(heights) + (num_comp + 1) * t
        front = float(rng.uniform(*BOOKSHELF_FRONT))
        azimuth = float(rng.uniform(-BOOKSHELF_AZIMUTH, BOOKSHELF_AZIMUTH))
        yaw = azimuth + float(rng.uniform(-BOOKSHELF_YAW_JITTER, BOOKSHELF_YAW_JITTER))
        # frame: origin at the front face's bottom centre, x into the shelf, y along its width
        frame = _Frame(np.array([front * math.cos(azimuth), front * math.sin(azimuth), z0]), yaw)
        hw, hd, hh = width / 2, depth / 2, total / 2
        floors = [t + sum(heights[:i]) + i * t for i in range(num_comp)]  # top of the board below compartment i
        parts: list[Obstacle] = [
            frame.box("bookshelf_side_0", (hd, hw + t / 2, hh), (hd, t / 2, hh)),
            frame.box("bookshelf_side_1", (hd, -(hw + t / 2), hh), (hd, t / 2, hh)),
            frame.box("bookshelf_back", (depth + t / 2, 0.0, hh), (t / 2, hw + t, hh)),
            frame.box("bookshelf_bottom", (hd, 0.0, t / 2), (hd, hw, t / 2)),
            frame.box("bookshelf_top", (hd, 0.0, total - t / 2), (hd, hw, t / 2)),
        ]
        parts += [frame.box(f"bookshelf_board_{i}", (hd, 0.0, floors[i + 1] - t / 2), (hd, hw, t / 2))
                  for i in range(num_boards)]
        if not _structure_ok(parts):
            continue
        objects: list[Obstacle] = []
        for i in range(num_comp):
            num = int(rng.integers(BOOKSHELF_OBJECTS[0], BOOKSHELF_OBJECTS[1] + 1))
            cap = (heights[i] - BOOKSHELF_HAND_ROOM) / 2
            objects += _standing_objects(rng, frame, floors[i], (OBJECT_EDGE, min(depth, BOOKSHELF_FRONT_ZONE)),
                                         (-hw + OBJECT_EDGE, hw - OBJECT_EDGE), num,
                                         (SIDE_MIN_HALF_HEIGHT, min(OBJECT_HALF_HEIGHT[1], cap)), "book_", [],
                                         first_index=len(objects))
        targets = [g for o in objects if (g := _grasp(o, f"grasp_{o.name}", frame.rot[:2, 0])) is not None]
        if targets:
            return _checked(Scene(tuple(parts + objects))), tuple(targets)
    raise RuntimeError("bookshelf: could not place a shelf with a reachable object")  # pragma: no cover


def _composed(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """The ``composed`` family (`gadget_jax.scene.compose`: furniture pieces and clutter, grasps inside enclosures)."""
    from gadget_jax.scene.compose import composed  # local: compose builds on this module's helpers

    return composed(rng)


_TASK_GENERATORS = {"tabletop": _tabletop, "tabletop_under": _tabletop_under, "crate": _crate, "cage": _cage,
                    "bookshelf": _bookshelf, "composed": _composed}


# ---------------------------------------------------------------------------------------------
# Helpers


@dataclasses.dataclass(frozen=True)
class _Frame:
    """A yawed frame (origin (3,), yaw about z) in which a structure is laid out."""

    origin: np.ndarray
    yaw: float

    @property
    def rot(self) -> np.ndarray:
        return quat_to_mat_np(self.quat)

    @property
    def quat(self) -> tuple[float, float, float, float]:
        return _yaw_quat(self.yaw)

    def point(self, p: tuple[float, float, float]) -> np.ndarray:
        return self.origin + self.rot @ np.asarray(p, float)

    def box(self, name: str, p: tuple[float, float, float], half: tuple[float, float, float]) -> Box:
        return Box(position=_t(self.point(p)), quaternion=self.quat, half_extents=_t(half), name=name)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _quat_mul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Hamilton product a * b of [w, x, y, z] quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2)


def _t(v) -> tuple[float, float, float]:
    """A length-3 vector as a tuple of Python floats (what `Scene` obstacles hold)."""
    x, y, z = (float(a) for a in v)
    return (x, y, z)


def _checked(scene: Scene) -> Scene:
    """Assert the base keep-out (a generator bug otherwise, not a user error)."""
    for o in scene.obstacles:
        if base_clearance(o) < BASE_KEEPOUT_RADIUS - 1e-9:
            raise RuntimeError(f"scenegen: {o.name} is {base_clearance(o):.3f} m from the base axis")  # pragma: no cover
    return scene
