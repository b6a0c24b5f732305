"""Robots: loading an arm's MJCF into a `Robot` pytree, and its forward kinematics in pure JAX.

Two FK paths compute the same thing from the same MuJoCo model:

* `fk_spheres_mjx` calls `mjx.kinematics` on `Robot.mx`, the reference implementation;
* `fk_spheres` is a serial-chain FK (one product per joint, unrolled at trace time) whose constants come from
  `body_pos`, `body_quat`, `jnt_axis`, `jnt_pos` and `geom_pos` of the `mujoco.MjModel`. On CPU it
  is about four orders of magnitude faster than `mjx.kinematics` under vmap (see `make bench`), so
  it is the path every batched consumer (collision checking, CBF guidance) uses.

Both are tested equal to `mujoco.mj_kinematics`.
"""

from __future__ import annotations

import contextlib
import functools
import io
import os
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gadget_jax.errors import ConfigurationError, RobotError

# mujoco-mjx 3.17 prints "Failed to import warp" when the optional GPU backend is absent.
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

ROBOTS_DIR = pathlib.Path(os.environ.get("GADGET_ROBOTS_DIR", pathlib.Path(__file__).resolve().parents[2] / "robots"))
ROBOT_NAMES = ("panda", "gen3_7dof", "gen3_6dof", "ur5")
COLLISION_GROUP = 3  # MJCF geom group of the collision spheres (see robots/build_mjcf.py)


@struct.dataclass
class Robot:
    """An arm: its MuJoCo model, joint limits and collision spheres.

    Array fields are traced leaves; ids, names and the MuJoCo C model are static. Build with
    `load_robot` (outside jit); share across vmap with `in_axes=None`. The MJX model (`mx`, for the reference FK)
    is built from the C model when first asked for and is not a leaf: its ~120 arrays would be flattened and
    handed over at every jitted call that takes the robot (~0.25 ms of dispatch a call on the 2-core CPU).
    """

    q_limits: jax.Array  # (nq, 2) rad
    q_home: jax.Array  # (nq,) rad
    sphere_radius: jax.Array  # (S,) m
    self_pairs: jax.Array  # (P, 2) int32: sphere index pairs checked for self-collision
    name: str = struct.field(pytree_node=False)
    xml_path: str = struct.field(pytree_node=False)
    mj_model: mujoco.MjModel = struct.field(pytree_node=False)
    joint_names: tuple[str, ...] = struct.field(pytree_node=False)
    body_names: tuple[str, ...] = struct.field(pytree_node=False)
    body_parent: tuple[int, ...] = struct.field(pytree_node=False)  # per body (world = 0)
    body_joint: tuple[int, ...] = struct.field(pytree_node=False)  # hinge id per body, -1 if fixed
    sphere_geom_ids: tuple[int, ...] = struct.field(pytree_node=False)  # (S,) MuJoCo geom ids
    sphere_body: tuple[int, ...] = struct.field(pytree_node=False)  # (S,) body id of each sphere
    tcp_site_id: int = struct.field(pytree_node=False)

    @functools.cached_property
    def mx(self) -> mjx.Model:
        """The MJX model of `mj_model` (`mjx.put_model`), built once a `Robot` object, with concrete arrays even when
        first asked for inside a trace (a robot closed over by a jitted function)."""
        with jax.ensure_compile_time_eval():
            return mjx.put_model(self.mj_model)

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def num_spheres(self) -> int:
        return len(self.sphere_geom_ids)


def robot_path(name_or_path: str | os.PathLike) -> pathlib.Path:
    """Resolve a robot name (one of `ROBOT_NAMES`) or an MJCF path to a file path."""
    s = str(name_or_path)
    if s in ROBOT_NAMES:
        return ROBOTS_DIR / f"{s}.xml"
    p = pathlib.Path(s)
    if p.suffix.lower() == ".xml" and p.is_file():
        return p
    if p.suffix.lower() == ".xml" or os.sep in s:
        raise RobotError(f"no MJCF file at {s!r}" + ("" if p.suffix.lower() == ".xml" else " (an MJCF path ends in .xml)")
                         + f"; or give one of the robot names {ROBOT_NAMES}")
    raise RobotError(f"unknown robot {s!r}: expected one of {ROBOT_NAMES} or a path to an MJCF .xml file")


def load_robot(name_or_path: str | os.PathLike) -> Robot:
    """Load an arm from a name in `ROBOT_NAMES` or an MJCF path.

    The model must have only hinge joints (one per moving body, at most), a site named ``tcp``, and
    collision spheres: sphere geoms in group 3 that take part in contacts.

    Raises:
        RobotError: unknown name, unreadable file, or a model that breaks the rules above.
    """
    path = robot_path(name_or_path)
    try:
        m = mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:  # mujoco raises ValueError with the parser message
        raise RobotError(f"cannot load MJCF {path}: {e}") from e
    name = path.stem
    if m.nq != m.njnt or np.any(m.jnt_type != mujoco.mjtJoint.mjJNT_HINGE):
        raise RobotError(f"{path}: only hinge joints are supported (got types {m.jnt_type.tolist()})")
    body_joint = []
    for b in range(m.nbody):
        n = int(m.body_jntnum[b])
        if n > 1:
            raise RobotError(f"{path}: body {b} has {n} joints; at most one per body is supported")
        body_joint.append(int(m.body_jntadr[b]) if n == 1 else -1)
    sphere_ids = tuple(
        g for g in range(m.ngeom)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE and m.geom_group[g] == COLLISION_GROUP
        and (m.geom_contype[g] or m.geom_conaffinity[g])
    )
    if not sphere_ids:
        raise RobotError(f"{path}: no collision spheres (sphere geoms in group {COLLISION_GROUP} with contacts)")
    tcp = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    if tcp < 0:
        raise RobotError(f"{path}: no site named 'tcp'")
    sphere_body = tuple(int(m.geom_bodyid[g]) for g in sphere_ids)
    limits = np.asarray(m.jnt_range, dtype=np.float32)
    unlimited = ~m.jnt_limited.astype(bool)
    limits[unlimited] = (-np.pi, np.pi)
    home = np.asarray(m.key_qpos[0] if m.nkey else np.clip(np.zeros(m.nq), limits[:, 0], limits[:, 1]), np.float32)
    return Robot(
        q_limits=jnp.asarray(limits),
        q_home=jnp.asarray(home),
        sphere_radius=jnp.asarray(m.geom_size[list(sphere_ids), 0], jnp.float32),
        self_pairs=jnp.asarray(_self_pairs(m, sphere_body), jnp.int32).reshape(-1, 2),
        name=name,
        xml_path=str(path),
        mj_model=m,
        joint_names=tuple(m.joint(j).name for j in range(m.njnt)),
        body_names=tuple(m.body(b).name for b in range(m.nbody)),
        body_parent=tuple(int(p) for p in m.body_parentid),
        body_joint=tuple(body_joint),
        sphere_geom_ids=sphere_ids,
        sphere_body=sphere_body,
        tcp_site_id=int(tcp),
    )


def _self_pairs(m: mujoco.MjModel, sphere_body: tuple[int, ...]) -> np.ndarray:
    """Sphere pairs that MuJoCo's collision pipeline would test: different bodies, not
    parent-child (unless the parent is the world), not excluded by <contact><exclude>."""
    excluded = {(int(a), int(b)) for a, b in zip(m.exclude_signature >> 16, m.exclude_signature & 0xFFFF)}
    bodies = np.asarray(sphere_body)
    i, j = np.triu_indices(len(bodies), k=1)
    bi, bj = bodies[i], bodies[j]
    keep = bi != bj
    parent = m.body_parentid
    # MuJoCo filters parent-child pairs unless the parent is the world body (mjDSBL_FILTERPARENT off)
    keep &= ~(((parent[bi] == bj) & (bj != 0)) | ((parent[bj] == bi) & (bi != 0)))
    lo, hi = np.minimum(bi, bj), np.maximum(bi, bj)
    keep &= ~np.array([(int(a), int(b)) in excluded for a, b in zip(lo, hi)], dtype=bool)
    return np.stack([i[keep], j[keep]], axis=-1)


# ---------------------------------------------------------------------------------------------
# Kinematics


def _quat_to_mat(q: jax.Array) -> jax.Array:
    """(..., 4) unit quaternion [w, x, y, z] -> (..., 3, 3) rotation matrix."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


# Every product of the kinematics at full float32: an accelerator's default precision may round float32 products to
# TF32's 10-bit mantissa (a relative error of ~5e-4: ~0.3 mm at the Panda's reach), far above the micrometres the
# certificate and the retreats read (tests/test_precision.py)
_HI = jax.lax.Precision.HIGHEST


def _mm(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.matmul(a, b, precision=_HI)


def _chain_constants(robot: Robot) -> list[tuple]:
    """Per body b >= 1, what its pose needs besides its parent's and its joint angle, from the MuJoCo model in
    float64, rounded once to float32: (parent, joint qpos address or -1, body offset, L, L K, L K^2, joint anchor),
    with L the body's fixed rotation and K the cross-product matrix of its hinge's unit axis. By Rodrigues' formula
    the body's rotation relative to its parent is L + sin(q) L K + (1 - cos(q)) L K^2, so a joint costs one
    product with the parent's rotation; the body offset already holds L times the anchor."""
    m = robot.mj_model
    out = []
    for b in range(1, len(robot.body_parent)):
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, m.body_quat[b])
        L = rot.reshape(3, 3)
        j = robot.body_joint[b]
        if j < 0:
            out.append((robot.body_parent[b], -1, m.body_pos[b], L, None, None, None))
            continue
        a = m.jnt_axis[j]
        K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        anchor = m.jnt_pos[j]
        out.append((robot.body_parent[b], int(m.jnt_qposadr[j]), m.body_pos[b] + L @ anchor, L, L @ K, L @ K @ K,
                    anchor if np.any(anchor) else None))
    f32 = lambda x: None if x is None else np.asarray(x, np.float32)  # noqa: E731
    return [(p, adr, *map(f32, arrays)) for p, adr, *arrays in out]


def fk_bodies(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World pose of every body for one configuration (serial-chain FK, pure JAX).

    Args:
        robot: the arm.
        q: (nq,) joint angles, rad.

    Returns:
        xpos (nbody, 3) in m and xmat (nbody, 3, 3), as `mujoco.MjData.xpos/xmat` after
        `mj_kinematics` (body 0 is the world).
    """
    xpos, xmat = _chain(robot, q)
    return jnp.stack(xpos), jnp.stack(xmat)


def _chain(robot: Robot, q: jax.Array) -> tuple[list[jax.Array], list[jax.Array]]:
    """`fk_bodies` as lists of each body's (3,) position and (3, 3) rotation (body 0 the world)."""
    _check_q_shape(robot, q)
    xpos = [jnp.zeros(3, q.dtype)]
    xmat = [jnp.eye(3, dtype=q.dtype)]
    for p, adr, offset, L, LK, LK2, anchor in _chain_constants(robot):
        local = L if adr < 0 else L + jnp.sin(q[adr]) * LK + (1.0 - jnp.cos(q[adr])) * LK2
        if p == 0:  # the world's rotation is the identity
            pos, rot = jnp.asarray(offset, q.dtype), jnp.asarray(local, q.dtype)
        else:
            pos, rot = xpos[p] + _mm(xmat[p], offset), _mm(xmat[p], local)
        if anchor is not None:  # a hinge away from the body origin: rotate about the anchor
            pos = pos - _mm(rot, anchor)
        xpos.append(pos)
        xmat.append(rot)
    return xpos, xmat


def _sphere_runs(robot: Robot) -> list[tuple[int, int, int]]:
    """(body, first, end) of each run of consecutive collision spheres on one body (every arm here lists its
    spheres body by body: one run a body)."""
    ids = list(robot.sphere_body)
    runs, first = [], 0
    for k in range(1, len(ids) + 1):
        if k == len(ids) or ids[k] != ids[first]:
            runs.append((int(ids[first]), first, k))
            first = k
    return runs


# How `fk_spheres` gives each sphere its body's frame, read when a program is traced: "gather" indexes the stacked
# frames by sphere (one gather, whose gradient is a scatter-add); "runs" broadcasts each body's frame over its run
# of spheres and concatenates the runs (no gather: the gradient is a sum over each run). The same centres bit for
# bit, the gradient up to the order of its sums (tests/test_robot.py). "runs" is an A/B candidate for
# accelerators, where the CBF's gradients ran the scatter-add as kernels of their own (docs/results.md, "Sphere
# frames without a gather"); not a default yet.
SPHERE_FRAMES = "gather"


def fk_spheres(robot: Robot, q: jax.Array) -> jax.Array:
    """Collision-sphere centres (S, 3) in the base (world) frame, m, for q (nq,). Pure JAX: each sphere's body frame
    (`SPHERE_FRAMES`) applied to its offset in one product for all spheres."""
    xpos, xmat = _chain(robot, q)
    local = np.asarray(robot.mj_model.geom_pos[list(robot.sphere_geom_ids)], np.float32)  # (S, 3), as mjx's
    if SPHERE_FRAMES == "runs":
        runs = _sphere_runs(robot)
        pos = jnp.concatenate([jnp.broadcast_to(xpos[b], (hi - lo, 3)) for b, lo, hi in runs])
        rot = jnp.concatenate([jnp.broadcast_to(xmat[b], (hi - lo, 3, 3)) for b, lo, hi in runs])
    else:
        ids = np.asarray(robot.sphere_body)
        pos, rot = jnp.stack(xpos)[ids], jnp.stack(xmat)[ids]
    return pos + jnp.einsum("sij,sj->si", rot, local, precision=_HI)


def fk_tcp(robot: Robot, q: jax.Array) -> tuple[jax.Array, jax.Array]:
    """TCP site position (3,) m and rotation matrix (3, 3) in the base frame for q (nq,)."""
    xpos, xmat = fk_bodies(robot, q)
    b = int(robot.mj_model.site_bodyid[robot.tcp_site_id])
    local_pos = jnp.asarray(robot.mj_model.site_pos[robot.tcp_site_id], jnp.float32)
    local_rot = _quat_to_mat(jnp.asarray(robot.mj_model.site_quat[robot.tcp_site_id], jnp.float32))
    return xpos[b] + _mm(xmat[b], local_pos), _mm(xmat[b], local_rot)


def fk_spheres_mjx(robot: Robot, q: jax.Array) -> jax.Array:
    """Reference path: collision-sphere centres (S, 3) from `mjx.kinematics`."""
    _check_q_shape(robot, q)
    d = mjx.make_data(robot.mx).replace(qpos=q)
    d = mjx.kinematics(robot.mx, d)
    return d.geom_xpos[np.asarray(robot.sphere_geom_ids)]


# ---------------------------------------------------------------------------------------------
# Input validation (host side, concrete values)


def _check_q_shape(robot: Robot, q) -> None:
    if q.shape != (robot.dof,):
        raise ConfigurationError(f"{robot.name}: q must have shape ({robot.dof},), got {tuple(q.shape)}")


def validate_configs(robot: Robot, q, *, what: str = "q", check_limits: bool = True, tol: float = 1e-6) -> np.ndarray:
    """Check concrete joint configurations of shape (..., dof) and return them as float32 numpy.

    The one home of the dof and joint-limit checks: `gadget_jax.scene.files.check_problem` calls it for a
    problem's q_start and q_goal (and re-raises as a `SceneError`).

    Raises:
        ConfigurationError: wrong trailing dimension (the message says the robot's dof), non-finite values,
            or (with `check_limits`) a joint outside `robot.q_limits` by more than `tol` rad; the message
            names the joint (index and name), its value and its limits, and counts the other violations.
    """
    try:
        arr = np.asarray(q, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ConfigurationError(f"{what}: not a numeric array ({e})") from e
    if arr.ndim == 0 or arr.shape[-1] != robot.dof:
        got = f"{arr.shape}" + (f", {arr.shape[-1]} joint values" if arr.ndim else "")
        raise ConfigurationError(f"{what}: expected shape (..., {robot.dof}) for {robot.name} ({robot.dof} dof), got {got}")
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ConfigurationError(f"{what}: non-finite value at index {tuple(int(i) for i in bad)}")
    if check_limits:
        lim = np.asarray(robot.q_limits, np.float64)
        out = (arr < lim[:, 0] - tol) | (arr > lim[:, 1] + tol)
        if np.any(out):
            idx = tuple(int(i) for i in np.argwhere(out)[0])
            j, more = idx[-1], int(np.count_nonzero(out)) - 1
            raise ConfigurationError(
                f"{what}: joint {j} ({robot.joint_names[j]}) = {arr[idx]:.4f} rad"
                + (f" at index {idx}" if arr.ndim > 1 else "")
                + f" is outside its limits [{lim[j, 0]:.4f}, {lim[j, 1]:.4f}] rad (tolerance {tol:g})"
                + (f"; and {more} more joint value(s) outside" if more else ""))
    return arr.astype(np.float32)


def random_configs(robot: Robot, key: jax.Array, num: int) -> jax.Array:
    """`num` configurations drawn uniformly within the joint limits, (num, nq)."""
    u = jax.random.uniform(key, (num, robot.dof))
    return robot.q_limits[:, 0] + u * (robot.q_limits[:, 1] - robot.q_limits[:, 0])
