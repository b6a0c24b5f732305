"""Voxel grids: the encoder's `VoxelSet`, analytic voxelisation of scene primitives, and voxels
from meshes and point clouds. Host-side numpy (perception preprocessing, run once per scene).

One occupancy rule everywhere: **a voxel is occupied iff the obstacle (closed solid) intersects
the voxel's closed cube**, touching included. It is exact for spheres (closest point of the cube)
and boxes (separating-axis test, 15 axes), exact up to `CYLINDER_TOL` = 50 um for cylinders
(a separating-axis test against a circumscribed prism), and exact for meshes (the
triangle-cube separating-axis test of Akenine-Moeller 2001 for the surface, plus ray parity for the
interior of a watertight mesh). It is the rule a depth hit obeys (a hit lies on the surface, so its
voxel intersects the solid), so carving never marks a voxel that is free under this rule, and thin
walls (1-2 cm shelf or bin walls, thinner than a voxel) are never lost, whichever way they straddle
the lattice. A voxel-centre-inside rule would drop such walls.

Surface voxels are occupied voxels with at least one free 6-neighbour (the grid's outside counts as
occupied: the grid edge is not a surface). They are what the cameras can see, and what the encoder
gets.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.errors import GadgetError, SceneError
from gadget_jax.perception import voxelize_kernels
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.primitives import Box, Cylinder, Obstacle, Scene, Sphere

if TYPE_CHECKING:  # trimesh is imported lazily: only mesh input needs it
    import trimesh

DEFAULT_N_MAX = 1024
USE_KERNELS = True  # False: the numpy passes of the cube tests and the surface instead of `voxelize_kernels` (tests)
_TOL = 1e-9  # m: "touching" slack in the intersection tests
_PAIR_CHUNK = 200_000  # (triangle, voxel) pairs per vectorised SAT batch: bounds the memory


@dataclasses.dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned voxel lattice in the robot base frame.

    The default spans x, y in [-1.035, 1.035] m and z in [-0.315, 1.365] m at 3 cm, a (69, 69, 56)
    grid: the arms reach at most 0.96 m from the base axis and 1.27 m up (Panda, the largest; the
    generated scenes stay within 1.0 m and 1.33 m), and z goes down to -0.3 m, where the shelf
    family's floor-standing shelves may start below a raised base. The bounds put voxel
    centres on multiples of 3 cm, so the base plane z = 0 (a table top at base height) runs through
    centres, not along cell faces where rounding would pick a side.

    Attributes:
        lo: (3,) lower corner, m.
        hi: (3,) upper corner, m; hi - lo must be a whole number of voxels per axis.
        voxel_size: edge length, m.
    """

    lo: tuple[float, float, float] = (-1.035, -1.035, -0.315)
    hi: tuple[float, float, float] = (1.035, 1.035, 1.365)
    voxel_size: float = 0.03

    def __post_init__(self):
        if not self.voxel_size > 0:
            raise GadgetError(f"VoxelGrid: voxel_size must be > 0, got {self.voxel_size}")
        span = np.asarray(self.hi, float) - np.asarray(self.lo, float)
        if span.shape != (3,) or np.any(span <= 0):
            raise GadgetError(f"VoxelGrid: need hi > lo on every axis, got lo={self.lo}, hi={self.hi}")
        n = span / self.voxel_size
        if np.any(np.abs(n - np.round(n)) > 1e-6):
            raise GadgetError(f"VoxelGrid: hi - lo = {tuple(span)} is not a whole number of {self.voxel_size} m voxels")

    @functools.cached_property
    def shape(self) -> tuple[int, int, int]:
        n = np.round((np.asarray(self.hi) - np.asarray(self.lo)) / self.voxel_size).astype(int)
        return int(n[0]), int(n[1]), int(n[2])

    @functools.cached_property
    def shape_array(self) -> np.ndarray:
        """`shape` as a read-only (3,) int64 array (the compiled voxelisation's argument)."""
        a = np.asarray(self.shape, np.int64)
        a.setflags(write=False)
        return a

    @property
    def origin(self) -> np.ndarray:
        """The lower corner `lo` as a new (3,) float64 array."""
        return np.asarray(self.lo, np.float64)

    def centres(self, idx: np.ndarray) -> np.ndarray:
        """(K, 3) integer voxel indices -> (K, 3) float64 centres, m."""
        return self.origin + (np.asarray(idx, np.float64) + 0.5) * self.voxel_size

    def index(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, 3) points, m -> (K, 3) int64 voxel indices and (K,) bool "inside the grid"."""
        idx = np.floor((np.asarray(points, np.float64) - self.origin) / self.voxel_size).astype(np.int64)
        inside = np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=-1)
        return idx, inside

    def empty(self) -> np.ndarray:
        """An all-False (nx, ny, nz) occupancy grid."""
        return np.zeros(self.shape, bool)


DEFAULT_GRID = VoxelGrid()


# ---------------------------------------------------------------------------------------------
# Encoder input


@struct.dataclass
class VoxelSet:
    """Occupied-voxel centres padded to a static count: the encoder's scene input (a pytree).

    Attributes:
        points: (N_max, 3) float32 voxel centres, m, robot base frame; padding rows are 0.
        mask: (N_max,) bool, True for real voxels.
        voxel_size: edge of the voxels, m (static).
        target: None, or (N_max,) bool: the voxels of a grasp target (a subset of `mask`). They are obstacles
            like the others, except for the robot bodies that ``allowed_contacts`` pairs with `TARGET`
            (e.g. ``grasp_contacts(robot, TARGET)``: the hand and fingers may touch the object they grasp).
    """

    points: jax.Array
    mask: jax.Array
    voxel_size: float = struct.field(pytree_node=False, default=0.03)
    target: jax.Array | None = None

    def __post_init__(self):
        size = self.voxel_size
        if not (isinstance(size, int | float | np.floating) and math.isfinite(size) and size > 0):
            raise SceneError(f"VoxelSet: voxel_size must be a finite edge length > 0 m, got {size!r}")

    @staticmethod
    def empty(n_max: int = DEFAULT_N_MAX, voxel_size: float = 0.03) -> VoxelSet:
        """A set with no voxels (all mask False): a valid input meaning "nothing seen"."""
        return VoxelSet(points=jnp.zeros((n_max, 3), jnp.float32), mask=jnp.zeros((n_max,), bool),
                        voxel_size=float(voxel_size))


TARGET = "target"  # the obstacle name ``allowed_contacts`` gives a VoxelSet's target voxels (`VoxelSet.target`)


def check_voxel_set(voxels: VoxelSet, what: str = "voxels") -> None:
    """A `VoxelSet` that can be planned on: points (N, 3), mask (N,), every unmasked point finite; a target, if
    any, (N,) bool and only on real voxels.

    Raises:
        SceneError: what is wrong, and what is allowed.
    """
    points, mask = np.asarray(voxels.points), np.asarray(voxels.mask)
    if points.ndim != 2 or points.shape[1] != 3 or mask.shape != (points.shape[0],):
        raise SceneError(f"{what}: a VoxelSet needs points (N, 3) and mask (N,), got points {points.shape} and "
                         f"mask {mask.shape}")
    if mask.dtype != np.bool_:
        raise SceneError(f"{what}: the VoxelSet mask must be bool (True = a real voxel), got {mask.dtype}")
    bad = int(np.sum(~np.all(np.isfinite(points[mask]), axis=1)))
    if bad:
        raise SceneError(f"{what}: {bad} voxel point(s) are not finite (NaN or inf); drop them before packing")
    if voxels.target is not None:
        target = np.asarray(voxels.target)
        if target.shape != mask.shape or target.dtype != np.bool_:
            raise SceneError(f"{what}: the VoxelSet target must be a bool mask of shape {mask.shape} (True = a voxel "
                             f"of the grasp target), got {target.dtype} {target.shape}")
        if np.any(target & ~mask):
            raise SceneError(f"{what}: {int(np.sum(target & ~mask))} target voxel(s) are padding rows (mask False); "
                             f"the target must be a subset of the real voxels")


def _part1by2(x: np.ndarray) -> np.ndarray:
    """Spread the low 21 bits of x so that there are two zero bits between consecutive bits."""
    x = x.astype(np.uint64) & np.uint64(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x = (x | (x << np.uint64(shift))) & np.uint64(mask)
    return x


def morton_order(idx: np.ndarray) -> np.ndarray:
    """Argsort of (K, 3) non-negative integer indices (< 2**21) along the Z-order (Morton) curve."""
    idx = np.asarray(idx, np.int64)
    code = _part1by2(idx[:, 0]) | (_part1by2(idx[:, 1]) << np.uint64(1)) | (_part1by2(idx[:, 2]) << np.uint64(2))
    return np.argsort(code, kind="stable")


def to_voxel_set(centres: np.ndarray, n_max: int = DEFAULT_N_MAX, voxel_size: float = 0.03,
                 target: np.ndarray | None = None) -> VoxelSet:
    """Pack voxel centres into a `VoxelSet`: deduplicated, canonically ordered, padded or subsampled.

    The centres are snapped to their lattice (voxel_size, anchored at the smallest coordinate),
    deduplicated and sorted along the Morton (Z-order) curve. If K <= n_max all are kept, in that
    order, and the rest is zero padding. If K > n_max the Morton order is cut into n_max runs of
    K / n_max consecutive voxels and the middle voxel of each run is kept (ranks
    floor((i + 0.5) K / n_max)): the curve preserves locality, so each run is a compact patch of the
    surface and the kept voxels are spread evenly over it. No randomness: the same voxels give the
    same `VoxelSet`, whatever their input order.

    Args:
        centres: (K, 3) voxel centres, m (finite).
        n_max: static capacity N_max.
        voxel_size: the lattice spacing, m.
        target: None, or (K,) bool: the centres that are a grasp target's (`VoxelSet.target`); a lattice cell
            holding both kinds is not the target's (only the hand may touch the target, so a shared cell stays
            an obstacle for every body).

    Returns:
        The `VoxelSet` with min(K_unique, n_max) valid rows.

    Raises:
        SceneError: centres not of shape (K, 3) or not finite; a target not (K,) bool.
    """
    c = np.asarray(centres, np.float64)
    if c.ndim != 2 or c.shape[1] != 3:
        raise SceneError(f"to_voxel_set: centres must have shape (K, 3), got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise SceneError("to_voxel_set: centres must be finite (drop NaN points with voxels_from_points)")
    if n_max < 1:
        raise GadgetError(f"to_voxel_set: n_max must be >= 1, got {n_max}")
    t = None if target is None else target_mask(target, (len(c),), "to_voxel_set: target")
    if len(c) == 0:
        empty = VoxelSet.empty(n_max, voxel_size)
        return empty if t is None else empty.replace(target=empty.mask)
    lattice = np.round((c - c.min(0)) / voxel_size).astype(np.int64)
    lattice, first, inverse = np.unique(lattice, axis=0, return_index=True, return_inverse=True)
    if t is not None:  # a cell is the target's only if every centre in it is
        t = np.bincount(inverse.reshape(-1), weights=(~t).astype(np.float64), minlength=len(lattice)) == 0
    return _pack(lattice, c[first], n_max, voxel_size, t)


def mark_target_box(voxels: VoxelSet, lo, hi) -> VoxelSet:
    """The set with its voxels whose centres lie in the axis-aligned box [lo, hi] (m, base frame; e.g. around a
    grasp's object from its pose and size) marked as the target's (`VoxelSet.target`, joined with any target it has).

    Raises:
        SceneError: lo or hi not finite (3,) vectors, or lo > hi on some axis.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise SceneError(f"mark_target_box: lo and hi must be finite (3,) corners in m, got {lo.shape} and {hi.shape}")
    if np.any(lo > hi):
        raise SceneError(f"mark_target_box: lo {lo.tolist()} exceeds hi {hi.tolist()} on some axis")
    pts = np.asarray(voxels.points, np.float64)
    inside = np.asarray(voxels.mask) & np.all((pts >= lo) & (pts <= hi), axis=1)
    old = np.zeros_like(inside) if voxels.target is None else np.asarray(voxels.target, bool)
    return voxels.replace(target=jnp.asarray(inside | old))


def target_mask(x, shape: tuple[int, ...], what: str) -> np.ndarray:
    """`x` as a grasp target's bool mask of `shape`, or a SceneError saying what it has to be (`what` names it)."""
    m = np.asarray(x)
    if m.dtype != np.bool_ or m.shape != tuple(shape):
        raise SceneError(f"{what}: must be a bool mask of shape {tuple(shape)} (True = the grasp target's), got "
                         f"{m.dtype} {m.shape}")
    return m


def _pack(lattice: np.ndarray, centres: np.ndarray, n_max: int, voxel_size: float,
          target: np.ndarray | None = None) -> VoxelSet:
    """`to_voxel_set` for unique lattice indices (K, 3), their centres (K, 3) and their target flags (K,)."""
    order = morton_order(lattice)
    k = len(order)
    if k > n_max:
        order = order[((np.arange(n_max) + 0.5) * k / n_max).astype(np.int64)]
    points = np.zeros((n_max, 3), np.float32)
    points[: len(order)] = centres[order]
    mask = np.arange(n_max) < len(order)
    tgt = None
    if target is not None:
        tgt = np.zeros(n_max, bool)
        tgt[: len(order)] = target[order]
        tgt = jnp.asarray(tgt)
    return VoxelSet(points=jnp.asarray(points), mask=jnp.asarray(mask), voxel_size=float(voxel_size), target=tgt)


def occupancy_to_voxel_set(occ: np.ndarray, grid: VoxelGrid, n_max: int = DEFAULT_N_MAX,
                           target: np.ndarray | None = None) -> VoxelSet:
    """The centres of the True voxels of an (nx, ny, nz) grid as a `VoxelSet` (see `to_voxel_set`); `target`, an
    (nx, ny, nz) bool grid, marks the grasp target's voxels among them (`VoxelSet.target`)."""
    if n_max < 1:
        raise GadgetError(f"occupancy_to_voxel_set: n_max must be >= 1, got {n_max}")
    idx = true_indices(occ)
    t = None
    if target is not None:
        if np.shape(target) != np.shape(occ):
            raise SceneError(f"occupancy_to_voxel_set: target must be a grid of the occupancy's shape {np.shape(occ)}, "
                             f"got {np.shape(target)}")
        t = np.asarray(target, bool)[tuple(idx.T)]
    return _pack(idx, grid.centres(idx), n_max, grid.voxel_size, t)


def true_indices(occ: np.ndarray) -> np.ndarray:
    """(K, 3) int64 indices of the True cells of a 3-D bool grid, in C order (as `np.argwhere`,
    which is ~10x slower on a 69 x 69 x 56 grid)."""
    return np.stack(np.unravel_index(np.flatnonzero(occ), occ.shape), -1)


# ---------------------------------------------------------------------------------------------
# Analytic voxelisation of primitives


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`np.cross` of (..., 3) arrays (broadcast), by components: the same products and differences, bit for bit,
    without `np.cross`'s ~60 us of set-up a call on the few axes of a box or cylinder (a fifth of a scene's
    voxelisation)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack(np.broadcast_arrays(a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0), axis=-1)


def _candidate_range(box_lo: np.ndarray, box_hi: np.ndarray, grid: VoxelGrid) -> tuple[np.ndarray, np.ndarray]:
    """(i0, i1): the inclusive index range of the grid voxels whose cubes overlap the world AABB [box_lo, box_hi]
    (empty where some i1 < i0)."""
    i0 = np.floor((box_lo - _TOL - grid.origin) / grid.voxel_size).astype(np.int64)
    i1 = np.floor((box_hi + _TOL - grid.origin) / grid.voxel_size).astype(np.int64)
    return np.maximum(i0, 0), np.minimum(i1, np.asarray(grid.shape) - 1)


def _candidates(box_lo: np.ndarray, box_hi: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(K, 3) indices of the grid voxels whose cubes overlap the world AABB [box_lo, box_hi]."""
    i0, i1 = _candidate_range(box_lo, box_hi, grid)
    if np.any(i1 < i0):
        return np.zeros((0, 3), np.int64)
    axes = [np.arange(a, b + 1) for a, b in zip(i0, i1, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def _sphere_hits(o: Sphere, grid: VoxelGrid) -> np.ndarray:
    c, r, s = np.asarray(o.position, np.float64), o.radius, grid.voxel_size / 2
    if voxelize_kernels.COMPILED and USE_KERNELS:  # the steps below in one call: ~100 -> ~10 us a sphere
        return voxelize_kernels.sphere_cubes(c, float(r), grid.origin, float(grid.voxel_size), grid.shape_array, _TOL)
    idx = _candidates(c - r, c + r, grid)
    v = grid.centres(idx)
    closest = np.clip(c, v - s, v + s)  # closest point of each cube to the sphere centre
    return idx[np.sum((closest - c) ** 2, -1) <= (r + _TOL) ** 2]


def _box_hits(o: Box, grid: VoxelGrid) -> np.ndarray:
    c, rot, half, s = np.asarray(o.position), quat_to_mat_np(o.quaternion), np.asarray(o.half_extents), grid.voxel_size / 2
    if voxelize_kernels.COMPILED and USE_KERNELS:  # the set-up below and the loops in one call: ~70 -> ~15 us a box
        return voxelize_kernels.box_cubes(c, rot, np.asarray(half, np.float64), grid.origin, float(grid.voxel_size),
                                          grid.shape_array, _TOL)
    ext = np.abs(rot) @ half
    # separating-axis test of two boxes (Gottschalk et al. 1996): 3 + 3 face axes and 9 edge crosses
    a = rot.T  # (3, 3) rows = box axes in world
    e = np.eye(3)
    axes = np.concatenate([a, e, _cross(a[:, None, :], e[None, :, :]).reshape(9, 3)])  # (15, 3)
    rhs = np.abs(axes @ a.T) @ half + s * np.abs(axes).sum(1)  # (15,) sum of projected radii
    bound = rhs + _TOL * (1.0 + np.linalg.norm(axes, axis=1))
    idx = _candidates(c - ext, c + ext, grid)
    t = grid.centres(idx) - c
    sep = np.abs(np.einsum("kj,aj->ka", t, axes)) > bound
    return idx[~np.any(sep, axis=1)]


def _project_cylinder(p: np.ndarray, c: np.ndarray, rot: np.ndarray, radius: float, half: float) -> np.ndarray:
    """Closest points (K, 3) of the solid cylinder to p (K, 3). The solid is disk x interval in its
    own frame, so the projection is the product of the two projections (exact)."""
    q = np.einsum("kj,ji->ki", p - c, rot)  # einsum, not BLAS: (K, 3) x (3, 3) is faster without threads
    rho = np.linalg.norm(q[:, :2], axis=1, keepdims=True)
    q[:, :2] *= np.minimum(1.0, radius / np.maximum(rho, 1e-300))
    q[:, 2] = np.clip(q[:, 2], -half, half)
    return c + np.einsum("ki,ji->kj", q, rot)


CYLINDER_TOL = 5e-5  # m: cylinder voxelisation may mark cubes this close to (but not touching) the solid


def _cylinder_hits(o: Cylinder, grid: VoxelGrid) -> np.ndarray:
    """Cubes whose centre is within the inscribed-ball radius of the solid hit, those farther than
    the circumscribed-ball radius miss; the thin band in between is decided by an exact
    separating-axis test against the prism over the circumscribed regular N-gon, with N chosen so
    that the prism exceeds the cylinder by at most `CYLINDER_TOL`."""
    c, rot, s = np.asarray(o.position), quat_to_mat_np(o.quaternion), grid.voxel_size / 2
    if voxelize_kernels.COMPILED and USE_KERNELS:  # the steps below in one call: ~120 -> ~30 us a cylinder
        return voxelize_kernels.cylinder_cubes(np.asarray(c, np.float64), rot, float(o.radius), float(o.half_length),
                                               grid.origin, float(grid.voxel_size), grid.shape_array, _TOL,
                                               CYLINDER_TOL)
    axis = rot[:, 2]
    ext = o.half_length * np.abs(axis) + o.radius * np.sqrt(np.maximum(0.0, 1.0 - axis**2))
    idx = _candidates(c - ext - CYLINDER_TOL, c + ext + CYLINDER_TOL, grid)
    v = grid.centres(idx)
    d = np.linalg.norm(_project_cylinder(v, c, rot, o.radius, o.half_length) - v, axis=1)
    hit = d <= s + _TOL  # the cube's inscribed ball reaches the solid
    band = np.flatnonzero(~hit & (d <= np.sqrt(3.0) * s + CYLINDER_TOL))
    if len(band) == 0:
        return idx[hit]
    # R (1 / cos(pi / N) - 1) <= tol  <=  N >= pi sqrt(R / (2 tol))
    n = int(min(1024, max(16, 8 * np.ceil(np.pi * np.sqrt(o.radius / (2 * CYLINDER_TOL)) / 8))))
    ang = 2 * np.pi * (np.arange(n) + 0.5) / n
    ring = o.radius / np.cos(np.pi / n) * np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], -1)
    verts = np.concatenate([ring + [0, 0, -o.half_length], ring + [0, 0, o.half_length]]) @ rot.T + c  # (2N, 3)
    side = np.stack([np.cos(ang + np.pi / n), np.sin(ang + np.pi / n), np.zeros(n)], -1) @ rot.T  # face normals
    cap_edge = _cross(axis, side)  # (N, 3) directions of the cap polygon edges
    e = np.eye(3)
    axes = np.concatenate([e, side, axis[None], _cross(e, axis),
                           _cross(e[:, None, :], cap_edge[None, :, :]).reshape(-1, 3)])  # (4N + 7, 3)
    pv = verts @ axes.T  # (2N, A)
    pmin, pmax = pv.min(0), pv.max(0)
    r = s * np.abs(axes).sum(1) + _TOL * (1.0 + np.linalg.norm(axes, axis=1))
    pc = np.einsum("bj,aj->ba", v[band], axes)  # (B, A)
    sep = np.any((pc - r > pmax) | (pc + r < pmin), axis=1)
    hit[band[~sep]] = True
    return idx[hit]


def obstacle_voxels(o: Obstacle, grid: VoxelGrid) -> np.ndarray:
    """(K, 3) int64 indices of the grid voxels whose closed cube intersects the obstacle."""
    if isinstance(o, Sphere):
        return _sphere_hits(o, grid)
    if isinstance(o, Box):
        return _box_hits(o, grid)
    return _cylinder_hits(o, grid)


def analytic_occupancy(scene: Scene, grid: VoxelGrid = DEFAULT_GRID) -> np.ndarray:
    """Voxelise the scene primitives: (nx, ny, nz) bool, True where an obstacle meets the cube.

    Only the voxels in each obstacle's bounding box are tested (vectorised over them), so the cost
    grows with the obstacles' volume in voxels, not with the grid.
    """
    occ = grid.empty()
    for o in scene.obstacles:
        idx = obstacle_voxels(o, grid)
        occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return occ


def surface_mask(occ: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one free 6-neighbour (the grid's outside counts as occupied).

    Args:
        occ: (nx, ny, nz) bool occupancy.

    Returns:
        (nx, ny, nz) bool surface voxels.
    """
    if voxelize_kernels.COMPILED and USE_KERNELS and occ.ndim == 3 and occ.dtype == np.bool_:
        occ = np.ascontiguousarray(occ)
        return voxelize_kernels.surface(occ, np.flatnonzero(occ))
    out = np.zeros_like(occ)
    nz = true_indices(occ)
    if len(nz) == 0:
        return out
    # work on the occupied bounding box plus a one-voxel (free) margin where the grid has one
    lo, hi = np.maximum(nz.min(0) - 1, 0), np.minimum(nz.max(0) + 2, occ.shape)
    sub = occ[lo[0]: hi[0], lo[1]: hi[1], lo[2]: hi[2]]
    p = np.pad(sub, 1, constant_values=True)
    interior = (p[:-2, 1:-1, 1:-1] & p[2:, 1:-1, 1:-1] & p[1:-1, :-2, 1:-1] & p[1:-1, 2:, 1:-1]
                & p[1:-1, 1:-1, :-2] & p[1:-1, 1:-1, 2:])
    out[lo[0]: hi[0], lo[1]: hi[1], lo[2]: hi[2]] = sub & ~interior
    return out


def scene_voxels(scene: Scene, grid: VoxelGrid = DEFAULT_GRID, n_max: int = DEFAULT_N_MAX) -> VoxelSet:
    """The training-set path: the analytic surface voxels of a scene as a `VoxelSet`."""
    return occupancy_to_voxel_set(surface_mask(analytic_occupancy(scene, grid)), grid, n_max)


# ---------------------------------------------------------------------------------------------
# Meshes


def _triangle_voxels(tris: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(K, 3) indices of grid voxels whose closed cube meets any triangle of tris (T, 3, 3).

    Triangle-box separating-axis test (Akenine-Moeller 2001): the 3 grid axes, the triangle normal
    and the 9 crosses of grid axes with triangle edges, over every (triangle, candidate voxel) pair.
    """
    s = grid.voxel_size / 2
    n = np.asarray(grid.shape)
    i0 = np.floor((tris.min(1) - _TOL - grid.origin) / grid.voxel_size).astype(np.int64)
    i1 = np.floor((tris.max(1) + _TOL - grid.origin) / grid.voxel_size).astype(np.int64)
    i0, i1 = np.maximum(i0, 0), np.minimum(i1, n - 1)
    keep = np.all(i1 >= i0, axis=1)
    tris, i0, i1 = tris[keep], i0[keep], i1[keep]
    size = i1 - i0 + 1  # (T, 3)
    count = np.prod(size, axis=1)
    found = []
    if len(tris) == 0:
        return np.zeros((0, 3), np.int64)
    cum = np.cumsum(count)
    cuts = np.searchsorted(cum, np.arange(1, cum[-1] // _PAIR_CHUNK + 1) * _PAIR_CHUNK, side="right")
    starts = np.unique(np.concatenate([[0], cuts, [len(tris)]]))
    e = np.eye(3)
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        cnt = count[a:b]
        tri = np.repeat(np.arange(a, b), cnt)
        rank = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        sy, sz = size[tri, 1], size[tri, 2]
        idx = i0[tri] + np.stack([rank // (sy * sz), (rank // sz) % sy, rank % sz], -1)
        v = tris[tri] - grid.centres(idx)[:, None, :]  # (P, 3 vertices, 3)
        f = np.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 1], v[:, 0] - v[:, 2]], 1)  # (P, 3 edges, 3)
        axes = _cross(e[None, :, None, :], f[:, None, :, :]).reshape(-1, 9, 3)
        normal = _cross(f[:, 0], f[:, 1])[:, None, :]
        axes = np.concatenate([axes, normal], 1)  # (P, 10, 3); grid axes are tested below
        proj = np.einsum("pak,pvk->pav", axes, v)
        r = s * np.abs(axes).sum(-1) + _TOL * (1.0 + np.linalg.norm(axes, axis=-1))
        sep = np.any((proj.min(-1) > r) | (proj.max(-1) < -r), axis=1)
        sep |= np.any((v.min(1) > s + _TOL) | (v.max(1) < -s - _TOL), axis=1)
        found.append(idx[~sep])
    return np.concatenate(found) if found else np.zeros((0, 3), np.int64)


def _inside_watertight(tris: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(nx, ny, nz) bool: voxel centres inside a closed triangle mesh, by the parity of the
    crossings of a vertical ray below each centre. The ray is moved by ~1e-7 m off the centre
    (generic offset) so it never runs along an edge; this can only misjudge centres within 1e-7 m of
    the surface, whose voxels the surface test marks anyway."""
    n = np.asarray(grid.shape)
    jit = np.array([1.234567e-7, 2.345678e-7])
    xy = tris[:, :, :2]
    a, b, c = xy[:, 0], xy[:, 1], xy[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-18  # vertical triangles: a generic vertical ray never crosses them
    tris, xy, det = tris[ok], xy[ok], det[ok]
    lo2 = np.floor((xy.min(1) - jit - grid.origin[:2]) / grid.voxel_size - 0.5).astype(np.int64)
    hi2 = np.floor((xy.max(1) - jit - grid.origin[:2]) / grid.voxel_size - 0.5).astype(np.int64) + 1
    lo2, hi2 = np.maximum(lo2, 0), np.minimum(hi2, n[:2] - 1)
    keep = np.all(hi2 >= lo2, axis=1)
    tris, xy, det, lo2, hi2 = tris[keep], xy[keep], det[keep], lo2[keep], hi2[keep]
    size = hi2 - lo2 + 1
    cnt = np.prod(size, axis=1)
    tri = np.repeat(np.arange(len(tris)), cnt)
    rank = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    col = lo2[tri] + np.stack([rank // size[tri, 1], rank % size[tri, 1]], -1)  # (P, 2)
    p = grid.origin[:2] + (col + 0.5) * grid.voxel_size + jit
    a, b, c = xy[tri, 0], xy[tri, 1], xy[tri, 2]
    w1 = ((p[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1])) / det[tri]
    w2 = ((b[:, 0] - a[:, 0]) * (p[:, 1] - a[:, 1]) - (p[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / det[tri]
    w0 = 1.0 - w1 - w2
    on = (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    z = (w0 * tris[tri, 0, 2] + w1 * tris[tri, 1, 2] + w2 * tris[tri, 2, 2])[on]
    col = col[on]
    inside = grid.empty()
    if len(z) == 0:
        return inside
    # per column, a centre is inside iff an odd number of crossings lie below it
    zg = np.clip((z - grid.origin[2]) / grid.voxel_size, -1.0, n[2] + 1.0) + 2.0  # in (0, nz + 4)
    width = float(n[2] + 5)
    colid = col[:, 0] * n[1] + col[:, 1]
    keys = np.sort(colid * width + zg)
    cols = np.unique(colid)
    zc = np.arange(n[2]) + 0.5 + 2.0
    below = (np.searchsorted(keys, cols[:, None] * width + zc[None, :])
             - np.searchsorted(keys, cols * width)[:, None])  # (C, nz)
    inside.reshape(-1, n[2])[cols] = below % 2 == 1
    return inside


def mesh_occupancy(mesh: trimesh.Trimesh, grid: VoxelGrid = DEFAULT_GRID, transform: np.ndarray | None = None) -> np.ndarray:
    """Voxelise a triangle mesh into the grid with the same rule as `analytic_occupancy`.

    Voxels whose cube meets a triangle are occupied; for a watertight mesh the voxels inside the
    solid are too (an open mesh, e.g. a one-sided scan, gives its surface voxels only).

    Args:
        mesh: a `trimesh.Trimesh`.
        grid: the voxel grid.
        transform: (4, 4) base-from-mesh homogeneous transform (metres); identity if None.

    Returns:
        (nx, ny, nz) bool occupancy.
    """
    tris = np.asarray(mesh.triangles, np.float64)  # (T, 3, 3)
    if transform is not None:
        t = np.asarray(transform, np.float64)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise SceneError(f"mesh transform must be a finite (4, 4) matrix, got shape {t.shape}")
        tris = tris @ t[:3, :3].T + t[:3, 3]
    if not np.all(np.isfinite(tris)):
        raise SceneError("mesh has non-finite vertices")
    occ = grid.empty()
    if len(tris) == 0:
        return occ
    idx = _triangle_voxels(tris, grid)
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    if mesh.is_watertight:
        occ |= _inside_watertight(tris, grid)
    return occ


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Load a .stl/.obj/.ply/... triangle mesh with trimesh (all parts merged into one mesh).

    Raises:
        SceneError: unreadable file, or one without triangles (e.g. a point-cloud .ply).
    """
    import trimesh

    p = pathlib.Path(path)
    try:
        mesh = trimesh.load(str(p), force="mesh")
    except Exception as e:  # trimesh raises many types for unreadable files
        raise SceneError(f"cannot read mesh {p}: {e}") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SceneError(f"{p}: no triangles in the file (for a point cloud use voxels_from_points)")
    return mesh


def voxels_from_mesh(path: str | os.PathLike | trimesh.Trimesh, grid: VoxelGrid = DEFAULT_GRID, transform: np.ndarray | None = None,
                     n_max: int = DEFAULT_N_MAX) -> VoxelSet:
    """Surface voxels of a scanned or modelled scene mesh as a `VoxelSet`.

    Args:
        path: mesh file (.stl/.obj/.ply, any trimesh format) or a `trimesh.Trimesh`.
        grid: the voxel grid.
        transform: (4, 4) base-from-mesh transform; identity if None.
        n_max: `VoxelSet` capacity.
    """
    mesh = path if hasattr(path, "triangles") else load_mesh(path)
    return occupancy_to_voxel_set(surface_mask(mesh_occupancy(mesh, grid, transform)), grid, n_max)


# ---------------------------------------------------------------------------------------------
# Point clouds


MAX_OUT_OF_BOUNDS = 0.5  # share of a cloud's finite points that may fall outside the grid (voxels_from_points)


@dataclasses.dataclass(frozen=True)
class PointStats:
    """What happened to the points of a cloud.

    Attributes:
        num_input: points given.
        num_nonfinite: dropped for a NaN or inf coordinate.
        num_out_of_bounds: finite but outside the grid, dropped.
        num_voxels: occupied voxels (>= min_points points each).
        num_kept: voxels in the `VoxelSet` (num_voxels, or n_max after subsampling).
    """

    num_input: int
    num_nonfinite: int
    num_out_of_bounds: int
    num_voxels: int
    num_kept: int


def point_counts(points: np.ndarray, grid: VoxelGrid = DEFAULT_GRID) -> tuple[np.ndarray, int, int]:
    """Count points per voxel.

    Args:
        points: (N, 3) points in the base frame, m; NaN/inf rows and points outside the grid are dropped.
        grid: the voxel grid.

    Returns:
        ((nx, ny, nz) int32 counts, number of non-finite rows, number of out-of-bounds rows).
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise SceneError(f"points must have shape (N, 3), got {p.shape}")
    finite = np.all(np.isfinite(p), axis=1)
    idx, inside = grid.index(p[finite])
    idx = idx[inside]
    n = grid.shape
    flat = np.ravel_multi_index((idx[:, 0], idx[:, 1], idx[:, 2]), n)
    counts = np.bincount(flat, minlength=int(np.prod(n))).astype(np.int32).reshape(n)
    return counts, int((~finite).sum()), int((~inside).sum())


def voxels_from_points(points: np.ndarray, grid: VoxelGrid = DEFAULT_GRID, n_max: int = DEFAULT_N_MAX,
                       transform: np.ndarray | None = None, min_points: int = 1,
                       max_out_of_bounds: float = MAX_OUT_OF_BOUNDS, target: np.ndarray | None = None
                       ) -> tuple[VoxelSet, PointStats]:
    """Occupied voxels of a point cloud (e.g. from a real RGB-D camera) as a `VoxelSet`.

    Points with a NaN or inf coordinate, and points outside the grid, are dropped and counted in
    the returned `PointStats`; they never reach the `VoxelSet`. An empty cloud gives an empty set.

    Args:
        points: (N, 3) points, m, in the frame of `transform`.
        grid: the voxel grid.
        n_max: `VoxelSet` capacity.
        transform: (4, 4) base-from-cloud transform (e.g. the camera pose); identity if None.
        min_points: points a voxel needs to count as occupied (> 1 rejects isolated outliers).
        max_out_of_bounds: the largest share of the finite points that may fall outside the grid (a cloud
            mostly outside it is surely in the wrong units or frame, and would plan as an empty scene).
        target: None, or (N,) bool: the grasp target's points (e.g. an instance mask). An occupied voxel is the
            target's (`VoxelSet.target`) iff the other points alone would not occupy it (fewer than `min_points`).

    Raises:
        SceneError: a malformed cloud, transform or target, or more than `max_out_of_bounds` of it outside the grid.
    """
    p = np.asarray(points, np.float64)
    if p.size == 0:
        p = p.reshape(0, 3)
    if p.ndim != 2 or p.shape[1] != 3:
        raise SceneError(f"voxels_from_points: points must have shape (N, 3), got {p.shape}")
    on_target = None if target is None else target_mask(target, (len(p),), "voxels_from_points: target")
    if transform is not None:
        t = np.asarray(transform, np.float64)
        if t.shape != (4, 4) or not np.all(np.isfinite(t)):
            raise SceneError(f"voxels_from_points: transform must be a finite (4, 4) matrix, got shape {t.shape}")
        p = p @ t[:3, :3].T + t[:3, 3]
    counts, num_nan, num_out = point_counts(p, grid)
    num_finite = len(p) - num_nan
    if num_finite and num_out > max_out_of_bounds * num_finite:
        finite = p[np.all(np.isfinite(p), axis=1)]
        lo, hi = finite.min(axis=0), finite.max(axis=0)
        hint = " (millimetres? divide by 1000)" if np.max(np.abs(finite)) > 20.0 else " (another frame? pass transform=)"
        raise SceneError(f"voxels_from_points: {num_out} of {num_finite} finite points lie outside the grid "
                         f"{list(grid.lo)}..{list(grid.hi)} m{hint}; the cloud spans "
                         f"{np.round(lo, 3).tolist()}..{np.round(hi, 3).tolist()}. Raise max_out_of_bounds "
                         f"(now {max_out_of_bounds}) to accept it.")
    occ = counts >= max(1, min_points)
    tgt = None if on_target is None else occ & (point_counts(p[~on_target], grid)[0] < max(1, min_points))
    vs = occupancy_to_voxel_set(occ, grid, n_max, tgt)
    num_vox = int(occ.sum())
    return vs, PointStats(num_input=len(p), num_nonfinite=num_nan, num_out_of_bounds=num_out,
                          num_voxels=num_vox, num_kept=min(num_vox, n_max))
