"""The stages of `plan`, each a function of the validated `Query`:

``ends`` (start and goal validity, IK for a goal pose) -> ``encoder_input`` (voxels) -> ``sample`` (diffusion,
with the check of every sample) or ``launch_on_device`` / ``receive_from_device`` (the whole diffusion stage in one device
call; with a joint goal `plan` launches it before ``ends`` and checks the ends while the device runs) ->
``conclude``: ``finish_diffusion`` (the valid samples, shortest first: shortcut and the continuous-time
certificate) -> ``recover`` (repair the best samples, then RRTConnect, within the time budget). Each stage adds
its wall time to the query's ``timings``. The host stages check with one `HostChecker` of the query's obstacles:
the exact primitives of a `Scene`, or the voxel cubes of a `VoxelSet` (sensed geometry), so recovery runs on both.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.host import HostChecker
from gadget_jax.check.reference import explain_collision
from gadget_jax.check.voxels import explain_voxel_collision, voxel_allow
from gadget_jax.perception.voxels import VoxelSet, scene_voxels
from gadget_jax.planning import recovery as recovery_stages
from gadget_jax.planning import retreat
from gadget_jax.planning.portfolio import pool_for
from gadget_jax.planning.query import Query, solve_goal_pose, state_checker
from gadget_jax.planning.result import GadgetPlan, PlanStatus, outcome
from gadget_jax.sampling import device_plan as device_plan_module
from gadget_jax.sampling.device_plan import DevicePlan, DeviceScene, device_plan, device_scene
from gadget_jax.sampling.reverse import SampleResult, Timings, sample_paths
from gadget_jax.scene.arrays import device_capacity

Outcome = Callable[..., GadgetPlan]  # `result.outcome` with the query's clock, timings, checker and start bound


def new_timings(recover: bool) -> dict[str, float]:
    """The stage timings of a query, s, all 0 until the stage runs."""
    timings = {"ends_s": 0.0, "ik_s": 0.0, "voxelize_s": 0.0, "sample_s": 0.0, "check_s": 0.0}
    if recover:
        timings |= {"repair_s": 0.0, "fallback_s": 0.0, "shortcut_s": 0.0}
    return timings


def begin(query: Query, t0: float) -> tuple[dict[str, float], HostChecker, Callable, Outcome, jax.Array,
                                             np.ndarray | None, tuple[PlanStatus, str] | None]:
    """The start every query shares: its timings, the ends' checker (`state_checker`: a `HostChecker` of the
    Scene or of the voxel cubes), its certifier `hc.certify`, `done` (`result.outcome` bound to the query; `t0` is the call's start) and `ends`.

    Returns:
        (timings, hc, certify, done, the key left for sampling, the joint goal or None, None or the failure).
    """
    timings = new_timings(query.recover)
    t = time.perf_counter()
    is_valid, hc = state_checker(query.robot, query.obstacles, query.allowed_contacts, query.resolution)
    certify = hc.certify  # path -> its continuous-time Certificate (check.certify), cached in hc
    done = functools.partial(outcome, t0, timings, hc, query.q_start, certify)
    key, qg, failure = ends(query, is_valid, timings, t)
    return timings, hc, certify, done, key, qg, failure


def rng_for(key: jax.Array) -> np.random.Generator:
    """A numpy generator for the host-side stages, derived from the query's key."""
    return np.random.default_rng(recovery_stages.seed_from(np.asarray(jax.random.key_data(key))))


def ends(query: Query, is_valid, timings: dict[str, float], t_checker: float
         ) -> tuple[jax.Array, np.ndarray | None, tuple[PlanStatus, str] | None]:
    """Check the start and a joint goal, or solve a goal pose by IK (seeded by the start, q_home, then random).

    Args:
        t_checker: when the building of the ends' checker began (its time counts as ``ends_s``).

    Returns:
        (the key left for sampling, the joint goal or None, None or the failing status and its message).
    """
    qs, qg, key = query.q_start, query.q_goal, query.key
    start_ok, goal_ok = is_valid(qs), qg is None or is_valid(qg)
    timings["ends_s"] = time.perf_counter() - t_checker
    if not start_ok:
        return key, qg, (PlanStatus.START_IN_COLLISION, "the start configuration is in collision" + _where(query, qs))
    if query.pose is not None:
        t = time.perf_counter()
        key, ik_key = jax.random.split(key)
        rng = np.random.default_rng(np.asarray(jax.random.key_data(ik_key)).astype(np.uint32))
        qg = solve_goal_pose(query.robot, query.pose[0], query.pose[1], is_valid, [qs, np.asarray(query.robot.q_home)],
                             rng, query.ik_restarts)
        timings["ik_s"] = time.perf_counter() - t
        if qg is None:
            return key, None, (PlanStatus.GOAL_UNREACHABLE, f"no collision-free IK solution for the goal pose in "
                                                            f"{query.ik_restarts} attempts")
    elif not goal_ok:
        return key, qg, (PlanStatus.GOAL_IN_COLLISION, "the goal configuration is in collision" + _where(query, qg))
    return key, qg, None


def _where(query: Query, q: np.ndarray) -> str:
    """": <which bodies touch>" for a colliding end (MuJoCo's deepest contact; on voxels, the deepest cube or
    self overlap, `check.voxels.explain_voxel_collision`); the ends are within the joint
    limits (`prepare_query`, `solve_ik`), so a collision is what makes one invalid."""
    if not query.is_scene:
        what = explain_voxel_collision(query.robot, query.obstacles, q,
                                       voxel_allow(query.robot, query.obstacles, query.allowed_contacts))
        return f": {what}" if what else " (with the voxels or itself)"
    what = explain_collision(query.robot, query.obstacles, q, query.allowed_contacts)
    return f": {what}" if what else " (a sphere of the base, which MuJoCo does not collide)"


def encoder_input(query: Query, num_points: int, timings: dict[str, float]) -> VoxelSet:
    """The voxels the encoder and the CBF see: the given `VoxelSet`, the given `voxels=` (or sensed input's
    subsample of its occupied voxels), or the scene's."""
    t = time.perf_counter()
    if not query.is_scene and query.voxels is None:
        voxels = query.obstacles
    elif query.voxels is None:
        voxels = scene_voxels(query.obstacles, n_max=num_points)
    else:
        voxels = query.voxels
    timings["voxelize_s"] = time.perf_counter() - t
    return voxels


def sample(query: Query, params, voxels: VoxelSet, q_goal: np.ndarray, key: jax.Array,
           timings: dict[str, float]) -> SampleResult:
    """The diffusion samples, each checked (`sample_paths`)."""
    res = sample_paths(params, query.robot, voxels, query.q_start, q_goal, key, query.cfg, query.guide,
                       scene=query.obstacles if query.is_scene else None, allowed_contacts=query.allowed_contacts,
                       resolution=query.resolution, check=query.check)
    timings["sample_s"], timings["check_s"] = res.timings.sample_s, res.timings.check_s
    return res


def prepare_device_scene(query: Query, voxels: VoxelSet, prepared: DeviceScene | None,
                         capacities: tuple[tuple[int, int, int], ...] | None = None) -> DeviceScene:
    """The query's `DeviceScene`: the one given (`gj.prepare_scene`), else built from the query, a Scene in the
    first of `capacities` (default `scene.arrays.DEVICE_CAPACITIES`; `plan_batch` passes its own) that holds it."""
    if prepared is not None:
        return prepared
    cap = device_capacity(query.obstacles, capacities) if query.is_scene else None  # None: default_capacity
    return device_scene(query.robot, query.obstacles, voxels, query.allowed_contacts, cap)


def launch_on_device(query: Query, params, scene: DeviceScene, q_goal: np.ndarray, key: jax.Array, repair: bool,
                     shortcut: bool) -> tuple[DevicePlan, float]:
    """Start the diffusion stage as one device call (`sampling.device_plan.device_plan`: sample, check, inpainting
    repair, shortcut, certificate) without waiting for it (JAX dispatches asynchronously): the host can check the
    ends meanwhile. Its stages' loop chunks are `sampling.device_plan.single_query_chunks()`, read at each call.
    Returns (the call's pending result, its start time); `receive_from_device` waits."""
    t = time.perf_counter()
    out = device_plan(params, query.robot, scene, jnp.asarray(query.q_start, jnp.float32),
                      jnp.asarray(q_goal, jnp.float32), key, query.guide, query.cfg, jnp.float32(query.resolution),
                      repair=repair, shortcut=shortcut, chunks=device_plan_module.single_query_chunks())
    return out, t


def receive_from_device(pending: tuple[DevicePlan, float], timings: dict[str, float]) -> tuple[SampleResult, DevicePlan]:
    """The launched call's result in one transfer back; `sample_s` is the time from its launch to here."""
    out = jax.device_get(pending[0])
    timings["sample_s"] = time.perf_counter() - pending[1]
    return device_samples(out, timings["sample_s"]), out


def device_samples(out: DevicePlan, wall: float) -> SampleResult:
    """The `SampleResult` of a device call's samples (host arrays of one query); `wall`: the call's time, s."""
    f = out.samples
    return SampleResult(paths=np.asarray(f.paths), valid=np.asarray(f.valid), collision_intensity=np.asarray(
        f.collision_intensity), path_length=np.asarray(f.path_length, np.float64), min_clearance=np.asarray(
        f.clearance), min_distance=np.asarray(f.min_distance), within_limits=np.asarray(f.within_limits),
        best=int(f.best), timings=Timings(sample_s=wall, check_s=0.0, total_s=wall))


def device_success(res: SampleResult, dp: DevicePlan, q_goal: np.ndarray, done: Outcome) -> GadgetPlan:
    """The `GadgetPlan` of a device call that returned a certified path (its certificate kept, not recomputed)."""
    msg = valid_message(res) + (" after inpainting the colliding stretches (none valid at first)" if dp.repaired else "")
    msg += ("; shortcut" if dp.shortcut else "") + "; one device call"
    return done(PlanStatus.SUCCESS, msg, q_goal, res, np.asarray(dp.path, np.float64),
                "inpainted" if bool(dp.repaired) else "diffusion", certificate=float(dp.clearance),
                clearance=float(dp.state_clearance))


def valid_message(res: SampleResult) -> str:
    msg = f"{int(res.valid.sum())} of {len(res.valid)} samples valid"
    if res.unverified is not None and res.unverified.any():
        msg = (f"{int(res.valid.sum())} of {len(res.valid)} samples verified valid "
               f"({int(res.unverified.sum())} longer ones left unchecked)")
    return msg


def certified_sample(res: SampleResult, certify) -> int | None:
    """The shortest valid sample whose continuous path is certified (the pure planner's answer), or None."""
    for i in sorted(np.flatnonzero(res.valid), key=lambda i: (i != res.best, float(res.path_length[i]))):
        if certify(res.paths[i]).certified:
            return int(i)
    return None


def shortcut_checker(query: Query) -> HostChecker | None:
    """The checker that judges shortcuts: the robot's spheres grown by `shortcut_margin`, and no allowed
    contacts (a shortcut may not pass through the object a grasp goal touches; the path's own approach
    to it is kept). None: the host checker itself."""
    rc = query.recovery
    if rc.shortcut_margin == 0.0 and not query.allowed_contacts:
        return None
    return recovery_stages.margin_checker(query.robot, query.obstacles, (), query.resolution, rc.shortcut_margin)


def keep_checker(query: Query, hc: HostChecker, q_goal: np.ndarray, q_start: np.ndarray | None = None) -> HostChecker:
    """The checker of the repair and fallback stages: the robot's spheres grown by `recovery.KEEP_MARGIN`
    (allowed contacts kept), where the start (`query.q_start` unless given) and goal are valid under it; else `hc`."""
    keep = recovery_stages.margin_checker(query.robot, query.obstacles, query.allowed_contacts, query.resolution,
                                          recovery_stages.KEEP_MARGIN)
    q_start = query.q_start if q_start is None else q_start
    return keep if keep.is_valid(q_start) and keep.is_valid(q_goal) else hc


def plan_checker(query: Query) -> HostChecker | None:
    """The checker RRTConnect plans with in the repair and fallback stages: spheres grown by `plan_margin`."""
    if query.recovery.plan_margin == 0.0:
        return None
    return recovery_stages.margin_checker(query.robot, query.obstacles, query.allowed_contacts, query.resolution,
                                          query.recovery.plan_margin)


def finish_diffusion(query: Query, hc: HostChecker, res: SampleResult, q_goal: np.ndarray, key: jax.Array,
                     timings: dict[str, float]) -> tuple[np.ndarray, int] | None:
    """The first valid sample, shortest first, whose shortcut path is certified free (`HostChecker.path_certified`).

    The host check has the last word: a sample the sampler's float32 check passed at a hair's breadth may
    fail it, and then the next one is tried. A shortcut or re-laid path must clear the obstacles by
    `recovery.KEEP_MARGIN` at the host's states and be certified free in continuous time
    (`HostChecker.path_certified`; tabletop 84 of results/everyday/test_cpu failed a check of the returned path
    by a hair before 672dcaf); else the sample goes out as sampled, if it is certified itself.

    Returns:
        (the path, the index of its sample), or None when no valid sample passes.
    """
    t = time.perf_counter()
    keep = keep_checker(query, hc, q_goal)
    shortcut = shortcut_checker(query)
    for i in sorted(np.flatnonzero(res.valid), key=lambda i: (i != res.best, float(res.path_length[i]))):
        path = recovery_stages.finish_path(keep, res.paths[i], res.paths.shape[1], rng_for(key), query.recovery,
                                           shortcut)
        if path is None and hc.path_certified(res.paths[i]):
            path = np.asarray(res.paths[i], np.float64)
        if path is not None:
            timings["shortcut_s"] = time.perf_counter() - t
            return path, int(i)
    timings["shortcut_s"] = time.perf_counter() - t
    return None


def recover(query: Query, hc: HostChecker, res: SampleResult, q_goal: np.ndarray, key: jax.Array,
            timings: dict[str, float], done: Outcome, none_valid: str) -> GadgetPlan:
    """The recovery stages after no sample was kept: repair, then the RRTConnect fallback (both judged by
    `keep_checker`: `hc` with `recovery.KEEP_MARGIN`), then shortcut and the final check (`hc`)."""
    rcfg, deadline = query.recovery, query.deadline
    keep = keep_checker(query, hc, q_goal)
    seed = recovery_stages.seed_from(np.asarray(jax.random.key_data(key)))
    num_wp = res.paths.shape[1]
    wide = plan_checker(query)
    path, source, notes = None, None, []

    def finish(path: np.ndarray) -> np.ndarray | None:
        """The shortcut, laid-out path certified under `hc` (`finish_path`), timed as the shortcut stage."""
        t = time.perf_counter()
        out = recovery_stages.finish_path(hc, path, num_wp, np.random.default_rng(seed), rcfg, shortcut_checker(query))
        timings["shortcut_s"] = timings.get("shortcut_s", 0.0) + time.perf_counter() - t
        return out

    t = time.perf_counter()
    a, b, lead, tail, f_keep = fallback_ends(query, hc, q_goal, keep)
    retreats = len(lead) + len(tail) > 2
    if retreats:
        notes.append(f"ends within {rcfg.plan_margin * 1e3:g} mm of an obstacle: certified retreats of "
                     f"{len(lead) - 1} and {len(tail) - 1} step(s)")
    ranked = recovery_stages.rank_for_repair(keep, res.paths, res.collision_intensity, rcfg)
    for n, (i, stretches) in enumerate(ranked):
        if recovery_stages.remaining(deadline) <= 0:
            break
        path = recovery_stages.repair(keep, res.paths[i], stretches, deadline, rcfg, seed + 101 * n, wide,
                                      lead if retreats else None, tail if retreats else None)
        if path is not None:
            source = "repaired"
            notes.append(f"sample {i} repaired ({len(stretches)} colliding stretch{'es' if len(stretches) > 1 else ''})")
            break
    timings["repair_s"] = time.perf_counter() - t
    # repair and fallback keep KEEP_MARGIN at `keep`'s states; the final verdict is the certificate under `hc`,
    # which such a path can fail where it grazes between its states (ends within the margin): then the next stage runs
    finished = None if path is None else finish(path)
    if path is not None and finished is None:
        notes.append("the repaired path was not certified free between its checked states")
    t_short = timings.get("shortcut_s", 0.0)
    if finished is None:
        if path is None:
            notes.append(f"repair failed on {len(ranked)} sample(s)" if ranked else "no sample fit for repair")
        t = time.perf_counter()
        left = recovery_stages.remaining(deadline)
        tries = []

        def accept(p: np.ndarray) -> np.ndarray | None:
            tries.append(p)
            return finish(retreat.join(lead, p, tail))

        finished = recovery_stages.fallback(f_keep, a, b, left, seed, wide, accept=accept,
                                            wide_time=rcfg.wide_time, pool=pool_for(rcfg.fallback_workers))
        timings["fallback_s"] = time.perf_counter() - t - timings.get("shortcut_s", 0.0) + t_short
        if finished is None:
            why = ("RRTConnect found no path" if not tries else
                   f"RRTConnect's {len(tries)} path(s) were not certified free between their checked states")
            return done(PlanStatus.NO_VALID_SAMPLE, f"{none_valid}; {'; '.join(notes)}; {why} in the "
                                                    f"{left:.2f} s left of the time budget", q_goal, res)
        source = "fallback"
        notes.append("RRTConnect fallback")
    return done(PlanStatus.SUCCESS, f"{none_valid}; " + "; ".join(notes), q_goal, res, finished, source)


def fallback_ends(query: Query, hc: HostChecker, q_goal: np.ndarray, keep: HostChecker):
    """(a, b, lead, tail, keep): the ends the fallback's RRTConnect joins and the checker that judges its paths.
    Where an end lies within the planner's margin of an obstacle (`plan_margin`), a certified retreat
    (`planning.retreat`) leads from it to a state clear by the margin (or at least by `KEEP_MARGIN`), and RRTConnect
    plans between the retreats' inner ends, with `keep_checker` judged at those (the wide checker too, in
    `recovery.fallback`); the returned path is lead + RRTConnect's + tail reversed. Elsewhere (or where no retreat
    is found) a, b are the ends themselves with `keep`."""
    rcfg = query.recovery
    ends = retreat.clear_ends(hc, query.q_start, q_goal, rcfg.plan_margin + retreat.RETREAT_EXTRA,
                              recovery_stages.KEEP_MARGIN + retreat.RETREAT_EXTRA)
    if ends is None or len(ends[0]) + len(ends[1]) == 2:
        return query.q_start, q_goal, [query.q_start], [q_goal], keep
    lead, tail = ends
    return lead[-1], tail[-1], lead, tail, keep_checker(query, hc, tail[-1], lead[-1])


def conclude(query: Query, hc: HostChecker, res: SampleResult, qg: np.ndarray, key: jax.Array,
             timings: dict[str, float], done: Outcome, certify) -> GadgetPlan:
    """After sampling on the host, or a device call that returned no certified path: the pure planner's
    choice (`recover=False`), else the host's shortcut of the valid samples, then recovery."""
    recovering = query.recover
    if res.best >= 0:
        msg = valid_message(res)
        if not recovering:
            i = certified_sample(res, certify)
            if i is None:
                return done(PlanStatus.NO_VALID_SAMPLE, f"{msg}, but none is certified free between its checked "
                                                        f"states (gadget_jax.check.certify)", qg, res)
            note = "" if i == res.best else f"; sample {i}: the shorter valid ones are not certified between their states"
            if i == res.best:
                return done(PlanStatus.SUCCESS, msg, qg, res)
            return done(PlanStatus.SUCCESS, msg + note, qg, res, res.paths[i], "diffusion")
        kept = finish_diffusion(query, hc, res, qg, key, timings)
        if kept is not None:
            path, i = kept
            note = "" if i == res.best else f"; sample {i}: the shorter valid ones failed the host check"
            shortcut = "; shortcut" if query.recovery.shortcut else ""
            return done(PlanStatus.SUCCESS, msg + note + shortcut, qg, res, path, "diffusion")
        return recover(query, hc, res, qg, key, timings, done, f"{msg}, but none passed the host check")
    none_valid = f"none of the {len(res.valid)} samples is collision-free"
    if not recovering:
        return done(PlanStatus.NO_VALID_SAMPLE, none_valid, qg, res)
    return recover(query, hc, res, qg, key, timings, done, none_valid)
