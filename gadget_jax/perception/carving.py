"""Scene perception: depth images from a camera rig -> voxel carving -> the encoder's `VoxelSet`.

Two paths give the encoder the same kind of input (occupied-voxel centres of obstacle surfaces):

* perception (`carve_scene`): a rig of simulated depth cameras (`gadget_jax.perception.cameras`) is ray cast
  against the scene, every valid pixel is back-projected into the base frame and the grid is carved:
  a voxel holding at least `min_hits` returns is OCCUPIED (occupied wins over free), a voxel that a
  ray crosses completely before its return is FREE, and the rest stay UNKNOWN. Pixels with no return
  carve nothing (a real sensor's dropout says nothing about the space in front of it).
* analytic (`gadget_jax.perception.voxels.scene_voxels`): exact voxelisation of the primitives, the fast path
  for the training set and the ground truth for carving (`visible_surface`, `carving_metrics`).

Ground truth: a carve is scored against the analytic occupancy. "Visible" surface voxels are those
for which the line of sight from some camera to the voxel centre (inside that camera's image and
range) first meets an obstacle inside the voxel's cube: a definition that does not depend on the
pixel grid, so recovery measures whether the pixels are dense enough.

Meshes (`voxels_from_mesh`) and point clouds (`voxels_from_points`) enter through `gadget_jax.perception.voxels`;
`VoxelSet` packing (padding, deterministic Morton-order subsampling) is `gadget_jax.perception.voxels.to_voxel_set`.
This module re-exports the whole perception API.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import jax
import mujoco
import numpy as np

from gadget_jax.errors import GadgetError
from gadget_jax.perception.cameras import (
    DEFAULT_RIG,
    CameraConfig,
    RigConfig,
    backproject,
    cast_rays,
    look_at,
    pixel_rays,
    ray_model,
    render_depth,
    render_rig,
    ring_rig,
)
from gadget_jax.perception.noise import DepthNoiseConfig
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    DEFAULT_N_MAX,
    PointStats,
    VoxelGrid,
    VoxelSet,
    analytic_occupancy,
    load_mesh,
    mesh_occupancy,
    morton_order,
    obstacle_voxels,
    occupancy_to_voxel_set,
    point_counts,
    scene_voxels,
    surface_mask,
    to_voxel_set,
    true_indices,
    voxels_from_mesh,
    voxels_from_points,
)
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.primitives import Scene

__all__ = [
    "DEFAULT_RIG", "CameraConfig", "RigConfig", "backproject", "cast_rays", "look_at", "pixel_rays",
    "ray_model", "render_depth", "render_rig", "ring_rig",
    "DEFAULT_GRID", "DEFAULT_N_MAX", "PointStats", "VoxelGrid", "VoxelSet", "analytic_occupancy", "load_mesh",
    "mesh_occupancy", "morton_order", "obstacle_voxels", "occupancy_to_voxel_set", "point_counts",
    "scene_voxels", "surface_mask", "to_voxel_set", "true_indices", "voxels_from_mesh", "voxels_from_points",
    "UNKNOWN", "FREE", "OCCUPIED", "CarveResult", "carve", "carve_scene", "carved_voxels",
    "visible_surface", "CarveMetrics", "carving_metrics", "evaluate_carving",
]

UNKNOWN, FREE, OCCUPIED = 0, 1, 2  # voxel states of `CarveResult.state`


@dataclasses.dataclass(frozen=True)
class CarveResult:
    """The carved grid.

    Attributes:
        state: (nx, ny, nz) uint8, UNKNOWN / FREE / OCCUPIED.
        hit_count: (nx, ny, nz) int32, returns per voxel.
        free_count: (nx, ny, nz) int32, rays that crossed the voxel before their return.
        num_rays: pixels over all cameras.
        num_valid: pixels with a return.
        num_out_of_bounds: returns outside the grid (dropped).
    """

    state: np.ndarray
    hit_count: np.ndarray
    free_count: np.ndarray
    num_rays: int
    num_valid: int
    num_out_of_bounds: int

    @property
    def occupied(self) -> np.ndarray:
        """(nx, ny, nz) bool."""
        return self.state == OCCUPIED


_CROSSING_CHUNK = 2_000_000  # voxel-plane crossings per vectorised batch: bounds the memory


def _free_counts(origin: np.ndarray, ends: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """Per voxel, how many of the segments origin[i] -> ends[i] cross it completely (leave it
    before the segment's end): exact voxel traversal (as Amanatides and Woo 1987), vectorised.

    Along a ray the voxel changes exactly where it crosses a grid plane; these crossings form one
    arithmetic sequence per axis. Merging them (one sort over all rays, by ray then time) gives the
    traversal: each crossing moves the flat voxel index by +-stride of its axis, so the voxel left
    at crossing j is the entry voxel plus a cumulative sum of the earlier moves.

    Args:
        origin: (R, 3) ray origins (camera centres), m.
        ends: (R, 3) ray end points (the returns), m.
        grid: the voxel grid.

    Returns:
        (nx * ny * nz,) int64 counts.
    """
    shape = np.asarray(grid.shape)
    total = np.zeros(int(np.prod(shape)), np.int64)
    seg = ends - origin
    length = np.linalg.norm(seg, axis=1)
    ok = length > 0
    origin, seg, length = origin[ok], seg[ok], length[ok]
    d = seg / length[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d  # +-inf on axis-parallel rays
        t0 = (grid.origin - origin) * inv
        t1 = (grid.origin + shape * grid.voxel_size - origin) * inv
    t_in = np.maximum(np.nanmax(np.minimum(t0, t1), axis=1), 0.0)
    t_grid_out = np.nanmin(np.maximum(t0, t1), axis=1)
    t_end = np.minimum(t_grid_out, length)
    live = t_in < t_end
    origin, d, inv, t_in, t_end = origin[live], d[live], inv[live], t_in[live], t_end[live]
    exits = t_grid_out[live] < length[live]  # leaves the grid before its return: its last voxel is crossed too
    i_in = np.clip(np.floor((origin + d * t_in[:, None] - grid.origin) / grid.voxel_size), 0, shape - 1).astype(np.int64)
    i_end = np.clip(np.floor((origin + d * t_end[:, None] - grid.origin) / grid.voxel_size), 0, shape - 1).astype(np.int64)
    num = np.abs(i_end - i_in)  # (R, 3) plane crossings per axis
    step = np.where(d > 0, 1, -1)
    strides = np.array([shape[1] * shape[2], shape[2], 1])
    with np.errstate(invalid="ignore"):
        t_first = (grid.origin + (i_in + (step > 0)) * grid.voxel_size - origin) * inv  # first crossing per axis
    t_delta = grid.voxel_size * np.abs(inv)
    flat_in = i_in @ strides
    per_ray = num.sum(1)
    cuts = np.searchsorted(np.cumsum(per_ray), np.arange(1, per_ray.sum() // _CROSSING_CHUNK + 1) * _CROSSING_CHUNK)
    starts = np.unique(np.concatenate([[0], cuts, [len(d)]]))
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        # every (ray, axis, k): the k-th plane crossing of that ray on that axis (1-D arrays only)
        rep = num[a:b].reshape(-1)
        ray_axis = np.repeat(np.arange(len(rep)), rep)
        k = np.arange(len(ray_axis)) - np.repeat(np.cumsum(rep) - rep, rep)  # 0..n-1
        t = t_first[a:b].reshape(-1)[ray_axis] + k * t_delta[a:b].reshape(-1)[ray_axis]
        inc = (step[a:b] * strides).reshape(-1)[ray_axis]  # flat-index change at the crossing
        key = (ray_axis // 3) * (float(t_end[a:b].max()) + 1.0) + t
        inc = inc[np.argsort(key, kind="stable")]  # by ray, then along it (runs: fast)
        cnt = per_ray[a:b]
        has = cnt > 0
        ray_start = np.cumsum(cnt) - cnt
        incl = np.cumsum(inc)
        excl = incl - inc  # increments before each crossing, counted from the chunk start
        at_start = np.where(has, excl[np.minimum(ray_start, len(excl) - 1)] if len(excl) else 0, 0)
        left = np.repeat(flat_in[a:b] - at_start, cnt) + excl  # the voxel each crossing leaves
        # the last voxel of a ray that leaves the grid before its return is crossed too
        ex = np.flatnonzero(exits[a:b])
        moved = np.where(has[ex], incl[np.maximum(ray_start[ex] + cnt[ex] - 1, 0)] if len(incl) else 0, 0)
        last = flat_in[a:b][ex] + moved - at_start[ex]
        total += np.bincount(np.concatenate([left, last]), minlength=len(total))
    return total


def carve(depths: Sequence[np.ndarray], cameras: Sequence[CameraConfig], grid: VoxelGrid = DEFAULT_GRID,
          min_hits: int = 1) -> CarveResult:
    """Carve a voxel grid from depth images.

    Args:
        depths: one (H_i, W_i) z-depth image per camera, m; 0 or non-finite = no return.
        cameras: the cameras that took them (pose and intrinsics).
        grid: the voxel grid.
        min_hits: returns a voxel needs to be OCCUPIED (> 1 suppresses isolated noisy returns).

    Returns:
        The `CarveResult`.
    """
    if len(depths) != len(cameras) or not cameras:
        raise GadgetError(f"carve: need one depth image per camera and >= 1 camera, got {len(depths)} images "
                          f"for {len(cameras)} cameras")
    n = grid.shape
    ends = [backproject(depth, cam) for depth, cam in zip(depths, cameras, strict=True)]
    origins = [np.broadcast_to(np.asarray(cam.position, float), e.shape) for cam, e in zip(cameras, ends, strict=True)]
    ends, origins = np.concatenate(ends), np.concatenate(origins)
    hits, _, num_out = point_counts(ends, grid)
    free = _free_counts(origins, ends, grid).reshape(n)
    occ = hits >= max(1, min_hits)
    state = np.where(occ, OCCUPIED, np.where(free > 0, FREE, UNKNOWN)).astype(np.uint8)
    return CarveResult(state=state, hit_count=hits, free_count=free.astype(np.int32),
                       num_rays=sum(c.width * c.height for c in cameras), num_valid=len(ends),
                       num_out_of_bounds=num_out)


def carve_scene(robot: Robot, scene: Scene, rig: RigConfig = DEFAULT_RIG, grid: VoxelGrid = DEFAULT_GRID,
                key: jax.Array | None = None, min_hits: int = 1, noise: DepthNoiseConfig | None = None) -> CarveResult:
    """Render the rig's depth images of the scene (robot transparent) and carve them.

    Args:
        robot: the arm (its geoms are excluded from the rays by group).
        scene: the obstacles.
        rig: the cameras.
        grid: the voxel grid.
        key: PRNG key for the depth noise (needed if the rig is noisy or `noise` is given); same key, same result.
        min_hits: see `carve`.
        noise: a real camera's depth noise (`gadget_jax.perception.noise`) on every image, or None.
    """
    m, d = ray_model(robot, scene)
    return carve(render_rig(m, d, rig, key, noise), rig.cameras, grid, min_hits)


def carved_voxels(result: CarveResult, grid: VoxelGrid = DEFAULT_GRID, n_max: int = DEFAULT_N_MAX) -> VoxelSet:
    """The occupied voxels of a carve as the encoder's `VoxelSet`."""
    return occupancy_to_voxel_set(result.occupied, grid, n_max)


# ---------------------------------------------------------------------------------------------
# Ground truth


def visible_surface(m: mujoco.MjModel, d: mujoco.MjData, rig: RigConfig, grid: VoxelGrid,
                    surface: np.ndarray) -> np.ndarray:
    """The surface voxels that some camera sees, independently of its pixel grid.

    A voxel is seen by a camera if its centre projects inside the image and the ray from the
    optical centre towards the voxel centre first meets an obstacle inside that voxel's cube,
    within `max_range`.

    Args:
        m, d: model and data from `ray_model`.
        rig: the cameras.
        grid: the voxel grid.
        surface: (nx, ny, nz) bool surface voxels (e.g. `surface_mask(analytic_occupancy(...))`).

    Returns:
        (nx, ny, nz) bool, a subset of `surface`.
    """
    idx = true_indices(surface)
    centres = grid.centres(idx)
    seen = np.zeros(len(idx), bool)
    half = grid.voxel_size / 2 + 1e-9
    for cam in rig.cameras:
        o = np.asarray(cam.position, float)
        pc = np.einsum("kj,ji->ki", centres - o, cam.rotation)  # camera frame
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / pc[:, 2:] * cam.focal + [cam.width / 2, cam.height / 2]
        inview = (pc[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        sel = np.flatnonzero(inview & ~seen)
        if len(sel) == 0:
            continue
        dirs = centres[sel] - o
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        rng = cast_rays(m, d, o, dirs, cam.max_range)
        hit = o + dirs * rng[:, None]
        seen[sel] |= np.isfinite(rng) & np.all(np.abs(hit - centres[sel]) <= half, axis=1)
    out = np.zeros_like(surface)
    out[tuple(idx[seen].T)] = True
    return out


@dataclasses.dataclass(frozen=True)
class CarveMetrics:
    """Carving against the analytic ground truth.

    Attributes:
        num_carved: occupied voxels in the carve.
        num_visible: analytic surface voxels some camera sees (`visible_surface`).
        recovery: |carved & visible| / |visible| (1 when nothing is visible).
        false_occupancy: |carved & ~analytic occupied| / |carved| (0 when nothing is carved), strict:
            no tolerance, since a noise-free return always lies in an analytically occupied voxel.
        false_occupancy_1vox: the same against the analytic occupancy dilated by one voxel
            (26-neighbourhood): the noise-tolerant figure for noisy rigs.
    """

    num_carved: int
    num_visible: int
    recovery: float
    false_occupancy: float
    false_occupancy_1vox: float


def evaluate_carving(robot: Robot, scene: Scene, rig: RigConfig = DEFAULT_RIG, grid: VoxelGrid = DEFAULT_GRID,
                     key: jax.Array | None = None, min_hits: int = 1) -> tuple[CarveMetrics, CarveResult]:
    """Carve a scene and score it against its analytic voxelisation (see `carving_metrics`)."""
    m, d = ray_model(robot, scene)
    occupied = analytic_occupancy(scene, grid)
    visible = visible_surface(m, d, rig, grid, surface_mask(occupied))
    result = carve(render_rig(m, d, rig, key), rig.cameras, grid, min_hits)
    return carving_metrics(result.occupied, occupied, visible), result


def dilate(occ: np.ndarray, steps: int = 1) -> np.ndarray:
    """`occ` grown by `steps` voxels (26-neighbourhood each step)."""
    out = np.asarray(occ, bool)
    for _ in range(steps):
        p = np.pad(out, 1)
        grown = np.zeros_like(out)
        for dx in range(3):
            for dy in range(3):
                for dz in range(3):
                    grown |= p[dx: dx + out.shape[0], dy: dy + out.shape[1], dz: dz + out.shape[2]]
        out = grown
    return out


def carving_metrics(carved: np.ndarray, occupied: np.ndarray, visible: np.ndarray) -> CarveMetrics:
    """Recovery and false occupancy of a carve.

    Args:
        carved: (nx, ny, nz) bool carved occupancy.
        occupied: (nx, ny, nz) bool analytic occupancy.
        visible: (nx, ny, nz) bool visible analytic surface voxels.
    """
    nc, nv = int(carved.sum()), int(visible.sum())
    return CarveMetrics(
        num_carved=nc, num_visible=nv,
        recovery=float((carved & visible).sum() / nv) if nv else 1.0,
        false_occupancy=float((carved & ~occupied).sum() / nc) if nc else 0.0,
        false_occupancy_1vox=float((carved & ~dilate(occupied)).sum() / nc) if nc else 0.0,
    )
