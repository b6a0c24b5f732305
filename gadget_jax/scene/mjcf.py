"""The combined robot + scene MuJoCo model (`scene_model`), for the reference checks and physics.
"""

from __future__ import annotations

import mujoco

from gadget_jax.errors import SceneError
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.primitives import OBSTACLE_GROUP, Box, Scene, Sphere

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

