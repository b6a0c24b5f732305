"""The JAX checker: robot collision spheres against a scene's primitives and against the robot
itself, as pure, batched, differentiable signed distances (`gadget_jax.check.geometry`).

`check_paths` / `state_distances` are the production path on every device. The same rules have a
host backend for single states and motions (`gadget_jax.check.host`, compiled; its numpy reference
`gadget_jax.check.host_numpy`) and two independent references (`gadget_jax.check.reference`: MJX and
MuJoCo's C collision); the checked pairs are the robot's spheres vs obstacle primitives and the sphere
pairs that MuJoCo would test for self-collision (`Robot.self_pairs`).

A configuration is in collision when any checked pair has signed distance < 0. Spheres of bodies
welded to the world (the base) are checked against obstacles here, which MuJoCo's own pipeline
skips (it never collides two world-welded bodies); the scene generators keep obstacles clear of
the base, so the verdicts agree on generated scenes.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.check.geometry import boxes_sdf, cylinders_sdf, point_sphere_sdf, safe_norm
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import Robot, fk_spheres, validate_configs
from gadget_jax.scene.arrays import SceneArrays, scene_arrays
from gadget_jax.scene.primitives import Scene

DEFAULT_RESOLUTION = 0.01  # rad: no joint moves more than this between two checked states
# Budget of the dense pass: a path gets at most (T - 1) x MAX_SUBSTEPS checked states (an L-infinity length of
# (T - 1) x 64 x resolution: 40 rad at T = 64 and 0.01 rad); a longer path is not verified (invalid). A per-path
# budget, not a per-segment cap: zero-shot arms with wide joint ranges (UR5, +-2 pi) get sampled paths with single
# segments over 1 rad that are fine to verify (f0bcf46: every UR5 sample had one, so a 64-substep cap per segment
# rejected all of them), while garbage (a random model's paths) still costs a bounded number of states.
MAX_SUBSTEPS = 64


@struct.dataclass
class AllowMask:
    """Sphere-vs-obstacle-slot pairs that are allowed to touch (True = not checked)."""

    spheres: jax.Array  # (S, Ns) bool
    boxes: jax.Array  # (S, Nb) bool
    cylinders: jax.Array  # (S, Nc) bool


def allow_mask(robot: Robot, scene: Scene, arrays: SceneArrays,
               allowed_contacts: tuple[tuple[str, str], ...] = (), *, host: bool = False) -> AllowMask:
    """Build the `AllowMask` for (robot body name, obstacle name) pairs (numpy arrays with `host`).

    Raises:
        ConfigurationError: a pair that is not two names, or a name the robot or the scene does not have.
    """
    names = scene.obstacle_names()
    check_allowed_contacts(robot, names, allowed_contacts)
    body_of = np.asarray(robot.sphere_body)
    out = []
    for ids in (arrays.sphere_ids, arrays.box_ids, arrays.cyl_ids):
        m = np.zeros((robot.num_spheres, len(ids)), bool)
        for body_name, obstacle in allowed_contacts:
            b = robot.body_names.index(body_name)
            o = names.index(obstacle)
            for slot, idx in enumerate(ids):
                if idx == o:
                    m[body_of == b, slot] = True
        out.append(m if host else jnp.asarray(m))
    return AllowMask(*out)


def check_allowed_contacts(robot: Robot, obstacles: tuple[str, ...], allowed_contacts) -> None:
    """Every allowed contact is a (robot body, obstacle name) pair of names that exist (`obstacles`: the scene's)."""
    for pair in allowed_contacts:
        if not (isinstance(pair, tuple | list) and len(pair) == 2 and all(isinstance(n, str) for n in pair)):
            raise ConfigurationError(f"allowed_contacts must be (robot body, obstacle name) pairs, got {pair!r}")
        body, obstacle = pair
        if body not in robot.body_names:
            raise ConfigurationError(f"allowed_contacts names robot body {body!r}, which {robot.name} does not have; "
                                     f"its bodies: {', '.join(robot.body_names[1:])}")
        if obstacle not in obstacles:
            raise ConfigurationError(f"allowed_contacts names obstacle {obstacle!r}, which the scene does not have; "
                                     f"its obstacles: {', '.join(obstacles) or 'none'}")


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


SLOT_CHUNK = 8  # obstacle slots a chunked pass evaluates at once (`sphere_scene_distances`)
CHUNKED_PASS: bool | None = None  # the obstacle pass at trace time: None = chunked on a CPU, dense elsewhere


def sphere_scene_distances(centres: jax.Array, radii: jax.Array, arrays: SceneArrays,
                           allow: AllowMask | None = None, *, chunked: bool | None = None) -> jax.Array:
    """Signed distance of each robot sphere to its nearest obstacle, (S,) m (+inf for no obstacle).

    Exact: every filled slot of every primitive type is tested. On a CPU the slots go in chunks of
    `SLOT_CHUNK` (`_chunked_min`) and chunks past the last filled slot are skipped, so a scene padded to
    the standard capacity (`scene.arrays.STANDARD_CAPACITY`, one compilation for every ordinary scene)
    costs about what its own obstacle count does. On accelerators the pass is dense over all slots (a
    skipped chunk would be a branch, i.e. a synchronisation, per chunk and state pass).

    Args:
        centres: (S, 3) sphere centres; radii: (S,).
        arrays: the scene; allow: pairs to skip.
        chunked: the chunked pass (None: `CHUNKED_PASS`, whose None means on a CPU); the result is the same
            either way, to float32 rounding.
    """
    keep_s, keep_b, keep_c = arrays.sphere_mask[None], arrays.box_mask[None], arrays.cyl_mask[None]
    if allow is not None:
        keep_s, keep_b, keep_c = keep_s & ~allow.spheres, keep_b & ~allow.boxes, keep_c & ~allow.cylinders
    r = radii[:, None]
    kinds = (
        (lambda sp: point_sphere_sdf(centres[:, None, :], sp[None, :, :3], sp[None, :, 3]) - r,
         (arrays.spheres,), arrays.sphere_mask, keep_s),
        (lambda pos, rot, half: boxes_sdf(centres, pos, rot, half) - r,
         (arrays.boxes_pos, arrays.boxes_rot, arrays.boxes_half), arrays.box_mask, keep_b),
        (lambda pos, rot, size: cylinders_sdf(centres, pos, rot, size[:, 0], size[:, 1]) - r,
         (arrays.cyl_pos, arrays.cyl_rot, arrays.cyl_size), arrays.cyl_mask, keep_c),
    )
    if chunked is None:
        chunked = jax.default_backend() == "cpu" if CHUNKED_PASS is None else CHUNKED_PASS
    out = jnp.full(centres.shape[:1], jnp.inf, centres.dtype)
    for dist, slots, filled, keep in kinds:
        if filled.shape[0] == 0:  # a type with no slots (capacity 0) contributes +inf
            continue
        if chunked and filled.shape[0] % SLOT_CHUNK == 0:
            out = _chunked_min(dist, slots, filled, keep, out)
        else:
            out = jnp.minimum(out, jnp.min(jnp.where(keep, dist(*slots), jnp.inf), axis=1))
    return out


def _chunked_min(dist, slots: tuple[jax.Array, ...], filled: jax.Array, keep: jax.Array, m0: jax.Array) -> jax.Array:
    """min(m0, min over slots of where(keep, dist(*slots), inf)), (S,), `SLOT_CHUNK` slots at a time, skipping the
    chunks after the last filled slot (`lax.cond` on a count of the slots, not of the states: under a vmap over
    states it stays a branch). Slots are filled as a prefix (`scene_arrays`), but any mask is handled."""
    k = filled.shape[0]
    n_chunks = k // SLOT_CHUNK
    last = jnp.max(jnp.where(filled, jnp.arange(1, k + 1), 0))  # filled slots lie in [0, last)
    active = (last + SLOT_CHUNK - 1) // SLOT_CHUNK
    xs = tuple(a.reshape((n_chunks, SLOT_CHUNK) + a.shape[1:]) for a in slots)
    keeps = jnp.moveaxis(keep.reshape(keep.shape[0], n_chunks, SLOT_CHUNK), 1, 0)  # (n_chunks, S | 1, C)

    def body(m, inp):
        i, part, kp = inp
        m = jax.lax.cond(i < active, lambda: jnp.minimum(m, jnp.min(jnp.where(kp, dist(*part), jnp.inf), axis=1)),
                         lambda: m)
        return m, None

    m, _ = jax.lax.scan(body, m0, (jnp.arange(n_chunks), xs, keeps))
    return m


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


def segment_states(paths: np.ndarray, resolution: float = DEFAULT_RESOLUTION, max_substeps: int | None = MAX_SUBSTEPS
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The interior states that verify (B, T, dof) paths at `resolution`, segment by segment.

    Segment k of a path gets n_k = ceil(max_j |x_{k+1,j} - x_{k,j}| / resolution) substeps, i.e. its
    states x_k + (i / n_k)(x_{k+1} - x_k), i = 1 .. n_k - 1: with the waypoints, no joint moves more
    than `resolution` between consecutive checked states. Each segment gets its own count, so a path
    costs about its L-infinity length / resolution states instead of (T - 1) times its longest
    segment's count. A path whose counts sum to more than (T - 1) x `max_substeps` is over budget: it
    gets no interior states (its n are 1) and ``over`` marks it (`check_samples` rejects it); None: no budget.

    Returns:
        states (K, dof) float32, seg (K,) int64 segment index b * (T - 1) + k of each state,
        n (B, T - 1) substeps per segment, and over (B,) bool.
    """
    p = np.asarray(paths, np.float32)
    B, T, dof = p.shape
    d = np.diff(p, axis=1)  # (B, T-1, dof)
    n = np.maximum(1, np.ceil(np.max(np.abs(d), axis=-1) / resolution - 1e-9)).astype(np.int64)
    over = n.sum(axis=1) > (T - 1) * max_substeps if max_substeps is not None else np.zeros(B, bool)
    n[over] = 1
    counts = (n - 1).ravel()
    seg = np.repeat(np.arange(B * (T - 1)), counts)
    first = np.cumsum(counts) - counts  # index of each segment's first interior state
    i = np.arange(len(seg)) - np.repeat(first, counts) + 1
    u = (i / np.repeat(n.ravel(), counts)).astype(np.float32)[:, None]
    states = p[:, :-1].reshape(-1, dof)[seg] + u * d.reshape(-1, dof)[seg]
    return states.astype(np.float32), seg, n, over


def substeps_for(paths, resolution: float = DEFAULT_RESOLUTION) -> int:
    """Substeps per segment so that no joint moves more than `resolution` between checked states,
    rounded up to a power of two so that similar batches share one compilation."""
    p = np.asarray(paths)
    step = float(np.max(np.abs(np.diff(p, axis=-2)))) if p.shape[-2] > 1 else 0.0
    n = max(1, math.ceil(step / resolution - 1e-9))
    return 1 << (n - 1).bit_length()


STATE_CALLS = (4096, 512)  # states per call of a state pass: one compilation each, padding < 512


def eval_states(fn, states: np.ndarray, sizes: tuple[int, int] = STATE_CALLS) -> tuple[np.ndarray, np.ndarray]:
    """fn (K, dof) -> two arrays with a leading axis K, over any number of states, in calls of the two `sizes`
    (the large one while more than its padding is left, then the small one: one compilation each), as numpy."""
    outs, k = [], 0
    while k < len(states):
        size = sizes[0] if len(states) - k > sizes[0] - sizes[1] else sizes[1]
        part = states[k:k + size]
        pad = np.concatenate([part, np.repeat(part[:1], size - len(part), axis=0)])
        a, b = fn(jnp.asarray(pad))
        outs.append((np.asarray(a)[: len(part)], np.asarray(b)[: len(part)]))
        k += size
    if not outs:  # no states: empty arrays of the outputs' trailing shapes, from one call of the small size (already
        # compiled after the first; `jax.eval_shape` would trace `fn` anew at every call)
        a, b = fn(jnp.zeros((sizes[1],) + states.shape[1:], states.dtype))
        return np.zeros((0,) + a.shape[1:], a.dtype), np.zeros((0,) + b.shape[1:], b.dtype)
    return np.concatenate([o[0] for o in outs]), np.concatenate([o[1] for o in outs])


def check_paths(robot: Robot, scene: Scene | SceneArrays, paths, *, resolution: float = DEFAULT_RESOLUTION,
                allowed_contacts: tuple[tuple[str, str], ...] = ()) -> CheckResult:
    """Check (B, T, nq) paths at every waypoint and along every segment.

    Segments are interpolated linearly in joint space, each at its own substep count so that no joint
    moves more than `resolution` rad between checked states: the states of `segment_states` (no budget),
    the same states `HostChecker` and the samplers' checks visit. Joint limits are part of validity
    (reported, not raised), so sampled paths that leave the limits come back invalid rather than as an
    error. A check at states is discrete: `gadget_jax.check.certify` says whether the continuous path is free.

    Args:
        robot: the arm.
        scene: a `Scene` (needed for `allowed_contacts`) or pre-packed `SceneArrays`.
        paths: (B, T, nq) or (T, nq) joint paths, rad; T >= 1.
        resolution: max joint step between checked states, rad.
        allowed_contacts: (robot body, obstacle name) pairs that may touch.

    Returns:
        `CheckResult` with numpy arrays; `num_substeps` is the largest per-segment count.

    Raises:
        ConfigurationError: wrong shape or dof, non-finite values, or a resolution that is not a positive number.
    """
    arr = validate_configs(robot, paths, what="paths", check_limits=False)
    single = arr.ndim == 2
    if single:
        arr = arr[None]
    if arr.ndim != 3 or arr.shape[1] < 1:
        raise ConfigurationError(f"paths: expected shape (B, T, {robot.dof}) with T >= 1, got {arr.shape}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise ConfigurationError(f"resolution must be a positive number of rad, got {resolution}")
    arrays, allow = scene_check_inputs(robot, scene, allowed_contacts)
    fn = lambda qs: check_states_arrays(robot, arrays, allow, qs)  # noqa: E731
    B, T, dof = arr.shape
    w_all, w_scene = eval_states(fn, arr.reshape(-1, dof))
    w_all, w_scene = w_all.reshape(B, T), w_scene.reshape(B, T)
    wp = w_all < 0.0
    if T > 1:
        states, seg, n, _ = segment_states(arr, resolution, max_substeps=None)
    else:
        states, seg, n = np.zeros((0, dof), np.float32), np.zeros(0, np.int64), np.ones((B, 0), np.int64)
    s_all, s_scene = eval_states(fn, states)
    segc = np.zeros(B * max(T - 1, 0), bool)
    np.logical_or.at(segc, seg, s_all < 0.0)
    segc = segc.reshape(B, max(T - 1, 0)) | wp[:, :-1] | wp[:, 1:]
    dmin, dsc = w_all.min(axis=1), w_scene.min(axis=1)
    if len(seg):
        np.minimum.at(dmin, seg // (T - 1), s_all)
        np.minimum.at(dsc, seg // (T - 1), s_scene)
    lim = np.asarray(robot.q_limits)
    inside = np.all((arr >= lim[:, 0] - 1e-6) & (arr <= lim[:, 1] + 1e-6), axis=(1, 2))
    res = CheckResult(valid=inside & ~wp.any(axis=1) & ~segc.any(axis=1), waypoint_collision=wp,
                      segment_collision=segc, within_limits=inside, min_distance=dmin, min_scene_distance=dsc,
                      num_substeps=int(n.max(initial=1)))
    if single:
        res = jax.tree.map(lambda a: a[0], res)
    return res
