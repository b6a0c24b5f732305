"""DDPM noise schedule (cosine, Nichol & Dhariwal 2021) and its closed-form Gaussian identities.

Notation (Ho et al. 2020, "DDPM"): t = 0 .. K-1 indexes the K diffusion steps (step t maps x_t to
x_{t+1} in the paper's 1-based numbering, i.e. our `t` is the paper's t - 1); `alphas_cumprod[t]` is
abar_t = prod_{s <= t} (1 - beta_s).

* forward:  q(x_t | x_0) = N(sqrt(abar_t) x_0, (1 - abar_t) I)                        (DDPM eq. 4)
* posterior: q(x_{t-1} | x_t, x_0) = N(mu_tilde, beta_tilde_t I) with
  mu_tilde = c1_t x_0 + c2_t x_t, c1_t = beta_t sqrt(abar_{t-1}) / (1 - abar_t),
  c2_t = sqrt(alpha_t) (1 - abar_{t-1}) / (1 - abar_t), beta_tilde_t = beta_t (1 - abar_{t-1}) / (1 - abar_t)
                                                                                         (DDPM eq. 6-7)
* eps parameterisation: x_0 = (x_t - sqrt(1 - abar_t) eps) / sqrt(abar_t)                (DDPM eq. 11)

The reverse process uses the fixed variance sigma_t^2 = beta_tilde_t ("fixed small", DDPM sec. 3.2,
the choice of Diffuser and MPD); it is 0 at t = 0, so the last reverse step adds no noise.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.model.config import DiffusionConfig


@struct.dataclass
class Schedule:
    """Per-step schedule arrays, each (K,) float32. Index with an int timestep t in [0, K)."""

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array  # abar_t
    alphas_cumprod_prev: jax.Array  # abar_{t-1}, with abar_{-1} = 1
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    posterior_mean_coef1: jax.Array  # c1_t, multiplies x_0
    posterior_mean_coef2: jax.Array  # c2_t, multiplies x_t
    posterior_variance: jax.Array  # beta_tilde_t (0 at t = 0)
    posterior_log_variance_clipped: jax.Array  # log(max(beta_tilde_t, beta_tilde_1)), finite at t = 0
    num_steps: int = struct.field(pytree_node=False)


def cosine_alphas_cumprod(num_steps: int, s: float = 0.008) -> np.ndarray:
    """abar(t) = f(t) / f(0), f(t) = cos^2(((t / K) + s) / (1 + s) * pi / 2), for t = 0 .. K.

    Nichol & Dhariwal (2021), eq. 17. Returns (K + 1,) float64 with abar(0) = 1.
    """
    t = np.arange(num_steps + 1, dtype=np.float64) / num_steps
    f = np.cos((t + s) / (1.0 + s) * np.pi / 2.0) ** 2
    return f / f[0]


def make_schedule(cfg: DiffusionConfig) -> Schedule:
    """Build the cosine DDPM schedule for `cfg.num_steps` steps.

    betas_t = min(1 - abar(t + 1) / abar(t), max_beta) (Nichol & Dhariwal 2021, sec. 3.2); every other
    array is recomputed from the clipped betas so the identities above hold exactly. Computed in
    float64 with numpy (static constants), stored as float32.
    """
    abar = cosine_alphas_cumprod(cfg.num_steps, cfg.cosine_s)
    betas = np.clip(1.0 - abar[1:] / abar[:-1], 0.0, cfg.max_beta)
    alphas = 1.0 - betas
    ac = np.cumprod(alphas)
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Schedule(
        betas=f32(betas),
        alphas=f32(alphas),
        alphas_cumprod=f32(ac),
        alphas_cumprod_prev=f32(ac_prev),
        sqrt_alphas_cumprod=f32(np.sqrt(ac)),
        sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - ac)),
        posterior_mean_coef1=f32(betas * np.sqrt(ac_prev) / (1.0 - ac)),
        posterior_mean_coef2=f32(np.sqrt(alphas) * (1.0 - ac_prev) / (1.0 - ac)),
        posterior_variance=f32(post_var),
        posterior_log_variance_clipped=f32(np.log(np.maximum(post_var, post_var[1]))),
        num_steps=cfg.num_steps,
    )


def _at(a: jax.Array, t: jax.Array, x: jax.Array) -> jax.Array:
    """a[t] reshaped to broadcast against x: t (...,) int, x (..., T, dof) -> (..., 1, 1)."""
    t = jnp.asarray(t)
    return a[t].reshape(t.shape + (1,) * (x.ndim - t.ndim))


def q_sample(sched: Schedule, x0: jax.Array, t: jax.Array, noise: jax.Array) -> jax.Array:
    """Sample x_t ~ q(x_t | x_0) given the noise (DDPM eq. 4).

    Args:
        sched: the schedule.
        x0: (..., T, dof) clean trajectories (normalised).
        t: (...,) int timesteps in [0, K), batch shape of x0 (or a scalar).
        noise: (..., T, dof) standard normal.

    Returns:
        (..., T, dof) x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise.
    """
    return _at(sched.sqrt_alphas_cumprod, t, x0) * x0 + _at(sched.sqrt_one_minus_alphas_cumprod, t, x0) * noise


def predict_x0(sched: Schedule, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """x_0 implied by a noise prediction (DDPM eq. 11 solved for x_0); shapes as `q_sample`."""
    return (x_t - _at(sched.sqrt_one_minus_alphas_cumprod, t, x_t) * eps) / _at(sched.sqrt_alphas_cumprod, t, x_t)


def posterior_mean(sched: Schedule, x0: jax.Array, x_t: jax.Array, t: jax.Array) -> jax.Array:
    """Mean of q(x_{t-1} | x_t, x_0) (DDPM eq. 7); x0, x_t (..., T, dof), t (...,) int."""
    return _at(sched.posterior_mean_coef1, t, x_t) * x0 + _at(sched.posterior_mean_coef2, t, x_t) * x_t


def posterior_mean_from_eps(sched: Schedule, x_t: jax.Array, t: jax.Array, eps: jax.Array) -> jax.Array:
    """Reverse-step mean mu_theta(x_t, t) from a noise prediction (DDPM eq. 11).

    Equals `posterior_mean(sched, predict_x0(sched, x_t, t, eps), x_t, t)`. For Diffuser-style
    clipping of the predicted x_0 to the data range, compose those two with `jnp.clip(x0, -1, 1)`.

    Args:
        sched: the schedule.
        x_t: (..., T, dof) noisy trajectories.
        t: (...,) int timesteps.
        eps: (..., T, dof) predicted noise.

    Returns:
        (..., T, dof) mean of p_theta(x_{t-1} | x_t).
    """
    return posterior_mean(sched, predict_x0(sched, x_t, t, eps), x_t, t)


def posterior_variance(sched: Schedule, t: jax.Array) -> jax.Array:
    """Fixed reverse variance sigma_t^2 = beta_tilde_t (DDPM sec. 3.2, "fixed small"), shape of t.

    It is exactly 0 at t = 0: the final reverse step returns the mean.
    """
    return sched.posterior_variance[jnp.asarray(t)]
