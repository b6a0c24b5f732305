"""CBF guidance: barrier values, loss vs the definition, gradients, masking, empty sets, a step lowers L_CBF."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check import device as collision
from gadget_jax.check import voxels as check_voxels
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import fk_spheres
from gadget_jax.sampling import cbf as guidance
from gadget_jax.sampling.cbf import GuideParams, clip_step, voxel_radius

# jitted once here: eager JAX dispatches op by op, which is slow through the unrolled FK
cbf_barrier = jax.jit(guidance.cbf_barrier)
cbf_grad = jax.jit(guidance.cbf_grad)
cbf_loss = jax.jit(guidance.cbf_loss)
cbf_loss_reference = jax.jit(guidance.cbf_loss_reference)
cbf_step = jax.jit(guidance.cbf_step)
sphere_voxel_distances = jax.jit(check_voxels.sphere_voxel_distances)
cbf_grad_reference = jax.jit(jax.grad(guidance.cbf_loss_reference, argnums=2))
cbf_grad_x_t = jax.jit(jax.grad(guidance.cbf_loss, argnums=1))
fk = jax.jit(fk_spheres)
fk_path = jax.jit(lambda robot, x: jax.vmap(lambda q: fk_spheres(robot, q))(x))

N_MAX = 16
G = GuideParams.create(lambda_cfg=1.0, lambda_cbf=1.0, eps=0.02, alpha_cbf=0.2)


def make_voxels(points, n_max: int = N_MAX, fill=0.0) -> VoxelSet:
    p = np.full((n_max, 3), fill, np.float32)
    p[: len(points)] = points
    return VoxelSet(points=jnp.asarray(p), mask=jnp.arange(n_max) < len(points), voxel_size=0.03)


def arm2_point(arm2, q, sphere: int) -> np.ndarray:
    return np.asarray(fk(arm2, jnp.asarray(q, jnp.float32))[sphere])


@pytest.fixture(scope="module")
def violating(arm2):
    """x_t keeps the arm's outer sphere 0.12 m from a voxel; x_prev swings it to 0.05 m (h < 0 there)."""
    q_t = np.array([[0.0, 0.0], [0.3, 0.2], [0.6, 0.3], [1.8, 0.3]], np.float32)  # (T = 4, 2)
    target = arm2_point(arm2, q_t[2] + np.array([0.35, 0.0]), 3)  # where sphere 3 goes if j1 moves more
    x_prev = q_t.copy()
    x_prev[1:3, 0] += 0.3
    vox = make_voxels([target + [0.0, 0.0, 0.05], target + [0.0, 0.05, 0.05], [2.0, 2.0, 2.0]])
    return jnp.asarray(q_t), jnp.asarray(x_prev), vox


def test_barrier_matches_definition(arm2, violating):
    x_t, _, vox = violating
    h = np.asarray(cbf_barrier(arm2, x_t, vox, G))  # (T, S, N)
    assert h.shape == (4, arm2.num_spheres, N_MAX)
    r_vox = math.sqrt(3) / 2 * 0.03
    assert voxel_radius(0.03) == pytest.approx(r_vox)
    centres = np.asarray(fk_path(arm2, x_t), np.float64)
    for k in range(4):
        c = centres[k]
        for s in range(arm2.num_spheres):
            for o in range(3):
                d2 = np.sum((c[s] - np.asarray(vox.points[o], np.float64)) ** 2)
                want = d2 - (0.02 + float(arm2.sphere_radius[s]) + r_vox) ** 2
                assert h[k, s, o] == pytest.approx(want, abs=2e-6)


@pytest.mark.parametrize("alpha", [0.2, 1.0])  # 1.0 takes the branch that skips h(x_t)
def test_loss_and_grad_match_plain_autodiff_of_the_definition(arm2, violating, alpha):
    x_t, x_prev, vox = violating
    args = (arm2, x_t, x_prev, vox, G.replace(alpha_cbf=jnp.float32(alpha)))
    assert float(cbf_loss(*args)) > 0.0
    # the reference takes explicit differences; cbf_loss the |p|^2 + |o|^2 - 2 p.o form (float32 cancellation)
    np.testing.assert_allclose(cbf_loss(*args), cbf_loss_reference(*args), rtol=3e-5)
    np.testing.assert_allclose(cbf_grad(*args), cbf_grad_reference(*args), rtol=1e-4, atol=1e-9)
    # x_t is a constant: no gradient flows into it
    np.testing.assert_array_equal(cbf_grad_x_t(*args), 0.0)


def test_grad_matches_finite_differences(arm2, violating):
    x_t, x_prev, vox = violating
    loss = lambda b: cbf_loss(arm2, x_t, b, vox, G)  # noqa: E731
    g = np.asarray(cbf_grad(arm2, x_t, x_prev, vox, G))
    h = 1e-3
    for k, j in [(1, 0), (1, 1), (2, 0), (2, 1)]:
        e = jnp.zeros_like(x_prev).at[k, j].set(h)
        fd = (float(loss(x_prev + e)) - float(loss(x_prev - e))) / (2 * h)
        assert g[k, j] == pytest.approx(fd, rel=2e-2, abs=1e-7), (k, j)


def test_one_cbf_step_lowers_loss_and_raises_negative_h(arm2, violating):
    x_t, x_prev, vox = violating
    h_prev = np.asarray(cbf_barrier(arm2, x_prev, vox, G))[..., :3]
    assert h_prev.min() < 0.0  # the hand-built case violates
    l0 = float(cbf_loss(arm2, x_t, x_prev, vox, G))
    gnorm = float(jnp.max(jnp.abs(cbf_grad(arm2, x_t, x_prev, vox, G))))
    step = G.replace(lambda_cbf=jnp.float32(0.02 / gnorm))  # moves the worst joint by 0.02 rad
    x_new = cbf_step(arm2, x_t, x_prev, vox, step)
    assert float(cbf_loss(arm2, x_t, x_new, vox, step)) < l0
    h_new = np.asarray(cbf_barrier(arm2, x_new, vox, G))[..., :3]
    assert h_new.min() > h_prev.min()
    # waypoints without violation do not move
    np.testing.assert_array_equal(np.asarray(x_new)[[0, 3]], np.asarray(x_prev)[[0, 3]])


def test_empty_voxel_set_gives_zero_loss_and_zero_grad(arm2, violating):
    x_t, x_prev, _ = violating
    empty = VoxelSet.empty(N_MAX)
    assert float(cbf_loss(arm2, x_t, x_prev, empty, G)) == 0.0
    g = cbf_grad(arm2, x_t, x_prev, empty, G)
    assert np.all(np.isfinite(g)) and np.all(np.asarray(g) == 0.0)


def test_masked_voxels_are_ignored_even_if_nan(arm2, violating):
    x_t, x_prev, vox = violating
    nan_pad = make_voxels(np.asarray(vox.points[:3]), fill=np.nan)
    np.testing.assert_allclose(cbf_loss(arm2, x_t, x_prev, nan_pad, G), cbf_loss(arm2, x_t, x_prev, vox, G), rtol=1e-6)
    g = cbf_grad(arm2, x_t, x_prev, nan_pad, G)
    np.testing.assert_allclose(g, cbf_grad(arm2, x_t, x_prev, vox, G), rtol=1e-5, atol=1e-12)
    # the mean runs over the valid voxels only: a far-away voxel adds no violation but one to the count
    far = make_voxels(np.concatenate([np.asarray(vox.points[:3]), [[3.0, 3.0, 3.0]]]))
    np.testing.assert_allclose(cbf_loss(arm2, x_t, x_prev, far, G) * 4, cbf_loss(arm2, x_t, x_prev, vox, G) * 3,
                               rtol=1e-5)


def test_gradient_finite_at_coincident_geometry(arm2):
    q = jnp.array([[0.1, -0.4], [0.2, 0.1]], jnp.float32)
    centres = np.asarray(fk_path(arm2, q))
    vox = make_voxels(centres.reshape(-1, 3)[:6])  # voxels exactly at sphere centres
    for x_t in (q, q + 0.1):
        g = cbf_grad(arm2, x_t, q, vox, G)
        assert np.all(np.isfinite(np.asarray(g)))


def test_guide_params_are_traced(arm2, violating):
    x_t, x_prev, vox = violating
    f = lambda g: cbf_loss(arm2, x_t, x_prev, vox, g)  # noqa: E731
    a = float(f(G))
    n = cbf_loss._cache_size()
    wider = float(f(G.replace(eps=jnp.float32(0.05))))
    looser = float(f(G.replace(alpha_cbf=jnp.float32(0.5))))
    assert cbf_loss._cache_size() == n  # new values, no new compilation
    assert wider > a  # a larger margin is violated more
    assert looser < a  # a larger alpha allows a faster decrease of h


def test_sphere_voxel_distances_analytic():
    vox = make_voxels([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])  # cubes of edge 0.03
    centres = jnp.array([[0.0, 0.0, 0.2], [0.5, 0.0, 0.0], [0.2, 0.2, 0.0], [0.0, 0.0, 0.0]])
    radii = jnp.array([0.05, 0.1, 0.0, 0.01])
    d = np.asarray(sphere_voxel_distances(centres, radii, vox))
    want = [0.2 - 0.015 - 0.05, 0.5 - 0.015 - 0.1, math.hypot(0.185, 0.185), -0.015 - 0.01]
    np.testing.assert_allclose(d, want, atol=1e-6)
    assert np.all(np.isinf(np.asarray(sphere_voxel_distances(centres, radii, VoxelSet.empty(N_MAX)))))


def test_clip_step_bounds_each_waypoint_and_keeps_direction():
    step = jnp.array([[3.0, 4.0], [0.03, 0.04], [0.0, 0.0]])  # norms 5, 0.05, 0
    out = np.asarray(clip_step(step, jnp.float32(0.1)))
    np.testing.assert_allclose(out, [[0.06, 0.08], [0.03, 0.04], [0.0, 0.0]], atol=1e-7)
    np.testing.assert_array_equal(np.asarray(clip_step(step, jnp.float32(np.inf))), np.asarray(step))
    g = jax.grad(lambda s: jnp.sum(clip_step(s, jnp.float32(0.1))))(jnp.zeros((2, 2)))
    assert np.all(np.isfinite(np.asarray(g)))


# ---------------------------------------------------------------------------------------------
# The pruned barrier pass (reach grid): a superset filter, and the same loss and gradient


def test_reach_candidates_cover_every_centre_within_reach():
    """Every point closer than its reach to some valid voxel passes the filter (the pruning is exact);
    points far from all voxels, inside the grid and outside it, are ruled out."""
    rng = np.random.default_rng(0)
    pts = rng.uniform([-0.3, -0.2, 0.0], [0.4, 0.3, 0.5], (40, 3)).astype(np.float32)
    vox = make_voxels(pts, n_max=64, fill=np.nan)  # NaN padding must not leak into the grid
    margin = jnp.float32(0.15)
    grid = jax.jit(guidance.reach_grid, static_argnames="cells")(vox, margin, cells=24)
    reach = rng.uniform(0.02, 0.15, 25000).astype(np.float32)
    u = rng.normal(size=(5000, 3))
    edge = pts[rng.integers(0, 40, 5000)] + u / np.linalg.norm(u, axis=1, keepdims=True) * (reach[:5000, None] - 1e-3)
    q = np.concatenate([edge, rng.uniform(-1.0, 1.5, (20000, 3))]).astype(np.float32)  # 5000 just inside reach
    cand = np.asarray(jax.jit(guidance.reach_candidates)(grid, jnp.asarray(q), jnp.asarray(reach)))
    d = np.sqrt(((q[:, None, :].astype(np.float64) - pts[None]) ** 2).sum(-1)).min(1)
    within = d < reach
    assert within.sum() > 100
    assert np.all(cand[within])  # no violating centre is dropped
    assert not np.any(cand[d > reach + 0.2])  # a useful filter: far points never pass (cell 3.6 cm here)
    assert cand.mean() < 0.3
    empty = jax.jit(guidance.reach_grid, static_argnames="cells")(VoxelSet.empty(64), margin, cells=24)
    assert not np.any(np.asarray(guidance.reach_candidates(empty, jnp.asarray(q), jnp.asarray(reach))))


@pytest.mark.parametrize("alpha", [1.0, pytest.param(0.2, marks=pytest.mark.slow)])  # 0.2: the decay term keeps the full pass (same result by construction)
def test_pruned_pass_equals_the_full_pass(arm2, alpha):
    """With the reach grid the loss and gradient equal the full pass and the definition, over several
    chunks of candidates (more than PRUNE_CHUNK sphere centres near the voxels) and with NaN padding."""
    rng = np.random.default_rng(1)
    T = 160
    x_prev = jnp.asarray(rng.uniform(-1.5, 1.5, (T, 2)), jnp.float32)
    x_t = x_prev + 0.05
    centres = np.asarray(fk_path(arm2, x_prev)).reshape(-1, 3)
    near = centres[rng.choice(len(centres), 40, replace=False)] + rng.normal(0, 0.03, (40, 3))
    vox = make_voxels(near.astype(np.float32), n_max=64, fill=np.nan)
    g = G.replace(alpha_cbf=jnp.float32(alpha), eps=jnp.float32(0.05))
    grid = guidance.reach_grid(vox, guidance.max_reach(arm2, vox, g))
    rad = np.sqrt(np.tile(np.asarray(guidance._radius_sq(arm2, vox, g)), T))
    n_cand = int(np.asarray(guidance.reach_candidates(grid, jnp.asarray(centres), jnp.asarray(rad))).sum())
    assert n_cand > 2 * guidance.PRUNE_CHUNK  # three or more chunks
    pruned_loss = jax.jit(lambda a, b: guidance.cbf_loss(arm2, a, b, vox, g, grid))
    pruned_grad = jax.jit(jax.grad(lambda a, b: guidance.cbf_loss(arm2, a, b, vox, g, grid), argnums=1))
    full = (arm2, x_t, x_prev, vox, g)
    assert float(cbf_loss(*full)) > 0.0
    np.testing.assert_allclose(pruned_loss(x_t, x_prev), cbf_loss(*full), rtol=2e-5)
    np.testing.assert_allclose(pruned_grad(x_t, x_prev), cbf_grad(*full), rtol=1e-4, atol=1e-9)
    ref = (arm2, x_t, x_prev, make_voxels(near.astype(np.float32), n_max=64), g)  # the reference needs finite padding
    np.testing.assert_allclose(pruned_loss(x_t, x_prev), cbf_loss_reference(*ref), rtol=2e-5)
    np.testing.assert_allclose(pruned_grad(x_t, x_prev), cbf_grad_reference(*ref), rtol=1e-4, atol=1e-9)
    empty = VoxelSet.empty(64)
    egrid = guidance.reach_grid(empty, guidance.max_reach(arm2, empty, g))
    assert float(guidance.cbf_loss(arm2, x_t, x_prev, empty, g, egrid)) == 0.0


@pytest.mark.slow  # the decay branch keeps the full pass; test_pruned_pass_equals_the_full_pass stays in the default suite
def test_pruned_pass_with_decay_runs_in_row_chunks_and_equals_the_full_pass(arm2, monkeypatch):
    """With the reach grid and alpha_cbf < 1 the h_t pass runs ROW_CHUNK sphere centres at a time (its memory,
    not the whole (M, N) pairs, is what a batch of queries multiplies): loss and gradient equal the one-pass
    full computation, with a padded last chunk and NaN voxel padding."""
    monkeypatch.setattr(guidance, "ROW_CHUNK", 100)
    rng = np.random.default_rng(2)
    T = 80
    x_prev = jnp.asarray(rng.uniform(-1.5, 1.5, (T, 2)), jnp.float32)
    x_t = x_prev + 0.05
    centres = np.asarray(fk_path(arm2, x_prev)).reshape(-1, 3)
    assert len(centres) % 100 != 0 and len(centres) > 300  # several chunks, the last one padded
    near = centres[rng.choice(len(centres), 40, replace=False)] + rng.normal(0, 0.03, (40, 3))
    vox = make_voxels(near.astype(np.float32), n_max=64, fill=np.nan)
    g = G.replace(alpha_cbf=jnp.float32(0.3), eps=jnp.float32(0.05))
    grid = guidance.reach_grid(vox, guidance.max_reach(arm2, vox, g))
    full = (arm2, x_t, x_prev, vox, g)
    assert float(cbf_loss(*full)) > 0.0
    chunked = jax.jit(lambda a, b: guidance.cbf_loss(arm2, a, b, vox, g, grid))
    chunked_grad = jax.jit(jax.grad(lambda a, b: guidance.cbf_loss(arm2, a, b, vox, g, grid), argnums=1))
    np.testing.assert_allclose(chunked(x_t, x_prev), cbf_loss(*full), rtol=2e-5)
    np.testing.assert_allclose(chunked_grad(x_t, x_prev), cbf_grad(*full), rtol=1e-4, atol=1e-9)


@pytest.mark.slow  # ~40 s on 2 cores; the barrier loss and gradient tests stay in the default suite
def test_substeps_put_the_barrier_between_waypoints(arm2):
    """A path whose waypoints all keep clear of a voxel but whose middle segment sweeps the outer
    sphere through it: no violation at substeps = 1, a violation with interior states (substeps = 4
    puts one exactly at q = 0), equal to the definition on the interpolated path (full and pruned
    pass), with a gradient on both ends of that segment only, which one step lowers."""
    x = jnp.asarray([[-1.2, 0.0], [-0.6, 0.0], [0.6, 0.0]], jnp.float32)
    vox = make_voxels([arm2_point(arm2, [0.0, 0.0], 3)])
    g = G.replace(alpha_cbf=jnp.float32(1.0))
    loss = jax.jit(guidance.cbf_loss, static_argnums=6)
    grad = jax.jit(jax.grad(guidance.cbf_loss, argnums=2), static_argnums=6)
    ref = jax.jit(guidance.cbf_loss_reference, static_argnums=5)
    ref_grad = jax.jit(jax.grad(guidance.cbf_loss_reference, argnums=2), static_argnums=5)
    assert float(loss(arm2, x, x, vox, g, None, 1)) == 0.0
    l4 = float(loss(arm2, x, x, vox, g, None, 4))
    assert l4 > 0.0
    np.testing.assert_allclose(l4, ref(arm2, x, x, vox, g, 4), rtol=1e-5)
    g4 = np.asarray(grad(arm2, x, x, vox, g, None, 4))
    np.testing.assert_allclose(g4, ref_grad(arm2, x, x, vox, g, 4), rtol=1e-4, atol=1e-9)
    grid = guidance.reach_grid(vox, guidance.max_reach(arm2, vox, g))
    np.testing.assert_allclose(loss(arm2, x, x, vox, g, grid, 4), l4, rtol=2e-5)
    np.testing.assert_allclose(grad(arm2, x, x, vox, g, grid, 4), g4, rtol=1e-4, atol=1e-9)
    np.testing.assert_array_equal(g4[0], 0.0)  # the first segment stays far from the voxel
    assert abs(g4[1, 0]) > 0.0 and abs(g4[2, 0]) > 0.0
    step = 0.02 / float(np.max(np.abs(g4)))
    assert float(loss(arm2, x, x - step * g4, vox, g, None, 4)) < l4


# ---------------------------------------------------------------------------------------------
# Self-collision barrier (GuideParams.lambda_self; module docstring of gadget_jax.sampling.cbf)

self_barrier = jax.jit(guidance.self_barrier)
self_distances = jax.jit(lambda robot, q: collision.self_distances(robot, fk_spheres(robot, q)))
cbf_loss_sub = jax.jit(guidance.cbf_loss, static_argnums=6)
reference_sub = jax.jit(guidance.cbf_loss_reference, static_argnums=5)
grad_sub = jax.jit(jax.grad(guidance.cbf_loss, argnums=2), static_argnums=6)
grad_reference_sub = jax.jit(jax.grad(guidance.cbf_loss_reference, argnums=2), static_argnums=5)


@pytest.fixture(scope="module")
def folded_ur5(robots):
    """A UR5 path whose middle waypoints fold the arm into itself (self pairs 1-4 cm deep), far from a
    lone voxel; x_t is the same path 0.05 rad off."""
    ur5 = robots["ur5"]
    rng = np.random.default_rng(3)
    lo, hi = np.asarray(ur5.q_limits).T
    folded = []
    while len(folded) < 2:
        q = rng.uniform(np.maximum(lo, -np.pi), np.minimum(hi, np.pi)).astype(np.float32)
        d = float(np.min(self_distances(ur5, jnp.asarray(q))))
        if -0.04 < d < -0.01:
            folded.append(q)
    free = np.zeros(ur5.dof, np.float32)
    free[1] = -np.pi / 2  # upright: no self pair closer than its radii
    assert float(np.min(self_distances(ur5, jnp.asarray(free)))) > 0.01
    x_prev = jnp.asarray(np.stack([free, folded[0], folded[1], free]))
    vox = make_voxels([[3.0, 3.0, 3.0]])
    return ur5, x_prev + 0.05, x_prev, vox


def test_self_barrier_matches_the_check_distances(folded_ur5):
    ur5, _, x_prev, _ = folded_ur5
    g = G.replace(eps_self=jnp.float32(0.0))
    for q in np.asarray(x_prev):
        c = fk(ur5, jnp.asarray(q))
        h = np.asarray(self_barrier(ur5, c, g), np.float64)
        d = np.asarray(self_distances(ur5, jnp.asarray(q)), np.float64)
        i, j = np.asarray(ur5.self_pairs).T
        r = np.asarray(ur5.sphere_radius, np.float64)
        # h = (d + r_i + r_j)^2 - (r_i + r_j)^2: same sign as the signed distance d of the check
        np.testing.assert_allclose(h, (d + r[i] + r[j]) ** 2 - (r[i] + r[j]) ** 2, atol=2e-6)
        assert np.array_equal(h < -1e-5, d < -1e-5)


@pytest.mark.slow  # lambda_self is off by default (~45 s on 2 cores); the obstacle barrier's tests stay in the default suite
@pytest.mark.parametrize("alpha,substeps", [(0.2, 1), (1.0, 1), (1.0, 3)])
def test_self_term_matches_the_definition(folded_ur5, alpha, substeps):
    ur5, x_t, x_prev, vox = folded_ur5
    g = G.replace(alpha_cbf=jnp.float32(alpha), lambda_self=jnp.float32(10.0))
    args = (ur5, x_t, x_prev, vox, g)
    loss = float(cbf_loss_sub(*args, None, substeps))
    assert loss > 0.0  # the lone voxel is metres away: all of it is the self term
    np.testing.assert_allclose(loss, reference_sub(*args, substeps), rtol=1e-5)
    np.testing.assert_allclose(grad_sub(*args, None, substeps), grad_reference_sub(*args, substeps), rtol=1e-4, atol=1e-9)
    # off: exactly the obstacle loss, which is zero here
    off = G.replace(alpha_cbf=jnp.float32(alpha))
    assert float(cbf_loss_sub(ur5, x_t, x_prev, vox, off, None, substeps)) == 0.0
    np.testing.assert_array_equal(grad_sub(ur5, x_t, x_prev, vox, off, None, substeps), 0.0)
    # linear in lambda_self
    np.testing.assert_allclose(cbf_loss_sub(*args[:4], g.replace(lambda_self=jnp.float32(30.0)), None, substeps),
                               3.0 * loss, rtol=1e-5)


@pytest.mark.slow  # lambda_self is off by default; the obstacle barrier's FD test stays in the default suite
def test_self_grad_matches_finite_differences(folded_ur5):
    ur5, x_t, x_prev, vox = folded_ur5
    g = G.replace(alpha_cbf=jnp.float32(1.0), lambda_self=jnp.float32(1.0))
    grad = np.asarray(cbf_grad(ur5, x_t, x_prev, vox, g))
    h = 1e-3
    for k, j in [(1, 1), (1, 2), (2, 2), (2, 3)]:
        e = jnp.zeros_like(x_prev).at[k, j].set(h)
        fd = (float(cbf_loss(ur5, x_t, x_prev + e, vox, g)) - float(cbf_loss(ur5, x_t, x_prev - e, vox, g))) / (2 * h)
        assert grad[k, j] == pytest.approx(fd, rel=3e-2, abs=1e-7), (k, j)


@pytest.mark.slow  # slow: lambda_self is off by default (its definition test stays in the default suite)
def test_self_steps_unfold_the_arm(folded_ur5):
    ur5, x_t, x_prev, _ = folded_ur5
    empty = VoxelSet.empty(N_MAX)  # no obstacles at all: only the self term acts
    g = G.replace(alpha_cbf=jnp.float32(1.0), lambda_self=jnp.float32(1.0))
    depth = lambda x: min(float(np.min(self_distances(ur5, q))) for q in x[1:3])  # noqa: E731
    x, d0 = x_prev, depth(x_prev)
    for _ in range(20):
        gr = cbf_grad(ur5, x_t, x, empty, g)
        x = x - 0.02 / float(jnp.max(jnp.abs(gr))) * gr  # the worst joint moves 0.02 rad a step
    assert depth(x) > d0 + 0.01  # at least 1 cm less deep
    np.testing.assert_array_equal(np.asarray(x)[[0, 3]], np.asarray(x_prev)[[0, 3]])  # the free ends stay


@pytest.mark.parametrize("kw", [{"lambda_self": -1.0}, {"eps_self": -0.01}, {"eps": float("nan")},
                                {"alpha_cbf": 0.0}, {"alpha_cbf": 1.5}, {"max_step": 0.0}, {"lambda_cbf": float("inf")}])
def test_guide_params_reject_bad_values(kw):
    with pytest.raises(ConfigurationError, match=next(iter(kw))):
        GuideParams.create(**kw)
    GuideParams.create(max_step=float("inf"))  # inf = no trust region, allowed


# ---------------------------------------------------------------------------------------------
# End relaxation (GuideParams.end_taper; module docstring of gadget_jax.sampling.cbf)

state_reach = jax.jit(guidance.state_reach, static_argnums=4)


@pytest.fixture(scope="module")
def goal_near_voxel(arm2):
    """An arm2 path of 8 waypoints whose goal puts the outer sphere 3 cm (centre to centre) from a voxel,
    inside its reach (2 cm + radius + r_vox); the other waypoints swing far from it."""
    x = np.zeros((8, 2), np.float32)
    x[:, 0] = np.linspace(-2.0, 0.0, 8)
    c = arm2_point(arm2, x[-1], 3)
    vox = make_voxels([c + np.array([0.0, 0.0, 0.03], np.float32)])
    return jnp.asarray(x), vox


def test_state_reach_relaxes_linearly_to_the_end_clearance(arm2, goal_near_voxel):
    x, vox = goal_near_voxel
    g = G.replace(end_taper=jnp.float32(4.0))
    full = 0.02 + np.asarray(arm2.sphere_radius) + voxel_radius(0.03)
    np.testing.assert_allclose(state_reach(arm2, x, vox, G, 1), np.broadcast_to(full, (8, arm2.num_spheres)),
                               rtol=1e-6)  # off: the full reach everywhere
    for substeps in (1, 2):
        r = np.asarray(state_reach(arm2, x, vox, g, substeps))
        M = 7 * substeps + 1
        assert r.shape == (M, arm2.num_spheres)
        c = np.asarray(fk_path(arm2, x[jnp.array([0, -1])]), np.float64)
        d = np.linalg.norm(c - np.asarray(vox.points[0], np.float64), axis=-1)  # (2, S)
        short = np.maximum(full - d[1], 0.0)  # the start is far from the voxel: no cut there
        assert short[3] > 0.01 and np.all(full - d[0] < 0)
        for m in range(M):
            w = max(0.0, 1.0 - (7 - m / substeps) / 4.0)
            np.testing.assert_allclose(r[m], full - w * short, atol=1e-6)
        np.testing.assert_allclose(r[-1, 3], d[1, 3], atol=1e-6)  # the goal sits exactly on its barrier


@pytest.mark.parametrize("alpha,substeps", [pytest.param(0.2, 1, marks=pytest.mark.slow),  # the decay branch
                                            pytest.param(1.0, 3, marks=pytest.mark.slow)])  # the pruned, densified one
# (both slow: end_taper is off by default; test_end_relaxation_removes_the_push_from_a_pinned_goal and
# test_state_reach_relaxes_linearly_to_the_end_clearance stay in the default suite)
def test_end_relaxed_loss_matches_the_definition(arm2, goal_near_voxel, alpha, substeps):
    x, vox = goal_near_voxel
    x_prev = x.at[1:-1].add(0.05)
    x_t = x_prev + 0.03
    g = G.replace(alpha_cbf=jnp.float32(alpha), end_taper=jnp.float32(3.0))
    args = (arm2, x_t, x_prev, vox, g)
    np.testing.assert_allclose(cbf_loss_sub(*args, None, substeps), reference_sub(*args, substeps), rtol=1e-5, atol=1e-12)
    np.testing.assert_allclose(grad_sub(*args, None, substeps), grad_reference_sub(*args, substeps), rtol=1e-4, atol=1e-9)
    grid = guidance.reach_grid(vox, guidance.max_reach(arm2, vox, g))
    np.testing.assert_allclose(cbf_loss_sub(*args, grid, substeps), cbf_loss_sub(*args, None, substeps),
                               rtol=2e-5, atol=1e-12)
    # relaxing only lowers reaches: never more violation than without
    assert float(cbf_loss_sub(*args, None, substeps)) <= float(
        cbf_loss_sub(arm2, x_t, x_prev, vox, g.replace(end_taper=jnp.float32(0.0)), None, substeps))


@pytest.mark.slow  # ~14 s on 2 cores; the end-clearance relaxation test stays in the default suite
def test_end_relaxation_removes_the_push_from_a_pinned_goal(arm2, goal_near_voxel):
    """Only the goal is within reach of the voxel: without the relaxation the barrier is violated there
    (and at the last interpolated states, which push the waypoint before the goal away); with it, the
    goal sits on its own barrier and nothing is violated."""
    x, vox = goal_near_voxel
    g = G.replace(alpha_cbf=jnp.float32(1.0))
    loss_off = float(cbf_loss_sub(arm2, x, x, vox, g, None, 4))
    push_off = float(np.max(np.abs(grad_sub(arm2, x, x, vox, g, None, 4)[-2])))
    assert loss_off > 0.0 and push_off > 0.0
    on = g.replace(end_taper=jnp.float32(1.0))
    # zero up to float32 rounding (the goal lies on its own barrier: sqrt of one distance formula vs another)
    assert float(cbf_loss_sub(arm2, x, x, vox, on, None, 4)) < 1e-6 * loss_off
    assert float(np.max(np.abs(grad_sub(arm2, x, x, vox, on, None, 4)))) < 1e-3 * push_off


def test_end_taper_rejects_negative_values():
    with pytest.raises(ConfigurationError, match="end_taper"):
        GuideParams.create(end_taper=-1.0)


# ---------------------------------------------------------------------------------------------
# Smoothed CBF step (GuideParams.smooth_width; guidance.smooth_step)

smooth_step = jax.jit(guidance.smooth_step)


def test_smoothing_matrix_is_a_pinned_bump_per_waypoint():
    T = 20
    np.testing.assert_allclose(guidance.smoothing_matrix(T, jnp.float32(0.0)), np.eye(T - 2), atol=1e-6)
    S = np.asarray(guidance.smoothing_matrix(T, jnp.float32(2.0)), np.float64)
    np.testing.assert_allclose(np.diag(S), 1.0, rtol=1e-5)
    k = 9
    col = S[:, k]
    assert np.all(col > 0) and np.all(np.diff(col[: k + 1]) > 0) and np.all(np.diff(col[k:]) < 0)  # one bump
    # the Green's function of I + w^2 D^T D decays by r per waypoint, r + 1/r = 2 + 1/w^2 (far from the ends)
    r = (2 + 1 / 4.0 - math.sqrt((2 + 1 / 4.0) ** 2 - 4)) / 2
    assert col[k + 2] / col[k + 1] == pytest.approx(r, rel=2e-3)
    # (I + w^2 D^T D) S = G^-1 G / diag(G) has the inverse diagonal of G on its diagonal only
    A = np.eye(T - 2) + 4.0 * (2 * np.eye(T - 2) - np.eye(T - 2, k=1) - np.eye(T - 2, k=-1))
    prod = A @ S
    np.testing.assert_allclose(prod - np.diag(np.diag(prod)), 0.0, atol=1e-5)


def test_smooth_step_moves_neighbours_along_and_keeps_the_trust_region():
    T, D, max_norm = 16, 3, jnp.float32(0.1)
    step = np.zeros((2, T, D), np.float32)
    step[0, 7] = [0.06, 0.0, 0.0]  # one waypoint pushed
    step[1, 4:9] = [0.0, 0.1, 0.0]  # five neighbours pushed at the full trust region
    step[:, 0] = step[:, -1] = 1.0  # the pinned ends' rows are dropped
    np.testing.assert_array_equal(smooth_step(jnp.asarray(step), jnp.float32(0.0), max_norm), step)  # off
    out = np.asarray(smooth_step(jnp.asarray(step), jnp.float32(2.0), max_norm))
    np.testing.assert_array_equal(out[:, [0, -1]], 0.0)
    np.testing.assert_allclose(out[0, 7], step[0, 7], rtol=1e-5)  # its own step keeps its length
    assert np.all(out[0, 1:-1, 0] > 0) and np.all(out[0, :, 1:] == 0)  # the others follow, same direction
    # (near-symmetric: the pinned ends are 7 and 8 waypoints away)
    assert out[0, 6, 0] == pytest.approx(out[0, 8, 0], rel=3e-3) and out[0, 6, 0] < out[0, 7, 0]
    n = np.linalg.norm(out, axis=-1)
    assert np.all(n <= 0.1 + 1e-6) and n[1, 6] == pytest.approx(0.1, rel=1e-5)  # overlapping bumps clipped


def test_smooth_width_rejects_negative_values():
    with pytest.raises(ConfigurationError, match="smooth_width"):
        GuideParams.create(smooth_width=-1.0)
