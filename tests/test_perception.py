"""Perception: cameras, carving, analytic / mesh / point-cloud voxelisation, `VoxelSet`."""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np
import pytest
import trimesh

from gadget_jax.errors import GadgetError, SceneError
from gadget_jax.perception.cameras import (
    DEFAULT_RIG,
    CameraConfig,
    RigConfig,
    backproject,
    ray_model,
    render_depth,
    render_rig,
    ring_rig,
)
from gadget_jax.perception.carving import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    _free_counts,
    carve,
    carve_scene,
    carved_voxels,
    evaluate_carving,
)
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    VoxelGrid,
    VoxelSet,
    analytic_occupancy,
    load_mesh,
    mesh_occupancy,
    obstacle_voxels,
    occupancy_to_voxel_set,
    scene_voxels,
    surface_mask,
    to_voxel_set,
    voxels_from_mesh,
    voxels_from_points,
)
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.generate import FAMILIES, generate_scene
from gadget_jax.scene.primitives import Box, Cylinder, Scene, Sphere

ROT = (math.cos(0.3), 0.6 * math.sin(0.3), 0.8 * math.sin(0.3), 0.0)  # a generic rotation


def _pose(position, quaternion) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3], t[:3, 3] = quat_to_mat_np(quaternion), position
    return t


def _cube_dist(points: np.ndarray, centre: np.ndarray, half: float) -> np.ndarray:
    """Distance from points (K, 3) to the axis-aligned cube [centre - half, centre + half]."""
    return np.linalg.norm(np.maximum(np.abs(points - centre) - half, 0.0), axis=-1)


# ---------------------------------------------------------------------------------------------
# Grid and VoxelSet


def test_default_grid_covers_reach_with_centres_on_the_3cm_lattice():
    g = DEFAULT_GRID
    assert g.shape == (69, 69, 56) and g.voxel_size == 0.03
    c = g.centres(np.array([[0, 0, 0], [68, 68, 55]]))
    np.testing.assert_allclose(c, [[-1.02, -1.02, -0.3], [1.02, 1.02, 1.35]], atol=1e-12)
    assert np.all(np.asarray(g.lo) < [-0.96, -0.96, -0.3]) and np.all(np.asarray(g.hi) > [0.96, 0.96, 1.3])
    idx, inside = g.index(np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    assert inside.tolist() == [True, False]
    np.testing.assert_allclose(g.centres(idx[:1]), [[0.0, 0.0, 0.0]], atol=1e-12)


def test_grid_rejects_bad_bounds():
    with pytest.raises(GadgetError, match="whole number"):
        VoxelGrid(lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.01), voxel_size=0.03)
    with pytest.raises(GadgetError, match="hi > lo"):
        VoxelGrid(lo=(0.0, 0.0, 0.0), hi=(1.0, -1.0, 1.0), voxel_size=0.5)


def test_empty_voxel_set_is_a_valid_pytree():
    vs = VoxelSet.empty(64)
    assert vs.points.shape == (64, 3) and vs.mask.shape == (64,) and not bool(vs.mask.any())
    assert len(jax.tree_util.tree_leaves(vs)) == 2  # voxel_size is static
    out = jax.jit(lambda v: v.points.sum() + v.mask.sum())(vs)
    assert float(out) == 0.0


def test_to_voxel_set_pads_dedups_and_is_order_invariant():
    c = DEFAULT_GRID.centres(np.array([[1, 2, 3], [4, 5, 6], [1, 2, 3]]))
    vs = to_voxel_set(c, n_max=8)
    assert int(vs.mask.sum()) == 2 and np.all(np.asarray(vs.points)[2:] == 0)
    many = DEFAULT_GRID.centres(np.asarray(jax.random.randint(jax.random.key(0), (5000, 3), 0, 50)))
    a = to_voxel_set(many, 256)
    b = to_voxel_set(many[::-1], 256)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    assert bool(a.mask.all())


def test_subsampling_is_spatially_uniform():
    # a 60 x 60 plane of voxels (3600) cut to 400 (one in 9, i.e. spacing 3): each voxel has a kept
    # one within 4 voxels (a perfect lattice pick: 1.5), so there are no big holes
    ij = np.stack(np.meshgrid(np.arange(60), np.arange(60), indexing="ij"), -1).reshape(-1, 2)
    idx = np.concatenate([ij, np.full((len(ij), 1), 20)], 1)
    c = DEFAULT_GRID.centres(idx)
    vs = to_voxel_set(c, 400)
    kept = np.asarray(vs.points, np.float64)
    d = np.min(np.linalg.norm(c[:, None] - kept[None], axis=-1), axis=1)
    assert d.max() <= 4 * DEFAULT_GRID.voxel_size
    # and evenly: each 10 x 10 block keeps 100 / 9 voxels, within a factor of two
    per_block = np.bincount((np.round((kept[:, 0] + 1.02) / 0.03).astype(int) // 10) * 6
                            + np.round((kept[:, 1] + 1.02) / 0.03).astype(int) // 10, minlength=36)
    assert per_block.min() >= 5 and per_block.max() <= 22


def test_to_voxel_set_rejects_nan():
    with pytest.raises(SceneError, match="finite"):
        to_voxel_set(np.array([[0.0, np.nan, 0.0]]))


# ---------------------------------------------------------------------------------------------
# Analytic voxelisation


def test_sphere_voxels_are_exactly_the_cubes_it_meets():
    g = DEFAULT_GRID
    s = Sphere((0.31, 0.12, 0.4), 0.13)
    occ = analytic_occupancy(Scene((s,)), g)
    near = np.argwhere(np.ones(g.shape, bool))
    near = near[np.all(np.abs(g.centres(near) - s.position) < s.radius + 0.05, axis=1)]
    d = np.array([_cube_dist(np.asarray(s.position)[None], c, g.voxel_size / 2)[0] for c in g.centres(near)])
    np.testing.assert_array_equal(occ[tuple(near.T)], d <= s.radius)
    assert occ.sum() == (d <= s.radius).sum()


def test_compiled_sphere_box_and_cylinder_loops_equal_the_numpy_tests(monkeypatch):
    """`voxelize_kernels` gives the numpy path's cubes, index for index, on every obstacle of generated scenes, and on
    spheres that touch a cube at a corner, an edge and a face to within `_TOL`."""
    from gadget_jax.perception import voxelize_kernels, voxels

    if not voxelize_kernels.COMPILED:
        pytest.skip("numba is not installed")
    tested = {"Box": 0, "Cylinder": 0, "Sphere": 0}
    corner = DEFAULT_GRID.centres(np.array([[30, 30, 20]]))[0] + DEFAULT_GRID.voxel_size / 2  # of eight cubes
    obstacles = [Sphere(tuple(corner + off), rad) for off, rad in (  # touching cubes at a face, an edge, a corner
        ((0.05, 0.0, 0.0), 0.05), ((0.03, 0.04, 0.0), 0.05), ((0.02, 0.02, 0.01), 0.03), ((0.0, 0.0, 0.0), 1e-4),
        ((0.1, 0.1, 0.1), np.sqrt(3) * 0.1 + 1e-12))]
    for fam in FAMILIES + ("tabletop", "tabletop_under", "crate", "cage", "bookshelf", "composed"):
        obstacles += [o for seed in range(3) for o in generate_scene(fam, seed).obstacles]
    for o in obstacles:
        monkeypatch.setattr(voxels, "USE_KERNELS", True)
        a = voxels.obstacle_voxels(o, DEFAULT_GRID)
        monkeypatch.setattr(voxels, "USE_KERNELS", False)
        b = voxels.obstacle_voxels(o, DEFAULT_GRID)
        np.testing.assert_array_equal(a, b)
        tested[type(o).__name__] += 1
    assert tested["Box"] > 50 and tested["Cylinder"] > 10 and tested["Sphere"] > 50, tested
    # beyond the grid on two axes (two empty index ranges, whose product of sizes is positive): no cube
    for o in (Box((5.0, -5.0, 0.3), (1.0, 0.0, 0.0, 0.0), (0.1, 0.1, 0.1)),
              Cylinder((5.0, -5.0, 0.3), (1.0, 0.0, 0.0, 0.0), 0.05, 0.1), Sphere((5.0, -5.0, 0.3), 0.1)):
        for compiled in (True, False):
            monkeypatch.setattr(voxels, "USE_KERNELS", compiled)
            assert len(voxels.obstacle_voxels(o, DEFAULT_GRID)) == 0


def test_box_and_cylinder_voxels_match_sampled_ground_truth():
    g = DEFAULT_GRID
    solids = (Box((0.2, -0.33, 0.5), ROT, (0.2, 0.11, 0.013)), Cylinder((0.5, 0.1, 0.3), ROT, 0.07, 0.15))
    for i, o in enumerate(solids):
        occ = analytic_occupancy(Scene((o,)), g)
        # points sampled inside the solid: their voxels must all be occupied
        local = np.asarray(jax.random.uniform(jax.random.key(i), (400_000, 3), minval=-1.0, maxval=1.0), np.float64)
        if isinstance(o, Box):
            local *= o.half_extents
        else:
            local = local[np.linalg.norm(local[:, :2], axis=1) <= 1] * [o.radius, o.radius, o.half_length]
        pts = np.asarray(o.position) + local @ quat_to_mat_np(o.quaternion).T
        idx, inside = g.index(pts)
        sampled = g.empty()
        sampled[tuple(idx[inside].T)] = True
        assert not np.any(sampled & ~occ)
        # the rest are cubes the solid barely touches: at most a 4 % rim
        assert (occ & ~sampled).sum() <= 0.04 * occ.sum() + 10


def test_cylinder_between_inscribed_and_circumscribed_prisms():
    g = DEFAULT_GRID
    cyl = Cylinder((0.5, 0.1, 0.3), ROT, 0.07, 0.15)
    occ = analytic_occupancy(Scene((cyl,)), g)
    pose = _pose(cyl.position, cyl.quaternion)
    n = 256
    inner = trimesh.creation.cylinder(radius=cyl.radius, height=2 * cyl.half_length, sections=n)
    outer = trimesh.creation.cylinder(radius=cyl.radius / math.cos(math.pi / n) + 1e-4, height=2 * cyl.half_length + 2e-4, sections=n)
    assert not np.any(mesh_occupancy(inner, g, pose) & ~occ)
    assert not np.any(occ & ~mesh_occupancy(outer, g, pose))


@pytest.mark.parametrize("offset", np.linspace(0.0, 0.03, 7))
def test_thin_wall_is_never_lost(offset):
    # a 1 cm wall (a third of a voxel) at every offset against the lattice: every column is hit
    wall = Box((0.5 + offset, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), (0.005, 0.2, 0.2))
    occ = analytic_occupancy(Scene((wall,)), DEFAULT_GRID)
    i, j = DEFAULT_GRID.index(np.array([[0.0, -0.18, 0.32], [0.0, 0.18, 0.68]]))[0][:, 1:].T
    assert np.all(occ.any(axis=0)[i[0]: i[1] + 1, j[0]: j[1] + 1])
    assert surface_mask(occ).sum() == occ.sum()  # a one- or two-voxel wall is all surface


def test_surface_is_the_shell_and_grid_edge_is_not_a_surface():
    big = Box((0.0, 0.0, 0.5), (1.0, 0.0, 0.0, 0.0), (0.3, 0.3, 0.3))
    occ = analytic_occupancy(Scene((big,)), DEFAULT_GRID)
    surf = surface_mask(occ)
    assert 0 < surf.sum() < occ.sum()
    assert not np.any(surf[1:-1, 1:-1, 1:-1] & ~occ[1:-1, 1:-1, 1:-1])
    # a slab through the whole grid: the cut faces at the grid edge are not surface
    slab = Box((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (5.0, 5.0, 0.05))
    s = surface_mask(analytic_occupancy(Scene((slab,)), DEFAULT_GRID))
    assert s[0].sum() == s[1].sum()  # edge column like an inner one: only top and bottom


def test_compiled_surface_equals_the_numpy_shell(monkeypatch):
    """`voxelize_kernels.surface` marks the same cells as the numpy shifts of `surface_mask`, on generated scenes of
    every family, on a slab through the whole grid (its cut faces at the grid's edge are not surface), on a full and
    an empty grid."""
    from gadget_jax.perception import voxelize_kernels, voxels

    if not voxelize_kernels.COMPILED:
        pytest.skip("numba is not installed")
    slab = Box((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (5.0, 5.0, 0.05))
    grids = [analytic_occupancy(generate_scene(f, seed), DEFAULT_GRID) for f in FAMILIES for seed in range(2)]
    grids += [analytic_occupancy(Scene((slab,)), DEFAULT_GRID), DEFAULT_GRID.empty(), ~DEFAULT_GRID.empty()]
    for occ in grids:
        monkeypatch.setattr(voxels, "USE_KERNELS", True)
        a = surface_mask(occ)
        monkeypatch.setattr(voxels, "USE_KERNELS", False)
        np.testing.assert_array_equal(a, surface_mask(occ))
    assert grids[-1].all() and not surface_mask(grids[-1]).any()  # a full grid: no free neighbour anywhere


def test_scene_voxels_on_generated_scenes():
    for family in FAMILIES:
        scene = generate_scene(family, 0)
        vs = scene_voxels(scene, n_max=1024)
        occ = analytic_occupancy(scene)
        pts = np.asarray(vs.points)[np.asarray(vs.mask)]
        assert len(pts) > 100
        idx, inside = DEFAULT_GRID.index(pts.astype(np.float64))
        assert inside.all() and surface_mask(occ)[tuple(idx.T)].all()
        assert vs.voxel_size == DEFAULT_GRID.voxel_size
    assert not bool(scene_voxels(Scene(()), n_max=16).mask.any())


# ---------------------------------------------------------------------------------------------
# Meshes and point clouds


@pytest.mark.parametrize("ext", ["stl", "obj", "ply"])
def test_box_mesh_file_equals_analytic_box(tmp_path, ext):
    g = DEFAULT_GRID
    box = Box((0.2, -0.33, 0.5), ROT, (0.2, 0.11, 0.013))  # thin and rotated: the hard case
    path = tmp_path / f"box.{ext}"
    trimesh.creation.box(extents=2 * np.asarray(box.half_extents)).export(path)
    pose = _pose(box.position, box.quaternion)
    np.testing.assert_array_equal(mesh_occupancy(load_mesh(path), g, pose), analytic_occupancy(Scene((box,)), g))
    a = voxels_from_mesh(path, g, pose)
    b = scene_voxels(Scene((box,)), g)
    np.testing.assert_array_equal(np.asarray(a.points), np.asarray(b.points))
    np.testing.assert_array_equal(np.asarray(a.mask), np.asarray(b.mask))


def test_thick_box_mesh_fills_the_interior_and_clips_at_the_grid_edge():
    g = DEFAULT_GRID
    for box in (Box((0.1, 0.2, 0.4), ROT, (0.25, 0.15, 0.12)), Box((0.95, 0.0, 0.4), ROT, (0.25, 0.15, 0.12))):
        mesh = trimesh.creation.box(extents=2 * np.asarray(box.half_extents))
        occ = analytic_occupancy(Scene((box,)), g)
        assert surface_mask(occ).sum() < occ.sum()  # has an interior
        np.testing.assert_array_equal(mesh_occupancy(mesh, g, _pose(box.position, box.quaternion)), occ)


def test_open_mesh_gives_its_surface_only():
    plane = trimesh.Trimesh(vertices=[[-0.3, -0.3, 0.5], [0.3, -0.3, 0.5], [0.3, 0.3, 0.5], [-0.3, 0.3, 0.5]],
                            faces=[[0, 1, 2], [0, 2, 3]])
    occ = mesh_occupancy(plane, DEFAULT_GRID)
    assert not plane.is_watertight
    assert np.unique(np.argwhere(occ)[:, 2]).size == 1 and occ.sum() == 21 * 21  # [-0.3, 0.3] spans cells 24..44


def test_unreadable_mesh_raises(tmp_path):
    bad = tmp_path / "x.stl"
    bad.write_text("not a mesh")
    with pytest.raises(SceneError, match="cannot read mesh|no triangles in the file"):  # which one: trimesh's version
        voxels_from_mesh(bad)


def test_points_with_nan_and_out_of_bounds_are_dropped_and_counted():
    g = DEFAULT_GRID
    good = np.array([[0.1, 0.2, 0.3], [0.101, 0.201, 0.301], [-0.5, 0.0, 1.0]])  # two voxels
    bad = np.array([[np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [5.0, 0.0, 0.0], [0.0, 0.0, -2.0]])
    vs, stats = voxels_from_points(np.concatenate([bad[:2], good, bad[2:]]), g, n_max=16)
    assert (stats.num_input, stats.num_nonfinite, stats.num_out_of_bounds) == (7, 2, 2)
    assert stats.num_voxels == 2 and stats.num_kept == 2
    pts = np.asarray(vs.points)[np.asarray(vs.mask)]
    assert np.all(np.isfinite(np.asarray(vs.points)))
    ref, _ = voxels_from_points(good, g, n_max=16)
    np.testing.assert_array_equal(np.asarray(ref.points), np.asarray(vs.points))
    idx, inside = g.index(pts.astype(np.float64))
    assert inside.all()
    # a camera-frame cloud through its pose
    t = np.eye(4)
    t[:3, 3] = [0.0, 0.0, 0.3]
    moved, _ = voxels_from_points(good - [0.0, 0.0, 0.3], g, 16, transform=t)
    np.testing.assert_allclose(np.asarray(moved.points), np.asarray(vs.points), atol=1e-6)


def test_empty_and_all_nan_clouds_give_an_empty_set():
    for pts in (np.zeros((0, 3)), np.full((5, 3), np.nan)):
        vs, stats = voxels_from_points(pts, n_max=32)
        assert not bool(vs.mask.any()) and stats.num_voxels == 0 and vs.points.shape == (32, 3)
    with pytest.raises(SceneError, match="shape"):
        voxels_from_points(np.zeros((4, 2)))


# ---------------------------------------------------------------------------------------------
# Cameras


def test_look_at_and_intrinsics():
    cam = CameraConfig(position=(2.0, 0.0, 1.0), target=(0.0, 0.0, 1.0))
    r = cam.rotation
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_allclose(r[:, 2], [-1, 0, 0], atol=1e-12)  # looks at the target
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)  # image down = world down
    top = CameraConfig(position=(0.0, 0.0, 3.0), target=(0.0, 0.0, 0.0))  # up along the axis
    assert np.isfinite(top.rotation).all() and np.linalg.det(top.rotation) == pytest.approx(1.0)
    assert len(DEFAULT_RIG.cameras) == 9 and RigConfig() == DEFAULT_RIG


def test_depth_of_a_wall_and_robot_is_invisible(panda):
    wall = Box((-0.2, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0), (0.01, 2.0, 2.0))  # front face at x = -0.19
    cam = CameraConfig(position=(2.0, 0.0, 1.0), target=(0.0, 0.0, 1.0), width=32, height=24)
    m, d = ray_model(panda, Scene((wall,)))
    depth = render_depth(m, d, cam)
    np.testing.assert_allclose(depth, 2.19, atol=1e-5)  # z-depth is constant on a fronto-parallel wall
    np.testing.assert_allclose(backproject(depth, cam)[:, 0], -0.19, atol=1e-5)
    # the arm stands between camera and target in every view but is not seen
    m0, d0 = ray_model(panda, Scene(()))
    for c in DEFAULT_RIG.cameras:
        assert not np.any(render_depth(m0, d0, dataclasses.replace(c, width=40, height=30)))


def test_noisy_camera_needs_a_key(panda):
    m, d = ray_model(panda, Scene(()))
    with pytest.raises(GadgetError, match="key"):
        render_depth(m, d, CameraConfig(position=(2.0, 0.0, 1.0), noise_std_per_m=0.01))


# ---------------------------------------------------------------------------------------------
# Carving


def test_traversal_is_exact():
    """Free counts equal a brute-force march (1e-5 steps) along random segments (some starting
    inside the grid, some leaving it), except for sub-micrometre corner grazes it cannot see."""
    g = VoxelGrid((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3), 0.05)
    k1, k2 = jax.random.split(jax.random.key(0))
    o = np.asarray(jax.random.uniform(k1, (120, 3), minval=-0.6, maxval=0.6), np.float64)
    o[:30] *= 0.4  # these start inside the grid
    e = np.asarray(jax.random.uniform(k2, (120, 3), minval=-0.6, maxval=0.6), np.float64)
    e[:10, 1] = o[:10, 1]  # axis-parallel component
    got = _free_counts(o, e, g)
    n = np.asarray(g.shape)
    ref = np.zeros_like(got)
    for a, b in zip(o, e, strict=True):
        t = np.linspace(0, 1, 60_001)[:, None]
        idx = np.floor((a + (b - a) * t - g.origin) / g.voxel_size).astype(int)
        flat = np.where(np.all((idx >= 0) & (idx < n), 1), idx @ [n[1] * n[2], n[2], 1], -1)
        left = flat[:-1][np.diff(flat) != 0]
        np.add.at(ref, left[left >= 0], 1)
    assert np.abs(got - ref).sum() <= 2


def test_carving_a_wall_from_one_camera(panda):
    wall = Box((-0.2, 0.0, 0.6), (1.0, 0.0, 0.0, 0.0), (0.01, 0.3, 0.3))
    cam = CameraConfig(position=(0.9, 0.0, 0.6), target=(0.0, 0.0, 0.6), width=64, height=48)
    res = carve_scene(panda, Scene((wall,)), RigConfig((cam,)))
    g = DEFAULT_GRID
    assert res.num_rays == 64 * 48 and res.num_valid > 0 and res.num_out_of_bounds == 0
    (i, j, k), = g.index(np.array([[-0.19, 0.0, 0.6]]))[0]  # the voxel holding the front face
    col = res.state[:, j, k]  # the row of voxels along the optical axis
    assert col[i] == OCCUPIED and np.sum(col == OCCUPIED) == 1
    assert np.all(col[i + 1: g.index(np.array([[0.85, 0.0, 0.6]]))[0][0, 0]] == FREE)  # in front of it
    assert np.all(col[:i] == UNKNOWN)  # behind it
    occ = analytic_occupancy(Scene((wall,)))
    assert not np.any(res.occupied & ~occ)


def test_empty_scene_carves_nothing(panda):
    res = carve_scene(panda, Scene(()), ring_rig(width=40, image_height=30))
    assert res.num_valid == 0 and not res.occupied.any() and not (res.state == FREE).any()
    assert not bool(carved_voxels(res, n_max=8).mask.any())


def _metrics_table(robot, rig, key, seeds=(0, 1)):
    return {family: [evaluate_carving(robot, generate_scene(family, s), rig, key=key)[0] for s in seeds]
            for family in FAMILIES}


def test_carving_recovers_visible_surface_per_family(panda, capsys):
    """Default rig, noise-free: >= 95 % of the visible analytic surface voxels recovered, <= 2 %
    of carved voxels falsely occupied (strict: no tolerance), on two scenes of each family."""
    table = _metrics_table(panda, DEFAULT_RIG, None)
    with capsys.disabled():
        for family, ms in table.items():
            print(f"\n  carve {family:8s} recovery {[round(m.recovery, 4) for m in ms]} "
                  f"false {[round(m.false_occupancy, 4) for m in ms]} visible {[m.num_visible for m in ms]}")
    for ms in table.values():
        for m in ms:
            assert m.num_visible > 200
            assert m.recovery >= 0.95
            assert m.false_occupancy <= 0.02


def test_noisy_carving_is_deterministic_and_within_a_voxel(panda, capsys):
    """Same key, same carve; and a noisy rig (range noise 2 mm per metre, 5 % dropout) still
    recovers >= 95 %, with every carved voxel within one voxel of the analytic occupancy."""
    small = ring_rig(width=160, image_height=120, noise_std_per_m=0.002, dropout=0.05)
    scene = generate_scene("shelf", 0)
    a = carve_scene(panda, scene, small, key=jax.random.key(3))
    b = carve_scene(panda, scene, small, key=jax.random.key(3))
    c = carve_scene(panda, scene, small, key=jax.random.key(4))
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.hit_count, b.hit_count)
    assert np.any(a.hit_count != c.hit_count)
    np.testing.assert_array_equal(np.asarray(carved_voxels(a).points), np.asarray(carved_voxels(b).points))
    rig = ring_rig(noise_std_per_m=0.002, dropout=0.05)
    table = _metrics_table(panda, rig, jax.random.key(0), seeds=(0,))
    with capsys.disabled():
        for family, ms in table.items():
            print(f"\n  noisy carve {family:8s} recovery {ms[0].recovery:.4f} false {ms[0].false_occupancy:.4f} "
                  f"false(1 vox) {ms[0].false_occupancy_1vox:.4f}")
    for ms in table.values():
        assert ms[0].recovery >= 0.95 and ms[0].false_occupancy_1vox <= 0.02


@pytest.mark.slow
def test_carving_recovery_over_many_scenes(panda, capsys):
    """The per-family figures over seeds 0-19 (default rig, noise-free)."""
    table = _metrics_table(panda, DEFAULT_RIG, None, seeds=tuple(range(20)))
    with capsys.disabled():
        for family, ms in table.items():
            r = np.array([m.recovery for m in ms])
            print(f"\n  carve {family:8s} 20 scenes: recovery min {r.min():.4f} mean {r.mean():.4f}, "
                  f"false occupancy max {max(m.false_occupancy for m in ms):.4f}")
    for ms in table.values():
        assert min(m.recovery for m in ms) >= 0.95 and max(m.false_occupancy for m in ms) <= 0.02


def test_carve_checks_inputs():
    cam = CameraConfig(position=(2.0, 0.0, 1.0), width=8, height=6)
    with pytest.raises(GadgetError, match="one depth image per camera"):
        carve([np.zeros((6, 8))], [cam, cam])
    with pytest.raises(GadgetError, match="depth image"):
        carve([np.zeros((5, 8))], [cam])
    res = carve([np.full((6, 8), np.nan, np.float32)], [cam])  # NaN depth = no return
    assert res.num_valid == 0


def test_render_rig_uses_one_key_per_camera(panda):
    rig = ring_rig(num_ring=2, width=16, image_height=12, noise_std_per_m=0.01)
    m, d = ray_model(panda, Scene((Sphere((0.0, 0.0, 0.35), 0.3),)))
    d1 = render_rig(m, d, rig, jax.random.key(0))
    d2 = render_rig(m, d, rig, jax.random.key(0))
    for x, y in zip(d1, d2, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(d1[0], d1[1])  # symmetric views, different noise


def test_obstacle_voxels_outside_grid_are_empty():
    far = Sphere((5.0, 5.0, 5.0), 0.2)
    assert obstacle_voxels(far, DEFAULT_GRID).shape == (0, 3)
    assert not bool(occupancy_to_voxel_set(analytic_occupancy(Scene((far,))), DEFAULT_GRID, 4).mask.any())


def test_the_voxeliser_s_cross_product_is_numpy_s_bit_for_bit():
    """`voxels._cross` (the separating axes of boxes, cylinders and triangles) gives `np.cross`'s values exactly, for the
    broadcast shapes the voxeliser uses."""
    from gadget_jax.perception.voxels import _cross

    rng = np.random.default_rng(0)
    for sa, sb in (((3, 3), (3, 3)), ((3, 1, 3), (1, 3, 3)), ((3,), (5, 3)), ((3, 3), (3,)), ((1, 3, 1, 3), (7, 1, 3, 3))):
        a, b = rng.normal(size=sa), rng.normal(size=sb)
        np.testing.assert_array_equal(_cross(a, b), np.cross(a, b))
