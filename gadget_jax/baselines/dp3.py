"""DP3 (Ze et al., "3D Diffusion Policy", RSS 2024) as a whole-trajectory planner: network, loss, DDIM sampling.

Architecture, as published (paper appendix and its released configuration):

* DP3 encoder: a per-point MLP 3 -> 64 -> 128 -> 256, each layer Linear + LayerNorm + ReLU, a
  max-pool over the points, and a projection Linear(256, 64) + LayerNorm (the 64-d scene feature).
  Here its points are the scene's padded occupied-voxel centres (the input every method sees; the
  padding is masked out of the max). DP3 uses no point normalisation; neither do we (metres).
* low-dimensional state encoder: an MLP to a 64-d feature (DP3 encodes the robot's proprioception).
* conditional 1-D U-Net of Diffusion Policy (Chi et al. 2023), which DP3 uses: per level two
  residual blocks (Conv1d-GroupNorm-Mish, FiLM, Conv1d-GroupNorm-Mish, 1x1 residual), a stride-2
  convolution down and a transposed convolution up, two middle blocks, skip connections from the
  coarser levels, a final Conv1d block and a 1x1 output convolution. FiLM: out = scale * h + bias per channel, both from
  Mish -> Linear of the global condition [diffusion-step embedding (128-d sinusoidal + MLP), scene
  feature, state feature]. Published widths: down_dims (512, 1024, 2048), kernel 5, 8 groups
  (`DP3Config.full`); the CPU preset narrows them.
* diffusion: K = 100 training steps of the cosine ("squaredcos_cap_v2") schedule (the project's
  `gadget_jax.model.schedule.make_schedule`), the network predicts the clean sample x_0 (DP3's
  prediction_type "sample"), DDIM sampling (Song et al. 2021, eta = 0) in 10 steps with x_0 clipped
  to [-1, 1] and abar = 1 after the last step (DP3's clip_sample / set_alpha_to_one). No collision
  guidance of any kind.

Planning variant (DP3 is a policy: it predicts short action chunks from the current observation):
here it predicts the whole trajectory x (T, dof) in one reverse process, conditioned on the voxels
and on the state input (q_start, q_goal). A goal-reaching planner has to be told the goal, and the
benchmark's queries are single-shot (no observation arrives during execution), so receding-horizon
chunks would only re-condition on the same static scene; the whole-trajectory variant makes DP3
solve exactly the problem the other diffusion methods solve, from the same data. As in every
diffusion method of this project, the first and last waypoints are pinned to the start and goal in
training and sampling (inpainting), so the returned paths end exactly at the query.

Training loss: mean squared error of the predicted x_0 on the interior waypoints (the pinned ends
carry nothing to predict), t ~ U{0..K-1}, x_t = pin(q_sample(x_0, t, eps)).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.baselines.registry import apply_step, fast_init
from gadget_jax.baselines.registry import init_train_state as _init_state
from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.errors import ConfigurationError, GadgetError, SceneError
from gadget_jax.model.config import PANDA_Q_LIMITS, DiffusionConfig, TrainConfig
from gadget_jax.model.denoiser import mish, timestep_embedding
from gadget_jax.model.encoder import masked_max
from gadget_jax.model.normalize import normalize, pin_ends, unnormalize
from gadget_jax.model.schedule import make_schedule, q_sample
from gadget_jax.model.train import Batch, TrainState
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, validate_configs


@dataclasses.dataclass(frozen=True)
class DP3Config:
    """Everything that defines a trained DP3 (saved in and compared against its checkpoint).

    Attributes:
        model: constant "dp3" (tells the checkpoint loader which baseline this is).
        num_points: N, padded voxel centres per scene.
        point_widths: the encoder's per-point MLP widths (each Linear + LayerNorm + ReLU).
        scene_dim: the projected scene feature.
        state_widths: the state MLP (input [q_start_n, q_goal_n]); its last width is the state feature.
        down_dims: U-Net channels per level.
        kernel_size, num_groups: U-Net convolutions and GroupNorm groups.
        step_embed_dim: diffusion-step embedding size.
        diffusion: the training schedule (K steps, cosine).
        inference_steps: DDIM steps at sampling time.
        horizon: T waypoints (start and goal included), divisible by 2 ** (levels - 1).
        dof: joints (arms with fewer joints are zero-padded).
        q_limits: (dof, 2) joint limits of the normalisation, rad.
        robot: the robot of the limits.
    """

    model: str = "dp3"
    num_points: int = 1024
    point_widths: tuple[int, ...] = (64, 128, 256)
    scene_dim: int = 64
    state_widths: tuple[int, ...] = (64, 64)
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    num_groups: int = 8
    step_embed_dim: int = 128
    diffusion: DiffusionConfig = DiffusionConfig(num_steps=100)
    inference_steps: int = 10
    horizon: int = 64
    dof: int = 7
    q_limits: tuple[tuple[float, float], ...] = PANDA_Q_LIMITS
    robot: str = "panda"

    def __post_init__(self) -> None:
        if self.model != "dp3":
            raise GadgetError(f"DP3Config.model must be 'dp3', got {self.model!r}")
        if self.horizon < 3 or self.horizon % (2 ** (len(self.down_dims) - 1)):
            raise GadgetError(f"DP3Config.horizon = {self.horizon} must be >= 3 and divisible by "
                              f"2 ** (levels - 1) = {2 ** (len(self.down_dims) - 1)}")
        if any(d % self.num_groups for d in self.down_dims) or self.step_embed_dim % 2:
            raise GadgetError(f"DP3Config: num_groups {self.num_groups} must divide every down_dim {self.down_dims} "
                              f"and step_embed_dim ({self.step_embed_dim}) must be even")
        if not 1 <= self.inference_steps <= self.diffusion.num_steps:
            raise GadgetError(f"DP3Config.inference_steps must be in [1, {self.diffusion.num_steps}], "
                              f"got {self.inference_steps}")
        if len(self.q_limits) != self.dof:
            raise GadgetError(f"DP3Config.q_limits must have {self.dof} pairs, got {len(self.q_limits)}")

    @staticmethod
    def full() -> DP3Config:
        """GPU preset: DP3's published widths (down_dims 512-1024-2048): 251M parameters at dof 7."""
        return DP3Config()

    @staticmethod
    def medium() -> DP3Config:
        """GPU preset that fits the device calls: the published encoder, state MLP and schedule, U-Net down_dims
        48-96-192 (3.0M parameters, 1.2 % of the published 251M). Its EMA weights (12 MB) come back from a device
        call (at most 16 MiB a file) and can be committed; the published widths' ~1 GB can do neither."""
        return DP3Config(down_dims=(48, 96, 192))

    @staticmethod
    def small() -> DP3Config:
        """CPU preset: the published encoder, state MLP and schedule, U-Net down_dims 32-64-128 (1.6M parameters)."""
        return DP3Config(down_dims=(32, 64, 128))

    @staticmethod
    def tiny() -> DP3Config:
        """Test preset: 64 points, T = 16, two levels of 16 / 32 channels, K = 20, 5 DDIM steps."""
        return DP3Config(num_points=64, point_widths=(16, 32), scene_dim=16, state_widths=(16,), down_dims=(16, 32),
                         kernel_size=3, num_groups=4, step_embed_dim=16, diffusion=DiffusionConfig(num_steps=20),
                         inference_steps=5, horizon=16)


class DP3Encoder(nn.Module):
    """Per-point MLP (Linear + LayerNorm + ReLU), masked max-pool, Linear + LayerNorm projection."""

    cfg: DP3Config

    @nn.compact
    def __call__(self, points: jax.Array, mask: jax.Array) -> jax.Array:
        """points (..., N, 3) m, mask (..., N) bool -> (..., scene_dim)."""
        cfg = self.cfg
        if points.shape[-2:] != (cfg.num_points, 3) or mask.shape != points.shape[:-1]:
            raise SceneError(f"DP3Encoder: expected points (..., {cfg.num_points}, 3) and a mask of the same leading "
                             f"shape, got {tuple(points.shape)} and {tuple(mask.shape)}")
        mask = mask.astype(bool)
        h = jnp.where(mask[..., None], points, 0.0)
        for width in cfg.point_widths:
            h = nn.relu(nn.LayerNorm()(nn.Dense(width)(h)))
        return nn.LayerNorm()(nn.Dense(cfg.scene_dim)(masked_max(h, mask)))


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish over (..., T, C)."""

    channels: int
    kernel_size: int
    num_groups: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = nn.Conv(self.channels, (self.kernel_size,))(x)
        return mish(nn.GroupNorm(num_groups=self.num_groups, reduction_axes=(-2, -1))(h))


class CondResBlock1D(nn.Module):
    """Diffusion Policy's conditional residual block: block, FiLM (scale * h + bias), block, + residual."""

    channels: int
    kernel_size: int
    num_groups: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        h = Conv1dBlock(self.channels, self.kernel_size, self.num_groups)(x)
        scale, bias = jnp.split(nn.Dense(2 * self.channels)(mish(cond)), 2, axis=-1)
        h = scale[..., None, :] * h + bias[..., None, :]
        h = Conv1dBlock(self.channels, self.kernel_size, self.num_groups)(h)
        res = x if x.shape[-1] == self.channels else nn.Conv(self.channels, (1,))(x)
        return h + res


class ConditionalUnet1D(nn.Module):
    """x_t (..., T, dof), t (...,), global condition (..., G) -> prediction (..., T, dof)."""

    cfg: DP3Config

    @nn.compact
    def __call__(self, x: jax.Array, t: jax.Array, gcond: jax.Array) -> jax.Array:
        cfg = self.cfg
        batch = x.shape[:-2]
        temb = timestep_embedding(jnp.broadcast_to(t, batch), cfg.step_embed_dim)
        temb = nn.Dense(cfg.step_embed_dim)(mish(nn.Dense(4 * cfg.step_embed_dim)(temb)))
        cond = jnp.concatenate([temb, jnp.broadcast_to(gcond, batch + gcond.shape[-1:])], axis=-1)
        block = lambda c: CondResBlock1D(c, cfg.kernel_size, cfg.num_groups)  # noqa: E731
        h, skips = x, []
        for i, c in enumerate(cfg.down_dims):
            h = block(c)(block(c)(h, cond), cond)
            skips.append(h)
            if i < len(cfg.down_dims) - 1:
                h = nn.Conv(c, (3,), strides=(2,))(h)  # T -> T / 2
        h = block(cfg.down_dims[-1])(block(cfg.down_dims[-1])(h, cond), cond)
        for i in reversed(range(len(cfg.down_dims) - 1)):
            c = cfg.down_dims[i]
            h = jnp.concatenate([h, skips[i + 1]], axis=-1)
            h = block(c)(block(c)(h, cond), cond)
            h = nn.ConvTranspose(c, (4,), strides=(2,))(h)  # T / 2 -> T
        # as in Diffusion Policy, the finest level's skip is not used by the up path
        h = Conv1dBlock(cfg.down_dims[0], cfg.kernel_size, cfg.num_groups)(h)
        return nn.Conv(cfg.dof, (1,))(h)


class DP3(nn.Module):
    """Encoders + U-Net. Methods: `condition(points, mask, qs_n, qg_n) -> g`, `predict(x_t, t, g) -> x0`."""

    cfg: DP3Config

    def setup(self) -> None:
        self.encoder = DP3Encoder(self.cfg)
        self.state_mlp = [nn.Dense(w) for w in self.cfg.state_widths]
        self.unet = ConditionalUnet1D(self.cfg)

    def condition(self, points: jax.Array, mask: jax.Array, qs_n: jax.Array, qg_n: jax.Array) -> jax.Array:
        """Global condition [scene feature, state feature]: (..., scene_dim + state_widths[-1])."""
        s = jnp.concatenate([qs_n, qg_n], axis=-1)
        for k, layer in enumerate(self.state_mlp):
            s = layer(s)
            if k < len(self.state_mlp) - 1:
                s = nn.relu(s)
        return jnp.concatenate([self.encoder(points, mask), s], axis=-1)

    def predict(self, x_t: jax.Array, t: jax.Array, g: jax.Array) -> jax.Array:
        """The predicted clean trajectory x_0 (..., T, dof) (DP3's "sample" prediction)."""
        return self.unet(x_t, t, g)

    def __call__(self, x_t: jax.Array, t: jax.Array, points: jax.Array, mask: jax.Array, qs_n: jax.Array,
                 qg_n: jax.Array) -> jax.Array:
        return self.predict(x_t, t, self.condition(points, mask, qs_n, qg_n))


def _example(cfg: DP3Config) -> tuple[jax.Array, ...]:
    z = lambda *s: jnp.zeros((1,) + s, jnp.float32)  # noqa: E731
    return (z(cfg.horizon, cfg.dof), jnp.zeros((1,), jnp.int32), z(cfg.num_points, 3),
            jnp.ones((1, cfg.num_points), bool), z(cfg.dof), z(cfg.dof))


@functools.partial(jax.jit, static_argnums=0)
def init_params(cfg: DP3Config, key: jax.Array) -> dict:
    """Fresh `DP3(cfg)` parameters (`baselines.fast_init`)."""
    shapes = jax.eval_shape(lambda: DP3(cfg).init(jax.random.key(0), *_example(cfg)))
    return fast_init(shapes["params"], key)


def init_train_state(cfg: DP3Config, tcfg: TrainConfig) -> TrainState:
    """A fresh training state (parameters from `tcfg.seed`)."""
    return _init_state(init_params(cfg, jax.random.key(tcfg.seed)), tcfg)


def check_batch(batch: Batch, cfg: DP3Config) -> None:
    """Trace-time shape check (raises `ConfigurationError` naming the array)."""
    B = batch.paths.shape[0]
    expected = {"paths": (B, cfg.horizon, cfg.dof), "q_start": (B, cfg.dof), "q_goal": (B, cfg.dof),
                "points": (B, cfg.num_points, 3), "mask": (B, cfg.num_points)}
    for name, shape in expected.items():
        got = tuple(getattr(batch, name).shape)
        if got != shape:
            raise ConfigurationError(f"batch.{name} has shape {got}, expected {shape} (from the DP3Config)")


def dp3_loss(params: Any, batch: Batch, key: jax.Array, cfg: DP3Config) -> jax.Array:
    """MSE of the predicted x_0 on the interior waypoints (module docstring). Scalar."""
    check_batch(batch, cfg)
    lim = jnp.asarray(cfg.q_limits, jnp.float32)
    x0, qs, qg = normalize(batch.paths, lim), normalize(batch.q_start, lim), normalize(batch.q_goal, lim)
    t_key, n_key = jax.random.split(key)
    t = jax.random.randint(t_key, (x0.shape[0],), 0, cfg.diffusion.num_steps)
    x_t = pin_ends(q_sample(make_schedule(cfg.diffusion), x0, t, jax.random.normal(n_key, x0.shape)), qs, qg)
    pred = DP3(cfg).apply({"params": params}, x_t, t, batch.points, batch.mask, qs, qg)
    return jnp.mean((pred[:, 1:-1] - x0[:, 1:-1]) ** 2)


@functools.partial(jax.jit, static_argnames=("cfg", "tcfg"))
def train_step(state: TrainState, batch: Batch, key: jax.Array, *, cfg: DP3Config,
               tcfg: TrainConfig) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step on `dp3_loss` (pure; metrics `loss`, `grad_norm`, `lr`)."""
    return apply_step(state, lambda p: dp3_loss(p, batch, key, cfg), tcfg)


def ddim_timesteps(cfg: DP3Config) -> np.ndarray:
    """The DDIM timesteps, descending: K // n * (n - 1), ..., K // n, 0 (diffusers' "leading" spacing,
    steps_offset 0, as DP3's scheduler)."""
    n, k = cfg.inference_steps, cfg.diffusion.num_steps
    return (np.arange(n) * (k // n))[::-1].astype(np.int32)


@functools.partial(jax.jit, static_argnames=("cfg", "num_samples"))
def sample(params: Any, points: jax.Array, mask: jax.Array, qs_n: jax.Array, qg_n: jax.Array, key: jax.Array,
           cfg: DP3Config, num_samples: int) -> jax.Array:
    """DDIM (eta = 0) sampling of `num_samples` normalised trajectories for one query. Jitted, pure.

    x_T ~ N(0, I) from `key`; at each timestep t with predecessor t' (abar_{t'} = 1 after the last):
    x0 = clip(f(x_t, t), -1, 1), eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t),
    x_{t'} = pin(sqrt(abar_{t'}) x0 + sqrt(1 - abar_{t'}) eps)            (Song et al. 2021, eq. 12)

    Args:
        points (N, 3), mask (N,): the scene's voxels. qs_n, qg_n: (dof,) normalised start and goal.

    Returns:
        (num_samples, T, dof) in [-1, 1], ends pinned.
    """
    net = DP3(cfg)
    apply = functools.partial(net.apply, {"params": params})
    g = apply(points, mask, qs_n, qg_n, method=DP3.condition)
    abar = make_schedule(cfg.diffusion).alphas_cumprod
    ts = jnp.asarray(ddim_timesteps(cfg))
    prev = jnp.concatenate([ts[1:], jnp.array([-1], jnp.int32)])
    x = pin_ends(jax.random.normal(key, (num_samples, cfg.horizon, cfg.dof)), qs_n, qg_n)

    def step(x: jax.Array, tt: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, None]:
        t, tp = tt
        a_t = abar[t]
        a_p = jnp.where(tp >= 0, abar[jnp.maximum(tp, 0)], 1.0)
        x0 = jnp.clip(apply(x, jnp.broadcast_to(t, (num_samples,)), g, method=DP3.predict), -1.0, 1.0)
        eps = (x - jnp.sqrt(a_t) * x0) / jnp.sqrt(1.0 - a_t)
        return pin_ends(jnp.sqrt(a_p) * x0 + jnp.sqrt(1.0 - a_p) * eps, qs_n, qg_n), None

    x, _ = jax.lax.scan(step, x, (ts, prev))
    return jnp.clip(x, -1.0, 1.0)


def sample_dp3(params: Any, cfg: DP3Config, robot: Robot, voxels: VoxelSet, q_start, q_goal, key: jax.Array,
               num_samples: int, *, scene=None, allowed_contacts: tuple[tuple[str, str], ...] = (),
               resolution: float = DEFAULT_RESOLUTION):
    """Sample `num_samples` DP3 trajectories for one query and check them all, as `sampler.sample_paths`.

    Args:
        params, cfg: the trained model.
        robot: the arm (dof <= cfg.dof; fewer joints are zero-padded and dropped, as for GADGET).
        voxels: occupied voxels (N = cfg.num_points).
        q_start, q_goal: (dof,) rad, within limits.
        key: PRNG key; the same key gives the same paths.
        num_samples: trajectories per query.
        scene: the scene for the exact check (else the voxel cubes), allowed_contacts, resolution:
            as `sampler.sample_paths`.

    Returns:
        `gadget_jax.sampling.reverse.SampleResult` (same checks and fields as the other diffusion methods).

    Raises:
        ConfigurationError: bad start/goal, a robot with more joints than the model, num_samples < 1.
        SceneError: a voxel set of the wrong size.
    """
    from gadget_jax.sampling.reverse import _checked

    if robot.dof > cfg.dof:
        raise ConfigurationError(f"{robot.name} has {robot.dof} joints but the DP3 model has {cfg.dof}")
    if num_samples < 1:
        raise ConfigurationError(f"num_samples must be >= 1, got {num_samples}")
    qs = validate_configs(robot, q_start, what="q_start")
    qg = validate_configs(robot, q_goal, what="q_goal")
    if qs.shape != (robot.dof,) or qg.shape != (robot.dof,):
        raise ConfigurationError(f"q_start and q_goal must have shape ({robot.dof},), got {qs.shape}, {qg.shape}")
    n = cfg.num_points
    if tuple(voxels.points.shape) != (n, 3) or tuple(voxels.mask.shape) != (n,):
        raise SceneError(f"voxels: the DP3 model expects points ({n}, 3) and mask ({n},), got "
                         f"{tuple(voxels.points.shape)} and {tuple(voxels.mask.shape)} (scene_voxels(scene, n_max={n}))")
    t0 = time.perf_counter()
    lim = jnp.asarray(robot.q_limits, jnp.float32)
    pad = lambda q: jnp.pad(normalize(jnp.asarray(q), lim), (0, cfg.dof - robot.dof))  # noqa: E731
    x = sample(params, jnp.asarray(voxels.points), jnp.asarray(voxels.mask), pad(qs), pad(qg), key, cfg, num_samples)
    paths = np.array(jax.block_until_ready(unnormalize(x[..., :robot.dof], lim)))
    return _checked(robot, paths, qs, qg, voxels, scene, allowed_contacts, resolution, time.perf_counter() - t0)
