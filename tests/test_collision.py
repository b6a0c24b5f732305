"""Collision checking: analytic distances, gradients, MuJoCo parity, path semantics, bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ARMS_DEFAULT_SUITE

from gadget_jax.check.device import check_paths, state_distances
from gadget_jax.check.geometry import boxes_sdf, cylinders_sdf, point_box_sdf, point_cylinder_sdf, point_sphere_sdf
from gadget_jax.check.host import HostChecker
from gadget_jax.check.reference import check_states_mjx, reference_check
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import ROBOT_NAMES, random_configs
from gadget_jax.scene.arrays import scene_arrays
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import FAMILIES, generate_scene

EYE = jnp.eye(3)


def test_point_box_sdf_analytic():
    pos, half = jnp.array([1.0, 0.0, 0.0]), jnp.array([0.5, 0.2, 0.1])
    pts = jnp.array([[2.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.05], [1.8, 0.5, 0.0]])
    want = [0.5, -0.1, -0.05, np.hypot(0.3, 0.3)]
    np.testing.assert_allclose(point_box_sdf(pts, pos, EYE, half), want, atol=1e-6)
    # rotated 90 degrees about z: the long axis now points along y
    rot = jnp.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(point_box_sdf(jnp.array([1.0, 0.7, 0.0]), pos, rot, half), 0.2, atol=1e-6)


def test_point_cylinder_sdf_analytic():
    pos, r, h = jnp.zeros(3), 0.1, 0.3
    pts = jnp.array([[0.5, 0.0, 0.0], [0.0, 0.0, 0.5], [0.0, 0.0, 0.0], [0.4, 0.0, 0.7], [0.05, 0.0, 0.0]])
    want = [0.4, 0.2, -0.1, np.hypot(0.3, 0.4), -0.05]
    np.testing.assert_allclose(point_cylinder_sdf(pts, pos, EYE, r, h), want, atol=1e-6)


def _random_frames(key, k):
    """k random rotations (QR of Gaussian matrices, det +1) and positions."""
    a = jax.random.normal(key, (k, 3, 3))
    q, r = jnp.linalg.qr(a)
    q = q * jnp.sign(jnp.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q = q * jnp.sign(jnp.linalg.det(q))[:, None, None]
    return jax.random.uniform(jax.random.fold_in(key, 1), (k, 3), minval=-0.5, maxval=0.5), q


@pytest.mark.parametrize("form", ["matmul", "elementwise"])
def test_all_primitive_sdfs_equal_the_single_primitive_ones(form, monkeypatch):
    """boxes_sdf / cylinders_sdf (the checker's fast layout, in either `geometry.LOCAL_FORM`) give point_box_sdf /
    point_cylinder_sdf for every (point, primitive) pair: points inside, outside, near faces, edges and corners; the
    elementwise form's program holds no dot."""
    from gadget_jax.check import geometry

    monkeypatch.setattr(geometry, "LOCAL_FORM", form)
    key = jax.random.key(5)
    pos, rot = _random_frames(key, 6)
    half = jax.random.uniform(jax.random.fold_in(key, 2), (6, 3), minval=0.02, maxval=0.3)
    pts = jax.random.uniform(jax.random.fold_in(key, 3), (4, 50, 3), minval=-0.8, maxval=0.8)  # batch dims
    want = jax.jit(point_box_sdf)(pts[..., None, :], pos, rot, half)  # (4, 50, 6); jitted: eager ops cost ~10 s
    assert float(jnp.mean(want < 0)) > 0.01  # some points inside
    np.testing.assert_allclose(jax.jit(boxes_sdf)(pts, pos, rot, half), want, atol=1e-6)
    rad, hl = half[:, 0], half[:, 1]
    want = jax.jit(point_cylinder_sdf)(pts[..., None, :], pos, rot, rad, hl)
    np.testing.assert_allclose(jax.jit(cylinders_sdf)(pts, pos, rot, rad, hl), want, atol=1e-6)
    # degenerate points (centre, on the axis) keep finite gradients
    for f, args in ((boxes_sdf, (half,)), (cylinders_sdf, (rad, hl))):
        g = jax.grad(lambda x, f=f, args=args: jnp.sum(f(x, pos, rot, *args)))(pos)
        assert np.all(np.isfinite(np.asarray(g)))
        text = jax.jit(lambda x, f=f, args=args: f(x, pos, rot, *args)).lower(pts).as_text()
        assert ("dot_general" in text) == (form == "matmul"), form


@pytest.mark.parametrize("fn,args", [
    (point_sphere_sdf, (jnp.zeros(3), 0.1)),
    (point_box_sdf, (jnp.zeros(3), EYE, jnp.array([0.1, 0.1, 0.1]))),
    (point_cylinder_sdf, (jnp.zeros(3), EYE, 0.1, 0.2)),
])
def test_sdf_gradients_finite_at_degenerate_points(fn, args):
    # coincident with the centre, on an edge, on a corner, on the axis outside
    for p in ([0.0, 0.0, 0.0], [0.1, 0.1, 0.0], [0.1, 0.1, 0.1], [0.0, 0.0, 0.5]):
        g = jax.grad(lambda x: fn(x, *args))(jnp.array(p))
        assert np.all(np.isfinite(np.asarray(g))), (fn.__name__, p, g)


def test_distance_gradient_matches_finite_differences(panda):
    scene = generate_scene("shelf", 3)
    a = scene_arrays(scene)
    f = jax.jit(lambda q: jnp.sum(jax.nn.softplus(-20 * state_distances(panda, a, q)[0])))
    q = jnp.asarray(panda.q_home) + jnp.linspace(-0.3, 0.3, panda.dof)
    eps, eye = 1e-3, jnp.eye(panda.dof)
    fd = (jax.vmap(f)(q + eps * eye) - jax.vmap(f)(q - eps * eye)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(jax.grad(f)(q)), np.asarray(fd), rtol=2e-2, atol=2e-3)


CAPACITY = (16, 16, 8)  # one padded shape for every family: one compilation per robot


def _parity(robot, scene, num):
    qs = np.asarray(random_configs(robot, jax.random.key(7), num))
    coll, d_scene, d_self = reference_check(robot, scene, qs)
    a = scene_arrays(scene, CAPACITY)
    ds, dself = jax.jit(jax.vmap(lambda q: state_distances(robot, a, q)))(jnp.asarray(qs))
    ds, dself = np.asarray(ds).min(1), np.asarray(dself).min(1) if robot.self_pairs.shape[0] else np.inf
    np.testing.assert_allclose(ds, d_scene, atol=1e-4)
    np.testing.assert_allclose(dself, d_self, atol=1e-4)
    mine = (ds < 0) | (dself < 0)
    # MuJoCo never collides two world-welded bodies: the base spheres are checked only by us, and
    # generated scenes keep clear of them, so the verdicts must agree exactly
    np.testing.assert_array_equal(mine, coll)
    res = check_paths(robot, a, qs[:, None, :])
    np.testing.assert_array_equal(res.waypoint_collision[:, 0], coll)
    return coll.mean()


@pytest.mark.parametrize("name", ARMS_DEFAULT_SUITE)
def test_verdicts_and_distances_equal_mujoco(robots, name):
    rates = [_parity(robots[name], generate_scene(family, 11), 60) for family in FAMILIES]
    assert max(rates) > 0.0  # the comparison saw collisions, not only free states


@pytest.mark.slow
@pytest.mark.parametrize("name", ROBOT_NAMES)
@pytest.mark.parametrize("family", FAMILIES)
def test_verdicts_equal_mujoco_500_states(robots, name, family):
    rates = [_parity(robots[name], generate_scene(family, seed), 500) for seed in (21, 22)]
    assert max(rates) > 0.0  # the comparison saw collisions, not only free states


def test_mjx_cross_check_fixture(arm2, one_sphere):
    qs = np.asarray(random_configs(arm2, jax.random.key(3), 64))
    mjx_coll = check_states_mjx(arm2, one_sphere, qs)
    res = check_paths(arm2, one_sphere, qs[:, None, :])
    np.testing.assert_array_equal(mjx_coll, res.waypoint_collision[:, 0])
    assert 0 < mjx_coll.sum() < len(qs)


@pytest.mark.slow
def test_mjx_cross_check_panda(panda):
    scene = generate_scene("spheres", 5)
    qs = np.asarray(random_configs(panda, jax.random.key(4), 32))
    np.testing.assert_array_equal(check_states_mjx(panda, scene, qs), reference_check(panda, scene, qs, with_distances=False)[0])


def test_segment_collision_between_free_waypoints(arm2):
    # a ball on the circle swept by link2's sphere: both waypoints are clear, the motion between is not
    scene = parse_scene({"obstacles": [{"type": "sphere", "position": [0.0, 0.62, 0.1], "radius": 0.03}]})
    path = np.array([[0.6, 0.0], [2.2, 0.0]])
    res = check_paths(arm2, scene, path)
    assert not res.waypoint_collision.any()
    assert res.segment_collision.tolist() == [True]
    assert not res.valid
    assert res.min_distance < 0
    coarse = check_paths(arm2, scene, path, resolution=10.0)  # one state per segment: misses it
    assert coarse.valid
    assert not HostChecker(arm2, scene).path_valid(path)


def test_empty_scene_and_limits(arm2):
    empty = parse_scene({"obstacles": []})
    path = np.array([[0.0, 0.0], [1.0, 1.0]])
    res = check_paths(arm2, empty, path)
    assert res.valid and res.within_limits and np.isinf(res.min_scene_distance)
    out = check_paths(arm2, empty, np.array([[0.0, 0.0], [3.0, 0.0]]))  # j1 limit is 2.5
    assert not out.valid and not out.within_limits


def test_allowed_contacts_are_honoured(arm2):
    # at q = 0 link2's sphere is at (0.4 + 0.2 cos 45deg, 0.2 sin 45deg, 0.1): the can sits on it
    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "can", "position": [0.54, 0.14, 0.1], "radius": 0.05}]})
    q = np.array([[0.0, 0.0]])
    assert not check_paths(arm2, scene, q).valid
    allowed = (("link2", "can"),)
    assert check_paths(arm2, scene, q, allowed_contacts=allowed).valid
    assert HostChecker(arm2, scene, allowed).is_valid(q[0])
    assert not reference_check(arm2, scene, q, allowed)[0][0]
    with pytest.raises(ConfigurationError, match="obstacle"):
        check_paths(arm2, scene, q, allowed_contacts=(("link2", "nope"),))


def test_the_chunked_pass_equals_the_dense_pass(panda):
    """The CPU's chunked obstacle pass (empty chunks skipped) gives the dense pass's distances to float32 rounding
    (the local-frame products are blocked differently: measured 6e-8 m; `check.certify.CERT_EPS` = 1e-6 m covers
    it) and the same verdicts: on a scene with every obstacle type at the standard capacity, with an allowed
    contact and with a slot mask that has holes (a chunk with no filled slot between filled ones)."""
    from gadget_jax.check.device import allow_mask, sphere_scene_distances
    from gadget_jax.robot.arm import fk_spheres
    from gadget_jax.scene.primitives import Scene

    scene = Scene(generate_scene("tabletop", 3).obstacles + generate_scene("spheres", 3).obstacles)
    a = scene_arrays(scene)
    allow = allow_mask(panda, scene, a, (("hand", scene.obstacle_names()[0]),))
    holes = a.replace(box_mask=a.box_mask.at[:8].set(False), cyl_mask=a.cyl_mask.at[1].set(False))
    qs = jnp.asarray(random_configs(panda, jax.random.key(3), 256))
    for arrays, al in ((a, None), (a, allow), (holes, allow)):
        def d(q, chunked, arrays=arrays, al=al):
            return sphere_scene_distances(fk_spheres(panda, q), panda.sphere_radius, arrays, al, chunked=chunked)
        dense = jax.jit(jax.vmap(lambda q: d(q, False)))(qs)
        chunked = jax.jit(jax.vmap(lambda q: d(q, True)))(qs)
        chunked, dense = np.asarray(chunked), np.asarray(dense)
        np.testing.assert_allclose(chunked, dense, rtol=0, atol=2e-7)
        far = np.abs(dense) > 2e-7
        np.testing.assert_array_equal(chunked[far] < 0, dense[far] < 0)
        assert np.isfinite(dense).all() and (dense < 0).any()


def test_voxel_cube_distances_equal_the_box_distance_of_each_cube():
    """`sphere_voxel_distances` (axis by axis on (S, N) arrays) equals the minimum over the cubes of the box signed
    distance (`point_box_sdf`, identity rotation, half extents voxel_size / 2) minus the radius, on random
    centres inside, near and far from a random voxel set with masked rows."""
    from gadget_jax.check.voxels import sphere_voxel_distances
    from gadget_jax.perception.voxels import VoxelSet

    rng = np.random.default_rng(4)
    h = 0.03
    pts = (np.round(rng.uniform(-0.3, 0.3, (64, 3)) / h) * h).astype(np.float32)
    mask = rng.uniform(size=64) < 0.8
    vox = VoxelSet(points=jnp.asarray(pts), mask=jnp.asarray(mask), voxel_size=h)
    centres = np.concatenate([pts[:8] + rng.uniform(-0.01, 0.01, (8, 3)), rng.uniform(-0.4, 0.4, (56, 3))])
    radii = rng.uniform(0.0, 0.05, 64)
    got = np.asarray(sphere_voxel_distances(jnp.asarray(centres, jnp.float32), jnp.asarray(radii, jnp.float32), vox))
    box = point_box_sdf(jnp.asarray(centres, jnp.float32)[:, None], jnp.asarray(pts)[None], jnp.eye(3)[None, None],
                        jnp.full((1, 64, 3), h / 2, jnp.float32))
    want = np.min(np.where(mask[None], np.asarray(box), np.inf), axis=1) - radii
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-7)
    assert (got < 0).any() and (got > 0).any()


def test_ordinary_scenes_of_every_family_share_one_compilation_of_the_check(panda):
    """Every family's scenes pad to the standard capacity, so after the first scene the state check compiles
    no more, whatever the obstacle counts (the first test problem of each of the eight families; they hold
    0-16 spheres, 4-12 boxes and 0-11 cylinders)."""
    import gadget_jax as gj
    from gadget_jax.check.device import _check_states_jit

    families = ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf")
    probs = [gj.load_problems(f"data/testsets/panda_{f}.json.gz")[0] for f in families]
    path = np.stack([probs[0].q_start, probs[0].q_goal])
    check_paths(panda, probs[0].scene, path, resolution=0.05)
    before = _check_states_jit._cache_size()
    for p in probs[1:]:
        check_paths(panda, p.scene, np.stack([p.q_start, p.q_goal]), resolution=0.05,
                    allowed_contacts=p.allowed_contacts)
    assert _check_states_jit._cache_size() == before


def test_host_checker_equals_check_paths(panda):
    scene = generate_scene("bin", 4)
    qs = np.asarray(random_configs(panda, jax.random.key(5), 300))
    hc = HostChecker(panda, scene)
    host = np.array([not hc.is_valid(q) for q in qs])
    res = check_paths(panda, scene, qs[:, None, :])
    np.testing.assert_array_equal(host, res.waypoint_collision[:, 0])
    d = np.array([hc.distances(q) for q in qs])
    a = scene_arrays(scene)
    ds, dself = jax.jit(jax.vmap(lambda q: state_distances(panda, a, q)))(jnp.asarray(qs))
    np.testing.assert_allclose(d[:, 0], np.asarray(ds).min(1), atol=1e-5)
    np.testing.assert_allclose(d[:, 1], np.asarray(dself).min(1), atol=1e-5)


@pytest.mark.parametrize("checker", ["compiled", "numpy"])
def test_host_checker_batches_states_and_chunks_motions(panda, checker):
    """states_valid equals check_paths' waypoint verdicts on a scene with every obstacle type and an
    allowed contact, out-of-limit states included; motion_valid equals every interpolated state's
    is_valid, over motions of 1 to 5 of the numpy checker's chunks (MOTION_CHUNK states). For both
    checkers: the compiled HostChecker and its reference NumpyHostChecker."""
    from gadget_jax.check.host_numpy import MOTION_CHUNK, NumpyHostChecker

    base = generate_scene("bin", 4).obstacles
    scene = parse_scene({"obstacles": [
        {"type": "cylinder", "name": "post", "position": [0.45, -0.2, 0.35], "quaternion": [0.9239, 0.3827, 0.0, 0.0],
         "radius": 0.06, "half_length": 0.25},
        {"type": "sphere", "name": "ball", "position": [0.3, 0.35, 0.55], "radius": 0.12}]})
    scene = type(scene)(base + scene.obstacles)
    allowed = (("link7", "ball"),)
    hc = (HostChecker if checker == "compiled" else NumpyHostChecker)(panda, scene, allowed)
    lim = np.asarray(panda.q_limits)
    qs = np.asarray(random_configs(panda, jax.random.key(9), 400), np.float64)
    qs[::50, 0] = lim[0, 1] + 0.01  # out of limits
    got = hc.states_valid(qs)
    assert 0.2 < got.mean() < 0.9 and not got[::50].any()
    res = check_paths(panda, scene, qs[:, None, :], allowed_contacts=allowed)
    np.testing.assert_array_equal(~got, res.waypoint_collision[:, 0] | ~res.within_limits)
    assert [hc.is_valid(q) for q in qs[:40]] == got[:40].tolist()
    nan = np.where(np.arange(panda.dof) == 2, np.nan, qs[got][0])
    assert not hc.is_valid(nan) and not hc.states_valid(nan[None])[0]  # NaN is never valid
    rng = np.random.default_rng(2)
    verdicts = []
    for k in range(40):
        q0 = qs[k] if got[k] else qs[np.flatnonzero(got)[k]]
        q1 = np.clip(q0 + rng.normal(0, 0.01 * MOTION_CHUNK * (1 + k % 5) / 2, panda.dof), lim[:, 0], lim[:, 1])
        n = max(1, int(np.ceil(np.max(np.abs(q1 - q0)) / hc.resolution - 1e-9)))  # written out: the oracle
        states = hc.motion_states(q0, q1)
        assert len(states) == n + 1 and np.max(np.abs(np.diff(states, axis=0))) <= hc.resolution + 1e-12
        np.testing.assert_allclose(states[[0, -1]], [q0, q1], atol=1e-12)
        want = all(hc.is_valid(q0 + (q1 - q0) * (i / n)) for i in range(n + 1))
        assert hc.motion_valid(q0, q1) == want, k
        verdicts.append(want)
    assert 0 < sum(verdicts) < len(verdicts)  # both outcomes occur


def test_check_paths_bad_input(arm2, one_sphere):
    with pytest.raises(ConfigurationError, match="expected shape"):
        check_paths(arm2, one_sphere, np.zeros((2, 5, 3)))
    bad = np.zeros((1, 3, 2))
    bad[0, 1, 1] = np.nan
    with pytest.raises(ConfigurationError, match="non-finite"):
        check_paths(arm2, one_sphere, bad)
    with pytest.raises(ConfigurationError, match="resolution"):
        check_paths(arm2, one_sphere, np.zeros((1, 3, 2)), resolution=0.0)


def test_batched_equals_single(arm2, one_sphere):
    paths = np.asarray(random_configs(arm2, jax.random.key(6), 5 * 8)).reshape(5, 8, 2)
    batch = check_paths(arm2, one_sphere, paths)
    for b in range(5):
        single = check_paths(arm2, one_sphere, paths[b])
        assert single.valid == batch.valid[b]
        np.testing.assert_array_equal(single.segment_collision, batch.segment_collision[b])
        np.testing.assert_allclose(single.min_distance, batch.min_distance[b], atol=1e-6)
