"""A per-scene distance field over a `VoxelSet`'s cubes: bounds on every sphere's clearance from a few grid
lookups, so that the exact sphere-vs-cube pass runs only for the spheres that can decide a state.

The field holds, at the nodes of a lattice of pitch h = voxel_size / m aligned with the voxel centres,
f(c) = min over the valid cubes of the cube's signed distance at c: the function `check.voxels`'
exact pass evaluates at sphere centres. A minimum of Euclidean signed distance functions is 1-Lipschitz,
so for a point p and any node c

    f(c) - |p - c|  <=  d(p)  <=  f(c) + |p - c|,

and over the 8 nodes of p's cell the largest lower and the smallest upper value bound d(p) (`field_bounds`).

Built on the host (numpy, once per scene) by three windowed 1-D min-convolutions: the squared outside
distance from a node to a lattice cube is separable, sum_i max(|k_i| h - s / 2, 0)^2 for an offset of k_i
nodes per axis (s the voxel edge), so the minimum over cubes is taken one axis at a time (Felzenszwalb and
Huttenlocher, "Distance transforms of sampled functions", Theory of Computing 8, 2012, for the separable
scheme; here by brute force over a window of `FIELD_WINDOW` nodes, exact within it). A cube outside the
window is at least `cap` = (W + 1) h - s / 2 away, so node values are exact below `cap` and are clipped to
it; a clipped node gives no upper bound. Nodes inside a cube hold that cube's (negative) signed distance. The
lattice spans at least `FIELD_BOX` (the arms' reach) and is padded with `cap` to a multiple of `FIELD_NODE_STEP`
nodes a side (`field_shape`), so every voxel set within the box and of one edge gets one shape: the checks that
read a field compile once, not once per scene (at 3 cm voxels, 1.5 cm nodes: 160 x 160 x 144, 15 MB). The
transform runs on the voxels' own box grown by its window only; the rest of the lattice is `cap`.

A voxel set whose centres are not on one lattice of its edge gets no field (`voxel_field` returns None) and
is checked by the dense pass.
"""

from __future__ import annotations

import hashlib
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.perception.voxels import VoxelSet

FIELD_PITCH = 0.02  # m, the largest node spacing: h = voxel_size / m for the smallest m with h <= this
FIELD_EXACT_BELOW = 0.10  # m: clearances below this are computed exactly; the field bounds the rest
FIELD_WINDOW_M = FIELD_EXACT_BELOW + 0.03  # m, the reach of the min-convolution window (cap >= EXACT_BELOW)
FIELD_NODE_STEP = 16  # a field's node lattice is padded to a multiple of this many nodes per side (`field_shape`)
# m: the box every field's lattice spans, whatever its voxels: the default voxel grid's, which holds every arm's reach
# (`perception.voxels.VoxelGrid`), grown by a transform window, so that sphere centres lie on the lattice and every
# voxel set within the default grid shares one shape
FIELD_BOX = ((-1.1775, -1.1775, -0.4725), (1.1775, 1.1775, 1.5075))  # grown by ~0.14 m; faces between 1.5 cm nodes
LATTICE_TOL = 1e-3  # share of the edge by which a centre may miss the lattice (float32 centres)
USE_FIELD = True  # False: `voxel_field` builds none, so every voxel check runs the dense pass (for A/B benchmarks)
_BOUND_SLACK = 2e-5  # m, covers float32 rounding of the corner distances
# How the CBF's interpolant (`field_distance`) reads a point's 8 nodes, read when a program is traced: "corners", one
# gather a corner (the library's), or "block", one (2, 2, 2) dynamic slice a point (a single gather of 8 values);
# the same values either way (tests/test_field.py). On the H100 the CBF's field reads are 18 % of the batched call's
# GPU time, most of it the fusion that holds the 8 gathers (docs/results.md, "Where the batched call's GPU time goes").
FIELD_READ = "corners"


@struct.dataclass
class VoxelField:
    """Signed distances to a voxel set's cubes at the nodes of a lattice (module docstring).

    Attributes:
        origin: (3,) the first node, m.
        pitch: () node spacing h, m.
        values: (G0, G1, G2) f at the nodes, m: exact below `cap`, clipped to `cap` above it.
        cap: () m, the clip value (a node at it gives only a lower bound).
        box_lo, box_hi: (3,) the bounding box of the valid cubes' faces, m (a point outside the node
            lattice is bounded below by its distance to this box).
    """

    origin: jax.Array
    pitch: jax.Array
    values: jax.Array
    cap: jax.Array
    box_lo: jax.Array
    box_hi: jax.Array


def lattice_origin(points: np.ndarray, voxel_size: float) -> np.ndarray | None:
    """A voxel centre of `points` (K, 3) if every centre lies on the lattice of pitch `voxel_size` through
    it (within `LATTICE_TOL` of the edge), else None."""
    p0 = points[0].astype(np.float64)
    k = (points.astype(np.float64) - p0) / voxel_size
    return p0 if np.all(np.abs(k - np.round(k)) <= LATTICE_TOL) else None


def _min_convolve(a: np.ndarray, axis: int, g: np.ndarray) -> np.ndarray:
    """out[i] = min over |j| <= W of a[i - j] + g[|j|] along `axis` (outside the array: +inf)."""
    W = len(g) - 1
    out = a.copy()
    n = a.shape[axis]
    for j in range(1, min(W, n - 1) + 1):
        lo = [slice(None)] * a.ndim
        hi = [slice(None)] * a.ndim
        lo[axis], hi[axis] = slice(j, None), slice(None, n - j)
        out[tuple(lo)] = np.minimum(out[tuple(lo)], a[tuple(hi)] + g[j])  # from i - j
        out[tuple(hi)] = np.minimum(out[tuple(hi)], a[tuple(lo)] + g[j])  # from i + j
    return out


def voxel_field(voxels: VoxelSet, pitch: float = FIELD_PITCH, reach: float = FIELD_WINDOW_M) -> VoxelField | None:
    """The `VoxelField` of `voxels` (host numpy, once per scene), or None when it has no valid voxel, its centres
    are not on one lattice, or `USE_FIELD` is off.

    Args:
        voxels: the cubes (edge `voxel_size`, centres `points`, masked rows skipped).
        pitch: the largest node spacing, m.
        reach: m, the window of the transform: node values are exact below cap = (W + 1) h - s / 2 >= reach - s.
    """
    pts = np.asarray(voxels.points, np.float64)[np.asarray(voxels.mask, bool)]
    if len(pts) == 0 or not USE_FIELD:
        return None
    s = float(voxels.voxel_size)
    p0 = lattice_origin(pts, s)
    if p0 is None:
        return None
    m, h, W, cap = _lattice_step(s, pitch, reach)
    kv = np.round((pts - p0) / s).astype(np.int64) * m  # node index of each centre, relative to p0
    pad = W + 1  # nodes beyond the outermost centres on each side (the window's reach, and a cell more)
    lo = kv.min(axis=0) - pad
    shape = tuple(int(v) for v in kv.max(axis=0) + pad - lo + 1)
    occ = np.full(shape, np.inf)
    idx = kv - lo
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = 0.0
    k = np.arange(W + 1)
    g = np.maximum(k * h - 0.5 * s, 0.0) ** 2  # squared outside gap per axis, by offset
    a = occ
    for axis in range(3):
        a = _min_convolve(a, axis, g)
    values = np.minimum(np.sqrt(a), cap)
    for off, inner in _inner_nodes(m, h, s):
        ii = idx + np.array(off)
        values[ii[:, 0], ii[:, 1], ii[:, 2]] = np.minimum(values[ii[:, 0], ii[:, 1], ii[:, 2]], inner)
    # embed in the lattice over FIELD_BOX: its other nodes are W + 1 nodes or more from every cube, where cap is a
    # lower bound (and gives no upper one)
    box = np.asarray(FIELD_BOX, np.float64)
    big_lo = np.minimum(lo, np.floor((box[0] - p0) / h).astype(np.int64))
    big_hi = np.maximum(lo + np.asarray(shape) - 1, np.ceil((box[1] - p0) / h).astype(np.int64))
    full = np.full(field_shape(tuple(big_hi - big_lo + 1)), cap)
    o = lo - big_lo
    full[o[0]:o[0] + shape[0], o[1]:o[1] + shape[1], o[2]:o[2] + shape[2]] = values
    values, origin = full, p0 + big_lo * h
    return VoxelField(origin=jnp.asarray(origin, jnp.float32), pitch=jnp.float32(h),
                      values=jnp.asarray(values, jnp.float32), cap=jnp.float32(cap),
                      box_lo=jnp.asarray(pts.min(axis=0) - 0.5 * s, jnp.float32),
                      box_hi=jnp.asarray(pts.max(axis=0) + 0.5 * s, jnp.float32))


def _lattice_step(s: float, pitch: float, reach: float) -> tuple[int, float, int, float]:
    """(m nodes per voxel edge s, node spacing h = s / m <= pitch, window W in nodes, cap = (W + 1) h - s / 2 >= reach - s)."""
    m = max(1, math.ceil(s / pitch - 1e-9))
    h = s / m
    W = max(1, math.ceil((reach + 0.5 * s) / h) - 1)
    return m, h, W, (W + 1) * h - 0.5 * s


def _inner_nodes(m: int, h: float, s: float) -> list[tuple[tuple[int, int, int], float]]:
    """The node offsets strictly inside a cube from its centre node (|k_i| h < s / 2 on every axis: m // 2 nodes each
    side) with the cube's signed distance there, max_i |k_i| h - s / 2 < 0."""
    r = (m - 1) // 2 if m % 2 else m // 2 - 1
    return [((dx, dy, dz), max(abs(dx), abs(dy), abs(dz)) * h - 0.5 * s)
            for dx in range(-r, r + 1) for dy in range(-r, r + 1) for dz in range(-r, r + 1)]


def field_shape(shape: tuple[int, ...]) -> tuple[int, int, int]:
    """The padded node shape of a field whose lattice needs `shape` nodes: each side rounded up to a multiple of
    `FIELD_NODE_STEP`. Every lattice spans `FIELD_BOX`, so the fields of all voxel sets within it and of one edge
    have one shape (one compilation of the checks that read a field)."""
    return tuple(-(-int(g) // FIELD_NODE_STEP) * FIELD_NODE_STEP for g in shape)


_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.int32)  # (8, 3)


def field_bounds(field: VoxelField, p: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(lower, upper) bounds on the signed distance from points p (..., 3) to the nearest cube, m (traced).

    Inside the node lattice: the 8 nodes of p's cell (module docstring), and the distance to the cubes'
    bounding box where p lies outside that box; outside the lattice (hence outside the box), that distance
    below and no bound (+inf) above.
    """
    G = jnp.asarray(field.values.shape)
    u = (p - field.origin) / field.pitch
    inside = jnp.all((u >= 0.0) & (u <= (G - 1).astype(p.dtype)), axis=-1)
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, G - 2)
    nodes = i0[..., None, :] + _CORNERS  # (..., 8, 3)
    f = field.values[nodes[..., 0], nodes[..., 1], nodes[..., 2]]  # (..., 8)
    c = field.origin + nodes.astype(p.dtype) * field.pitch
    dist = jnp.sqrt(jnp.sum((p[..., None, :] - c) ** 2, axis=-1))
    lo_in = jnp.max(f - dist, axis=-1)
    hi_in = jnp.min(jnp.where(f < field.cap, f + dist, jnp.inf), axis=-1)
    gap = jnp.maximum(jnp.maximum(field.box_lo - p, p - field.box_hi), 0.0)
    lo_box = jnp.where(jnp.any(gap > 0.0, axis=-1), jnp.sqrt(jnp.sum(gap * gap, axis=-1)), -jnp.inf)  # inside: none
    lower = jnp.where(inside, jnp.maximum(lo_in, lo_box), lo_box) - _BOUND_SLACK
    upper = jnp.where(inside, hi_in + _BOUND_SLACK, jnp.inf)
    return lower, upper


_FIELDS: dict[tuple, VoxelField | None] = {}
_FIELDS_LOCK = threading.Lock()
FIELD_CACHE = 8  # fields kept by `cached_field` (the most recent scenes)


def cached_field(voxels: VoxelSet) -> VoxelField | None:
    """`voxel_field(voxels)`, built once per voxel set: keyed by a digest of its points, mask and edge, the
    `FIELD_CACHE` most recent kept (a host check of one scene's samples calls it per pass). None for a traced
    set (inside a jit there is nothing to build it from) or one `voxel_field` declines."""
    if isinstance(voxels.points, jax.core.Tracer) or isinstance(voxels.mask, jax.core.Tracer):
        return None
    pts, mask = np.asarray(voxels.points), np.asarray(voxels.mask)
    key = (hashlib.blake2b(pts.tobytes() + mask.tobytes(), digest_size=16).digest(), pts.shape,
           float(voxels.voxel_size), USE_FIELD)
    with _FIELDS_LOCK:  # `plan_batch` prepares its queries on several threads
        if key in _FIELDS:
            return _FIELDS[key]
    field = voxel_field(voxels)
    with _FIELDS_LOCK:
        if key not in _FIELDS and len(_FIELDS) >= FIELD_CACHE:
            _FIELDS.pop(next(iter(_FIELDS)))
        _FIELDS[key] = field
    return field


# ---------------------------------------------------------------------------------------------
# The same field built on the device (traced), for the CBF of the reverse process


def field_lattice(voxel_size: float, pitch: float = FIELD_PITCH, reach: float = FIELD_WINDOW_M
                  ) -> tuple[int, float, int, float, tuple[int, int, int]]:
    """The static geometry of a field of `voxel_size` cubes: (m nodes per edge, pitch h, window W in nodes, cap, the
    node shape spanning `FIELD_BOX`), as `voxel_field` chooses them."""
    m, h, W, cap = _lattice_step(float(voxel_size), pitch, reach)
    box = np.asarray(FIELD_BOX, np.float64)
    shape = field_shape(tuple(int(v) for v in np.ceil((box[1] - box[0]) / h - 1e-9).astype(int) + 2))
    return m, h, W, cap, shape


def _min_convolve_traced(a: jax.Array, axis: int, g: np.ndarray) -> jax.Array:
    """`_min_convolve` on a traced array (shifted copies, +inf beyond the array)."""
    out, n = a, a.shape[axis]
    for j in range(1, min(len(g) - 1, n - 1) + 1):
        pad = [(0, 0)] * a.ndim
        pad[axis] = (j, 0)
        from_lo = jax.lax.slice_in_dim(jnp.pad(a, pad, constant_values=jnp.inf), 0, n, axis=axis)  # a[i - j]
        pad[axis] = (0, j)
        from_hi = jax.lax.slice_in_dim(jnp.pad(a, pad, constant_values=jnp.inf), j, n + j, axis=axis)  # a[i + j]
        out = jnp.minimum(out, jnp.minimum(from_lo, from_hi) + jnp.float32(g[j]))
    return out


def voxel_field_device(voxels: VoxelSet, pitch: float = FIELD_PITCH, reach: float = FIELD_WINDOW_M) -> VoxelField:
    """`voxel_field` of `voxels` as traced code (jit- and vmap-able: one shape per voxel edge, `field_lattice`), so a
    field costs the device a few passes over its lattice and the host nothing. Every node within the lattice holds
    the value `voxel_field` gives it (tests/test_field.py). Unlike `voxel_field` it assumes what it cannot check
    under a trace: the centres are on one lattice of their edge (each is snapped to its nearest node) and inside
    `FIELD_BOX` (a cube beyond the lattice is left out). So it is for guidance, the CBF; the checks take the host's
    field, which tests both. An empty set gives `cap` everywhere and an empty box (every point is far)."""
    s = float(voxels.voxel_size)
    m, h, W, cap, shape = field_lattice(s, pitch, reach)
    pts, mask = voxels.points.astype(jnp.float32), voxels.mask
    box_lo = jnp.asarray(FIELD_BOX[0], jnp.float32)
    p0 = jnp.where(jnp.any(mask), pts[jnp.argmax(mask)], 0.0)
    origin = p0 + jnp.floor((box_lo - p0) / h) * h  # a node on the centres' lattice at or below the box
    idx = jnp.round((pts - origin) / h).astype(jnp.int32)
    idx = jnp.where(mask[:, None], idx, jnp.asarray(shape, jnp.int32))  # masked rows: past the end, dropped
    occ = jnp.full(shape, jnp.inf, jnp.float32).at[idx[:, 0], idx[:, 1], idx[:, 2]].set(0.0, mode="drop")
    g = np.maximum(np.arange(W + 1) * h - 0.5 * s, 0.0) ** 2
    for axis in range(3):
        occ = _min_convolve_traced(occ, axis, g)
    values = jnp.minimum(jnp.sqrt(occ), jnp.float32(cap))
    for off, inner in _inner_nodes(m, h, s):
        ii = jnp.where(mask[:, None], idx + jnp.asarray(off, jnp.int32), jnp.asarray(shape, jnp.int32))
        values = values.at[ii[:, 0], ii[:, 1], ii[:, 2]].min(np.float32(inner), mode="drop")
    big = jnp.float32(1e6)
    lo = jnp.min(jnp.where(mask[:, None], pts, big), axis=0) - 0.5 * s
    hi = jnp.max(jnp.where(mask[:, None], pts, -big), axis=0) + 0.5 * s
    return VoxelField(origin=origin, pitch=jnp.float32(h), values=values, cap=jnp.float32(cap), box_lo=lo, box_hi=hi)


def field_distance(field: VoxelField, p: jax.Array) -> jax.Array:
    """(...,) the field's trilinear interpolation at points p (..., 3), m, differentiable in p (the node values, origin
    and pitch are constants: their tangents are ignored). Equal to f at the nodes; between them, since the weights w_c
    are a convex combination of exact nodes of a 1-Lipschitz distance, within sum_c w_c |p - c| (<= sqrt(3) h) of the
    exact distance: on a cage's 3 cm cubes at 1.5 cm nodes, a median of 0.5 mm and at most 6.4 mm (tests/test_field.py).
    A guidance value, not a check's. Outside the lattice the nearest face's values (`cap` there: far) and a zero gradient
    across it. Its JVP is the interpolant's gradient, computed with the value from the same 8 nodes, so a backward
    pass costs a product, not the gathers again (autodiff of the gathers took 8x the forward on a CPU)."""
    return _interpolate(field.values, field.origin, field.pitch, p)


def _cell_values(values: jax.Array, i0: jax.Array) -> jax.Array:
    """(..., 2, 2, 2) the node values of the cells whose lowest corners are i0 (..., 3), each within the lattice
    (`FIELD_READ`: eight gathers, or one (2, 2, 2) block a point)."""
    if FIELD_READ == "block":
        flat = i0.reshape(-1, 3)
        blocks = jax.vmap(lambda i: jax.lax.dynamic_slice(values, (i[0], i[1], i[2]), (2, 2, 2)))(flat)
        return blocks.reshape(i0.shape[:-1] + (2, 2, 2))
    f = jnp.stack([values[i0[..., 0] + a, i0[..., 1] + b, i0[..., 2] + c] for a, b, c in _CORNERS], axis=-1)
    return f.reshape(i0.shape[:-1] + (2, 2, 2))


def _value_and_gradient(values: jax.Array, origin: jax.Array, pitch: jax.Array, p: jax.Array):
    """(value (...,), gradient (..., 3)) of the trilinear interpolant of `values` at p."""
    G = jnp.asarray(values.shape)
    u = (p - origin) / pitch
    i0 = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, G - 2)
    t = u - i0
    inside = (t >= 0.0) & (t <= 1.0)  # per axis: beyond a face the interpolant is constant along that axis
    t = jnp.clip(t, 0.0, 1.0)
    f = _cell_values(values, i0)  # (..., 2, 2, 2)
    tx, ty, tz = t[..., 0, None, None], t[..., 1, None], t[..., 2]
    fx = f[..., 0, :, :] * (1.0 - tx) + f[..., 1, :, :] * tx  # (..., 2, 2): along x
    fxy = fx[..., 0, :] * (1.0 - ty) + fx[..., 1, :] * ty  # (..., 2): along y
    value = fxy[..., 0] * (1.0 - tz) + fxy[..., 1] * tz
    dz = fxy[..., 1] - fxy[..., 0]
    dfx = fx[..., 1, :] - fx[..., 0, :]  # (..., 2)
    dy = dfx[..., 0] * (1.0 - tz) + dfx[..., 1] * tz
    ex = f[..., 1, :, :] - f[..., 0, :, :]  # (..., 2, 2)
    exy = ex[..., 0, :] * (1.0 - ty) + ex[..., 1, :] * ty
    dx = exy[..., 0] * (1.0 - tz) + exy[..., 1] * tz
    grad = jnp.where(inside, jnp.stack([dx, dy, dz], axis=-1), 0.0) / pitch
    return value, grad


@jax.custom_jvp
def _interpolate(values, origin, pitch, p):
    return _value_and_gradient(values, origin, pitch, p)[0]


@_interpolate.defjvp
def _interpolate_jvp(primals, tangents):
    values, origin, pitch, p = primals
    value, grad = _value_and_gradient(values, origin, pitch, p)
    return value, jnp.sum(grad * tangents[3], axis=-1)
