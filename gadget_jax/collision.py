"""Collision checking of robot configurations and paths against a scene and against the robot itself.

Three implementations of the same rules (robot collision spheres vs obstacle primitives, and the
robot's sphere pairs that MuJoCo would test for self-collision, see `Robot.self_pairs`):

* `check_paths` / `state_distances`: pure JAX, batched, differentiable signed distances
  (`gadget_jax.geometry`). The production path.
* `check_states_mjx`: `mjx.collision` on the combined robot + scene model, the independent cross-check.
* `reference_check`: MuJoCo's C collision (`mj_collision` verdict, `mj_geomDistance` distances).

Plus the host-side checkers for single states and motions (OMPL's validity callbacks, the expert
data, `plan`'s start/goal checks), where a jitted call per state would pay JAX's dispatch overhead:
`HostChecker` (compiled with numba, in `gadget_jax.hostcheck`, importable from here) and
`NumpyHostChecker` below (MuJoCo C kinematics + numpy), the reference it is tested against and its
fallback where numba is missing.

A configuration is in collision when any checked pair has signed distance < 0. Spheres of bodies
welded to the world (the base) are checked against obstacles here, which MuJoCo's own pipeline
skips (it never collides two world-welded bodies); the scene generators keep obstacles clear of
the base, so the verdicts agree on generated scenes.
"""

from __future__ import annotations

import contextlib
import functools
import io
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from gadget_jax.errors import ConfigurationError
from gadget_jax.geometry import boxes_sdf, cylinders_sdf, point_sphere_sdf, safe_norm
from gadget_jax.robot import Robot, fk_spheres, validate_configs
from gadget_jax.scene import Scene, SceneArrays, scene_arrays, scene_model

with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

DEFAULT_RESOLUTION = 0.01  # rad: no joint moves more than this between two checked states


@struct.dataclass
class AllowMask:
    """Sphere-vs-obstacle-slot pairs that are allowed to touch (True = not checked)."""

    spheres: jax.Array  # (S, Ns) bool
    boxes: jax.Array  # (S, Nb) bool
    cylinders: jax.Array  # (S, Nc) bool


def allow_mask(robot: Robot, scene: Scene, arrays: SceneArrays,
               allowed_contacts: tuple[tuple[str, str], ...] = (), *, host: bool = False) -> AllowMask:
    """Build the `AllowMask` for (robot body name, obstacle name) pairs (numpy arrays with `host`)."""
    names = scene.obstacle_names()
    body_of = np.asarray(robot.sphere_body)
    out = []
    for ids in (arrays.sphere_ids, arrays.box_ids, arrays.cyl_ids):
        m = np.zeros((robot.num_spheres, len(ids)), bool)
        for body_name, obstacle in allowed_contacts:
            if body_name not in robot.body_names:
                raise ConfigurationError(f"allowed contact names robot body {body_name!r}; bodies: {robot.body_names[1:]}")
            if obstacle not in names:
                raise ConfigurationError(f"allowed contact names obstacle {obstacle!r}, not in the scene {names}")
            b = robot.body_names.index(body_name)
            o = names.index(obstacle)
            for slot, idx in enumerate(ids):
                if idx == o:
                    m[body_of == b, slot] = True
        out.append(m if host else jnp.asarray(m))
    return AllowMask(*out)


def scene_check_inputs(robot: Robot, scene: Scene | SceneArrays,
                       allowed_contacts: tuple[tuple[str, str], ...] = ()) -> tuple[SceneArrays, AllowMask]:
    """(arrays, allow mask) of a Scene with its allowed contacts, or of SceneArrays (no contacts allowed).

    Raises:
        ConfigurationError: allowed_contacts given with SceneArrays (they name obstacles, which arrays lack).
    """
    if isinstance(scene, Scene):
        arrays = scene_arrays(scene)
        return arrays, allow_mask(robot, scene, arrays, allowed_contacts)
    if allowed_contacts:
        raise ConfigurationError("allowed_contacts needs the Scene (obstacle names), not SceneArrays")
    return scene, no_allow_mask(robot, scene)


def no_allow_mask(robot: Robot, arrays: SceneArrays) -> AllowMask:
    s = robot.num_spheres
    return AllowMask(jnp.zeros((s, arrays.spheres.shape[0]), bool), jnp.zeros((s, arrays.boxes_pos.shape[0]), bool),
                     jnp.zeros((s, arrays.cyl_pos.shape[0]), bool))


# ---------------------------------------------------------------------------------------------
# Pure JAX distances


def sphere_scene_distances(centres: jax.Array, radii: jax.Array, arrays: SceneArrays,
                           allow: AllowMask | None = None) -> jax.Array:
    """Signed distance of each robot sphere to its nearest obstacle, (S,) m (+inf for no obstacle).

    Args:
        centres: (S, 3) sphere centres; radii: (S,).
        arrays: the scene; allow: pairs to skip.
    """
    d_s = point_sphere_sdf(centres[:, None, :], arrays.spheres[None, :, :3], arrays.spheres[None, :, 3]) - radii[:, None]
    d_b = boxes_sdf(centres, arrays.boxes_pos, arrays.boxes_rot, arrays.boxes_half) - radii[:, None]
    d_c = cylinders_sdf(centres, arrays.cyl_pos, arrays.cyl_rot, arrays.cyl_size[:, 0], arrays.cyl_size[:, 1]) \
        - radii[:, None]
    keep_s, keep_b, keep_c = arrays.sphere_mask[None], arrays.box_mask[None], arrays.cyl_mask[None]
    if allow is not None:
        keep_s, keep_b, keep_c = keep_s & ~allow.spheres, keep_b & ~allow.boxes, keep_c & ~allow.cylinders
    inf = jnp.inf
    # initial=inf: a type with no slots (capacity 0) contributes +inf
    return jnp.minimum(jnp.minimum(jnp.min(jnp.where(keep_s, d_s, inf), axis=1, initial=inf),
                                   jnp.min(jnp.where(keep_b, d_b, inf), axis=1, initial=inf)),
                       jnp.min(jnp.where(keep_c, d_c, inf), axis=1, initial=inf))


def self_distances(robot: Robot, centres: jax.Array) -> jax.Array:
    """Signed distance of every self-collision sphere pair, (P,) m.

    The differences c_i - c_j of all P pairs come from one (P, S) x (S, 3) product with a +-1
    selection matrix (exact: one rounding, as a direct subtraction): gathering c_i and c_j per state
    costs ~5x more on CPU under vmap (measured 32 vs 6.5 us a Panda state, 704 pairs; the (3, P) layout
    keeps the norm over contiguous rows).
    """
    i, j = robot.self_pairs[:, 0], robot.self_pairs[:, 1]
    sel = self_pair_selection(robot, centres.dtype)
    d = jnp.matmul(centres.T, sel.T, precision=jax.lax.Precision.HIGHEST)  # (3, P) c_i - c_j
    return safe_norm(d, axis=0) - (robot.sphere_radius[i] + robot.sphere_radius[j])


def self_pair_selection(robot: Robot, dtype=jnp.float32) -> jax.Array:
    """(P, S) matrix with +1 at (p, i_p) and -1 at (p, j_p) for the self pairs (i_p, j_p): sel @ centres
    gives every pair's c_i - c_j in one product (`self_distances`, `guidance.self_barrier`), whose
    backward pass is a product too (a gather's is a scatter-add, slow on CPU)."""
    s = jnp.arange(robot.num_spheres)
    i, j = robot.self_pairs[:, :1], robot.self_pairs[:, 1:]
    return ((s == i).astype(dtype) - (s == j).astype(dtype))


def state_distances(robot: Robot, arrays: SceneArrays, q: jax.Array,
                    allow: AllowMask | None = None) -> tuple[jax.Array, jax.Array]:
    """(per-sphere scene distance (S,), self-pair distance (P,)) for one configuration q (nq,)."""
    c = fk_spheres(robot, q)
    return sphere_scene_distances(c, robot.sphere_radius, arrays, allow), self_distances(robot, c)


def state_mins(robot: Robot, arrays: SceneArrays, q: jax.Array,
               allow: AllowMask | None = None) -> tuple[jax.Array, jax.Array]:
    """(smallest signed distance over scene and self pairs, over scene pairs only) for q (nq,), m."""
    d_scene, d_self = state_distances(robot, arrays, q, allow)
    m = jnp.min(d_scene)
    return (jnp.minimum(m, jnp.min(d_self)) if d_self.shape[0] else m), m


def state_min_distance(robot: Robot, arrays: SceneArrays, q: jax.Array, allow: AllowMask | None = None) -> jax.Array:
    """Smallest signed distance over all checked pairs (scene and self) for q (nq,); < 0 = collision."""
    return state_mins(robot, arrays, q, allow)[0]


@struct.dataclass
class CheckResult:
    """Per-path collision verdicts (numpy or JAX arrays)."""

    valid: jax.Array  # (B,) bool: within limits and no collision at any checked state
    waypoint_collision: jax.Array  # (B, T) bool: the waypoint itself is in collision
    segment_collision: jax.Array  # (B, T-1) bool: some state on segment [k, k+1] is in collision
    within_limits: jax.Array  # (B,) bool
    min_distance: jax.Array  # (B,) m: smallest signed distance over scene and self pairs, all states
    min_scene_distance: jax.Array  # (B,) m: clearance to obstacles only, all states
    num_substeps: int = struct.field(pytree_node=False, default=1)


def interpolate_path(x: jax.Array, num_substeps: int) -> jax.Array:
    """(T, nq) -> ((T-1) * num_substeps + 1, nq): linear interpolation, waypoints included."""
    s = jnp.arange(num_substeps, dtype=x.dtype) / num_substeps  # (n,)
    seg = x[:-1, None, :] + s[None, :, None] * (x[1:] - x[:-1])[:, None, :]  # (T-1, n, nq)
    return jnp.concatenate([seg.reshape(-1, x.shape[-1]), x[-1:]], axis=0)


def _check_one_path(robot: Robot, arrays: SceneArrays, allow: AllowMask, x: jax.Array, num_substeps: int):
    dense = interpolate_path(x, num_substeps)  # (M, nq)
    d_all, d_scene = jax.vmap(lambda q: state_mins(robot, arrays, q, allow))(dense)  # (M,) each
    coll = d_all < 0.0
    wp = coll[::num_substeps]  # (T,)
    n_seg = x.shape[0] - 1
    seg_states = coll[:-1].reshape(n_seg, num_substeps)
    seg = jnp.any(seg_states, axis=1) | coll[num_substeps::num_substeps]  # include the segment's end
    lim = robot.q_limits
    inside = jnp.all((x >= lim[:, 0] - 1e-6) & (x <= lim[:, 1] + 1e-6))
    return wp, seg, inside, jnp.min(d_all), jnp.min(d_scene)


def check_paths_arrays(robot: Robot, arrays: SceneArrays, allow: AllowMask, paths: jax.Array,
                       num_substeps: int, batch_size: int = 8) -> CheckResult:
    """Core of `check_paths` for (B, T, nq) paths and a static number of substeps per segment.

    The obstacle ids of `arrays` are static pytree fields used only for reporting: they are dropped
    before the jitted call, so that every scene of one capacity bucket shares one compilation instead
    of one per id layout (with them, nearly every new scene recompiled).
    """
    return _check_paths_jit(robot, arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=()), allow, paths,
                            num_substeps, batch_size)


@functools.partial(jax.jit, static_argnames=("num_substeps", "batch_size"))
def _check_paths_jit(robot: Robot, arrays: SceneArrays, allow: AllowMask, paths: jax.Array,
                     num_substeps: int, batch_size: int) -> CheckResult:
    wp, seg, inside, dmin, dscene = jax.lax.map(
        lambda x: _check_one_path(robot, arrays, allow, x, num_substeps), paths, batch_size=batch_size)
    valid = inside & ~jnp.any(wp, axis=1) & ~jnp.any(seg, axis=1)
    return CheckResult(valid=valid, waypoint_collision=wp, segment_collision=seg, within_limits=inside,
                       min_distance=dmin, min_scene_distance=dscene, num_substeps=num_substeps)


def check_states_arrays(robot: Robot, arrays: SceneArrays, allow: AllowMask, qs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`state_mins` of (K, nq) states: ((K,), (K,)) m, < 0 = collision. Like `check_paths_arrays`, drops
    the static obstacle ids before the jitted call (one compilation per capacity bucket)."""
    return _check_states_jit(robot, arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=()), allow, qs)


@jax.jit
def _check_states_jit(robot: Robot, arrays: SceneArrays, allow: AllowMask, qs: jax.Array) -> tuple[jax.Array, jax.Array]:
    return jax.vmap(lambda q: state_mins(robot, arrays, q, allow))(qs)


def substeps_for(paths, resolution: float = DEFAULT_RESOLUTION) -> int:
    """Substeps per segment so that no joint moves more than `resolution` between checked states,
    rounded up to a power of two so that similar batches share one compilation."""
    p = np.asarray(paths)
    step = float(np.max(np.abs(np.diff(p, axis=-2)))) if p.shape[-2] > 1 else 0.0
    n = max(1, math.ceil(step / resolution - 1e-9))
    return 1 << (n - 1).bit_length()


def check_paths(robot: Robot, scene: Scene | SceneArrays, paths, *, resolution: float = DEFAULT_RESOLUTION,
                allowed_contacts: tuple[tuple[str, str], ...] = (), batch_size: int = 8) -> CheckResult:
    """Check (B, T, nq) paths at every waypoint and along every segment.

    Segments are interpolated linearly in joint space so that no joint moves more than `resolution`
    rad between checked states. Joint limits are part of validity (reported, not raised), so
    sampled paths that leave the limits come back invalid rather than as an error.

    Args:
        robot: the arm.
        scene: a `Scene` (needed for `allowed_contacts`) or pre-packed `SceneArrays`.
        paths: (B, T, nq) or (T, nq) joint paths, rad; T >= 1.
        resolution: max joint step between checked states, rad.
        allowed_contacts: (robot body, obstacle name) pairs that may touch.

    Returns:
        `CheckResult` with numpy arrays.

    Raises:
        ConfigurationError: wrong shape or dof, or non-finite values.
    """
    arr = validate_configs(robot, paths, what="paths", check_limits=False)
    single = arr.ndim == 2
    if single:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1] < 1:
        raise ConfigurationError(f"paths: expected shape (B, T, {robot.dof}) with T >= 1, got {arr.shape}")
    if not (resolution > 0):
        raise ConfigurationError(f"resolution must be > 0 rad, got {resolution}")
    arrays, allow = scene_check_inputs(robot, scene, allowed_contacts)
    if arr.shape[1] == 1:  # a single waypoint: duplicate it so the segment logic applies
        arr = np.concatenate([arr, arr], axis=1)
        n = 1
    else:
        n = substeps_for(arr, resolution)
    res = check_paths_arrays(robot, arrays, allow, jnp.asarray(arr), n, batch_size=min(batch_size, arr.shape[0]))
    res = jax.tree.map(np.asarray, res)
    if paths is not None and np.asarray(paths).shape[-2] == 1:
        res = res.replace(waypoint_collision=res.waypoint_collision[:, :1], segment_collision=res.segment_collision[:, :0])
    if single:
        res = jax.tree.map(lambda a: a[0], res)
    return res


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
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        coll[n] = any(d.contact[c].dist < 0 for c in range(d.ncon))
        if with_distances:
            dscene[n] = min((mujoco.mj_geomDistance(m, d, a, b, 10.0, fromto) for a, b in pairs_scene), default=np.inf)
            dself[n] = min((mujoco.mj_geomDistance(m, d, a, b, 10.0, fromto) for a, b in pairs_self), default=np.inf)
    return coll, dscene, dself


# ---------------------------------------------------------------------------------------------
# Host-side checker for sampling-based planners


MOTION_CHUNK = 16  # states per vectorised pass of NumpyHostChecker.motion_valid


def __getattr__(name: str):
    """`HostChecker` lives in `gadget_jax.hostcheck`, which imports this module: re-exported lazily (PEP 562)."""
    if name == "HostChecker":
        from gadget_jax.hostcheck import HostChecker

        return HostChecker
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


class NumpyHostChecker:
    """Collision checks of single states and short motions with MuJoCo's C kinematics and numpy.

    The same geometry and rules as `check_paths` (tested equal). The reference implementation of the
    compiled `HostChecker` (same API and verdicts, tested equal, 10-50x faster per state) and its
    fallback where numba is missing. Not thread-safe (one `MjData`).
    """

    def __init__(self, robot: Robot, scene: Scene, allowed_contacts: tuple[tuple[str, str], ...] = (),
                 resolution: float = DEFAULT_RESOLUTION):
        self.robot = robot
        self.model = robot.mj_model
        self.data = mujoco.MjData(self.model)
        self.resolution = resolution
        self.geom_ids = np.asarray(robot.sphere_geom_ids)
        self.radii = np.asarray(robot.sphere_radius, np.float64)
        self.pair_i, self.pair_j = np.asarray(robot.self_pairs).T
        self.pair_r = self.radii[self.pair_i] + self.radii[self.pair_j]
        self.lim = np.asarray(robot.q_limits, np.float64)
        self.num_checks = 0
        a = scene_arrays(scene, host=True)
        allow = allow_mask(robot, scene, a, allowed_contacts, host=True)
        self._sph = a.spheres[a.sphere_mask].astype(np.float64)
        self._sph_keep = ~allow.spheres[:, a.sphere_mask]  # (S, ns)
        self._box = (a.boxes_pos[a.box_mask].astype(np.float64), a.boxes_rot[a.box_mask].astype(np.float64),
                     a.boxes_half[a.box_mask].astype(np.float64))
        self._box_keep = ~allow.boxes[:, a.box_mask]
        self._cyl = (a.cyl_pos[a.cyl_mask].astype(np.float64), a.cyl_rot[a.cyl_mask].astype(np.float64),
                     a.cyl_size[a.cyl_mask].astype(np.float64))
        self._cyl_keep = ~allow.cylinders[:, a.cyl_mask]
        # every primitive frame in one matmul: local_b = (c - p_b) R_b = c R_b - p_b R_b, with the R_b side
        # by side (3, 3 nb) and the offsets p_b R_b flattened (3 nb,)
        self._box_frames = self._frames(*self._box[:2])
        self._cyl_frames = self._frames(*self._cyl[:2])
        # squared overlap thresholds (see _overlaps); allowed pairs get -1 so that they never count
        self._box_r2 = np.where(self._box_keep, self.radii[:, None] ** 2, -1.0)
        self._cyl_r2 = np.where(self._cyl_keep, self.radii[:, None] ** 2, -1.0)
        # (S, S) self thresholds: (r_i + r_j)^2 on checked pairs, -1 elsewhere
        self._self_r2 = np.full((robot.num_spheres, robot.num_spheres), -1.0)
        self._self_r2[self.pair_i, self.pair_j] = self.pair_r**2
        self._lo, self._hi = self.lim[:, 0] - 1e-6, self.lim[:, 1] + 1e-6
        self._sph_r2 = np.where(self._sph_keep, (self._sph[None, :, 3] + self.radii[:, None]) ** 2, -1.0)
        self._sph_c = np.ascontiguousarray(self._sph[:, :3])
        self._sph_sq = np.einsum("ij,ij->i", self._sph_c, self._sph_c)

    def sphere_centres(self, q) -> np.ndarray:
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.geom_xpos[self.geom_ids]

    def distances(self, q) -> tuple[float, float]:
        """(min scene distance, min self distance) for one state, m."""
        c = self.sphere_centres(q)
        d = np.inf
        if len(self._sph):
            ds = np.linalg.norm(c[:, None] - self._sph[None, :, :3], axis=-1) - self._sph[None, :, 3] - self.radii[:, None]
            d = min(d, np.min(np.where(self._sph_keep, ds, np.inf)))
        dself = np.inf
        if len(self.pair_i):
            dself = float(np.min(np.linalg.norm(c[self.pair_i] - c[self.pair_j], axis=-1) - self.pair_r))
        return min(d, self._primitive_distance(c)), dself

    def scene_distances(self, qs) -> np.ndarray:
        """(n,) min scene distance (m) of states qs (n, dof): `distances(q)[0]` of each (the compiled
        `HostChecker` computes them in one loop)."""
        qs = np.asarray(qs, np.float64).reshape(-1, self.robot.dof)
        return np.array([self.distances(q)[0] for q in qs], np.float64)

    @staticmethod
    def _frames(pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R side by side (3, 3 n), offsets p_b R_b (3 n,)) of n primitive frames (world-from-primitive)."""
        return (np.ascontiguousarray(rot.transpose(1, 0, 2).reshape(3, -1)),
                np.einsum("bj,bji->bi", pos, rot).reshape(-1))

    def _local(self, c: np.ndarray, frames: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        """Sphere centres c (..., S, 3) in every primitive's frame: (..., S, n, 3)."""
        r, off = frames
        return (c @ r - off).reshape(*c.shape[:-1], -1, 3)

    def _box_excess(self, c: np.ndarray) -> np.ndarray:
        """|local| - half of sphere centres c (..., S, 3) in every box's frame: (..., S, nb, 3)."""
        return np.abs(self._local(c, self._box_frames)) - self._box[2]

    def _cyl_excess(self, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(radial, axial) excess of sphere centres c (..., S, 3) over every cylinder: two (..., S, nc)."""
        local = self._local(c, self._cyl_frames)
        size = self._cyl[2]
        return (np.sqrt(np.square(local[..., 0]) + np.square(local[..., 1])) - size[:, 0],
                np.abs(local[..., 2]) - size[:, 1])

    def _primitive_distance(self, c: np.ndarray) -> float:
        """Min signed distance of sphere centres c (S, 3) to the boxes and cylinders."""
        d = np.inf
        if len(self._box[0]):
            qv = self._box_excess(c)
            ds = (np.sqrt(np.square(np.maximum(qv, 0.0)).sum(-1)) + np.minimum(qv.max(-1), 0.0)
                  - self.radii[:, None])
            d = min(d, np.min(np.where(self._box_keep, ds, np.inf)))
        if len(self._cyl[0]):
            dr, dz = self._cyl_excess(c)
            ds = (np.minimum(np.maximum(dr, dz), 0.0)
                  + np.sqrt(np.square(np.maximum(dr, 0.0)) + np.square(np.maximum(dz, 0.0))) - self.radii[:, None])
            d = min(d, np.min(np.where(self._cyl_keep, ds, np.inf)))
        return float(d)

    def _overlaps(self, c: np.ndarray) -> np.ndarray:
        """(n,) True where the spheres at centres c (n, S, 3) overlap an obstacle they may not touch or
        a self pair. Squared-distance tests (no square roots but the cylinders' radial one); float64
        keeps the cancellation error of |a|^2 + |b|^2 - 2 a.b at ~1e-16 m^2."""
        bad = np.zeros(len(c), bool)
        sq = np.einsum("nij,nij->ni", c, c)
        if len(self._sph):  # overlap iff |c - s|^2 < (r + r_s)^2
            d2 = sq[:, :, None] + self._sph_sq - 2.0 * (c @ self._sph_c.T)
            bad |= (d2 < self._sph_r2).any(axis=(1, 2))
        if len(self.pair_i):  # the full (S, S) matrix: one matmul beats gathering the pairs
            d2 = sq[:, :, None] + sq[:, None, :] - 2.0 * (c @ c.transpose(0, 2, 1))
            bad |= (d2 < self._self_r2).any(axis=(1, 2))
        # outside a primitive its signed distance is |max(q, 0)| - r (inside it is negative), so a sphere
        # overlaps exactly when |max(q, 0)|^2 < r^2 (r > 0); _box_r2 / _cyl_r2 hold -1 where allowed
        if len(self._box[0]):
            qv = np.maximum(self._box_excess(c), 0.0)
            bad |= (np.einsum("nsbi,nsbi->nsb", qv, qv) < self._box_r2).any(axis=(1, 2))
        if len(self._cyl[0]):
            dr, dz = (np.maximum(e, 0.0) for e in self._cyl_excess(c))
            bad |= (dr * dr + dz * dz < self._cyl_r2).any(axis=(1, 2))
        return bad

    def states_valid(self, qs) -> np.ndarray:
        """(n,) bool for states qs (n, dof): within limits and collision-free (`is_valid` of each, in
        one vectorised pass after MuJoCo's kinematics of each state)."""
        qs = np.asarray(qs, np.float64).reshape(-1, self.robot.dof)
        self.num_checks += len(qs)
        ok = ((qs >= self._lo) & (qs <= self._hi)).all(axis=1)
        if not ok.any():
            return ok
        c = np.zeros((len(qs), len(self.geom_ids), 3))  # out-of-limit states keep zeros: invalid anyway
        for k, q in enumerate(qs):
            if ok[k]:
                c[k] = self.sphere_centres(q)
        return ok & ~self._overlaps(c)

    def is_valid(self, q) -> bool:
        """True if q is within limits and collision-free (same verdict as `check_paths`): `states_valid`
        of one state, without its batching (OMPL's state sampler calls this once per sample)."""
        self.num_checks += 1
        q = np.asarray(q, np.float64)
        if not ((q >= self._lo) & (q <= self._hi)).all():  # written so that NaN fails, as in states_valid
            return False
        return not self._overlaps(self.sphere_centres(q)[None])[0]

    def motion_states(self, q0, q1) -> np.ndarray:
        """The states `motion_valid` checks on the straight segment q0 -> q1: (n + 1, dof), endpoints
        included, no joint stepping more than `resolution`."""
        q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
        n = max(1, math.ceil(float(np.max(np.abs(q1 - q0))) / self.resolution - 1e-9))
        return q0 + (q1 - q0) * (np.arange(n + 1) / n)[:, None]

    def path_states(self, path) -> np.ndarray:
        """Every state `path_valid` checks on a (T, nq) path, in order: each segment's `motion_states` without
        its end, then the last waypoint (the same floats, built in one numpy pass)."""
        p = np.asarray(path, np.float64)
        d = np.diff(p, axis=0)
        n = np.maximum(1, np.ceil(np.abs(d).max(axis=1, initial=0.0) / self.resolution - 1e-9)).astype(np.int64)
        seg = np.repeat(np.arange(len(d)), n)
        i = np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)
        return np.concatenate([p[seg] + d[seg] * (i / n[seg])[:, None], p[-1:]])

    def batch_states(self, path) -> np.ndarray:
        """The states `check_paths` checks on this (T, nq) path alone: every segment cut into the same
        power-of-two number of sub-segments (`substeps_for`), waypoints included (float64). A coarser power
        of two gives a subset of them, so a batch that holds this path checks these states too."""
        p = np.asarray(path, np.float64)
        if len(p) == 1:
            return p
        n = substeps_for(p, self.resolution)
        seg = p[:-1, None, :] + (np.arange(n) / n)[None, :, None] * np.diff(p, axis=0)[:, None, :]
        return np.concatenate([seg.reshape(-1, p.shape[1]), p[-1:]])

    def path_valid_strict(self, path) -> bool:
        """`path_valid`, and every state of `batch_states` valid too: the path passes this checker's motion
        check and (up to float32 rounding) a `check_paths` of it alone. The two discretise a segment
        differently, and a state of one between two of the other can touch an obstacle that both of the
        other's miss (by well under a millimetre): a path handed to a user must pass both."""
        return self.path_valid(path) and self._all_valid(self.batch_states(path))

    def _all_valid(self, states: np.ndarray) -> bool:
        """True if every state is valid: `states_valid` in chunks of `MOTION_CHUNK`, in order, stopping at the
        first chunk with an invalid state."""
        return all(self.states_valid(states[lo:lo + MOTION_CHUNK]).all() for lo in range(0, len(states), MOTION_CHUNK))

    def motion_valid(self, q0, q1) -> bool:
        """True if every state of `motion_states(q0, q1)` is valid. They go through `states_valid` in
        chunks of `MOTION_CHUNK`, from q0, stopping at the first chunk with an invalid state."""
        return self._all_valid(self.motion_states(q0, q1))

    def path_valid(self, path) -> bool:
        """True if every waypoint and every segment of a (T, nq) path is valid at `resolution`."""
        p = np.asarray(path, np.float64)
        if len(p) == 1:
            return self.is_valid(p[0])
        return all(self.motion_valid(p[k], p[k + 1]) for k in range(len(p) - 1))
