"""Obstacle primitives (`Sphere`, `Box`, `Cylinder`) and `Scene`, a validated tuple of them in the robot
base frame (metres). Files: `gadget_jax.scene.files`; arrays: `gadget_jax.scene.arrays`; the MuJoCo
model: `gadget_jax.scene.mjcf`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from gadget_jax.errors import SceneError

OBSTACLE_TYPES = ("sphere", "box", "cylinder")
MAX_OBSTACLES = 256
OBSTACLE_GROUP = 0  # MJCF geom group of obstacles in `scene_model` (robot spheres: 3, visuals: 1)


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
        from gadget_jax.scene.files import parse_scene  # local: the file formats build on these types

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
