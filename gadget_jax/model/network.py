"""`GadgetNet`: scene encoder + condition fusion + learned null condition + temporal U-Net.

One Flax module whose methods are the pieces the sampler needs, each callable alone with
`net.apply(variables, ..., method=...)`; all accept arbitrary leading batch dimensions:

| method | inputs | output |
| --- | --- | --- |
| `encode` | points (..., N, 3) m, mask (..., N) bool | phi (..., D) |
| `context` | q_start_n (..., dof), q_goal_n (..., dof), phi (..., D) | ctx (..., C) |
| `null_context` | (none) | ctx (C,), the learned null condition (no encoder involved) |
| `eps` | x_t (..., T, dof), t (...,) int, ctx (..., C) | eps (..., T, dof) |
| `__call__` | x_t, t, q_start_n, q_goal_n, points, mask, drop (...,) bool | eps (..., T, dof) |

Inputs `*_n` are normalised to [-1, 1] per joint (`gadget_jax.model.normalize`). Classifier-free guidance
evaluates `eps` on a batch holding both the conditional ctx and the broadcast `null_context()`.
"""

from __future__ import annotations

import functools
import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from gadget_jax.errors import GadgetError
from gadget_jax.model.config import ModelConfig
from gadget_jax.model.denoiser import ContextFusion, TemporalUNet, timestep_embedding
from gadget_jax.model.encoder import PointNet, masked_max
from gadget_jax.model.normalize import normalize, pin_ends, unnormalize

__all__ = [
    "ContextFusion",
    "GadgetNet",
    "PointNet",
    "TemporalUNet",
    "example_inputs",
    "init_params",
    "masked_max",
    "normalize",
    "param_count",
    "pin_ends",
    "timestep_embedding",
    "unnormalize",
]


class GadgetNet(nn.Module):
    """The GADGET network for one `ModelConfig` (hyperparameters only; params are explicit)."""

    cfg: ModelConfig

    def setup(self) -> None:
        if self.cfg.scene_conditioning:
            self.encoder = PointNet(self.cfg.encoder)
        self.fusion = ContextFusion(self.cfg.denoiser)
        self.unet = TemporalUNet(self.cfg.denoiser)
        # Learned null condition for classifier-free guidance (Ho & Salimans 2022).
        self.null_ctx = self.param("null_ctx", nn.initializers.normal(1.0), (self.cfg.denoiser.context_dim,))

    def encode(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        """Scene latent phi(s): points (..., N, 3) m, mask (..., N) bool -> (..., D).

        Without scene conditioning (`ModelConfig.scene_conditioning` False) phi is empty, (..., 0),
        so the context depends on (q_start, q_goal) only.
        """
        if not self.cfg.scene_conditioning:
            return jnp.zeros(points.shape[:-2] + (0,), points.dtype)
        return self.encoder(points, mask)

    def context(self, q_start_n: jax.Array, q_goal_n: jax.Array, phi: jax.Array) -> jax.Array:
        """Conditional context: q_start_n, q_goal_n (..., dof), phi (..., D) -> ctx (..., C)."""
        return self.fusion(q_start_n, q_goal_n, phi)

    def null_context(self) -> jax.Array:
        """The learned null condition, (C,)."""
        return self.null_ctx

    def eps(self, x_t: jax.Array, t: jax.Array, ctx: jax.Array) -> jax.Array:
        """Noise prediction: x_t (..., T, dof), t (...,) int, ctx (..., C) -> (..., T, dof)."""
        return self.unet(x_t, t, ctx)

    def __call__(self, x_t: jax.Array, t: jax.Array, q_start_n: jax.Array, q_goal_n: jax.Array,
                 points: jax.Array, mask: jax.Array, drop: jax.Array) -> jax.Array:
        """Training forward pass: encode, fuse, swap in the null condition where `drop`, predict eps.

        Args:
            x_t: (..., T, dof) noisy normalised trajectories (ends already pinned).
            t: (...,) int timesteps.
            q_start_n, q_goal_n: (..., dof) normalised start and goal.
            points: (..., N, 3) voxel centres, m; mask: (..., N) bool.
            drop: (...,) bool, True to use the null condition (CFG dropout).

        Returns:
            (..., T, dof) predicted noise.
        """
        ctx = self.context(q_start_n, q_goal_n, self.encode(points, mask))
        ctx = jnp.where(drop[..., None], self.null_context(), ctx)
        return self.eps(x_t, t, ctx)


def example_inputs(cfg: ModelConfig, batch: tuple[int, ...] = (1,)) -> tuple[jax.Array, ...]:
    """Zero inputs of the right shapes for `GadgetNet.__call__` (e.g. for `init` or `eval_shape`)."""
    T, dof, N = cfg.denoiser.horizon, cfg.denoiser.dof, cfg.encoder.num_points
    z = lambda *s: jnp.zeros(batch + s, jnp.float32)  # noqa: E731
    return (z(T, dof), jnp.zeros(batch, jnp.int32), z(dof), z(dof), z(N, 3),
            jnp.ones(batch + (N,), bool), jnp.zeros(batch, bool))


@functools.partial(jax.jit, static_argnums=0)
def init_params(cfg: ModelConfig, key: jax.Array) -> dict:
    """Fresh parameters of `GadgetNet(cfg)` (the `params` collection). Jitted: compiled once per config.

    LeCun-normal kernels (std 1 / sqrt(fan_in), fan_in = all but the last kernel axis, as Flax's
    default but not truncated), zero biases, unit GroupNorm scales and a N(0, 1) null condition. All
    random values come from one `jax.random.normal` draw sliced per parameter: Flax's own `init`
    makes one threefry draw per parameter, which takes 5x longer to compile on CPU (15-25 s on 2
    cores for the tiny test model, against about 3 s).
    """
    shapes = jax.eval_shape(lambda: GadgetNet(cfg).init(jax.random.key(0), *example_inputs(cfg)))["params"]
    flat = traverse_util.flatten_dict(shapes)
    random = [p for p, s in flat.items() if p[-1] in ("kernel", "null_ctx")]
    sizes = [math.prod(flat[p].shape) for p in random]
    z = jax.random.normal(key, (sum(sizes),), jnp.float32)
    offsets = dict(zip(random, np.cumsum([0] + sizes[:-1]).tolist(), strict=True))
    out = {}
    for path, sd in flat.items():
        name, shape = path[-1], sd.shape
        if name in ("kernel", "null_ctx"):
            draw = z[offsets[path]:offsets[path] + math.prod(shape)].reshape(shape)
            out[path] = draw / math.sqrt(math.prod(shape[:-1])) if name == "kernel" else draw
        elif name == "bias":
            out[path] = jnp.zeros(shape, sd.dtype)
        elif name == "scale":
            out[path] = jnp.ones(shape, sd.dtype)
        else:
            raise GadgetError(f"init_params: no initialiser for parameter {'/'.join(path)}")
    return traverse_util.unflatten_dict(out)


def param_count(params: dict) -> int:
    """Total number of scalars in a parameter pytree."""
    return sum(int(x.size) for x in jax.tree.leaves(params))
