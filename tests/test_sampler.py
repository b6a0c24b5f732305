"""GADGET sampler: determinism, lambda_cbf = 0 is plain CFG, CBF shaping, exact ends, dof padding,
respaced schedules, typed errors. A tiny random network on the 2-link arm (padded to the model's 7 dof)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.model.config import ModelConfig
from gadget_jax.model.network import GadgetNet
from gadget_jax.model.normalize import normalize, pin_ends, unnormalize
from gadget_jax.model.schedule import make_schedule, posterior_mean, predict_x0
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.sampling import cbf as guidance
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import (
    SamplerConfig,
    denoise,
    denoise_batch,
    respaced_schedule,
    sample_paths,
    sample_paths_batch,
)

Q_START = np.array([0.3, -0.5], np.float32)
Q_GOAL = np.array([-1.2, 1.0], np.float32)
G0 = GuideParams.create(lambda_cfg=1.5, lambda_cbf=0.0)
barrier = jax.jit(guidance.cbf_barrier)


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=4)


@pytest.fixture(scope="module")
def voxels() -> VoxelSet:
    """A 5 x 5 wall of voxels (N = 64, the tiny encoder's) across the arm2 workspace in front of the base."""
    g = np.linspace(-0.06, 0.06, 5)
    pts = np.array([[0.3, 0.0 + a, 0.1 + b] for a in g for b in g], np.float32)
    p = np.zeros((64, 3), np.float32)
    p[: len(pts)] = pts
    return VoxelSet(points=jnp.asarray(p), mask=jnp.arange(64) < len(pts), voxel_size=0.03)


@pytest.fixture(scope="module")
def ball_voxels() -> VoxelSet:
    """A ball (r = 6 cm) beside the arm2 workspace, as the tiny encoder's 64 voxels: the random network's samples
    of the queries below (checked at 0.5 rad) then pass and fail in a mix. The wall above blocks the start
    itself (link1's outer sphere), so every sample collides there."""
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.scene.files import parse_scene

    ball = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.0, 0.55, 0.1], "radius": 0.06}]})
    return scene_voxels(ball, n_max=64)


def run(tiny_model, arm2, voxels, cfg, key, guide):
    return np.asarray(denoise(tiny_model.params, arm2, voxels, jnp.asarray(Q_START), jnp.asarray(Q_GOAL), key, guide,
                              cfg))


def plain_cfg_reference(tiny_model, robot, voxels, key, guide, num_samples: int) -> np.ndarray:
    """Classifier-free-guided DDPM written from the definitions: separate conditional and
    unconditional passes, the training schedule, no CBF, the sampler's documented key use."""
    mc = tiny_model.cfg
    net, sched = GadgetNet(mc), make_schedule(mc.diffusion)
    B, T, D = num_samples, mc.denoiser.horizon, mc.denoiser.dof
    v = {"params": tiny_model.params}
    pad = lambda q: jnp.pad(normalize(jnp.asarray(q), robot.q_limits), (0, D - robot.dof))  # noqa: E731
    qs, qg = pad(Q_START), pad(Q_GOAL)
    ctx = net.apply(v, qs, qg, net.apply(v, voxels.points, voxels.mask, method=GadgetNet.encode), method=GadgetNet.context)
    null = net.apply(v, method=GadgetNet.null_context)

    @jax.jit
    def step(x, i, z):
        t = jnp.full((B,), i)
        e_c = net.apply(v, x, t, jnp.broadcast_to(ctx, (B,) + ctx.shape), method=GadgetNet.eps)
        e_u = net.apply(v, x, t, jnp.broadcast_to(null, (B,) + null.shape), method=GadgetNet.eps)
        eps = (1 + guide.lambda_cfg) * e_c - guide.lambda_cfg * e_u
        x0 = jnp.clip(predict_x0(sched, x, i, eps), -1, 1)
        mu = pin_ends(posterior_mean(sched, x0, x, i), qs, qg)
        return pin_ends(mu + jnp.sqrt(sched.posterior_variance[i]) * z, qs, qg)

    k_init, k_noise = jax.random.split(key)
    x = pin_ends(jax.random.normal(k_init, (B, T, D)), qs, qg)
    for i in reversed(range(mc.diffusion.num_steps)):
        x = step(x, jnp.int32(i), jax.random.normal(jax.random.fold_in(k_noise, i), (B, T, D)))
    return np.asarray(unnormalize(jnp.clip(x, -1, 1)[..., : robot.dof], robot.q_limits))


def test_same_key_same_paths_and_other_key_other_paths(tiny_model, arm2, voxels, cfg):
    a = run(tiny_model, arm2, voxels, cfg, jax.random.key(0), GuideParams.create())
    b = run(tiny_model, arm2, voxels, cfg, jax.random.key(0), GuideParams.create())
    c = run(tiny_model, arm2, voxels, cfg, jax.random.key(1), GuideParams.create())
    assert a.shape == (4, 16, 2)  # padded to the model's 7 dof inside, the arm's 2 joints out
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-2


def test_lambda_cbf_zero_is_plain_cfg_sampling(tiny_model, arm2, voxels, cfg):
    key = jax.random.key(3)
    got = run(tiny_model, arm2, voxels, cfg, key, G0)
    want = plain_cfg_reference(tiny_model, arm2, voxels, key, G0, cfg.num_samples)
    # one batched (cond + uncond) pass vs two passes: the same math, float32 summation order aside
    np.testing.assert_allclose(got, want, atol=2e-5)
    # and the guidance parameters are traced: new values, no new compilation
    n = denoise._cache_size()
    run(tiny_model, arm2, voxels, cfg, key, G0.replace(lambda_cfg=jnp.float32(0.0), eps=jnp.float32(0.1)))
    assert denoise._cache_size() == n


def test_cond_only_equals_cfg_weight_zero_and_refuses_a_cfg_weight(tiny_model, arm2, voxels, cfg):
    """cond_only skips the unconditional pass: the same paths as lambda_cfg = 0 with both passes (CBF on,
    so the guided step sees the same eps), and sample_paths refuses a nonzero CFG weight with it."""
    key, g = jax.random.key(4), GuideParams.create(lambda_cfg=0.0, lambda_cbf=3e4, eps=0.05)
    one = dataclasses.replace(cfg, cond_only=True)
    np.testing.assert_allclose(run(tiny_model, arm2, voxels, one, key, g), run(tiny_model, arm2, voxels, cfg, key, g),
                               atol=1e-4)
    with pytest.raises(ConfigurationError, match="cond_only"):
        sample_paths(tiny_model.params, arm2, voxels, Q_START, Q_GOAL, key, one, GuideParams.create(lambda_cfg=1.0))
    res = sample_paths(tiny_model.params, arm2, voxels, Q_START, Q_GOAL, key, one, resolution=0.5)  # default: w = 0
    assert res.paths.shape == (cfg.num_samples, cfg.model.denoiser.horizon, 2)


@pytest.mark.slow  # slow: test_guidance.test_pruned_pass_equals_the_full_pass checks the pruned barrier itself by default
def test_pruned_cbf_pass_gives_the_same_paths(tiny_model, arm2, voxels, cfg):
    """cbf_prune (the CPU default) pairs only sphere centres near a voxel: the same paths as the full
    pass, with the CBF active (the paths differ from no CBF at all)."""
    key, g = jax.random.key(6), GuideParams.create(lambda_cfg=1.0, lambda_cbf=3e4, eps=0.05)
    on, off = dataclasses.replace(cfg, cbf_prune=True), dataclasses.replace(cfg, cbf_prune=False)
    pruned, full = run(tiny_model, arm2, voxels, on, key, g), run(tiny_model, arm2, voxels, off, key, g)
    # 100 reverse steps with lambda_cbf 3e4 amplify the rounding of the two summation orders to ~3e-5 rad
    # at worst (seen: 1 of 128 entries above 1e-5); the CBF's own effect (below) is > 1e-3
    np.testing.assert_allclose(pruned, full, atol=1e-4)
    plain = run(tiny_model, arm2, voxels, off, key, g.replace(lambda_cbf=jnp.float32(0.0)))
    assert np.max(np.abs(full - plain)) > 1e-3


def test_cbf_shaping_reduces_barrier_violation(tiny_model, arm2, voxels, cfg):
    key = jax.random.key(5)
    g = GuideParams.create(lambda_cfg=1.0, lambda_cbf=0.0, eps=0.05)
    plain = run(tiny_model, arm2, voxels, cfg, key, g)
    shaped = run(tiny_model, arm2, voxels, cfg, key, g.replace(lambda_cbf=jnp.float32(3e4)))

    def violation(paths):
        h = np.stack([np.asarray(barrier(arm2, jnp.asarray(p), voxels, g))[..., :25] for p in paths])
        return np.maximum(-h, 0.0).sum()

    assert violation(plain) > 0.0
    assert violation(shaped) < 0.5 * violation(plain)


def test_sample_paths_ends_exact_limits_and_result(tiny_model, arm2, ball_voxels, cfg):
    res = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, jax.random.key(0), cfg, resolution=0.5)
    B, T = cfg.num_samples, cfg.model.denoiser.horizon
    assert res.paths.shape == (B, T, 2)
    # 2 of 4 valid, and the shortest sample is not one of them: the choice below must skip it
    assert 0 < res.valid.sum() < B and res.best >= 0
    assert not res.valid[np.argmin(res.path_length)]
    np.testing.assert_array_equal(res.paths[:, 0], np.broadcast_to(Q_START, (B, 2)))
    np.testing.assert_array_equal(res.paths[:, -1], np.broadcast_to(Q_GOAL, (B, 2)))
    lim = np.asarray(arm2.q_limits)
    assert np.all(res.paths >= lim[:, 0]) and np.all(res.paths <= lim[:, 1]) and res.within_limits.all()
    for a in (res.valid, res.collision_intensity, res.path_length, res.min_clearance, res.min_distance):
        assert a.shape == (B,)
    assert np.all((res.collision_intensity >= 0) & (res.collision_intensity <= 1))
    np.testing.assert_allclose(res.path_length, np.linalg.norm(np.diff(res.paths, axis=1), axis=-1).sum(1), rtol=1e-5)
    assert not np.any(res.valid & (res.collision_intensity > 0))
    assert np.all(res.min_clearance[res.valid] >= 0) and np.all(res.min_clearance[~res.valid] < 0)
    assert res.valid[res.best] and res.path_length[res.best] == res.path_length[res.valid].min()
    np.testing.assert_array_equal(res.best_path, res.paths[res.best])
    assert res.timings.total_s >= res.timings.sample_s > 0


def test_bad_queries_raise_typed_errors(tiny_model, arm2, panda, voxels, cfg):
    params, key = tiny_model.params, jax.random.key(0)
    with pytest.raises(ConfigurationError, match="shape"):
        sample_paths(params, arm2, voxels, [0.1, 0.2, 0.3], Q_GOAL, key, cfg)
    with pytest.raises(ConfigurationError, match="non-finite"):
        sample_paths(params, arm2, voxels, Q_START, [np.nan, 0.0], key, cfg)
    with pytest.raises(ConfigurationError, match="limits"):
        sample_paths(params, arm2, voxels, [3.0, 0.0], Q_GOAL, key, cfg)
    with pytest.raises(SceneError, match="expects points"):
        sample_paths(params, arm2, VoxelSet.empty(32), Q_START, Q_GOAL, key, cfg)
    two_dof = SamplerConfig(model=tiny_model.cfg.with_robot("arm2", np.asarray(arm2.q_limits)))
    with pytest.raises(ConfigurationError, match="more joints than the model"):
        sample_paths(params, panda, voxels, np.asarray(panda.q_home), np.asarray(panda.q_home), key, two_dof)
    with pytest.raises(ConfigurationError, match=r"num_steps must be in \[1, K = 20\]"):
        SamplerConfig(model=tiny_model.cfg, num_steps=21)


def test_respaced_schedule():
    mc = ModelConfig.tiny().diffusion  # K = 20
    full, ts = respaced_schedule(mc, None)
    base = make_schedule(mc)
    for f in dataclasses.fields(base):
        np.testing.assert_array_equal(getattr(full, f.name), getattr(base, f.name))
    np.testing.assert_array_equal(ts, np.arange(20))
    sched, ts = respaced_schedule(mc, 5)
    assert sched.num_steps == 5 and ts[0] == 0 and ts[-1] == 19 and np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(sched.alphas_cumprod, np.asarray(base.alphas_cumprod)[ts], rtol=1e-6)
    assert float(sched.posterior_variance[0]) == 0.0
    assert np.all((np.asarray(sched.betas) > 0) & (np.asarray(sched.betas) < 1))
    # one respaced step per (ts[i-1], ts[i]] interval: abar products telescope
    np.testing.assert_allclose(np.cumprod(sched.alphas), sched.alphas_cumprod, rtol=1e-5)


@pytest.mark.slow
def test_panda_real_size_shelf(panda):
    """The real-size path: Panda (61 spheres), `ModelConfig.small()`, 1024 shelf voxels, T = 64."""
    from gadget_jax.model.network import init_params
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.planning.problems import sample_problem
    from gadget_jax.scene.generate import generate_scene_with_regions

    mc = ModelConfig.small()
    scene, regions = generate_scene_with_regions("shelf", 0)
    pr = sample_problem(panda, scene, 0, regions)
    cfg = SamplerConfig(model=mc, num_samples=4, num_steps=3)
    res = sample_paths(init_params(mc, jax.random.key(0)), panda, scene_voxels(scene), pr.q_start, pr.q_goal,
                       jax.random.key(0), cfg, scene=scene)
    assert res.paths.shape == (4, 64, 7)
    np.testing.assert_array_equal(res.paths[:, 0], np.broadcast_to(np.float32(pr.q_start), (4, 7)))
    np.testing.assert_array_equal(res.paths[:, -1], np.broadcast_to(np.float32(pr.q_goal), (4, 7)))
    assert res.within_limits.all() and np.all(np.isfinite(res.min_clearance))


def test_sample_paths_batch_matches_single_queries(tiny_model, arm2, voxels, cfg):
    """Batched queries (with a padded last batch) give each query's single-query result, and a
    batch needs one compile whatever the number of queries."""
    g = GuideParams.create(lambda_cfg=1.0, eps=0.05)
    empty = VoxelSet.empty(64)
    goals = [Q_GOAL, np.array([1.0, -0.4], np.float32), np.array([-0.2, 0.8], np.float32)]
    vox = [voxels, empty, voxels]
    keys = [jax.random.key(7 + i) for i in range(3)]
    batched = sample_paths_batch(tiny_model.params, arm2, vox, [Q_START] * 3, goals, keys, cfg, g, batch_size=2,
                                 resolution=0.5)
    assert len(batched) == 3
    for i, res in enumerate(batched):
        one = sample_paths(tiny_model.params, arm2, vox[i], Q_START, goals[i], keys[i], cfg, g, resolution=0.5)
        np.testing.assert_allclose(res.paths, one.paths, atol=1e-4)  # the batched network sums in another order
        np.testing.assert_array_equal(res.paths[:, -1], np.broadcast_to(goals[i], res.paths[:, -1].shape))
        np.testing.assert_array_equal(res.valid, one.valid)
        assert res.timings.sample_s > 0 and res.timings.total_s >= res.timings.check_s
    n = denoise_batch._cache_size()
    sample_paths_batch(tiny_model.params, arm2, vox[:1], [Q_START], goals[:1], keys[:1], cfg, g, batch_size=2)
    assert denoise_batch._cache_size() == n  # the 1-query batch is padded to the compiled 2


@pytest.mark.slow  # an accelerator path (~40 s on 2 cores); batched equals single stays in the default suite
def test_batched_queries_bound_the_cbf_chunk_on_accelerators(tiny_model, arm2, voxels, cfg, monkeypatch):
    """`batch_cbf_config`: on an accelerator Q queries get max(1, B // Q) samples per CBF chunk (so Q queries
    hold no more pairs at once than one), nothing changes on CPUs or where the chunk is set, and the
    chunked CBF pass gives the same samples as the whole-batch one."""
    from gadget_jax.sampling import reverse as sm

    assert sm.batch_cbf_config(cfg, 16) is cfg  # CPU
    monkeypatch.setattr(sm.jax, "default_backend", lambda: "gpu")
    big = dataclasses.replace(cfg, num_samples=30)
    assert sm.batch_cbf_config(big, 1) is big
    assert sm.batch_cbf_config(big, 4).cbf_batch_size == 7 and sm.batch_cbf_config(big, 256).cbf_batch_size == 1
    fixed = dataclasses.replace(big, cbf_batch_size=5)
    assert sm.batch_cbf_config(fixed, 64) is fixed
    field = dataclasses.replace(big, cbf_field=True)  # no pairs to bound: every sample at once
    assert sm.batch_cbf_config(field, 256) is field
    monkeypatch.undo()
    g = GuideParams.create(lambda_cfg=1.0, eps=0.05)
    whole = dataclasses.replace(cfg, cbf_batch_size=cfg.num_samples)
    chunked = dataclasses.replace(cfg, cbf_batch_size=1)
    key = jax.random.key(3)
    a = sample_paths(tiny_model.params, arm2, voxels, Q_START, Q_GOAL, key, whole, g, resolution=0.5)
    b = sample_paths(tiny_model.params, arm2, voxels, Q_START, Q_GOAL, key, chunked, g, resolution=0.5)
    np.testing.assert_allclose(a.paths, b.paths, atol=1e-4)


def test_sample_paths_batch_rejects_bad_input(tiny_model, arm2, voxels, cfg):
    key = jax.random.key(0)
    with pytest.raises(ConfigurationError, match="2 voxel sets but 1 starts"):
        sample_paths_batch(tiny_model.params, arm2, [voxels, voxels], [Q_START], [Q_GOAL] * 2, [key] * 2, cfg)
    with pytest.raises(ConfigurationError, match="one voxel size"):
        sample_paths_batch(tiny_model.params, arm2, [voxels, VoxelSet.empty(64, voxel_size=0.05)], [Q_START] * 2,
                           [Q_GOAL] * 2, [key] * 2, cfg)
    with pytest.raises(ConfigurationError, match="non-finite"):
        sample_paths_batch(tiny_model.params, arm2, [voxels], [Q_START], [[np.nan, 0.0]], [key], cfg)
    with pytest.raises(ConfigurationError, match="batch_size"):
        sample_paths_batch(tiny_model.params, arm2, [voxels], [Q_START], [Q_GOAL], [key], cfg, batch_size=0)


def test_sample_paths_check_modes(tiny_model, arm2, ball_voxels, cfg, monkeypatch):
    """check="shortest" gives check="all"'s best; with one path per dense group it stops at the first free one and
    leaves the longer waypoint-free samples unverified (key 3: the two shortest collide inside a segment)."""
    from gadget_jax.check import samples

    key, g = jax.random.key(3), GuideParams.create(lambda_cfg=1.0, eps=0.05)
    full = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, g, resolution=0.5)
    assert 0 < full.valid.sum() < cfg.num_samples and full.best >= 0
    survivors = full.collision_intensity == 0  # free waypoints: the dense pass decides
    shorter = full.path_length < full.path_length[full.best]
    assert np.any(survivors & shorter & ~full.valid)  # the shortest-first pass must get past a colliding path
    short = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, g, resolution=0.5,
                         check="shortest")
    assert full.unverified is None and short.unverified is not None
    assert short.best == full.best
    np.testing.assert_array_equal(short.valid, full.valid)  # B = 4 = DENSE_CHUNK: one group, every survivor checked
    assert not short.unverified.any()
    monkeypatch.setattr(samples, "DENSE_CHUNK", 1)
    one = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, g, resolution=0.5,
                       check="shortest")
    assert one.best == full.best
    np.testing.assert_array_equal(one.unverified, survivors & (full.path_length > full.path_length[full.best]))
    assert one.unverified.any()
    np.testing.assert_array_equal(one.valid, full.valid & ~one.unverified)
    np.testing.assert_array_equal(one.paths, full.paths)
    with pytest.raises(ConfigurationError, match="check must be one of"):
        sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, g, check="some")


def test_smoothed_and_end_relaxed_cbf_keep_the_ends_and_shape_the_paths(tiny_model, arm2, voxels, cfg):
    """The options of 5faaf3d and 507c5cf (smooth_width, end_taper) plug into the jitted reverse process: ends pinned,
    within the limits, finite, and the barrier still lowers the violation of the plain paths."""
    key = jax.random.key(5)
    g = GuideParams.create(lambda_cfg=1.0, lambda_cbf=0.0, eps=0.05)
    plain = run(tiny_model, arm2, voxels, cfg, key, g)
    shaped = run(tiny_model, arm2, voxels, cfg, key, g.replace(lambda_cbf=jnp.float32(3e4), smooth_width=jnp.float32(2.0),
                                                               end_taper=jnp.float32(3.0)))
    assert np.all(np.isfinite(shaped))
    np.testing.assert_allclose(shaped[:, 0], np.broadcast_to(Q_START, (cfg.num_samples, 2)), atol=1e-5)
    np.testing.assert_allclose(shaped[:, -1], np.broadcast_to(Q_GOAL, (cfg.num_samples, 2)), atol=1e-5)
    lim = np.asarray(arm2.q_limits)
    assert np.all(shaped >= lim[:, 0]) and np.all(shaped <= lim[:, 1])

    def violation(paths):
        h = np.stack([np.asarray(barrier(arm2, jnp.asarray(p), voxels, g))[..., :25] for p in paths])
        return np.maximum(-h, 0.0).sum()

    assert violation(shaped) < 0.75 * violation(plain)  # less than the CBF alone (< 0.5, above): spread, clipped steps


def test_sample_paths_device_check_mode(tiny_model, arm2, ball_voxels, cfg):
    key = jax.random.key(0)
    a = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, check="all", resolution=0.5)
    b = sample_paths(tiny_model.params, arm2, ball_voxels, Q_START, Q_GOAL, key, cfg, check="device", resolution=0.5)
    # 2 of 4 valid; the invalid ones have free waypoints, so only the dense (segment) states tell them apart
    assert 0 < a.valid.sum() < cfg.num_samples and a.best >= 0
    assert np.all(a.collision_intensity[~a.valid] == 0)
    np.testing.assert_array_equal(a.paths, b.paths)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(b.min_clearance, a.min_clearance, atol=1e-5)
    np.testing.assert_array_equal(b.collision_intensity, a.collision_intensity)
    assert a.best == b.best and b.unverified is None  # every sample verified, as with "all"
    np.testing.assert_array_equal(b.best_path, a.best_path)
