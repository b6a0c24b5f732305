"""Allowed contacts on sensed geometry: a `VoxelSet`'s target voxels (a grasp target's) are skipped for the spheres
of the bodies that ``allowed_contacts`` pairs with `TARGET`, and are obstacles for every other sphere, in every
checker (compiled host, numpy host, the device's dense and field passes) and in `plan`; point clouds and depth
images carry the target from a mask."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gadget_jax.check.certify import certify_path
from gadget_jax.check.field import FIELD_EXACT_BELOW, voxel_field
from gadget_jax.check.host import HostChecker
from gadget_jax.check.host_numpy import NumpyHostChecker
from gadget_jax.check.reference import reference_check
from gadget_jax.check.voxels import _voxel_states, check_paths_voxels, voxel_allow
from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.perception.cameras import ring_rig
from gadget_jax.perception.sensed import DepthImages, PointCloud, capacity, sensed_voxels
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    TARGET,
    VoxelSet,
    analytic_occupancy,
    mark_target_box,
    occupancy_to_voxel_set,
    to_voxel_set,
    voxels_from_points,
)
from gadget_jax.planning.ompl import plan_ompl
from gadget_jax.planning.plan import plan, warmup
from gadget_jax.planning.problems import grasp_contacts
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import load_problems
from gadget_jax.scene.primitives import Scene


@pytest.fixture(scope="module")
def grasp(panda):
    """(problem, its voxels with the target marked, the allowed contacts on them): the first grasp problem of the
    tabletop validation set; the analytic voxels of the scene (they cover it), the target's the voxels only the
    grasped object occupies."""
    prob = next(p for p in load_problems("data/valsets/panda_tabletop.json") if p.allowed_contacts)
    names = {o for _, o in prob.allowed_contacts}
    split = lambda keep: Scene(tuple(o for o, n in zip(prob.scene.obstacles, prob.scene.obstacle_names(),  # noqa: E731
                                                       strict=True) if (n in names) == keep))
    occ_t, occ_r = analytic_occupancy(split(True), DEFAULT_GRID), analytic_occupancy(split(False), DEFAULT_GRID)
    occ = occ_t | occ_r
    vox = occupancy_to_voxel_set(occ, DEFAULT_GRID, capacity(int(occ.sum())), occ_t & ~occ_r)
    return prob, vox, grasp_contacts(panda, TARGET)


def _reference(robot, vox: VoxelSet, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(n, S) float64 sphere clearances to the cubes that are not the target's, and to the target's, by MuJoCo's
    kinematics and numpy (the rule written out: an allowed sphere sees the first only, the others both)."""
    m = robot.mj_model
    d = mujoco.MjData(m)
    pts = np.asarray(vox.points, np.float64)[np.asarray(vox.mask)]
    tgt = np.asarray(vox.target)[np.asarray(vox.mask)]
    r = np.asarray(robot.sphere_radius, np.float64)
    rest, target = np.empty((len(qs), robot.num_spheres)), np.empty((len(qs), robot.num_spheres))
    for k, q in enumerate(qs):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        c = d.geom_xpos[list(robot.sphere_geom_ids)]
        e = np.abs(c[:, None] - pts[None]) - 0.5 * vox.voxel_size  # (S, N, 3)
        sd = np.linalg.norm(np.maximum(e, 0.0), axis=-1) + np.minimum(e.max(-1), 0.0) - r[:, None]
        rest[k], target[k] = sd[:, ~tgt].min(axis=1), sd[:, tgt].min(axis=1)
    return rest, target


def test_target_voxels_are_skipped_for_the_allowed_bodies_only(panda, grasp):
    prob, vox, contacts = grasp
    allowed = voxel_allow(panda, vox, contacts)
    assert 0 < allowed.sum() < panda.num_spheres
    lim = np.asarray(panda.q_limits, np.float64)
    noise = np.random.default_rng(0).normal(0.0, 1.0, (120, panda.dof)) * np.repeat([0.05, 0.15], 60)[:, None]
    qs = np.clip(np.asarray(prob.q_goal) + noise, lim[:, 0], lim[:, 1])
    rest, target = _reference(panda, vox, qs)
    ref_min = np.minimum(rest, np.where(allowed, np.inf, target)).min(axis=1)
    host = HostChecker(panda, vox, contacts)
    np.testing.assert_allclose(host.scene_distances(qs), ref_min, rtol=0, atol=1e-9)
    np.testing.assert_allclose(NumpyHostChecker(panda, vox, contacts).scene_distances(qs), ref_min, rtol=0, atol=1e-9)
    q32, a = jnp.asarray(qs, jnp.float32), jnp.asarray(allowed)
    dense = np.asarray(_voxel_states(panda, vox, q32, None, a)[1], np.float64)
    field = np.asarray(_voxel_states(panda, vox, q32, voxel_field(vox), a)[1], np.float64)
    np.testing.assert_allclose(dense, ref_min, rtol=0, atol=2e-6)
    near = ref_min < FIELD_EXACT_BELOW - 1e-3
    np.testing.assert_allclose(field[near], ref_min[near], rtol=0, atol=2e-6)
    assert np.all(field[~near] <= ref_min[~near] + 2e-6)
    # verdicts: the reference's clearance and the self pairs (the checker of free space)
    self_ok = NumpyHostChecker(panda, VoxelSet.empty(1)).states_valid(qs)
    want = (ref_min >= 0.0) & self_ok
    sure = np.abs(ref_min) > 1e-6
    got_host = host.states_valid(qs)
    got_dev = ~np.asarray(check_paths_voxels(panda, vox, q32[None], 1, None, a).waypoint_collision)[0]
    np.testing.assert_array_equal(got_host[sure], want[sure])
    np.testing.assert_array_equal(got_dev[sure], want[sure])
    # both sides of the rule occur: states valid only because the hand may touch the target, and states where
    # only a body that may not touch it enters a target cube
    plain = HostChecker(panda, vox).states_valid(qs)
    assert np.sum(got_host & ~plain) >= 10
    assert host.is_valid(np.asarray(prob.q_goal)) and not HostChecker(panda, vox).is_valid(np.asarray(prob.q_goal))
    other_in = (np.where(allowed, np.inf, target).min(axis=1) < -1e-6) & (rest.min(axis=1) > 1e-6) & self_ok
    assert other_in.sum() >= 1 and not got_host[other_in].any() and not got_dev[other_in].any()


def test_target_errors_say_what_is_allowed(panda, grasp):
    _, vox, contacts = grasp
    with pytest.raises(ConfigurationError, match="name the target voxels 'target'"):
        HostChecker(panda, vox, (("hand", "table_obj_0"),))
    with pytest.raises(ConfigurationError, match="robot body 'gripper'"):
        voxel_allow(panda, vox, (("gripper", TARGET),))
    with pytest.raises(ConfigurationError, match="need the grasp target's voxels"):
        voxel_allow(panda, vox.replace(target=None), contacts)
    with pytest.raises(SceneError, match="bool mask of shape"):
        HostChecker(panda, vox.replace(target=jnp.zeros(3, bool)))
    pad = np.asarray(vox.target).copy()
    pad[~np.asarray(vox.mask)] = True
    with pytest.raises(SceneError, match="padding rows"):
        HostChecker(panda, vox.replace(target=jnp.asarray(pad)), contacts)


def test_a_point_cloud_and_depth_images_carry_the_target():
    # two clusters, one the target's, and a cell holding points of both: that cell stays an obstacle for every body
    rng = np.random.default_rng(1)
    a = rng.uniform([0.40, 0.00, 0.20], [0.46, 0.06, 0.26], (400, 3))  # target
    b = rng.uniform([0.40, 0.20, 0.20], [0.46, 0.26, 0.26], (400, 3))
    shared = DEFAULT_GRID.centres(DEFAULT_GRID.index(a[:1])[0])  # a target cell: put a non-target point in it
    pts = np.concatenate([a, b, shared])
    mask = np.r_[np.ones(len(a), bool), np.zeros(len(b) + 1, bool)]
    vs = sensed_voxels(PointCloud(pts, target=mask))
    real = np.asarray(vs.mask)
    centres = np.asarray(vs.points)[real]
    tgt = np.asarray(vs.target)[real]
    idx = DEFAULT_GRID.index(centres)[0]
    cells_a = {tuple(i) for i in DEFAULT_GRID.index(a)[0]}
    cells_b = {tuple(i) for i in DEFAULT_GRID.index(np.concatenate([b, shared]))[0]}
    want = np.array([tuple(i) in cells_a and tuple(i) not in cells_b for i in idx])
    np.testing.assert_array_equal(tgt, want)
    assert want.sum() == len(cells_a) - 1
    # a cloud in another frame, moved by its transform, marks the same voxels
    t = np.eye(4)
    t[:3, 3] = [0.0, 0.0, 0.3]
    moved = voxels_from_points(pts - t[:3, 3], DEFAULT_GRID, len(vs.mask), transform=t, target=mask)[0]
    np.testing.assert_array_equal(np.asarray(moved.target), np.asarray(vs.target))
    # a box around the target's cluster marks the same voxels (the shared cell too: a box knows no points)
    boxed = mark_target_box(sensed_voxels(PointCloud(pts)), a.min(0) - 0.015, a.max(0) + 0.015)
    assert np.asarray(boxed.target)[real].sum() == len(cells_a)
    with pytest.raises(SceneError, match="exceeds"):
        mark_target_box(vs, a.max(0), a.min(0))
    # to_voxel_set's rule is the same: a lattice cell is the target's only if every centre in it is
    tv = to_voxel_set(np.array([[0.0, 0, 0], [0.0, 0, 0], [0.03, 0, 0]]), 4, 0.03, np.array([True, False, True]))
    assert np.asarray(tv.target)[np.asarray(tv.mask)].tolist() == [False, True]
    # depth images: a wall 1.5 m in front of one camera, the left half of the image marked; its target voxels
    # are those left of the optical axis (camera x < 0), whichever way the mask travels
    rig = ring_rig(num_ring=1, width=32, image_height=24, overhead=0.0)
    cam = rig.cameras[0]
    depth = np.full((24, 32), 1.5)
    left = np.zeros((24, 32), bool)
    left[:, :16] = True
    img = DepthImages.from_rig([depth], rig, target=left[None])
    vs = sensed_voxels(img)
    real = np.asarray(vs.mask)
    x_cam = (np.asarray(vs.points, np.float64)[real] - np.asarray(cam.position)) @ cam.rotation[:, 0]
    tgt = np.asarray(vs.target)[real]
    assert tgt.any() and (~tgt).any()
    assert np.all(x_cam[tgt] < 0.03) and np.all(x_cam[~tgt] > -0.03)
    with pytest.raises(SceneError, match=r"DepthImages: target: must be a bool mask of shape \(1, 24, 32\)"):
        DepthImages.from_rig([depth], rig, target=np.ones((1, 24, 31), bool))


def _free_of_the_true_scene(robot, prob, vox: VoxelSet, contacts, path, certified: bool = True) -> None:
    """Free of the true scene by MuJoCo's C collision at 0.001 rad, the grasp's contacts allowed; ends at the goal;
    with `certified`, certified on the voxels (what `plan` promises), else valid on the voxels at the states the
    planner checks (what `plan_ompl` promises: a discrete check at its resolution, not a certificate)."""
    path = np.asarray(path, np.float64)
    np.testing.assert_allclose(path[-1], prob.q_goal, atol=1e-6)
    states = HostChecker(robot, vox, contacts, resolution=1e-3).path_states(path)
    coll, _, _ = reference_check(robot, prob.scene, states, with_distances=False, allowed_contacts=prob.allowed_contacts)
    assert not coll.any()
    if certified:
        assert certify_path(robot, vox, path, allowed_contacts=contacts).certified
    else:
        assert HostChecker(robot, vox, contacts).path_valid(path)


def test_ompl_on_voxels_with_a_grasp_target_touches_only_the_target(panda, grasp):
    prob, vox, contacts = grasp
    # a raw RRTConnect path is valid at the states OMPL checks and may miss the continuous-time certificate by
    # microns (4.3 um seen for another seed), so its certificate is asserted for `plan` only (below)
    res = plan_ompl(panda, vox, prob.q_start, prob.q_goal, time_limit=10.0, seed=0, allowed_contacts=contacts)
    assert res.success
    _free_of_the_true_scene(panda, prob, vox, contacts, res.path, certified=False)


@pytest.mark.slow  # ~30 s on 2 cores (the tiny network's compilation for the Panda)
def test_plan_on_voxels_with_a_grasp_target_touches_only_the_target(panda, grasp, tiny_model):
    """`plan` with the tiny random network (its samples collide, so recovery plans) on the voxels reaches the
    grasp, and its path touches nothing but the target, by the hand."""
    prob, vox, contacts = grasp
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=4)
    assert warmup(panda, tiny_model, cfg=cfg, voxel_input=True, capacities=(len(vox.mask),), grasp=True) > 0.0
    res = plan(panda, vox, prob.q_start, prob.q_goal, model=tiny_model, cfg=cfg, allowed_contacts=contacts,
               time_budget=30.0)
    assert res.success, res.message
    _free_of_the_true_scene(panda, prob, vox, contacts, res.path)
    assert not plan(panda, vox, prob.q_start, prob.q_goal, model=tiny_model, cfg=cfg).success  # the goal grasps
