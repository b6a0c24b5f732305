"""Control-barrier-function (CBF) safety shaping of the reverse diffusion step, and voxel clearance.

Barrier (one per robot collision sphere l, waypoint k and occupied voxel o), in m^2::

    h_{k,l,o}(x) = ||c_l(x_k) - p_o||^2 - (eps + r_l + r_vox)^2

* ``c_l(q)``: centre of sphere l from `gadget_jax.robot.fk_spheres` (serial-chain FK of the deployed
  robot), ``r_l`` its radius (`Robot.sphere_radius`), ``p_o`` the voxel centre (`VoxelSet.points`).
* ``r_vox = sqrt(3) / 2 * voxel_size``, the radius of the ball circumscribing the voxel cube. The
  surface voxels of `gadget_jax.perception.voxels` are exactly the cubes the obstacle surface meets, so
  ``h >= 0`` for every (l, o) means sphere l keeps at least ``eps`` metres from every occupied cube,
  hence from the obstacle surface (conservative: near a cube's face the true clearance is up to
  ``(sqrt(3) - 1) / 2 * voxel_size`` = 1.1 cm larger at 3 cm voxels). The guarantee covers the
  voxels in the set: `to_voxel_set` subsamples scenes with more surface voxels than N_max (shelves
  have ~5000 for N_max = 1024), leaving gaps the barrier balls only partly cover.
* ``eps``: the safety margin, m (`GuideParams.eps`). The squared distance keeps h smooth and its
  gradient finite everywhere, coincident points included (no square root).
* The barrier knows no allowed contacts: it keeps every sphere off every voxel, a grasp target's too (a Scene's
  allowed obstacle, a `VoxelSet`'s target voxels). The start and goal are held (inpainted), so a grasp goal stays
  where it is; only the waypoints before it are pushed away from the object, and the checks, which do honour the
  allowed contacts, judge the result.

Discrete CBF condition (Ames et al. 2019, discrete-time form ``h_{t-1} >= (1 - alpha) h_t``):
between two reverse steps the barrier may decrease by at most a fraction ``alpha`` of its value
(and where ``h_t < 0`` it must recover by that fraction). Its violation, averaged over every waypoint
k, sphere l and *valid* voxel o (masked voxels excluded)::

    L_CBF(x_t, x_{t-1}) = 1 / (T S N_valid) * sum_{k,l,o valid} max(0, (1 - alpha) h(x_t) - h(x_{t-1}))^2

with ``L_CBF = 0`` when the voxel set is empty.

Self-collision barrier (not in the paper; off unless ``GuideParams.lambda_self > 0``): one per state k
and self-collision sphere pair (i, j) of `Robot.self_pairs` (the pairs the collision check tests)::

    h^self_{k,ij}(x) = ||c_i(x_k) - c_j(x_k)||^2 - (eps_self + r_i + r_j)^2

enters the same discrete-CBF violation, each pair weighted like ``lambda_self`` voxel pairs::

    L = L_CBF + lambda_self / (T S N_valid) * sum_{k,(i,j)} max(0, (1 - alpha) h^self(x_t) - h^self(x_{t-1}))^2

(N_valid counted as 1 for an empty voxel set; T the states of L_CBF, the k here the T waypoints only,
also with ``substeps > 1``: see `cbf_loss`). The paper's barrier keeps the arm off the obstacles
only, so a sample can satisfy it while folding into itself; on the UR5 (whose unconstrained
+-2 pi joints let the Panda-trained model fold the arm) most samples that failed an ad-hoc probe
(8 failing UR5 test queries, 179 of 240 samples; commit af32f54) collided with themselves. ``eps_self`` is a margin of its own: 23 % of the starts and goals of the
first 100 UR5 test problems already have two spheres within 2 cm (the obstacle margin), and a barrier that the
pinned ends violate pushes their neighbours in every step.

End relaxation (not in the paper; off unless ``GuideParams.end_taper > 0``): the sampler pins the first
and last waypoints to the start and goal, which are often closer to an obstacle than the reach
``eps + r_l + r_vox`` (a goal on a shelf board). The barrier then pushes the waypoints next to a pinned
end out to the full reach while the end stays put, and the path goes out and back (a spike: an ad-hoc
probe on 8 test shelves, commit af32f54, found median largest joint steps of 0.085 rad per sample without the CBF and
0.387 rad with it). The interior of a path gets such long segments too, wherever the barrier moves
violating waypoints and not their neighbours (an ad-hoc probe of 4 validation shelves, commit 822118e); see
`smooth_step` for that half. With ``end_taper = n`` the reach of sphere l
at a state k waypoints from a pinned end is lowered by ``w_k * max(0, reach_l - d_l)``, where ``d_l`` is
the distance of that end's sphere-l centre to the nearest valid voxel centre and
``w_k = max(0, 1 - k / n)`` (k in waypoints, fractional for the interpolated states; of the two ends the
larger cut). So the end itself satisfies its barrier exactly, and the requirement grows linearly back
to the full reach over n waypoints. `state_reach` computes it; it is a constant of the loss.

With ``substeps = m > 1`` (`SamplerConfig.cbf_substeps`;
not in the paper) the k run over the (T - 1) m + 1 states of the path linearly interpolated at m
states per segment (`collision.interpolate_path`, the waypoints included), so the barrier also holds between waypoints,
where the collision check looks too; the gradient reaches both ends of a segment through the
interpolation. ``h(x_t)`` is a constant (`jax.lax.stop_gradient`):
the gradient flows only through ``h(x_{t-1})``, i.e. through the FK of the candidate ``x_{t-1}``.
The sampler (`gadget_jax.sampling.reverse`) evaluates it with ``x_t`` = the current noisy trajectory tau_t and
``x_{t-1}`` = the DDPM mean mu_t, and steps ``mu_t - clip_step(lambda_cbf * grad L_CBF, max_step)``
(the paper's update within a per-waypoint trust region, see `clip_step`).

All functions here take joint paths in rad, shape (T, dof) of the deployed robot; the sampler maps
its normalised variables through `gadget_jax.model.normalize.unnormalize`, so `jax.grad` applies the chain
rule of the de-normalisation.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.check.device import interpolate_path, self_pair_selection
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, fk_spheres

VOXEL_RADIUS_FACTOR = math.sqrt(3.0) / 2.0  # r_vox = this * voxel_size (circumscribed ball)


# How `branch` switches a term of the barrier on or off by a traced guidance value: "cond" (`lax.cond`, the off
# branch not run), "select" (both run, one kept) or None, per backend: a cond on a CPU, where compute is dear, and
# a select on an accelerator, where each `lax.cond` reads its predicate back to the host, which drains the queue
# of the device: the CBF pass holds several a gradient step ("Branches of the CBF" in docs/results.md). Where the
# guidance values are known when a program is traced (`GuideParams.switches`, set by `guided_jit`), neither: the
# term is traced in or left out.
BRANCHES: str | None = None

# The terms of the barrier a guidance value switches on, in the order of `GuideParams.switches`: h(x_t) (alpha_cbf
# < 1), the self barrier (lambda_self > 0), the end relaxation (end_taper > 0) and the step smoothing (smooth_width > 0)
SWITCHES = ("h_t", "self", "taper", "smooth")


def branch(pred: jax.Array, on, off, known: bool | None = None, mode: str | None = None):
    """`off()` where the traced () bool `pred` is False, else `on()`: both thunks return pytrees of one structure and
    shapes (`lax.cond`'s contract). With `known` (the static value of `pred`, `GuideParams.switch`) the one thunk
    alone is traced; else evaluated as `mode` says ("cond" or "select"; None: `BRANCHES`). The value (and its
    gradient, where the unselected thunk's is finite) is the same every way."""
    if known is not None:
        return on() if known else off()
    mode = mode or BRANCHES or ("cond" if jax.default_backend() == "cpu" else "select")
    if mode == "cond":
        return jax.lax.cond(pred, on, off)
    if mode != "select":
        raise ConfigurationError(f"cbf.BRANCHES is {mode!r}; allowed: 'cond', 'select' or None (per backend)")
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on(), off())


# Defaults from a sweep with the small Panda checkpoint (8 samples, K = 100 steps, CBF at every step, a
# training, a shelf and a bin problem): lambda 1e9 with the 0.1 trust region gave 2/8, 0/8, 5/8 valid
# samples (0/8, 0/8, 0/8 without CBF, collision intensity 0.25 / 0.11 / 0.15 -> 0.14 / 0.06 / 0.002);
# alpha < 1 (0.5, 0.9) made paths wander (median lengths 20-45 rad with the trust region, 200-540 rad
# without), so the default alpha = 1 is the pure barrier max(0, -h(mu_t))^2. All are traced: sweep them.
DEFAULT_LAMBDA_CBF = 1.0e9
DEFAULT_ALPHA_CBF = 1.0
DEFAULT_MAX_STEP = 0.1
# margin of the self-collision barrier (off by default): below the 2 cm obstacle margin because the start
# and goal of many UR5 problems already hold sphere pairs closer than that (module docstring)
DEFAULT_EPS_SELF = 0.005


@struct.dataclass
class GuideParams:
    """Guidance strengths and margins: traced leaves, and which terms they switch on (static, `switches`).

    Sweeping the values never recompiles within one pattern of the switches (the terms alpha_cbf < 1,
    lambda_self > 0, end_taper > 0 and smooth_width > 0 turn on, `SWITCHES`): a jitted entry point of the sampler
    (`guided_jit`) traces only the terms that are on, so a value that turns a term on or off compiles once more.

    Attributes:
        lambda_cfg: () classifier-free guidance weight w in eps = (1 + w) eps_cond - w eps_uncond
            (0 = purely conditional).
        lambda_cbf: () step size of the CBF gradient step in normalised joint space (0 = off). The loss
            is a mean over ~T S N pairs in m^4, so useful values are large (see `DEFAULT_LAMBDA_CBF`).
        eps: () safety margin of the barrier, m.
        alpha_cbf: () CBF decay rate in (0, 1]: h may fall by at most this fraction per reverse step;
            1 makes the term a pure barrier penalty max(0, -h(x_{t-1}))^2 (h_t drops out).
        max_step: () trust region of the sampler's CBF update: the step lambda_cbf * grad of each
            waypoint is scaled down to at most this Euclidean norm in normalised joint units (inf = the
            plain update). Not in the paper's update; see `clip_step` for why it is needed.
        lambda_self: () weight of the self-collision barrier (module docstring): each self pair counts
            as this many voxel pairs; 0 = off (the paper).
        eps_self: () margin of the self-collision barrier, m.
        end_taper: () waypoints over which the obstacle barrier near the pinned start and goal relaxes to
            their own clearance (module docstring, "End relaxation"); 0 = off (the paper).
        smooth_width: () waypoints: spread each waypoint's CBF step over its neighbours (`smooth_step`);
            0 = off (the paper: each waypoint moves alone).
    """

    lambda_cfg: jax.Array
    lambda_cbf: jax.Array
    eps: jax.Array
    alpha_cbf: jax.Array
    max_step: jax.Array
    lambda_self: jax.Array
    eps_self: jax.Array
    end_taper: jax.Array
    smooth_width: jax.Array
    # static: which of `SWITCHES` the values turn on, read from them where they were concrete (`static_switches`,
    # at a `guided_jit` entry); None: unknown, each term then switches on its traced value (`branch`)
    switches: tuple[bool, ...] | None = struct.field(pytree_node=False, default=None)

    def values(self) -> dict[str, float]:
        """The guidance values by name (not the switches), as floats: for records and result files."""
        return {f.name: float(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "switches"}

    def switch(self, name: str) -> bool | None:
        """Whether the term `name` (one of `SWITCHES`) is on, where the values were known when traced; else None."""
        return None if self.switches is None else self.switches[SWITCHES.index(name)]

    @staticmethod
    def create(lambda_cfg: float = 1.0, lambda_cbf: float | None = None, eps: float = 0.02,
               alpha_cbf: float = DEFAULT_ALPHA_CBF, max_step: float = DEFAULT_MAX_STEP,
               lambda_self: float = 0.0, eps_self: float = DEFAULT_EPS_SELF, end_taper: float = 0.0,
               smooth_width: float = 0.0) -> GuideParams:
        """Build float32 scalar parameters (defaults: w = 1, `DEFAULT_LAMBDA_CBF`, 2 cm, `DEFAULT_ALPHA_CBF`,
        `DEFAULT_MAX_STEP`, no self-collision term, `DEFAULT_EPS_SELF`, no end relaxation, no step smoothing).

        Raises:
            ConfigurationError: a non-finite value, eps, eps_self, lambda_self, end_taper or smooth_width below 0, alpha_cbf
                outside (0, 1], or max_step not above 0 (checked when the values are concrete, not under a trace).
        """
        f = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        lam = DEFAULT_LAMBDA_CBF if lambda_cbf is None else lambda_cbf
        _check_concrete(lambda_cfg=lambda_cfg, lambda_cbf=lam, eps=eps, alpha_cbf=alpha_cbf, max_step=max_step,
                        lambda_self=lambda_self, eps_self=eps_self, end_taper=end_taper,
                        smooth_width=smooth_width)
        return GuideParams(lambda_cfg=f(lambda_cfg), lambda_cbf=f(lam), eps=f(eps), alpha_cbf=f(alpha_cbf),
                           max_step=f(max_step), lambda_self=f(lambda_self), eps_self=f(eps_self),
                           end_taper=f(end_taper), smooth_width=f(smooth_width))


def static_switches(g: GuideParams) -> GuideParams:
    """`g` with `GuideParams.switches` read from its values, where they are concrete scalars; `g` as it is where they
    are traced (an entry point called inside another's trace keeps the outer one's switches) or hold several settings
    (a leading axis to vmap over: each term then switches on its traced value)."""
    vals = (g.alpha_cbf, g.lambda_self, g.end_taper, g.smooth_width)
    if any(isinstance(v, jax.core.Tracer) or np.ndim(v) != 0 for v in vals):
        return g
    alpha, lam_self, taper, width = (np.asarray(v, np.float32) for v in vals)
    # as the traced predicates: decay = 1 - alpha != 0 (float32), pair_w > 0, end_taper > 0, width > 0
    on = (bool(np.float32(1.0) - alpha != 0), bool(lam_self > 0), bool(taper > 0), bool(width > 0))
    return g if g.switches == on else g.replace(switches=on)


class GuidedJit:
    """`jax.jit` of a sampler function whose `guide` argument enters with its switches read from its values
    (`static_switches`), so that the program holds only the barrier terms that are on; `__wrapped__`, `lower` and
    `_cache_size` as the jitted function's."""

    def __init__(self, fun, **jit_kwargs):
        self._jit = jax.jit(fun, **jit_kwargs)
        self._sig = inspect.signature(fun)
        functools.update_wrapper(self, fun)

    def _bind(self, args, kwargs):
        b = self._sig.bind(*args, **kwargs)
        b.arguments["guide"] = static_switches(b.arguments["guide"])
        return b.args, b.kwargs

    def __call__(self, *args, **kwargs):
        a, k = self._bind(args, kwargs)
        return self._jit(*a, **k)

    def lower(self, *args, **kwargs):
        a, k = self._bind(args, kwargs)
        return self._jit.lower(*a, **k)

    def _cache_size(self) -> int:
        return self._jit._cache_size()


def guided_jit(**jit_kwargs):
    """Decorator: `GuidedJit` of the function with these `jax.jit` arguments."""
    return lambda fun: GuidedJit(fun, **jit_kwargs)


def _check_concrete(**values) -> None:
    """Range checks of `GuideParams.create` on the values that are plain numbers (traced ones pass)."""
    rules = {"lambda_cbf": (0.0, False), "eps": (0.0, False), "lambda_self": (0.0, False), "eps_self": (0.0, False),
             "end_taper": (0.0, False), "smooth_width": (0.0, False), "max_step": (0.0, True)}
    for name, v in values.items():
        try:
            x = float(v)
        except (TypeError, jax.errors.ConcretizationTypeError):
            continue  # a tracer: sweeps pass traced values
        if math.isnan(x) or (math.isinf(x) and name != "max_step"):
            raise ConfigurationError(f"GuideParams.{name} must be finite, got {x}")
        if name == "alpha_cbf" and not 0.0 < x <= 1.0:
            raise ConfigurationError(f"GuideParams.alpha_cbf must be in (0, 1], got {x}")
        if name in rules:
            lo, strict = rules[name]
            if x < lo or (strict and x == lo):
                raise ConfigurationError(f"GuideParams.{name} must be {'>' if strict else '>='} {lo}, got {x}")




def clip_step(step: jax.Array, max_norm: jax.Array) -> jax.Array:
    """Scale each waypoint's update (..., T, D) down to Euclidean norm <= max_norm (over the last axis).

    The CBF gradient spans orders of magnitude: L_CBF is a mean over ~T S N pairs, but one waypoint
    with a few deeply violating pairs gets a gradient ~1e3 times the loss, so any fixed lambda_cbf
    that moves a mildly violating waypoint at all throws a badly violating one out of the joint
    range (measured: steps of ~600 normalised units, paths of 200+ rad). The trust region keeps the
    direction of the paper's update and bounds its length. Zero-safe (no NaN at a zero step).
    """
    n2 = jnp.sum(step * step, axis=-1, keepdims=True)
    big = n2 > max_norm * max_norm
    return step * jnp.where(big, max_norm / jnp.sqrt(jnp.where(big, n2, 1.0)), 1.0)


def smoothing_matrix(T: int, width: jax.Array) -> jax.Array:
    """(T - 2, T - 2) S spreading a step of the interior waypoints over their neighbours (`smooth_step`).

    S = G / diag(G) column by column, G = (I + width^2 D^T D)^-1, D the first-difference operator of the
    interior waypoints with both ends held at zero (Dirichlet: the pinned ends do not move). Column k is a
    bump with S[k, k] = 1 decaying about exp(-|j - k| / width) and reaching zero at the ends; the
    preconditioner of CHOMP's covariant gradient step (Zucker et al. 2013) with the same metric, scaled
    so a waypoint's own step keeps its length. width 0 gives the identity.
    """
    n = T - 2
    lap = 2.0 * jnp.eye(n) - jnp.eye(n, k=1) - jnp.eye(n, k=-1)  # D^T D
    G = jnp.linalg.inv(jnp.eye(n) + width * width * lap)
    return G / jnp.diag(G)[None, :]


def smooth_step(step: jax.Array, width: jax.Array, max_norm: jax.Array, matrix: jax.Array | None = None,
                known: bool | None = None) -> jax.Array:
    """The CBF update (..., T, D) with each interior waypoint's step spread over its neighbours by
    `smoothing_matrix`, then clipped per waypoint to `max_norm` again (`clip_step`); the end rows
    (pinned) are dropped to zero. width 0 returns `step` unchanged (`branch`). `matrix`: `smoothing_matrix(T, width)`
    where a caller that smooths many steps built it once; None = built here.

    Why: the barrier's gradient acts on the violating waypoints alone, so the trust-region step moves
    them while their neighbours stay, and the path gets long segments where it was pushed off an
    obstacle (0.35 rad median largest segment per sample on validation shelves against 0.10 without
    the CBF; an ad-hoc probe, commit 5faaf3d). Moving neighbours along keeps the deformation smooth.
    """
    T = step.shape[-2]

    def smoothed() -> jax.Array:
        S = smoothing_matrix(T, width) if matrix is None else matrix
        inner = jnp.einsum("jk,...kd->...jd", S, step[..., 1:-1, :], precision=jax.lax.Precision.HIGHEST)
        zero = jnp.zeros_like(step[..., :1, :])
        return clip_step(jnp.concatenate([zero, inner, zero], axis=-2), max_norm)

    return branch(width > 0, smoothed, lambda: step, known)


def voxel_radius(voxel_size: float) -> float:
    """Radius r_vox, m, with which a voxel enters the barrier: the ball circumscribing its cube."""
    return VOXEL_RADIUS_FACTOR * float(voxel_size)


# Exact pruning of the barrier pass (alpha = 1). A pair (sphere l, voxel o) contributes only where
# h < 0, i.e. ||c_l - p_o|| < reach_l = eps + r_l + r_vox. A coarse grid holds, per cell centre g,
# D(g) = min_o ||g - p_o||; a sphere centre c in that cell has ||c - p_o|| >= D(g) - half_diagonal for
# every o, so it can violate only if D(g) - half_diagonal < reach_l. The grid spans the voxels' box
# grown by the largest reach, so a centre outside it is farther than reach from every voxel. Measured
# on sampled Panda paths (shelf / bin / spheres test scenes, 30 samples of 64 waypoints x 61 spheres):
# 1-8 % of the sphere centres pass the filter at 4 cm cells, so the (M, N) pass shrinks ~10x. 32 cells
# per axis (~6 cm for a 2 m box) build in ~0.02-0.04 s on a 2-core CPU against ~0.2 s for 48. A CBF
# gradient of 30 samples (one at a time, `lax.map`) then costs ~0.05 s there (ad-hoc probes, commit dda91f7): FK
# and its backward pass ~0.015 s, the filter ~0.008 s, the rest the pass over the candidate rows,
# which sits near its floor (the candidates were 1.4-3x the centres truly within reach on 8 of 9
# probe queries, the ninth all but free of contacts; a tighter filter with the exact offset to the
# cell centre instead of the half-diagonal passed ~30 % fewer centres and saved no measurable time,
# and compacting them without scatters saved none either).
REACH_GRID_CELLS = 32  # cells per axis (cubic cells: the longest side of the box / this)
PRUNE_CHUNK = 256  # candidate sphere centres per pass of the pruned barrier
ROW_CHUNK = 2048  # sphere centres per pass of the pruned barrier's h_t branch (alpha_cbf < 1; `_violation_terms_rows`)
_REACH_SLACK = 1e-4  # m, covers the float32 rounding of the d2 formula at the reach boundary


@struct.dataclass
class ReachGrid:
    """Distances from the centres of a cubic grid to the nearest valid voxel (`reach_grid`).

    Attributes:
        origin: (3,) corner of the grid, m.
        cell: () cell edge, m.
        dist: (G, G, G) distance from each cell centre to the nearest valid voxel centre, m (+inf
            everywhere for an empty voxel set).
    """

    origin: jax.Array
    cell: jax.Array
    dist: jax.Array


def reach_grid(voxels: VoxelSet, margin: jax.Array, cells: int = REACH_GRID_CELLS) -> ReachGrid:
    """The pruning grid of `voxels` (comment above `REACH_GRID_CELLS`), computed once per query.

    Args:
        voxels: the CBF's obstacles (masked rows ignored).
        margin: () m, at least the largest reach eps + r_l + r_vox of any sphere (the grid spans the
            voxels' bounding box grown by it).
        cells: G, cells per axis.
    """
    mask = voxels.mask
    pts = voxels.points
    big = jnp.float32(1e6)
    lo = jnp.min(jnp.where(mask[:, None], pts, big), axis=0) - margin
    hi = jnp.max(jnp.where(mask[:, None], pts, -big), axis=0) + margin
    any_valid = jnp.any(mask)
    lo = jnp.where(any_valid, lo, 0.0)
    cell = jnp.where(any_valid, jnp.max(hi - lo) / cells, 1.0)
    axis = (jnp.arange(cells, dtype=jnp.float32) + 0.5) * cell
    pts0 = jnp.where(mask[:, None], pts, 0.0)
    gy, gz = jnp.meshgrid(axis, axis, indexing="ij")

    def slab(i: jax.Array) -> jax.Array:  # (G, G) distances of the cells with first index i
        g = jnp.stack([jnp.full_like(gy, axis[i]), gy, gz], axis=-1).reshape(-1, 3) + lo
        d2 = jnp.where(mask[None, :], pairwise_sq_dist(g, pts0), jnp.inf)
        return jnp.sqrt(jnp.maximum(jnp.min(d2, axis=1), 0.0)).reshape(cells, cells)

    dist = jax.lax.map(slab, jnp.arange(cells))
    return ReachGrid(origin=lo, cell=cell, dist=dist)


def reach_candidates(grid: ReachGrid, centres: jax.Array, reach: jax.Array) -> jax.Array:
    """(M,) bool: sphere centres (M, 3) that may be within `reach` (M,) m of a voxel (a superset of
    those that are; `reach_grid`)."""
    G = grid.dist.shape[0]
    f = jnp.floor((centres - grid.origin) / grid.cell)
    inside = jnp.all((f >= 0) & (f < G), axis=-1)
    i = jnp.clip(f, 0, G - 1).astype(jnp.int32)
    d = grid.dist[i[:, 0], i[:, 1], i[:, 2]]
    return inside & (d - VOXEL_RADIUS_FACTOR * grid.cell < reach + _REACH_SLACK)


def pairwise_sq_dist(p: jax.Array, o: jax.Array) -> jax.Array:
    """Squared distances ||p_i - o_j||^2, (M, N), for points p (M, 3) and o (N, 3), m^2.

    Computed as |p|^2 + |o|^2 - 2 p.o with one (M, 3) x (3, N) product at full float32 precision
    (`Precision.HIGHEST`: no TF32 rounding on GPUs). The float32 cancellation error is ~1e-7 m^2 for
    coordinates within 1.5 m of the base, i.e. under 1e-5 m in distance at 1 cm separation. On CPU
    this is 8x faster than explicit (M, N, 3) differences.
    """
    hi = jax.lax.Precision.HIGHEST
    return (jnp.sum(p * p, axis=-1)[:, None] + jnp.sum(o * o, axis=-1)[None, :]
            - 2.0 * jnp.matmul(p, o.T, precision=hi))


def cbf_barrier(robot: Robot, x: jax.Array, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """Barrier values h for every (waypoint, sphere, voxel), m^2; h >= 0 is safe.

    Args:
        robot: the deployed arm (its FK and sphere radii).
        x: (T, dof) joint path, rad.
        voxels: occupied voxels; padding rows (mask False) get values too (meaningless): mask them.
        g: guidance parameters (uses `eps`).

    Returns:
        (T, S, N) h = ||c_l(x_k) - p_o||^2 - (eps + r_l + r_vox)^2.
    """
    centres = jax.vmap(lambda q: fk_spheres(robot, q))(x)  # (T, S, 3)
    T, S = centres.shape[:2]
    d2 = pairwise_sq_dist(centres.reshape(T * S, 3), voxels.points).reshape(T, S, -1)
    return d2 - _radius_sq(robot, voxels, g)[None, :, None]


def _reach(robot: Robot, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """(S,) reach eps + r_l + r_vox of each sphere, m: h < 0 within it."""
    return g.eps + robot.sphere_radius + voxel_radius(voxels.voxel_size)


def _radius_sq(robot: Robot, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """(S,) (eps + r_l + r_vox)^2, m^2."""
    return _reach(robot, voxels, g) ** 2


def end_clearance(robot: Robot, q_ends: jax.Array, voxels: VoxelSet) -> jax.Array:
    """(E, S) distance from each sphere centre at the configurations q_ends (E, dof) to the nearest valid
    voxel centre, m (+inf for an empty voxel set)."""
    c = jax.vmap(lambda q: fk_spheres(robot, q))(q_ends)  # (E, S, 3)
    E, S = c.shape[:2]
    d2 = jnp.where(voxels.mask[None, :], pairwise_sq_dist(c.reshape(E * S, 3), voxels.points), jnp.inf)
    return jnp.sqrt(jnp.maximum(jnp.min(d2, axis=1), 0.0)).reshape(E, S)


def state_reach(robot: Robot, x: jax.Array, voxels: VoxelSet, g: GuideParams, substeps: int = 1) -> jax.Array:
    """(M, S) reach eps + r_l + r_vox of every densified state and sphere, m, with the end relaxation
    (module docstring) applied when ``g.end_taper > 0``; x (T, dof) has its ends pinned (x[0], x[-1]).

    A constant of the loss (no gradient flows through it)."""
    return _tapered_reach(_reach(robot, voxels, g), lambda: end_clearance(robot, jnp.stack([x[0], x[-1]]), voxels),
                          x.shape[0], substeps, g)


def _tapered_reach(reach: jax.Array, end_distance, T: int, substeps: int, g: GuideParams) -> jax.Array:
    """(M, S) the reach (S,) of every densified state, relaxed near the pinned ends (`state_reach`); `end_distance`
    () -> (2, S) gives each end sphere's distance to the obstacles (called only with ``g.end_taper > 0``)."""
    M = (T - 1) * substeps + 1

    def relaxed() -> jax.Array:
        short = jax.nn.relu(reach[None, :] - end_distance())  # how far inside its reach each end sphere already is
        k = jnp.arange(M, dtype=reach.dtype) / substeps  # position along the path, in waypoints
        taper = jnp.maximum(g.end_taper, 1e-6)
        w_start = jax.nn.relu(1.0 - k / taper)
        w_goal = jax.nn.relu(1.0 - (T - 1 - k) / taper)
        cut = jnp.maximum(w_start[:, None] * short[0][None, :], w_goal[:, None] * short[1][None, :])
        return reach[None, :] - cut

    out = branch(g.end_taper > 0, relaxed, lambda: jnp.broadcast_to(reach, (M, reach.shape[0])), g.switch("taper"))
    return jax.lax.stop_gradient(out)


def max_reach(robot: Robot, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """() the largest eps + r_l + r_vox, m: the smallest valid `reach_grid` margin for this robot."""
    return jnp.max(_reach(robot, voxels, g))


@jax.custom_vjp
def _violation_sum(c_t: jax.Array, c_prev: jax.Array, points: jax.Array, weight: jax.Array, rad2: jax.Array,
                   decay: jax.Array, cand: jax.Array | None = None) -> jax.Array:
    """sum_{i,j : weight_j > 0} weight_j max(0, decay h_t_ij - h_prev_ij)^2, h_ij = d2(c_i, o_j) - rad2_i.

    c_t, c_prev (M, 3) m; points (N, 3) m, finite; weight (N,) (0 for masked voxels); rad2 (M,) m^2;
    decay () = 1 - alpha. The custom VJP differentiates with respect to c_prev only, in closed form:
    with u_ij = weight_j max(0, .), dL/dd2_prev_ij = -2 u_ij and d/dc_i = -4 (c_i sum_j u_ij - sum_j u_ij o_j).
    The forward pass already reduces u to those two row sums (one fused pass over the (M, N) pairs and
    one (M, N) x (N, 4) product), so the backward pass is O(M) and no (M, N) residual is kept. Callers
    stop the gradient of every other argument, so their zero cotangents are exact.

    cand: None, or (M,) bool from `reach_candidates` (a superset of the rows with any h_prev < 0): with
    decay = 0 only those rows are computed, `PRUNE_CHUNK` at a time; the other rows' terms are exactly
    zero, so the result is the same up to float rounding. (With decay > 0 a row far from every voxel
    can violate the decay condition, so the full pass runs.)
    """
    return _violation_fwd(c_t, c_prev, points, weight, rad2, decay, cand)[0]


def _violation_terms(c_t, c_prev, points, weight, rad2, decay, use_t: bool):
    """(loss, sum_j u_ij (M,), sum_j u_ij o_j (M, 3)) in one pass; `use_t` False drops h_t (decay = 0)."""
    r = rad2[:, None] - pairwise_sq_dist(c_prev, points)  # -h_prev
    if use_t:
        r = r + decay * (pairwise_sq_dist(c_t, points) - rad2[:, None])
    # where, not a multiply: padding rows of any content (even NaN) cannot leak in
    v = jnp.where(weight[None, :] > 0, jax.nn.relu(r), 0.0)  # (M, N) m^2
    u = v * weight[None, :]
    hi = jax.lax.Precision.HIGHEST
    su = jnp.matmul(u, jnp.concatenate([points, jnp.ones_like(points[:, :1])], axis=1), precision=hi)  # (M, 4)
    return jnp.sum(v * u), su[:, 3], su[:, :3]


def _violation_terms_pruned(c_prev, points, weight, rad2, cand):
    """`_violation_terms` (decay 0) over the candidate rows only, `PRUNE_CHUNK` rows per pass."""
    M, C = c_prev.shape[0], PRUNE_CHUNK
    count = jnp.sum(cand)
    m_pad = -(-M // C) * C
    idx = jnp.pad(jnp.nonzero(cand, size=M, fill_value=0)[0], (0, m_pad - M))  # candidates first

    def chunk(k, carry):
        loss, s_u, s_uo = carry
        rows = jax.lax.dynamic_slice(idx, (k * C,), (C,))
        ok = k * C + jnp.arange(C) < count
        r2 = jnp.where(ok, rad2[rows], -jnp.inf)  # slots past the candidates: relu(-inf) = 0, no violation
        c = c_prev[rows]
        part, su, suo = _violation_terms(c, c, points, weight, r2, 0.0, use_t=False)
        return loss + part, s_u.at[rows].add(su), s_uo.at[rows].add(suo)

    zero = (jnp.zeros((), c_prev.dtype), jnp.zeros((M,), c_prev.dtype), jnp.zeros((M, 3), c_prev.dtype))
    return jax.lax.fori_loop(0, (count + C - 1) // C, chunk, zero)


def _violation_terms_rows(c_t, c_prev, points, weight, rad2, decay):
    """`_violation_terms` (with h_t) `rows` rows at a time (`lax.map`), so that its (rows, N) temporaries, not
    (M, N), are what a caller's vmap multiplies. Padding rows sit at the origin with rad2 = -1, where
    (1 - alpha) h_t - h_prev = -alpha (1 + d2) <= 0: no violation, no gradient."""
    M, rows = c_prev.shape[0], ROW_CHUNK
    if M <= rows:
        return _violation_terms(c_t, c_prev, points, weight, rad2, decay, use_t=True)
    n = -(-M // rows)
    pad = n * rows - M
    ct = jnp.pad(c_t, ((0, pad), (0, 0))).reshape(n, rows, 3)
    cp = jnp.pad(c_prev, ((0, pad), (0, 0))).reshape(n, rows, 3)
    r2 = jnp.pad(rad2, (0, pad), constant_values=-1.0).reshape(n, rows)
    loss, s_u, s_uo = jax.lax.map(lambda a: _violation_terms(a[0], a[1], points, weight, a[2], decay, use_t=True),
                                  (ct, cp, r2))
    return jnp.sum(loss), s_u.reshape(-1)[:M], s_uo.reshape(-1, 3)[:M]


def _violation_fwd(c_t, c_prev, points, weight, rad2, decay, cand=None):
    # alpha = 1 (the default) makes h_t drop out: the branch skips its (M, N) pass. Each branch holds the
    # whole pass, so it fuses as one (a select instead only if a caller vmaps over guidance settings).
    # XLA sizes the memory of both branches, taken or not: with pruning (many queries at once, where the
    # pruned branch is small) the h_t branch runs `ROW_CHUNK` rows at a time, so that it does not set the size.
    args = (c_t, c_prev, points, weight, rad2, decay)
    if cand is None:
        no_t, with_t = (lambda: _violation_terms(*args, use_t=False)), (lambda: _violation_terms(*args, use_t=True))
    else:
        no_t, with_t = (lambda: _violation_terms_pruned(c_prev, points, weight, rad2, cand)), (lambda: _violation_terms_rows(*args))
    loss, s_u, s_uo = jax.lax.cond(decay == 0, no_t, with_t)
    return loss, (c_prev, s_u, s_uo)


def _violation_bwd(res, ct):
    c_prev, s_u, s_uo = res
    gc = -4.0 * ct * (c_prev * s_u[:, None] - s_uo)
    return None, gc, None, None, None, None, None  # None: a zero cotangent (every other input is a constant)


_violation_sum.defvjp(_violation_fwd, _violation_bwd)


def cbf_loss(robot: Robot, x_t: jax.Array, x_prev: jax.Array, voxels: VoxelSet, g: GuideParams,
             grid: ReachGrid | None = None, substeps: int = 1) -> jax.Array:
    """Discrete-CBF violation L_CBF (module docstring), a scalar in m^4.

    Args:
        robot: the deployed arm.
        x_t: (T, dof) the current trajectory tau_t, rad. Treated as a constant (stop_gradient).
        x_prev: (T, dof) the candidate next trajectory (the sampler's DDPM mean mu_t), rad; the
            gradient flows through its FK (and only there: voxels and parameters are constants too).
        voxels: occupied voxels (masked rows excluded from sum and count).
        g: guidance parameters (uses `eps`, `alpha_cbf`).
        grid: None, or `reach_grid(voxels, margin)` with margin >= `max_reach(robot, voxels, g)`: with
            alpha = 1 only the sphere centres it cannot rule out are paired with the voxels (exact up to
            float rounding; faster where most of the arm is far from the obstacles, as on CPUs).
        substeps: static, states per segment at which the barrier is evaluated (`interpolate_path`; 1 = the
            waypoints only, as in the paper).

    Returns:
        () mean over the (densified) states, spheres and valid voxels of
        max(0, (1 - alpha) h(x_t) - h(x_prev))^2; 0 for an empty voxel set.
    """
    sg = jax.lax.stop_gradient
    fk = jax.vmap(lambda q: fk_spheres(robot, q))
    c_prev = fk(interpolate_path(x_prev, substeps))  # (M, S, 3), M = (T - 1) substeps + 1
    M, S = c_prev.shape[:2]
    decay = sg(1.0 - g.alpha_cbf)
    # h_t enters only for alpha < 1: alpha = 1 (the default) skips FK(x_t) (a cond, not a select, so
    # it is not even run; a CPU CBF gradient of 30 samples went 80 -> 48 ms in an ad-hoc A/B probe, commit 7dd00b1)
    c_t = branch(decay != 0, lambda: fk(interpolate_path(sg(x_t), substeps)), lambda: jnp.zeros_like(c_prev),
                 g.switch("h_t"), mode="cond")
    n_valid = jnp.sum(voxels.mask)
    weight = jnp.where(voxels.mask, 1.0 / (M * S * jnp.maximum(n_valid, 1)), 0.0).astype(c_prev.dtype)
    reach = state_reach(robot, sg(x_prev), voxels, g, substeps).reshape(M * S)
    rad2 = reach * reach
    points = jnp.where(voxels.mask[:, None], sg(voxels.points), 0.0)  # padding may hold anything
    pair_w = sg(g.lambda_self) / (M * S * jnp.maximum(n_valid, 1))  # per pair and waypoint, as a voxel pair
    # the self term is skipped (a cond) when off, so lambda_self = 0 costs nothing and changes nothing
    # the self term at the waypoints (every substeps-th state) only: self pairs are 5-10 cm spheres, which a
    # ~0.1 rad segment does not pass through as it does a 3 cm board, and the (P, S) product per state costs
    self_term = branch(pair_w > 0, lambda: pair_w * _self_violation_sum(robot, c_t[::substeps], c_prev[::substeps], g,
                                                                        decay),
                       lambda: jnp.zeros((), c_prev.dtype), g.switch("self"), mode="cond")
    c_prev = c_prev.reshape(M * S, 3)
    cand = None if grid is None else sg(reach_candidates(sg(grid), sg(c_prev), reach))
    return _violation_sum(c_t.reshape(M * S, 3), c_prev, points, sg(weight), rad2, decay, cand) + self_term


def self_barrier(robot: Robot, centres: jax.Array, g: GuideParams) -> jax.Array:
    """Self-collision barrier values (..., P) for sphere centres (..., S, 3), m^2; h >= 0 is safe:
    ||c_i - c_j||^2 - (eps_self + r_i + r_j)^2 for every pair (i, j) of `Robot.self_pairs`."""
    i, j = robot.self_pairs[:, 0], robot.self_pairs[:, 1]
    # c_i - c_j of all pairs as one product (exact): a gather here instead, whose backward is a
    # scatter-add, doubled the CPU cost of the whole CBF gradient (ad-hoc probe under load, UR5, 30 samples: 60 -> 128 ms)
    sel = jax.lax.stop_gradient(self_pair_selection(robot, centres.dtype))
    d = jnp.einsum("ps,...sk->...pk", sel, centres, precision=jax.lax.Precision.HIGHEST)
    rad = jax.lax.stop_gradient(g.eps_self + robot.sphere_radius[i] + robot.sphere_radius[j])
    return jnp.sum(d * d, axis=-1) - rad * rad


def _self_violation_sum(robot: Robot, c_t: jax.Array, c_prev: jax.Array, g: GuideParams, decay: jax.Array) -> jax.Array:
    """sum over states and self pairs of max(0, decay h^self(c_t) - h^self(c_prev))^2 (c_t a constant)."""
    h_prev = self_barrier(robot, c_prev, g)
    h_t = branch(decay != 0, lambda: decay * jax.lax.stop_gradient(self_barrier(robot, c_t, g)),
                 lambda: jnp.zeros_like(h_prev), g.switch("h_t"))  # alpha = 1: h_t drops out (not computed under a cond)
    r = jax.nn.relu(h_t - h_prev)
    return jnp.sum(r * r)


def cbf_loss_reference(robot: Robot, x_t: jax.Array, x_prev: jax.Array, voxels: VoxelSet,
                       g: GuideParams, substeps: int = 1) -> jax.Array:
    """`cbf_loss` written directly from the definition with plain autodiff (slow; for tests)."""
    fk = jax.vmap(lambda q: fk_spheres(robot, q))
    # relaxed reach per state (end_taper > 0), written out here: w_k * shortfall at each pinned end
    T = x_prev.shape[0]
    k = jnp.arange((T - 1) * substeps + 1) / substeps
    reach = g.eps + robot.sphere_radius + voxel_radius(voxels.voxel_size)
    ends = fk(jnp.stack([x_prev[0], x_prev[-1]]))  # (2, S, 3)
    dist = jnp.linalg.norm(ends[:, :, None, :] - voxels.points, axis=-1)  # (2, S, N)
    d_end = jnp.min(jnp.where(voxels.mask, dist, jnp.inf), axis=-1)
    short = jnp.maximum(reach - d_end, 0.0)
    on = g.end_taper > 0
    w_s = jnp.where(on, jnp.clip(1.0 - k / jnp.where(on, g.end_taper, 1.0), 0.0, None), 0.0)
    w_g = jnp.where(on, jnp.clip(1.0 - (T - 1 - k) / jnp.where(on, g.end_taper, 1.0), 0.0, None), 0.0)
    reach_k = reach[None, :] - jnp.maximum(w_s[:, None] * short[0], w_g[:, None] * short[1])  # (M, S)
    reach_k = jax.lax.stop_gradient(reach_k)

    def barrier(x):
        c = fk(interpolate_path(x, substeps))  # (M, S, 3)
        return jnp.sum((c[:, :, None, :] - voxels.points) ** 2, axis=-1) - reach_k[:, :, None] ** 2

    h_t = jax.lax.stop_gradient(barrier(x_t))
    h_prev = barrier(x_prev)
    viol = jnp.where(voxels.mask[None, None, :], jax.nn.relu((1.0 - g.alpha_cbf) * h_t - h_prev), 0.0)
    count = viol.shape[0] * viol.shape[1] * jnp.maximum(jnp.sum(voxels.mask), 1)
    hs_t = jax.lax.stop_gradient(self_barrier(robot, fk(x_t), g))  # the self term: waypoints only
    hs_prev = self_barrier(robot, fk(x_prev), g)
    viol_self = jax.nn.relu((1.0 - g.alpha_cbf) * hs_t - hs_prev)
    return (jnp.sum(viol * viol) + g.lambda_self * jnp.sum(viol_self * viol_self)) / count


def cbf_grad(robot: Robot, x_t: jax.Array, x_prev: jax.Array, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """Gradient of `cbf_loss` with respect to x_prev, (T, dof) in m^4 / rad (x_t held constant)."""
    return jax.grad(cbf_loss, argnums=2)(robot, x_t, x_prev, voxels, g)


def cbf_step(robot: Robot, x_t: jax.Array, x_prev: jax.Array, voxels: VoxelSet, g: GuideParams) -> jax.Array:
    """One CBF gradient step in joint space: x_prev - lambda_cbf * grad L_CBF, (T, dof) rad.

    The sampler takes the same step in normalised coordinates instead (gradient through
    `unnormalize`); this joint-space form is for tests and analysis.
    """
    return x_prev - g.lambda_cbf * cbf_grad(robot, x_t, x_prev, voxels, g)
