"""Frozen configs for the model, the diffusion schedule and training.

Every field that changes array shapes or loop lengths lives here, so configs are passed to jitted
functions as static arguments (a change recompiles). `ModelConfig` groups what defines a trained
network (encoder, denoiser, schedule, joint limits); it is saved as JSON inside each checkpoint and
compared field by field on load (`gadget_jax.model.checkpoint`). `TrainConfig` holds optimisation settings
and is saved alongside for the record, but never compared.

Presets are functions (`ModelConfig.small()`, `ModelConfig.full()`, `TrainConfig.small()`, ...):
`small` trains on a 2-core CPU (`make train`), `full` is the GPU configuration (26M parameters: too large
to commit or to carry to a device call), `medium` the scale study's 4.5M-parameter candidate.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any

from gadget_jax.errors import GadgetError

# Panda joint limits (rad) from robots/panda.xml, i.e. `load_robot("panda").q_limits`. Kept here as
# plain floats so a default ModelConfig is hashable and JSON-serialisable without loading MuJoCo.
PANDA_Q_LIMITS: tuple[tuple[float, float], ...] = (
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
)


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """PointNet scene encoder over padded occupied-voxel centres.

    Attributes:
        num_points: N_max, the static number of (padded) points per scene.
        hidden: widths of the shared per-point MLP.
        latent_dim: D, size of the global scene latent phi(s).
        center: workspace centre (m, robot base frame) subtracted from every point.
        scale: metres mapped to one unit after centring (points are divided by it).
    """

    num_points: int = 1024
    hidden: tuple[int, ...] = (64, 128, 256)
    latent_dim: int = 256
    # Roughly standardises the Panda "spheres" training scenes (occupied voxels: mean about
    # (0.23, 0.0, 0.55) m, std 0.30 / 0.46 / 0.28 m per axis in the base frame).
    center: tuple[float, float, float] = (0.25, 0.0, 0.5)
    scale: float = 0.4


@dataclasses.dataclass(frozen=True)
class DenoiserConfig:
    """Temporal U-Net eps_theta(x_t, t, ctx) over T waypoints.

    Attributes:
        horizon: T, waypoints per trajectory (start and goal included). Must be divisible by
            2 ** (len(channel_mults) - 1), the U-Net's total down-sampling factor.
        dof: joints per waypoint in normalised space (7 for the Panda; smaller arms are zero-padded
            by the sampler).
        base_channels: channels at the finest resolution.
        channel_mults: channel multiplier per resolution level (one level per entry).
        num_res_blocks: residual blocks per level (down path; the up path uses the same number).
        kernel_size: temporal kernel of the residual-block convolutions.
        num_groups: groups of the GroupNorm layers (must divide every channel count).
        time_dim: size of the sinusoidal timestep embedding and of its MLP.
        context_dim: C, size of the fused condition vector (q_start, q_goal, phi) -> ctx.
    """

    horizon: int = 64
    dof: int = 7
    base_channels: int = 32
    channel_mults: tuple[int, ...] = (1, 2, 4)
    num_res_blocks: int = 2
    kernel_size: int = 5
    num_groups: int = 8
    time_dim: int = 64
    context_dim: int = 256

    @property
    def downsample_factor(self) -> int:
        return 2 ** (len(self.channel_mults) - 1)


@dataclasses.dataclass(frozen=True)
class DiffusionConfig:
    """DDPM with the cosine noise schedule of Nichol & Dhariwal (2021), eq. 17.

    Attributes:
        num_steps: K, diffusion steps used in training (t = 0 .. K-1).
        cosine_s: offset s of the cosine schedule (0.008 in the paper).
        max_beta: betas are clipped to this value (0.999 in the paper) to avoid singularities at t = K.
    """

    num_steps: int = 100
    cosine_s: float = 0.008
    max_beta: float = 0.999


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a trained GADGET network; saved in and checked against checkpoints.

    Attributes:
        encoder, denoiser, diffusion: the sub-configs.
        q_limits: (dof, 2) joint limits [low, high] in rad used to normalise trajectories to [-1, 1].
        robot: name of the robot the limits come from (informational, but compared on load too).
        scene_conditioning: False builds the context from (q_start, q_goal) only, with no scene
            encoder (the MPD baseline of Carvalho et al. 2023: a scene-agnostic prior, steered by
            collision-cost guidance at sampling time). Checkpoints saved before this field existed
            load as True.
    """

    encoder: EncoderConfig = EncoderConfig()
    denoiser: DenoiserConfig = DenoiserConfig()
    diffusion: DiffusionConfig = DiffusionConfig()
    q_limits: tuple[tuple[float, float], ...] = PANDA_Q_LIMITS
    robot: str = "panda"
    scene_conditioning: bool = True

    def __post_init__(self) -> None:
        validate_model_config(self)

    def with_robot(self, name: str, q_limits: Any) -> ModelConfig:
        """This config for another robot: `dof` and `q_limits` from a (dof, 2) array of limits in rad.

        Limits are rounded to 1e-6 rad so that float32 limits (e.g. `load_robot(name).q_limits`) give
        the same config as the literal values in the MJCF.
        """
        lims = tuple((round(float(lo), 6), round(float(hi), 6)) for lo, hi in q_limits)
        return dataclasses.replace(self, robot=name, q_limits=lims,
                                   denoiser=dataclasses.replace(self.denoiser, dof=len(lims)))

    def with_horizon(self, horizon: int) -> ModelConfig:
        """This config with T = `horizon` waypoints."""
        return dataclasses.replace(self, denoiser=dataclasses.replace(self.denoiser, horizon=int(horizon)))

    @staticmethod
    def small() -> ModelConfig:
        """CPU preset (`make train`): 1.2M-parameter U-Net (one residual block per level), PointNet
        (32, 64, 128) over 1024 points; about 0.5 s per batch of 64 on 2 CPU cores."""
        return ModelConfig(
            encoder=EncoderConfig(hidden=(32, 64, 128), latent_dim=128),
            denoiser=DenoiserConfig(base_channels=32, channel_mults=(1, 2, 4), num_res_blocks=1, context_dim=128,
                                    time_dim=64),
        )

    @staticmethod
    def medium() -> ModelConfig:
        """The scale study's larger candidate (`experiments.studies.scale`): 4.5M parameters, a U-Net of 48 base
        channels with two residual blocks per level and the PointNet (64, 128, 256); its EMA weights (18 MB)
        still fit a committed checkpoint and a device call."""
        return ModelConfig(
            encoder=EncoderConfig(hidden=(64, 128, 256), latent_dim=256),
            denoiser=DenoiserConfig(base_channels=48, channel_mults=(1, 2, 4), num_res_blocks=2, context_dim=256,
                                    time_dim=64),
        )

    @staticmethod
    def full() -> ModelConfig:
        """GPU preset: wider U-Net with four levels and a wider PointNet."""
        return ModelConfig(
            encoder=EncoderConfig(hidden=(64, 128, 256, 512), latent_dim=256),
            denoiser=DenoiserConfig(base_channels=64, channel_mults=(1, 2, 4, 8), context_dim=256, time_dim=128),
        )

    @staticmethod
    def tiny() -> ModelConfig:
        """Test preset: a few thousand parameters, T = 16, 64 points, 20 diffusion steps."""
        return ModelConfig(
            encoder=EncoderConfig(num_points=64, hidden=(16, 32), latent_dim=16),
            denoiser=DenoiserConfig(horizon=16, base_channels=16, channel_mults=(1, 2), num_res_blocks=1,
                                    kernel_size=3, num_groups=4, time_dim=16, context_dim=32),
            diffusion=DiffusionConfig(num_steps=20),
        )


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings (AdamW, linear warm-up then cosine decay, clipping, EMA, CFG dropout).

    Attributes:
        batch_size: global batch (over all devices and hosts); divisible by the device count.
        num_steps: total optimiser steps; also the length of the cosine decay.
        learning_rate: peak learning rate after warm-up.
        warmup_steps: linear warm-up from 0 to `learning_rate`.
        end_lr_factor: final learning rate as a fraction of the peak.
        weight_decay: AdamW decoupled weight decay (applied to kernels only, not biases or norms).
        grad_clip: global gradient-norm clip.
        ema_decay: decay of the exponential moving average of the weights (with the usual
            (1 + n) / (10 + n) warm-up, so early EMA weights are not stuck at the initialisation).
        p_drop: probability of replacing the condition y by the learned null condition (classifier-free
            guidance, Ho & Salimans 2022).
        seed: seeds the parameter initialisation, the per-step RNG and the data order.
        save_every: checkpoint period in steps (a checkpoint is also written at the end).
        log_every: CSV / progress-bar period in steps.
        keep_checkpoints: how many recent checkpoints to keep.
    """

    batch_size: int = 64
    num_steps: int = 2000
    learning_rate: float = 1e-3
    warmup_steps: int = 100
    end_lr_factor: float = 0.01
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    p_drop: float = 0.1
    seed: int = 0
    save_every: int = 500
    log_every: int = 10
    keep_checkpoints: int = 3

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.num_steps < 1 or self.save_every < 1 or self.log_every < 1:
            raise GadgetError(f"TrainConfig: batch_size, num_steps, save_every, log_every must be >= 1, got {self}")
        if self.save_every % self.log_every:
            # metrics.csv averages each log interval; aligned intervals make resumed rows identical
            raise GadgetError(f"TrainConfig.save_every ({self.save_every}) must be a multiple of log_every "
                              f"({self.log_every})")
        if not 0.0 <= self.p_drop <= 1.0:
            raise GadgetError(f"TrainConfig.p_drop must be in [0, 1], got {self.p_drop}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise GadgetError(f"TrainConfig.ema_decay must be in [0, 1), got {self.ema_decay}")

    @staticmethod
    def small() -> TrainConfig:
        """CPU preset: batch 64, 2000 steps (about 20 min on 2 cores)."""
        return TrainConfig(batch_size=64, num_steps=2000, learning_rate=1e-3, warmup_steps=100, save_every=250)

    @staticmethod
    def full() -> TrainConfig:
        """GPU preset: batch 256, 200k steps."""
        return TrainConfig(batch_size=256, num_steps=200_000, learning_rate=2e-4, warmup_steps=2000,
                           ema_decay=0.9995, save_every=5000, log_every=100)


def validate_model_config(cfg: ModelConfig) -> None:
    """Check a ModelConfig's internal consistency.

    Raises:
        GadgetError: the message names the offending field and what is allowed.
    """
    d, e = cfg.denoiser, cfg.encoder
    if len(cfg.q_limits) != d.dof or any(len(lim) != 2 or not lim[0] < lim[1] for lim in cfg.q_limits):
        raise GadgetError(f"ModelConfig.q_limits must be {d.dof} pairs (low < high) to match denoiser.dof = "
                          f"{d.dof}, got {cfg.q_limits}")
    if d.horizon < 3 or d.horizon % d.downsample_factor:
        raise GadgetError(f"DenoiserConfig.horizon = {d.horizon} must be >= 3 and divisible by 2 ** (levels - 1) = "
                          f"{d.downsample_factor} (channel_mults = {d.channel_mults})")
    for m in d.channel_mults:
        if (d.base_channels * m) % d.num_groups:
            raise GadgetError(f"DenoiserConfig.num_groups = {d.num_groups} must divide every channel count "
                              f"base_channels * mult = {d.base_channels * m}")
    if d.time_dim % 2:
        raise GadgetError(f"DenoiserConfig.time_dim must be even, got {d.time_dim}")
    if e.num_points < 1 or e.scale <= 0 or not e.hidden:
        raise GadgetError(f"EncoderConfig: need num_points >= 1, scale > 0 and a non-empty hidden, got {e}")
    if cfg.diffusion.num_steps < 2 or not 0 < cfg.diffusion.max_beta < 1:
        raise GadgetError(f"DiffusionConfig: need num_steps >= 2 and 0 < max_beta < 1, got {cfg.diffusion}")


# ---------------------------------------------------------------------------------------------
# JSON round trip (tuples become lists in JSON; `from_dict` restores them from the type hints)


def to_dict(cfg: Any) -> dict[str, Any]:
    """A (nested) frozen config as a JSON-ready dict of plain values."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Rebuild a (nested) frozen config of type `cls` from `to_dict` output (e.g. after JSON).

    Raises:
        GadgetError: unknown or missing fields, or values of the wrong kind.
    """
    if not isinstance(d, dict):
        raise GadgetError(f"{cls.__name__}: expected a dict, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise GadgetError(f"{cls.__name__}: unknown fields {sorted(unknown)}")
    kwargs = {k: _coerce(hints[k], v) for k, v in d.items()}
    try:
        return cls(**kwargs)
    except TypeError as e:
        raise GadgetError(f"{cls.__name__}: {e}") from e


def _coerce(tp: Any, v: Any) -> Any:
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, v)
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], x) for x in v)
        return tuple(_coerce(a, x) for a, x in zip(args, v, strict=True))
    if origin in (typing.Union, types.UnionType):
        return v
    if tp is float and isinstance(v, int | float):
        return float(v)
    return v


def diff_configs(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Fields where two (nested) configs differ, as 'path: a_value != b_value' strings."""
    out = []
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name, None)
        name = prefix + f.name
        if dataclasses.is_dataclass(va) and dataclasses.is_dataclass(vb):
            out += diff_configs(va, vb, name + ".")
        elif not _same(va, vb):
            out.append(f"{name}: {va!r} != {vb!r}")
    return out


def _same(a: Any, b: Any) -> bool:
    """Equality with a 1e-9 relative tolerance on floats (JSON round trips are exact; this only
    forgives float noise from arithmetic on limits)."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return type(a) is type(b) and a == b
