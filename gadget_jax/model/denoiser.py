"""Temporal U-Net eps_theta(x_t, t, ctx) and the condition fusion y = (q_start, q_goal, phi) -> ctx.

The U-Net follows Diffuser's (Janner et al. 2022) temporal U-Net: 1-D convolutions over the T
waypoints with the joints as channels, residual blocks with GroupNorm and Mish, stride-2 down-sampling,
nearest-neighbour up-sampling and skip connections. Every residual block is conditioned by FiLM
(Perez et al. 2018): a per-channel scale and shift computed from [timestep embedding, ctx].

All modules accept arbitrary leading batch dimensions: x (..., T, dof), t (...,), ctx (..., C).
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from gadget_jax.errors import ConfigurationError
from gadget_jax.model.config import DenoiserConfig


def mish(x: jax.Array) -> jax.Array:
    """Mish, x tanh(softplus(x)) (Misra 2019), with one exp instead of exp, log1p and tanh.

    tanh(softplus(x)) = ((1 + e^x)^2 - 1) / ((1 + e^x)^2 + 1) = n / (n + 2) with n = e^x (e^x + 2);
    no cancellation for x -> -inf (n -> 2 e^x), and for x > 20 the factor is 1 in float32. The same
    function as `jax.nn.mish` to float32 rounding (tests/test_denoiser.py); on a 2-core CPU the U-Net
    pass at B = 30 takes ~27 ms instead of ~42 ms (an ad-hoc probe, commit e4da692): the transcendentals of
    `jax.nn.mish` were about half of the pass.
    """
    e = jnp.exp(jnp.minimum(x, 20.0))
    n = e * (e + 2.0)
    return jnp.where(x > 20.0, x, x * n / (n + 2.0))


def timestep_embedding(t: jax.Array, dim: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding of integer timesteps (Vaswani et al. 2017; as in DDPM).

    Args:
        t: (...,) timesteps (int or float).
        dim: even embedding size.

    Returns:
        (..., dim) [cos(t w_k), sin(t w_k)], w_k = max_period ** (-k / (dim / 2)).
    """
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(t, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


class ContextFusion(nn.Module):
    """y = (q_start_n, q_goal_n, phi) -> ctx (C,) by a two-layer MLP on the concatenation."""

    cfg: DenoiserConfig

    @nn.compact
    def __call__(self, q_start_n: jax.Array, q_goal_n: jax.Array, phi: jax.Array) -> jax.Array:
        """Fuse the condition.

        Args:
            q_start_n, q_goal_n: (..., dof) normalised start and goal.
            phi: (..., D) scene latent.

        Returns:
            (..., C) context, C = cfg.context_dim.
        """
        y = jnp.concatenate([q_start_n, q_goal_n, phi], axis=-1)
        h = mish(nn.Dense(self.cfg.context_dim)(y))
        return nn.Dense(self.cfg.context_dim)(h)


class ResBlock1D(nn.Module):
    """Conv-GN-Mish, FiLM, Conv-GN-Mish, plus a (1x1-projected) residual. x (..., T, Cin) -> (..., T, Cout)."""

    channels: int
    kernel_size: int
    num_groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        gn = lambda: nn.GroupNorm(num_groups=self.num_groups, reduction_axes=(-2, -1))  # noqa: E731
        h = mish(gn()(nn.Conv(self.channels, (self.kernel_size,))(x)))
        scale, shift = jnp.split(nn.Dense(2 * self.channels)(mish(cond)), 2, axis=-1)  # (..., C) each
        h = h * (1.0 + scale[..., None, :]) + shift[..., None, :]
        h = mish(gn()(nn.Conv(self.channels, (self.kernel_size,))(h)))
        res = x if x.shape[-1] == self.channels else nn.Conv(self.channels, (1,))(x)
        return h + res


class TemporalUNet(nn.Module):
    """eps_theta(x_t, t, ctx): noise prediction for a (batch of) trajectories."""

    cfg: DenoiserConfig

    @nn.compact
    def __call__(self, x_t: jax.Array, t: jax.Array, ctx: jax.Array) -> jax.Array:
        """Predict the noise in x_t.

        Args:
            x_t: (..., T, dof) noisy normalised trajectories, T divisible by cfg.downsample_factor.
            t: (...,) int diffusion timesteps (batch shape of x_t, or a scalar).
            ctx: (..., C) context (from `ContextFusion` or the null context), broadcastable to the batch.

        Returns:
            (..., T, dof) predicted noise.
        """
        cfg = self.cfg
        if x_t.ndim < 2 or x_t.shape[-1] != cfg.dof or x_t.shape[-2] % cfg.downsample_factor:
            raise ConfigurationError(
                f"TemporalUNet: x_t must be (..., T, {cfg.dof}) with T divisible by {cfg.downsample_factor}, "
                f"got {tuple(x_t.shape)}")
        if ctx.shape[-1] != cfg.context_dim:
            raise ConfigurationError(f"TemporalUNet: ctx must be (..., {cfg.context_dim}), got {tuple(ctx.shape)}")
        batch = x_t.shape[:-2]
        temb = timestep_embedding(jnp.broadcast_to(t, batch), cfg.time_dim)
        temb = nn.Dense(cfg.time_dim)(mish(nn.Dense(4 * cfg.time_dim)(temb)))
        cond = jnp.concatenate([temb, jnp.broadcast_to(ctx, batch + ctx.shape[-1:])], axis=-1)

        chans = [cfg.base_channels * m for m in cfg.channel_mults]
        block = lambda c: ResBlock1D(c, cfg.kernel_size, cfg.num_groups)  # noqa: E731
        h = nn.Conv(chans[0], (cfg.kernel_size,))(x_t)
        skips = []
        for i, c in enumerate(chans):
            for _ in range(cfg.num_res_blocks):
                h = block(c)(h, cond)
            skips.append(h)
            if i < len(chans) - 1:
                h = nn.Conv(c, (3,), strides=(2,))(h)  # T -> T / 2 ('SAME' padding)
        for _ in range(2):
            h = block(chans[-1])(h, cond)
        for i in reversed(range(len(chans))):
            h = jnp.concatenate([h, skips[i]], axis=-1)
            for _ in range(cfg.num_res_blocks):
                h = block(chans[i])(h, cond)
            if i > 0:
                h = nn.Conv(chans[i - 1], (3,))(jnp.repeat(h, 2, axis=-2))  # T / 2 -> T
        h = mish(nn.GroupNorm(num_groups=cfg.num_groups, reduction_axes=(-2, -1))(h))
        return nn.Conv(cfg.dof, (1,))(h)
