"""`plan`'s diffusion stage in one jitted call (for accelerators): sample, check every sample, choose, repair,
shortcut and certify, with no host round trip in between, for one query (`device_plan`; Q queries at once:
`sampling.device_batch`).

A scene is prepared once (`device_scene`: its voxels for the encoder and the CBF, its padded arrays or voxel
cubes for the checks, its allow mask and the robot's rate bounds, moved to the device in one transfer), so
repeated queries in one scene cost only the call. Every ordinary scene pads to `STANDARD_CAPACITY`, so one
compilation serves them all. The first stage equals `sample_paths(..., check="all")` for the same key
(tests/test_device_plan.py); the paths' ends are the exact inputs, as there.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from gadget_jax.check.certify import DeviceCertificate, Levers, certify_device, robot_levers
from gadget_jax.check.device import AllowMask, CheckResult, allow_mask
from gadget_jax.check.field import VoxelField, voxel_field
from gadget_jax.check.samples import check_samples_packed
from gadget_jax.check.voxels import voxel_allow
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuidedJit, GuideParams
from gadget_jax.sampling.reverse import SamplerConfig, cbf_field_for, denoise
from gadget_jax.sampling.smooth import no_contacts, shortcut_device
from gadget_jax.scene.arrays import SceneArrays, scene_arrays
from gadget_jax.scene.primitives import Scene


@struct.dataclass
class SampleChoice:
    """The samples of one query, their verdicts and the choice among them (a leading query axis for a batch).

    Attributes:
        path: (T, dof) rad, the shortest valid sample (sample 0 when none is valid: see `best`).
        best: () int32, index of `path` among the samples, -1 when no sample is valid.
        paths: (B, T, dof) rad, every sample, ends exact.
        valid: (B,) bool, within limits and collision-free at every checked state.
        clearance: (B,) m, smallest signed distance to the obstacles over each sample's checked states.
        path_length: (B,) rad.
        collision_intensity: (B,) share of each sample's waypoints in collision.
    """

    path: jax.Array
    best: jax.Array
    paths: jax.Array
    valid: jax.Array
    clearance: jax.Array
    path_length: jax.Array
    collision_intensity: jax.Array
    segment_collision: jax.Array | None = None  # (B, T - 1) bool (the device plan's repair reads it)
    min_distance: jax.Array | None = None  # (B,) m, over the obstacles and the self pairs (the device plan's)
    within_limits: jax.Array | None = None  # (B,) bool (the device plan's)


def _exact_ends(paths: jax.Array, q_start: jax.Array, q_goal: jax.Array) -> jax.Array:
    """The samples with their ends the exact inputs, as `sample_paths` writes them."""
    return paths.at[:, 0].set(q_start).at[:, -1].set(q_goal)


def _choose(paths: jax.Array, chk: CheckResult) -> SampleChoice:
    """The samples, their verdicts and the shortest valid one (sample 0 and best = -1 when none is valid)."""
    length = jnp.sum(jnp.linalg.norm(jnp.diff(paths, axis=1), axis=-1), axis=1)
    k = jnp.argmin(jnp.where(chk.valid, length, jnp.inf)).astype(jnp.int32)
    best = jnp.where(jnp.any(chk.valid), k, -1)
    return SampleChoice(path=paths[jnp.maximum(best, 0)], best=best, paths=paths, valid=chk.valid,
                        clearance=chk.min_scene_distance, path_length=length,
                        collision_intensity=jnp.mean(chk.waypoint_collision.astype(jnp.float32), axis=1),
                        segment_collision=chk.segment_collision, min_distance=chk.min_distance,
                        within_limits=chk.within_limits)


# ---------------------------------------------------------------------------------------------
# plan's diffusion stage in one call: sample, check, choose, repair, shortcut, certify

@dataclasses.dataclass(frozen=True)
class StageChunks:
    """How many states (the shortcut: chords) one loop iteration of the device call's stages evaluates: the sample
    check (`check.samples.check_samples_packed`), the certificate (`check.certify.certify_device`) and the shortcut
    (`sampling.smooth.shortcut_device`). None: the module's constant (`DEVICE_CHECK_CHUNK`, `CERT_CHUNK`,
    `SHORTCUT_CHUNK`), sized for the batched call, which vmaps 16 queries. The same states and verdicts at any chunk
    (tests/test_device_plan.py); fewer, larger iterations launch fewer kernels."""

    check: int | None = None
    certify: int | None = None
    shortcut: int | None = None


STANDARD_CHUNKS = StageChunks()
# each stage of one query in 1-6 iterations (the check's 32,640 states in 2, the certificate's first 16,384 in 4, the
# shortcut's 24 chords in 1): the single-query call's on accelerators, where they take 3.4 ms off its 27.8 ms on an
# H200 (docs/results.md, "Loop chunks of the device call"); too large for the batched call's vmap over 16 queries
# (~3 GB)
WIDE_CHUNKS = StageChunks(check=16384, certify=4096, shortcut=24)
# the chunks of `plan`'s single-query device call (`planning.stages.launch_on_device`), read at each call; None: by
# backend (`single_query_chunks`)
SINGLE_QUERY_CHUNKS: StageChunks | None = None


def single_query_chunks() -> StageChunks:
    """The loop chunks of `plan`'s single-query device call: `SINGLE_QUERY_CHUNKS` where set, else `WIDE_CHUNKS` on
    an accelerator and `STANDARD_CHUNKS` on a CPU (where the wide ones were not measured faster)."""
    if SINGLE_QUERY_CHUNKS is not None:
        return SINGLE_QUERY_CHUNKS
    return STANDARD_CHUNKS if jax.default_backend() == "cpu" else WIDE_CHUNKS

REPAIR_SAMPLES = 8  # colliding samples re-denoised around their colliding stretches when no sample is valid
REPAIR_DILATE = 3  # waypoints freed on each side of a colliding segment


@struct.dataclass
class DeviceScene:
    """A scene prepared once for device queries: what the encoder and the CBF see (`voxels`), what the
    checks and the certificate see (`obstacles`: `SceneArrays` without their static ids, or the voxel
    cubes), the allow mask (for voxels the (S,) spheres that may touch the target voxels, `voxel_allow`, or
    None), the robot's rate bounds (`Levers`) and, for voxel cubes on one
    lattice, their distance field (`check.field.voxel_field`: the sample check runs the exact pass only for
    the spheres that can decide a state; None otherwise)."""

    voxels: VoxelSet
    obstacles: SceneArrays | VoxelSet
    allow: AllowMask | jax.Array | None
    levers: Levers
    field: VoxelField | None = None


def device_scene(robot: Robot, obstacles: Scene | VoxelSet, voxels: VoxelSet,
                 allowed_contacts: tuple[tuple[str, str], ...] = (),
                 capacity: tuple[int, int, int] | None = None) -> DeviceScene:
    """A `DeviceScene` of a `Scene` (exact primitives in `capacity` slots; None: `STANDARD_CAPACITY`, or a larger
    power of two) or of a `VoxelSet` (its cubes), built on the host and moved to the device in one transfer."""
    if isinstance(obstacles, VoxelSet):
        allowed = voxel_allow(robot, obstacles, allowed_contacts)  # None, or the (S,) spheres the target may touch
        field = voxel_field(obstacles)
        voxels, obstacles, field, allowed = jax.device_put((voxels, obstacles, field, allowed))
        return DeviceScene(voxels=voxels, obstacles=obstacles, allow=allowed, levers=_levers(robot), field=field)
    arrays = scene_arrays(obstacles, capacity, host=True)
    allow = allow_mask(robot, obstacles, arrays, allowed_contacts, host=True)
    arrays = arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=())
    voxels, arrays, allow = jax.device_put((voxels, arrays, allow))
    return DeviceScene(voxels=voxels, obstacles=arrays, allow=allow, levers=_levers(robot))


_LEVERS: dict[tuple, Levers] = {}


def _levers(robot: Robot) -> Levers:
    """`robot_levers`, computed once per arm (its MJCF and sphere radii)."""
    k = (robot.xml_path, np.asarray(robot.sphere_radius).tobytes())
    if k not in _LEVERS:
        _LEVERS[k] = robot_levers(robot)
    return _LEVERS[k]


@struct.dataclass
class DevicePlan:
    """What `device_plan` returns for one query.

    Attributes:
        path: (T, dof) rad, the chosen path (shortcut where that stayed certified); meaningful when `sample` >= 0.
        sample: () int32, the sample it came from (-1: no sample valid, also after the repair).
        repaired: () bool, the samples are the repair's (`repair` on, and every first sample collided).
        certified: () bool, `path` is certified free in continuous time (`check.certify.certify_device`).
        clearance, scene_clearance: () m, its certified clearance (all pairs, obstacles only).
        state_clearance: () m, its smallest obstacle distance at its checked states (`GadgetPlan.clearance`).
        shortcut: () bool, `path` is the shortcut one.
        samples: the `SampleChoice` of the samples the choice was made from.
    """

    path: jax.Array
    sample: jax.Array
    repaired: jax.Array
    certified: jax.Array
    clearance: jax.Array
    scene_clearance: jax.Array
    shortcut: jax.Array
    samples: SampleChoice
    state_clearance: jax.Array


def _check_and_choose(robot: Robot, scene: DeviceScene, paths: jax.Array, resolution: jax.Array,
                      chunks: StageChunks = STANDARD_CHUNKS) -> SampleChoice:
    chk = check_samples_packed(robot, scene.obstacles, scene.allow, paths, resolution,
                               voxel_check=isinstance(scene.obstacles, VoxelSet), field=scene.field, chunk=chunks.check)
    return _choose(paths, chk)


def repair_mask(segment_collision: jax.Array, dilate: int = REPAIR_DILATE) -> jax.Array:
    """(B, T - 1) colliding segments -> (B, T) waypoints to hold: those farther than `dilate` waypoints from
    every colliding segment, and always the two ends."""
    B, S = segment_collision.shape
    T = S + 1
    hit = jnp.zeros((B, T), bool).at[:, :-1].set(segment_collision) | jnp.zeros((B, T), bool).at[:, 1:].set(
        segment_collision)
    free = hit
    for s in range(1, dilate + 1):
        free = free | jnp.roll(hit, s, axis=1).at[:, :s].set(False) | jnp.roll(hit, -s, axis=1).at[:, T - s:].set(False)
    return (~free).at[:, 0].set(True).at[:, -1].set(True)


def _repair(params, robot: Robot, scene: DeviceScene, first: SampleChoice, q_start, q_goal, key, guide, cfg,
            resolution, field, chunks: StageChunks = STANDARD_CHUNKS) -> SampleChoice:
    """Re-denoise the colliding stretches of the `REPAIR_SAMPLES` least colliding samples, their other
    waypoints held (`denoise(..., held=, hold=)`), as many copies as the sampler has samples."""
    order = jnp.argsort(first.collision_intensity + 1e3 * ~jnp.isfinite(first.clearance))
    B = cfg.num_samples
    pick = order[jnp.arange(B) % min(REPAIR_SAMPLES, B)]
    held = first.paths[pick]
    hold = repair_mask(first.segment_collision[pick])
    paths = denoise(params, robot, scene.voxels, q_start, q_goal, key, guide, cfg, held=held, hold=hold, field=field)
    return _check_and_choose(robot, scene, paths, resolution, chunks)


def _sample_and_choose(params, robot: Robot, scene: DeviceScene, q_start, q_goal, key, guide, cfg, resolution,
                       field, chunks: StageChunks = STANDARD_CHUNKS) -> SampleChoice:
    """The first stage: the samples (ends exact), each checked, and the choice among them."""
    paths = denoise(params, robot, scene.voxels, q_start, q_goal, key, guide, cfg, field=field)
    return _check_and_choose(robot, scene, _exact_ends(paths, q_start, q_goal), resolution, chunks)


def _shortcut(robot: Robot, scene: DeviceScene, x: jax.Array, key, resolution,
              chunks: StageChunks = STANDARD_CHUNKS) -> jax.Array:
    """`shortcut_device` of a (T, dof) path in the prepared scene (no allowed contacts: a shortcut never cuts through
    a grasped object)."""
    return shortcut_device(robot, scene.obstacles, no_contacts(scene.allow), x, key, resolution, field=scene.field,
                           chunk=chunks.shortcut)


def _certify(robot: Robot, scene: DeviceScene, x: jax.Array, resolution,
             chunks: StageChunks = STANDARD_CHUNKS) -> DeviceCertificate:
    """`certify_device` of a (T, dof) path in the prepared scene."""
    return certify_device(robot, scene.obstacles, scene.allow, scene.levers, x, resolution, scene.field,
                          chunks.certify)


def _finish(robot: Robot, scene: DeviceScene, res: SampleChoice, key, resolution, chunks: StageChunks = STANDARD_CHUNKS):
    """Shortcut the chosen sample and certify it; the sample as it is when the shortcut one is not certified."""
    x = res.path
    xs = _shortcut(robot, scene, x, key, resolution, chunks)
    cs = _certify(robot, scene, xs, resolution, chunks)
    c0 = jax.lax.cond(cs.certified, lambda: cs, lambda: _certify(robot, scene, x, resolution, chunks))
    return jnp.where(cs.certified, xs, x), cs.certified, c0


def plan_scene_on_device(params, robot: Robot, scene: DeviceScene, q_start: jax.Array, q_goal: jax.Array,
                         key: jax.Array, guide: GuideParams, cfg: SamplerConfig, resolution: jax.Array,
                         repair: bool = True, shortcut: bool = True,
                         chunks: StageChunks = STANDARD_CHUNKS) -> DevicePlan:
    """The diffusion stage of `plan` for one query, traced (`device_plan` is its jitted form): sample; check
    every sample at `resolution`; when none is valid (and `repair`), re-denoise the colliding stretches of
    the least colliding ones with their free waypoints held, and check those; shortcut (`shortcut`) the
    shortest valid sample and certify it (the sample as it is where the shortcut path is not certified). The
    stages walk their states `chunks` at a time (static, `StageChunks`)."""
    k_s, k_r, k_c = jax.random.split(key, 3)
    field = cbf_field_for(scene.voxels, cfg)  # once for the samples and the repair (under vmap both run)
    first = _sample_and_choose(params, robot, scene, q_start, q_goal, k_s, guide, cfg, resolution, field, chunks)
    if repair:
        res = jax.lax.cond(first.best >= 0, lambda: first,
                           lambda: _repair(params, robot, scene, first, q_start, q_goal, k_r, guide, cfg, resolution,
                                           field, chunks))
    else:
        res = first
    none = DeviceCertificate(certified=jnp.bool_(False), clearance=jnp.float32(-jnp.inf),
                             scene_clearance=jnp.float32(-jnp.inf), num_failing=jnp.int32(0),
                             state_clearance=jnp.float32(-jnp.inf))
    if shortcut:
        chosen = lambda: _finish(robot, scene, res, k_c, resolution, chunks)  # noqa: E731
    else:
        chosen = lambda: (res.path, jnp.bool_(False), _certify(robot, scene, res.path, resolution, chunks))  # noqa: E731
    path, short, cert = jax.lax.cond(res.best >= 0, chosen, lambda: (res.path, jnp.bool_(False), none))
    repaired = (first.best < 0) if repair else jnp.bool_(False)
    return DevicePlan(path=path, sample=res.best, repaired=repaired, certified=cert.certified,
                      clearance=cert.clearance, scene_clearance=cert.scene_clearance, shortcut=short, samples=res,
                      state_clearance=cert.state_clearance)


device_plan = GuidedJit(plan_scene_on_device, static_argnames=("cfg", "repair", "shortcut", "chunks"))
