"""Depth noise of a real RGB-D camera, applied to a clean (ray-cast) depth image: `noisy_depth`.

The model, in the order it is applied to every valid pixel (depth z > 0 and finite; 0 marks an invalid
pixel, as in `gadget_jax.perception.cameras`):

1. Edge artefacts. A pixel is an *edge* if the depth of one of its 4 neighbours differs from its own by more
   than `edge_threshold` (a depth discontinuity) or, with `edge_at_invalid`, if a neighbour has no return (a
   silhouette). Each edge pixel is dropped with probability `edge_dropout`; otherwise, at a discontinuity
   between two returns, it becomes a *flying pixel* with probability `edge_mix`: its depth is mixed
   z + w (z_n - z), w ~ U(0, 1), with the neighbour z_n across the largest jump, i.e. a point anywhere between
   the foreground and the background on its own pixel ray. Edges are found on the input, so noise in flat
   regions never makes edges.
2. Range-dependent Gaussian axial noise: z -> z + sigma(z) eps, eps ~ N(0, 1), with
   sigma(z) = sigma_0 + sigma_2 (z - z_ref)^2 (m). Perturbing z keeps the point on its pixel ray.
3. Dropped pixels: each pixel independently with probability `dropout`; a pixel whose noisy depth is <= 0 is
   dropped too. Dropped pixels are set to 0.

Default figures and where they come from (facts only; the probabilities of step 1 are our assumptions):

* sigma(z), default (`D435`): an active stereo camera's depth RMS error grows with the square of the
  distance, RMS = z^2 s / (f B), with s the sub-pixel disparity precision, f the focal length in pixels and B
  the baseline (Grunnet-Jepsen et al., Intel, "Tuning depth cameras for best performance", the D400-series
  white paper; and "Subpixel linearity improvement for Intel RealSense depth camera D400 series", which gives
  the D435's horizontal field of view as 90 deg). For a D435 at 848 x 480, f = 424 px (90 deg over 848 px),
  B = 50 mm (D400-series datasheet), s = 0.08 px (the white paper's typical figure): sigma_2 = 0.08 / (424 *
  0.05) = 3.8e-3 1/m, i.e. 3.8 mm at 1 m, 15 mm at 2 m (0.75 %, inside the datasheet's RMS error of <= 2 % at
  2 m). The D400-series datasheet's depth field of view of the D430 module (the D435's) is 85.2 x 58 deg
  (H x V, HD 16:9), which gives f = 424 / tan(42.6 deg) = 461 px and sigma_2 = 3.5e-3 1/m: the default's 90 deg
  overstates sigma by ~9 %, on the safe side, and is kept so that earlier records stay comparable. The 50 mm
  baseline is the D435's published figure, not re-checked against the datasheet here. The end-effector camera of
  `gadget_jax.perception.twin` (58 deg vertical field of view) is a D435's depth stream.
* sigma(z), `KINECT_V1`: Nguyen, Izadi & Lovell 2012, "Modeling Kinect sensor noise for improved 3D
  reconstruction and tracking" (3DIMPVT): axial noise sigma_z = 1.2 mm + 1.9 mm/m^2 (z - 0.4 m)^2 for surfaces
  at 10-60 deg to the camera (sigma_0 = 0.0012, sigma_2 = 0.0019, z_ref = 0.4).
* dropout = 1 %: the D400-series datasheet's fill rate of >= 99 % (valid pixels on a flat, textured target).
* Edges: structured-light and stereo cameras lose or misplace depth at discontinuities (Nguyen et al. measure
  lateral edge noise of about 0.8 px and more at grazing angles; stereo cameras invalidate pixels seen by
  one imager only, beside a foreground's edge), and time-of-flight cameras return "flying pixels" mixed
  between the foreground and the background at edges (Sarbolandi, Lefloch & Kolb 2015, "Kinect range
  sensing: structured-light versus time-of-flight Kinect", CVIU 139). No datasheet gives a rate: the defaults
  (a 3 cm jump, half the edge pixels dropped, 30 % flying) are assumptions, to be measured on the real camera.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.errors import ConfigurationError

INVALID_DEPTH = 0.0  # the value of a pixel with no return, as in `gadget_jax.perception.cameras`


@dataclasses.dataclass(frozen=True)
class DepthNoiseConfig:
    """Parameters of the depth noise model (module docstring); the defaults are a RealSense D435's.

    Attributes:
        sigma_0: constant part of the axial noise std, m (>= 0).
        sigma_2: quadratic part, m per m^2 of (z - z_ref)^2 (>= 0); default 0.08 px / (424 px * 0.05 m).
        z_ref: depth at which the quadratic part vanishes, m.
        dropout: probability that a valid pixel is dropped, in [0, 1] (D400 fill rate >= 99 %).
        edge_threshold: depth jump to a 4-neighbour that makes a pixel an edge, m (> 0).
        edge_dropout: probability that an edge pixel is dropped, in [0, 1].
        edge_mix: probability that an edge pixel at a discontinuity becomes a flying pixel, in [0, 1];
            edge_dropout + edge_mix <= 1.
        edge_at_invalid: a pixel beside a pixel with no return is an edge too (dropped only: there is no
            background depth to mix with).
    """

    sigma_0: float = 0.0
    sigma_2: float = 0.08 / (424.0 * 0.05)
    z_ref: float = 0.0
    dropout: float = 0.01
    edge_threshold: float = 0.03
    edge_dropout: float = 0.5
    edge_mix: float = 0.3
    edge_at_invalid: bool = True

    def __post_init__(self):
        for name in ("sigma_0", "sigma_2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigurationError(f"DepthNoiseConfig: {name} must be finite and >= 0 m, got {v}")
        if not math.isfinite(self.z_ref):
            raise ConfigurationError(f"DepthNoiseConfig: z_ref must be finite, got {self.z_ref}")
        for name in ("dropout", "edge_dropout", "edge_mix"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigurationError(f"DepthNoiseConfig: {name} is a probability, in [0, 1]; got {v}")
        if self.edge_dropout + self.edge_mix > 1.0 + 1e-12:
            raise ConfigurationError(f"DepthNoiseConfig: edge_dropout + edge_mix must be <= 1, got "
                                     f"{self.edge_dropout} + {self.edge_mix}")
        if not (math.isfinite(self.edge_threshold) and self.edge_threshold > 0):
            raise ConfigurationError(f"DepthNoiseConfig: edge_threshold must be > 0 m, got {self.edge_threshold}")


D435 = DepthNoiseConfig()
KINECT_V1 = DepthNoiseConfig(sigma_0=0.0012, sigma_2=0.0019, z_ref=0.4)
CLEAN = DepthNoiseConfig(sigma_0=0.0, sigma_2=0.0, dropout=0.0, edge_dropout=0.0, edge_mix=0.0)


def axial_sigma(z: jax.Array, cfg: DepthNoiseConfig) -> jax.Array:
    """Std of the axial depth noise at depth z (m): sigma_0 + sigma_2 (z - z_ref)^2, m."""
    return cfg.sigma_0 + cfg.sigma_2 * (z - cfg.z_ref) ** 2


def _neighbours(x: jax.Array) -> jax.Array:
    """(4, ..., H, W): the up, down, left and right 4-neighbours of every pixel (a border pixel is its own)."""
    p = jnp.pad(x, [(0, 0)] * (x.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    return jnp.stack([p[..., :-2, 1:-1], p[..., 2:, 1:-1], p[..., 1:-1, :-2], p[..., 1:-1, 2:]])


def depth_edges(depth: jax.Array, valid: jax.Array, cfg: DepthNoiseConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Edge pixels of a depth image (step 1 of the module docstring).

    Args:
        depth: (..., H, W) depth, m (any value where not valid).
        valid: (..., H, W) bool, pixels with a return.
        cfg: the noise model (`edge_threshold`, `edge_at_invalid`).

    Returns:
        (jump (..., H, W) bool: a valid pixel with a valid neighbour more than `edge_threshold` away;
        silhouette (..., H, W) bool: a valid pixel with a neighbour without return (False unless
        `edge_at_invalid`); far (..., H, W): the depth of the neighbour across the largest jump, m).
    """
    d_n, v_n = _neighbours(depth), _neighbours(valid)
    gap = jnp.where(v_n & valid, jnp.abs(d_n - depth), 0.0)  # (4, ..., H, W)
    far = jnp.take_along_axis(d_n, jnp.argmax(gap, axis=0)[None], axis=0)[0]
    jump = valid & (jnp.max(gap, axis=0) > cfg.edge_threshold)
    silhouette = valid & ~jnp.all(v_n, axis=0) if cfg.edge_at_invalid else jnp.zeros_like(valid)
    return jump, silhouette, far


def noisy_depth(depth, key: jax.Array | int, cfg: DepthNoiseConfig = D435) -> jax.Array:
    """A real camera's depth image from a clean one (module docstring): edges, axial noise, dropout.

    Pure and jit-able with `cfg` static; the same key (or seed) gives the same image. With `CLEAN` (all
    sigmas and probabilities 0) the input is returned exactly. Pixels without a return (0, NaN or inf)
    are returned as they are.

    Args:
        depth: (H, W) or (K, H, W) z-depth, m; 0 where invalid. float32 (float64 only with x64).
        key: JAX PRNG key, or an int seed (`jax.random.key(seed)`).
        cfg: the noise model.

    Returns:
        The noisy depth, the input's shape, m; `INVALID_DEPTH` (0) at dropped pixels.

    Raises:
        ConfigurationError: depth is not 2-D or 3-D.
    """
    d = jnp.asarray(depth)
    if d.ndim not in (2, 3):
        raise ConfigurationError(f"noisy_depth: depth must be (H, W) or (K, H, W), got shape {d.shape}")
    if not jnp.issubdtype(d.dtype, jnp.floating):
        d = d.astype(jnp.float32)
    if isinstance(key, int):
        key = jax.random.key(key)
    k_edge, k_mix, k_noise, k_drop = jax.random.split(key, 4)
    valid = jnp.isfinite(d) & (d > 0)
    z = jnp.where(valid, d, 0.0)
    jump, silhouette, far = depth_edges(z, valid, cfg)
    u = jax.random.uniform(k_edge, d.shape, d.dtype)
    edge_drop = (jump | silhouette) & (u < cfg.edge_dropout)
    flying = jump & (u >= cfg.edge_dropout) & (u < cfg.edge_dropout + cfg.edge_mix)
    z = jnp.where(flying, z + jax.random.uniform(k_mix, d.shape, d.dtype) * (far - z), z)
    z = z + axial_sigma(z, cfg) * jax.random.normal(k_noise, d.shape, d.dtype)
    drop = edge_drop | jax.random.bernoulli(k_drop, cfg.dropout, d.shape) | (z <= 0)
    return jnp.where(valid, jnp.where(drop, jnp.asarray(INVALID_DEPTH, d.dtype), z), d)


def median_depth(frames) -> np.ndarray:
    """The per-pixel temporal median of K depth frames of a static scene (a depth camera's temporal filter).

    A pixel returns if at least half of its K frames do (0, NaN or inf mark no return); its depth is the
    median of its returns. For Gaussian axial noise the median's std is about sqrt(pi / 2) sigma / sqrt(K)
    (1.25 sigma / sqrt(K)); a flying pixel or a dropped return in fewer than half the frames is outvoted.

    Args:
        frames: (K, H, W) z-depths, m.

    Returns:
        (H, W) float32 z-depth, m; `INVALID_DEPTH` (0) where fewer than half the frames return.

    Raises:
        ConfigurationError: frames not (K, H, W) with K >= 1.
    """
    f = np.asarray(frames, np.float64)
    if f.ndim != 3 or f.shape[0] < 1:
        raise ConfigurationError(f"median_depth: frames must be (K, H, W) with K >= 1, got shape {f.shape}")
    valid = np.isfinite(f) & (f > 0)
    enough = 2 * valid.sum(axis=0) >= f.shape[0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # pixels without any return: masked below
        med = np.nanmedian(np.where(valid, f, np.nan), axis=0)
    return np.where(enough & np.isfinite(med), med, INVALID_DEPTH).astype(np.float32)
