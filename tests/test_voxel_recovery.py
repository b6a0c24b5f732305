"""Planning and recovery on sensed geometry: `HostChecker` of a `VoxelSet` equals the device voxel check
(`check_paths_voxels`, `sphere_voxel_distances`) state by state, surface voxels that cover a scene never pass a
state the exact scene check fails (for spheres from outside), and `plan` on a `VoxelSet` recovers when every
sample collides, with a path free of the voxel cubes at 0.001 rad and of the true scene by MuJoCo's collision."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.certify import certify_path
from gadget_jax.check.host import HostChecker
from gadget_jax.check.host_numpy import NumpyHostChecker
from gadget_jax.check.reference import reference_check
from gadget_jax.check.voxels import check_paths_voxels, sphere_voxel_distances
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    VoxelSet,
    analytic_occupancy,
    occupancy_to_voxel_set,
    scene_voxels,
    surface_mask,
)
from gadget_jax.planning.ompl import plan_ompl
from gadget_jax.planning.plan import PlanStatus, plan
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.robot.arm import fk_spheres, random_configs
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import generate_scene


def _states(robot, key: int, num: int) -> np.ndarray:
    """Random states and states near home (both verdicts occur near obstacles), float64."""
    qs = np.asarray(random_configs(robot, jax.random.key(key), num), np.float64)
    home = np.asarray(robot.q_home) + np.random.default_rng(key).normal(0.0, 0.3, (num // 4, robot.dof))
    lim = np.asarray(robot.q_limits, np.float64)
    return np.concatenate([qs, np.clip(home, lim[:, 0], lim[:, 1])])


def _off_lattice(key: int) -> VoxelSet:
    """Cubes of 5 cm at random points in front of the Panda, not on a lattice, with masked rows between real ones."""
    rng = np.random.default_rng(key)
    pts = rng.uniform([0.2, -0.5, 0.0], [0.7, 0.5, 0.8], (300, 3)).astype(np.float32)
    mask = rng.uniform(size=300) < 0.7
    pts[~mask] = 0.0  # padding rows at the origin, inside the base: they must not count
    return VoxelSet(points=jnp.asarray(pts), mask=jnp.asarray(mask), voxel_size=0.05)


@pytest.fixture(scope="module")
def device_voxel_check(panda):
    """(voxels, states (n, dof) within the limits) -> (device verdicts, device scene distances), float32: the
    states as the waypoints of one path of `check_paths_voxels` (one substep: its waypoint verdicts are theirs)."""
    one = lambda v, q: jnp.min(sphere_voxel_distances(fk_spheres(panda, q), panda.sphere_radius, v))  # noqa: E731
    dist = jax.jit(lambda v, qs: jax.lax.map(lambda q: one(v, q), qs, batch_size=32))

    def run(vox: VoxelSet, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        q32 = jnp.asarray(qs, jnp.float32)
        valid = ~np.asarray(check_paths_voxels(panda, vox, q32[None], 1).waypoint_collision)[0]
        return valid, np.asarray(dist(vox, q32), np.float64)

    return run


@pytest.mark.parametrize("case", ["shelf", "bin", "off_lattice"])
def test_host_checker_on_voxels_equals_the_device_voxel_check(panda, device_voxel_check, case):
    """Verdicts equal away from contact (|d| >= 1e-6 m over the cubes and the self pairs), distances within 1e-6 m;
    the compiled checker (cubes in chunks) equals the numpy reference (the cubes as boxes): verdicts exactly,
    distances to 1e-12 m."""
    vox = _off_lattice(3) if case == "off_lattice" else scene_voxels(generate_scene(case, 2), n_max=1024)
    qs = _states(panda, 11, 800)
    hc = HostChecker(panda, vox)
    got = hc.states_valid(qs)
    want, d_dev = device_voxel_check(vox, qs)
    d_host = hc.scene_distances(qs)
    np.testing.assert_allclose(d_host, d_dev, rtol=0, atol=1e-6)
    free_space = NumpyHostChecker(panda, VoxelSet.empty(1))
    d_self = np.array([free_space.distances(q)[1] for q in qs])
    far = np.minimum(np.abs(d_host), np.abs(d_self)) >= 1e-6
    assert far.mean() > 0.99 and 0.1 < got.mean() < 0.95, (far.mean(), got.mean())
    assert (d_host < 0).mean() > 0.05  # the cubes, not only the self pairs, make states invalid
    np.testing.assert_array_equal(got[far], want[far])
    ref, few = NumpyHostChecker(panda, vox), qs[::16]  # the numpy reference holds (n, S, cubes, 3) arrays: a few
    np.testing.assert_array_equal(got[::16], ref.states_valid(few))
    np.testing.assert_allclose(d_host[::16], [ref.distances(q)[0] for q in few], rtol=0, atol=1e-12)


@pytest.mark.parametrize("family,seed", [("spheres", 1), ("bin", 0), ("shelf", 3), ("tabletop", 0), ("cage", 1)])
def test_surface_voxels_covering_a_scene_never_pass_a_colliding_state(panda, family, seed):
    """Every analytic surface voxel of a generated scene, as cubes. They hold the boundary of the occupied cubes,
    which hold the obstacles, so a sphere that overlaps an obstacle meets a surface cube unless its centre lies in
    an interior cube (thick solid, all six neighbours occupied): a state the exact check fails, the voxel check
    fails too, and, with every centre outside the obstacles as well, its distance to the cubes is at most the
    exact one (they over-approximate by up to a voxel)."""
    scene = generate_scene(family, seed)
    occ = analytic_occupancy(scene)
    surf = surface_mask(occ)
    vox = occupancy_to_voxel_set(surf, DEFAULT_GRID, n_max=int(surf.sum()))
    inner = occupancy_to_voxel_set(occ & ~surf, DEFAULT_GRID, n_max=max(1, int((occ & ~surf).sum())))
    qs = _states(panda, 100 + seed, 2400)
    point = panda.replace(sphere_radius=jnp.zeros_like(panda.sphere_radius))  # a centre's distance
    clear = HostChecker(point, inner).scene_distances(qs) > 0.0  # no centre in an interior cube
    hc_exact, hc_vox = HostChecker(panda, scene), HostChecker(panda, vox)
    d_exact, d_vox = hc_exact.scene_distances(qs), hc_vox.scene_distances(qs)
    assert np.sum((d_exact < 0) & clear) > 50, family  # exercised: scene collisions, not only self ones
    exact, voxel = hc_exact.states_valid(qs), hc_vox.states_valid(qs)
    assert not np.any(voxel & ~exact & clear), (family, int(np.sum(voxel & ~exact & clear)))
    out = clear & (HostChecker(point, scene).scene_distances(qs) >= 0.0)
    assert np.all(d_vox[out] <= d_exact[out] + 1e-9)


# -------------------------------------------------------------------------------------------
# plan() on voxels: the 2-link arm with the tiny random network, whose samples collide with a ball's voxels


Q_START = np.array([-0.3, 0.2], np.float32)
Q_GOAL = np.array([1.8, -0.4], np.float32)


@pytest.fixture(scope="module")
def ball():
    """A ball in arm2's sweep from Q_START to Q_GOAL; its 34 surface voxels fit the tiny model's 64 points."""
    return parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.3, 0.3, 0.1], "radius": 0.045}]})


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=4)


def _free_of(robot, vox: VoxelSet, scene, path: np.ndarray, resolution: float) -> tuple[bool, bool, bool]:
    """(free of the voxel cubes on the host, on the device, free of the true scene by MuJoCo's C collision), every
    state at `resolution` rad."""
    hc = HostChecker(robot, vox, resolution=resolution)
    states = hc.path_states(path)
    seg = np.abs(np.diff(path, axis=0)).max()
    dev = check_paths_voxels(robot, vox, jnp.asarray(path[None], jnp.float32), int(np.ceil(seg / resolution)))
    coll, _, _ = reference_check(robot, scene, states, with_distances=False)
    return hc.path_valid(path), bool(np.asarray(dev.valid)[0]), not coll.any()


def test_plan_on_voxels_recovers_when_every_sample_collides(arm2, ball, tiny_model, cfg):
    vox = scene_voxels(ball, n_max=tiny_model.cfg.encoder.num_points)
    assert int(np.asarray(vox.mask).sum()) == 34  # not subsampled: the cubes cover the ball
    pure = plan(arm2, vox, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, recover=False)
    assert pure.status is PlanStatus.NO_VALID_SAMPLE and not pure.samples.valid.any()
    for recovery, sources in ((None, ("repaired", "fallback")), (RecoveryConfig(num_repair=0), ("fallback",))):
        res = plan(arm2, vox, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=30.0, recovery=recovery)
        assert res.success and res.source in sources, res.message
        assert "recovery needs a Scene" not in res.message
        np.testing.assert_array_equal(res.path[0], Q_START)
        np.testing.assert_array_equal(res.path[-1], Q_GOAL)
        assert all(_free_of(arm2, vox, ball, res.path, 1e-3))
        assert certify_path(arm2, vox, res.path).certified and certify_path(arm2, ball, res.path).certified
        assert res.certified_clearance > 0.0 and res.clearance > 0.0
        assert res.timings["repair_s"] + res.timings["fallback_s"] > 0.0


def test_plan_ompl_and_the_checkers_take_voxels(arm2, ball):
    vox = scene_voxels(ball, n_max=64)
    res = plan_ompl(arm2, vox, Q_START, Q_GOAL, time_limit=5.0, seed=3)
    assert res.success and HostChecker(arm2, vox).path_valid(res.path)
    with pytest.raises(ConfigurationError, match="name the target voxels 'target'"):  # voxels have no names
        HostChecker(arm2, vox, (("link2", "ball"),))
    with pytest.raises(ConfigurationError, match="need the grasp target's voxels"):  # and this set no target
        plan_ompl(arm2, vox, Q_START, Q_GOAL, allowed_contacts=(("link2", "target"),))
    empty = VoxelSet.empty(16)
    assert HostChecker(arm2, empty).is_valid(Q_START) and np.isinf(HostChecker(arm2, empty).scene_distances(Q_START))
