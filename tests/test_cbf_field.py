"""The CBF's field form (`sampling.cbf_field`): its loss is the definition with the exact cube distances wherever
the interpolation is exact, its gradient is the derivative of the loss, a step lowers it, the end relaxation frees a
pinned end, and the sampler's field form shapes samples off the voxels as the pair form does."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.field import voxel_field_device
from gadget_jax.check.voxels import sphere_voxel_distances
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import fk_spheres
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.cbf_field import cbf_field_loss, cbf_field_loss_reference
from gadget_jax.sampling.reverse import SamplerConfig, denoise

loss = jax.jit(cbf_field_loss, static_argnames=("substeps",))
loss_ref = jax.jit(cbf_field_loss_reference, static_argnames=("substeps",))
grad = jax.jit(jax.grad(cbf_field_loss, argnums=2), static_argnames=("substeps",))
build = jax.jit(voxel_field_device)
G = GuideParams.create(lambda_cfg=0.0, eps=0.02)


def lattice_voxels(centre, n_max: int = 64) -> VoxelSet:
    """A 3 x 3 x 2 block of 3 cm voxels on the lattice through `centre` (snapped), masked padding after it."""
    c = np.round(np.asarray(centre) / 0.03) * 0.03
    pts = np.array([c + 0.03 * np.array([i, j, k]) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (0, 1)], np.float32)
    p = np.full((n_max, 3), 7.0, np.float32)
    p[: len(pts)] = pts
    return VoxelSet(points=jnp.asarray(p), mask=jnp.arange(n_max) < len(pts), voxel_size=0.03)


@pytest.fixture(scope="module")
def case(arm2):
    """x_prev swings arm2's outer sphere into a voxel block that x_t stays clear of."""
    x_t = jnp.asarray([[0.0, 0.0], [0.3, 0.2], [0.6, 0.3], [1.8, 0.3]], jnp.float32)
    target = np.asarray(fk_spheres(arm2, x_t[2] + jnp.asarray([0.35, 0.0]))[3])
    x_prev = x_t.at[1:3, 0].add(0.3)
    vox = lattice_voxels(target)  # in the arm's plane (a block above it would only push along z, which no joint moves)
    return x_t, x_prev, vox, build(vox)


def test_loss_is_the_definition_with_exact_distances_where_the_field_is_exact(arm2, case):
    x_t, x_prev, vox, f = case
    a, r = float(loss(arm2, x_t, x_prev, f, vox, G)), float(loss_ref(arm2, x_t, x_prev, vox, G))
    assert r > 0.0
    assert a == pytest.approx(r, rel=0.15)  # interpolation of the distance: within a few mm per sphere
    far = x_t.at[:, 0].set(-2.0)  # the arm turned away
    assert float(loss(arm2, far, far, f, vox, G)) == 0.0


def test_gradient_matches_finite_differences(arm2, case):
    x_t, x_prev, vox, f = case
    g = np.asarray(grad(arm2, x_t, x_prev, f, vox, G))
    assert np.abs(g).max() > 0
    h = 1e-3
    for k, j in [(1, 0), (1, 1), (2, 0), (2, 1)]:
        e = jnp.zeros_like(x_prev).at[k, j].set(h)
        fd = (float(loss(arm2, x_t, x_prev + e, f, vox, G)) - float(loss(arm2, x_t, x_prev - e, f, vox, G))) / (2 * h)
        assert g[k, j] == pytest.approx(fd, rel=0.1, abs=1e-4 * float(np.abs(g).max())), (k, j)


def test_a_step_lowers_the_loss_and_the_ends_do_not_move(arm2, case):
    x_t, x_prev, vox, f = case
    g = grad(arm2, x_t, x_prev, f, vox, G)
    x_new = x_prev - 0.02 / float(jnp.max(jnp.abs(g))) * g
    assert float(loss(arm2, x_t, x_new, f, vox, G)) < float(loss(arm2, x_t, x_prev, f, vox, G))
    np.testing.assert_array_equal(np.asarray(g)[[0, 3]], 0.0)  # no violation there


def test_masked_rows_do_not_count(arm2, case):
    x_t, x_prev, vox, f = case
    junk = vox.replace(points=jnp.where(vox.mask[:, None], vox.points, jnp.asarray([0.5, 0.1, 0.2])))
    assert float(loss(arm2, x_t, x_prev, build(junk), junk, G)) == float(loss(arm2, x_t, x_prev, f, vox, G))


def test_end_taper_frees_a_goal_inside_its_reach(arm2):
    x = jnp.asarray([[0.0, 0.0], [0.4, 0.2], [1.12, 0.4], [1.2, 0.4]], jnp.float32)
    goal_sphere = np.asarray(fk_spheres(arm2, x[-1])[3])
    out = np.array([goal_sphere[0], goal_sphere[1], 0.0]) / np.linalg.norm(goal_sphere[:2])
    vox = lattice_voxels(goal_sphere + 0.08 * out)  # in the plane, within the reach of the pinned goal's sphere
    f = build(vox)
    d = float(sphere_voxel_distances(jnp.asarray(goal_sphere[None]), jnp.zeros(1), vox)[0])
    assert d < 0.02 + float(arm2.sphere_radius[3])
    g_plain = np.asarray(grad(arm2, x, x, f, vox, G))
    g_taper = np.asarray(grad(arm2, x, x, f, vox, G.replace(end_taper=jnp.float32(2.0))))
    assert np.abs(g_plain[2]).max() > 0  # the goal's neighbour is pushed without the relaxation
    assert np.abs(g_taper[2]).max() < 0.5 * np.abs(g_plain[2]).max()


def test_the_sampler_field_form_shapes_samples_off_the_voxels(tiny_model, arm2):
    """As test_sampler's pair-form test: the same key with and without the field CBF; the field form's violation
    (against the exact cube distances) falls by half or more."""
    g = np.linspace(-0.06, 0.06, 5)
    pts = np.array([[0.3, a, 0.12 + b] for a in g for b in g], np.float32)
    p = np.zeros((64, 3), np.float32)
    p[: len(pts)] = pts
    vox = VoxelSet(points=jnp.asarray(p), mask=jnp.arange(64) < len(pts), voxel_size=0.03)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=4, cbf_iters=3, cbf_field=True)
    key, qs, qg = jax.random.key(5), jnp.asarray([0.3, -0.5]), jnp.asarray([-1.2, 1.0])
    g0 = GuideParams.create(lambda_cfg=1.0, lambda_cbf=0.0, eps=0.05)
    plain = denoise(tiny_model.params, arm2, vox, qs, qg, key, g0, cfg)
    shaped = denoise(tiny_model.params, arm2, vox, qs, qg, key, g0.replace(lambda_cbf=jnp.float32(1e8)), cfg)
    off = denoise(tiny_model.params, arm2, vox, qs, qg, key, g0, dataclasses.replace(cfg, cbf_field=False))
    np.testing.assert_allclose(np.asarray(plain), np.asarray(off), atol=1e-6)  # lambda 0: the form does not matter

    def violation(paths):  # the pinned start violates the barrier itself: measured relaxed at the ends
        return sum(float(loss_ref(arm2, x, x, vox, g0.replace(end_taper=jnp.float32(1.0)))) for x in paths)

    assert violation(plain) > 0.0
    assert violation(shaped) < 0.5 * violation(plain)


def test_a_reach_beyond_the_field_is_a_typed_error(tiny_model, arm2):
    """eps + the largest sphere radius at or past `FIELD_WINDOW_M` (where the field stops being exact) is refused with
    what was wrong and what to do, before any work; the pair form takes it."""
    from gadget_jax.check.field import FIELD_WINDOW_M
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling.reverse import resolve_guide

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2, cbf_field=True)
    far = GuideParams.create(eps=FIELD_WINDOW_M)
    with pytest.raises(ConfigurationError, match="cbf_field reads distances below"):
        resolve_guide(far, cfg, arm2)
    assert resolve_guide(far, dataclasses.replace(cfg, cbf_field=False), arm2) is far
    assert resolve_guide(G, cfg, arm2) is G


@pytest.mark.parametrize("setting", ["off", "on"])
def test_select_and_cond_branches_give_one_loss_and_gradient(arm2, case, setting):
    """`cbf.BRANCHES`: the accelerators' select and the CPU's cond compute the same loss and gradient, with every term
    that a traced guidance value switches off (the default) and with all of them on (alpha < 1, the self barrier, the
    end relaxation)."""
    from gadget_jax.sampling import cbf

    x_t, x_prev, vox, f = case
    g = G if setting == "off" else G.replace(alpha_cbf=jnp.float32(0.6), lambda_self=jnp.float32(1e3),
                                                 end_taper=jnp.float32(2.0))
    out = {}
    for mode in ("cond", "select", "known"):
        cbf.BRANCHES = None if mode == "known" else mode
        gm = cbf.static_switches(g) if mode == "known" else g  # known: each term traced in or left out
        assert (gm.switches is None) == (mode != "known")
        try:  # traced afresh in each mode (the jitted `loss` / `grad` above would reuse one trace)
            fresh = lambda *a: cbf_field_loss(*a)  # noqa: E731  a new function: a new jit cache
            out[mode] = (float(jax.jit(fresh)(arm2, x_t, x_prev, f, vox, gm)),
                         np.asarray(jax.jit(jax.grad(fresh, argnums=2))(arm2, x_t, x_prev, f, vox, gm)))
        finally:
            cbf.BRANCHES = None
    assert out["cond"][0] > 0.0
    for mode in ("select", "known"):
        assert out[mode][0] == pytest.approx(out["cond"][0], rel=1e-6)
        np.testing.assert_allclose(out[mode][1], out["cond"][1], rtol=1e-5, atol=1e-12)
        assert np.isfinite(out[mode][1]).all()


def test_the_switches_are_read_from_the_values_at_each_entry():
    """`static_switches` reads which terms the values turn on (a value replaced after `create` is read again, so a
    switch cannot go stale), and under a trace keeps what the entry point outside it read."""
    from gadget_jax.sampling import cbf

    g = cbf.static_switches(G)
    assert G.switches is None and g.switches == (False, False, False, False) and g.switch("self") is False
    on = cbf.static_switches(g.replace(alpha_cbf=jnp.float32(0.6), smooth_width=jnp.float32(2.0)))
    assert on.switches == (True, False, False, True) and on.switch("h_t") and on.switch("smooth")
    assert cbf.static_switches(G.replace(alpha_cbf=jnp.float32(1.0 - 1e-7))).switch("h_t")  # 1 - alpha != 0 in float32
    several = jax.tree.map(lambda v: jnp.stack([v, v]), G)  # settings with a leading axis, to vmap over: unknown
    assert cbf.static_switches(several).switches is None
    seen = []
    jax.jit(lambda gg: seen.append(cbf.static_switches(gg).switches) or gg.eps)(on)
    assert seen == [on.switches]  # a static field: it crosses the jit boundary, and the traced values are not read


def test_a_guided_entry_traces_only_the_terms_that_are_on(tiny_model, arm2, monkeypatch):
    """`denoise` (a `guided_jit` entry) with every term off is a smaller program than the same function traced with
    the switches unknown (the select mode's both sides of every term, the smoothing matrix's inverse): the
    terms that are off are not in it. `device_latency --switches traced` (the GPU A/B) gives the unknown one."""
    from experiments.bench import device_latency
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling import cbf

    vox = VoxelSet(points=jnp.zeros((64, 3)), mask=jnp.arange(64) < 4, voxel_size=0.03)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2, cbf_iters=1, cbf_field=True, num_steps=2, cbf_last_steps=1)
    args = (tiny_model.params, arm2, vox, jnp.asarray([0.3, -0.5]), jnp.asarray([-1.2, 1.0]), jax.random.key(0), G)
    cbf.BRANCHES = "select"
    try:
        known = denoise.lower(*args, cfg).as_text()
        unknown = jax.jit(denoise.__wrapped__, static_argnames=("cfg",)).lower(*args, cfg).as_text()
    finally:
        cbf.BRANCHES = None
    count = lambda text: sum(" = " in line for line in text.splitlines())  # noqa: E731  ops of the module
    assert count(known) < 0.9 * count(unknown), (count(known), count(unknown))
    with pytest.raises(ConfigurationError, match="allowed"):
        device_latency.use_switches("static")
    monkeypatch.setattr(cbf, "static_switches", cbf.static_switches)  # restored at the end
    cbf.BRANCHES = "select"
    try:
        device_latency.use_switches("traced")
        assert count(denoise.lower(*args, cfg).as_text()) == count(unknown)
    finally:
        cbf.BRANCHES = None
        monkeypatch.undo()
        jax.clear_caches()


@pytest.mark.slow  # slow: compiles the reverse process twice in each mode
def test_select_and_cond_branches_give_one_sample(tiny_model, arm2):
    """The reverse process with the smoothed CBF step (smooth_width > 0) and without: the same samples in both modes,
    and with the switches read at the entry (`denoise`, a `guided_jit`)."""
    from gadget_jax.sampling import cbf

    g = np.linspace(-0.06, 0.06, 5)
    pts = np.array([[0.3, a, 0.12 + b] for a in g for b in g], np.float32)
    p = np.zeros((64, 3), np.float32)
    p[: len(pts)] = pts
    vox = VoxelSet(points=jnp.asarray(p), mask=jnp.arange(64) < len(pts), voxel_size=0.03)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=3, cbf_iters=2, cbf_field=True, num_steps=6, cbf_last_steps=3)
    key, qs, qg = jax.random.key(2), jnp.asarray([0.3, -0.5]), jnp.asarray([-1.2, 1.0])
    for width in (0.0, 2.0):
        g0 = GuideParams.create(lambda_cfg=1.0, lambda_cbf=1e8, eps=0.05, smooth_width=width)
        out = {}
        for mode in ("cond", "select"):
            cbf.BRANCHES = mode
            try:
                fresh = jax.jit(denoise.__wrapped__, static_argnames=("cfg",))  # traced in this mode
                out[mode] = np.asarray(fresh(tiny_model.params, arm2, vox, qs, qg, key, g0, cfg))
            finally:
                cbf.BRANCHES = None
        out["known"] = np.asarray(denoise(tiny_model.params, arm2, vox, qs, qg, key, g0, cfg))  # the switches read
        np.testing.assert_allclose(out["select"], out["cond"], atol=1e-5)
        np.testing.assert_allclose(out["known"], out["cond"], atol=1e-5)
