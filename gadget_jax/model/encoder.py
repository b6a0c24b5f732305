"""PointNet scene encoder (Qi et al. 2017) over padded occupied-voxel centres.

phi(s) = rho(max_{i : mask_i} h(p_i)): a shared per-point MLP h, a masked max-pool over points, and a
small MLP rho on the pooled feature. Max-pooling makes phi invariant to the order of the points, and
masking makes it invariant to the padding: padded entries are zeroed before h (so NaN or garbage
padding cannot leak into values or gradients) and replaced by a finite fill before the max. A scene
with no occupied voxels pools to zeros, so phi stays finite.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from gadget_jax.errors import SceneError
from gadget_jax.model.config import EncoderConfig


def masked_max(h: jax.Array, mask: jax.Array) -> jax.Array:
    """Max over the point axis of the valid rows; zeros if there are none.

    Args:
        h: (..., N, F) per-point features.
        mask: (..., N) bool, True for valid points.

    Returns:
        (..., F) the feature-wise max over valid points (0 where no point is valid).
    """
    fill = jnp.finfo(h.dtype).min
    pooled = jnp.max(jnp.where(mask[..., None], h, fill), axis=-2)
    return jnp.where(jnp.any(mask, axis=-1, keepdims=True), pooled, 0.0)


class PointNet(nn.Module):
    """Scene encoder: padded voxel centres + mask -> global latent phi(s).

    Attributes:
        cfg: the encoder config (widths, latent size, workspace normalisation).
    """

    cfg: EncoderConfig

    @nn.compact
    def __call__(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        """Encode one scene or a batch of scenes.

        Args:
            points: (..., N, 3) occupied-voxel centres, m, robot base frame; N = cfg.num_points.
            mask: (..., N) bool, True for real points (False rows are padding and are ignored).

        Returns:
            (..., D) phi(s), D = cfg.latent_dim.
        """
        cfg = self.cfg
        if points.shape[-2:] != (cfg.num_points, 3) or mask.shape != points.shape[:-1]:
            raise SceneError(f"PointNet: expected points (..., {cfg.num_points}, 3) and mask of the same leading "
                             f"shape, got points {tuple(points.shape)} and mask {tuple(mask.shape)}")
        mask = mask.astype(bool)
        p = (points - jnp.asarray(cfg.center, points.dtype)) / cfg.scale
        h = jnp.where(mask[..., None], p, 0.0)
        for width in cfg.hidden:
            h = nn.gelu(nn.Dense(width)(h))
        g = masked_max(h, mask)  # (..., F)
        g = nn.gelu(nn.Dense(cfg.latent_dim)(g))
        return nn.Dense(cfg.latent_dim)(g)
