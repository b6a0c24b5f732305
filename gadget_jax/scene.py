"""Scenes and planning problems: the JSON formats, validation, padded JAX arrays, and the combined
robot + scene MuJoCo model.

Scene JSON (robot base frame, metres; cylinder axis = local z)::

    {"obstacles": [
        {"type": "sphere", "position": [x, y, z], "radius": r, "name": "ball"},
        {"type": "box", "position": [x, y, z], "quaternion": [w, x, y, z], "half_extents": [hx, hy, hz]},
        {"type": "cylinder", "position": [x, y, z], "quaternion": [w, x, y, z], "radius": r, "half_length": h}
    ]}

Problem JSON: ``{"robot": "panda", "scene": {...}, "q_start": [...], "q_goal": [...],
"allowed_contacts": [["left_finger", "can1"], ...]}`` (robot body name, obstacle name). A problem
set is a JSON list of problems or a folder of problem files.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import math
import numbers
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gadget_jax.errors import SceneError
from gadget_jax.robot import Robot

OBSTACLE_TYPES = ("sphere", "box", "cylinder")
MAX_OBSTACLES = 256
QUAT_NORMALISE_TOL = 1e-3  # |1 - ||q||| up to this is normalised silently; more is an error
_QUAT_UNIT_TOL = 1e-12  # |1 - ||q||| up to this is float rounding: kept as is, so parse(to_dict(s)) == s
OBSTACLE_GROUP = 0  # MJCF geom group of obstacles in `scene_model` (robot spheres: 3, visuals: 1)
_COORD_LIMIT = 100.0  # m: positions beyond this are surely a units mistake


@dataclasses.dataclass(frozen=True)
class Sphere:
    position: tuple[float, float, float]
    radius: float
    name: str | None = None
    type: str = dataclasses.field(default="sphere", init=False)


@dataclasses.dataclass(frozen=True)
class Box:
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]  # [w, x, y, z], world-from-box
    half_extents: tuple[float, float, float]
    name: str | None = None
    type: str = dataclasses.field(default="box", init=False)


@dataclasses.dataclass(frozen=True)
class Cylinder:
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]  # [w, x, y, z]; axis = local z
    radius: float
    half_length: float
    name: str | None = None
    type: str = dataclasses.field(default="cylinder", init=False)


Obstacle = Sphere | Box | Cylinder


@dataclasses.dataclass(frozen=True)
class Scene:
    """A static scene: a tuple of validated obstacles in the robot base frame."""

    obstacles: tuple[Obstacle, ...] = ()

    def __post_init__(self):
        if len(self.obstacles) > MAX_OBSTACLES:
            raise SceneError(f"too many obstacles: {len(self.obstacles)} > {MAX_OBSTACLES}")
        # the MuJoCo names, so that a given name cannot clash with an unnamed obstacle's obstacle<i>
        names = self.obstacle_names()
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise SceneError(f"duplicate obstacle names (unnamed obstacle i is called 'obstacle<i>'): {sorted(dup)}")

    def of_type(self, kind: str) -> tuple[Obstacle, ...]:
        return tuple(o for o in self.obstacles if o.type == kind)

    def obstacle_names(self) -> tuple[str, ...]:
        """Names used in the MuJoCo model: the given name, else ``obstacle<i>``."""
        return tuple(o.name if o.name is not None else f"obstacle{i}" for i, o in enumerate(self.obstacles))

    def to_dict(self) -> dict[str, Any]:
        return {"obstacles": [obstacle_to_dict(o) for o in self.obstacles]}

    @staticmethod
    def from_dict(d: Any) -> Scene:
        return parse_scene(d)


def obstacle_to_dict(o: Obstacle) -> dict[str, Any]:
    d: dict[str, Any] = {"type": o.type}
    if o.name is not None:
        d["name"] = o.name
    d["position"] = [float(v) for v in o.position]
    if isinstance(o, Sphere):
        d["radius"] = float(o.radius)
    elif isinstance(o, Box):
        d["quaternion"] = [float(v) for v in o.quaternion]
        d["half_extents"] = [float(v) for v in o.half_extents]
    else:
        d["quaternion"] = [float(v) for v in o.quaternion]
        d["radius"] = float(o.radius)
        d["half_length"] = float(o.half_length)
    return d


# ---------------------------------------------------------------------------------------------
# Parsing and validation


def _where(i: int, d: Any) -> str:
    name = d.get("name") if isinstance(d, dict) else None
    return f"obstacle {i}" + (f" ({name!r})" if name else "")


def _vec(d: dict, key: str, n: int, where: str) -> tuple[float, ...]:
    if key not in d:
        raise SceneError(f"{where}: missing field {key!r}")
    v = d[key]
    if not isinstance(v, list | tuple) or len(v) != n:
        raise SceneError(f"{where}: field {key!r} must be a list of {n} numbers, got {v!r}")
    # float() would also take "0.1" and True: JSON strings and booleans are errors, not numbers
    if not all(isinstance(x, numbers.Real) and not isinstance(x, bool) for x in v):
        raise SceneError(f"{where}: field {key!r} must be numeric, got {v!r}")
    out = tuple(float(x) for x in v)
    if not all(math.isfinite(x) for x in out):
        raise SceneError(f"{where}: field {key!r} has a non-finite value: {v!r}")
    return out


def _positive(d: dict, key: str, where: str) -> float:
    (x,) = _vec({key: [d.get(key)]} if key in d else {}, key, 1, where)
    if x <= 0:
        raise SceneError(f"{where}: field {key!r} must be > 0, got {x}")
    return x


def _quat(d: dict, where: str) -> tuple[float, float, float, float]:
    q = np.asarray(_vec(d, "quaternion", 4, where))
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_NORMALISE_TOL:
        raise SceneError(f"{where}: field 'quaternion' must be unit length (|q| = {n:.6f}, allowed 1 +- {QUAT_NORMALISE_TOL})")
    if abs(n - 1.0) <= _QUAT_UNIT_TOL:  # dividing by a norm of 1 +- 1 ulp would change the stored values
        return tuple(float(x) for x in q)
    return tuple(float(x) for x in q / n)


def parse_obstacle(d: Any, i: int = 0) -> Obstacle:
    """Validate one obstacle dict. Raises `SceneError` naming the obstacle and the field."""
    where = _where(i, d)
    if not isinstance(d, dict):
        raise SceneError(f"{where}: must be a JSON object, got {type(d).__name__}")
    kind = d.get("type")
    if kind not in OBSTACLE_TYPES:
        raise SceneError(f"{where}: unknown type {kind!r}; allowed: {OBSTACLE_TYPES}")
    name = d.get("name")
    if name is not None and (not isinstance(name, str) or not name):
        raise SceneError(f"{where}: field 'name' must be a non-empty string, got {name!r}")
    pos = _vec(d, "position", 3, where)
    if max(abs(x) for x in pos) > _COORD_LIMIT:
        raise SceneError(f"{where}: field 'position' {pos} is more than {_COORD_LIMIT} m from the base (units must be metres)")
    if kind == "sphere":
        return Sphere(position=pos, radius=_positive(d, "radius", where), name=name)
    quat = _quat(d, where)
    if kind == "box":
        half = _vec(d, "half_extents", 3, where)
        if min(half) <= 0:
            raise SceneError(f"{where}: field 'half_extents' must all be > 0, got {half}")
        return Box(position=pos, quaternion=quat, half_extents=half, name=name)
    return Cylinder(position=pos, quaternion=quat, radius=_positive(d, "radius", where),
                    half_length=_positive(d, "half_length", where), name=name)


def parse_scene(d: Any) -> Scene:
    if not isinstance(d, dict) or "obstacles" not in d:
        raise SceneError("a scene must be a JSON object with an 'obstacles' list")
    obs = d["obstacles"]
    if not isinstance(obs, list):
        raise SceneError(f"'obstacles' must be a list, got {type(obs).__name__}")
    if len(obs) > MAX_OBSTACLES:
        raise SceneError(f"too many obstacles: {len(obs)} > {MAX_OBSTACLES}")
    return Scene(tuple(parse_obstacle(o, i) for i, o in enumerate(obs)))


def load_scene(path: str | os.PathLike) -> Scene:
    try:
        d = json.loads(pathlib.Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise SceneError(f"cannot read scene {path}: {e}") from e
    return parse_scene(d)


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    atomic_write_text(pathlib.Path(path), json.dumps(scene.to_dict(), indent=1))


def atomic_write_text(path: pathlib.Path, text: str, make_parents: bool = False) -> None:
    """Write `text` to `path` via a temporary file beside it and a rename: a reader (or a killed run)
    never sees half a file. The folder must exist unless `make_parents`."""
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---------------------------------------------------------------------------------------------
# Problems


@dataclasses.dataclass(frozen=True)
class Problem:
    """A planning query: robot name, scene, start and goal configurations (rad)."""

    robot: str
    scene: Scene
    q_start: tuple[float, ...]
    q_goal: tuple[float, ...]
    allowed_contacts: tuple[tuple[str, str], ...] = ()  # (robot body, obstacle name)
    name: str | None = None
    meta: tuple[tuple[str, Any], ...] = ()  # e.g. (("family", "shelf"), ("seed", 3)), free-form

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"robot": self.robot, "scene": self.scene.to_dict(),
                             "q_start": list(self.q_start), "q_goal": list(self.q_goal)}
        if self.allowed_contacts:
            d["allowed_contacts"] = [list(p) for p in self.allowed_contacts]
        if self.name is not None:
            d["name"] = self.name
        if self.meta:
            d["meta"] = dict(self.meta)
        return d


def parse_problem(d: Any, where: str = "problem") -> Problem:
    if not isinstance(d, dict):
        raise SceneError(f"{where}: must be a JSON object")
    for key in ("robot", "scene", "q_start", "q_goal"):
        if key not in d:
            raise SceneError(f"{where}: missing field {key!r}")
    try:
        scene = parse_scene(d["scene"])
    except SceneError as e:
        raise SceneError(f"{where}: {e}") from e
    q = {}
    for key in ("q_start", "q_goal"):
        v = d[key]
        if not isinstance(v, list) or not v:
            raise SceneError(f"{where}: field {key!r} must be a non-empty list of numbers")
        q[key] = _vec(d, key, len(v), where)
    if len(q["q_start"]) != len(q["q_goal"]):
        raise SceneError(f"{where}: q_start has {len(q['q_start'])} joints but q_goal has {len(q['q_goal'])}")
    if not isinstance(d["robot"], str) or not d["robot"]:
        raise SceneError(f"{where}: field 'robot' must be a non-empty string, got {d['robot']!r}")
    if d.get("name") is not None and not isinstance(d["name"], str):
        raise SceneError(f"{where}: field 'name' must be a string, got {d['name']!r}")
    meta = d.get("meta", {})
    if not isinstance(meta, dict):
        raise SceneError(f"{where}: field 'meta' must be a JSON object, got {type(meta).__name__}")
    pairs = d.get("allowed_contacts", [])
    if not isinstance(pairs, list):
        raise SceneError(f"{where}: field 'allowed_contacts' must be a list of [robot_body, obstacle_name] pairs, got {pairs!r}")
    names = set(scene.obstacle_names())
    allowed = []
    for pair in pairs:
        if not (isinstance(pair, list | tuple) and len(pair) == 2 and all(isinstance(s, str) for s in pair)):
            raise SceneError(f"{where}: each allowed_contacts entry must be [robot_body, obstacle_name], got {pair!r}")
        if pair[1] not in names:
            raise SceneError(f"{where}: allowed_contacts names obstacle {pair[1]!r}, not in the scene {sorted(names)}")
        allowed.append((pair[0], pair[1]))
    return Problem(robot=d["robot"], scene=scene, q_start=q["q_start"], q_goal=q["q_goal"],
                   allowed_contacts=tuple(allowed), name=d.get("name"), meta=tuple(sorted(meta.items())))


def load_problems(path: str | os.PathLike) -> list[Problem]:
    """Load a problem file, a JSON list of problems, or a folder of problem files (sorted by name).

    A file may be gzip-compressed (``*.json.gz``); a ``x.json`` that does not exist is read from ``x.json.gz``
    when that exists (the large committed test sets are stored compressed)."""
    p = pathlib.Path(path)
    if p.is_dir():
        files = sorted([*p.glob("*.json"), *p.glob("*.json.gz")])
        if not files:
            raise SceneError(f"{p}: folder holds no .json or .json.gz problem files")
        out = []
        for f in files:
            out += load_problems(f)
        return out
    if not p.exists() and p.suffix == ".json" and p.with_name(p.name + ".gz").exists():
        p = p.with_name(p.name + ".gz")
    try:
        raw = gzip.decompress(p.read_bytes()) if p.suffix == ".gz" else p.read_bytes()
        d = json.loads(raw.decode("utf-8"))
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(f"cannot read problems {p}: {e}") from e
    if isinstance(d, list):
        return [parse_problem(x, f"{p}[{i}]") for i, x in enumerate(d)]
    return [parse_problem(d, str(p))]


def save_problems(problems: list[Problem], path: str | os.PathLike) -> None:
    """Write problems as a JSON list, atomically; gzip-compressed when `path` ends in ``.gz``."""
    p = pathlib.Path(path)
    text = json.dumps([pr.to_dict() for pr in problems], indent=1)
    if p.suffix != ".gz":
        atomic_write_text(p, text)
        return
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    tmp.write_bytes(gzip.compress(text.encode("utf-8"), mtime=0))  # mtime 0: the same problems, the same bytes
    os.replace(tmp, p)


# ---------------------------------------------------------------------------------------------
# Padded JAX arrays


@struct.dataclass
class SceneArrays:
    """Obstacles as fixed-size padded arrays (a pytree). Masked-out slots hold harmless far-away
    dummies so every distance stays finite; consumers mask them with `jnp.where`."""

    spheres: jax.Array  # (Ns, 4) [x, y, z, r]
    sphere_mask: jax.Array  # (Ns,) bool
    boxes_pos: jax.Array  # (Nb, 3)
    boxes_rot: jax.Array  # (Nb, 3, 3) world-from-box
    boxes_half: jax.Array  # (Nb, 3)
    box_mask: jax.Array  # (Nb,) bool
    cyl_pos: jax.Array  # (Nc, 3)
    cyl_rot: jax.Array  # (Nc, 3, 3) world-from-cylinder (axis = column 2)
    cyl_size: jax.Array  # (Nc, 2) [radius, half_length]
    cyl_mask: jax.Array  # (Nc,) bool
    # obstacle index (into Scene.obstacles) of every slot, -1 for padding: static, for reporting
    sphere_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())
    box_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())
    cyl_ids: tuple[int, ...] = struct.field(pytree_node=False, default=())


_FAR = 1.0e3  # m, where padding slots live


def _bucket(n: int, minimum: int) -> int:
    """Round a count up to a power of two (>= minimum) so that similar scenes share one compile."""
    cap = minimum
    while cap < n:
        cap *= 2
    return cap


def quat_to_mat_np(q) -> np.ndarray:
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def default_capacity(scene: Scene) -> tuple[int, int, int]:
    """`scene_arrays`' default (spheres, boxes, cylinders) slots: each count rounded up to a power of two of at
    least 4, 0 for a type the scene lacks (consumers reduce with initial=inf)."""
    counts = [sum(1 for o in scene.obstacles if o.type == k) for k in OBSTACLE_TYPES]
    return tuple(_bucket(c, 4) if c else 0 for c in counts)


def scene_arrays(scene: Scene, capacity: tuple[int, int, int] | None = None, *, host: bool = False) -> SceneArrays:
    """Pack a scene into `SceneArrays`.

    Args:
        scene: the scene.
        capacity: (spheres, boxes, cylinders) slots; default `default_capacity`: each count rounded up
            to a power of two (at least 4; 0 for a type the scene lacks), so jitted consumers recompile
            only when a bucket changes.
        host: numpy arrays (the same float32 values) instead of JAX arrays, for host-side consumers
            (`collision.HostChecker`): no transfer to the device and back.

    Raises:
        SceneError: the scene has more obstacles of a type than `capacity` allows.
    """
    groups = {k: [(i, o) for i, o in enumerate(scene.obstacles) if o.type == k] for k in OBSTACLE_TYPES}
    if capacity is None:
        capacity = default_capacity(scene)
    if (not isinstance(capacity, tuple | list) or len(capacity) != 3
            or not all(isinstance(c, numbers.Integral) and not isinstance(c, bool) and c >= 0 for c in capacity)):
        raise SceneError(f"capacity must be 3 non-negative ints (spheres, boxes, cylinders), got {capacity!r}")
    capacity = tuple(int(c) for c in capacity)
    for k, cap in zip(OBSTACLE_TYPES, capacity, strict=True):
        if len(groups[k]) > cap:
            raise SceneError(f"too many {k} obstacles: {len(groups[k])} > capacity {cap}")
    ns, nb, nc = capacity
    spheres = np.tile(np.array([_FAR, _FAR, _FAR, 1e-3]), (ns, 1))
    smask = np.zeros(ns, bool)
    for s, (_, o) in enumerate(groups["sphere"]):
        spheres[s] = [*o.position, o.radius]
        smask[s] = True
    bpos = np.full((nb, 3), _FAR)
    brot = np.tile(np.eye(3), (nb, 1, 1))
    bhalf = np.full((nb, 3), 1e-3)
    bmask = np.zeros(nb, bool)
    for s, (_, o) in enumerate(groups["box"]):
        bpos[s], brot[s], bhalf[s], bmask[s] = o.position, quat_to_mat_np(o.quaternion), o.half_extents, True
    cpos = np.full((nc, 3), _FAR)
    crot = np.tile(np.eye(3), (nc, 1, 1))
    csize = np.full((nc, 2), 1e-3)
    cmask = np.zeros(nc, bool)
    for s, (_, o) in enumerate(groups["cylinder"]):
        cpos[s], crot[s], csize[s], cmask[s] = o.position, quat_to_mat_np(o.quaternion), (o.radius, o.half_length), True

    def ids(k, cap):
        got = [i for i, _ in groups[k]]
        return tuple(got + [-1] * (cap - len(got)))

    xp = np if host else jnp
    f32 = lambda a: xp.asarray(a, xp.float32)  # noqa: E731
    return SceneArrays(
        spheres=f32(spheres), sphere_mask=xp.asarray(smask),
        boxes_pos=f32(bpos), boxes_rot=f32(brot), boxes_half=f32(bhalf), box_mask=xp.asarray(bmask),
        cyl_pos=f32(cpos), cyl_rot=f32(crot), cyl_size=f32(csize), cyl_mask=xp.asarray(cmask),
        sphere_ids=ids("sphere", ns), box_ids=ids("box", nb), cyl_ids=ids("cylinder", nc),
    )


# ---------------------------------------------------------------------------------------------
# Combined MuJoCo model


def obstacle_body_name(name: str) -> str:
    return f"obstacle/{name}"


def add_obstacle_bodies(spec: mujoco.MjSpec, scene: Scene) -> None:
    """Add every obstacle to `spec` as a geom named after it (group `OBSTACLE_GROUP`, colliding with
    everything) on its own static world body ``obstacle/<name>``."""
    for o, name in zip(scene.obstacles, scene.obstacle_names(), strict=True):
        body = spec.worldbody.add_body(name=obstacle_body_name(name), pos=list(o.position),
                                       quat=list(getattr(o, "quaternion", (1.0, 0.0, 0.0, 0.0))))
        if isinstance(o, Sphere):
            gtype, size = mujoco.mjtGeom.mjGEOM_SPHERE, [o.radius, 0, 0]
        elif isinstance(o, Box):
            gtype, size = mujoco.mjtGeom.mjGEOM_BOX, list(o.half_extents)
        else:
            gtype, size = mujoco.mjtGeom.mjGEOM_CYLINDER, [o.radius, o.half_length, 0]
        body.add_geom(name=name, type=gtype, size=size, group=OBSTACLE_GROUP, contype=1, conaffinity=1,
                      rgba=[0.3, 0.5, 0.8, 1.0])


def scene_model(robot: Robot, scene: Scene, allowed_contacts: tuple[tuple[str, str], ...] = ()) -> mujoco.MjModel:
    """The robot plus the scene as one MuJoCo model (via MjSpec).

    Every obstacle becomes a geom (group `OBSTACLE_GROUP`, named after the obstacle) on its own
    static body ``obstacle/<name>``, so that `allowed_contacts` pairs (robot body, obstacle name)
    become MuJoCo ``<exclude>`` entries and are honoured by MuJoCo's own collision pipeline.

    Raises:
        SceneError: an allowed contact names an unknown robot body or obstacle, or an obstacle name
            clashes with a robot geom or body name (MuJoCo names must be unique).
    """
    spec = mujoco.MjSpec.from_file(robot.xml_path)
    names = scene.obstacle_names()
    m = robot.mj_model
    robot_geoms = {m.geom(g).name for g in range(m.ngeom)} - {""}
    clash = sorted(set(names) & robot_geoms) + sorted(n for n in names if obstacle_body_name(n) in robot.body_names)
    if clash:
        raise SceneError(f"obstacle names {clash} clash with geom or body names of robot {robot.name!r}; rename them")
    add_obstacle_bodies(spec, scene)
    for body_name, obstacle in allowed_contacts:
        if body_name not in robot.body_names:
            raise SceneError(f"allowed contact names robot body {body_name!r}; bodies: {robot.body_names[1:]}")
        if obstacle not in names:
            raise SceneError(f"allowed contact names obstacle {obstacle!r}, not in the scene {names}")
        spec.add_exclude(bodyname1=body_name, bodyname2=obstacle_body_name(obstacle))
    return spec.compile()
