"""MPNet (Qureshi et al., "Motion Planning Networks", ICRA 2019 / T-RO 2020): network and training loss.

Two parts, trained end to end here:

* obstacle encoder Z = Enet(scene): the published MPNet compresses the obstacle point cloud with a
  contractive autoencoder; we use the project's PointNet over the same padded voxel centres that
  GADGET sees (`gadget_jax.model.encoder.PointNet`), trained jointly with the planning network (the
  end-to-end variant of the T-RO paper) instead of a separately pre-trained autoencoder.
* planning network Pnet(Z, q_t, q_goal) -> q_{t+1}: a deep, tapering MLP with PReLU activations and
  dropout (p = 0.5 in the paper) after every hidden layer but the last. Dropout stays ON at planning
  time: it makes Pnet stochastic, which the planner relies on to propose a different step when it
  replans a colliding segment (the paper's "stochastic neural planner").

Training data: regression of the next waypoint on the expert paths. The dataset's paths are T = 64
waypoints resampled on the simplified Bi-RRT polyline (~0.1 rad apart), much denser than the
few-waypoint paths MPNet learned from, so a training pair takes waypoints `stride` apart:
(Z, x_k, x_goal) -> x_{k + stride} with k uniform in [0, T - 1 - stride], and the path reversed with
probability 1/2 (the planner grows a tree from the goal with the same network, arguments swapped).
Everything is in normalised joint space ([-1, 1] per joint, `gadget_jax.model.normalize`); the loss is
the mean squared error over joints.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from gadget_jax.baselines.registry import apply_step, fast_init
from gadget_jax.baselines.registry import init_train_state as _init_state
from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.model.config import PANDA_Q_LIMITS, EncoderConfig, TrainConfig
from gadget_jax.model.encoder import PointNet
from gadget_jax.model.normalize import normalize
from gadget_jax.model.train import Batch, TrainState


@dataclasses.dataclass(frozen=True)
class MPNetConfig:
    """Everything that defines a trained MPNet (saved in and compared against its checkpoint).

    Attributes:
        model: constant "mpnet" (tells the checkpoint loader which baseline this is).
        encoder: the PointNet obstacle encoder over padded voxel centres (latent = Z).
        hidden: widths of Pnet's hidden layers.
        dropout: Pnet's dropout rate, in training and at planning time.
        stride: waypoints between the two states of a training pair (see module docstring).
        pairs_per_path: training pairs drawn from each path of a batch.
        horizon: T of the training paths.
        dof: joints (7 for the Panda; arms with fewer joints are zero-padded, as for GADGET).
        q_limits: (dof, 2) joint limits, rad, of the normalisation.
        robot: the robot of the limits.
    """

    model: str = "mpnet"
    encoder: EncoderConfig = EncoderConfig(hidden=(64, 128, 256), latent_dim=64)
    hidden: tuple[int, ...] = (1280, 1024, 896, 768, 512, 384, 256, 256, 128, 64, 32)
    dropout: float = 0.5
    stride: int = 4
    pairs_per_path: int = 8
    horizon: int = 64
    dof: int = 7
    q_limits: tuple[tuple[float, float], ...] = PANDA_Q_LIMITS
    robot: str = "panda"

    def __post_init__(self) -> None:
        if self.model != "mpnet":
            raise GadgetError(f"MPNetConfig.model must be 'mpnet', got {self.model!r}")
        if not self.hidden or not 0.0 <= self.dropout < 1.0:
            raise GadgetError(f"MPNetConfig: need a non-empty hidden and 0 <= dropout < 1, got {self.hidden}, "
                              f"{self.dropout}")
        if not 1 <= self.stride < self.horizon or self.pairs_per_path < 1:
            raise GadgetError(f"MPNetConfig: need 1 <= stride < horizon ({self.horizon}) and pairs_per_path >= 1, "
                              f"got {self.stride}, {self.pairs_per_path}")
        if len(self.q_limits) != self.dof:
            raise GadgetError(f"MPNetConfig.q_limits must have {self.dof} pairs, got {len(self.q_limits)}")

    @staticmethod
    def full() -> MPNetConfig:
        """GPU preset: a Pnet of MPNet's 7-DoF depth and widths (1280 ... 32), PointNet 64-128-256: 3.9M parameters."""
        return MPNetConfig()

    @staticmethod
    def small() -> MPNetConfig:
        """CPU preset: a 6-layer Pnet (512 ... 32), PointNet 32-64-128 (latent 64): 0.40M parameters."""
        return MPNetConfig(encoder=EncoderConfig(hidden=(32, 64, 128), latent_dim=64),
                           hidden=(512, 384, 256, 128, 64, 32))

    @staticmethod
    def tiny() -> MPNetConfig:
        """Test preset: 64 points, Pnet 64-32, T = 16."""
        return MPNetConfig(encoder=EncoderConfig(num_points=64, hidden=(16, 32), latent_dim=16), hidden=(64, 32),
                           stride=2, pairs_per_path=4, horizon=16)


class PlanningMLP(nn.Module):
    """Pnet: [Z, q_t, q_goal] -> q_{t+1}, all joint values normalised; dropout after each hidden layer but the last."""

    cfg: MPNetConfig

    @nn.compact
    def __call__(self, z: jax.Array, q_n: jax.Array, goal_n: jax.Array, deterministic: bool = False) -> jax.Array:
        """Args: z (..., D), q_n and goal_n (..., dof). Returns (..., dof). Dropout needs the 'dropout' rng."""
        h = jnp.concatenate([z, q_n, goal_n], axis=-1)
        for k, width in enumerate(self.cfg.hidden):
            h = nn.PReLU()(nn.Dense(width)(h))
            if k < len(self.cfg.hidden) - 1:
                h = nn.Dropout(self.cfg.dropout, deterministic=deterministic)(h)
        return nn.Dense(self.cfg.dof)(h)


class MPNet(nn.Module):
    """Enet + Pnet. Methods: `encode(points, mask) -> Z`, `step(Z, q_n, goal_n) -> q_next_n`."""

    cfg: MPNetConfig

    def setup(self) -> None:
        self.encoder = PointNet(self.cfg.encoder)
        self.pnet = PlanningMLP(self.cfg)

    def encode(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        """Z: points (..., N, 3) m, mask (..., N) bool -> (..., D)."""
        return self.encoder(points, mask)

    def step(self, z: jax.Array, q_n: jax.Array, goal_n: jax.Array, deterministic: bool = False) -> jax.Array:
        """The next state (normalised) from Z (..., D), the current q_n and the goal goal_n (..., dof)."""
        return self.pnet(z, q_n, goal_n, deterministic)

    def __call__(self, points: jax.Array, mask: jax.Array, q_n: jax.Array, goal_n: jax.Array,
                 deterministic: bool = False) -> jax.Array:
        """Encode and step: points (B, N, 3), mask (B, N), q_n and goal_n (B, P, dof) -> (B, P, dof)."""
        z = self.encode(points, mask)
        z = jnp.broadcast_to(z[..., None, :], q_n.shape[:-1] + z.shape[-1:])
        return self.step(z, q_n, goal_n, deterministic)


def _example(cfg: MPNetConfig) -> tuple[jax.Array, ...]:
    N, P = cfg.encoder.num_points, cfg.pairs_per_path
    return (jnp.zeros((1, N, 3)), jnp.ones((1, N), bool), jnp.zeros((1, P, cfg.dof)), jnp.zeros((1, P, cfg.dof)))


@functools.partial(jax.jit, static_argnums=0)
def init_params(cfg: MPNetConfig, key: jax.Array) -> dict:
    """Fresh `MPNet(cfg)` parameters (`baselines.fast_init`)."""
    shapes = jax.eval_shape(lambda: MPNet(cfg).init(jax.random.key(0), *_example(cfg), deterministic=True))
    return fast_init(shapes["params"], key)


def init_train_state(cfg: MPNetConfig, tcfg: TrainConfig) -> TrainState:
    """A fresh training state (parameters from `tcfg.seed`)."""
    return _init_state(init_params(cfg, jax.random.key(tcfg.seed)), tcfg)


def training_pairs(paths_n: jax.Array, key: jax.Array, cfg: MPNetConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(current, goal, next) states of `cfg.pairs_per_path` pairs per path (module docstring).

    Args:
        paths_n: (B, T, dof) normalised expert paths.
        key: PRNG key.

    Returns:
        Three (B, P, dof) arrays: x_k, x_{T-1} and x_{k + stride} of the (possibly reversed) path.
    """
    B, T, _ = paths_n.shape
    k_rev, k_idx = jax.random.split(key)
    rev = jax.random.bernoulli(k_rev, 0.5, (B,))
    p = jnp.where(rev[:, None, None], paths_n[:, ::-1], paths_n)
    k = jax.random.randint(k_idx, (B, cfg.pairs_per_path), 0, T - cfg.stride)
    take = jax.vmap(lambda x, i: x[i])  # (T, dof), (P,) -> (P, dof)
    goal = jnp.broadcast_to(p[:, -1:, :], (B, cfg.pairs_per_path, p.shape[-1]))
    return take(p, k), goal, take(p, k + cfg.stride)


def check_batch(batch: Batch, cfg: MPNetConfig) -> None:
    """Trace-time shape check (raises `ConfigurationError` naming the array)."""
    B = batch.paths.shape[0]
    expected = {"paths": (B, cfg.horizon, cfg.dof), "points": (B, cfg.encoder.num_points, 3),
                "mask": (B, cfg.encoder.num_points)}
    for name, shape in expected.items():
        got = tuple(getattr(batch, name).shape)
        if got != shape:
            raise ConfigurationError(f"batch.{name} has shape {got}, expected {shape} (from the MPNetConfig)")


def mpnet_loss(params: Any, batch: Batch, key: jax.Array, cfg: MPNetConfig) -> jax.Array:
    """Mean squared error of Pnet's next-state prediction on random waypoint pairs (dropout on). Scalar."""
    check_batch(batch, cfg)
    pair_key, drop_key = jax.random.split(key)
    x = normalize(batch.paths, jnp.asarray(cfg.q_limits, jnp.float32))
    cur, goal, nxt = training_pairs(x, pair_key, cfg)
    pred = MPNet(cfg).apply({"params": params}, batch.points, batch.mask, cur, goal, rngs={"dropout": drop_key})
    return jnp.mean((pred - nxt) ** 2)


@functools.partial(jax.jit, static_argnames=("cfg", "tcfg"))
def train_step(state: TrainState, batch: Batch, key: jax.Array, *, cfg: MPNetConfig,
               tcfg: TrainConfig) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step on `mpnet_loss` (pure; metrics `loss`, `grad_norm`, `lr`)."""
    return apply_step(state, lambda p: mpnet_loss(p, batch, key, cfg), tcfg)
