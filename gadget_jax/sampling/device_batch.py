"""`plan`'s diffusion stage for Q queries of different scenes at once (`device_plan_batch`), the queries sharded over
the devices present (`shard_queries`), with the stages of `device_plan` and its results, but not its conditionals:
under vmap a `lax.cond` runs both branches, so a batch in one call would pay the repair and a second certificate
in every query. Instead:

1. one call samples, checks and chooses for every query, shortcuts the chosen sample and certifies it
   (`DEVICE_BATCH_CHUNK` queries vmapped at a time under `lax.map`);
2. the queries with no valid sample (with `repair`) are re-denoised around their colliding stretches, then
   shortcut and certified, `chunk` of them a call (the last one padded);
3. the queries whose shortcut path the certificate refused get the certificate of their sample as it is, `chunk`
   a call.

Between the calls the host reads two (Q,) verdicts. What each query gets equals `device_plan` for its key
(tests/test_device_plan.py), up to float rounding.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from gadget_jax.check.certify import DeviceCertificate
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuideParams, guided_jit
from gadget_jax.sampling.device_plan import DevicePlan, DeviceScene, _certify, _repair, _sample_and_choose, _shortcut
from gadget_jax.sampling.reverse import SamplerConfig, batch_cbf_config, cbf_field_for
from gadget_jax.scene.arrays import STANDARD_CAPACITY

DEVICE_BATCH_CHUNK = 16  # queries vmapped together in `device_plan_batch` (lax.map over chunks bounds the memory)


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


def stack_scenes(scenes: Sequence[DeviceScene]) -> DeviceScene:
    """One `DeviceScene` with a leading query axis from Q of one layout (`device_scene` of Scenes within
    `STANDARD_CAPACITY`, or voxel sets of one size). The voxel sets' distance fields are dropped unless all have
    one shape (the dense pass then checks the batch: the same verdicts).

    Raises:
        ConfigurationError: the scenes' layouts differ (a scene over `STANDARD_CAPACITY`, or Scenes mixed with voxels).
    """
    if len({None if s.field is None else s.field.values.shape for s in scenes}) > 1:
        scenes = [s.replace(field=None) for s in scenes]
    shapes = {tuple((type(x).__name__, getattr(x, "shape", None)) for x in jax.tree.leaves(s)) for s in scenes}
    kinds = {type(s.obstacles).__name__ for s in scenes}
    if len(shapes) != 1 or len(kinds) != 1:
        raise ConfigurationError(f"stack_scenes: the {len(scenes)} scenes have {len(shapes)} array layouts and "
                                 f"{len(kinds)} obstacle kinds; a batch needs one (Scenes within STANDARD_CAPACITY = "
                                 f"{STANDARD_CAPACITY} slots, or voxel sets of one size)")
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *scenes)


def _finish_one(robot: Robot, scene: DeviceScene, x: jax.Array, key: jax.Array, resolution: jax.Array,
                shortcut: bool) -> tuple[jax.Array, DeviceCertificate]:
    """The chosen sample shortcut (`shortcut`) and the certificate of that path."""
    x = _shortcut(robot, scene, x, key, resolution) if shortcut else x
    return x, _certify(robot, scene, x, resolution)


def _first_one(params, robot, scene, q_start, q_goal, key, guide, cfg, resolution, shortcut):
    """One query's samples, their choice, and the chosen one finished (`device_plan`'s keys: sample, repair, finish)."""
    k_s, _, k_c = jax.random.split(key, 3)
    first = _sample_and_choose(params, robot, scene, q_start, q_goal, k_s, guide, cfg, resolution,
                               cbf_field_for(scene.voxels, cfg))
    return (first,) + _finish_one(robot, scene, first.path, k_c, resolution, shortcut)


def _repair_one(params, robot, scene, first, q_start, q_goal, key, guide, cfg, resolution, shortcut):
    """One query's repaired samples (`device_plan`'s repair, same key), their choice, the chosen one finished."""
    _, k_r, k_c = jax.random.split(key, 3)
    res = _repair(params, robot, scene, first, q_start, q_goal, k_r, guide, cfg, resolution,
                  cbf_field_for(scene.voxels, cfg))
    return (res,) + _finish_one(robot, scene, res.path, k_c, resolution, shortcut)


@guided_jit(static_argnames=("cfg", "shortcut", "chunk"))
def _first_batch(params, robot, scenes, q_start, q_goal, keys, guide, cfg, resolution, shortcut, chunk):
    cfg = batch_cbf_config(cfg, chunk)
    one = lambda a: _first_one(params, robot, a[0], a[1], a[2], a[3], guide, cfg, resolution, shortcut)  # noqa: E731
    return jax.lax.map(one, (scenes, q_start, q_goal, keys), batch_size=min(chunk, q_start.shape[0]))


@guided_jit(static_argnames=("cfg", "shortcut"))
def _repair_chunk(params, robot, scenes, first, q_start, q_goal, keys, guide, cfg, resolution, shortcut):
    cfg = batch_cbf_config(cfg, q_start.shape[0])
    return jax.vmap(lambda s, f, a, b, k: _repair_one(params, robot, s, f, a, b, k, guide, cfg, resolution, shortcut))(
        scenes, first, q_start, q_goal, keys)


@jax.jit
def _certify_chunk(robot, scenes, paths, resolution):
    return jax.vmap(lambda s, x: _certify(robot, s, x, resolution))(scenes, paths)


def _in_chunks(fn: Callable, idx: np.ndarray, args, chunk: int):
    """fn over the rows `idx` of the pytree `args`, `chunk` rows a call (the last call padded with its last row), so
    that one compilation serves any count; the outputs of the rows of `idx`, stacked."""
    pad = np.concatenate([idx, np.full((-len(idx)) % chunk, idx[-1])])
    outs = [fn(jax.tree.map(lambda a, r=pad[k:k + chunk]: a[r], args)) for k in range(0, len(pad), chunk)]
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[: len(idx)], *outs)


def _put(tree, idx: np.ndarray, rows):
    """`tree` with its rows `idx` replaced by `rows` (pytrees of one structure)."""
    return jax.tree.map(lambda a, b: a.at[idx].set(b), tree, rows)


def device_plan_batch(params, robot: Robot, scenes: DeviceScene, q_start: jax.Array, q_goal: jax.Array, keys: jax.Array,
                      guide: GuideParams, cfg: SamplerConfig, resolution: jax.Array, repair: bool = True,
                      shortcut: bool = True, chunk: int = DEVICE_BATCH_CHUNK) -> DevicePlan:
    """`device_plan` for Q queries (every argument but params, robot, guide, cfg, resolution with a leading query
    axis; one `STANDARD_CAPACITY` layout) in the calls of the module docstring; inputs placed with `shard_queries`
    keep their sharding in the first call.

    Returns:
        `DevicePlan` with a leading query axis, device arrays: each query's as `device_plan` gives it for its key.
    """
    first, xs, cs = _first_batch(params, robot, scenes, q_start, q_goal, keys, guide, cfg, resolution, shortcut, chunk)
    res = first
    repaired = np.zeros(q_start.shape[0], bool)
    if repair:
        idx = np.flatnonzero(np.asarray(first.best) < 0)
        if idx.size:
            rows = _in_chunks(lambda a: _repair_chunk(params, robot, *a, guide, cfg, resolution, shortcut), idx,
                              (scenes, first, q_start, q_goal, keys), chunk)
            res, xs, cs = _put(res, idx, rows[0]), _put(xs, idx, rows[1]), _put(cs, idx, rows[2])
            repaired[idx] = True
    ok = np.asarray(res.best) >= 0
    cert = cs
    idx = np.flatnonzero(ok & ~np.asarray(cs.certified)) if shortcut else np.zeros(0, int)
    if idx.size:  # the shortcut path was refused: the sample as it is (as `device_plan`)
        cert = _put(cs, idx, _in_chunks(lambda a: _certify_chunk(robot, a[0], a[1], resolution), idx,
                                        (scenes, res.path), chunk))
    short = jnp.asarray(ok) & cs.certified if shortcut else jnp.zeros(ok.shape, bool)
    path = jnp.where(short[:, None, None], xs, res.path)
    okj = jnp.asarray(ok)
    neg = jnp.float32(-jnp.inf)
    return DevicePlan(path=path, sample=res.best, repaired=jnp.asarray(repaired), certified=okj & cert.certified,
                      clearance=jnp.where(okj, cert.clearance, neg), scene_clearance=jnp.where(okj, cert.scene_clearance, neg),
                      shortcut=short, samples=res, state_clearance=jnp.where(okj, cert.state_clearance, neg))
