"""Per-joint normalisation of trajectories to [-1, 1] and start/goal pinning (inpainting).

The diffusion model works in normalised joint space: each joint is mapped affinely from its limits
[low, high] to [-1, 1], so all joints have the same scale as the unit-variance noise. The first and
last waypoints are not denoised but overwritten by the (normalised) start and goal at every step, in
training and in sampling, as in Diffuser (Janner et al. 2022) and MPD (Carvalho et al. 2023).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def normalize(q: jax.Array, q_limits: jax.Array) -> jax.Array:
    """Map joint values from [low, high] to [-1, 1], per joint.

    Args:
        q: (..., dof) joint angles, rad.
        q_limits: (dof, 2) limits [low, high], rad.

    Returns:
        (..., dof) normalised values (in [-1, 1] for q within limits).
    """
    q_limits = jnp.asarray(q_limits, jnp.float32)
    low, high = q_limits[:, 0], q_limits[:, 1]
    return 2.0 * (q - low) / (high - low) - 1.0


def unnormalize(q_n: jax.Array, q_limits: jax.Array) -> jax.Array:
    """Inverse of `normalize`: (..., dof) values in [-1, 1] -> joint angles in rad."""
    q_limits = jnp.asarray(q_limits, jnp.float32)
    low, high = q_limits[:, 0], q_limits[:, 1]
    return low + 0.5 * (q_n + 1.0) * (high - low)


def pin_ends(x: jax.Array, q_start_n: jax.Array, q_goal_n: jax.Array) -> jax.Array:
    """Overwrite the first and last waypoints with the start and goal (inpainting).

    Args:
        x: (..., T, dof) trajectories (normalised).
        q_start_n: (..., dof) normalised start, broadcastable to x[..., 0, :].
        q_goal_n: (..., dof) normalised goal.

    Returns:
        (..., T, dof) copy of x with x[..., 0, :] = q_start_n and x[..., -1, :] = q_goal_n.
    """
    x = x.at[..., 0, :].set(jnp.broadcast_to(q_start_n, x[..., 0, :].shape))
    return x.at[..., -1, :].set(jnp.broadcast_to(q_goal_n, x[..., -1, :].shape))
