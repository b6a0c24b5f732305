"""Sensed geometry as `plan` input: a point cloud (`PointCloud`) or depth images with their intrinsics and poses
(`DepthImages`), turned into the occupied voxels of the grid by `sensed_voxels` (host-side numpy, once a query).

Both go through one voxeliser, `gadget_jax.perception.voxels.voxels_from_points` (a voxel is occupied iff it holds
>= `min_points` points; its unit check refuses a cloud mostly outside the grid, e.g. in millimetres): a depth image
is back-projected first, exactly as the carving path does (`carving.carve` on a rig's images and `sensed_voxels`
on the same images give the same occupied voxels, tested). Free space is not carved: the planner takes the
occupied voxels only.

What the `VoxelSet` keeps: with `n_max=None` (what `plan` uses) every occupied voxel, in Morton order, padded to a
power of two (`capacity`, so that similar scenes share compiled checkers). `plan` checks, recovers and certifies
against all of them, and gives the encoder its `num_points` of them (`encoder_voxels`: the deterministic Morton
subsample of `to_voxel_set`, as for a Scene), so a thin wall the encoder's subsample thins out stays whole for
the checks. An int `n_max` subsamples as `voxels_from_points` does.

A grasp target: a `PointCloud`'s ``target`` marks its points, a `DepthImages`' ``target`` its pixels (an instance
mask per image). An occupied voxel is the target's iff the other points alone would not occupy it, so a voxel the
target shares with its support stays an obstacle for every body; ``allowed_contacts`` = (gripper body, "target")
pairs (`planning.problems.grasp_contacts(robot, TARGET)`) let those bodies touch the target's voxels only.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gadget_jax.errors import SceneError
from gadget_jax.perception.cameras import RigConfig, has_return, ray_points, rays
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    MAX_OUT_OF_BOUNDS,
    VoxelGrid,
    VoxelSet,
    occupancy_to_voxel_set,
    target_mask,
    voxels_from_points,
)

MIN_CAPACITY = 64  # the smallest padded size of an all-voxels set (`capacity`)


@dataclasses.dataclass(frozen=True, eq=False)
class PointCloud:
    """A point cloud in the robot base frame (e.g. a fused RGB-D cloud, already transformed).

    Attributes:
        points: (N, 3) float64 points, m, base frame; every row finite (drop a sensor's NaN rows first:
            `points[np.isfinite(points).all(axis=1)]`).
        min_points: points a voxel needs to count as occupied (> 1 rejects isolated outliers).
        target: None, or (N,) bool: the points of a grasp target (e.g. an instance mask). Their voxels become the
            `VoxelSet`'s target (`voxels_from_points`), which the robot bodies ``allowed_contacts`` pairs with
            `voxels.TARGET` may touch.

    Raises:
        SceneError: points not (N, 3), not numeric, or not finite; min_points < 1; a target not (N,) bool.
    """

    points: np.ndarray
    min_points: int = 1
    target: np.ndarray | None = None

    def __post_init__(self):
        p = _float_array(self.points, "PointCloud: points")
        if p.size == 0:
            p = p.reshape(0, 3)
        if p.ndim != 2 or p.shape[1] != 3:
            raise SceneError(f"PointCloud: points must have shape (N, 3) (x, y, z in m, base frame), got {p.shape}")
        bad = int(np.sum(~np.all(np.isfinite(p), axis=1)))
        if bad:
            raise SceneError(f"PointCloud: {bad} of {len(p)} points are not finite (NaN or inf); drop them first "
                             f"(points[np.isfinite(points).all(axis=1)])")
        _check_min_points(self.min_points, "PointCloud")
        object.__setattr__(self, "points", p)
        if self.target is not None:
            object.__setattr__(self, "target", target_mask(self.target, (len(p),), "PointCloud: target"))


@dataclasses.dataclass(frozen=True, eq=False)
class DepthImages:
    """K depth images with the pinhole intrinsics and base-frame poses of the cameras that took them.

    Conventions as `gadget_jax.perception.cameras`: camera frame OpenCV (x right, y down, z forward); a pixel
    (v, u) looks through its centre (u + 0.5, v + 0.5); depth is the z-depth along the optical axis, m, and 0
    or NaN marks a pixel without a return.

    Attributes:
        depths: (K, H, W) float64 z-depths, m.
        intrinsics: (K, 3, 3) pinhole matrices [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], pixels.
        poses: (K, 4, 4) base-from-camera transforms (rotation columns = the camera axes in the base frame), m.
        min_points: returns a voxel needs to count as occupied (> 1 suppresses isolated noisy returns).
        target: None, or (K, H, W) bool: the pixels that see a grasp target (an instance mask per image); their
            returns are the target's points (`PointCloud.target`).

    Raises:
        SceneError: shapes that do not match, non-finite intrinsics or poses, negative depths, a pose whose
            rotation is not orthonormal, focal lengths <= 0.
    """

    depths: np.ndarray
    intrinsics: np.ndarray
    poses: np.ndarray
    min_points: int = 1
    target: np.ndarray | None = None

    def __post_init__(self):
        d = _float_array(self.depths, "DepthImages: depths")
        k = _float_array(self.intrinsics, "DepthImages: intrinsics")
        t = _float_array(self.poses, "DepthImages: poses")
        if d.ndim == 2 and k.ndim == 2 and t.ndim == 2:  # one image
            d, k, t = d[None], k[None], t[None]
        if d.ndim != 3 or d.shape[0] < 1 or k.shape != (d.shape[0], 3, 3) or t.shape != (d.shape[0], 4, 4):
            raise SceneError(f"DepthImages: need depths (K, H, W), intrinsics (K, 3, 3) and poses (K, 4, 4) with one "
                             f"K >= 1, got {d.shape}, {k.shape}, {t.shape}")
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(t))):
            raise SceneError("DepthImages: intrinsics and poses must be finite")
        if np.any(d < 0):  # NaN compares False: a NaN pixel is "no return"
            raise SceneError(f"DepthImages: {int(np.sum(d < 0))} depths are negative (0 or NaN mark no return)")
        if np.any(k[:, 0, 0] <= 0) or np.any(k[:, 1, 1] <= 0):
            raise SceneError(f"DepthImages: focal lengths fx, fy must be > 0 pixels, got {k[:, 0, 0]}, {k[:, 1, 1]}")
        rot = t[:, :3, :3]
        err = np.abs(np.einsum("kji,kjl->kil", rot, rot) - np.eye(3)).max(axis=(1, 2))
        if np.any(err > 1e-4) or np.any(np.linalg.det(rot) < 0):
            raise SceneError(f"DepthImages: the pose rotations must be proper rotations (R^T R = I, det 1); worst "
                             f"|R^T R - I| = {float(err.max()):.2e}")
        _check_min_points(self.min_points, "DepthImages")
        for name, value in (("depths", d), ("intrinsics", k), ("poses", t)):
            object.__setattr__(self, name, value)
        if self.target is not None:
            m = np.asarray(self.target)
            object.__setattr__(self, "target", target_mask(m[None] if m.ndim == 2 else m, d.shape,
                                                          "DepthImages: target"))

    @staticmethod
    def from_rig(depths, rig: RigConfig, min_points: int = 1, target=None) -> DepthImages:
        """The images of a simulated rig (`cameras.render_rig`), with its cameras' intrinsics and poses (and
        `target`, (K, H, W) bool, as the class's)."""
        cams = rig.cameras
        poses = np.tile(np.eye(4), (len(cams), 1, 1))
        for i, cam in enumerate(cams):
            poses[i, :3, :3], poses[i, :3, 3] = cam.rotation, cam.position
        if len({(c.height, c.width) for c in cams}) != 1:
            raise SceneError("DepthImages.from_rig: the rig's cameras must share one image size")
        return DepthImages(depths=np.stack([np.asarray(x, np.float64) for x in depths]),
                           intrinsics=np.stack([c.intrinsics for c in cams]), poses=poses, min_points=min_points,
                           target=target)

    def points(self) -> np.ndarray:
        """The base-frame points (M, 3) of every pixel with a return (finite depth > 0), image by image.

        `cameras.rays` and `cameras.ray_points`, as `cameras.backproject`, so a rig's images give the points the
        carving path counts, bit for bit.
        """
        return np.concatenate([ray_points(depth, pose[:3, 3], *rays(k, pose[:3, :3], *depth.shape))
                               for depth, k, pose in zip(self.depths, self.intrinsics, self.poses, strict=True)])

    def target_points(self) -> np.ndarray | None:
        """(M,) bool: which rows of `points()` come from target pixels (None: no target)."""
        if self.target is None:
            return None
        return self.target[has_return(self.depths)]  # row-major, image by image, as points()


SensedGeometry = PointCloud | DepthImages


def capacity(k: int) -> int:
    """The padded size of an all-voxels set of k voxels: the next power of two, at least `MIN_CAPACITY`."""
    return max(MIN_CAPACITY, 1 << max(0, int(k) - 1).bit_length())


def sensed_voxels(sensed: SensedGeometry, grid: VoxelGrid = DEFAULT_GRID, n_max: int | None = None,
                  max_out_of_bounds: float = MAX_OUT_OF_BOUNDS) -> VoxelSet:
    """The occupied voxels of a point cloud or of depth images (`voxels_from_points`, >= `min_points` each).

    Args:
        sensed: a `PointCloud` or `DepthImages`.
        grid: the voxel grid (the model's: `DEFAULT_GRID`, 3 cm, unless it was trained on another).
        n_max: None = every occupied voxel, padded to `capacity`; an int = that capacity, Morton-subsampled
            beyond it (`to_voxel_set`).
        max_out_of_bounds: see `voxels_from_points` (the check that catches millimetres or another frame).

    Raises:
        SceneError: not sensed geometry, or a cloud mostly outside the grid (the message says why).
    """
    if not isinstance(sensed, PointCloud | DepthImages):
        raise SceneError(f"sensed_voxels: expected a PointCloud or DepthImages, got {type(sensed).__name__}")
    cloud = isinstance(sensed, PointCloud)
    points, target = (sensed.points, sensed.target) if cloud else (sensed.points(), sensed.target_points())
    if n_max is not None:
        return voxels_from_points(points, grid, n_max, min_points=sensed.min_points,
                                  max_out_of_bounds=max_out_of_bounds, target=target)[0]
    full, stats = voxels_from_points(points, grid, int(np.prod(grid.shape)), min_points=sensed.min_points,
                                     max_out_of_bounds=max_out_of_bounds, target=target)
    n = min(capacity(stats.num_voxels), len(full.mask))  # the valid rows lead, in Morton order: cut the padding
    return VoxelSet(points=full.points[:n], mask=full.mask[:n], voxel_size=full.voxel_size,
                    target=None if full.target is None else full.target[:n])


def encoder_voxels(voxels: VoxelSet, grid: VoxelGrid, n_max: int) -> VoxelSet:
    """A set of voxels of `grid` as the encoder's `n_max` (`occupancy_to_voxel_set`: all if they fit, else the
    Morton subsample of the grid's lattice, as `scene_voxels` gives a Scene's), its target kept (the samples are
    screened on these voxels)."""
    mask = np.asarray(voxels.mask)
    pts = np.asarray(voxels.points, np.float64)[mask]
    idx, inside = grid.index(pts)
    if not np.all(inside):
        raise SceneError(f"encoder_voxels: {int(np.sum(~inside))} voxels lie outside the grid")
    occ = grid.empty()
    occ[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    target = None
    if voxels.target is not None:
        target = grid.empty()
        t = idx[np.asarray(voxels.target)[mask]]
        target[t[:, 0], t[:, 1], t[:, 2]] = True
    return occupancy_to_voxel_set(occ, grid, n_max, target)


def _float_array(x, what: str) -> np.ndarray:
    try:
        return np.array(x, np.float64)
    except (TypeError, ValueError) as e:
        raise SceneError(f"{what}: not a numeric array ({e})") from e


def _check_min_points(n, what: str) -> None:
    if not (isinstance(n, int | np.integer) and not isinstance(n, bool) and n >= 1):
        raise SceneError(f"{what}: min_points must be an int >= 1, got {n!r}")


__all__ = ["MIN_CAPACITY", "DepthImages", "PointCloud", "SensedGeometry", "capacity", "encoder_voxels",
           "sensed_voxels"]
