"""The voxel distance field (`gadget_jax.check.field`) and the checks that read it: its node values are the exact
cube distances, its bounds contain the exact distance everywhere, and the field-backed checks give the dense
pass's verdicts, and its distances wherever they are below `FIELD_EXACT_BELOW` (a lower bound above)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.field import FIELD_EXACT_BELOW, cached_field, field_bounds, voxel_field
from gadget_jax.check.samples import check_samples_packed
from gadget_jax.check.voxels import _voxel_states, check_paths_voxels, sphere_voxel_distances, voxel_state_mins
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    VoxelGrid,
    VoxelSet,
    analytic_occupancy,
    occupancy_to_voxel_set,
    surface_mask,
)
from gadget_jax.robot.arm import random_configs
from gadget_jax.scene.generate import generate_scene

FINE = VoxelGrid(lo=(-1.0425, -1.0425, -0.3225), hi=(1.0425, 1.0425, 1.3725), voxel_size=0.015)


def _surface(family: str, seed: int, grid: VoxelGrid = DEFAULT_GRID, pad: int = 0) -> VoxelSet:
    """Every surface voxel of a generated scene, then `pad` masked rows with garbage (they must not count)."""
    surf = surface_mask(analytic_occupancy(generate_scene(family, seed), grid))
    v = occupancy_to_voxel_set(surf, grid, n_max=int(surf.sum()))
    pts = np.concatenate([np.asarray(v.points), np.full((pad, 3), 0.4, np.float32)])
    mask = np.concatenate([np.asarray(v.mask), np.zeros(pad, bool)])
    return VoxelSet(points=jnp.asarray(pts), mask=jnp.asarray(mask), voxel_size=v.voxel_size)


def _exact(vox: VoxelSet, p: np.ndarray) -> np.ndarray:
    return np.asarray(sphere_voxel_distances(jnp.asarray(p, jnp.float32), jnp.zeros(len(p)), vox), np.float64)


@pytest.mark.parametrize("family,seed,grid", [("shelf", 0, DEFAULT_GRID), ("cage", 1, DEFAULT_GRID),
                                              ("bin", 2, FINE)])
def test_field_nodes_are_exact_and_its_bounds_contain_the_distance(family, seed, grid):
    vox = _surface(family, seed, grid, pad=7)
    f = voxel_field(vox)
    assert f is not None
    rng = np.random.default_rng(seed)
    G = np.array(f.values.shape)
    centres = np.asarray(vox.points, np.float64)[np.asarray(vox.mask)]
    near_node = np.round((centres - np.asarray(f.origin, np.float64)) / float(f.pitch)).astype(int)
    ii = near_node[rng.integers(0, len(centres), 6000)] + rng.integers(-14, 15, (6000, 3))  # around the cubes
    ii = np.clip(np.concatenate([ii, rng.integers(0, G, (2000, 3))]), 0, G - 1)  # and anywhere
    nodes = np.asarray(f.origin, np.float64) + ii * float(f.pitch)
    exact, val = _exact(vox, nodes), np.asarray(f.values, np.float64)[ii[:, 0], ii[:, 1], ii[:, 2]]
    below = exact < float(f.cap) - 1e-5
    assert below.sum() > 500 and (exact < 0).sum() > 0  # exercised: near, far and inside-cube nodes
    np.testing.assert_allclose(val[below], exact[below], atol=2e-6)
    assert np.all(val <= exact + 2e-6)  # clipped nodes: a lower bound
    # points anywhere, inside the lattice and beyond it (the box bound), inside cubes too
    p = np.concatenate([nodes + rng.uniform(-0.6, 0.6, nodes.shape) * float(f.pitch),
                        rng.uniform(-1.2, 1.5, (2000, 3))])
    ex = _exact(vox, p)
    lo, hi = (np.asarray(b, np.float64) for b in field_bounds(f, jnp.asarray(p, jnp.float32)))
    assert np.all(lo <= ex + 1e-6) and np.all(hi >= ex - 1e-6)
    near = ex < float(f.cap) - 2.0 * float(f.pitch)  # all 8 nodes of the cell exact: a gap of at most sqrt(3) h
    assert near.sum() > 300 and np.all((hi - lo)[near] <= np.sqrt(3.0) * float(f.pitch) + 1e-5)


def test_field_declines_what_it_cannot_hold():
    assert voxel_field(VoxelSet.empty()) is None
    rng = np.random.default_rng(0)
    off = VoxelSet(points=jnp.asarray(rng.uniform(0.2, 0.7, (50, 3)), jnp.float32), mask=jnp.ones(50, bool),
                   voxel_size=0.05)
    assert voxel_field(off) is None  # centres not on one lattice: the dense pass checks them
    vox = _surface("shelf", 0)
    # one padded node shape for scenes of one size class: the checks that read a field compile once for them
    assert voxel_field(vox).values.shape == voxel_field(_surface("bin", 1)).values.shape == (160, 160, 144)
    assert voxel_field(_surface("bin", 1, FINE)).values.shape == (160, 160, 144)
    assert cached_field(vox) is cached_field(VoxelSet(points=jnp.array(vox.points), mask=jnp.array(vox.mask),
                                                      voxel_size=vox.voxel_size))


def _near_states(robot, vox: VoxelSet, key: int, num: int) -> jnp.ndarray:
    """Random states and states near home: collisions, contacts and clear states all occur."""
    qs = np.asarray(random_configs(robot, jax.random.key(key), num))
    home = np.asarray(robot.q_home) + np.random.default_rng(key).normal(0.0, 0.35, (num, robot.dof))
    lim = np.asarray(robot.q_limits)
    return jnp.asarray(np.concatenate([qs, np.clip(home, lim[:, 0], lim[:, 1])]), jnp.float32)


@pytest.mark.parametrize("family,seed", [("shelf", 0), ("bookshelf", 2)])
def test_field_states_equal_the_dense_pass(panda, family, seed):
    """`voxel_state_mins` against the dense `_voxel_state` pass: the same verdicts, the same distances below
    `FIELD_EXACT_BELOW`, a lower bound of at least it above."""
    vox = _surface(family, seed, pad=5)
    f = voxel_field(vox)
    qs = _near_states(panda, vox, seed, 600)
    a0, s0 = (np.asarray(x) for x in _voxel_states(panda, vox, qs))
    a1, s1 = (np.asarray(x) for x in jax.jit(voxel_state_mins, static_argnums=())(panda, vox, f, qs))
    assert 50 < np.sum(s0 < 0) < len(qs) - 50 and np.sum(s0 > FIELD_EXACT_BELOW) > 20
    np.testing.assert_array_equal(a1 < 0, a0 < 0)
    near = s0 < FIELD_EXACT_BELOW
    np.testing.assert_allclose(s1[near], s0[near], atol=1e-6)
    np.testing.assert_allclose(a1[a0 < FIELD_EXACT_BELOW], a0[a0 < FIELD_EXACT_BELOW], atol=1e-6)
    assert np.all(s1[~near] <= s0[~near] + 1e-6) and np.all(s1[~near] >= FIELD_EXACT_BELOW - 1e-6)


def test_field_checks_give_the_dense_verdicts(panda):
    """`check_paths_voxels` and the packed device check with the field against without it, on paths through a
    bin (valid and colliding ones)."""
    vox = _surface("bin", 1)
    f = voxel_field(vox)
    rng = np.random.default_rng(3)
    lim = np.asarray(panda.q_limits)
    a = np.asarray(panda.q_home)
    ends = np.clip(a + rng.normal(0.0, 0.6, (12, panda.dof)), lim[:, 0], lim[:, 1])
    u = np.linspace(0.0, 1.0, 16)[None, :, None]
    paths = jnp.asarray(a[None, None] * (1 - u) + ends[:, None] * u, jnp.float32)  # (12, 16, dof)
    dense, fast = check_paths_voxels(panda, vox, paths, 4), check_paths_voxels(panda, vox, paths, 4, f)
    v0 = np.asarray(dense.valid)
    assert 0 < v0.sum() < len(v0)
    np.testing.assert_array_equal(np.asarray(fast.valid), v0)
    np.testing.assert_array_equal(np.asarray(fast.segment_collision), np.asarray(dense.segment_collision))
    d0, d1 = np.asarray(dense.min_scene_distance), np.asarray(fast.min_scene_distance)
    np.testing.assert_allclose(d1[d0 < FIELD_EXACT_BELOW], d0[d0 < FIELD_EXACT_BELOW], atol=1e-6)
    res = jnp.float32(0.02)
    p0 = check_samples_packed(panda, vox, None, paths, res, voxel_check=True, per_path=256)
    p1 = check_samples_packed(panda, vox, None, paths, res, voxel_check=True, per_path=256, field=f)
    np.testing.assert_array_equal(np.asarray(p1.valid), np.asarray(p0.valid))
    np.testing.assert_array_equal(np.asarray(p1.segment_collision), np.asarray(p0.segment_collision))
    m0, m1 = np.asarray(p0.min_distance), np.asarray(p1.min_distance)
    np.testing.assert_allclose(m1[m0 < FIELD_EXACT_BELOW], m0[m0 < FIELD_EXACT_BELOW], atol=1e-6)


def _bin_paths(panda):
    """A bin's surface voxels, their field and 8 straight paths from home, some free and some not."""
    vox = _surface("bin", 0)
    rng = np.random.default_rng(5)
    lim = np.asarray(panda.q_limits)
    a = np.asarray(panda.q_home)
    u = np.linspace(0.0, 1.0, 6)[:, None]
    paths = [(a * (1 - u) + np.clip(a + rng.normal(0.0, 1.2, panda.dof), lim[:, 0], lim[:, 1]) * u).astype(np.float32)
             for _ in range(8)]
    return vox, voxel_field(vox), paths


def test_certificate_with_the_field_equals_the_dense_one(panda, monkeypatch):
    """The host certificate of voxel paths reads the field (its per-sphere values are the dense ones below
    `FIELD_EXACT_BELOW`, lower bounds above): the same verdicts and clearances as with the dense pass."""
    import gadget_jax.check.certify as certify
    from gadget_jax.check.certify import certify_path

    vox, _, paths = _bin_paths(panda)
    with_field = [certify_path(panda, vox, p) for p in paths]
    monkeypatch.setattr(certify, "cached_field", lambda v: None)
    dense = [certify_path(panda, vox, p) for p in paths]
    assert 0 < sum(c.certified for c in dense) < len(paths)
    for c1, c0 in zip(with_field, dense, strict=True):
        assert c1.certified == c0.certified
        if c0.clearance < FIELD_EXACT_BELOW / 2:
            assert abs(c1.clearance - c0.clearance) < 1e-6


@pytest.mark.slow
def test_device_certificate_and_shortcut_with_the_field_equal_the_dense_ones(panda):
    """On the device: `certify_device` and `shortcut_device` with the field against the dense pass (the same
    verdicts and clearances, the same chords). Slow on a CPU (four compilations of the whole certificate)."""
    from gadget_jax.check.certify import certify_device, certify_path, robot_levers
    from gadget_jax.sampling.smooth import shortcut_device

    vox, f, paths = _bin_paths(panda)
    dense = [certify_path(panda, vox, p) for p in paths]
    lev, res = robot_levers(panda), jnp.float32(0.01)
    run = jax.jit(certify_device)
    for p in paths[:3]:
        d0, d1 = run(panda, vox, None, lev, jnp.asarray(p), res), run(panda, vox, None, lev, jnp.asarray(p), res, f)
        assert bool(d1.certified) == bool(d0.certified)
        if float(d0.clearance) < FIELD_EXACT_BELOW / 2:
            assert abs(float(d1.clearance) - float(d0.clearance)) < 1e-6
    short = jax.jit(shortcut_device, static_argnames=("rounds",))
    key = jax.random.key(0)
    free = [p for p, c in zip(paths, dense, strict=True) if c.certified]
    for p in free[:1]:
        s0 = short(panda, vox, None, jnp.asarray(p), key, res, rounds=2)
        s1 = short(panda, vox, None, jnp.asarray(p), key, res, rounds=2, field=f)
        np.testing.assert_array_equal(np.asarray(s1), np.asarray(s0))


def test_a_large_voxel_set_gives_the_encoder_its_subsample():
    """`plan`'s query on a `VoxelSet` of more than the encoder's voxels: the checks keep every cube, the encoder
    gets `num_points` of them (the sensed-input rule), drawn from the set; a small set is its own encoder input."""
    from gadget_jax.planning.query import _encoder_subset

    vox = _surface("shelf", 0)
    n_all = int(np.asarray(vox.mask).sum())
    enc = _encoder_subset(vox, 1024)
    assert n_all > 1024 and int(np.asarray(enc.mask).sum()) == 1024
    kept = {tuple(p) for p in np.round(np.asarray(vox.points)[np.asarray(vox.mask)], 4)}
    assert all(tuple(p) in kept for p in np.round(np.asarray(enc.points)[np.asarray(enc.mask)], 4))
    fine = _surface("bin", 1, FINE)  # off the 3 cm grid: the Morton subsample at its own edge
    sub = _encoder_subset(fine, 512)
    assert int(np.asarray(sub.mask).sum()) == 512 and sub.voxel_size == fine.voxel_size
    assert _encoder_subset(_surface("bin", 1), 4096) is None


# ---------------------------------------------------------------------------------------------
# The field built on the device (the CBF's), and its interpolation

from gadget_jax.check.field import _value_and_gradient, field_distance, field_lattice, voxel_field_device  # noqa: E402

_device_field = jax.jit(voxel_field_device)
_distance = jax.jit(field_distance)


@pytest.mark.parametrize("family,seed,grid", [("shelf", 0, DEFAULT_GRID), ("bin", 2, FINE)])
def test_device_field_equals_the_host_field_at_every_node(family, seed, grid):
    vox = _surface(family, seed, grid, pad=5)
    host, dev = voxel_field(vox), _device_field(vox)
    assert dev.values.shape == field_lattice(vox.voxel_size)[4]
    off = np.round((np.asarray(dev.origin, np.float64) - np.asarray(host.origin, np.float64)) / float(host.pitch))
    np.testing.assert_array_equal(off, 0)  # one lattice, one origin
    n = [min(a, b) for a, b in zip(host.values.shape, dev.values.shape)]
    a = np.asarray(host.values)[: n[0], : n[1], : n[2]]
    b = np.asarray(dev.values)[: n[0], : n[1], : n[2]]
    assert (b < 0).sum() > 0 and (b < float(dev.cap) - 1e-6).sum() > 1000  # inside, near and far nodes
    np.testing.assert_allclose(b, a, atol=1e-6)
    np.testing.assert_allclose(np.asarray(dev.box_lo), np.asarray(host.box_lo), atol=1e-6)
    np.testing.assert_allclose(np.asarray(dev.box_hi), np.asarray(host.box_hi), atol=1e-6)


def test_device_field_of_an_empty_set_is_far_everywhere():
    f = _device_field(VoxelSet.empty(64))
    assert np.all(np.asarray(f.values) == np.float32(f.cap))
    p = jnp.asarray([[0.3, 0.1, 0.4], [5.0, 0.0, 0.0]], jnp.float32)
    np.testing.assert_allclose(np.asarray(_distance(f, p)), float(f.cap))


def test_interpolated_distance_is_exact_at_nodes_and_within_its_convexity_bound():
    """Trilinear weights w_c sum to 1 and each node is exact, so for a 1-Lipschitz distance
    |interpolant(p) - d(p)| <= sum_c w_c |p - c| (at most sqrt(3) h); it is checked against the exact cube distance."""
    vox = _surface("cage", 1, pad=3)
    f = _device_field(vox)
    rng = np.random.default_rng(4)
    centres = np.asarray(vox.points)[np.asarray(vox.mask)]
    p = centres[rng.integers(0, len(centres), 3000)] + rng.normal(0.0, 0.04, (3000, 3))
    d = np.asarray(_distance(f, jnp.asarray(p, jnp.float32)), np.float64)
    h, o = float(f.pitch), np.asarray(f.origin, np.float64)
    u = (p - o) / h
    t = u - np.floor(u)
    bound = np.zeros(len(p))
    for c in np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)]):
        w = np.prod(np.where(c == 1, t, 1.0 - t), axis=1)
        bound += w * np.linalg.norm(p - (o + (np.floor(u) + c) * h), axis=1)
    exact = _exact(vox, p)
    near = exact < float(f.cap) - np.sqrt(3) * h  # every node of the cell below the cap: all exact
    assert near.sum() > 2000
    assert np.all(np.abs(d - exact)[near] <= bound[near] + 2e-5)
    assert np.median(np.abs(d - exact)[near]) < 1e-3
    nodes = o + np.round(u) * h
    np.testing.assert_allclose(np.asarray(_distance(f, jnp.asarray(nodes, jnp.float32))),
                               np.clip(_exact(vox, nodes), None, float(f.cap)), atol=2e-5)


def test_interpolation_gradient_is_the_derivative_of_the_interpolant():
    """The custom JVP's gradient equals central differences of the value inside cells (away from their faces),
    and is zero across the lattice's outer faces."""
    f = _device_field(_surface("shelf", 3))
    rng = np.random.default_rng(1)
    h = float(f.pitch)
    cell = rng.integers(30, 120, (400, 3))
    p = np.asarray(f.origin, np.float64) + (cell + rng.uniform(0.1, 0.9, (400, 3))) * h
    g = np.asarray(jax.jit(jax.grad(lambda x: jnp.sum(field_distance(f, x))))(jnp.asarray(p, jnp.float32)))
    vals = np.asarray(f.values, np.float64)
    fd = np.zeros_like(p)
    for k in range(3):  # the interpolant in float64 from the same nodes
        e = np.zeros(3)
        e[k] = 0.05 * h
        up = np.asarray(_value_and_gradient(vals, np.asarray(f.origin, np.float64), h, p + e)[0])
        dn = np.asarray(_value_and_gradient(vals, np.asarray(f.origin, np.float64), h, p - e)[0])
        fd[:, k] = (up - dn) / (0.1 * h)
    assert np.abs(fd).max() > 0.5  # near the boards: slopes of about one
    np.testing.assert_allclose(g, fd, atol=2e-3)
    beyond = jnp.asarray([[9.0, 0.0, 0.5]], jnp.float32)
    np.testing.assert_array_equal(np.asarray(jax.grad(lambda x: jnp.sum(field_distance(f, x)))(beyond)), 0.0)


def test_a_block_read_of_the_nodes_gives_the_corner_reads_bit_for_bit(monkeypatch):
    """`FIELD_READ = "block"` (one (2, 2, 2) slice a point) gives the same interpolated values and gradients as the
    eight corner gathers, for points inside the lattice, on node planes and beyond its faces, under jit and under a
    vmap over two fields (as the batched call reads them)."""
    from gadget_jax.check import field

    fa, fb = _device_field(_surface("shelf", 3)), _device_field(_surface("bin", 0, pad=5))
    rng = np.random.default_rng(4)
    h = float(fa.pitch)
    p = np.asarray(fa.origin, np.float64) + rng.uniform(-5, 170, (2, 300, 3)) * h
    p[:, :20] = np.asarray(fa.origin) + np.round(p[:, :20] / h) * h  # on nodes
    pts = jnp.asarray(p, jnp.float32)
    stacked = jax.tree.map(lambda a, b: jnp.stack([a, b]), fa, fb)

    def run():
        one = jax.jit(jax.value_and_grad(lambda x: jnp.sum(field_distance(fa, x))))(pts[0])
        both = jax.jit(jax.vmap(lambda f, x: jax.vmap(jax.grad(lambda y: field_distance(f, y)))(x)))(stacked, pts)
        return jax.tree.map(np.asarray, (one, both, jax.jit(jax.vmap(field_distance))(stacked, pts)))

    corners = run()
    monkeypatch.setattr(field, "FIELD_READ", "block")
    jax.clear_caches()
    try:
        block = run()
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    for a, b in zip(jax.tree.leaves(corners), jax.tree.leaves(block), strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.abs(corners[1]).max() > 0.1  # gradients that are not all zero


def test_device_field_under_vmap_equals_one_at_a_time():
    """`device_plan_batch` vmaps the field build over queries: a batch of two sets gives each set's own field."""
    a, b = _surface("bin", 0, pad=5), _surface("spheres", 1)
    n = max(a.points.shape[0], b.points.shape[0])
    pad = lambda v: VoxelSet(points=jnp.pad(v.points, ((0, n - v.points.shape[0]), (0, 0))),  # noqa: E731
                             mask=jnp.pad(v.mask, (0, n - v.mask.shape[0])), voxel_size=v.voxel_size)
    a, b = pad(a), pad(b)
    both = jax.jit(jax.vmap(voxel_field_device))(jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b))
    for k, v in enumerate((a, b)):
        one = _device_field(v)
        np.testing.assert_array_equal(np.asarray(both.values[k]), np.asarray(one.values))
        np.testing.assert_array_equal(np.asarray(both.origin[k]), np.asarray(one.origin))
