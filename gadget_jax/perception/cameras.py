"""Simulated depth cameras: pinhole intrinsics, look-at poses, a default rig, and depth images ray
cast by MuJoCo (`mujoco.mj_multiRay`, CPU, no OpenGL) against the scene's obstacle geoms only.

Conventions: camera frame = OpenCV (x right, y down, z forward). A depth image (H, W) float32 holds
the z-depth along the optical axis in metres, as RGB-D drivers report it; 0 marks an invalid pixel
(no return, beyond `max_range`, or dropped). Pixel (v, u) looks through its centre (u + 0.5, v + 0.5).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import mujoco
import numpy as np

from gadget_jax.errors import GadgetError
from gadget_jax.perception.noise import DepthNoiseConfig, median_depth, noisy_depth
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.mjcf import scene_model
from gadget_jax.scene.primitives import OBSTACLE_GROUP, Scene

WORKSPACE_CENTRE = (0.0, 0.0, 0.35)  # m: where the default rig looks
# the noise model, jitted once per image size (eager, its ops compile one by one: ~7 s for the first image)
_NOISY_DEPTH = jax.jit(noisy_depth, static_argnames=("cfg",))


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """One depth camera.

    Attributes:
        position: (3,) optical centre in the base frame, m.
        target: (3,) point the optical axis passes through, m.
        up: (3,) world direction that appears up in the image (any vector not along the axis;
            if it is along the axis, world x is used).
        width, height: image size, pixels.
        fov_y: vertical field of view, degrees (square pixels, so fov_x follows from the aspect).
        max_range: returns farther than this (m, along the ray) are invalid.
        noise_std_per_m: Gaussian range noise, std = noise_std_per_m * range (0: exact).
        dropout: probability that a pixel returns nothing (0: none).
        name: label for plots and logs.
    """

    position: tuple[float, float, float]
    target: tuple[float, float, float] = WORKSPACE_CENTRE
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    width: int = 320
    height: int = 240
    fov_y: float = 60.0
    max_range: float = 4.0
    noise_std_per_m: float = 0.0
    dropout: float = 0.0
    name: str = "camera"

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise GadgetError(f"camera {self.name}: width and height must be >= 1, got {self.width}x{self.height}")
        if not 0.0 < self.fov_y < 180.0:
            raise GadgetError(f"camera {self.name}: fov_y must be in (0, 180) degrees, got {self.fov_y}")
        if not self.max_range > 0:
            raise GadgetError(f"camera {self.name}: max_range must be > 0, got {self.max_range}")
        if self.noise_std_per_m < 0 or not 0.0 <= self.dropout < 1.0:
            raise GadgetError(f"camera {self.name}: need noise_std_per_m >= 0 and dropout in [0, 1), "
                              f"got {self.noise_std_per_m}, {self.dropout}")
        if np.linalg.norm(np.subtract(self.target, self.position)) < 1e-9:
            raise GadgetError(f"camera {self.name}: target must differ from position")

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) world-from-camera rotation; columns are the camera x (right), y (down), z (forward)."""
        return look_at(np.asarray(self.position, float), np.asarray(self.target, float), np.asarray(self.up, float))

    @property
    def focal(self) -> float:
        """Focal length in pixels (fx = fy)."""
        return 0.5 * self.height / math.tan(math.radians(self.fov_y) / 2)

    @property
    def intrinsics(self) -> np.ndarray:
        """(3, 3) pinhole matrix K (pixel coordinates, origin at the top-left corner)."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])


def look_at(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) world-from-camera rotation (OpenCV axes) for a camera at position looking at target."""
    f = target - position
    f = f / np.linalg.norm(f)
    r = np.cross(f, up)
    if np.linalg.norm(r) < 1e-6:  # up along the optical axis: fall back to world x, then y
        r = np.cross(f, [1.0, 0.0, 0.0])
        if np.linalg.norm(r) < 1e-6:
            r = np.cross(f, [0.0, 1.0, 0.0])
    r = r / np.linalg.norm(r)
    return np.stack([r, np.cross(f, r), f], axis=1)


@dataclasses.dataclass(frozen=True)
class RigConfig:
    """A set of depth cameras; the default is `ring_rig()`."""

    cameras: tuple[CameraConfig, ...] = dataclasses.field(default_factory=lambda: ring_rig().cameras)

    def __post_init__(self):
        if not self.cameras:
            raise GadgetError("RigConfig: needs at least one camera")


def ring_rig(num_ring: int = 8, radius: float = 2.0, height: float = 1.4, overhead: float = 2.6,
             target: tuple[float, float, float] = WORKSPACE_CENTRE, width: int = 320, image_height: int = 240,
             fov_y: float = 60.0, noise_std_per_m: float = 0.0, dropout: float = 0.0) -> RigConfig:
    """A ring of cameras around the base plus one overhead, all looking at `target`.

    The default ring (8 cameras, 2 m out, 1.4 m up, 60 deg vertical fov, 320 x 240) sees the whole
    reach of the arm (|x|, |y| <= 1 m, 0 <= z <= 1.3 m) from several sides; the overhead camera
    (2.6 m up) sees tops and bin interiors. A pixel spans 1.0 cm at 2 m and 1.4 cm at 3 m (the far
    side of the workspace), under half a 3 cm voxel. Recovery of the visible surface voxels
    (`gadget_jax.perception.carving_metrics`) over seeds 0-29 of each family: worst scene 98.9 %
    (spheres), 97.4 % (bin), 98.6 % (shelf) at 320 x 240; at 240 x 180 the worst bin scene falls to
    94.7 % (thin walls seen edge-on by a single camera), at 160 x 120 shelves fall to ~94.6 %.

    Args:
        num_ring: cameras on the ring (0 for the overhead camera only).
        radius, height: ring radius and camera height, m.
        overhead: height of the overhead camera above `target`'s xy, m (<= 0: no overhead camera).
        target: (3,) look-at point, m.
        width, image_height: image size, pixels.
        fov_y: vertical field of view, degrees.
        noise_std_per_m, dropout: noise model of every camera (see `CameraConfig`).
    """
    common = dict(target=target, width=width, height=image_height, fov_y=fov_y,
                  noise_std_per_m=noise_std_per_m, dropout=dropout)
    cams = [CameraConfig(position=(radius * math.cos(a), radius * math.sin(a), height), name=f"ring{i}", **common)
            for i, a in enumerate(2 * math.pi * np.arange(num_ring) / max(num_ring, 1))]
    if overhead > 0:
        cams.append(CameraConfig(position=(target[0], target[1], overhead), up=(1.0, 0.0, 0.0), name="overhead", **common))
    return RigConfig(cameras=tuple(cams))


DEFAULT_RIG = ring_rig()


def pixel_rays(cam: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions of every pixel in the base frame, row-major (`rays` of the camera's intrinsics).

    Returns:
        dirs (H * W, 3) unit vectors, and z_per_range (H * W,): depth / range along each ray.
    """
    return rays(cam.intrinsics, cam.rotation, cam.height, cam.width)


def rays(intrinsics: np.ndarray, rotation: np.ndarray, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions (H * W, 3) in the base frame of a pinhole camera (intrinsics K, base-from-camera
    rotation, OpenCV frame), through the pixel centres, row-major, and z_per_range (H * W,)."""
    uu, vv = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)  # (H, W)
    k = intrinsics
    xc = np.stack([(uu - k[0, 2]) / k[0, 0], (vv - k[1, 2]) / k[1, 1], np.ones_like(uu)], -1).reshape(-1, 3)
    norm = np.sqrt(np.einsum("kj,kj->k", xc, xc))
    # einsum, not BLAS: a (K, 3) x (3, 3) product is several times faster without BLAS threads
    return np.einsum("kj,ij->ki", xc / norm[:, None], rotation), 1.0 / norm


def has_return(depth: np.ndarray) -> np.ndarray:
    """Which pixels of a z-depth image (or a stack of them) have a return: finite depth > 0 (0 or NaN: none)."""
    z = np.asarray(depth, np.float64)
    return np.isfinite(z) & (z > 0)


def ray_points(depth: np.ndarray, origin, dirs: np.ndarray, z_per_range: np.ndarray) -> np.ndarray:
    """The points (M, 3) of the pixels with a return (`has_return`) along their `rays` from `origin`."""
    z = np.asarray(depth, np.float64).reshape(-1)
    ok = has_return(z)
    return np.asarray(origin, float) + dirs[ok] * (z[ok] / z_per_range[ok])[:, None]


def ray_model(robot: Robot, scene: Scene) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """The robot + scene MuJoCo model (via `scene_model`) and data with poses computed, for ray casting."""
    m = scene_model(robot, scene)
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    return m, d


def cast_rays(m: mujoco.MjModel, d: mujoco.MjData, origin: np.ndarray, dirs: np.ndarray,
              max_range: float) -> np.ndarray:
    """Range (m) to the first obstacle geom along each ray from origin, NaN where nothing is hit
    within max_range. Only geom group `OBSTACLE_GROUP` is seen: the robot is transparent.

    Args:
        m, d: model and data from `ray_model`.
        origin: (3,) ray origin, m.
        dirs: (R, 3) unit directions.
        max_range: cutoff, m.
    """
    dirs = np.ascontiguousarray(dirs, np.float64)
    nray = len(dirs)
    geomid = np.zeros(nray, np.int32)
    dist = np.zeros(nray, np.float64)
    if nray == 0:
        return dist
    groups = np.zeros(mujoco.mjNGROUP, np.uint8)
    groups[OBSTACLE_GROUP] = 1
    # obstacles live on static bodies (children of the world), so flg_static must be on
    mujoco.mj_multiRay(m, d, np.asarray(origin, np.float64), dirs.reshape(-1), groups, 1, -1, geomid, dist, None,
                       nray, float(max_range))
    return np.where((geomid >= 0) & (dist >= 0) & (dist <= max_range), dist, np.nan)


def render_depth(m: mujoco.MjModel, d: mujoco.MjData, cam: CameraConfig, key: jax.Array | None = None,
                 noise: DepthNoiseConfig | None = None, frames: int = 1) -> np.ndarray:
    """A simulated depth image of the scene's obstacles.

    Noise (if the camera has any): range r -> r (1 + noise_std_per_m * eps), eps ~ N(0, 1), which
    keeps the point on its pixel ray; then each pixel is dropped with probability `dropout`. With `noise`,
    the image is then passed through a real camera's model (`gadget_jax.perception.noise.noisy_depth`:
    range-dependent axial noise, dropped pixels, edge artefacts) with `fold_in(key, 1)`.

    Args:
        m, d: model and data from `ray_model`.
        cam: the camera.
        key: JAX PRNG key for the noise; required if the camera is noisy or `noise` is given (same key, same image).
        noise: the depth noise model, or None (default: the clean image).
        frames: with `noise`, the camera streams this many frames of the static scene (independent noise: one
            (frames, H, W) draw with `fold_in(key, 1)`) and the image is their per-pixel median
            (`noise.median_depth`); 1 (default): the single noisy frame, as before.

    Returns:
        (H, W) float32 z-depth, m; 0 where invalid.

    Raises:
        GadgetError: a noisy camera or `noise`, and no key.
    """
    dirs, z_per_range = pixel_rays(cam)
    rng = cast_rays(m, d, np.asarray(cam.position, float), dirs, cam.max_range)
    noisy = cam.noise_std_per_m > 0 or cam.dropout > 0
    if noisy:
        if key is None:
            raise GadgetError(f"camera {cam.name}: has a noise model, so render_depth needs a key")
        k_noise, k_drop = jax.random.split(key)
        eps = np.asarray(jax.random.normal(k_noise, rng.shape), np.float64)
        rng = rng * (1.0 + cam.noise_std_per_m * eps)
        drop = np.asarray(jax.random.bernoulli(k_drop, cam.dropout, rng.shape))
        rng = np.where(drop | (rng > cam.max_range) | (rng <= 0), np.nan, rng)
    depth = np.nan_to_num(rng * z_per_range, nan=0.0).reshape(cam.height, cam.width).astype(np.float32)
    if noise is not None:
        if key is None:
            raise GadgetError(f"camera {cam.name}: render_depth with a depth noise model needs a key")
        if not (isinstance(frames, int) and not isinstance(frames, bool) and frames >= 1):
            raise GadgetError(f"render_depth: frames must be an int >= 1, got {frames!r}")
        if frames == 1:
            depth = np.asarray(_NOISY_DEPTH(depth, jax.random.fold_in(key, 1), cfg=noise), np.float32)
        else:
            stack = np.broadcast_to(depth, (frames, *depth.shape))
            depth = median_depth(np.asarray(_NOISY_DEPTH(stack, jax.random.fold_in(key, 1), cfg=noise)))
    return depth


def render_rig(m: mujoco.MjModel, d: mujoco.MjData, rig: RigConfig, key: jax.Array | None = None,
               noise: DepthNoiseConfig | None = None, frames: int = 1) -> tuple[np.ndarray, ...]:
    """Depth images (H_i, W_i) of every camera of the rig (`render_depth`, `frames` a camera); camera i uses
    `fold_in(key, i)`."""
    return tuple(render_depth(m, d, cam, None if key is None else jax.random.fold_in(key, i), noise, frames)
                 for i, cam in enumerate(rig.cameras))


def backproject(depth: np.ndarray, cam: CameraConfig) -> np.ndarray:
    """The base-frame points (M, 3) of the valid pixels of a depth image (finite and > 0).

    Args:
        depth: (H, W) z-depth, m.
        cam: the camera that took it.
    """
    depth = np.asarray(depth, np.float64)
    if depth.shape != (cam.height, cam.width):
        raise GadgetError(f"camera {cam.name}: depth image must be {(cam.height, cam.width)}, got {depth.shape}")
    return ray_points(depth, cam.position, *pixel_rays(cam))
