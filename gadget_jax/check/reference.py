"""The independent references that the project's checkers are tested against: MJX's collision
(`check_states_mjx`) and MuJoCo's C collision (`reference_check`) on the combined robot + scene model, and MuJoCo's
C kinematics for the sphere centres (`reference_sphere_centres`).

Both use MuJoCo's collision rules, so spheres of world-welded bodies (the base) are not checked
against obstacles; the scene generators keep obstacles clear of the base, so the verdicts agree with
`gadget_jax.check.device.check_paths` on generated scenes.
"""

from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.scene.mjcf import scene_model
from gadget_jax.scene.primitives import Scene

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx


# ---------------------------------------------------------------------------------------------
# MJX cross-check


def _mjx_contact_dist(d: mjx.Data) -> jax.Array:
    """Contact distances of an MJX `Data` after `mjx.collision` (layout differs across releases)."""
    contact = d._impl.contact if hasattr(d, "_impl") and hasattr(d._impl, "contact") else d.contact
    return contact.dist


@functools.partial(jax.jit, static_argnames=())
def _mjx_min_dist(mx: mjx.Model, qs: jax.Array) -> jax.Array:
    def one(q):
        d = mjx.make_data(mx).replace(qpos=q)
        d = mjx.kinematics(mx, d)
        d = mjx.collision(mx, d)
        dist = _mjx_contact_dist(d)
        return jnp.min(dist) if dist.shape[0] else jnp.inf
    return jax.vmap(one)(qs)


def check_states_mjx(robot: Robot, scene: Scene, qs, allowed_contacts: tuple[tuple[str, str], ...] = ()) -> np.ndarray:
    """MJX verdicts for (N, nq) states on the combined model: True = collision (some contact with
    distance < 0). Uses MuJoCo's collision rules, so world-welded (base) spheres are not checked."""
    arr = validate_configs(robot, qs, what="qs", check_limits=False).reshape(-1, robot.dof)
    m = scene_model(robot, scene, allowed_contacts)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT  # collision only
    mx = mjx.put_model(m)
    return np.asarray(_mjx_min_dist(mx, jnp.asarray(arr)) < 0.0)


# ---------------------------------------------------------------------------------------------
# MuJoCo C reference


def reference_check(robot: Robot, scene: Scene, qs, allowed_contacts: tuple[tuple[str, str], ...] = (),
                    with_distances: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MuJoCo's C collision on the combined model for (N, nq) states.

    Returns:
        collision (N,) bool from `mj_collision` (a contact with dist < 0), min scene distance (N,)
        and min self distance (N,) from `mj_geomDistance` over exactly the pairs `check_paths` checks
        (NaN when `with_distances` is False).
    """
    arr = validate_configs(robot, qs, what="qs", check_limits=False).reshape(-1, robot.dof)
    m = scene_model(robot, scene, allowed_contacts)
    d = mujoco.MjData(m)
    names = scene.obstacle_names()
    obstacle_geoms = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names]
    allowed = {(robot.body_names.index(b), names.index(o)) for b, o in allowed_contacts}
    pairs_scene = [(g, og) for s, g in enumerate(robot.sphere_geom_ids) for k, og in enumerate(obstacle_geoms)
                   if (robot.sphere_body[s], k) not in allowed]
    pairs_self = [(robot.sphere_geom_ids[i], robot.sphere_geom_ids[j]) for i, j in np.asarray(robot.self_pairs)]
    coll = np.zeros(len(arr), bool)
    dscene = np.full(len(arr), np.nan)
    dself = np.full(len(arr), np.nan)
    fromto = np.zeros(6)
    for n, q in enumerate(arr):
        coll[n] = bool(_penetrating_contacts(m, d, q))
        if with_distances:
            dscene[n] = min((mujoco.mj_geomDistance(m, d, a, b, 10.0, fromto) for a, b in pairs_scene), default=np.inf)
            dself[n] = min((mujoco.mj_geomDistance(m, d, a, b, 10.0, fromto) for a, b in pairs_self), default=np.inf)
    return coll, dscene, dself


def reference_sphere_centres(robot: Robot, qs) -> np.ndarray:
    """(K, S, 3) the collision-sphere centres of (K, dof) configurations by MuJoCo's C `mj_kinematics` (float64), m:
    the reference of `robot.arm.fk_spheres`."""
    m, d = robot.mj_model, mujoco.MjData(robot.mj_model)
    out = []
    for q in np.asarray(qs, np.float64).reshape(-1, robot.dof):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        out.append(d.geom_xpos[list(robot.sphere_geom_ids)].copy())
    return np.asarray(out)


def _penetrating_contacts(m: mujoco.MjModel, d: mujoco.MjData, q: np.ndarray) -> list:
    """The contacts with distance < 0 of `mj_collision` at configuration q (MuJoCo's collision verdict)."""
    d.qpos[:] = q
    mujoco.mj_kinematics(m, d)
    mujoco.mj_collision(m, d)
    return [d.contact[c] for c in range(d.ncon) if d.contact[c].dist < 0]


def explain_collision(robot: Robot, scene: Scene, q, allowed_contacts: tuple[tuple[str, str], ...] = ()) -> str:
    """Which bodies touch at one configuration, in words: the deepest contact of MuJoCo's C collision on the
    combined model (robot body and obstacle name, or two robot bodies, and the penetration in mm); "" when
    MuJoCo reports none (e.g. a sphere of a world-welded base, which MuJoCo never collides).

    Args:
        q: (nq,) rad.
    """
    arr = validate_configs(robot, q, what="q", check_limits=False).reshape(-1, robot.dof)[0]
    m = scene_model(robot, scene, allowed_contacts)
    contacts = _penetrating_contacts(m, mujoco.MjData(m), arr)
    if not contacts:
        return ""
    deepest = min(contacts, key=lambda c: c.dist)
    obstacles = set(scene.obstacle_names())

    def who(geom: int) -> str:
        name = m.geom(geom).name
        return f"obstacle {name!r}" if name in obstacles else f"robot body {m.body(int(m.geom_bodyid[geom])).name!r}"

    a, b = sorted((who(deepest.geom1), who(deepest.geom2)), key=lambda s: s.startswith("obstacle"))
    return f"{a} touches {b} (penetration {-1e3 * deepest.dist:.1f} mm)"
