"""Shortcut smoothing of a path on the device, in a fixed number of rounds (traced, no host round trip).

Each round draws `SHORTCUT_PAIRS` waypoint pairs (i, j), j >= i + 2, and checks every chord x_i -> x_j at
`SHORTCUT_CHORD_STATES` + 1 evenly spaced states (a chord longer than that many `resolution` steps in some
joint is not tried), all pairs at once. Of the chords that keep `margin` from the obstacles and between the
self pairs at every state, the one that saves the most length is applied: the waypoints between i and j are
laid on it, evenly, so the path keeps its T waypoints (and its shape: one compilation). The result goes
through the certificate (`gadget_jax.check.certify`) like any other path; the margin only keeps the chords
away from where the certificate would need deep refinement.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from gadget_jax.check.certify import state_vectors
from gadget_jax.check.device import AllowMask
from gadget_jax.check.field import VoxelField
from gadget_jax.check.voxels import voxel_state_mins
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.arrays import SceneArrays

SHORTCUT_ROUNDS = 6
SHORTCUT_PAIRS = 24
SHORTCUT_CHORD_STATES = 256
SHORTCUT_CHUNK = 4  # chords per lax.map slice (bounds the memory under vmap)
SHORTCUT_MARGIN = 0.002  # m: a chord clears the obstacles and the self pairs by this at its checked states


def _chord_clearance(robot: Robot, obstacles, allow, a: jax.Array, b: jax.Array, field: VoxelField | None = None
                     ) -> jax.Array:
    """Smallest distance (obstacles and self pairs) over the chord a -> b's evenly spaced states, m (voxels with
    their `field`: exact below `FIELD_EXACT_BELOW`, `voxel_state_mins`)."""
    u = (jnp.arange(SHORTCUT_CHORD_STATES + 1) / SHORTCUT_CHORD_STATES).astype(a.dtype)
    states = a[None] + u[:, None] * (b - a)[None]
    if field is not None and isinstance(obstacles, VoxelSet):
        return jnp.min(voxel_state_mins(robot, obstacles, field, states)[0])
    o, p = jax.vmap(lambda q: state_vectors(robot, obstacles, allow, q))(states)
    return jnp.minimum(jnp.min(o, initial=jnp.inf), jnp.min(p, initial=jnp.inf))


def shortcut_device(robot: Robot, obstacles: SceneArrays | VoxelSet, allow: AllowMask | None, path: jax.Array,
                    key: jax.Array, resolution: jax.Array, margin: float = SHORTCUT_MARGIN,
                    rounds: int = SHORTCUT_ROUNDS, field: VoxelField | None = None, chunk: int | None = None
                    ) -> jax.Array:
    """Shorten a (T, dof) path by `rounds` rounds of parallel chord tests (module docstring); traced.
    Voxels with their `field` (`check.field.voxel_field`) read it for the chords' clearance. The chords of a round
    are tested `chunk` at a time (None: `SHORTCUT_CHUNK`).

    `allow` should hold no allowed contacts (a shortcut may not pass through the object a grasp touches).
    Returns a (T, dof) path with the same ends; waypoints outside every applied chord are kept exactly.
    """
    T = path.shape[0]
    if T < 3:
        return path
    t = jnp.arange(T)

    def one_round(x, k):
        ki, kj = jax.random.split(k)
        i = jax.random.randint(ki, (SHORTCUT_PAIRS,), 0, T - 2)
        j = jnp.minimum(i + jax.random.randint(kj, (SHORTCUT_PAIRS,), 2, T), T - 1)
        a, b = x[i], x[j]
        fits = jnp.max(jnp.abs(b - a), axis=-1) <= SHORTCUT_CHORD_STATES * resolution
        clear = jax.lax.map(lambda ab: _chord_clearance(robot, obstacles, allow, ab[0], ab[1], field), (a, b),
                            batch_size=chunk or SHORTCUT_CHUNK)
        cum = jnp.concatenate([jnp.zeros(1, x.dtype), jnp.cumsum(jnp.linalg.norm(jnp.diff(x, axis=0), axis=-1))])
        saving = cum[j] - cum[i] - jnp.linalg.norm(b - a, axis=-1)
        score = jnp.where(fits & (clear > margin) & (j >= i + 2), saving, -jnp.inf)
        m = jnp.argmax(score)
        ib, jb = i[m], j[m]
        w = ((t - ib) / jnp.maximum(jb - ib, 1)).astype(x.dtype)
        line = x[ib] + w[:, None] * (x[jb] - x[ib])
        inside = (t > ib) & (t < jb) & (score[m] > 1e-6)
        return jnp.where(inside[:, None], line, x), None

    out, _ = jax.lax.scan(one_round, path, jax.random.split(key, rounds))
    return out


def no_contacts(allow: AllowMask | None) -> AllowMask | None:
    """The same mask with no pair allowed (the shortcuts' mask)."""
    return None if allow is None else jax.tree.map(jnp.zeros_like, allow)
