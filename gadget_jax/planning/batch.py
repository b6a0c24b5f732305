"""`plan_batch`: Q queries of different scenes with `plan`'s stages, the diffusion stage of all of them batched
(`sampling.device_batch.device_plan_batch`, the queries sharded over the devices present), then the host stages
for the queries that call left without a certified path.

The queries are grouped by the slot layout of their scene (`batch_capacities`: on an accelerator each Scene in the
smallest of `scene.arrays.COMPACT_CAPACITIES` that holds it; voxel sets by their size), a group's queries in
batched calls of one compiled size (`call_size`: at most `DEVICE_BATCH_CHUNK` a device, a smaller group padded to a
power of two), so that batches of any size share a few compilations. On an
NVIDIA H200 the batched call on 64 validation queries that (16, 16, 16) holds took 1.09 s there against 2.82 s at
`STANDARD_CAPACITY` (30 samples, repair on; 60 and 61 certified), since an accelerator's obstacle pass runs dense
over every slot (results/bench/device_latency/select_compact_nvidia_h200.json, 2026-12-24). On a CPU, whose pass
skips empty slot chunks, the layouts are `DEVICE_CAPACITIES` (one by default).

With ``first_samples`` (or `BATCH_FIRST_SAMPLES`), a group's first call gives every query that many samples, and a
second call the setting's samples and the repair to the queries the first left without a certified path.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.planning import stages
from gadget_jax.planning.plan import WARMUP_VOXELS, GadgetModel, warmup_ends, warmup_obstacles
from gadget_jax.planning.query import prepare_query
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.planning.result import GadgetPlan
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.device_batch import DEVICE_BATCH_CHUNK, device_plan_batch, shard_queries, stack_scenes
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene import arrays
from gadget_jax.scene.primitives import OBSTACLE_TYPES, Box, Cylinder, Scene, Sphere

__all__ = ["plan_batch", "warmup_batch"]

# plan_batch's slot layouts, smallest first; None: per backend (`batch_capacities`)
BATCH_CAPACITIES: tuple[tuple[int, int, int], ...] | None = None
# plan_batch's first call's samples a query (0: one call at the setting's samples). The batch_samples study (docs/
# results.md, "Samples a query in the batched call") found 8 samples serve 91.0 % of the validation queries against
# 95.5 % at 30; whether a first call at 8 raises the batch's rate is for a GPU A/B on the validation sets
# (`bench.plan --split val --plan-batch-first-samples 0 8`) to decide.
BATCH_FIRST_SAMPLES = 0
# threads that prepare the queries on the host before the batched call (checks of the ends, voxels, device scenes;
# 1: one after another). On the 2-core CPU, 32 test queries took 309 ms on one thread and 183 ms on two
# (2026-12-25, with a data build beside them)
PREPARE_THREADS = min(8, os.cpu_count() or 1)
# threads that run the host stages (`stages.conclude`: repair, fallback, shortcut) of the queries the batched call
# left without a certified path, at once against their shared deadline (1: one after another, as before 2026-12-25,
# when a batch's wall was the sum of its slowest queries: three unsolvable ones of 20 s each made a 256-query batch
# take 60 s). The fallback's tries run on the process's `portfolio.FallbackPool`; OMPL in the process takes
# `ompl.OMPL_LOCK`, since its seed is process-global. One pool serves every layout group: a group's host stages start
# as soon as its batched calls return and run while the next group's calls run on the device
HOST_THREADS = min(8, os.cpu_count() or 1)


def batch_capacities() -> tuple[tuple[int, int, int], ...]:
    """The layouts `plan_batch` puts Scenes in: `BATCH_CAPACITIES`, else `scene.arrays.COMPACT_CAPACITIES` on an
    accelerator and `DEVICE_CAPACITIES` on a CPU (module docstring)."""
    if BATCH_CAPACITIES is not None:
        return BATCH_CAPACITIES
    return arrays.DEVICE_CAPACITIES if jax.default_backend() == "cpu" else arrays.COMPACT_CAPACITIES


def _layout(scene) -> tuple:
    """What a batched call compiles for: the shapes of a `DeviceScene`'s arrays."""
    return tuple(tuple(x.shape) for x in jax.tree.leaves(scene))


def _padded_size(n: int, n_dev: int) -> int:
    """`n` queries padded to a power of two, then to a multiple of the devices."""
    size = 1 << max(0, n - 1).bit_length()
    return -(-size // n_dev) * n_dev


def plan_batch(robot: Robot, scenes: Sequence[Scene | VoxelSet], q_start: Sequence, q_goal: Sequence, *,
               model: GadgetModel, cfg: SamplerConfig | None = None, guide: GuideParams | None = None,
               keys: Sequence[jax.Array] | None = None,
               allowed_contacts: Sequence[tuple[tuple[str, str], ...]] | None = None,
               resolution: float = DEFAULT_RESOLUTION, recover: bool = True, time_budget: float = 20.0,
               recovery: RecoveryConfig | None = None, devices: Sequence[jax.Device] | None = None,
               first_samples: int | None = None) -> list[GadgetPlan]:
    """Plan Q queries: what `plan` returns for each, with its diffusion stage batched (module docstring).

    Every query's start and goal are checked on the host first (a failing one gets its status and takes no
    part in the device call); joint goals only (no goal poses). Scenes and voxel sets may mix: each group of one
    slot layout gets its own batched calls (module docstring), and each query's ``sample_s`` is the wall time of
    its group's calls. The device's repair runs only for the queries whose samples all collide (`device_plan_batch`).
    `time_budget` is the whole call's, as for one `plan`: every query's host stages stop at the call's start plus
    it. Those of the queries the device leaves run at once on `HOST_THREADS` threads; beyond that many, a query
    waits for a free thread and has what is left of the budget.

    Args:
        first_samples: samples a query in a first batched call, before the setting's own for the queries it leaves
            without a certified path (`_device_stage`); 0: one call at the setting's samples; None:
            `BATCH_FIRST_SAMPLES`. Each query's ``sample_s`` is then the sum of the calls it waited for.

    Raises:
        ConfigurationError, SceneError: ragged or malformed input (as `plan`).
    """
    t0 = time.perf_counter()
    n = len(scenes)
    keys = [jax.random.key(i) for i in range(n)] if keys is None else list(keys)
    contacts = [()] * n if allowed_contacts is None else list(allowed_contacts)
    if not (n and len(q_start) == n and len(q_goal) == n and len(keys) == n and len(contacts) == n):
        raise ConfigurationError(f"plan_batch: scenes, q_start, q_goal, keys and allowed_contacts need one entry per "
                                 f"query (>= 1), got {n}, {len(q_start)}, {len(q_goal)}, {len(keys)}, {len(contacts)}")
    if not isinstance(model, GadgetModel):
        raise ConfigurationError(f"plan_batch: model must be a GadgetModel, got {type(model).__name__}")
    if first_samples is not None and (not isinstance(first_samples, int) or first_samples < 0):
        raise ConfigurationError(f"plan_batch: first_samples must be an int >= 0 (0: one call), got {first_samples!r}")
    out: list[GadgetPlan | None] = [None] * n
    groups: dict[tuple, list] = {}
    capacities = batch_capacities()

    def prepare(i: int):
        """Query i's host stages before the device: its checks, ends, voxels and device scene (`_prepare`)."""
        return _prepare(robot, model, scenes[i], q_start[i], q_goal[i], keys[i], contacts[i], cfg=cfg, guide=guide,
                        resolution=resolution, recover=recover, time_budget=time_budget, recovery=recovery, t0=t0,
                        capacities=capacities)

    rows = _on_threads(prepare, range(n), PREPARE_THREADS)
    for i, (row, failure) in enumerate(rows):
        if failure is not None:
            out[i] = failure
        else:
            groups.setdefault(_layout(row[-1]), []).append((i, *row))
    first = BATCH_FIRST_SAMPLES if first_samples is None else first_samples
    pool = ThreadPoolExecutor(HOST_THREADS) if HOST_THREADS > 1 else None
    try:
        host: list = []  # the host stages of every group, started as each group's calls return
        for live in groups.values():
            host += _device_stage(robot, model, live, out, devices, first or None, pool)
        for f in host:  # in order: the first failing query's error is raised, as on one thread
            f.result()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
    return out


def _on_threads(fn, items, threads: int) -> list:
    """``[fn(x) for x in items]`` on up to `threads` threads (1: in this one), in order; the first failing item's error is
    raised, as on one thread."""
    items = list(items)
    workers = min(len(items), threads or 1)
    if workers <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(workers) as pool:
        return list(pool.map(fn, items))


def _prepare(robot, model, scene, q_start, q_goal, key, contacts, *, cfg, guide, resolution, recover, time_budget,
             recovery, t0, capacities):
    """One query's host stages before the batched call: (its row for `_device_stage`, None), or (None, the
    `GadgetPlan` of a query whose start or goal fails). Thread-safe: the checker, voxels and device scene are the
    query's own (numba's kernels and numpy release the GIL for most of the ~10 ms this takes)."""
    query = prepare_query(robot, scene, q_start, q_goal, None, model_cfg=model.cfg, cfg=cfg, guide=guide, key=key,
                          allowed_contacts=contacts, resolution=resolution, ik_restarts=8, voxels=None, check="all",
                          recover=recover, time_budget=time_budget, recovery=recovery, t0=t0)
    timings, hc, certify, done, key, qg, failure = stages.begin(query, t0)
    if failure is not None:
        return None, done(*failure, qg)
    voxels = stages.encoder_input(query, model.cfg.encoder.num_points, timings)
    scene = stages.prepare_device_scene(query, voxels, None, capacities)
    return (query, hc, certify, done, key, qg, timings, scene), None


def _device_stage(robot, model, live, out, devices, first_samples: int | None, pool: ThreadPoolExecutor | None) -> list:
    """The batched device calls for the live queries (of one layout), then each one's certified path, or its host
    stages started on `pool` (None: run here, one after another). With `first_samples` below the setting's samples,
    every query first gets that many samples (no repair); only those left without a certified path get a second
    call with the setting's samples (and the repair), from their key folded with 1. Returns the host stages' futures
    (to wait for)."""
    cfg = live[0][1].cfg
    passes = []
    if first_samples is not None and first_samples < cfg.num_samples:
        ones, wall = _batched_calls(robot, model, live, devices, dataclasses.replace(cfg, num_samples=first_samples),
                                    fold=None, repair=False)
        passes.append(wall)
        rest = []
        for row, one in zip(live, ones, strict=True):
            if bool(one.certified):
                _receive(row, one, passes, out)
            else:
                rest.append(row)
        live = rest
        if not live:
            return []
    ones, wall = _batched_calls(robot, model, live, devices, cfg, fold=1 if passes else None, repair=live[0][1].recover)
    passes.append(wall)
    host = []
    for row, one in zip(live, ones, strict=True):
        if bool(one.certified):
            _receive(row, one, passes, out)
        else:
            host.append((row, one))
    return [_submit(pool, _receive, row, one, passes, out) for row, one in host]


def _submit(pool: ThreadPoolExecutor | None, fn, *args) -> Future:
    """`fn(*args)` on `pool`, or here and now (None): its future either way."""
    if pool is not None:
        return pool.submit(fn, *args)
    f: Future = Future()
    try:
        f.set_result(fn(*args))
    except Exception as e:  # re-raised by f.result(), in the caller's order
        f.set_exception(e)
    return f


def _batched_calls(robot, model, live, devices, cfg: SamplerConfig, fold: int | None, repair: bool):
    """`device_plan_batch` for the rows `live` in calls of `call_size` queries (the last padded); returns (each row's
    `DevicePlan` on the host, the calls' wall time)."""
    q0 = live[0][1]
    n_dev = len(jax.devices() if devices is None else devices)
    size = call_size(len(live), n_dev)
    ones, wall, shared = [], 0.0, None
    for lo in range(0, len(live), size):
        part = live[lo:lo + size]
        rows = part + [part[-1]] * (size - len(part))
        keys = jnp.stack([r[5] if fold is None else jax.random.fold_in(r[5], fold) for r in rows])
        batch = (stack_scenes([r[8] for r in rows]), jnp.asarray(np.stack([r[1].q_start for r in rows]), jnp.float32),
                 jnp.asarray(np.stack([r[6] for r in rows]), jnp.float32), keys)
        if shared is None:  # the arrays every call shares go to the devices once
            batch, shared = shard_queries(batch, devices, (model.params, robot, q0.guide, jnp.float32(q0.resolution)))
        else:
            batch = shard_queries(batch, devices)
        params, rob, guide, res = shared
        t = time.perf_counter()
        dp = jax.device_get(device_plan_batch(params, rob, *batch, guide, cfg, res, repair=repair and q0.recover,
                                              shortcut=q0.recover))
        wall += time.perf_counter() - t
        ones += [jax.tree.map(lambda a, k=k: a[k], dp) for k in range(len(part))]
    return ones, wall


def call_size(n: int, n_dev: int) -> int:
    """Queries a batched call: `n` padded to a power of two (`_padded_size`), at most `DEVICE_BATCH_CHUNK` a device.
    The call vmaps that many queries at a time anyway (`device_plan_batch`), so larger batches run as several calls
    of one compiled size: at most five sizes (1, 2, 4, 8, 16 a device) compile for any batch."""
    return min(DEVICE_BATCH_CHUNK * n_dev, _padded_size(n, n_dev))


def _receive(row, one, passes: list[float], out) -> None:
    """A query's share of the batched calls: its certified path, else its host stages (`stages.conclude`)."""
    i, query, hc, certify, done, key, qg, timings, _ = row
    timings["sample_s"] = sum(passes)
    samples = stages.device_samples(one, timings["sample_s"])
    if bool(one.certified):
        out[i] = stages.device_success(samples, one, qg, done)
    else:
        out[i] = stages.conclude(query, hc, samples, qg, key, timings, done, certify)


def warmup_batch(robot: Robot, model: GadgetModel, *, cfg: SamplerConfig | None = None, guide: GuideParams | None = None,
                 recover: bool = True, resolution: float = DEFAULT_RESOLUTION, max_queries: int = DEVICE_BATCH_CHUNK,
                 first_samples: int | None = None, devices: Sequence[jax.Device] | None = None) -> float:
    """Compile what `plan_batch` runs on the device for batches of up to `max_queries` queries of this robot, model
    and setting: every call size they use (`call_size`) in every layout of `batch_capacities`, by planning batches of
    `plan.WARMUP_SCENE` (obstacles out of reach; padded with far boxes for the larger layouts). A batch of more
    queries runs as calls of the largest size, so `max_queries` = `DEVICE_BATCH_CHUNK` covers every batch. With a
    first call of fewer samples (`first_samples`), the second call compiles on the first batch that needs it. The
    host stages compile in `plan.warmup`. Returns the seconds it took.

    Raises:
        ConfigurationError: `max_queries` below 1.
    """
    if not (isinstance(max_queries, int) and max_queries >= 1):
        raise ConfigurationError(f"warmup_batch: max_queries must be an int >= 1, got {max_queries!r}")
    t = time.perf_counter()
    n_dev = len(jax.devices() if devices is None else devices)
    q0, q1 = warmup_ends(robot)
    sizes = sorted({call_size(n, n_dev) for n in range(1, max_queries + 1)})
    for scene in _layout_scenes(batch_capacities()):
        for size in sizes:
            plan_batch(robot, [scene] * size, [q0] * size, [q1] * size, model=model, cfg=cfg, guide=guide,
                       resolution=resolution, recover=recover, time_budget=600.0, devices=devices,
                       first_samples=first_samples)
    return time.perf_counter() - t


def _layout_scenes(capacities: tuple[tuple[int, int, int], ...]) -> list[Scene]:
    """A scene out of every arm's reach in each of `capacities` (`scene.arrays.device_capacity`): the obstacles of
    `WARMUP_SCENE` of the types the layout has slots for, with far boxes, then cylinders, then spheres added one at a
    time until it takes that layout (`COMPACT_CAPACITIES` grow in boxes; `TIGHT_CAPACITIES` also have layouts
    without some types); a layout no such scene takes (one that an earlier layout holds) is left out."""
    x, y, z = WARMUP_VOXELS[1]

    def far(kind: str, n: int):
        at = (x, y + 0.07 * n, z)
        if kind == "box":
            return Box(at, (1.0, 0.0, 0.0, 0.0), (0.03, 0.03, 0.03))
        return Cylinder(at, (1.0, 0.0, 0.0, 0.0), 0.03, 0.03) if kind == "cylinder" else Sphere(at, 0.03)

    scenes = []
    for cap in map(tuple, capacities):
        obstacles = list(warmup_obstacles(cap))
        for kind in ("box", "cylinder", "sphere"):
            k = OBSTACLE_TYPES.index(kind)
            while (arrays.device_capacity(Scene(tuple(obstacles)), capacities) != cap
                   and sum(o.type == kind for o in obstacles) < cap[k]):
                obstacles.append(far(kind, len(obstacles) + 1))
        scene = Scene(tuple(obstacles))
        if arrays.device_capacity(scene, capacities) == cap:
            scenes.append(scene)
    return scenes
