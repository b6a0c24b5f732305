"""The ``composed`` scene family: furniture pieces and clutter composed around the arm (issue #30 item 2).

A scene holds 1-3 pieces of furniture (`NUM_PIECES`, weights `PIECE_COUNT_WEIGHTS`), at least one of
them an enclosure, each built by a small function from boxes and cylinders in its own yawed frame
(origin at the centre of its front face's bottom edge, x away from the front, y across, z up):

* ``table``: a top (1-5 cm) on four square legs; clutter on it (no targets). An open box may stand
  on a table drawn before it (`BOX_ON_TABLE`).
* ``shelf``: 2-6 boards (1-4 cm thick, one thickness per shelf) on four corner posts or between two
  side walls (1-4 cm), no back; compartments 0.18-0.40 m tall.
* ``cabinet``: back, sides, top and bottom (walls 1-4 cm) with 0-2 inner boards and an optional
  vertical divider, on a plinth to the floor; open front.
* ``cage``: bars (radius 4-10 mm, 3-8 cm apart) or panels (0.5-2 cm) on a stand, each of front,
  back, left, right and top open with probability `CAGE_OPEN_PROB` (at least one).
* ``box``: an open box (walls 0.5-4 cm, 6-35 cm deep, floor 1-2 cm) on a pedestal or on a table.

Pieces stand at random azimuth (all around the arm, `PIECE_AZIMUTH`), front-face distance
`PIECE_DISTANCE` from the z axis, facing the robot within `PIECE_YAW_JITTER` (tables and boxes at
any yaw), height per piece; their footprints stay `PIECE_GAP` apart, every part keeps the base
keep-out of `gadget_jax.scene.generate` plus `STRUCTURE_CLEARANCE` and stays inside the voxel grid.
Objects (the task families' upright boxes and cylinders, `generate._standing_objects`) stand on
every surface; those inside an enclosure are the targets (`GraspTarget`): side grasps along the depth
axis of shelves and cabinets, top grasps in boxes, through each opening of a cage. Starts, goals and
``allowed_contacts`` come from `gadget_jax.planning.problems.sample_problem` (`start_mode`: varied, i.e.
random, ready-like and previous-grasp starts).

Determinism: ``generate_scene_with_regions("composed", seed)`` draws from the family's own stream
(family tag 9); `composition` gives the same scene with its pieces and enclosure interiors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gadget_jax.scene import generate as g
from gadget_jax.scene.generate import GoalRegion, GraspTarget, _Frame
from gadget_jax.scene.primitives import MAX_OBSTACLES, Obstacle, Scene

PIECE_KINDS = ("table", "shelf", "cabinet", "cage", "box")
ENCLOSURE_KINDS = ("shelf", "cabinet", "cage", "box")  # pieces whose objects are grasp targets
NUM_PIECES = (1, 3)  # inclusive
PIECE_COUNT_WEIGHTS = (0.2, 0.45, 0.35)  # probability of 1, 2, 3 pieces
PIECE_WEIGHTS = (0.2, 0.2, 0.2, 0.2, 0.2)  # of `PIECE_KINDS`, for the pieces after the first (an enclosure)
PIECE_AZIMUTH = math.pi  # rad, |azimuth| of a piece's front centre: all around the arm
PIECE_DISTANCE = (0.30, 0.70)  # m, horizontal distance of a piece's front centre from the z axis
PIECE_YAW_JITTER = math.pi / 4.0  # rad, a piece's front faces the robot within this
PIECE_GAP = 0.04  # m, min gap between two pieces' footprints
PIECE_TRIES = 60  # placements per piece before it is dropped
SCENE_TRIES = 200  # whole-scene redraws (at least one reachable target)

# table
TABLE_DEPTH = (0.35, 0.80)  # m
TABLE_WIDTH = (0.40, 1.20)  # m
TABLE_THICKNESS = (0.01, 0.05)  # m
TABLE_TOP_Z = (-0.15, 0.30)  # m, top surface height
TABLE_LEG = (0.01, 0.04)  # m, half size of the square legs
TABLE_CLUTTER = (0, 8)  # inclusive, objects on the top (obstacles, not targets)
BOX_ON_TABLE = 0.5  # probability that a box piece stands on an earlier table (if one is there and it fits)

# shelf (open frame: boards on posts or between side walls)
SHELF_WIDTH = (0.30, 1.00)  # m, interior width
SHELF_DEPTH = (0.20, 0.45)  # m
SHELF_BOARDS = (2, 6)  # inclusive: boards including the bottom and top one (1-5 compartments)
SHELF_BOARD = (0.01, 0.04)  # m, board thickness (one per shelf)
SHELF_WALL = (0.01, 0.04)  # m, side wall thickness, or the half size of a square post
SHELF_SIDE_WALLS = 0.5  # probability of side walls instead of four corner posts
SHELF_COMPARTMENT = (0.18, 0.40)  # m, clear height
SHELF_BASE_Z = (-0.30, 0.15)  # m, the bottom board's underside (posts and walls go down to the floor)

# cabinet (back, sides, top, bottom, open front)
CABINET_WIDTH = (0.30, 0.90)  # m, interior width
CABINET_DEPTH = (0.25, 0.50)  # m, interior depth
CABINET_WALL = (0.01, 0.04)  # m, every wall and board (one per cabinet)
CABINET_BOARDS = (0, 2)  # inclusive, inner boards (1-3 compartments)
CABINET_COMPARTMENT = (0.20, 0.40)  # m, clear height
CABINET_DIVIDER = 0.3  # probability of a vertical divider (if both halves stay >= `CABINET_HALF_MIN` wide)
CABINET_HALF_MIN = 0.25  # m
CABINET_BASE_Z = (-0.30, 0.30)  # m, the bottom's underside (a plinth fills the rest to the floor)

# cage (bars or panels on a stand)
CAGE_HALF_WIDTH = (0.13, 0.24)  # m, interior half size along x and y
CAGE_HEIGHT = (0.20, 0.40)  # m, interior height
CAGE_PANEL = (0.005, 0.02)  # m
CAGE_BAR_RADIUS = (0.004, 0.010)  # m
CAGE_BAR_GAP = (0.03, 0.08)  # m, clear gap between bars
CAGE_STAND_Z = (-0.10, 0.30)  # m, stand top (a box from the floor)
CAGE_SIDES = ("front", "back", "left", "right", "top")
CAGE_OPEN_PROB = 0.35  # each side independently; no side open: the front is
CAGE_OBJECTS = (1, 2)  # inclusive
CAGE_OBJECT_HALF_HEIGHT = (0.04, 0.10)  # m (capped by the height)

# open box / bin / crate
BOX_HALF_WIDTH = (0.12, 0.30)  # m, outer half size along x and y
BOX_WALL_HEIGHT = (0.06, 0.35)  # m, above the floor's top (one per box)
BOX_WALL = (0.005, 0.04)  # m
BOX_FLOOR = (0.01, 0.02)  # m
BOX_BASE_Z = (-0.15, 0.30)  # m, floor underside when on a pedestal
BOX_PEDESTAL = 0.6  # the pedestal's half size as a fraction of the box's
BOX_OBJECTS = (1, 5)  # inclusive

SHELF_OBJECTS = (0, 3)  # inclusive, per compartment of a shelf or cabinet
FRONT_ZONE = 0.18  # m, objects in shelves and cabinets stand within this of the front edge
HAND_ROOM = 0.10  # m, an object is at least this much lower than its compartment


@dataclasses.dataclass(frozen=True)
class Composition:
    """A composed scene with what built it.

    Attributes:
        scene: the obstacles (robot base frame, m).
        targets: the grasp targets (objects inside enclosures).
        pieces: the kind of each piece, in order (piece i's obstacles are named ``<kind><i>_...``).
        interiors: the free interior of each enclosure compartment (a `GoalRegion`, approach = its
            inward direction).
        holders: (object name, interior name) for every object standing inside an enclosure.
    """

    scene: Scene
    targets: tuple[GraspTarget, ...]
    pieces: tuple[str, ...]
    interiors: tuple[GoalRegion, ...]
    holders: tuple[tuple[str, str], ...]


@dataclasses.dataclass
class _Surface:
    """A rectangle (frame coordinates) at frame height z where objects stand, and how they are grasped."""

    frame: _Frame
    z: float
    x_range: tuple[float, float]
    y_range: tuple[float, float]
    num: tuple[int, int]
    half_height: tuple[float, float]
    approaches: tuple[tuple[str, np.ndarray | None], ...]  # (label, horizontal direction | None = top); () = clutter
    interior: GoalRegion | None = None
    avoid: list[tuple[float, float, float]] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class _Piece:
    kind: str
    name: str  # its obstacles are called <name>_..., e.g. shelf1_board_0
    parts: list[Obstacle]
    frame: _Frame
    footprint: tuple[float, float, float, float]  # x_lo, x_hi, y_lo, y_hi in the frame, m
    surfaces: list[_Surface]


def composition(seed: int) -> Composition:
    """The ``composed`` scene of a seed with its pieces and interiors (same scene as `generate_scene`)."""
    return compose(g._rng("composed", seed))


def composed(rng: np.random.Generator) -> tuple[Scene, tuple[GraspTarget, ...]]:
    """The family's generator for `gadget_jax.scene.generate`: (scene, grasp targets)."""
    c = compose(rng)
    return c.scene, c.targets


def compose(rng: np.random.Generator) -> Composition:
    """Draw pieces and place them (`_place`), fill their surfaces (`_fill`); redraw until a target is reachable."""
    for _ in range(SCENE_TRIES):
        num = 1 + int(rng.choice(len(PIECE_COUNT_WEIGHTS), p=PIECE_COUNT_WEIGHTS))
        kinds = [ENCLOSURE_KINDS[int(rng.integers(len(ENCLOSURE_KINDS)))]]
        kinds += [PIECE_KINDS[int(rng.choice(len(PIECE_KINDS), p=PIECE_WEIGHTS))] for _ in range(num - 1)]
        pieces: list[_Piece] = []
        for i, kind in enumerate(kinds):
            piece = _place(rng, kind, f"{kind}{i}", pieces)
            if piece is not None:
                pieces.append(piece)
        if not any(p.kind in ENCLOSURE_KINDS for p in pieces):
            continue
        c = _fill(rng, pieces)
        if c is not None:
            return c
    raise RuntimeError("composed: could not compose a scene with a reachable target")  # pragma: no cover


# ---------------------------------------------------------------------------------------------
# Placement


def _place(rng: np.random.Generator, kind: str, name: str, placed: list[_Piece]) -> _Piece | None:
    """A piece at a random pose around the arm, clear of the base, the grid bounds and the other pieces."""
    tables = [p for p in placed if p.kind == "table"]
    for _ in range(PIECE_TRIES):
        if kind == "box" and tables and rng.uniform() < BOX_ON_TABLE:
            piece = _box_on_table(rng, name, tables[int(rng.integers(len(tables)))])
            if piece is not None and g._structure_ok(piece.parts):
                return piece
            continue
        azimuth = float(rng.uniform(-PIECE_AZIMUTH, PIECE_AZIMUTH))
        dist = float(rng.uniform(*PIECE_DISTANCE))
        free_yaw = kind in ("table", "box")
        yaw = azimuth + float(rng.uniform(-math.pi, math.pi) if free_yaw else rng.uniform(-PIECE_YAW_JITTER,
                                                                                             PIECE_YAW_JITTER))
        origin = np.array([dist * math.cos(azimuth), dist * math.sin(azimuth), 0.0])
        piece = _BUILDERS[kind](rng, name, origin, yaw)
        if piece is None or not g._structure_ok(piece.parts):
            continue
        if any(_overlap(piece, p, PIECE_GAP) for p in placed):
            continue
        return piece
    return None


def _corners(p: _Piece) -> np.ndarray:
    x0, x1, y0, y1 = p.footprint
    local = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    return np.array([p.frame.point(tuple(c))[:2] for c in local])


def _overlap(a: _Piece, b: _Piece, gap: float) -> bool:
    """Whether two footprint rectangles come within `gap` (separating axis test on their edge normals)."""
    ca, cb = _corners(a), _corners(b)
    for corners in (ca, cb):
        for k in range(2):
            axis = corners[k + 1] - corners[k]
            axis = np.array([-axis[1], axis[0]]) / np.linalg.norm(axis)
            pa, pb = ca @ axis, cb @ axis
            if pa.max() + gap <= pb.min() or pb.max() + gap <= pa.min():
                return False
    return True


# ---------------------------------------------------------------------------------------------
# Pieces: each draws its sizes and builds its primitives in a frame at `origin` (z = 0) with yaw


def _table(rng: np.random.Generator, name: str, origin: np.ndarray, yaw: float) -> _Piece:
    """A top board on four square legs to the floor; clutter on top."""
    depth, width = float(rng.uniform(*TABLE_DEPTH)), float(rng.uniform(*TABLE_WIDTH))
    th, leg, top_z = float(rng.uniform(*TABLE_THICKNESS)), float(rng.uniform(*TABLE_LEG)), float(rng.uniform(*TABLE_TOP_Z))
    frame = _Frame(origin + np.array([0.0, 0.0, top_z]), yaw)
    hx, hy = depth / 2, width / 2
    leg_h = (top_z - th - g.FLOOR_Z) / 2
    parts: list[Obstacle] = [frame.box(f"{name}_top", (hx, 0.0, -th / 2), (hx, hy, th / 2))]
    parts += [frame.box(f"{name}_leg_{i}", (hx + sx * (hx - leg), sy * (hy - leg), -th - leg_h), (leg, leg, leg_h))
              for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))]
    top = _Surface(frame, 0.0, (g.OBJECT_EDGE, depth - g.OBJECT_EDGE), (-hy + g.OBJECT_EDGE, hy - g.OBJECT_EDGE),
                   TABLE_CLUTTER, g.OBJECT_HALF_HEIGHT, ())
    return _Piece("table", name, parts, frame, (0.0, depth, -hy, hy), [top])


def _shelf(rng: np.random.Generator, name: str, origin: np.ndarray, yaw: float) -> _Piece | None:
    """2-6 boards on four corner posts or between two side walls, open at the back; objects near the front."""
    num_boards = int(rng.integers(SHELF_BOARDS[0], SHELF_BOARDS[1] + 1))
    t, w = float(rng.uniform(*SHELF_BOARD)), float(rng.uniform(*SHELF_WALL))
    width, depth = float(rng.uniform(*SHELF_WIDTH)), float(rng.uniform(*SHELF_DEPTH))
    z0 = float(rng.uniform(*SHELF_BASE_Z))
    heights = [float(h) for h in rng.uniform(*SHELF_COMPARTMENT, size=num_boards - 1)]
    total = sum(heights) + num_boards * t
    if z0 + total > g.GRID_TOP:
        return None
    frame = _Frame(origin + np.array([0.0, 0.0, z0]), yaw)
    hw, hd = width / 2, depth / 2
    floors = [t + sum(heights[:i]) + i * t for i in range(num_boards - 1)]  # top of the board under compartment i
    parts: list[Obstacle] = [frame.box(f"{name}_board_{i}", (hd, 0.0, (floors[i] if i < len(floors) else total) - t / 2),
                                       (hd, hw, t / 2)) for i in range(num_boards)]
    below = z0 - g.FLOOR_Z  # posts and walls reach the floor
    hz = (total + below) / 2
    if rng.uniform() < SHELF_SIDE_WALLS:
        parts += [frame.box(f"{name}_side_{i}", (hd, s * (hw + w / 2), hz - below), (hd, w / 2, hz))
                  for i, s in enumerate((1, -1))]
        outer = hw + w
    else:
        parts += [frame.box(f"{name}_post_{i}", (hd + sx * (hd - w), sy * (hw + w), hz - below), (w, w, hz))
                  for i, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))]
        outer = hw + 2 * w
    surfaces = _compartments(frame, name, floors, heights, depth, (-hw, hw))
    return _Piece("shelf", name, parts, frame, (0.0, depth, -outer, outer), surfaces)


def _cabinet(rng: np.random.Generator, name: str, origin: np.ndarray, yaw: float) -> _Piece | None:
    """Back, sides, top, bottom (one wall thickness), 0-2 inner boards, an optional divider, on a plinth."""
    t = float(rng.uniform(*CABINET_WALL))
    width, depth = float(rng.uniform(*CABINET_WIDTH)), float(rng.uniform(*CABINET_DEPTH))
    num_comp = 1 + int(rng.integers(CABINET_BOARDS[0], CABINET_BOARDS[1] + 1))
    z0 = float(rng.uniform(*CABINET_BASE_Z))
    heights = [float(h) for h in rng.uniform(*CABINET_COMPARTMENT, size=num_comp)]
    divider = bool(rng.uniform() < CABINET_DIVIDER) and width - t >= 2 * CABINET_HALF_MIN
    total = sum(heights) + (num_comp + 1) * t
    if z0 + total > g.GRID_TOP:
        return None
    frame = _Frame(origin + np.array([0.0, 0.0, z0]), yaw)
    hw, hd, hh = width / 2, depth / 2, total / 2
    floors = [t + sum(heights[:i]) + i * t for i in range(num_comp)]
    parts: list[Obstacle] = [
        frame.box(f"{name}_side_0", (hd, hw + t / 2, hh), (hd, t / 2, hh)),
        frame.box(f"{name}_side_1", (hd, -(hw + t / 2), hh), (hd, t / 2, hh)),
        frame.box(f"{name}_back", (depth + t / 2, 0.0, hh), (t / 2, hw + t, hh)),
        frame.box(f"{name}_bottom", (hd, 0.0, t / 2), (hd, hw, t / 2)),
        frame.box(f"{name}_top", (hd, 0.0, total - t / 2), (hd, hw, t / 2)),
    ]
    parts += [frame.box(f"{name}_board_{i}", (hd, 0.0, floors[i + 1] - t / 2), (hd, hw, t / 2))
              for i in range(num_comp - 1)]
    if z0 - g.FLOOR_Z > 0.01:
        ph = (z0 - g.FLOOR_Z) / 2
        parts.append(frame.box(f"{name}_plinth", ((depth + t) / 2, 0.0, -ph), ((depth + t) / 2, hw + t, ph)))
    spans = [(-hw, hw)]
    if divider:
        parts.append(frame.box(f"{name}_divider", (hd, 0.0, hh), (hd, t / 2, hh - t)))
        spans = [(-hw, -t / 2), (t / 2, hw)]
    surfaces = [s for k, span in enumerate(spans)
                for s in _compartments(frame, f"{name}_{k}" if divider else name, floors, heights, depth, span)]
    return _Piece("cabinet", name, parts, frame, (0.0, depth + t, -(hw + t), hw + t), surfaces)


def _compartments(frame: _Frame, name: str, floors: list[float], heights: list[float], depth: float,
                  span: tuple[float, float]) -> list[_Surface]:
    """The surfaces of shelf / cabinet compartments: objects near the front, side grasps along +x."""
    inward = frame.rot[:2, 0]
    out = []
    for i, (f, h) in enumerate(zip(floors, heights, strict=True)):
        cap = min(g.OBJECT_HALF_HEIGHT[1], (h - HAND_ROOM) / 2)
        interior = GoalRegion(name=f"{name}_compartment_{i}", center=g._t(frame.point((depth / 2, sum(span) / 2, f + h / 2))),
                              half_extents=(depth / 2, (span[1] - span[0]) / 2, h / 2), quaternion=frame.quat,
                              approach=g._t(frame.rot[:, 0]))
        out.append(_Surface(frame, f, (g.OBJECT_EDGE, min(depth, FRONT_ZONE)),
                            (span[0] + g.OBJECT_EDGE, span[1] - g.OBJECT_EDGE), SHELF_OBJECTS,
                            (g.SIDE_MIN_HALF_HEIGHT, cap), (("", inward),), interior))
    return out


def _cage(rng: np.random.Generator, name: str, origin: np.ndarray, yaw: float) -> _Piece:
    """Bars or panels around a stand top, each side open with probability `CAGE_OPEN_PROB` (>= 1 open)."""
    ix, iy = (float(v) for v in rng.uniform(*CAGE_HALF_WIDTH, size=2))
    height, stand_z = float(rng.uniform(*CAGE_HEIGHT)), float(rng.uniform(*CAGE_STAND_Z))
    bars = bool(rng.uniform() < 0.5)
    t = float(rng.uniform(*(CAGE_BAR_RADIUS if bars else CAGE_PANEL)))
    gap = float(rng.uniform(*CAGE_BAR_GAP))
    is_open = rng.uniform(size=len(CAGE_SIDES)) < CAGE_OPEN_PROB
    openings = tuple(s for s, o in zip(CAGE_SIDES, is_open, strict=True) if o) or ("front",)
    # the frame's origin is the front face's bottom centre; the interior spans x in [0, 2 ix]
    frame = _Frame(origin + np.array([0.0, 0.0, stand_z]), yaw)
    rim = 2 * t
    stand_h = (stand_z - g.FLOOR_Z) / 2
    parts: list[Obstacle] = [frame.box(f"{name}_stand", (ix, 0.0, -stand_h), (ix + rim, iy + rim, stand_h))]
    parts += g.cage_walls(frame, name, ix, ix, iy, height, t, gap, bars, openings)
    inward = {"front": frame.rot[:2, 0], "back": -frame.rot[:2, 0], "left": -frame.rot[:2, 1],
              "right": frame.rot[:2, 1], "top": None}
    hh = (CAGE_OBJECT_HALF_HEIGHT[0], min(CAGE_OBJECT_HALF_HEIGHT[1], (height - HAND_ROOM) / 2))
    interior = GoalRegion(name=f"{name}_interior", center=g._t(frame.point((ix, 0.0, height / 2))),
                          half_extents=(ix, iy, height / 2), quaternion=frame.quat, approach=g._t(frame.rot[:, 0]))
    inner = 0.6  # objects stand in the middle 60 % of the floor (room for the hand from any opening)
    surface = _Surface(frame, 0.0, (ix * (1 - inner), ix * (1 + inner)), (-iy * inner, iy * inner), CAGE_OBJECTS, hh,
                       tuple((s, inward[s]) for s in openings), interior)
    return _Piece("cage", name, parts, frame, (-rim, 2 * ix + rim, -(iy + rim), iy + rim), [surface])


def _open_box(frame: _Frame, name: str, rng: np.random.Generator, hx: float, hy: float) -> tuple[list[Obstacle], _Surface]:
    """Floor and four walls of an open box centred at frame x = hx (the frame at the floor's underside)."""
    t, tf = float(rng.uniform(*BOX_WALL)), float(rng.uniform(*BOX_FLOOR))
    wall = float(rng.uniform(*BOX_WALL_HEIGHT))
    wz = tf + wall / 2
    parts: list[Obstacle] = [
        frame.box(f"{name}_floor", (hx, 0.0, tf / 2), (hx, hy, tf / 2)),
        frame.box(f"{name}_wall_0", (2 * hx - t / 2, 0.0, wz), (t / 2, hy, wall / 2)),
        frame.box(f"{name}_wall_1", (t / 2, 0.0, wz), (t / 2, hy, wall / 2)),
        frame.box(f"{name}_wall_2", (hx, hy - t / 2, wz), (hx - t, t / 2, wall / 2)),
        frame.box(f"{name}_wall_3", (hx, -(hy - t / 2), wz), (hx - t, t / 2, wall / 2)),
    ]
    ix, iy = hx - t, hy - t
    interior = GoalRegion(name=f"{name}_interior", center=g._t(frame.point((hx, 0.0, tf + wall / 2))),
                          half_extents=(ix, iy, wall / 2), quaternion=frame.quat, approach=(0.0, 0.0, -1.0))
    # objects no taller than the rim + GRASP_DEPTH, so that a top grasp's TCP lies inside the box
    cap = min(g.OBJECT_HALF_HEIGHT[1], (wall + g.GRASP_DEPTH) / 2)
    surface = _Surface(frame, tf, (t + g.OBJECT_EDGE, 2 * hx - t - g.OBJECT_EDGE), (-iy + g.OBJECT_EDGE, iy - g.OBJECT_EDGE),
                       BOX_OBJECTS, (g.OBJECT_HALF_HEIGHT[0], cap), (("", None),), interior)
    return parts, surface


def _box(rng: np.random.Generator, name: str, origin: np.ndarray, yaw: float) -> _Piece:
    """An open box on a pedestal to the floor."""
    hx, hy = (float(v) for v in rng.uniform(*BOX_HALF_WIDTH, size=2))
    z0 = float(rng.uniform(*BOX_BASE_Z))
    frame = _Frame(origin + np.array([0.0, 0.0, z0]), yaw)
    parts, surface = _open_box(frame, name, rng, hx, hy)
    ph = (z0 - g.FLOOR_Z) / 2
    parts.append(frame.box(f"{name}_pedestal", (hx, 0.0, -ph), (BOX_PEDESTAL * hx, BOX_PEDESTAL * hy, ph)))
    return _Piece("box", name, parts, frame, (0.0, 2 * hx, -hy, hy), [surface])


def _box_on_table(rng: np.random.Generator, name: str, table: _Piece) -> _Piece | None:
    """An open box standing on a table's top, inside its edges (the table's clutter keeps clear of it)."""
    top = table.surfaces[0]
    hx, hy = (float(v) for v in rng.uniform(BOX_HALF_WIDTH[0], min(BOX_HALF_WIDTH[1], 0.45 * top.x_range[1]), size=2))
    foot = math.hypot(hx, hy)
    (x0, x1), (y0, y1) = top.x_range, top.y_range
    if x1 - x0 <= 2 * foot or y1 - y0 <= 2 * foot:
        return None
    cx, cy = float(rng.uniform(x0 + foot, x1 - foot)), float(rng.uniform(y0 + foot, y1 - foot))
    if any(math.hypot(cx - ax, cy - ay) < foot + r + g.OBJECT_GAP for ax, ay, r in top.avoid):
        return None
    box_yaw = float(rng.uniform(-math.pi, math.pi))
    # the box frame's origin is its floor's near edge centre: the centre minus hx along the box's x
    centre = top.frame.point((cx, cy, top.z))
    origin = centre - hx * np.array([math.cos(table.frame.yaw + box_yaw), math.sin(table.frame.yaw + box_yaw), 0.0])
    frame = _Frame(origin, table.frame.yaw + box_yaw)
    parts, surface = _open_box(frame, name, rng, hx, hy)
    top.avoid.append((cx, cy, foot))
    return _Piece("box", name, parts, frame, (0.0, 2 * hx, -hy, hy), [surface])


_BUILDERS = {"table": _table, "shelf": _shelf, "cabinet": _cabinet, "cage": _cage, "box": _box}


# ---------------------------------------------------------------------------------------------
# Clutter and targets


def _fill(rng: np.random.Generator, pieces: list[_Piece]) -> Composition | None:
    """Objects on every surface; grasp targets for those inside enclosures. None if none is reachable."""
    parts = [o for p in pieces for o in p.parts]
    objects: list[Obstacle] = []
    targets: list[GraspTarget] = []
    interiors: list[GoalRegion] = []
    holders: list[tuple[str, str]] = []
    for piece in pieces:
        count = 0
        for s in piece.surfaces:
            if s.half_height[1] < s.half_height[0]:
                continue
            num = int(rng.integers(s.num[0], s.num[1] + 1))
            new = g._standing_objects(rng, s.frame, s.z, s.x_range, s.y_range, num, s.half_height,
                                      f"{piece.name}_obj_", s.avoid, first_index=count)
            count += len(new)
            objects += new
            if s.interior is not None:
                interiors.append(s.interior)
                holders += [(str(o.name), s.interior.name) for o in new]
            for o in new:
                for label, side in s.approaches:
                    t = g._grasp(o, f"grasp_{o.name}" + (f"_{label}" if label else ""), side)
                    if t is not None:
                        targets.append(t)
    if not targets or len(parts) + len(objects) > MAX_OBSTACLES:
        return None
    scene = g._checked(Scene(tuple(parts + objects)))
    return Composition(scene, tuple(targets), tuple(p.kind for p in pieces), tuple(interiors), tuple(holders))
