"""PointNet scene encoder: shapes, padding and permutation invariance, empty scenes, batching."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.errors import SceneError
from gadget_jax.model.config import EncoderConfig
from gadget_jax.model.encoder import PointNet, masked_max

CFG = EncoderConfig(num_points=64, hidden=(16, 32), latent_dim=16)
NET = PointNet(CFG)


@pytest.fixture(scope="module")
def setup():
    k1, k2 = jax.random.split(jax.random.key(0))
    points = jax.random.uniform(k1, (CFG.num_points, 3), minval=-0.5, maxval=1.0)
    mask = jnp.arange(CFG.num_points) < 40  # 40 real points, 24 padded
    params = jax.jit(NET.init)(k2, points, mask)
    return params, points, mask, jax.jit(NET.apply)


def test_shapes_single_and_batched(setup):
    params, points, mask, apply = setup
    assert apply(params, points, mask).shape == (CFG.latent_dim,)
    pb, mb = jnp.stack([points, points[::-1]]), jnp.stack([mask, mask[::-1]])
    out = apply(params, pb[None], mb[None])
    assert out.shape == (1, 2, CFG.latent_dim)
    # batched == one at a time (and the reversed copy is the same scene)
    np.testing.assert_allclose(out[0, 0], apply(params, points, mask), atol=1e-6)
    np.testing.assert_allclose(out[0, 1], out[0, 0], atol=1e-6)


def test_padding_invariance(setup):
    params, points, mask, apply = setup
    phi = apply(params, points, mask)
    # rewrite the padded rows with garbage, including NaN and huge values: phi must not move
    garbage = jax.random.normal(jax.random.key(1), points.shape) * 1e3
    garbage = garbage.at[-1].set(jnp.nan)
    p2 = jnp.where(mask[:, None], points, garbage)
    np.testing.assert_allclose(apply(params, p2, mask), phi, atol=1e-6)
    # and the padding does not change the gradient w.r.t. the parameters either (no NaN leak)
    loss = jax.jit(lambda pr, p: jnp.sum(NET.apply(pr, p, mask) ** 2))
    g1, g2 = jax.grad(loss)(params, points), jax.grad(loss)(params, p2)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), g1, g2)
    # unmasking a padded, outlying point does change phi (the mask is not ignored)
    far = points.at[45].set(jnp.array([3.0, -3.0, 3.0]))
    assert np.abs(apply(params, far, mask.at[45].set(True)) - phi).max() > 1e-3


def test_permutation_invariance(setup):
    params, points, mask, apply = setup
    perm = jax.random.permutation(jax.random.key(2), CFG.num_points)
    np.testing.assert_allclose(apply(params, points[perm], mask[perm]), apply(params, points, mask), atol=1e-6)


def test_empty_scene_is_finite_and_differentiable(setup):
    params, points, _, apply = setup
    empty = jnp.zeros(CFG.num_points, bool)
    phi = apply(params, points, empty)
    assert np.all(np.isfinite(phi))
    g = jax.jit(jax.grad(lambda pr: jnp.sum(NET.apply(pr, points, empty) ** 2)))(params)
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(g))


def test_masked_max_closed_form():
    h = jnp.array([[1.0, -5.0], [3.0, -2.0], [100.0, 100.0]])
    np.testing.assert_allclose(masked_max(h, jnp.array([True, True, False])), [3.0, -2.0])
    np.testing.assert_allclose(masked_max(h, jnp.zeros(3, bool)), [0.0, 0.0])


def test_wrong_point_count_raises(setup):
    params, points, mask, _ = setup
    with pytest.raises(SceneError, match="expected points"):
        NET.apply(params, points[:10], mask[:10])
