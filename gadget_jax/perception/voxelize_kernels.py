"""Compiled (numba) loops of the analytic voxelisation of boxes and cylinders (`perception.voxels`): the same tests,
in the same float64 arithmetic, over the same candidate cubes, written as loops instead of numpy passes over
(candidate, axis) arrays. A scene's ~6 boxes and ~3 cylinders cost numpy ~0.4 ms each in array set-up; here the
set-up (the 15 or 4N + 7 separating axes) stays in numpy and only the loops over the candidates are compiled.

`box_hits`, `cylinder_distances` and `cylinder_band_hits` return what `voxels._box_hits`, the projection and the band
step of `voxels._cylinder_hits` do (tests/test_perception.py compares the cubes on every obstacle of generated
scenes). Without numba `COMPILED` is False and `perception.voxels` keeps its numpy path.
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
