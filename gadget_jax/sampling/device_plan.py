"""One call from query to verified path: sampling, the 0.01 rad check of every sample and the choice of
the best sample in one jitted function, with no host round trip between them (for accelerators), for one
query or for Q queries at once, the queries sharded over the devices present.

`sample_paths` crosses the host three times per query (after sampling, between the waypoint and the
segment pass of the check, and to pick the best). Here the reverse process (`sampler.denoise`), the dense
check (`verify._check_samples_device`: the waypoints and every `segment_states` state in a fixed budget of
(T - 1)(MAX_SUBSTEPS - 1) slots per path) and the arg-min over the valid samples' lengths are traced into one
program. The verdicts and distances equal `sample_paths(..., check="all")` for the same key (tested); the
paths' ends are the exact inputs, as there.

Scenes go in as `SceneArrays` with their `AllowMask` (`fused_inputs`); a batch of queries needs one capacity
for all of its scenes (`fused_inputs(..., capacity=...)`, e.g. `batch_capacity`).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gadget_jax.check.device import DEFAULT_RESOLUTION, AllowMask, allow_mask
from gadget_jax.check.samples import _check_samples_device
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import SamplerConfig, batch_cbf_config, denoise, resolve_guide, validate_query
from gadget_jax.scene.arrays import SceneArrays, default_capacity, scene_arrays
from gadget_jax.scene.primitives import Scene


@struct.dataclass
class FusedResult:
    """What the fused call returns for one query (a leading query axis for a batch).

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


def fused_inputs(robot: Robot, scene: Scene, allowed_contacts: tuple[tuple[str, str], ...] = (),
                 capacity: tuple[int, int, int] | None = None) -> tuple[SceneArrays, AllowMask]:
    """A scene's padded arrays (static slot ids dropped: one compilation per capacity) and allow mask."""
    arrays = scene_arrays(scene, capacity)
    allow = allow_mask(robot, scene, arrays, allowed_contacts)
    return arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=()), allow


def batch_capacity(scenes: Sequence[Scene]) -> tuple[int, int, int]:
    """One (spheres, boxes, cylinders) capacity that holds every scene of a batch (each type's largest bucket)."""
    caps = [default_capacity(s) for s in scenes]
    return tuple(max(c[k] for c in caps) for k in range(3))


def plan_on_device(params, robot: Robot, voxels: VoxelSet, arrays: SceneArrays, allow: AllowMask, q_start: jax.Array,
                   q_goal: jax.Array, key: jax.Array, guide: GuideParams, cfg: SamplerConfig,
                   resolution: jax.Array) -> FusedResult:
    """Sample, check and choose for one query (traced; `fused_plan` is its jitted form).

    Args:
        params, robot, voxels, q_start, q_goal, key, guide, cfg: as `sampler.denoise`.
        arrays, allow: the scene (`fused_inputs`).
        resolution: () rad, max joint step between checked states.
    """
    paths = denoise(params, robot, voxels, q_start, q_goal, key, guide, cfg)
    paths = paths.at[:, 0].set(q_start).at[:, -1].set(q_goal)  # exact ends, as sample_paths writes them
    chk = _check_samples_device(robot, arrays, allow, paths, resolution, voxel_check=False)
    length = jnp.sum(jnp.linalg.norm(jnp.diff(paths, axis=1), axis=-1), axis=1)
    score = jnp.where(chk.valid, length, jnp.inf)
    k = jnp.argmin(score).astype(jnp.int32)
    best = jnp.where(jnp.any(chk.valid), k, -1)
    return FusedResult(path=paths[jnp.maximum(best, 0)], best=best, paths=paths, valid=chk.valid,
                       clearance=chk.min_scene_distance, path_length=length,
                       collision_intensity=jnp.mean(chk.waypoint_collision.astype(jnp.float32), axis=1))


fused_plan = jax.jit(plan_on_device, static_argnames=("cfg",))


@functools.partial(jax.jit, static_argnames=("cfg",))
def fused_plan_batch(params, robot: Robot, voxels: VoxelSet, arrays: SceneArrays, allow: AllowMask, q_start: jax.Array,
                     q_goal: jax.Array, keys: jax.Array, guide: GuideParams, cfg: SamplerConfig,
                     resolution: jax.Array) -> FusedResult:
    """`plan_on_device` for Q queries (vmap; every argument but params, robot, guide, cfg, resolution has a
    leading query axis). Jitted: inputs placed with a query-axis sharding (`shard_queries`) keep it, so the
    queries run spread over the devices."""
    cfg = batch_cbf_config(cfg, q_start.shape[0])  # bounded CBF memory for many queries
    one = lambda v, a, m, qs, qg, k: plan_on_device(params, robot, v, a, m, qs, qg, k, guide, cfg, resolution)  # noqa: E731
    return jax.vmap(one)(voxels, arrays, allow, q_start, q_goal, keys)


def shard_queries(tree, devices: Sequence[jax.Device] | None = None, replicated=None):
    """Place a pytree whose leaves have a leading query axis Q across `devices` (default: all), Q split evenly,
    and `replicated` (e.g. params, robot, guide) on every one of them.

    Returns:
        The placed `tree`, or (tree, replicated) when `replicated` is given.

    Raises:
        ConfigurationError: Q is not a multiple of the number of devices (pad the batch first).
    """
    devs = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.asarray(devs), ("q",))
    q = {int(x.shape[0]) for x in jax.tree.leaves(tree)}
    if len(q) != 1 or next(iter(q)) % len(devs):
        raise ConfigurationError(f"shard_queries: every leaf needs one leading query axis that divides over "
                                 f"{len(devs)} devices, got sizes {sorted(q)}")
    placed = jax.device_put(tree, NamedSharding(mesh, PartitionSpec("q")))
    if replicated is None:
        return placed
    return placed, jax.device_put(replicated, NamedSharding(mesh, PartitionSpec()))


def plan_many(params, robot: Robot, scenes: Sequence[Scene], voxels: Sequence[VoxelSet], q_start, q_goal,
              keys: Sequence[jax.Array], cfg: SamplerConfig, guide: GuideParams | None = None, *,
              allowed_contacts: Sequence[tuple[tuple[str, str], ...]] | None = None,
              resolution: float = DEFAULT_RESOLUTION, devices: Sequence[jax.Device] | None = None) -> FusedResult:
    """Plan Q queries in one fused call, sharded over `devices` (default: all present).

    The batch is padded to a multiple of the device count with copies of its last query (their results
    are dropped). Returns a `FusedResult` with a leading axis of Q (numpy arrays).

    Raises:
        ConfigurationError: ragged inputs, or a bad start or goal (`sampler.validate_query`).
    """
    n = len(scenes)
    contacts = [()] * n if allowed_contacts is None else list(allowed_contacts)
    if not (n and len(voxels) == n and len(q_start) == n and len(q_goal) == n and len(keys) == n and len(contacts) == n):
        raise ConfigurationError(f"plan_many: scenes, voxels, q_start, q_goal, keys and allowed_contacts must have one "
                                 f"entry per query (>= 1), got {n}, {len(voxels)}, {len(q_start)}, {len(q_goal)}, "
                                 f"{len(keys)}, {len(contacts)}")
    guide = resolve_guide(guide, cfg)
    ends = [validate_query(robot, v, a, b, cfg) for v, a, b in zip(voxels, q_start, q_goal)]
    cap = batch_capacity(scenes)
    inputs = [fused_inputs(robot, s, c, cap) for s, c in zip(scenes, contacts)]
    num_dev = len(jax.devices() if devices is None else devices)
    pad = (-n) % num_dev
    idx = list(range(n)) + [n - 1] * pad
    stack = lambda xs: jax.tree.map(lambda *leaves: jnp.stack(leaves), *xs)  # noqa: E731
    batch = (stack([voxels[i] for i in idx]), stack([inputs[i][0] for i in idx]), stack([inputs[i][1] for i in idx]),
             jnp.stack([jnp.asarray(ends[i][0]) for i in idx]), jnp.stack([jnp.asarray(ends[i][1]) for i in idx]),
             jnp.stack([keys[i] for i in idx]))
    batch, (params, robot, guide, res) = shard_queries(batch, devices, (params, robot, guide, jnp.float32(resolution)))
    out = fused_plan_batch(params, robot, *batch, guide, cfg, res)
    return jax.tree.map(lambda x: np.asarray(x)[:n], out)
