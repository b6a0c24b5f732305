"""Checking against occupied voxel cubes instead of scene primitives (no `Scene` at hand, e.g.
perception output): exact sphere-vs-cube distances plus the robot's self pairs, with
`check_paths` semantics.

Allowed contacts on voxels: a `VoxelSet`'s `target` voxels (a grasp target's) are skipped for the spheres of the
robot bodies that ``allowed_contacts`` pairs with `perception.voxels.TARGET`, and are obstacles for every other
sphere. `voxel_allow` turns the pairs into that (S,) sphere mask, ``allowed``, which every pass here takes (None:
no contacts allowed).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import (
    CheckResult,
    check_allowed_contacts,
    interpolate_path,
    self_distances,
)
from gadget_jax.check.field import FIELD_EXACT_BELOW, VoxelField, field_bounds
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import TARGET, VoxelSet
from gadget_jax.robot.arm import Robot, fk_spheres


def voxel_allow(robot: Robot, voxels: VoxelSet, allowed_contacts: tuple[tuple[str, str], ...]) -> np.ndarray | None:
    """The (S,) bool mask of the spheres that may touch the voxels' `target` (module docstring), from
    (robot body, `TARGET`) pairs; None when there are none.

    Raises:
        ConfigurationError: a pair that is not (robot body, "target"), a body the robot lacks, or pairs for a
            `VoxelSet` with no target voxels.
    """
    if not allowed_contacts:
        return None
    for pair in allowed_contacts:  # the one name voxels have first, so that the message says what they allow
        if isinstance(pair, tuple | list) and len(pair) == 2 and pair[1] != TARGET:
            raise ConfigurationError(f"allowed_contacts on voxels name the target voxels {TARGET!r} (VoxelSet.target), "
                                     f"not {pair[1]!r}: voxels carry no other obstacle names")
    check_allowed_contacts(robot, (TARGET,), allowed_contacts)  # the pairs' form and robot bodies, as a Scene's
    bodies = {robot.body_names.index(body) for body, _ in allowed_contacts}
    if voxels.target is None or not bool(np.any(np.asarray(voxels.target))):
        raise ConfigurationError(f"allowed_contacts {list(allowed_contacts)} need the grasp target's voxels: mark them "
                                 f"in VoxelSet.target (PointCloud/DepthImages target=, or occupancy_to_voxel_set(target=))")
    return np.isin(np.asarray(robot.sphere_body), sorted(bodies))


# Checking against voxels (when no Scene is at hand, e.g. perception output)


def _voxel_state(robot: Robot, voxels: VoxelSet, q: jax.Array, allowed: jax.Array | None = None
                 ) -> tuple[jax.Array, jax.Array]:
    """(smallest signed distance over voxel cubes and self pairs, over voxel cubes only) at q, m."""
    c = fk_spheres(robot, q)
    d_scene = jnp.min(sphere_voxel_distances(c, robot.sphere_radius, voxels, allowed))
    d_self = self_distances(robot, c)
    return (jnp.minimum(d_scene, jnp.min(d_self)) if d_self.shape[0] else d_scene), d_scene


def _voxel_check_one(robot: Robot, voxels: VoxelSet, x: jax.Array, num_substeps: int,
                     field: VoxelField | None = None, allowed: jax.Array | None = None):
    d_all, d_scene = voxel_state_pass(robot, voxels, interpolate_path(x, num_substeps), field, allowed)  # (M,) each
    coll = d_all < 0.0
    wp = coll[::num_substeps]
    seg = jnp.any(coll[:-1].reshape(x.shape[0] - 1, num_substeps), axis=1) | coll[num_substeps::num_substeps]
    lim = robot.q_limits
    inside = jnp.all((x >= lim[:, 0] - 1e-6) & (x <= lim[:, 1] + 1e-6))
    return wp, seg, inside, jnp.min(d_all), jnp.min(d_scene)


def voxel_state_pass(robot: Robot, voxels: VoxelSet, qs: jax.Array, field: VoxelField | None = None,
                     allowed: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """`_voxel_state` for (K, dof) states: with a `field`, `voxel_state_mins` (the same values below
    `FIELD_EXACT_BELOW`); without, the dense pass, `voxel_state_batch` states at a time (bounds the K x S x N
    pair memory)."""
    if field is not None:
        return voxel_state_mins(robot, voxels, field, qs, allowed)
    return jax.lax.map(lambda q: _voxel_state(robot, voxels, q, allowed), qs, batch_size=voxel_state_batch())


_voxel_states = jax.jit(voxel_state_pass)  # the pass of K states as one call (host checks, `eval_states`)


def voxel_state_mins(robot: Robot, voxels: VoxelSet, field: VoxelField, qs: jax.Array,
                     allowed: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """(smallest signed distance over cubes and self pairs, over cubes only) at (K, dof) states, m: `_voxel_state`'s
    values wherever the clearance to the cubes is below `FIELD_EXACT_BELOW`, and a lower bound of at least that
    where it is not (so every verdict and every clearance under 10 cm is the dense pass's).

    The field bounds each sphere's clearance (`check.field.field_bounds`); a sphere goes to the exact pass only if
    its lower bound is below both `FIELD_EXACT_BELOW` and the state's smallest upper bound, i.e. only if it can be
    the state's closest sphere. The flagged (state, sphere) rows of the whole batch are packed and run through
    `sphere_voxel_distances` `_exact_rows(N)` at a time, as many passes as there are rows.

    With `allowed` spheres (module docstring) the field, built from every voxel, still bounds their clearance
    from below; their upper bounds are left out of the state's smallest one (they may skip the target's cubes).
    """
    c = jax.vmap(lambda q: fk_spheres(robot, q))(qs)  # (K, S, 3)
    r = robot.sphere_radius
    lo, hi = field_bounds(field, c)
    lo, hi = lo - r, hi - r
    if allowed is not None:
        hi = jnp.where(allowed, jnp.inf, hi)
    best = jnp.min(hi, axis=1, keepdims=True)
    d_scene = jnp.min(_exact_where(voxels, c, r, (lo <= best) & (lo < FIELD_EXACT_BELOW), lo, allowed), axis=1)
    d_self = jax.vmap(lambda x: self_distances(robot, x))(c)  # (K, P)
    d_all = jnp.minimum(d_scene, jnp.min(d_self, axis=1)) if d_self.shape[1] else d_scene
    return d_all, d_scene


def voxel_sphere_vectors(robot: Robot, voxels: VoxelSet, field: VoxelField, qs: jax.Array,
                         allowed: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """(per-sphere cube distance (K, S), per-self-pair distance (K, P)) at (K, dof) states, m: the dense
    `sphere_voxel_distances` wherever a sphere's clearance is below `FIELD_EXACT_BELOW`, the field's lower bound
    (at least that) where it is not. What the certificate and the shortcut read (a lower bound keeps their
    interval bounds sound)."""
    c = jax.vmap(lambda q: fk_spheres(robot, q))(qs)
    r = robot.sphere_radius
    lo = field_bounds(field, c)[0] - r
    d_obs = _exact_where(voxels, c, r, lo < FIELD_EXACT_BELOW, lo, allowed)
    return d_obs, jax.vmap(lambda x: self_distances(robot, x))(c)


def _exact_where(voxels: VoxelSet, c: jax.Array, r: jax.Array, flag: jax.Array, other: jax.Array,
                 allowed: jax.Array | None = None) -> jax.Array:
    """(K, S): `sphere_voxel_distances` of the sphere centres c (K, S, 3) with radii r (S,) where `flag`, `other`
    elsewhere. The flagged rows of the whole batch are packed and run `_exact_rows(N)` at a time, as many
    passes as there are flagged rows."""
    K, S = flag.shape
    flag = flag.reshape(-1)
    flat_c, flat_r = c.reshape(K * S, 3), jnp.broadcast_to(r, (K, S)).reshape(-1)
    flat_a = None if allowed is None else jnp.broadcast_to(allowed, (K, S)).reshape(-1)
    C = _exact_rows(voxels.points.shape[0])
    count = jnp.sum(flag)
    n_pad = -(-(K * S) // C) * C
    idx = jnp.pad(jnp.nonzero(flag, size=K * S, fill_value=0)[0], (0, n_pad - K * S))

    def chunk(i, d):
        rows = jax.lax.dynamic_slice(idx, (i * C,), (C,))
        ok = i * C + jnp.arange(C) < count
        exact = sphere_voxel_distances(flat_c[rows], flat_r[rows], voxels, None if flat_a is None else flat_a[rows])
        return d.at[rows].min(jnp.where(ok, exact, jnp.inf))

    d0 = jnp.where(flag, jnp.inf, other.reshape(-1))
    return jax.lax.fori_loop(0, (count + C - 1) // C, chunk, d0).reshape(K, S)


def map_state_chunks(fn, qs: jax.Array, chunk: int):
    """fn over (K, dof) states `chunk` at a time (`lax.map`; the last chunk padded with the first state): the
    outputs' leading axis K, as fn (C, dof) -> arrays with a leading axis C would give for all K at once."""
    K, dof = qs.shape
    C = min(chunk, K)
    n = -(-K // C)
    q = jnp.concatenate([qs, jnp.broadcast_to(qs[:1], (n * C - K, dof))]).reshape(n, C, dof)
    out = jax.lax.map(fn, q)
    return jax.tree.map(lambda a: a.reshape((n * C,) + a.shape[2:])[:K], out)


def _exact_rows(n_voxels: int) -> int:
    """Sphere rows per pass of the exact pass behind the field: about 2^18 (row, cube) pairs, 16 to 512 rows."""
    return int(min(512, max(16, 1 << max(0, (2 ** 18 // max(n_voxels, 1)).bit_length() - 1))))


@functools.partial(jax.jit, static_argnames=("num_substeps",))
def check_paths_voxels(robot: Robot, voxels: VoxelSet, paths: jax.Array, num_substeps: int,
                       field: VoxelField | None = None, allowed: jax.Array | None = None) -> CheckResult:
    """`check_paths` semantics against occupied voxel cubes instead of scene primitives.

    Exact sphere-vs-cube distances (`guidance.sphere_voxel_distances`) plus the robot's self pairs,
    at every waypoint and `num_substeps` states per segment. B x M x S x N pairs: slow on CPU for
    long paths (a Scene check, `check_paths`, is much cheaper when the scene is known).

    Args:
        robot: the arm; voxels: the obstacles; paths: (B, T, dof) rad, T >= 2.
        num_substeps: states checked per segment (static).
        field: None, or the voxels' `check.field.voxel_field`: the states go through `voxel_state_mins` (the
            same verdicts; the same distances below `FIELD_EXACT_BELOW`, lower bounds of at least it above).
        allowed: None, or the (S,) spheres that may touch the target voxels (`voxel_allow`).

    Returns:
        `CheckResult` (JAX arrays).
    """
    wp, seg, inside, dmin, dscene = jax.lax.map(
        lambda x: _voxel_check_one(robot, voxels, x, num_substeps, field, allowed), paths)
    valid = inside & ~jnp.any(wp, axis=1) & ~jnp.any(seg, axis=1)
    return CheckResult(valid=valid, waypoint_collision=wp, segment_collision=seg, within_limits=inside,
                       min_distance=dmin, min_scene_distance=dscene, num_substeps=num_substeps)


# ---------------------------------------------------------------------------------------------
# Exact clearance to voxel cubes (for checking paths against a VoxelSet, e.g. perception output)


def sphere_voxel_distances(centres: jax.Array, radii: jax.Array, voxels: VoxelSet,
                           allowed: jax.Array | None = None) -> jax.Array:
    """Signed distance of each sphere to its nearest occupied voxel cube, (S,) m (+inf if none).

    Exact sphere-vs-axis-aligned-cube distance (negative = penetration depth). Computed axis by axis on (S, N)
    arrays (the voxel axis innermost and contiguous), not on an (S, N, 3) array reduced over its last axis:
    on a CPU 8x faster (4,096 Panda states on a shelf's 1,024 voxels: 8.6 s -> 1.0 s, 16 states a map step;
    equal to the old layout within 1.2e-7 m).

    Args:
        centres: (S, 3) sphere centres, m; radii: (S,) m.
        voxels: the voxel set (cubes of edge `voxel_size` centred at `points`; masked rows skipped).
        allowed: None, or (S,) bool: spheres for which the target voxels are skipped (module docstring).
    """
    return jnp.min(sphere_cube_distances(centres, radii, voxels, allowed), axis=1)


def sphere_cube_distances(centres: jax.Array, radii: jax.Array, voxels: VoxelSet,
                          allowed: jax.Array | None = None) -> jax.Array:
    """(S, N) signed distance of every sphere to every voxel cube, m (+inf at masked rows, and at the target's
    cubes for `allowed` spheres): the pairs that `sphere_voxel_distances` reduces."""
    half = 0.5 * voxels.voxel_size
    q = [jnp.abs(centres[:, a, None] - voxels.points[None, :, a]) - half for a in range(3)]  # 3 x (S, N)
    outside = jnp.sqrt(jnp.maximum(q[0], 0.0) ** 2 + jnp.maximum(q[1], 0.0) ** 2 + jnp.maximum(q[2], 0.0) ** 2)
    inside = jnp.minimum(jnp.maximum(jnp.maximum(q[0], q[1]), q[2]), 0.0)
    d = outside + inside - radii[:, None]
    keep = voxels.mask[None, :]
    if allowed is not None and voxels.target is not None:
        keep = keep & ~(allowed[:, None] & voxels.target[None, :])
    return jnp.where(keep, d, jnp.inf)


def voxel_state_batch() -> int:
    """States a `lax.map` step of the voxel passes evaluates together, at trace time: one on a CPU (the S x N
    pairs of one state fit in cache: 4,096 Panda states on 1,024 voxels took 0.50 s one at a time, 1.0 s 16 at a
    time), 16 on accelerators (which need the parallel work)."""
    return 1 if jax.default_backend() == "cpu" else 16


def explain_voxel_collision(robot: Robot, voxels: VoxelSet, q, allowed: np.ndarray | None = None) -> str:
    """Which sphere touches what at one configuration against voxel cubes, in words (as
    `check.reference.explain_collision` says it for a `Scene`): the deepest overlap, a robot body and the centre of
    the cube it enters, or two robot bodies, with the depth in mm; "" when nothing overlaps.

    Args:
        q: (nq,) rad.
        allowed: None, or the (S,) spheres that may touch the target voxels (`voxel_allow`).
    """
    c = fk_spheres(robot, jnp.asarray(q, jnp.float32))  # eager: one state
    d = np.asarray(sphere_cube_distances(c, robot.sphere_radius, voxels, allowed))  # (S, N), +inf at masked rows
    d_self = np.asarray(self_distances(robot, c))  # (P,)
    if d.size and d.min() < 0.0 and d.min() <= d_self.min(initial=np.inf):  # the deeper overlap; a tie: the cube
        s, n = np.unravel_index(int(np.argmin(d)), d.shape)
        at = ", ".join(f"{x:.3f}" for x in np.asarray(voxels.points)[n])
        body = robot.body_names[robot.sphere_body[s]]
        of = " target" if voxels.target is not None and bool(np.asarray(voxels.target)[n]) else ""
        return (f"robot body {body!r} is {-1e3 * d[s, n]:.1f} mm into the {100 * voxels.voxel_size:g} cm{of} voxel cube at "
                f"({at}) m (a cube a surface touches reaches up to a voxel past it)")
    if d_self.min(initial=0.0) < 0.0:
        i, j = (int(k) for k in np.asarray(robot.self_pairs)[int(np.argmin(d_self))])
        a, b = robot.body_names[robot.sphere_body[i]], robot.body_names[robot.sphere_body[j]]
        return f"robot body {a!r} touches robot body {b!r} (penetration {-1e3 * d_self.min():.1f} mm)"
    return ""
