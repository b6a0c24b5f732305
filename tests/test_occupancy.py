"""The twin's occupancy (gadget_jax.perception.occupancy) and the depth camera's temporal filter (noise.median_depth)."""

from __future__ import annotations

import numpy as np
import pytest

from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.perception.carving import FREE, OCCUPIED, UNKNOWN, CarveResult, carve
from gadget_jax.perception.noise import median_depth
from gadget_jax.perception.occupancy import (
    TWIN_VOXEL_SIZE,
    TwinConfig,
    fuse_close_scan,
    refine_occupancy,
    target_voxels,
    twin_grid,
    twin_occupancy,
    twin_voxel_sets,
)
from gadget_jax.perception.voxels import DEFAULT_GRID
from gadget_jax.scene.primitives import Box, Scene

SHELF_SEED = 22_000_000  # the first validation shelf scene (data/valsets/panda_shelf.json), not a test-set scene
OPENING_CLEARANCE = 0.03  # m: a compartment is open if its interior this far from the true walls is free in the twin


def _carve(hits, free):
    hits, free = np.asarray(hits, np.int32), np.asarray(free, np.int32)
    state = np.where(hits > 0, OCCUPIED, np.where(free > 0, FREE, UNKNOWN)).astype(np.uint8)
    return CarveResult(state=state, hit_count=hits, free_count=free, num_rays=0, num_valid=0, num_out_of_bounds=0)


def test_twin_grid_shares_the_default_corner_and_nests_its_voxels():
    g = twin_grid(0.015)
    assert g.lo == DEFAULT_GRID.lo and g.shape == tuple(2 * n for n in DEFAULT_GRID.shape)
    g2 = twin_grid(0.02)
    assert g2.lo == DEFAULT_GRID.lo and all(h >= d - 1e-9 for h, d in zip(g2.hi, DEFAULT_GRID.hi, strict=True))


def test_rules_and_unseen_space():
    """hits: any return; log_odds: h logit(0.7) + f logit(0.4) > 0 (h > 0.478 f); min_hits; unknown='occupied'
    closes the unseen voxels inside the obstacles' bounding box only."""
    hits = np.zeros((5, 1, 1), int)
    free = np.zeros((5, 1, 1), int)
    hits[0], free[0] = 1, 2  # 0.847 - 0.811 > 0: kept by log_odds
    hits[1], free[1] = 1, 3  # 0.847 - 1.216 < 0: dropped
    hits[2] = 2
    free[4] = 1  # voxel 3 unknown, voxel 4 free
    c = _carve(hits, free)
    assert twin_occupancy(c, TwinConfig(rule="hits", min_hits=1))[:, 0, 0].tolist() == [True, True, True, False, False]
    assert twin_occupancy(c, TwinConfig(rule="log_odds", min_hits=1))[:, 0, 0].tolist() == [True, False, True, False, False]
    assert twin_occupancy(c, TwinConfig(min_hits=2))[:, 0, 0].tolist() == [False, False, True, False, False]
    hits[4], free[4] = 1, 0  # the bounding box now spans 0..4 and holds the unknown voxel 3
    c = _carve(hits, free)
    grid = twin_grid(0.015)
    occ = twin_occupancy(c, TwinConfig(unknown="occupied", min_hits=1), grid=grid)
    assert occ[:, 0, 0].tolist() == [True, True, True, True, True]
    with pytest.raises(ConfigurationError):
        twin_occupancy(c, TwinConfig(unknown="occupied"))  # needs the grid
    for bad in ({"rule": "max"}, {"unknown": "maybe"}, {"voxel_size": 0.5}, {"min_hits": 0}):
        with pytest.raises(ConfigurationError):
            TwinConfig(**bad)


def test_voxel_sets_hold_every_voxel_and_leave_the_target_out():
    grid = twin_grid(0.015)
    box = Box(position=(0.5, 0.0, 0.2), quaternion=(1.0, 0.0, 0.0, 0.0), half_extents=(0.05, 0.05, 0.05), name="obj")
    wall = Box(position=(0.5, 0.3, 0.2), quaternion=(1.0, 0.0, 0.0, 0.0), half_extents=(0.2, 0.01, 0.2), name="wall")
    scene = Scene((box, wall))
    from gadget_jax.perception.voxels import analytic_occupancy

    occ = analytic_occupancy(scene, grid)
    mask = target_voxels(scene, ["obj"], grid)
    full, enc = twin_voxel_sets(occ, grid, 64, mask)
    pts = np.asarray(full.points)[np.asarray(full.mask)]
    assert len(pts) == int((occ & ~mask).sum()) and full.voxel_size == 0.015
    assert int(np.asarray(enc.mask).sum()) == 64 and enc.points.shape == (64, 3)
    assert not np.any(np.all(np.abs(pts - np.asarray(box.position)) < 0.05, axis=1))  # nothing of the target
    assert np.any(np.abs(pts[:, 1] - 0.3) < 0.02)  # the wall stays
    assert target_voxels(scene, [], grid) is None
    with pytest.raises(SceneError):
        target_voxels(scene, ["nope"], grid)


def test_close_scan_drops_only_what_it_saw_through():
    """fuse_close_scan: close returns are obstacles; a rig voxel stays unless a close ray crossed it with no close
    return in it or within `guard` voxels; unseen rig voxels stay."""
    far = np.zeros((6, 1, 1), bool)
    far[[0, 1, 2, 3], 0, 0] = True  # 0: unseen by the close camera, 1-3: crossed, 3 beside a close return at 4
    hits = np.zeros((6, 1, 1), np.int32)
    hits[4, 0, 0] = 2
    free = np.zeros((6, 1, 1), np.int32)
    free[[1, 2, 3, 5], 0, 0] = 3
    c = _carve(hits, free)
    assert fuse_close_scan(far, c, guard=0)[:, 0, 0].tolist() == [True, False, False, False, True, False]
    assert fuse_close_scan(far, c, guard=1)[:, 0, 0].tolist() == [True, False, False, True, True, False]
    assert fuse_close_scan(far, c, guard=0, min_hits=3)[:, 0, 0].tolist() == [True, False, False, False, False, False]
    with pytest.raises(ConfigurationError, match="same grid"):
        fuse_close_scan(np.zeros((5, 1, 1), bool), c)
    with pytest.raises(ConfigurationError, match="guard"):
        fuse_close_scan(far, c, guard=-1)


def test_refined_occupancy_is_the_same_union_of_cubes():
    """Every 2 cm voxel becomes its eight 1 cm children: the fine cubes' centres lie in occupied coarse cubes, and
    each occupied coarse voxel has every child inside the fine grid (the last 2 cm column reaches past it)."""
    coarse, fine = twin_grid(0.02), twin_grid(0.01)
    occ = np.zeros(coarse.shape, bool)
    idx = np.array([[0, 0, 0], [10, 20, 30], [50, 51, 52], [102, 103, 83]])
    occ[tuple(idx.T)] = True
    out = refine_occupancy(occ, coarse, fine)
    fine_idx = np.argwhere(out)
    centres = np.asarray(fine.lo) + (fine_idx + 0.5) * fine.voxel_size
    back = np.floor((centres - np.asarray(coarse.lo)) / coarse.voxel_size).astype(int)
    assert occ[tuple(back.T)].all()
    children = sum(int(np.prod(np.clip(np.asarray(fine.shape) - 2 * i, 0, 2))) for i in idx)
    assert children == 28 and len(fine_idx) == children  # three whole voxels and one cut to 2 x 1 x 2
    with pytest.raises(ConfigurationError, match="whole edge ratio"):
        refine_occupancy(occ, coarse, twin_grid(0.015))


def test_median_depth_votes_and_reduces_noise():
    rng = np.random.default_rng(0)
    sigma, k = 0.01, 9
    frames = 1.0 + sigma * rng.standard_normal((k, 64, 64))
    frames[:4, 0, 0] = 0.0  # 5 of 9 return: kept
    frames[:5, 0, 1] = 0.0  # 4 of 9: dropped
    frames[0, 0, 2] = 5.0  # one flying pixel: outvoted
    med = median_depth(frames)
    assert med.shape == (64, 64) and med[0, 0] > 0 and med[0, 1] == 0 and abs(med[0, 2] - 1.0) < 0.05
    std = float(np.std(med[1:]))
    assert 0.8 * 1.25 * sigma / np.sqrt(k) < std < 1.2 * 1.25 * sigma / np.sqrt(k)
    with pytest.raises(ConfigurationError):
        median_depth(np.ones((4, 4)))


def _shelf_twin(robot, voxel_size: float):
    from gadget_jax.perception.cameras import DEFAULT_RIG, ray_model, render_rig
    from gadget_jax.scene.generate import generate_scene_with_regions

    scene, regions = generate_scene_with_regions("shelf", SHELF_SEED)
    m, d = ray_model(robot, scene)
    grid = twin_grid(voxel_size)
    occ = twin_occupancy(carve(render_rig(m, d, DEFAULT_RIG), DEFAULT_RIG.cameras, grid), TwinConfig(voxel_size=voxel_size))
    return occ, grid, regions


def _open(occ, grid, region) -> bool:
    from experiments.studies.pipeline_resolution import compartment_probe, points_in

    return not points_in(occ, grid, compartment_probe(region, OPENING_CLEARANCE)).any()


def test_shelf_twin_at_the_chosen_resolution_keeps_every_compartment_opening(panda):
    """Every compartment's interior 3 cm from its true walls (the generator's geometry) is free in the twin the rig's
    clean images give at `TWIN_VOXEL_SIZE` (the default rule); the 3 cm twin of the same images closes some (what the
    test tells)."""
    occ, grid, regions = _shelf_twin(panda, TWIN_VOXEL_SIZE)
    assert len(regions) >= 3 and occ.sum() > 1000
    assert all(_open(occ, grid, r) for r in regions)
    coarse, grid3, _ = _shelf_twin(panda, 0.03)
    assert not all(_open(coarse, grid3, r) for r in regions)
