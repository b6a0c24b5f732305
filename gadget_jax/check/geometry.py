"""Differentiable signed distances between a sphere and the obstacle primitives (pure JAX).

A sphere of centre c and radius r against a convex primitive P has signed distance
``sdf_P(c) - r``: exact outside (the nearest point of P is at ``sdf_P(c)``) and equal to minus the
penetration depth inside. All functions broadcast over leading dimensions and have finite
gradients everywhere, including at coincident centres and on box edges (zero-safe norms).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

_HI = jax.lax.Precision.HIGHEST  # no TF32 rounding of float32 products on accelerators (tests/test_precision.py)


def safe_sqrt(sq: jax.Array) -> jax.Array:
    """sqrt of a non-negative array with a zero (not NaN) gradient at 0."""
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def safe_norm(v: jax.Array, axis: int = -1) -> jax.Array:
    """Euclidean norm with a zero (not NaN) gradient at v = 0."""
    return safe_sqrt(jnp.sum(v * v, axis=axis))


def point_sphere_sdf(p: jax.Array, centre: jax.Array, radius: jax.Array) -> jax.Array:
    """Signed distance (...,) from points p (..., 3) to spheres (centre (..., 3), radius (...))."""
    return safe_norm(p - centre) - radius


def point_box_sdf(p: jax.Array, pos: jax.Array, rot: jax.Array, half: jax.Array) -> jax.Array:
    """Signed distance from points p (..., 3) to boxes (pos (..., 3), world-from-box rot (..., 3, 3),
    half extents (..., 3)). Inside: minus the distance to the nearest face."""
    local = jnp.einsum("...ji,...j->...i", rot, p - pos, precision=_HI)  # rot^T (p - pos)
    q = jnp.abs(local) - half
    outside = safe_norm(jnp.maximum(q, 0.0))
    inside = jnp.minimum(jnp.max(q, axis=-1), 0.0)
    return outside + inside


def point_cylinder_sdf(p: jax.Array, pos: jax.Array, rot: jax.Array, radius: jax.Array, half_length: jax.Array) -> jax.Array:
    """Signed distance from points p (..., 3) to capped cylinders whose axis is the local z axis."""
    local = jnp.einsum("...ji,...j->...i", rot, p - pos, precision=_HI)
    d = jnp.stack([safe_norm(local[..., :2]) - radius, jnp.abs(local[..., 2]) - half_length], axis=-1)
    return jnp.minimum(jnp.max(d, axis=-1), 0.0) + safe_norm(jnp.maximum(d, 0.0))


# How `_local_coords` rotates the points into the primitives' frames, read when a program is traced: "matmul" (one
# (3, 3K) product at `Precision.HIGHEST`: a matrix-product kernel on a GPU, whose (..., 3K) output the distance's
# elementwise work reads back) or "elementwise" (rot^T (p - pos) as products and sums of elements: exact float32 on
# every backend, no dot, fused with the distance around it). The same coordinates up to float32 rounding
# (tests/test_collision.py). "elementwise" is an A/B candidate for accelerators (docs/results.md, "Primitive frames
# without a product"); not a default yet.
LOCAL_FORM = "matmul"


def _local_coords(p: jax.Array, pos: jax.Array, rot: jax.Array) -> jax.Array:
    """Points p (..., 3) in the frames of K primitives (pos (K, 3), rot (K, 3, 3)): (..., 3, K).

    rot^T (p - pos) for all K at once as one (3, 3K) product, p @ R - rot^T pos, with the coordinate
    axis before the primitive axis so that the elementwise work after it runs over contiguous K-blocks
    (on CPU 2-3x faster than the broadcast (..., K, 3, 3) einsum of `point_box_sdf`); or by elements
    (`LOCAL_FORM`).
    """
    if LOCAL_FORM == "elementwise":
        d = p[..., :, None] - pos.T  # (..., 3, K): p - pos, coordinate j before primitive b
        rt = jnp.transpose(rot, (1, 2, 0))  # rt[j, i, b] = rot[b, j, i]
        return d[..., 0:1, :] * rt[0] + d[..., 1:2, :] * rt[1] + d[..., 2:3, :] * rt[2]
    k = pos.shape[0]
    r = jnp.transpose(rot, (1, 2, 0)).reshape(3, 3 * k)  # r[j, i K + b] = rot[b, j, i]
    off = jnp.einsum("bj,bji->ib", pos, rot, precision=_HI)  # (3, K) rot^T pos
    return jnp.matmul(p, r, precision=_HI).reshape(p.shape[:-1] + (3, k)) - off


def boxes_sdf(p: jax.Array, pos: jax.Array, rot: jax.Array, half: jax.Array) -> jax.Array:
    """`point_box_sdf` of points p (..., 3) to every one of K boxes (pos (K, 3), rot (K, 3, 3), half
    (K, 3)) at once: (..., K)."""
    q = jnp.abs(_local_coords(p, pos, rot)) - half.T  # (..., 3, K)
    return safe_norm(jnp.maximum(q, 0.0), axis=-2) + jnp.minimum(jnp.max(q, axis=-2), 0.0)


def cylinders_sdf(p: jax.Array, pos: jax.Array, rot: jax.Array, radius: jax.Array, half_length: jax.Array) -> jax.Array:
    """`point_cylinder_sdf` of points p (..., 3) to every one of K capped cylinders at once: (..., K)."""
    local = _local_coords(p, pos, rot)  # (..., 3, K)
    radial = safe_sqrt(local[..., 0, :] ** 2 + local[..., 1, :] ** 2) - radius
    axial = jnp.abs(local[..., 2, :]) - half_length
    outside = safe_sqrt(jnp.maximum(radial, 0.0) ** 2 + jnp.maximum(axial, 0.0) ** 2)
    return jnp.minimum(jnp.maximum(radial, axial), 0.0) + outside


def smooth_min(x: jax.Array, temperature: jax.Array | float, axis: int = -1) -> jax.Array:
    """Soft minimum ``-T logsumexp(-x / T)``: a lower bound on min(x) within T log(n), smooth in x."""
    return -temperature * jax.nn.logsumexp(-x / temperature, axis=axis)
