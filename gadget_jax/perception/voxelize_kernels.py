"""Compiled (numba) analytic voxelisation of spheres, boxes and cylinders and the surface mask (`perception.voxels`):
the same tests, in the same float64 arithmetic, over the same candidate cubes, written as loops instead of numpy
passes over (candidate, axis) arrays. A scene's few boxes and cylinders cost numpy ~70-200 us each, most of it
array set-up; here each primitive is one call (`sphere_cubes`, `box_cubes`, `cylinder_cubes`: its candidate range,
its separating axes and their bounds, its cube tests), and `surface` marks the occupied cells with a free
neighbour.

They return what `voxels._sphere_hits`, `voxels._box_hits`, `voxels._cylinder_hits` and `voxels.surface_mask` do with
`voxels.USE_KERNELS` off (tests/test_perception.py compares the cubes on every obstacle of generated scenes, and the
surface cells). Without numba `COMPILED` is False and `perception.voxels` keeps its numpy path.
"""

from __future__ import annotations

import numpy as np

try:
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

COMPILED = numba is not None


def _njit(fn):
    return numba.njit(cache=True, nogil=True, error_model="numpy")(fn) if COMPILED else fn


@_njit
def box_hits(i0: np.ndarray, i1: np.ndarray, origin: np.ndarray, voxel: float, c: np.ndarray, axes: np.ndarray,
             bound: np.ndarray) -> np.ndarray:
    """(K, 3) int64 indices, in C order, of the cubes in [i0, i1] (inclusive) with no separating axis: for every
    axis a, |(centre - c) . a| <= bound_a (`voxels._box_hits`' rhs plus its tolerance)."""
    n = (i1[0] - i0[0] + 1) * (i1[1] - i0[1] + 1) * (i1[2] - i0[2] + 1)
    out = np.empty((max(n, 0), 3), np.int64)
    k = 0
    A = axes.shape[0]
    for i in range(i0[0], i1[0] + 1):
        tx = origin[0] + (i + 0.5) * voxel - c[0]
        for j in range(i0[1], i1[1] + 1):
            ty = origin[1] + (j + 0.5) * voxel - c[1]
            for m in range(i0[2], i1[2] + 1):
                tz = origin[2] + (m + 0.5) * voxel - c[2]
                hit = True
                for a in range(A):
                    if abs(tx * axes[a, 0] + ty * axes[a, 1] + tz * axes[a, 2]) > bound[a]:
                        hit = False
                        break
                if hit:
                    out[k, 0], out[k, 1], out[k, 2] = i, j, m
                    k += 1
    return out[:k]


@_njit
def candidate_range(lo: np.ndarray, hi: np.ndarray, origin: np.ndarray, voxel: float, shape: np.ndarray,
                    tol: float) -> tuple[np.ndarray, np.ndarray]:
    """(i0, i1): `voxels._candidate_range`, the inclusive index range of the cubes that overlap [lo, hi] widened by
    tol, clipped to the grid (empty where some i1 < i0)."""
    i0 = np.empty(3, np.int64)
    i1 = np.empty(3, np.int64)
    for d in range(3):
        i0[d] = max(np.int64(np.floor((lo[d] - tol - origin[d]) / voxel)), 0)
        i1[d] = min(np.int64(np.floor((hi[d] + tol - origin[d]) / voxel)), shape[d] - 1)
    return i0, i1


@_njit
def box_cubes(c: np.ndarray, rot: np.ndarray, half: np.ndarray, origin: np.ndarray, voxel: float, shape: np.ndarray,
              tol: float) -> np.ndarray:
    """`voxels._box_hits` in one compiled call: the box's 15 separating axes (its 3 face axes, the grid's 3, their 9
    edge crosses) and their bounds, its candidate range, and the cubes no axis separates from it (`box_hits`)."""
    s = voxel / 2
    axes = np.zeros((15, 3))
    for i in range(3):
        for j in range(3):
            axes[i, j] = rot[j, i]  # the box's axes in the world: rot's columns
        axes[3 + i, i] = 1.0
        a0, a1, a2 = rot[0, i], rot[1, i], rot[2, i]  # a x e_x, a x e_y, a x e_z, by components as `_cross`
        axes[6 + 3 * i, 0], axes[6 + 3 * i, 1], axes[6 + 3 * i, 2] = 0.0, a2, -a1
        axes[7 + 3 * i, 0], axes[7 + 3 * i, 1], axes[7 + 3 * i, 2] = -a2, 0.0, a0
        axes[8 + 3 * i, 0], axes[8 + 3 * i, 1], axes[8 + 3 * i, 2] = a1, -a0, 0.0
    bound = np.empty(15)
    for k in range(15):
        r = 0.0
        for i in range(3):  # the box's radius along the axis: sum_i |axis . a_i| half_i
            r += abs(axes[k, 0] * rot[0, i] + axes[k, 1] * rot[1, i] + axes[k, 2] * rot[2, i]) * half[i]
        n2 = axes[k, 0] ** 2 + axes[k, 1] ** 2 + axes[k, 2] ** 2
        bound[k] = r + s * (abs(axes[k, 0]) + abs(axes[k, 1]) + abs(axes[k, 2])) + tol * (1.0 + np.sqrt(n2))
    lo, hi = np.empty(3), np.empty(3)
    for d in range(3):
        ext = abs(rot[d, 0]) * half[0] + abs(rot[d, 1]) * half[1] + abs(rot[d, 2]) * half[2]
        lo[d], hi[d] = c[d] - ext, c[d] + ext
    i0, i1 = candidate_range(lo, hi, origin, voxel, shape, tol)
    return box_hits(i0, i1, origin, voxel, c, axes, bound)


@_njit
def sphere_cubes(c: np.ndarray, radius: float, origin: np.ndarray, voxel: float, shape: np.ndarray,
                 tol: float) -> np.ndarray:
    """`voxels._sphere_hits` in one compiled call: the candidate range of the sphere's bounding box and the cubes, in
    C order, whose closest point to the centre c is within radius + tol of it (the centre clipped to each cube, the
    same float64 steps)."""
    half, reach_sq = voxel / 2, (radius + tol) ** 2
    lo, hi = np.empty(3), np.empty(3)
    for d in range(3):
        lo[d], hi[d] = c[d] - radius, c[d] + radius
    i0, i1 = candidate_range(lo, hi, origin, voxel, shape, tol)
    n = (i1[0] - i0[0] + 1) * (i1[1] - i0[1] + 1) * (i1[2] - i0[2] + 1)
    out = np.empty((max(n, 0), 3), np.int64)
    k = 0
    for i in range(i0[0], i1[0] + 1):
        v0 = origin[0] + (i + 0.5) * voxel
        d0 = min(max(c[0], v0 - half), v0 + half) - c[0]
        for j in range(i0[1], i1[1] + 1):
            v1 = origin[1] + (j + 0.5) * voxel
            d1 = min(max(c[1], v1 - half), v1 + half) - c[1]
            for m in range(i0[2], i1[2] + 1):
                v2 = origin[2] + (m + 0.5) * voxel
                d2 = min(max(c[2], v2 - half), v2 + half) - c[2]
                if d0 * d0 + d1 * d1 + d2 * d2 <= reach_sq:
                    out[k, 0], out[k, 1], out[k, 2] = i, j, m
                    k += 1
    return out[:k]


@_njit
def cylinder_band_hits(v: np.ndarray, axes: np.ndarray, pmin: np.ndarray, pmax: np.ndarray,
                       r: np.ndarray) -> np.ndarray:
    """(B,) bool: the band cubes (centres v (B, 3)) that no axis separates from the prism: for every axis a the
    cube's projection [v . a - r_a, v . a + r_a] meets [pmin_a, pmax_a] (`voxels._cylinder_hits`' band step)."""
    B, A = v.shape[0], axes.shape[0]
    out = np.ones(B, np.bool_)
    for b in range(B):
        for a in range(A):
            pc = v[b, 0] * axes[a, 0] + v[b, 1] * axes[a, 1] + v[b, 2] * axes[a, 2]
            if pc - r[a] > pmax[a] or pc + r[a] < pmin[a]:
                out[b] = False
                break
    return out


@_njit
def cylinder_distances(i0: np.ndarray, i1: np.ndarray, origin: np.ndarray, voxel: float, c: np.ndarray,
                       rot: np.ndarray, radius: float, half: float) -> tuple[np.ndarray, np.ndarray]:
    """(idx (K, 3) int64 in C order, d (K,)): the cubes in [i0, i1] and the distance from each centre to the solid
    cylinder (`voxels._project_cylinder`: the disk and the interval projected apart, in the cylinder's frame)."""
    n = max((i1[0] - i0[0] + 1) * (i1[1] - i0[1] + 1) * (i1[2] - i0[2] + 1), 0)
    idx = np.empty((n, 3), np.int64)
    d = np.empty(n)
    k = 0
    for i in range(i0[0], i1[0] + 1):
        for j in range(i0[1], i1[1] + 1):
            for m in range(i0[2], i1[2] + 1):
                v0 = origin[0] + (i + 0.5) * voxel
                v1 = origin[1] + (j + 0.5) * voxel
                v2 = origin[2] + (m + 0.5) * voxel
                p0, p1, p2 = v0 - c[0], v1 - c[1], v2 - c[2]
                q0 = p0 * rot[0, 0] + p1 * rot[1, 0] + p2 * rot[2, 0]
                q1 = p0 * rot[0, 1] + p1 * rot[1, 1] + p2 * rot[2, 1]
                q2 = p0 * rot[0, 2] + p1 * rot[1, 2] + p2 * rot[2, 2]
                rho = np.sqrt(q0 * q0 + q1 * q1)
                f = min(1.0, radius / max(rho, 1e-300))
                q0, q1 = q0 * f, q1 * f
                q2 = min(max(q2, -half), half)
                b0 = c[0] + (q0 * rot[0, 0] + q1 * rot[0, 1] + q2 * rot[0, 2]) - v0
                b1 = c[1] + (q0 * rot[1, 0] + q1 * rot[1, 1] + q2 * rot[1, 2]) - v1
                b2 = c[2] + (q0 * rot[2, 0] + q1 * rot[2, 1] + q2 * rot[2, 2]) - v2
                idx[k, 0], idx[k, 1], idx[k, 2] = i, j, m
                d[k] = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
                k += 1
    return idx[:k], d[:k]


@_njit
def _cross3(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float) -> tuple[float, float, float]:
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@_njit
def cylinder_cubes(c: np.ndarray, rot: np.ndarray, radius: float, half: float, origin: np.ndarray, voxel: float,
                   shape: np.ndarray, tol: float, prism_tol: float) -> np.ndarray:
    """`voxels._cylinder_hits` in one compiled call: the candidate range, the distances (`cylinder_distances`), the
    cubes within the inscribed-ball radius, and for the band up to the circumscribed one the separating-axis test
    against the prism over the circumscribed regular N-gon (its 4N + 7 axes and their extents, as there)."""
    s = voxel / 2
    ax0, ax1, ax2 = rot[0, 2], rot[1, 2], rot[2, 2]
    lo, hi = np.empty(3), np.empty(3)
    for d, a in enumerate((ax0, ax1, ax2)):
        ext = half * abs(a) + radius * np.sqrt(max(0.0, 1.0 - a * a))
        lo[d], hi[d] = c[d] - ext - prism_tol, c[d] + ext + prism_tol
    i0, i1 = candidate_range(lo, hi, origin, voxel, shape, tol)
    idx, dist = cylinder_distances(i0, i1, origin, voxel, c, rot, radius, half)
    hit = dist <= s + tol
    band = np.flatnonzero(~hit & (dist <= np.sqrt(3.0) * s + prism_tol))
    if len(band) == 0:
        return idx[hit]
    n = int(min(1024, max(16, 8 * np.ceil(np.pi * np.sqrt(radius / (2 * prism_tol)) / 8))))
    big = radius / np.cos(np.pi / n)
    A = 4 * n + 7
    axes = np.zeros((A, 3))
    verts = np.empty((2 * n, 3))
    for i in range(3):
        axes[i, i] = 1.0
    axes[3 + n] = (ax0, ax1, ax2)
    for k in range(n):
        ang = 2 * np.pi * (k + 0.5) / n
        x, y = big * np.cos(ang), big * np.sin(ang)
        for z, row in ((-half, k), (half, n + k)):  # the ring's vertices in the world: rot (x, y, z) + c
            for d in range(3):
                verts[row, d] = (x * rot[d, 0] + y * rot[d, 1] + z * rot[d, 2]) + c[d]
        sx, sy = np.cos(ang + np.pi / n), np.sin(ang + np.pi / n)  # the side face's normal
        s0, s1, s2 = sx * rot[0, 0] + sy * rot[0, 1], sx * rot[1, 0] + sy * rot[1, 1], sx * rot[2, 0] + sy * rot[2, 1]
        axes[3 + k] = (s0, s1, s2)
        e0, e1, e2 = _cross3(ax0, ax1, ax2, s0, s1, s2)  # the cap polygon's edge direction
        axes[n + 7 + 3 * k] = _cross3(1.0, 0.0, 0.0, e0, e1, e2)
        axes[n + 8 + 3 * k] = _cross3(0.0, 1.0, 0.0, e0, e1, e2)
        axes[n + 9 + 3 * k] = _cross3(0.0, 0.0, 1.0, e0, e1, e2)
    axes[4 + n] = _cross3(1.0, 0.0, 0.0, ax0, ax1, ax2)
    axes[5 + n] = _cross3(0.0, 1.0, 0.0, ax0, ax1, ax2)
    axes[6 + n] = _cross3(0.0, 0.0, 1.0, ax0, ax1, ax2)
    pmin, pmax, r = np.empty(A), np.empty(A), np.empty(A)
    for a in range(A):
        lo_a, hi_a = np.inf, -np.inf
        for v in range(2 * n):
            p = verts[v, 0] * axes[a, 0] + verts[v, 1] * axes[a, 1] + verts[v, 2] * axes[a, 2]
            lo_a, hi_a = min(lo_a, p), max(hi_a, p)
        pmin[a], pmax[a] = lo_a, hi_a
        n2 = axes[a, 0] ** 2 + axes[a, 1] ** 2 + axes[a, 2] ** 2
        r[a] = s * (abs(axes[a, 0]) + abs(axes[a, 1]) + abs(axes[a, 2])) + tol * (1.0 + np.sqrt(n2))
    v = np.empty((len(band), 3))
    for b in range(len(band)):
        for d in range(3):
            v[b, d] = origin[d] + (idx[band[b], d] + 0.5) * voxel
    keep = cylinder_band_hits(v, axes, pmin, pmax, r)
    for b in range(len(band)):
        if keep[b]:
            hit[band[b]] = True
    return idx[hit]


@_njit
def surface(occ: np.ndarray, flat: np.ndarray) -> np.ndarray:
    """`voxels.surface_mask`: the occupied cells of an (nx, ny, nz) bool grid (their C-order flat indices `flat`) with
    at least one free 6-neighbour, a neighbour outside the grid counting as occupied."""
    nx, ny, nz = occ.shape
    out = np.zeros_like(occ)
    for f in flat:
        i, r = divmod(f, ny * nz)
        j, k = divmod(r, nz)
        if ((i > 0 and not occ[i - 1, j, k]) or (i < nx - 1 and not occ[i + 1, j, k])
                or (j > 0 and not occ[i, j - 1, k]) or (j < ny - 1 and not occ[i, j + 1, k])
                or (k > 0 and not occ[i, j, k - 1]) or (k < nz - 1 and not occ[i, j, k + 1])):
            out[i, j, k] = True
    return out
