"""The GADGET sampler: batched DDPM reverse process with classifier-free guidance (CFG) and CBF
safety shaping at every reverse step, then a batched collision check of every sample.

One reverse step from tau_t (all arrays in normalised joint space, `gadget_jax.model.normalize`)::

    eps     = (1 + lambda_cfg) eps_theta(tau_t, t, ctx) - lambda_cfg eps_theta(tau_t, t, null)
    x0_hat  = clip((tau_t - sqrt(1 - abar_t) eps) / sqrt(abar_t), -1, 1)       (DDPM eq. 11, clipped)
    mu_t    = pin(c1_t x0_hat + c2_t tau_t)                                    (DDPM eq. 7)
    mu_t   <- pin(mu_t - clip(lambda_cbf grad_{mu_t} L_CBF(tau_t, mu_t)))      (cbf_iters times)
    tau_t-1 = pin(mu_t + sigma_t z),  z ~ N(0, I),  sigma_t^2 = beta_tilde_t  (0 at the last step)

* Both eps predictions come from one forward pass on a (2B, T, D) batch holding the conditional
  context and the learned null context (`GadgetNet.null_context`, no encoder). With
  `SamplerConfig.cond_only` (CFG weight 0) the pass is (B, T, D), conditional only.
* The scene encoder and the context fusion run once per query, before the `lax.scan` over steps.
* ``pin`` overwrites the first and last waypoints with the normalised start and goal, so the
  returned paths start and end at q_start and q_goal exactly (up to the float32 round trip
  of the normalisation: below 1e-6 rad; `sample_paths` then writes the exact inputs).
* CBF (`gadget_jax.sampling.cbf`): h_t is evaluated at the current noisy trajectory tau_t (constant,
  stop_gradient) and h_{t-1} at the candidate mu_t; the gradient flows through h_{t-1} only, i.e.
  through `unnormalize` and `fk_spheres` of mu_t, so `grad_{mu_t}` is the gradient in normalised
  coordinates (the chain rule of the de-normalisation is included). With several `cbf_iters`, h_t
  stays fixed and the candidate is updated repeatedly. The ends are re-pinned after each update.
  With `SamplerConfig.cbf_substeps` m > 1 the barrier is also evaluated at m - 1 linearly
  interpolated states inside every segment (`guidance.cbf_loss`'s `substeps`; not in the paper).
  With `GuideParams.lambda_self` > 0 the loss also holds a self-collision barrier over the robot's
  self pairs at the waypoints (`guidance` module docstring; not in the paper). With
  `GuideParams.end_taper` > 0 the obstacle barrier relaxes near the pinned start and goal to their own
  clearance (`guidance` module docstring, "End relaxation"; not in the paper). With
  `GuideParams.smooth_width` > 0 each waypoint's clipped step is spread over its neighbours and
  clipped again (`guidance.smooth_step`; not in the paper): ``mu_t <- pin(mu_t - smooth(clip(...)))``.
  ``clip`` scales each waypoint's step down to norm <= `GuideParams.max_step` (`guidance.clip_step`,
  a trust region not in the paper: without it no single lambda_cbf both moves mildly violating
  waypoints and keeps deeply violating ones inside the joint range).
* Clipping: the predicted x0 is clipped to [-1, 1] at every step (Diffuser / DDPM "clip_denoised"),
  and the final sample (after its last CBF step) is clipped to [-1, 1], so every returned waypoint
  lies within the deployed robot's joint limits.

Robots with fewer joints than the model (Gen3 6-DoF, UR5 on the 7-DoF Panda model): start and goal
are normalised with the deployed robot's limits, zero-padded to the model dof, the padded channels
are sampled along and dropped before FK, CBF and checking. More joints than the model raise
`ConfigurationError`.

Steps: `SamplerConfig.num_steps` may be smaller than the K training steps. The sampler then runs the
respaced DDPM of Nichol & Dhariwal (2021, sec. 4): the timesteps S = round(linspace(0, K-1, n)),
abar'_i = abar_{S_i}, beta'_i = 1 - abar'_i / abar'_{i-1}; the network is queried at the original
timestep S_i. With num_steps = K (the default) this is the training schedule exactly.

Checking: `gadget_jax.check.samples` (the host two-pass check `check_samples`, the one-call device check
`check_samples_device`, and `check_paths_voxels` against voxel cubes); its names are re-exported here.

Randomness: ``k_init, k_noise = split(key)``; tau_T = N(0, I) from k_init; the noise of reverse step
i (i = n-1 .. 0) is drawn from ``fold_in(k_noise, i)``, shape (B, T, D).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import DEFAULT_RESOLUTION, STATE_CALLS
from gadget_jax.check.field import FIELD_WINDOW_M, VoxelField, voxel_field_device
from gadget_jax.check.samples import (
    CHECK_MODES,
    DENSE_CHUNK,
    DEVICE_CHECK_CHUNK,
    MAX_SUBSTEPS,
    _check_samples,
    check_samples,
    check_samples_device,
    path_lengths,
    segment_states,
)
from gadget_jax.check.voxels import check_paths_voxels
from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.model.config import DiffusionConfig, ModelConfig
from gadget_jax.model.network import GadgetNet
from gadget_jax.model.normalize import normalize, pin_ends, unnormalize
from gadget_jax.model.schedule import Schedule, cosine_alphas_cumprod, make_schedule, posterior_mean, predict_x0
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.sampling.cbf import (
    GuideParams,
    ReachGrid,
    cbf_loss,
    clip_step,
    guided_jit,
    max_reach,
    reach_grid,
    smooth_step,
    smoothing_matrix,
)
from gadget_jax.sampling.cbf_field import cbf_field_loss
from gadget_jax.scene.arrays import SceneArrays
from gadget_jax.scene.primitives import Scene

# the checks live in gadget_jax.check.samples; re-exported because callers import them from here
__all__ = [
    "RECOMMENDED_CBF_ITERS", "RECOMMENDED_CBF_LAST_STEPS", "RECOMMENDED_CBF_SUBSTEPS", "RECOMMENDED_LAMBDA_CFG",
    "SampleResult", "SamplerConfig", "Timings", "batch_cbf_config", "denoise", "denoise_batch", "resolve_guide",
    "respaced_schedule",
    "sample_paths", "sample_paths_batch", "validate_query", "CHECK_MODES", "DENSE_CHUNK", "DEVICE_CHECK_CHUNK",
    "MAX_SUBSTEPS", "STATE_CALLS", "_check_samples", "check_paths_voxels", "check_samples", "check_samples_device",
    "path_lengths", "segment_states",
]

# The recommended CBF window, chosen on the validation sets (never the test sets) with the shipped
# checkpoint: `results/archive/sweep_h100_grid/sweep.md` (20 problems per environment, one H100, 2026-12-14,
# commit 6f06a15; made before the check fix f0bcf46, so its SRs are lower bounds). The CBF step
# at the last 10 of the K = 100 reverse steps with 3 gradient iterations each gave a mean SR of 81.7 %
# (shelf 60, bin 95, spheres 90) against 73.3 % for the paper's single CBF step at every reverse step
# (55 / 80 / 85) and 38.3 % without CBF, at 0.15 s vs 0.18-0.24 s a query.
RECOMMENDED_CBF_LAST_STEPS = 10
RECOMMENDED_CBF_ITERS = 3
# The recommended classifier-free guidance weight: 0, i.e. the conditional prediction alone (run with
# `SamplerConfig.cond_only`, half the network cost). Chosen on all 50 validation problems of each
# environment (`results/archive/sweep_cpu_val50/`, this project's 2-core CPU, commit 168022f) against w = 1 with the
# same CBF window: SR shelf 68 vs 60 %, bin 98 vs 96 %, spheres 94 vs 82 %; 14 problems only w = 0
# solves, 3 only w = 1 (two-sided sign test p = 0.013). Collision intensity within 0.3 points.
RECOMMENDED_LAMBDA_CFG = 0.0
# The recommended barrier states per segment: 4 (the waypoints and 3 interpolated states inside every
# segment; `guidance.cbf_loss`'s `substeps`). A diagnosis (commit 294cb27) of the validation shelves the default
# failed found most of their samples free at every waypoint but colliding inside a segment (thin boards
# passed between waypoints ~0.1 rad apart), which a waypoint-only barrier cannot see. On all 50
# validation problems per environment (`results/archive/sweep_cpu_val50/`, CFG 0, last 10 x 3, this project's
# 2-core CPU) against substeps 1: SR shelf 92 vs 68 %, bin 100 vs 98 %, spheres 94 vs 94 %; 15 problems
# only substeps 4 solves, 2 only substeps 1 (two-sided sign test p = 0.002); substeps 2: 88 / 98 / 94.
RECOMMENDED_CBF_SUBSTEPS = 4


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """Static sampler settings (a change recompiles). Guidance strengths are traced: `GuideParams`.

    Attributes:
        model: the network's `ModelConfig` (from `gadget_jax.model.checkpoint.load`).
        num_samples: B, trajectories per query.
        num_steps: reverse steps; None = the K training steps; fewer = respaced schedule (module doc).
        cbf_last_steps: apply the CBF step only at the last this many reverse steps (None = every step,
            as in the paper; 0 = never, plain CFG sampling).
        cbf_iters: CBF gradient iterations per reverse step (h_t fixed, candidate updated).
        cbf_substeps: states per segment at which the barrier is evaluated (`guidance.cbf_loss`'s
            `substeps`): 1 = the T waypoints only, as in the paper; m > 1 also the m - 1 linearly
            interpolated states inside each segment (the collision check looks there too), at about
            m times the CBF cost.
        cbf_batch_size: samples per `lax.map` chunk in the CBF gradient (bounds memory at
            B x T x S x N pairs); None = 1 on CPU (fastest there: cache-sized chunks), all B at once
            (plain vmap) on accelerators.
        cbf_prune: pair only the sphere centres near some voxel with the voxels in the CBF pass
            (`guidance.reach_grid`, built once per query; alpha_cbf = 1 only, the full pass otherwise):
            the same update up to float rounding. None = on: a CBF gradient ~5x cheaper on a CPU (most of the
            arm is far from the obstacles), and the fast10_sub2 reverse process 19 ms against 33 ms dense on an
            H100 (2026-12-23, results/bench/device_stages_*.json; validation verdicts there too).
        cbf_field: read the barrier from a distance field of the CBF's voxels, built on the device once per query
            (`sampling.cbf_field`: one term per state and sphere, O(spheres) a state whatever the voxel count)
            instead of pairing sphere centres with voxels (`sampling.cbf`, the paper's form). A different loss:
            validate before it becomes a default. `cbf_prune` does not apply to it.
        cond_only: run the conditional prediction alone (a (B, T, D) network pass instead of (2B, T, D)),
            i.e. CFG weight 0: `GuideParams.lambda_cfg` must then be 0 (`sample_paths` raises otherwise;
            `denoise` ignores it). The same samples as lambda_cfg = 0 without it, up to float rounding of
            the smaller batch, at about half the network cost.
    """

    model: ModelConfig
    num_samples: int = 30
    num_steps: int | None = None
    cbf_last_steps: int | None = None
    cbf_iters: int = 1
    cbf_substeps: int = 1
    cbf_batch_size: int | None = None
    cbf_prune: bool | None = None
    cbf_field: bool = False
    cond_only: bool = False

    def __post_init__(self) -> None:
        k = self.model.diffusion.num_steps
        if self.num_samples < 1:
            raise ConfigurationError(f"SamplerConfig.num_samples must be >= 1, got {self.num_samples}")
        if self.num_steps is not None and not 1 <= self.num_steps <= k:
            raise ConfigurationError(f"SamplerConfig.num_steps must be in [1, K = {k}] or None, got {self.num_steps}")
        if self.cbf_last_steps is not None and self.cbf_last_steps < 0:
            raise ConfigurationError(f"SamplerConfig.cbf_last_steps must be >= 0 or None, got {self.cbf_last_steps}")
        if self.cbf_iters < 1:
            raise ConfigurationError(f"SamplerConfig.cbf_iters must be >= 1, got {self.cbf_iters}")
        if self.cbf_substeps < 1:
            raise ConfigurationError(f"SamplerConfig.cbf_substeps must be >= 1, got {self.cbf_substeps}")
        if self.cbf_batch_size is not None and self.cbf_batch_size < 1:
            raise ConfigurationError(f"SamplerConfig.cbf_batch_size must be >= 1 or None, got {self.cbf_batch_size}")

    @staticmethod
    def recommended(model: ModelConfig, **overrides) -> SamplerConfig:
        """The validated default: CBF at the last `RECOMMENDED_CBF_LAST_STEPS` steps with
        `RECOMMENDED_CBF_ITERS` iterations on `RECOMMENDED_CBF_SUBSTEPS` states per segment, CFG weight
        `RECOMMENDED_LAMBDA_CFG` = 0 run as `cond_only` (see their comments; `sample_paths` / `plan`
        then default to lambda_cfg 0); `overrides` are other fields (``cond_only=False`` for
        classifier-free guidance with a nonzero weight)."""
        kw = {"cbf_last_steps": RECOMMENDED_CBF_LAST_STEPS, "cbf_iters": RECOMMENDED_CBF_ITERS,
              "cbf_substeps": RECOMMENDED_CBF_SUBSTEPS, "cond_only": RECOMMENDED_LAMBDA_CFG == 0.0, **overrides}
        return SamplerConfig(model=model, **kw)

    @property
    def steps(self) -> int:
        """The number of reverse steps actually run."""
        return self.model.diffusion.num_steps if self.num_steps is None else self.num_steps


def respaced_schedule(cfg: DiffusionConfig, num_steps: int | None = None) -> tuple[Schedule, np.ndarray]:
    """The reverse-process schedule for `num_steps` steps and the training timestep of each.

    Args:
        cfg: the training diffusion config (K = cfg.num_steps).
        num_steps: n in [1, K]; None or K gives `make_schedule(cfg)` and timesteps 0..K-1 exactly.

    Returns:
        (schedule with n steps, (n,) int32 training timesteps S_i, ascending).
    """
    k = cfg.num_steps
    if num_steps is None or num_steps == k:
        return make_schedule(cfg), np.arange(k, dtype=np.int32)
    ts = np.unique(np.round(np.linspace(0, k - 1, num_steps)).astype(np.int32))
    # abar of the training schedule in float64, exactly as `make_schedule` derives it (clipped betas)
    abar = cosine_alphas_cumprod(k, cfg.cosine_s)
    ac = np.cumprod(1.0 - np.clip(1.0 - abar[1:] / abar[:-1], 0.0, cfg.max_beta))[ts]
    ac_prev = np.concatenate([[1.0], ac[:-1]])
    betas = 1.0 - ac / ac_prev
    alphas = 1.0 - betas
    post_var = betas * (1.0 - ac_prev) / (1.0 - ac)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    sched = Schedule(
        betas=f32(betas), alphas=f32(alphas), alphas_cumprod=f32(ac), alphas_cumprod_prev=f32(ac_prev),
        sqrt_alphas_cumprod=f32(np.sqrt(ac)), sqrt_one_minus_alphas_cumprod=f32(np.sqrt(1.0 - ac)),
        posterior_mean_coef1=f32(betas * np.sqrt(ac_prev) / (1.0 - ac)),
        posterior_mean_coef2=f32(np.sqrt(alphas) * (1.0 - ac_prev) / (1.0 - ac)),
        posterior_variance=f32(post_var),
        posterior_log_variance_clipped=f32(np.log(np.maximum(post_var, post_var[1] if len(ts) > 1 else 1e-20))),
        num_steps=len(ts),
    )
    return sched, ts


# ---------------------------------------------------------------------------------------------
# The jitted reverse process


def _cbf_update(robot: Robot, x_n: jax.Array, mu_n: jax.Array, voxels: VoxelSet, guide: GuideParams,
                q_start_n: jax.Array, q_goal_n: jax.Array, cfg: SamplerConfig, grid: ReachGrid | None,
                field: VoxelField | None = None) -> jax.Array:
    """`cfg.cbf_iters` CBF gradient steps on the candidates mu_n (B, T, D), normalised; tau_t = x_n. With a `field`
    the barrier is its field form (`cbf_field_loss`), else the pair form (`cbf_loss`, pruned by `grid`)."""
    dof = robot.dof
    to_q = lambda z: unnormalize(z[..., :dof], robot.q_limits)  # noqa: E731  drop padded joints

    def grad_one(xm: tuple[jax.Array, jax.Array]) -> jax.Array:
        x, mu = xm
        q_t = to_q(x)
        if field is not None:
            return jax.grad(lambda m: cbf_field_loss(robot, q_t, to_q(m), field, voxels, guide, cfg.cbf_substeps))(mu)
        return jax.grad(lambda m: cbf_loss(robot, q_t, to_q(m), voxels, guide, grid, cfg.cbf_substeps))(mu)

    bs = cfg.cbf_batch_size or (1 if jax.default_backend() == "cpu" else cfg.num_samples)

    smooth = guide.switch("smooth")
    # once for the iterations (the identity at width 0); not at all where the smoothing is known to be off
    smoothing = None if smooth is False else smoothing_matrix(mu_n.shape[-2], guide.smooth_width)

    def body(_, mu):
        g = jax.lax.map(grad_one, (x_n, mu), batch_size=min(bs, cfg.num_samples))
        d = smooth_step(clip_step(guide.lambda_cbf * g, guide.max_step), guide.smooth_width, guide.max_step, smoothing,
                        smooth)
        return pin_ends(mu - d, q_start_n, q_goal_n)

    return jax.lax.fori_loop(0, cfg.cbf_iters, body, mu_n, unroll=UNROLL == "all")


@guided_jit(static_argnames=("cfg",))
def denoise(params, robot: Robot, voxels: VoxelSet, q_start: jax.Array, q_goal: jax.Array, key: jax.Array,
            guide: GuideParams, cfg: SamplerConfig, cbf_voxels: VoxelSet | None = None, held: jax.Array | None = None,
            hold: jax.Array | None = None, field: VoxelField | None = None) -> jax.Array:
    """Run the guided reverse process (module docstring) for one query. Jitted; `cfg` is static.

    No input validation beyond shapes (traced values): use `sample_paths` for checked input.

    Args:
        params: `GadgetNet(cfg.model)` parameters (the `params` collection).
        robot: the deployed arm (dof <= model dof).
        voxels: the scene's occupied voxels, N = cfg.model.encoder.num_points.
        q_start, q_goal: (dof,) rad.
        key: PRNG key.
        guide: traced guidance parameters.
        cfg: static sampler config.
        cbf_voxels: the obstacles of the CBF term, any size; None = `voxels`. The encoder's set is
            subsampled to N points when a scene has more surface voxels (shelves: ~5000 for N = 1024),
            so a denser set here closes the gaps between barrier balls, at proportional cost.
        field: with `cfg.cbf_field`, the CBF obstacles' field (`cbf_field_for`) when a caller that denoises the same
            query twice (`device_plan`'s repair) built it once; None = built here. Ignored without `cfg.cbf_field`.
        held, hold: inpainting (both or neither): (B, T, dof) rad paths and a (B, T) bool mask of the
            waypoints to keep. At every reverse step the held waypoints are replaced by their forward-noised
            values at the step's noise level (RePaint, Lugmayr et al. 2022), so the network fills in the
            others consistently with them; the output holds them bit for bit.

    Returns:
        (B, T, dof) joint paths, rad, within the joint limits, ends pinned to q_start and q_goal.
    """
    net, mc = GadgetNet(cfg.model), cfg.model
    B, T, D, dof = cfg.num_samples, mc.denoiser.horizon, mc.denoiser.dof, robot.dof
    sched, ts = respaced_schedule(mc.diffusion, cfg.num_steps)
    n = sched.num_steps
    ts = jnp.asarray(ts)
    pad = lambda q: jnp.pad(normalize(q, robot.q_limits), (0, D - dof))  # noqa: E731
    qs_n, qg_n = pad(q_start), pad(q_goal)
    apply = functools.partial(net.apply, {"params": params})

    phi = apply(voxels.points, voxels.mask, method=GadgetNet.encode)  # (Dphi,): once per query
    ctx = apply(qs_n, qg_n, phi, method=GadgetNet.context)  # (C,)
    ctx_b = jnp.broadcast_to(ctx, (B,) + ctx.shape)
    if not cfg.cond_only:
        null = apply(method=GadgetNet.null_context)  # (C,): no encoder
        ctx2 = jnp.concatenate([ctx_b, jnp.broadcast_to(null, (B,) + null.shape)])

    k_init, k_noise = jax.random.split(key)
    if hold is not None:
        k_noise, k_hold = jax.random.split(k_noise)
    known = _known_region(robot, held, hold, D)
    x_T = pin_ends(known(jax.random.normal(k_init, (B, T, D)), sched.alphas_cumprod[n - 1],
                         jax.random.fold_in(k_init, 1)), qs_n, qg_n)
    n_cbf = n if cfg.cbf_last_steps is None else min(cfg.cbf_last_steps, n)
    obstacles = voxels if cbf_voxels is None else cbf_voxels
    prune = True if cfg.cbf_prune is None else cfg.cbf_prune
    field = cbf_field_for(obstacles, cfg) if field is None or not cfg.cbf_field else field
    grid = reach_grid(obstacles, max_reach(robot, obstacles, guide)) if prune and n_cbf > 0 and field is None else None

    def step(x: jax.Array, i: jax.Array, cbf: bool) -> tuple[jax.Array, None]:
        if cfg.cond_only:
            eps = apply(x, jnp.broadcast_to(ts[i], (B,)), ctx_b, method=GadgetNet.eps)
        else:
            t = jnp.broadcast_to(ts[i], (2 * B,))
            e = apply(jnp.concatenate([x, x]), t, ctx2, method=GadgetNet.eps)  # one pass: cond + uncond
            eps = (1.0 + guide.lambda_cfg) * e[:B] - guide.lambda_cfg * e[B:]
        x0 = jnp.clip(predict_x0(sched, x, i, eps), -1.0, 1.0)
        mu = pin_ends(posterior_mean(sched, x0, x, i), qs_n, qg_n)
        if cbf:
            mu = _cbf_update(robot, x, mu, obstacles, guide, qs_n, qg_n, cfg, grid, field)
        z = jax.random.normal(jax.random.fold_in(k_noise, i), (B, T, D))
        x_prev = mu + jnp.sqrt(sched.posterior_variance[i]) * z
        if hold is not None:
            x_prev = known(x_prev, sched.alphas_cumprod_prev[i], jax.random.fold_in(k_hold, i))
        return pin_ends(x_prev, qs_n, qg_n), None

    x0 = _reverse_scans(step, x_T, n, n_cbf)
    out = unnormalize(jnp.clip(x0, -1.0, 1.0)[..., :dof], robot.q_limits)
    return out if hold is None else jnp.where(hold[..., None], held, out)


# How the reverse process's loops are compiled, read when a program is traced: False keeps the scan over the
# reverse steps (`_reverse_scans`) and the CBF's iterations (`_cbf_update`) loops; "steps" unrolls the steps into
# straight-line code, "all" the CBF's iterations too. The same operations and values, in fewer loop iterations: on a
# GPU each iteration of a while loop reads its predicate back to the host. An A/B of the device call
# (experiments.bench.device_latency --unroll; docs/results.md, "Unrolled reverse steps"), not a default yet.
UNROLL: bool | str = False


def _reverse_scans(step, x_T: jax.Array, n: int, n_cbf: int) -> jax.Array:
    """The reverse steps n - 1 .. 0 of `step(x, i, cbf)` as two scans, the steps without the CBF then the last n_cbf
    with it, rather than one scan with a `lax.cond` a step: on a GPU each conditional reads its predicate back to the
    host. Unrolled where `UNROLL` says so."""
    x, unroll = x_T, UNROLL in ("steps", "all")
    if n_cbf < n:
        x, _ = jax.lax.scan(functools.partial(step, cbf=False), x, jnp.arange(n - 1, n_cbf - 1, -1), unroll=unroll)
    if n_cbf > 0:
        x, _ = jax.lax.scan(functools.partial(step, cbf=True), x, jnp.arange(n_cbf - 1, -1, -1), unroll=unroll)
    return x


def cbf_field_for(obstacles: VoxelSet, cfg: SamplerConfig) -> VoxelField | None:
    """The distance field the CBF reads (`check.field.voxel_field_device` of its obstacles, traced), or None where the
    sampler takes no field-form CBF step (`cfg.cbf_field` off, or `cfg.cbf_last_steps` = 0)."""
    return voxel_field_device(obstacles) if cfg.cbf_field and cfg.cbf_last_steps != 0 else None


def _known_region(robot: Robot, held: jax.Array | None, hold: jax.Array | None, D: int):
    """(x, abar, key) -> x with the held waypoints replaced by their values forward-noised to abar (`denoise`'s
    inpainting); the identity without `hold`."""
    if hold is None:
        return lambda x, abar, k: x
    held_n = jnp.pad(normalize(held, robot.q_limits), ((0, 0), (0, 0), (0, D - robot.dof)))

    def known(x: jax.Array, abar: jax.Array, k: jax.Array) -> jax.Array:
        noisy = jnp.sqrt(abar) * held_n + jnp.sqrt(1.0 - abar) * jax.random.normal(k, x.shape)
        return jnp.where(hold[..., None], noisy, x)

    return known


def batch_cbf_config(cfg: SamplerConfig, num_queries: int) -> SamplerConfig:
    """The setting for `num_queries` queries in one call: where `cfg.cbf_batch_size` is None on an accelerator
    (all B samples' CBF pass at once), the samples per `lax.map` chunk become max(1, B // num_queries), so
    that the queries together hold no more (sphere, voxel) pairs at once than one query does. Without it,
    16 queries at K = 100 asked an H100 for 141 GiB, and 16 fused queries at 10 steps for 43 GiB
    (2026-12-22, `results/device/tables_2026-12-22`). The same samples up to float rounding; on CPUs,
    and where `cfg.cbf_batch_size` is set, `cfg` as it is; and with `cfg.cbf_field`, whose pass holds O(states x
    spheres) per sample, no (sphere, voxel) pairs, so that all samples of every query run at once."""
    if cfg.cbf_batch_size is not None or num_queries <= 1 or jax.default_backend() == "cpu" or cfg.cbf_field:
        return cfg
    return dataclasses.replace(cfg, cbf_batch_size=max(1, cfg.num_samples // num_queries))


@guided_jit(static_argnames=("cfg",))
def denoise_batch(params, robot: Robot, voxels: VoxelSet, q_start: jax.Array, q_goal: jax.Array, keys: jax.Array,
                  guide: GuideParams, cfg: SamplerConfig) -> jax.Array:
    """`denoise` for Q queries in one call (vmap over queries; one compile per Q and `cfg`).

    Args:
        voxels: a `VoxelSet` with a leading query axis, points (Q, N, 3) and mask (Q, N).
        q_start, q_goal: (Q, dof) rad.
        keys: (Q,) PRNG keys; query q gets the paths `denoise` gives with keys[q] (up to float
            rounding: the batched network sums in another order).
        params, robot, guide, cfg: as `denoise` (one robot and one guidance setting for all).

    Returns:
        (Q, B, T, dof) joint paths, rad.
    """
    cfg = batch_cbf_config(cfg, q_start.shape[0])
    return jax.vmap(lambda v, qs, qg, k: denoise(params, robot, v, qs, qg, k, guide, cfg))(voxels, q_start, q_goal, keys)



# ---------------------------------------------------------------------------------------------
# Host-level entry point


@dataclasses.dataclass(frozen=True)
class Timings:
    """Wall times of one `sample_paths` call, s (after compilation: the first call also compiles)."""

    sample_s: float  # encoder + reverse process (device, synchronised)
    check_s: float  # batched collision check
    total_s: float  # sample + check + host bookkeeping


@dataclasses.dataclass(frozen=True)
class SampleResult:
    """All samples of one query and their verdicts (numpy arrays).

    Attributes:
        paths: (B, T, dof) rad; paths[:, 0] == q_start and paths[:, -1] == q_goal exactly.
        valid: (B,) bool, within limits and collision-free at every checked state.
        collision_intensity: (B,) fraction of the T waypoints in collision (MPD's metric).
        path_length: (B,) joint-space length sum_k ||x_{k+1} - x_k||_2, rad.
        min_clearance: (B,) smallest signed distance to the obstacles over all checked states, m.
        min_distance: (B,) the same including self-collision pairs, m.
        within_limits: (B,) bool.
        best: index of the shortest valid path, -1 if none is valid.
        timings: wall times.
        unverified: with ``check="shortest"``, the samples whose segments were not checked because a
            shorter one had already passed (their ``valid`` is False, ``min_clearance`` and
            ``min_distance`` come from the waypoints only); None when every sample was checked.
    """

    paths: np.ndarray
    valid: np.ndarray
    collision_intensity: np.ndarray
    path_length: np.ndarray
    min_clearance: np.ndarray
    min_distance: np.ndarray
    within_limits: np.ndarray
    best: int
    timings: Timings
    unverified: np.ndarray | None = None  # (B,) bool: samples left unchecked by check="shortest" (None: none)

    @property
    def best_path(self) -> np.ndarray | None:
        """(T, dof) the shortest valid path, or None."""
        return self.paths[self.best] if self.best >= 0 else None


def validate_query(robot: Robot, voxels: VoxelSet, q_start, q_goal, cfg: SamplerConfig) -> tuple[np.ndarray, np.ndarray]:
    """Host-side checks of a query; returns (q_start, q_goal) as float32 numpy.

    Raises:
        ConfigurationError: wrong shape or dof, non-finite, out of limits, or a robot with more joints
            than the model.
        SceneError: a voxel set whose size is not the encoder's `num_points`.
    """
    D = cfg.model.denoiser.dof
    if robot.dof > D:
        raise ConfigurationError(f"{robot.name} has {robot.dof} joints but the model ({cfg.model.robot}) has {D}: "
                                 f"robots with more joints than the model are not supported")
    qs = validate_configs(robot, q_start, what="q_start")
    qg = validate_configs(robot, q_goal, what="q_goal")
    if qs.shape != (robot.dof,) or qg.shape != (robot.dof,):
        raise ConfigurationError(f"q_start and q_goal must have shape ({robot.dof},), got {qs.shape}, {qg.shape}")
    n = cfg.model.encoder.num_points
    if tuple(voxels.points.shape) != (n, 3) or tuple(voxels.mask.shape) != (n,):
        raise SceneError(f"voxels: the model expects points ({n}, 3) and mask ({n},), got "
                         f"{tuple(voxels.points.shape)} and {tuple(voxels.mask.shape)} (use scene_voxels(scene, "
                         f"n_max={n}))")
    return qs, qg


def resolve_guide(guide: GuideParams | None, cfg: SamplerConfig, robot: Robot) -> GuideParams:
    """The guidance parameters of a host call (None = defaults), checked against `cfg.cond_only` and against the
    distances the CBF's field form can read for `robot` (`cfg.cbf_field`).

    Raises:
        ConfigurationError: `cfg.cond_only` with a nonzero lambda_cfg; with `cfg.cbf_field`, eps plus the robot's largest
            sphere radius at or beyond `check.field.FIELD_WINDOW_M` (the field is exact, and has a gradient, only
            below it).
    """
    if guide is None:
        guide = GuideParams.create(lambda_cfg=0.0) if cfg.cond_only else GuideParams.create()
    if cfg.cond_only and float(guide.lambda_cfg) != 0.0:
        raise ConfigurationError(f"SamplerConfig.cond_only runs no unconditional pass, so lambda_cfg must be 0, got "
                                 f"{float(guide.lambda_cfg)} (use cond_only=False for classifier-free guidance)")
    if cfg.cbf_field:
        reach = float(guide.eps) + float(np.max(np.asarray(robot.sphere_radius)))
        if reach >= FIELD_WINDOW_M:
            raise ConfigurationError(f"SamplerConfig.cbf_field reads distances below {FIELD_WINDOW_M} m, but eps + the "
                                     f"largest sphere radius of {robot.name} is {reach:.3f} m: lower eps (now "
                                     f"{float(guide.eps)} m) or use the pair form (cbf_field=False)")
    return guide



def sample_paths(params, robot: Robot, voxels: VoxelSet, q_start, q_goal, key: jax.Array, cfg: SamplerConfig,
                 guide: GuideParams | None = None, *, scene: Scene | SceneArrays | None = None,
                 allowed_contacts: tuple[tuple[str, str], ...] = (),
                 resolution: float = DEFAULT_RESOLUTION, check: str = "all") -> SampleResult:
    """Sample `cfg.num_samples` GADGET trajectories for one query and check them all.

    The reverse process is the jitted `denoise` (compiled once per `cfg`, robot and voxel-set shape;
    `guide` values are traced). The samples are then checked in one batched call: against `scene`
    (exact primitives, `check_paths`) when given, else against the voxel cubes.

    Args:
        params: `GadgetNet(cfg.model)` parameters (e.g. from `gadget_jax.model.checkpoint.load`).
        robot: the deployed arm.
        voxels: occupied voxels of the scene (N = cfg.model.encoder.num_points).
        q_start, q_goal: (dof,) rad, within limits.
        key: PRNG key; the same key gives the same paths.
        cfg: static sampler config.
        guide: guidance parameters; None = `GuideParams.create()` defaults (lambda_cfg 0 with `cfg.cond_only`).
        scene: the scene for an exact check (optional).
        allowed_contacts: (robot body, obstacle) pairs that may touch (needs a `Scene`).
        resolution: max joint step between checked states, rad.
        check: "all" verifies every sample (per-sample validity, as the benchmark needs); "shortest"
            checks the waypoints of all samples, then the segments of the survivors shortest first,
            and stops once the shortest free path is known (the same `best`, less checking: the rest
            are marked `unverified`); "device" verifies every sample like "all" in one jitted call
            (`check_samples_device`: no host round trips, more states evaluated; for GPUs).

    Returns:
        `SampleResult`.

    Raises:
        ConfigurationError: bad start/goal (shape, dof, non-finite, out of limits) or too many joints.
        SceneError: a voxel set of the wrong size.
    """
    if check not in CHECK_MODES:
        raise ConfigurationError(f"check must be one of {CHECK_MODES}, got {check!r}")
    t0 = time.perf_counter()
    qs, qg = validate_query(robot, voxels, q_start, q_goal, cfg)
    guide = resolve_guide(guide, cfg, robot)
    paths = denoise(params, robot, voxels, jnp.asarray(qs), jnp.asarray(qg), key, guide, cfg)
    paths = np.array(jax.block_until_ready(paths))
    t1 = time.perf_counter()
    return _checked(robot, paths, qs, qg, voxels, scene, allowed_contacts, resolution, t1 - t0, check=check)


def _checked(robot: Robot, paths: np.ndarray, qs: np.ndarray, qg: np.ndarray, voxels: VoxelSet,
             scene: Scene | SceneArrays | None, allowed_contacts: tuple[tuple[str, str], ...], resolution: float,
             sample_s: float, check: str = "all") -> SampleResult:
    """Check one query's sampled paths and assemble its `SampleResult` (its sampling took `sample_s`)."""
    t1 = time.perf_counter()
    paths[:, 0], paths[:, -1] = qs, qg  # exact ends (pinning in normalised space rounds at ~1e-7 rad)
    shortest = check == "shortest"
    if check == "device":
        res = jax.tree.map(np.array, check_samples_device(robot, paths, voxels, scene, allowed_contacts, resolution))
        unverified = np.zeros(len(paths), bool)
    else:
        res, unverified = _check_samples(robot, paths, voxels, scene, allowed_contacts, resolution, shortest)
    t2 = time.perf_counter()
    length = path_lengths(paths)
    valid = np.asarray(res.valid, bool)
    best = int(np.argmin(np.where(valid, length, np.inf))) if valid.any() else -1
    return SampleResult(
        paths=paths, valid=valid, collision_intensity=np.asarray(res.waypoint_collision, np.float64).mean(axis=1),
        path_length=length, min_clearance=np.asarray(res.min_scene_distance, np.float64),
        min_distance=np.asarray(res.min_distance, np.float64), within_limits=np.asarray(res.within_limits, bool),
        best=best, timings=Timings(sample_s=sample_s, check_s=t2 - t1, total_s=sample_s + time.perf_counter() - t1),
        unverified=unverified if shortest else None)


def sample_paths_batch(params, robot: Robot, voxels: Sequence[VoxelSet], q_start, q_goal, keys: Sequence[jax.Array],
                       cfg: SamplerConfig, guide: GuideParams | None = None, *,
                       scenes: Sequence[Scene | SceneArrays | None] | None = None,
                       allowed_contacts: Sequence[tuple[tuple[str, str], ...]] | None = None,
                       resolution: float = DEFAULT_RESOLUTION, batch_size: int | None = None) -> list[SampleResult]:
    """`sample_paths` for Q queries of one robot: the reverse processes run together (`denoise_batch`),
    `batch_size` queries per call (None = all Q), then every query's samples are checked as
    `sample_paths` checks them.

    Throughput, not latency: on a GPU a batch of queries costs little more than one (the single-query
    network is launch-bound), on a CPU it costs about Q single queries. A short last batch is padded
    with copies of its last query (so one compile serves every batch) and the copies are dropped.

    Args:
        voxels: Q voxel sets (N = cfg.model.encoder.num_points, one voxel size).
        q_start, q_goal: (Q, dof) rad (or sequences of (dof,)).
        keys: Q PRNG keys; query q's paths equal `sample_paths` with keys[q] up to float rounding.
        scenes: None, or Q scenes (entries may be None) for the exact check.
        allowed_contacts: None, or Q tuples of allowed (robot body, obstacle) contacts.
        other arguments: as `sample_paths`.

    Returns:
        Q `SampleResult`s. `timings.sample_s` of each is its batch's sampling time divided by the
        queries in it (amortised); `check_s` is the query's own check.

    Raises:
        ConfigurationError: bad queries (as `sample_paths`), inconsistent lengths, voxel sizes that differ,
            or a batch_size < 1.
        SceneError: a voxel set of the wrong size.
    """
    voxels = list(voxels)
    qn = len(voxels)
    q_start, q_goal, keys = list(q_start), list(q_goal), list(keys)
    scenes = [None] * qn if scenes is None else list(scenes)
    allowed = [()] * qn if allowed_contacts is None else list(allowed_contacts)
    if qn == 0:
        return []
    if not len(q_start) == len(q_goal) == len(keys) == len(scenes) == len(allowed) == qn:
        raise ConfigurationError(f"sample_paths_batch: {qn} voxel sets but {len(q_start)} starts, {len(q_goal)} goals, "
                                 f"{len(keys)} keys, {len(scenes)} scenes, {len(allowed)} allowed-contact tuples")
    sizes = sorted({float(v.voxel_size) for v in voxels})
    if len(sizes) > 1:
        raise ConfigurationError(f"sample_paths_batch: one voxel size per batch, got {sizes}")
    if batch_size is not None and batch_size < 1:
        raise ConfigurationError(f"sample_paths_batch: batch_size must be >= 1 or None, got {batch_size}")
    bs = qn if batch_size is None else batch_size
    guide = resolve_guide(guide, cfg, robot)
    checked = [validate_query(robot, v, a, b, cfg) for v, a, b in zip(voxels, q_start, q_goal)]
    out: list[SampleResult] = []
    for lo in range(0, qn, bs):
        t0 = time.perf_counter()
        idx = list(range(lo, min(lo + bs, qn)))
        idx += [idx[-1]] * (bs - len(idx))  # pad: one compiled shape
        vs = VoxelSet(points=jnp.stack([jnp.asarray(voxels[i].points) for i in idx]),
                      mask=jnp.stack([jnp.asarray(voxels[i].mask) for i in idx]), voxel_size=sizes[0])
        qs = jnp.asarray(np.stack([checked[i][0] for i in idx]))
        qg = jnp.asarray(np.stack([checked[i][1] for i in idx]))
        paths = denoise_batch(params, robot, vs, qs, qg, jnp.stack([keys[i] for i in idx]), guide, cfg)
        paths = np.array(jax.block_until_ready(paths))
        real = min(bs, qn - lo)
        sample_s = (time.perf_counter() - t0) / real
        for j in range(real):
            i = lo + j
            out.append(_checked(robot, paths[j], checked[i][0], checked[i][1], voxels[i], scenes[i], allowed[i],
                                resolution, sample_s))
    return out

