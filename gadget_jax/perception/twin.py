"""Scan -> digital twin: an end-effector depth camera posed by the arm's FK, carving, and merged boxes.

* `ee_camera`: a depth camera rigidly mounted at the TCP site, optical axis along the TCP z axis
  (the approach direction), image x along TCP x and image y along TCP y, so the camera frame (OpenCV
  axes) IS the TCP frame; its pose comes from `fk_tcp` at the arm's configuration.
* `scan_configurations`: arm configurations for a scan: camera viewpoints on a cap above and in front
  of a look-at point, each reached by mink IK (`solve_ik`) for the TCP pose that looks at the point,
  kept if the solution is valid (limits, collision-free: the scan poses stand in for a workcell's taught
  scan poses). The cameras used afterwards are `ee_camera` at the solved q (what FK says), not the
  requested poses.
* `scan`: one depth image per configuration (MuJoCo ray casting against the obstacles only,
  `gadget_jax.perception.cameras`), carved into the voxel grid (`gadget_jax.perception.carve`).
* `close_scan`: the end-effector camera's close look at a few points (a goal's TCP, a start's): `viewpoints` around
  each (`CLOSE_VIEWS`), `scan_configurations`, `scan`; what `perception.occupancy.fuse_close_scan` merges into a
  rig's twin.
* `merge_boxes` / `twin_scene`: the occupied voxels merged greedily into axis-aligned boxes (grow a
  run along one axis, then the run into a rectangle along a second, then the rectangle along the third,
  over voxels not yet covered; the axis order with the fewest boxes is kept): a set of boxes whose union is exactly the union of the occupied voxel cubes, as a `Scene`
  of `Box` obstacles, i.e. MuJoCo box geoms in `scene_model` / `execute.execution_model`.
"""

from __future__ import annotations

import itertools
import math

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.errors import GadgetError, SceneError
from gadget_jax.perception.cameras import CameraConfig, look_at, ray_model, render_depth
from gadget_jax.perception.carving import CarveResult, carve
from gadget_jax.perception.noise import DepthNoiseConfig
from gadget_jax.perception.voxels import DEFAULT_GRID, VoxelGrid
from gadget_jax.robot.arm import Robot, fk_tcp
from gadget_jax.scene.primitives import MAX_OBSTACLES, Box, Scene

EE_CAMERA = dict(width=160, height=120, fov_y=58.0, max_range=2.0)  # a wrist RGB-D camera's depth stream, binned
CLOSE_VIEWS = {"distance": 0.45, "num": 5}  # `close_scan`'s `viewpoints`: one above each point, five on a cap


def tcp_pose(robot: Robot, q) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), rotation (3, 3)) of the TCP site at q, from the serial-chain FK."""
    p, r = fk_tcp(robot, jnp.asarray(q, jnp.float32))  # eager: a handful of host-side calls per scan
    return np.asarray(p, np.float64), np.asarray(r, np.float64)


def ee_camera(robot: Robot, q, name: str = "ee", width: int = EE_CAMERA["width"], height: int = EE_CAMERA["height"],
              fov_y: float = EE_CAMERA["fov_y"], max_range: float = EE_CAMERA["max_range"]) -> CameraConfig:
    """The end-effector camera at configuration q (module docstring): centre at the TCP, axes = TCP axes."""
    p, r = tcp_pose(robot, q)
    return CameraConfig(position=tuple(p), target=tuple(p + 0.5 * r[:, 2]), up=tuple(-r[:, 1]), width=width,
                        height=height, fov_y=fov_y, max_range=max_range, name=name)


def viewpoints(centre, distance: float = 0.55, num: int = 6, elevation_deg: float = 55.0,
               spread_deg: float = 70.0) -> list[np.ndarray]:
    """Camera positions on a cap around `centre`: `num` azimuths spread over +-spread_deg about the
    direction from the centre back towards the robot base, at the given elevation and distance, plus
    one straight above."""
    c = np.asarray(centre, float)
    back = math.atan2(-c[1], -c[0])  # azimuth pointing from the centre to the base
    el = math.radians(elevation_deg)
    out = [c + np.array([0.0, 0.0, distance])]
    for a in np.linspace(-math.radians(spread_deg), math.radians(spread_deg), num):
        az = back + a
        out.append(c + distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]))
    return out


def scan_configurations(robot: Robot, centre, is_valid, seeds: list[np.ndarray], positions=None) -> list[np.ndarray]:
    """Valid arm configurations whose TCP camera looks at `centre` from the `viewpoints` (module docstring).

    Args:
        robot: the arm.
        centre: (3,) look-at point, m.
        is_valid: q (dof,) -> bool (limits and collisions).
        seeds: IK seeds tried in order for each viewpoint.
        positions: camera positions (default `viewpoints(centre)`).

    Returns:
        The solved configurations (one per reachable viewpoint).
    """
    from gadget_jax.robot.ik import solve_ik

    out = []
    for pos in viewpoints(centre) if positions is None else positions:
        rot = look_at(np.asarray(pos, float), np.asarray(centre, float), np.array([0.0, 0.0, 1.0]))
        for seed in seeds:
            q = solve_ik(robot, pos, rot, seed)
            if q is not None and is_valid(q):
                out.append(np.asarray(q, np.float64))
                break
    return out


def scan(robot: Robot, scene, qs: list[np.ndarray], grid: VoxelGrid = DEFAULT_GRID,
         key: jax.Array | None = None, noise: DepthNoiseConfig | None = None,
         ) -> tuple[CarveResult, list[CameraConfig], list[np.ndarray]]:
    """Depth images of the scene from the end-effector camera at each configuration, carved.

    Args:
        robot, scene, qs: the arm, the obstacles and the scan configurations.
        grid: the voxel grid.
        key: PRNG key of the depth noise (camera i uses `fold_in(key, i)`); needed with `noise`.
        noise: a real camera's depth noise (`gadget_jax.perception.noise`), or None: the clean images.

    Returns:
        (the carve, the cameras (posed by FK), the depth images (H, W) m).
    """
    if not qs:
        raise GadgetError("scan: no configurations")
    m, d = ray_model(robot, scene)
    cams = [ee_camera(robot, q, name=f"ee{i}") for i, q in enumerate(qs)]
    depths = [render_depth(m, d, c, None if key is None else jax.random.fold_in(key, i), noise)
              for i, c in enumerate(cams)]
    return carve(depths, cams, grid), cams, depths


def close_scan(robot: Robot, scene, centres, is_valid, seeds: list[np.ndarray], grid: VoxelGrid = DEFAULT_GRID,
               key: jax.Array | None = None, noise: DepthNoiseConfig | None = None) -> tuple[CarveResult | None, int]:
    """The end-effector camera's close look at each of `centres` (module docstring): (the carve of its images, or
    None if no viewpoint is reachable by a valid configuration; the number of configurations imaged).

    Args:
        robot, scene: the arm and the obstacles the camera images.
        centres: look-at points (3,), m (e.g. the goal's TCP).
        is_valid, seeds: as `scan_configurations` (a workcell's taught scan poses are valid by construction).
        grid, key, noise: as `scan`.
    """
    qs = []
    for centre in centres:
        qs += scan_configurations(robot, centre, is_valid, seeds, viewpoints(centre, **CLOSE_VIEWS))
    if not qs:
        return None, 0
    return scan(robot, scene, qs, grid, key, noise)[0], len(qs)


def _merge_in_order(occ: np.ndarray) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """Greedy merge growing along axis 0, then 1, then 2 (see `merge_boxes`)."""
    free = occ.copy()  # occupied and not yet covered
    boxes = []
    for i, j, k in np.argwhere(occ):
        if not free[i, j, k]:
            continue
        i1 = i + 1
        while i1 < occ.shape[0] and free[i1, j, k]:
            i1 += 1
        j1 = j + 1
        while j1 < occ.shape[1] and free[i:i1, j1, k].all():
            j1 += 1
        k1 = k + 1
        while k1 < occ.shape[2] and free[i:i1, j:j1, k1].all():
            k1 += 1
        free[i:i1, j:j1, k:k1] = False
        boxes.append(((int(i), int(j), int(k)), (int(i1), int(j1), int(k1))))
    return boxes


def merge_boxes(occupied: np.ndarray) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """Greedy merge of occupied voxels into axis-aligned boxes of voxels (module docstring), in each of the
    6 axis orders; the order giving the fewest boxes wins (yawed walls voxelise into staircases whose
    box count depends on it: 231 to 390 boxes for the carved shelf of seed 0).

    Args:
        occupied: (nx, ny, nz) bool.

    Returns:
        [(lo, hi)] integer voxel index ranges, hi exclusive; disjoint, union = the occupied voxels.
    """
    occ = np.asarray(occupied, bool)
    best = None
    for perm in itertools.permutations(range(3)):
        found = _merge_in_order(np.ascontiguousarray(np.transpose(occ, perm)))
        if best is None or len(found) < len(best):
            inv = np.argsort(perm)  # axis a of the original is axis inv[a] of the transposed grid
            best = [(tuple(int(lo[inv[a]]) for a in range(3)), tuple(int(hi[inv[a]]) for a in range(3)))
                    for lo, hi in found]
    return best


def twin_scene(occupied: np.ndarray, grid: VoxelGrid = DEFAULT_GRID, prefix: str = "twin") -> Scene:
    """The digital twin: the merged boxes of the occupied voxels as a `Scene` of `Box` obstacles.

    Raises:
        SceneError: more boxes than a scene holds (`MAX_OBSTACLES`).
    """
    boxes = merge_boxes(occupied)
    if len(boxes) > MAX_OBSTACLES:
        raise SceneError(f"twin_scene: {len(boxes)} merged boxes exceed the scene limit of {MAX_OBSTACLES}")
    s = grid.voxel_size
    obs = []
    for n, (lo, hi) in enumerate(boxes):
        lo_m = grid.origin + np.asarray(lo) * s
        hi_m = grid.origin + np.asarray(hi) * s
        obs.append(Box(position=tuple(float(v) for v in (lo_m + hi_m) / 2), quaternion=(1.0, 0.0, 0.0, 0.0),
                       half_extents=tuple(float(v) for v in (hi_m - lo_m) / 2), name=f"{prefix}{n}"))
    return Scene(tuple(obs))


def inside_boxes(points: np.ndarray, scene: Scene, tol: float = 1e-9) -> np.ndarray:
    """(M,) bool: each point lies in (or on) some axis-aligned box of the scene (a twin)."""
    p = np.asarray(points, float).reshape(-1, 3)
    inside = np.zeros(len(p), bool)
    for o in scene.obstacles:
        if not isinstance(o, Box) or o.quaternion != (1.0, 0.0, 0.0, 0.0):
            raise SceneError("inside_boxes: expects a twin of axis-aligned boxes")
        c, h = np.asarray(o.position), np.asarray(o.half_extents)
        inside |= np.all(np.abs(p - c) <= h + tol, axis=1)
    return inside
