"""Cosine DDPM schedule: closed forms and the Gaussian identities (checked against float64 numpy)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.model.config import DiffusionConfig
from gadget_jax.model.schedule import (
    cosine_alphas_cumprod,
    make_schedule,
    posterior_mean,
    posterior_mean_from_eps,
    posterior_variance,
    predict_x0,
    q_sample,
)

CFG = DiffusionConfig(num_steps=100)
# jitted once each: eager JAX compiles every primitive separately, which is slower on CPU
q_sample, predict_x0, posterior_mean = jax.jit(q_sample), jax.jit(predict_x0), jax.jit(posterior_mean)
posterior_mean_from_eps, posterior_variance = jax.jit(posterior_mean_from_eps), jax.jit(posterior_variance)


@functools.partial(jax.jit, static_argnums=1)
def _draw(key, shape):
    """x0 uniform in [-1, 1] and standard normal noise of `shape`."""
    k1, k2 = jax.random.split(key)
    return jax.random.uniform(k1, shape, minval=-1, maxval=1), jax.random.normal(k2, shape)


@pytest.fixture(scope="module")
def sched():
    return make_schedule(CFG)


def test_alphas_cumprod_monotone_in_unit_interval(sched):
    ac = np.asarray(sched.alphas_cumprod)
    assert ac.shape == (CFG.num_steps,)
    assert np.all(ac > 0) and np.all(ac <= 1)
    assert np.all(np.diff(ac) < 0)
    b = np.asarray(sched.betas)
    assert np.all(b > 0) and np.all(b <= CFG.max_beta + 1e-7)
    assert b[-1] == pytest.approx(CFG.max_beta)  # the cosine schedule hits the clip at t = K - 1


def test_matches_nichol_dhariwal_closed_form(sched):
    # abar(t) = cos^2(((t/K + s)/(1 + s)) pi/2) / cos^2((s/(1 + s)) pi/2), eq. 17; our index t is step t + 1.
    K, s = CFG.num_steps, CFG.cosine_s
    t = np.arange(1, K + 1) / K
    f = lambda u: np.cos((u + s) / (1 + s) * np.pi / 2) ** 2  # noqa: E731
    expected = f(t) / f(0.0)
    # identical until the beta clip at the very end changes the last value
    np.testing.assert_allclose(np.asarray(sched.alphas_cumprod)[:-1], expected[:-1], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(cosine_alphas_cumprod(K, s)[1:-1], expected[:-1], rtol=1e-12)
    np.testing.assert_allclose(np.cumprod(1 - np.asarray(sched.betas, np.float64)), np.asarray(sched.alphas_cumprod),
                               rtol=1e-5, atol=1e-8)


def test_q_sample_closed_form_and_batched_t(sched):
    x0, noise = _draw(jax.random.key(0), (4, 16, 7))
    t = jnp.array([0, 10, 50, 99])
    xt = q_sample(sched, x0, t, noise)
    ac = np.asarray(sched.alphas_cumprod, np.float64)[np.asarray(t)][:, None, None]
    np.testing.assert_allclose(xt, np.sqrt(ac) * x0 + np.sqrt(1 - ac) * noise, rtol=1e-5, atol=1e-6)
    # scalar t on one trajectory == the batched row
    np.testing.assert_allclose(q_sample(sched, x0[2], 50, noise[2]), xt[2], rtol=1e-6, atol=1e-7)
    # predict_x0 inverts q_sample given the true noise (not at t = K - 1, where sqrt(abar) ~ 1e-4
    # amplifies float32 rounding)
    np.testing.assert_allclose(predict_x0(sched, xt, t, noise)[:3], x0[:3], atol=2e-5)


def test_posterior_matches_gaussian_conditioning(sched):
    """q(x_{t-1} | x_t, x_0) by conditioning the joint Gaussian, independent of the DDPM coefficients."""
    x0, noise = _draw(jax.random.key(1), (6, 8, 3))
    t = jnp.array([1, 2, 5, 30, 70, 99])
    xt = q_sample(sched, x0, t, noise)
    ac = np.asarray(sched.alphas_cumprod, np.float64)
    b = np.asarray(sched.betas, np.float64)
    tt = np.asarray(t)
    ac_prev, ac_t, a_t = ac[tt - 1], ac[tt], 1 - b[tt]
    # x_{t-1} ~ N(sqrt(ac_prev) x0, 1 - ac_prev); x_t = sqrt(a_t) x_{t-1} + sqrt(b_t) e
    cov12, var2 = np.sqrt(a_t) * (1 - ac_prev), 1 - ac_t
    mu1, mu2 = np.sqrt(ac_prev), np.sqrt(ac_t)
    sh = (-1, 1, 1)
    x0n, xtn = np.asarray(x0, np.float64), np.asarray(xt, np.float64)
    mean = mu1.reshape(sh) * x0n + (cov12 / var2).reshape(sh) * (xtn - mu2.reshape(sh) * x0n)
    var = (1 - ac_prev) - cov12**2 / var2
    np.testing.assert_allclose(posterior_mean(sched, x0, xt, t), mean, atol=1e-5)
    np.testing.assert_allclose(posterior_variance(sched, t), var, rtol=1e-4, atol=1e-8)
    # eps parameterisation with the true noise gives the same mean
    np.testing.assert_allclose(posterior_mean_from_eps(sched, xt, t, noise), mean, atol=2e-4)


def test_posterior_variance_is_beta_tilde(sched):
    v = np.asarray(posterior_variance(sched, jnp.arange(CFG.num_steps)))
    assert v[0] == 0.0  # the final reverse step adds no noise
    b = np.asarray(sched.betas)
    assert np.all(v[1:] > 0) and np.all(v <= b + 1e-7)  # beta_tilde <= beta
    assert np.all(np.isfinite(np.asarray(sched.posterior_log_variance_clipped)))


def test_schedule_is_a_pytree_usable_under_jit(sched):
    f = jax.jit(lambda s, x: q_sample(s, x, jnp.array(3), jnp.zeros_like(x)))
    x = jnp.ones((2, 4, 7))
    np.testing.assert_allclose(f(sched, x), np.sqrt(float(sched.alphas_cumprod[3])) * np.ones((2, 4, 7)), rtol=1e-6)
