"""Training: `TrainState`, the optimiser, the DDPM loss with CFG dropout, and a pure `train_step`.

Loss (DDPM "simple" loss, Ho et al. 2020 eq. 14, on the interior waypoints only):
    t ~ U{0..K-1}, eps ~ N(0, I), x_t = pin_ends(sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, q_start, q_goal),
    L = mean_{interior waypoints, joints} || eps - eps_theta(x_t, t, y or null) ||^2,
where y is replaced by the learned null condition with probability `p_drop` (classifier-free
guidance, Ho & Salimans 2022). The encoder and the denoiser are trained end to end.

Batches hold raw joint angles (rad); `train_step` normalises them with `cfg.q_limits`, so the limits
used in training are the ones saved in the checkpoint config.

Data parallelism: the caller places the state replicated and the batch sharded on its leading axis
over a `jax.sharding.Mesh` (see `experiments/train.py`); `train_step` is sharding-agnostic and XLA
inserts the gradient all-reduce.
"""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from gadget_jax.errors import ConfigurationError
from gadget_jax.model.config import ModelConfig, TrainConfig
from gadget_jax.model.network import GadgetNet, init_params
from gadget_jax.model.normalize import normalize, pin_ends
from gadget_jax.model.schedule import make_schedule, q_sample


@struct.dataclass
class Batch:
    """A training batch (raw joint angles; `train_step` normalises them). Leaves may be numpy on the host."""

    paths: jax.Array  # (B, T, dof) rad, paths[:, 0] == q_start and paths[:, -1] == q_goal
    q_start: jax.Array  # (B, dof) rad
    q_goal: jax.Array  # (B, dof) rad
    points: jax.Array  # (B, N, 3) m, occupied-voxel centres in the robot base frame (padded)
    mask: jax.Array  # (B, N) bool, True for real points


@struct.dataclass
class TrainState:
    """Everything that evolves during training (a pytree; checkpointed as a whole).

    Attributes:
        step: () int32, optimiser steps taken.
        params: network parameters.
        ema_params: exponential moving average of `params` (used for sampling).
        opt_state: optax state of `make_optimizer(tcfg)`.
        rng: (2,) uint32 raw key data of the base training key; step `n` uses
            `fold_in(wrap_key_data(rng), n)`, so resuming at step `n` reproduces the same randomness.
    """

    step: jax.Array
    params: Any
    ema_params: Any
    opt_state: Any
    rng: jax.Array


def learning_rate_schedule(tcfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 to the peak, then cosine decay to `end_lr_factor * peak` at `num_steps`."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0, peak_value=tcfg.learning_rate, warmup_steps=tcfg.warmup_steps,
        decay_steps=max(tcfg.num_steps, tcfg.warmup_steps + 1), end_value=tcfg.learning_rate * tcfg.end_lr_factor)


def make_optimizer(tcfg: TrainConfig, params: Any) -> optax.GradientTransformation:
    """Global-norm clipping, then AdamW with weight decay on kernels only (not biases, norms, null_ctx).

    The whole chain runs on the flattened parameter vector (`optax.flatten`): mathematically the same
    as per-leaf AdamW, but one fused update instead of one per leaf, which cuts XLA compile time of
    `train_step` on CPU by about 3x.

    Args:
        tcfg: the training config.
        params: the parameter pytree (arrays or `jax.ShapeDtypeStruct`s); only shapes are used, to
            build the weight-decay mask.
    """
    leaves = jax.tree.leaves(params)
    # ravel_pytree order = tree-leaf order, each leaf raveled
    decay_mask = np.concatenate([np.full(int(np.prod(p.shape)), len(p.shape) > 1) for p in leaves]).astype(np.float32)
    return optax.flatten(optax.chain(
        optax.clip_by_global_norm(tcfg.grad_clip),
        optax.scale_by_adam(),
        _add_masked_decayed_weights(tcfg.weight_decay, decay_mask),
        optax.scale_by_learning_rate(learning_rate_schedule(tcfg)),
    ))


def _add_masked_decayed_weights(weight_decay: float, mask: np.ndarray) -> optax.GradientTransformation:
    """u + weight_decay * mask * params on flat vectors (decoupled weight decay, Loshchilov & Hutter 2019)."""

    def init(params: Any) -> optax.EmptyState:
        return optax.EmptyState()

    def update(updates: Any, state: optax.EmptyState, params: Any = None) -> tuple[Any, optax.EmptyState]:
        return updates + weight_decay * jnp.asarray(mask) * params, state

    return optax.GradientTransformation(init, update)


def init_train_state(cfg: ModelConfig, tcfg: TrainConfig, params: Any = None) -> TrainState:
    """Fresh training state from `tcfg.seed` (parameters, EMA copy, optimiser state, base key).

    Not jitted as a whole: it calls the jitted `init_params` (compiled once per ModelConfig and shared
    with every other caller) and a small jitted optimiser init.

    Args:
        params: start from these parameters instead of a random init (fine-tuning: e.g. the EMA weights
            of a shipped checkpoint, loaded with `checkpoint.load` for the same `cfg`); the EMA copy
            starts from them too, the optimiser state and step are fresh.
    """
    init_key, rng = jax.random.split(jax.random.key(tcfg.seed))
    if params is None:
        params = init_params(cfg, init_key)
    opt_state = jax.jit(make_optimizer(tcfg, params).init)(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, ema_params=params, opt_state=opt_state,
                      rng=jax.random.key_data(rng))


def step_key(state: TrainState) -> jax.Array:
    """The RNG key of the step about to be taken, derived from (base key, step)."""
    return jax.random.fold_in(jax.random.wrap_key_data(state.rng), state.step)


def check_batch(batch: Batch, cfg: ModelConfig) -> None:
    """Shape check at trace time (raises `ConfigurationError` naming the array and the expected shape)."""
    B = batch.paths.shape[0]
    T, dof, N = cfg.denoiser.horizon, cfg.denoiser.dof, cfg.encoder.num_points
    expected = {"paths": (B, T, dof), "q_start": (B, dof), "q_goal": (B, dof), "points": (B, N, 3), "mask": (B, N)}
    for k, shape in expected.items():
        got = tuple(getattr(batch, k).shape)
        if got != shape:
            raise ConfigurationError(f"batch.{k} has shape {got}, expected {shape} "
                                     f"(T = horizon {T}, dof {dof}, N = num_points {N} from the ModelConfig)")


def diffusion_loss(params: Any, batch: Batch, key: jax.Array, cfg: ModelConfig, p_drop: float) -> jax.Array:
    """DDPM noise-prediction loss with CFG dropout on one batch (see module docstring). Scalar."""
    check_batch(batch, cfg)
    q_limits = jnp.asarray(cfg.q_limits, jnp.float32)
    x0 = normalize(batch.paths, q_limits)  # (B, T, dof)
    qs, qg = normalize(batch.q_start, q_limits), normalize(batch.q_goal, q_limits)
    B = x0.shape[0]
    t_key, noise_key, drop_key = jax.random.split(key, 3)
    t = jax.random.randint(t_key, (B,), 0, cfg.diffusion.num_steps)
    noise = jax.random.normal(noise_key, x0.shape, x0.dtype)
    drop = jax.random.bernoulli(drop_key, p_drop, (B,))
    x_t = pin_ends(q_sample(make_schedule(cfg.diffusion), x0, t, noise), qs, qg)
    eps = GadgetNet(cfg).apply({"params": params}, x_t, t, qs, qg, batch.points, batch.mask, drop)
    # The pinned ends carry no noise to predict: the loss covers the interior waypoints only.
    return jnp.mean((eps[:, 1:-1] - noise[:, 1:-1]) ** 2)


def ema_update(ema: Any, params: Any, step: jax.Array, decay: float) -> Any:
    """EMA with warm-up: d_n = min(decay, (1 + n) / (10 + n)) (as in TF's ExponentialMovingAverage)."""
    n = step.astype(jnp.float32)
    d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
    return jax.tree.map(lambda e, p: d * e + (1.0 - d) * p, ema, params)


@functools.partial(jax.jit, static_argnames=("cfg", "tcfg"))
def train_step(state: TrainState, batch: Batch, key: jax.Array, *, cfg: ModelConfig,
               tcfg: TrainConfig) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step. Pure: same (state, batch, key) give the same result.

    Args:
        state: current training state (replicated across devices).
        batch: `Batch` of B examples (sharded on the leading axis across devices).
        key: this step's RNG key (normally `step_key(state)`).
        cfg, tcfg: static model and training configs.

    Returns:
        The new state (step + 1) and scalar metrics `loss`, `grad_norm` (before clipping) and `lr`
        (the learning rate used for this step).
    """
    loss, grads = jax.value_and_grad(diffusion_loss)(state.params, batch, key, cfg, tcfg.p_drop)
    tx = make_optimizer(tcfg, state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new_state = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                              ema_params=ema_update(state.ema_params, params, state.step, tcfg.ema_decay))
    metrics = {"loss": loss, "grad_norm": optax.global_norm(grads), "lr": learning_rate_schedule(tcfg)(state.step)}
    return new_state, metrics
