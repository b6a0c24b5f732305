"""Scene and problem files: the JSON formats, their validation, and atomic writes.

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

import numpy as np

from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.scene.primitives import MAX_OBSTACLES, OBSTACLE_TYPES, Box, Cylinder, Obstacle, Scene, Sphere

QUAT_NORMALISE_TOL = 1e-3  # |1 - ||q||| up to this is normalised silently; more is an error
_QUAT_UNIT_TOL = 1e-12  # |1 - ||q||| up to this is float rounding: kept as is, so parse(to_dict(s)) == s
OBSTACLE_FIELDS = {"sphere": ("type", "name", "position", "radius"),
                   "box": ("type", "name", "position", "quaternion", "half_extents"),
                   "cylinder": ("type", "name", "position", "quaternion", "radius", "half_length")}
_COORD_LIMIT = 100.0  # m: positions beyond this are surely a units mistake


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
    unknown = sorted(set(d) - set(OBSTACLE_FIELDS[kind]))
    if unknown:  # a misspelt field would otherwise be ignored, and its default used instead of the value meant
        raise SceneError(f"{where}: unknown field(s) {unknown} for a {kind}; allowed: {list(OBSTACLE_FIELDS[kind])}")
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
    if set(d) != {"obstacles"}:
        raise SceneError(f"a scene has one field, 'obstacles' (positions in metres, robot base frame); unknown: "
                         f"{sorted(set(d) - {'obstacles'})}")
    obs = d["obstacles"]
    if not isinstance(obs, list):
        raise SceneError(f"'obstacles' must be a list, got {type(obs).__name__}")
    if len(obs) > MAX_OBSTACLES:
        raise SceneError(f"too many obstacles: {len(obs)} > {MAX_OBSTACLES}")
    return Scene(tuple(parse_obstacle(o, i) for i, o in enumerate(obs)))


def _read_json(path: pathlib.Path, what: str) -> Any:
    """A JSON file, gzip-compressed when its name ends in ``.gz``, or a `SceneError` saying why not."""
    try:
        raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
        return json.loads(raw.decode("utf-8"))
    except (OSError, EOFError, gzip.BadGzipFile, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(f"cannot read {what} {path} (UTF-8 JSON, or gzip-compressed JSON named *.gz): "
                         f"{type(e).__name__}: {e}") from e


def load_scene(path: str | os.PathLike) -> Scene:
    """Load a scene file (``.json``, or ``.json.gz``)."""
    return parse_scene(_read_json(pathlib.Path(path), "scene"))


def save_scene(scene: Scene, path: str | os.PathLike) -> None:
    atomic_write_text(pathlib.Path(path), json.dumps(scene.to_dict(), indent=1))


def atomic_write_bytes(path: pathlib.Path, data: bytes, make_parents: bool = False) -> None:
    """Write `data` to `path` via a temporary file beside it and a rename: a reader (or a killed run)
    never sees half a file. The folder must exist unless `make_parents`."""
    if make_parents:
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def atomic_write_text(path: pathlib.Path, text: str, make_parents: bool = False) -> None:
    """`atomic_write_bytes` of `text` (UTF-8)."""
    atomic_write_bytes(path, text.encode("utf-8"), make_parents)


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


def load_problems(path: str | os.PathLike, robot: Robot | None = None) -> list[Problem]:
    """Load a problem file, a JSON list of problems, or a folder of problem files (sorted by name); with
    `robot`, every problem is checked against it (`check_problem`) as it loads.

    A file may be gzip-compressed (``*.json.gz``); a ``x.json`` that does not exist is read from ``x.json.gz``
    when that exists (the large committed test sets are stored compressed)."""
    p = pathlib.Path(path)
    if p.is_dir():
        files = sorted([*p.glob("*.json"), *p.glob("*.json.gz")])
        if not files:
            raise SceneError(f"{p}: folder holds no .json or .json.gz problem files")
        out = []
        for f in files:
            out += load_problems(f, robot)
        return out
    if not p.exists() and p.suffix == ".json" and p.with_name(p.name + ".gz").exists():
        p = p.with_name(p.name + ".gz")
    d = _read_json(p, "problems")
    problems = [parse_problem(x, f"{p}[{i}]") for i, x in enumerate(d)] if isinstance(d, list) else [parse_problem(d, str(p))]
    if robot is not None:
        for i, prob in enumerate(problems):
            check_problem(robot, prob, f"{p}[{i}]" if isinstance(d, list) else str(p))
    return problems


def check_problem(robot: Robot, prob: Problem, where: str = "problem") -> None:
    """A problem fits `robot`: its robot name, its joint vectors (length and limits) and its contact bodies.

    Raises:
        SceneError: what does not fit, and what is allowed.
    """
    if prob.robot != robot.name:
        raise SceneError(f"{where}: a problem for robot {prob.robot!r}, loaded for {robot.name!r}")
    for key in ("q_start", "q_goal"):
        try:  # the one dof and limit check, shared with the planners' inputs
            validate_configs(robot, getattr(prob, key), what=f"{where}: {key}")
        except ConfigurationError as e:
            raise SceneError(str(e)) from e
    for body, _ in prob.allowed_contacts:
        if body not in robot.body_names:
            raise SceneError(f"{where}: allowed_contacts names robot body {body!r}, which {robot.name} does not have; "
                             f"its bodies: {', '.join(robot.body_names[1:])}")


def save_problems(problems: list[Problem], path: str | os.PathLike) -> None:
    """Write problems as a JSON list, atomically; gzip-compressed when `path` ends in ``.gz``."""
    p = pathlib.Path(path)
    text = json.dumps([pr.to_dict() for pr in problems], indent=1)
    if p.suffix != ".gz":
        atomic_write_text(p, text)
        return
    atomic_write_bytes(p, gzip.compress(text.encode("utf-8"), mtime=0))  # mtime 0: the same problems, the same bytes

