"""A path free in continuous time, not only at its checked states: a certificate from the chain's geometry.

A path is checked at discrete states (`check.device.segment_states`: no joint moves more than `resolution`
between two of them). Between two checked states q_a and q_b of a straight joint-space segment, the centre
of collision sphere s moves at most

    L_s = sum_j |q_b,j - q_a,j| R_sj,

where R_sj bounds the distance of the centre from joint j's anchor over every configuration (a hinge moves a
point at a speed equal to its distance from the axis, at most its distance from the anchor); R_sj = 0 when
joint j does not move the sphere. `lever_arms` computes R from the MJCF chain by the triangle inequality (the
offsets of the bodies between joint j and the sphere), exactly for a sphere on joint j's own body. A
self pair's distance changes only through the joints that move one sphere of it and not the other
(`pair_lever_arms`).

Signed distances to the obstacles are 1-Lipschitz in the centre (a minimum of exact signed distances, for
primitives and for voxel cubes alike), so along the interval the distance d(t) stays above
max(d_a - t L, d_b - (1 - t) L), whose minimum over t in [0, 1] is

    lb = min(d_a, d_b, (d_a + d_b - L) / 2).

The path is certified free when every interval's lb, over every sphere and every self pair, exceeds
`CERT_EPS` (float32 rounding of the distances). Where an interval's bound fails with both ends free, it is
halved (`certify_path`, up to `max_depth` times: the bound halves with it); a path that still fails is not
certified. The certified clearance is the smallest lb: no point of the continuous path comes closer.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.check.device import (
    DEFAULT_RESOLUTION,
    MAX_SUBSTEPS,
    AllowMask,
    eval_states,
    scene_check_inputs,
    segment_states,
    self_distances,
    sphere_scene_distances,
)
from gadget_jax.check.field import VoxelField, cached_field
from gadget_jax.check.voxels import map_state_chunks, sphere_voxel_distances, voxel_allow, voxel_sphere_vectors
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, fk_spheres, validate_configs
from gadget_jax.scene.arrays import SceneArrays
from gadget_jax.scene.primitives import Scene

# m: a certified interval clears every obstacle and self pair by more than this; 4.5x the largest difference
# between the float32 distances here and MuJoCo's float64 kinematics with the float64 host distances, 2.2e-7 m
# over 2,000 states of 40 shelf, bin, cage and bookshelf test problems (2026-12-23)
CERT_EPS = 1e-6
MAX_DEPTH = 14  # halvings of a failing interval before the path is given up (the bound shrinks 16,384x)
MAX_STATES = 1 << 17  # states one certification may evaluate (a bound on the work for paths that graze)
CERT_CALLS = (2048, 256)  # states per call of the state-vector evaluation: one compilation each


def lever_arms(robot: Robot) -> np.ndarray:
    """(S, dof) m: R_sj, an upper bound of |d c_s / d q_j| over every configuration (module docstring).

    For the hinge j of body a and a sphere on body b below it (or on a itself), the centre's distance from
    joint j's anchor equals |p - jnt_pos_j|, p the centre in a's frame; for b = a, p is the sphere's fixed
    offset and the exact distance from the axis is used; else p is bounded by the chain's offsets,
    |body_pos| + 2 |jnt_pos| per hinged body between them (the joint rotates about its anchor).
    """
    m = robot.mj_model
    S, dof = robot.num_spheres, robot.dof
    R = np.zeros((S, dof))
    for s, (g, b) in enumerate(zip(robot.sphere_geom_ids, robot.sphere_body)):
        reach = float(np.linalg.norm(m.geom_pos[g]))  # bound of |p| in the current body's frame
        child, body = None, b
        while body > 0:
            if child is not None:  # move the bound from the child's frame to this body's frame
                jc = robot.body_joint[child]
                reach += float(np.linalg.norm(m.body_pos[child])) + (
                    2.0 * float(np.linalg.norm(m.jnt_pos[jc])) if jc >= 0 else 0.0)
            j = robot.body_joint[body]
            if j >= 0:
                anchor = m.jnt_pos[j]
                if body == b:  # the sphere is fixed in this body: its exact distance from the axis
                    axis = m.jnt_axis[j] / np.linalg.norm(m.jnt_axis[j])
                    R[s, m.jnt_qposadr[j]] = float(np.linalg.norm(np.cross(axis, m.geom_pos[g] - anchor)))
                else:
                    R[s, m.jnt_qposadr[j]] = reach + float(np.linalg.norm(anchor))
            child, body = body, robot.body_parent[body]
    return R


def pair_lever_arms(robot: Robot, R: np.ndarray | None = None) -> np.ndarray:
    """(P, dof) m: the rate bound of each self pair's distance per joint: a joint that moves both spheres
    (or neither) leaves their distance unchanged, one that moves one of them changes it by at most its R."""
    R = lever_arms(robot) if R is None else R
    pairs = np.asarray(robot.self_pairs).reshape(-1, 2)
    moved = _moves(robot)  # R > 0 only where a joint moves the sphere; a sphere on an axis moves with R = 0
    i, j = pairs[:, 0], pairs[:, 1]
    only_i, only_j = moved[i] & ~moved[j], moved[j] & ~moved[i]
    return np.where(only_i, R[i], 0.0) + np.where(only_j, R[j], 0.0)


def _moves(robot: Robot) -> np.ndarray:
    """(S, dof) bool: joint j is an ancestor (or the own joint) of sphere s's body."""
    out = np.zeros((robot.num_spheres, robot.dof), bool)
    qadr = robot.mj_model.jnt_qposadr
    for s, b in enumerate(robot.sphere_body):
        body = b
        while body > 0:
            j = robot.body_joint[body]
            if j >= 0:
                out[s, qadr[j]] = True
            body = robot.body_parent[body]
    return out


@struct.dataclass
class Levers:
    """The rate bounds of a robot (`lever_arms`, `pair_lever_arms`), float32 device arrays."""

    spheres: jax.Array  # (S, dof) m
    pairs: jax.Array  # (P, dof) m


def robot_levers(robot: Robot) -> Levers:
    R = lever_arms(robot)
    return Levers(spheres=jnp.asarray(R, jnp.float32), pairs=jnp.asarray(pair_lever_arms(robot, R), jnp.float32))


def interval_bound(d_a, d_b, L):
    """min(d_a, d_b, (d_a + d_b - L) / 2): the lower bound of a 1-Lipschitz distance along an interval whose
    ends are d_a, d_b and whose point moves at most L (any array module)."""
    return np.minimum(np.minimum(d_a, d_b), 0.5 * (d_a + d_b - L)) if isinstance(d_a, np.ndarray) else \
        jnp.minimum(jnp.minimum(d_a, d_b), 0.5 * (d_a + d_b - L))


def state_vectors(robot: Robot, obstacles: SceneArrays | VoxelSet, allow: AllowMask | jax.Array | None, q: jax.Array
                  ) -> tuple[jax.Array, jax.Array]:
    """(per-sphere obstacle distance (S,), per-self-pair distance (P,)) at q, m (traced). `allow`: a Scene's
    `AllowMask`, or for voxels the (S,) spheres that may touch the target voxels (`check.voxels.voxel_allow`)."""
    c = fk_spheres(robot, q)
    if isinstance(obstacles, VoxelSet):
        d_obs = sphere_voxel_distances(c, robot.sphere_radius, obstacles, allow)
    else:
        d_obs = sphere_scene_distances(c, robot.sphere_radius, obstacles, allow)
    return d_obs, self_distances(robot, c)


def states_vectors(robot: Robot, obstacles: SceneArrays | VoxelSet, allow: AllowMask | jax.Array | None, qs: jax.Array,
                   field: VoxelField | None = None) -> tuple[jax.Array, jax.Array]:
    """`state_vectors` of (K, dof) states ((K, S), (K, P)); voxels with their `field` go through
    `voxel_sphere_vectors` (the same values below `FIELD_EXACT_BELOW`, lower bounds of at least it above)."""
    if field is not None and isinstance(obstacles, VoxelSet):
        return voxel_sphere_vectors(robot, obstacles, field, qs, allow)
    return jax.vmap(lambda q: state_vectors(robot, obstacles, allow, q))(qs)


def interval_bounds(levers: Levers, qa, qb, oa, ob, pa, pb):
    """(all pairs, obstacles only) lower bounds of intervals qa -> qb (I, dof) given the state vectors at
    their ends (oa, ob (I, S); pa, pb (I, P)); traced or numpy."""
    xp = np if isinstance(qa, np.ndarray) else jnp
    dq = xp.abs(qb - qa)
    if xp is np:
        motion_o, motion_p = dq @ np.asarray(levers.spheres).T, dq @ np.asarray(levers.pairs).T
    else:  # at full float32 on accelerators (no TF32 rounding of the bound)
        hi = jax.lax.Precision.HIGHEST
        motion_o = jnp.matmul(dq, jnp.asarray(levers.spheres).T, precision=hi)
        motion_p = jnp.matmul(dq, jnp.asarray(levers.pairs).T, precision=hi)
    lo = interval_bound(oa, ob, motion_o).min(axis=1, initial=xp.inf)
    lp = interval_bound(pa, pb, motion_p).min(axis=1, initial=xp.inf)
    return xp.minimum(lo, lp), lo


@jax.jit
def _vectors_jit(robot: Robot, obstacles, allow, qs: jax.Array, field: VoxelField | None = None):
    return states_vectors(robot, obstacles, allow, qs, field)


def _vectors(robot: Robot, obstacles, allow, states: np.ndarray, field: VoxelField | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
    """`states_vectors` of (K, dof) states, in calls of the `CERT_CALLS` sizes (numpy)."""
    return eval_states(lambda qs: _vectors_jit(robot, obstacles, allow, qs, field), np.asarray(states, np.float32),
                       CERT_CALLS)


@struct.dataclass
class Certificate:
    """The continuous-time verdict of one path.

    Attributes:
        certified: every point of the continuous path clears the obstacles and the self pairs by more than
            `CERT_EPS`, and every checked state lies within the joint limits.
        clearance: m, the smallest certified lower bound over the path, obstacles and self pairs (an under-
            estimate of the true smallest distance); when a checked state is within `CERT_EPS` of contact, its
            distance (negative: the penetration depth).
        scene_clearance: m, the same over the obstacles only.
        num_states: states evaluated, refinements included.
        depth: halvings the tightest interval needed (0: the checked states alone certify the path).
    """

    certified: bool = struct.field(pytree_node=False)
    clearance: float = struct.field(pytree_node=False)
    scene_clearance: float = struct.field(pytree_node=False)
    num_states: int = struct.field(pytree_node=False)
    depth: int = struct.field(pytree_node=False)


def path_states(path: np.ndarray, resolution: float = DEFAULT_RESOLUTION) -> np.ndarray:
    """Every state a check visits on a (T, dof) path, in order: each segment's start and its interior
    `segment_states`, then the last waypoint (float32, as the device checks compute)."""
    p = np.asarray(path, np.float32)
    if len(p) == 1:
        return p
    interior, seg, _, _ = segment_states(p[None], resolution)
    order = np.concatenate([np.arange(len(p) - 1), seg])  # segment index of every state
    kind = np.concatenate([np.zeros(len(p) - 1), np.ones(len(seg))])  # waypoint first within its segment
    states = np.concatenate([p[:-1], interior])[np.lexsort((kind, order))]
    return np.concatenate([states, p[-1:]])


def certify_path(robot: Robot, obstacles: Scene | SceneArrays | VoxelSet, path, *,
                 allowed_contacts: tuple[tuple[str, str], ...] = (), resolution: float = DEFAULT_RESOLUTION,
                 max_depth: int = MAX_DEPTH, levers: Levers | None = None) -> Certificate:
    """Certify a (T, dof) path free in continuous time (module docstring), refining failing intervals.

    Raises:
        ConfigurationError: a malformed path (`validate_configs`) or resolution.
    """
    p = validate_configs(robot, path, what="path", check_limits=False)
    if p.ndim != 2 or len(p) < 1:
        raise ConfigurationError(f"path: expected shape (T, {robot.dof}) with T >= 1, got {p.shape}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise ConfigurationError(f"resolution must be a positive number of rad, got {resolution}")
    arrays, allow, field = _inputs(robot, obstacles, allowed_contacts)
    lev = jax.tree.map(np.asarray, robot_levers(robot) if levers is None else levers)
    lim = np.asarray(robot.q_limits)
    inside = bool(np.all((p >= lim[:, 0] - 1e-6) & (p <= lim[:, 1] + 1e-6)))
    qs = path_states(p, resolution)
    o, pp = _vectors(robot, arrays, allow, qs, field)
    return _refine(robot, arrays, allow, lev, qs, o, pp, inside, max_depth, field)


def _inputs(robot: Robot, obstacles: Scene | SceneArrays | VoxelSet, allowed_contacts: tuple[tuple[str, str], ...]):
    """(obstacle arrays, allow mask, voxel field or None) of the state vectors for `obstacles`."""
    if isinstance(obstacles, VoxelSet):
        return obstacles, voxel_allow(robot, obstacles, allowed_contacts), cached_field(obstacles)
    arrays, allow = scene_check_inputs(robot, obstacles, allowed_contacts)
    return arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=()), allow, None


def state_distances(robot: Robot, obstacles: Scene | SceneArrays | VoxelSet, states, *,
                    allowed_contacts: tuple[tuple[str, str], ...] = ()) -> tuple[np.ndarray, np.ndarray]:
    """The certificate's state vectors of (K, dof) states, numpy: ((K, S) each sphere's obstacle distance with the
    allowed contacts left out, (K, P) each checked self pair's distance), m."""
    arrays, allow, field = _inputs(robot, obstacles, allowed_contacts)
    qs = np.asarray(states, np.float32).reshape(-1, robot.dof)
    return _vectors(robot, arrays, allow, qs, field)


def _refine(robot, arrays, allow, lev, qs, o, pp, inside, max_depth, field=None) -> Certificate:
    """Halve the intervals whose bound fails, level by level (`certify_path`)."""
    state_min = np.minimum(o.min(axis=1, initial=np.inf), pp.min(axis=1, initial=np.inf))
    n_states, worst, worst_scene = len(qs), np.inf, np.inf
    if len(qs) == 1 or state_min.min() <= CERT_EPS:  # a single state, or a checked state (nearly) in contact
        c = float(state_min.min())
        return Certificate(certified=len(qs) == 1 and c > CERT_EPS and inside, clearance=c,
                           scene_clearance=float(o.min(initial=np.inf)), num_states=n_states, depth=0)
    a, b = qs[:-1], qs[1:]
    oa, ob, pa, pb = o[:-1], o[1:], pp[:-1], pp[1:]
    depth = 0
    while True:
        lb, lb_o = interval_bounds(lev, a, b, oa, ob, pa, pb)
        done = lb > CERT_EPS
        if np.any(done):
            worst, worst_scene = min(worst, float(lb[done].min())), min(worst_scene, float(lb_o[done].min()))
        if np.all(done):
            return Certificate(certified=inside, clearance=worst, scene_clearance=worst_scene, num_states=n_states,
                               depth=depth)
        keep = ~done
        a, b, oa, ob, pa, pb = a[keep], b[keep], oa[keep], ob[keep], pa[keep], pb[keep]
        depth += 1
        if depth > max_depth or n_states + len(a) > MAX_STATES:
            return Certificate(certified=False, clearance=float(lb[keep].min()), scene_clearance=float(lb_o[keep].min()),
                               num_states=n_states, depth=depth - 1)
        mid = (0.5 * (a.astype(np.float64) + b)).astype(np.float32)
        om, pm = _vectors(robot, arrays, allow, mid, field)
        n_states += len(mid)
        m_min = np.minimum(om.min(axis=1, initial=np.inf), pm.min(axis=1, initial=np.inf))
        if m_min.min() <= CERT_EPS:  # a state between two checked ones is (nearly) in contact: not certifiable
            return Certificate(certified=False, clearance=float(m_min.min()), scene_clearance=float(om.min()),
                               num_states=n_states, depth=depth)
        a, b = np.concatenate([a, mid]), np.concatenate([mid, b])
        oa, ob = np.concatenate([oa, om]), np.concatenate([om, ob])
        pa, pb = np.concatenate([pa, pm]), np.concatenate([pm, pb])


CERT_CHUNK = 1024  # states per lax.map slice of the device certificate (bounds the memory under vmap)
REFINE = 64  # the device splits a failing interval into this many (its bound shrinks 64x: 6 host halvings)
MAX_REFINED = 256  # failing intervals the device refines per path; more, and the path goes to the host
# sub-intervals still failing after the first split that the device splits again into `REFINE` (4,096x in all: 12
# host halvings). A path into a goal 16-130 um from an obstacle needs 7-10 halvings there (crate 8, crate 30,
# tabletop_under 71, shelf 54, cage 85 of the Panda test sets, 2026-12-25). One split refused all five; the first
# three were among the 7 device-sampled queries whose path the host finished in the H100 run (191-366 ms)
MAX_REFINED2 = 8


@struct.dataclass
class DeviceCertificate:
    """`Certificate` of one path computed on the device (traced arrays; a leading axis under vmap).

    Attributes:
        certified: () bool, as `Certificate.certified`, within the fixed refinement budget.
        clearance, scene_clearance: () m, as in `Certificate`.
        num_failing: () int32, base-level intervals that needed refinement (> `MAX_REFINED`: not certified).
        state_clearance: () m, the smallest obstacle distance at the path's checked states (`ordered_states`, the
            host checker's `path_states`), float32: the value `planning.result.path_clearance` computes on the host.
    """

    certified: jax.Array
    clearance: jax.Array
    scene_clearance: jax.Array
    num_failing: jax.Array
    state_clearance: jax.Array


def ordered_states(path: jax.Array, resolution: jax.Array, max_substeps: int = MAX_SUBSTEPS
                   ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`path_states` of a (T, dof) path in a fixed budget of (T - 1) max_substeps + 1 slots (traced).

    Returns:
        states (K, dof), used () int32 (the first `used` slots are the path's states in order, the rest
        repeat its last waypoint) and over () bool (the path needs more states than the budget holds).
    """
    T, dof = path.shape
    d = path[1:] - path[:-1]
    n = jnp.maximum(1, jnp.ceil(jnp.max(jnp.abs(d), axis=-1) / resolution - 1e-9)).astype(jnp.int32)
    over = jnp.sum(n) > (T - 1) * max_substeps
    n = jnp.where(over, 1, n)
    ends = jnp.cumsum(n)  # segment k's states are ends[k] - n[k] .. ends[k] - 1; the last waypoint at ends[-1]
    K = (T - 1) * max_substeps + 1
    j = jnp.arange(K)
    k = jnp.minimum(jnp.searchsorted(ends, j, side="right"), T - 2)
    u = ((j - (ends[k] - n[k])) / n[k]).astype(path.dtype)
    states = path[k] + u[:, None] * d[k]
    states = jnp.where((j >= ends[-1])[:, None], path[-1], states)
    return states, ends[-1] + 1, over


def _split(levers: Levers, vec, a, b, oa, ob, pa, pb):
    """Each of the m intervals a -> b (m, dof), with their ends' state vectors, split into `REFINE` equal parts:
    (the m * REFINE parts' (a, b, oa, ob, pa, pb) in order, their `interval_bounds`). `vec` evaluates the new states."""
    m, dof = a.shape
    u = (jnp.arange(1, REFINE) / REFINE).astype(a.dtype)
    sub = a[:, None] + u[None, :, None] * (b - a)[:, None]  # (m, REFINE - 1, dof)
    os_, ps_ = vec(sub.reshape(-1, dof))
    chain = lambda e0, mid, e1: jnp.concatenate([e0[:, None], mid.reshape(m, REFINE - 1, -1), e1[:, None]], 1)  # noqa: E731
    parts = tuple(x[:, s].reshape(m * REFINE, -1) for x in (chain(a, sub, b), chain(oa, os_, ob), chain(pa, ps_, pb))
                  for s in (slice(0, REFINE), slice(1, REFINE + 1)))
    return parts, interval_bounds(levers, *parts)


def certify_device(robot: Robot, obstacles: SceneArrays | VoxelSet, allow: AllowMask | jax.Array | None, levers: Levers,
                   path: jax.Array, resolution: jax.Array, field: VoxelField | None = None,
                   chunk: int | None = None) -> DeviceCertificate:
    """The certificate of one (T, dof) path on the device (traced): the base-level bounds of its ordered
    states, then the failing intervals (up to `MAX_REFINED`) each split into `REFINE` parts, and the parts that
    still fail (up to `MAX_REFINED2`) split again, `chunk` states at a time (None: `CERT_CHUNK`; `states_vectors`:
    voxels with their `field` read it)."""
    states, used, over = ordered_states(path, resolution)
    K, dof = states.shape
    vec = lambda qs: map_state_chunks(lambda x: states_vectors(robot, obstacles, allow, x, field),  # noqa: E731
                                      qs, chunk or CERT_CHUNK)
    o, p = vec(states)
    lb, lb_o = interval_bounds(levers, states[:-1], states[1:], o[:-1], o[1:], p[:-1], p[1:])
    live = jnp.arange(K - 1) < used - 1
    fail = live & (lb <= CERT_EPS)
    num_failing = jnp.sum(fail).astype(jnp.int32)
    idx = jnp.nonzero(fail, size=MAX_REFINED, fill_value=0)[0]
    sel = jnp.repeat(jnp.arange(MAX_REFINED) < num_failing, REFINE)
    parts, (lbs, lbs_o) = _split(levers, vec, states[idx], states[idx + 1], o[idx], o[idx + 1], p[idx], p[idx + 1])
    # the second split: the first split's parts that still fail (up to MAX_REFINED2), REFINE parts each
    fail1 = sel & (lbs <= CERT_EPS)
    num_failing2 = jnp.sum(fail1)
    idx2 = jnp.nonzero(fail1, size=MAX_REFINED2, fill_value=0)[0]
    sel2 = jnp.repeat(jnp.arange(MAX_REFINED2) < num_failing2, REFINE)
    _, (lbs2, lbs2_o) = _split(levers, vec, *(x[idx2] for x in parts))
    inf = jnp.inf
    pick = lambda base, one, two: jnp.min(jnp.array([jnp.min(jnp.where(live & ~fail, base, inf)),  # noqa: E731
                                                     jnp.min(jnp.where(sel & ~fail1, one, inf)),
                                                     jnp.min(jnp.where(sel2, two, inf))]))
    clearance, scene_clearance = pick(lb, lbs, lbs2), pick(lb_o, lbs_o, lbs2_o)
    lim = robot.q_limits
    inside = jnp.all((path >= lim[:, 0] - 1e-6) & (path <= lim[:, 1] + 1e-6))
    certified = (inside & ~over & (num_failing <= MAX_REFINED) & (num_failing2 <= MAX_REFINED2)
                 & (clearance > CERT_EPS) & (used > 1))
    state_clearance = jnp.min(jnp.where((jnp.arange(K) < used)[:, None], o, inf))
    return DeviceCertificate(certified=certified, clearance=clearance, scene_clearance=scene_clearance,
                             num_failing=num_failing, state_clearance=state_clearance)
