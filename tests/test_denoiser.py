"""Temporal U-Net, condition fusion, null condition and the `GadgetNet` method API; normalisation."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.model.config import PANDA_Q_LIMITS, DenoiserConfig, ModelConfig
from gadget_jax.model.denoiser import mish, timestep_embedding
from gadget_jax.model.network import GadgetNet, init_params
from gadget_jax.model.normalize import normalize, pin_ends, unnormalize

CFG = ModelConfig.tiny()
NET = GadgetNet(CFG)
T, DOF, N, C, D = (CFG.denoiser.horizon, CFG.denoiser.dof, CFG.encoder.num_points, CFG.denoiser.context_dim,
                   CFG.encoder.latent_dim)


@pytest.fixture(scope="module")
def params():
    return init_params(CFG, jax.random.key(0))


@pytest.fixture(scope="module")
def fns():
    """Jitted methods (each compiled once per input shape)."""
    m = lambda name: jax.jit(lambda p, *a: NET.apply({"params": p}, *a, method=name))  # noqa: E731
    return {"encode": m("encode"), "context": m("context"), "eps": m("eps"), "call": m("__call__"),
            "null": jax.jit(lambda p: NET.apply({"params": p}, method="null_context"))}


@functools.partial(jax.jit, static_argnums=1)
def _inputs(key, B):
    ks = jax.random.split(key, 6)
    x = jax.random.normal(ks[0], (B, T, DOF))
    t = jax.random.randint(ks[1], (B,), 0, CFG.diffusion.num_steps)
    qs, qg = jax.random.uniform(ks[2], (B, DOF), minval=-1, maxval=1), jax.random.uniform(ks[3], (B, DOF), minval=-1)
    pts = jax.random.uniform(ks[4], (B, N, 3), minval=-0.5, maxval=1.0)
    mask = jax.random.uniform(ks[5], (B, N)) < 0.7
    return x, t, qs, qg, pts, mask


def test_method_shapes(params, fns):
    x, t, qs, qg, pts, mask = _inputs(jax.random.key(1), 2)
    phi = fns["encode"](params, pts, mask)
    assert phi.shape == (2, D)
    ctx = fns["context"](params, qs, qg, phi)
    assert ctx.shape == (2, C)
    assert fns["null"](params).shape == (C,)
    assert fns["eps"](params, x, t, ctx).shape == (2, T, DOF)
    # unbatched, and two leading batch dims with a shared (broadcast) null context: shapes only (no compile)
    eps_shape = lambda *a: jax.eval_shape(lambda: NET.apply({"params": params}, *a, method="eps")).shape  # noqa: E731
    assert eps_shape(x[0], t[0], ctx[0]) == (T, DOF)
    assert eps_shape(jnp.stack([x, x]), jnp.stack([t, t]), fns["null"](params)) == (2, 2, T, DOF)


def test_batch_rows_are_independent(params, fns):
    """Each row's output depends only on that row (no batch statistics leak across examples)."""
    x, t, qs, qg, pts, mask = _inputs(jax.random.key(2), 2)
    ctx = fns["context"](params, qs, qg, fns["encode"](params, pts, mask))
    eps = fns["eps"](params, x, t, ctx)
    x2, t2, ctx2 = x.at[1].multiply(3.0), t.at[1].add(7), ctx.at[1].multiply(-1.0)
    eps2 = fns["eps"](params, x2, t2, ctx2)
    np.testing.assert_allclose(eps2[0], eps[0], atol=1e-6)
    assert np.abs(eps2[1] - eps[1]).max() > 1e-3
    # the same example in both rows gives the same output
    eps3 = fns["eps"](params, jnp.stack([x[0], x[0]]), jnp.stack([t[0], t[0]]), jnp.stack([ctx[0], ctx[0]]))
    np.testing.assert_allclose(eps3[1], eps[0], atol=1e-5)


def test_call_composes_methods_and_drop_uses_null(params, fns):
    x, t, qs, qg, pts, mask = _inputs(jax.random.key(3), 2)
    ctx = fns["context"](params, qs, qg, fns["encode"](params, pts, mask))
    drop = jnp.array([False, True])
    out = fns["call"](params, x, t, qs, qg, pts, mask, drop)
    expected = fns["eps"](params, x, t, jnp.stack([ctx[0], fns["null"](params)]))
    np.testing.assert_allclose(out, expected, atol=1e-5)
    # the dropped row ignores the scene and the start/goal; the kept row does not
    pts2, qs2 = pts + 0.3, -qs
    out2 = fns["call"](params, x, t, qs2, qg, pts2, mask, drop)
    np.testing.assert_allclose(out2[1], out[1], atol=1e-6)
    assert np.abs(out2[0] - out[0]).max() > 1e-4


def test_unconditional_branch_needs_no_encoder(params):
    """CFG's null branch traces with the encoder (and fusion) parameters absent (Flax would raise
    a missing-parameter error if `null_context` or `eps` touched them)."""
    unet_only = {k: v for k, v in params.items() if k not in ("encoder", "fusion")}
    null = NET.apply({"params": unet_only}, method="null_context")
    np.testing.assert_array_equal(null, params["null_ctx"])
    x, t, *_ = _inputs(jax.random.key(4), 2)
    out = jax.eval_shape(lambda: NET.apply({"params": unet_only}, x, t, null, method="eps"))
    assert out.shape == (2, T, DOF)
    with pytest.raises(Exception, match="encoder"):  # whereas the conditional branch does need it
        jax.eval_shape(lambda: NET.apply({"params": unet_only}, jnp.zeros((N, 3)), jnp.ones(N, bool), method="encode"))


def test_eps_depends_on_t_and_ctx(params, fns):
    x, t, qs, qg, pts, mask = _inputs(jax.random.key(5), 2)
    ctx = fns["context"](params, qs, qg, fns["encode"](params, pts, mask))
    e = fns["eps"](params, x, t, ctx)
    assert np.abs(fns["eps"](params, x, t + 5, ctx) - e).max() > 1e-4
    assert np.abs(fns["eps"](params, x, t, ctx[::-1]) - e).max() > 1e-4


def test_wrong_shapes_raise(params):
    x, t, *_ = _inputs(jax.random.key(6), 2)
    null = params["null_ctx"]
    eps = lambda x, c: jax.eval_shape(lambda: NET.apply({"params": params}, x, t, c, method="eps"))  # noqa: E731
    with pytest.raises(ConfigurationError, match="x_t must be"):
        eps(x[..., :6], null)  # wrong dof
    with pytest.raises(ConfigurationError, match="divisible"):
        eps(x[:, :15], null)  # T not divisible by 2
    with pytest.raises(ConfigurationError, match="ctx must be"):
        eps(x, null[:5])


def test_config_validation():
    with pytest.raises(GadgetError, match="horizon"):
        dataclasses.replace(CFG, denoiser=dataclasses.replace(CFG.denoiser, horizon=18, channel_mults=(1, 2, 4)))
    with pytest.raises(GadgetError, match="q_limits"):
        dataclasses.replace(CFG, denoiser=dataclasses.replace(CFG.denoiser, dof=6))
    with pytest.raises(GadgetError, match="num_groups"):
        ModelConfig(denoiser=DenoiserConfig(base_channels=12, num_groups=8))
    six = CFG.with_robot("six", [(-1.0, 1.0)] * 6)
    assert six.denoiser.dof == 6 and len(six.q_limits) == 6


def test_mish_equals_its_definition_and_gradient():
    """The one-exp Mish equals x tanh(softplus(x)) (float64 reference) to float32 rounding, with the
    reference's gradient, over the whole float32 range that matters (no overflow, no NaN)."""
    x = np.concatenate([np.linspace(-100.0, 100.0, 200_001), [-1e4, -88.0, -20.0, 0.0, 20.0, 20.0001, 1e4]])
    x32 = jnp.asarray(x, jnp.float32)
    x64 = np.asarray(x32, np.float64)
    ref = x64 * np.tanh(np.logaddexp(0.0, x64))
    y = np.asarray(mish(x32), np.float64)
    assert np.all(np.isfinite(y))
    np.testing.assert_allclose(y, ref, rtol=1e-6, atol=1e-30)
    g = np.asarray(jax.vmap(jax.grad(mish))(x32), np.float64)
    th, sig = np.tanh(np.logaddexp(0.0, x64)), 0.5 * (1.0 + np.tanh(0.5 * x64))  # sigmoid = softplus'
    g_ref = th + x64 * (1.0 - th ** 2) * sig  # d/dx x tanh(softplus(x))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(g, g_ref, rtol=1e-5, atol=1e-6)


def test_timestep_embedding():
    e = timestep_embedding(jnp.array([0, 7]), 8)
    assert e.shape == (2, 8)
    np.testing.assert_allclose(e[0], [1, 1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(e[1, 0], np.cos(7.0), rtol=1e-6)  # lowest frequency index 0 is w = 1


def test_normalize_roundtrip_and_limits():
    lim = np.asarray(PANDA_Q_LIMITS, np.float32)
    ends = jax.jit(normalize)(np.stack([lim[:, 0], lim[:, 1], lim.mean(1)]), lim)
    np.testing.assert_allclose(ends, [-np.ones(7), np.ones(7), np.zeros(7)], atol=1e-6)
    u = np.linspace(0.0, 1.0, 5 * 9 * 7, dtype=np.float32).reshape(5, 9, 7)
    q = lim[:, 0] + u * (lim[:, 1] - lim[:, 0])
    np.testing.assert_allclose(jax.jit(lambda q: unnormalize(normalize(q, lim), lim))(q), q, atol=1e-5)


def test_pin_ends():
    x = jax.random.normal(jax.random.key(0), (3, T, DOF))
    qs, qg = jnp.full((3, DOF), 0.5), jnp.full((3, DOF), -0.5)
    pin = jax.jit(pin_ends)
    y = pin(x, qs, qg)
    np.testing.assert_array_equal(y[:, 0], qs)
    np.testing.assert_array_equal(y[:, -1], qg)
    np.testing.assert_array_equal(y[:, 1:-1], x[:, 1:-1])
    # one start/goal broadcast over a batch
    np.testing.assert_array_equal(pin(x, qs[0], qg[0]), y)
