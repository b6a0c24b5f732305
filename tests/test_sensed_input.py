"""Sensed geometry as `plan` input (`gadget_jax.perception.sensed`): a rig's depth images give exactly the carving
path's occupied voxels, a point cloud sampled on a scene's surfaces gives voxels of its analytic occupancy that
cover its surface, `plan` on a point cloud checks every occupied voxel and gives the encoder its N (and returns a
path free of the true scene), and malformed input (shape, NaN, millimetres) raises typed errors."""

from __future__ import annotations

import numpy as np
import pytest

import gadget_jax as gj
from gadget_jax.check.certify import certify_path
from gadget_jax.check.device import check_paths
from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.perception.cameras import ray_model, render_rig, ring_rig
from gadget_jax.perception.carving import carve
from gadget_jax.perception.sensed import DepthImages, PointCloud, capacity, encoder_voxels, sensed_voxels
from gadget_jax.perception.voxels import DEFAULT_GRID, VoxelSet, analytic_occupancy, surface_mask, voxels_from_points
from gadget_jax.planning.plan import PlanStatus, plan
from gadget_jax.planning.query import prepare_query
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import parse_scene

Q_START = np.array([-0.3, 0.2], np.float32)
Q_GOAL = np.array([1.8, -0.4], np.float32)
BALL = ((0.35, 0.25, 0.1), 0.08)  # the `one_sphere` fixture's ball
BOX = ((-0.3, 0.3, 0.1), (0.05, 0.1, 0.08), (0.96, 0.0, 0.0, 0.28))  # centre, half extents, quaternion (w, x, y, z)


@pytest.fixture(scope="module")
def scene():
    """A ball and a yawed box in arm2's workspace."""
    (c, r), (bc, h, q) = BALL, BOX
    return parse_scene({"obstacles": [
        {"type": "sphere", "name": "ball", "position": list(c), "radius": r},
        {"type": "box", "name": "block", "position": list(bc), "half_extents": list(h), "quaternion": list(q)}]})


def _sphere_points(c, r: float, n: int, rng: np.random.Generator) -> np.ndarray:
    d = rng.normal(size=(n, 3))
    return np.asarray(c) + r * d / np.linalg.norm(d, axis=1, keepdims=True)


def _box_points(c, h, q, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points on a box's faces, uniform per area."""
    h = np.asarray(h)
    area = np.array([h[1] * h[2], h[0] * h[2], h[0] * h[1]])
    axis = rng.choice(3, n, p=area / area.sum())
    local = rng.uniform(-h, h, (n, 3))
    local[np.arange(n), axis] = h[axis] * rng.choice([-1.0, 1.0], n)
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    rot = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                    [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                    [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    return np.asarray(c) + local @ rot.T


def _surface_points(n: int, seed: int = 0) -> np.ndarray:
    """n points on the ball's sphere and n on the box's faces, base frame, m."""
    rng = np.random.default_rng(seed)
    return np.concatenate([_sphere_points(*BALL, n, rng), _box_points(*BOX, n, rng)])


def _cells(vox: VoxelSet) -> set[tuple[int, int, int]]:
    idx, inside = DEFAULT_GRID.index(np.asarray(vox.points, np.float64)[np.asarray(vox.mask)])
    assert inside.all()
    return set(map(tuple, idx.tolist()))


def _grid_cells(occ: np.ndarray) -> set[tuple[int, int, int]]:
    return set(map(tuple, np.argwhere(occ).tolist()))


# -------------------------------------------------------------------------------------------
# sensed_voxels against the existing paths


def test_depth_images_give_the_carved_voxels(arm2, scene):
    rig = ring_rig(num_ring=4, width=160, image_height=120)
    depths = render_rig(*ray_model(arm2, scene), rig)
    images = DepthImages.from_rig(depths, rig)
    vox = sensed_voxels(images)
    carved = _grid_cells(carve(depths, rig.cameras).occupied)
    assert _cells(vox) == carved and len(carved) > 100  # exactly the carving path's occupied voxels
    k = int(np.asarray(vox.mask).sum())
    assert vox.points.shape == (capacity(k), 3) and np.asarray(vox.mask)[:k].all()  # every voxel, then padding
    # the same points as a cloud: the same voxels; the rig sees part of the surface, all of it true occupancy
    assert _cells(sensed_voxels(PointCloud(images.points()))) == carved
    surface = _grid_cells(surface_mask(analytic_occupancy(scene)))
    assert carved <= _grid_cells(analytic_occupancy(scene)) and len(carved & surface) > 0.7 * len(surface)
    # a subsampled capacity as voxels_from_points gives it
    small = sensed_voxels(images, n_max=64)
    ref, _ = voxels_from_points(images.points(), n_max=64)
    np.testing.assert_array_equal(np.asarray(small.points), np.asarray(ref.points))


def test_surface_point_cloud_gives_true_voxels_that_cover_the_surface(scene):
    vox = sensed_voxels(PointCloud(_surface_points(40_000)))
    cells = _cells(vox)
    occ = analytic_occupancy(scene)
    surface = _grid_cells(surface_mask(occ))
    # a point on an obstacle lies in its voxel's closed cube: always a voxel of the analytic occupancy. The surface
    # voxels that only touch the solid at a face, edge or corner hold no sampled point (measure zero), so the
    # cloud's set is a subset, close to all of the surface voxels, never an interior one's superset
    assert cells <= _grid_cells(occ)
    assert len(cells & surface) >= 0.9 * len(surface), (len(cells & surface), len(surface))
    # the order of the points does not matter; every voxel is kept, padded to a power of two
    again = sensed_voxels(PointCloud(_surface_points(40_000)[::-1]))
    np.testing.assert_array_equal(np.asarray(again.points), np.asarray(vox.points))
    assert vox.points.shape == (capacity(len(cells)), 3) and capacity(len(cells)) >= len(cells)


# -------------------------------------------------------------------------------------------
# plan on sensed input


# a ball in arm2's sweep from Q_START to Q_GOAL (tests/test_voxel_recovery.py) and a slab above the arm's plane,
# out of its reach: ~200 voxels, of which the encoder gets 64, and all of which the checks get
PLAN_BALL = ((0.3, 0.3, 0.1), 0.045)
SLAB = ((0.0, 0.0, 0.6), (0.12, 0.12, 0.02), (1.0, 0.0, 0.0, 0.0))


def test_plan_on_a_point_cloud_checks_every_voxel_and_the_path_is_free(arm2, tiny_model):
    (c, r), (sc, sh, sq) = PLAN_BALL, SLAB
    truth = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": list(c), "radius": r},
                                       {"type": "box", "name": "slab", "position": list(sc), "half_extents": list(sh),
                                        "quaternion": list(sq)}]})
    rng = np.random.default_rng(2)
    cloud = PointCloud(np.concatenate([_sphere_points(*PLAN_BALL, 5000, rng), _box_points(*SLAB, 10_000, rng)]))
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=4)
    n = tiny_model.cfg.encoder.num_points
    query = prepare_query(arm2, cloud, Q_START, Q_GOAL, None, model_cfg=tiny_model.cfg, cfg=cfg, guide=None, key=None,
                          allowed_contacts=(), resolution=0.01, ik_restarts=1, voxels=None, check="all", recover=True,
                          time_budget=30.0, recovery=None, t0=0.0)
    k = int(np.asarray(query.obstacles.mask).sum())
    assert k > 2 * n and int(np.asarray(query.voxels.mask).sum()) == n  # checks on all k voxels, the encoder on n
    assert _cells(query.voxels) <= _cells(query.obstacles)
    np.testing.assert_array_equal(np.asarray(query.voxels.points),
                                  np.asarray(encoder_voxels(query.obstacles, DEFAULT_GRID, n).points))
    res = plan(arm2, cloud, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=30.0)
    assert res.status is PlanStatus.SUCCESS, res.message
    np.testing.assert_array_equal(res.path[0], Q_START)
    np.testing.assert_array_equal(res.path[-1], Q_GOAL)
    assert certify_path(arm2, query.obstacles, res.path).certified  # free of every sensed voxel's cube
    assert bool(check_paths(arm2, truth, res.path, resolution=1e-3).valid)  # and of the true scene
    assert certify_path(arm2, truth, res.path).certified


# -------------------------------------------------------------------------------------------
# malformed input


def test_bad_sensed_input_raises_typed_errors(arm2, tiny_model):
    pts = _surface_points(2000)
    with pytest.raises(SceneError, match=r"shape \(N, 3\)"):
        PointCloud(pts[:, :2])
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(SceneError, match="not finite"):
        PointCloud(bad)
    with pytest.raises(SceneError, match="millimetres"):
        plan(arm2, PointCloud(pts * 1000.0), Q_START, Q_GOAL, model=tiny_model)
    with pytest.raises(SceneError, match="min_points"):
        PointCloud(pts, min_points=0)
    with pytest.raises(ConfigurationError, match="PointCloud"):  # a bare array: say how to wrap it
        plan(arm2, pts, Q_START, Q_GOAL, model=tiny_model)
    with pytest.raises(ConfigurationError, match="name the target voxels"):
        plan(arm2, PointCloud(pts), Q_START, Q_GOAL, model=tiny_model, allowed_contacts=(("link2", "ball"),))
    with pytest.raises(ConfigurationError, match="need the grasp target's voxels"):  # no target= mask given
        plan(arm2, PointCloud(pts), Q_START, Q_GOAL, model=tiny_model, allowed_contacts=(("link2", "target"),))
    with pytest.raises(SceneError, match=r"target: must be a bool mask of shape \(\d+,\)"):
        PointCloud(pts, target=np.ones(3, bool))
    rig = ring_rig(num_ring=2, width=32, image_height=24)
    cams = DepthImages.from_rig([np.full((24, 32), 1.5)] * 3, rig)  # 2 ring cameras and the overhead one
    with pytest.raises(SceneError, match=r"\(K, H, W\)"):
        DepthImages(cams.depths, cams.intrinsics[:1], cams.poses)
    nan_k = cams.intrinsics.copy()
    nan_k[0, 0, 2] = np.nan
    with pytest.raises(SceneError, match="finite"):
        DepthImages(cams.depths, nan_k, cams.poses)
    with pytest.raises(SceneError, match="negative"):
        DepthImages(-cams.depths, cams.intrinsics, cams.poses)
    squashed = cams.poses.copy()
    squashed[:, :3, :3] *= 2.0
    with pytest.raises(SceneError, match="rotation"):
        DepthImages(cams.depths, cams.intrinsics, squashed)
    mm = cams.poses.copy()
    mm[:, :3, 3] *= 1000.0
    with pytest.raises(SceneError, match="millimetres"):
        plan(arm2, DepthImages(cams.depths * 1000.0, cams.intrinsics, mm), Q_START, Q_GOAL, model=tiny_model)
    nan_depth = cams.depths.copy()
    nan_depth[0, 0, 0] = np.nan  # a pixel without a return, as RGB-D drivers mark it: accepted
    assert len(DepthImages(nan_depth, cams.intrinsics, cams.poses).points()) == 3 * 24 * 32 - 1


def test_gj_exports_the_sensed_names():
    assert gj.PointCloud is PointCloud and gj.DepthImages is DepthImages and gj.sensed_voxels is sensed_voxels
