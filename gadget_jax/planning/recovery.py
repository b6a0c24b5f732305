"""Recovery for `plan` when no diffusion sample is collision-free, and path shortcutting.

Not part of the GADGET paper (``plan(..., recover=False)`` is the pure planner). When every sample
collides, the samples usually fail on one or two short stretches (a wrist through a shelf board, an
elbow grazing a crate wall) while the rest of the path is good. Recovery therefore

1. *repairs* the best few samples: every colliding stretch of a sample (a maximal run of segments
   with an invalid waypoint or an invalid 0.01 rad segment check, bounded by collision-free
   waypoints ``a`` and ``b``) is replaced by a short RRTConnect plan from waypoint ``a`` to waypoint
   ``b``; the spliced path is checked whole at the checker's resolution. Samples are tried in order of
   fewest colliding stretches, then fewest colliding segments;
2. falls back to RRTConnect from start to goal in the time left of the caller's budget;
3. shortcuts every returned path with validity-checked shortcuts (a greedy pass that links each
   vertex to the farthest later vertex it sees, then random shortcuts between points along the path).

Every check uses one `HostChecker` (the same verdicts as `check_paths`, or as `check_paths_voxels` when the
obstacles are a `VoxelSet`: recovery runs on sensed geometry alike), so a returned path is valid at the
checker's resolution by construction and is checked once more, whole, before it is returned.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.primitives import Scene

SOURCES = ("diffusion", "inpainted", "repaired", "fallback")


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Knobs of the recovery stages (host-side; nothing here is traced).

    Attributes:
        num_repair: samples tried by the repair stage (fewest colliding stretches first).
        max_stretches: samples with more colliding stretches than this are not repaired.
        pad: waypoints added on each side of a colliding stretch before it is replanned (valid ones
            only, merged where padded stretches meet): a stretch that ends at the goal in a tight
            spot gets room to approach it from elsewhere.
        stretch_time: s, RRTConnect cap for one colliding stretch.
        plan_margin: m, RRTConnect in the repair and fallback stages plans with the robot spheres grown by
            this much where the ends allow it (`plan` passes the `margin_checker`), so that its paths do not
            graze obstacles between the checked states: a path planned at exactly zero clearance can fail an
            independent re-check at other states or in float32 (`check_paths`). The plain checker accepts
            the result; where the wider one fails (an end closer than the margin, or no path), the plain one plans.
        shortcut: shortcut every returned path (False: the path as found).
        shortcut_margin: m, `plan` takes a shortcut only if its segment keeps this clearance from every
            obstacle, allowed contacts included (robot spheres inflated by it, `margin_checker`, with no
            allowed contacts: a shortcut never cuts through a grasped object), so that shortening does not pull a path that had
            clearance onto the obstacles; the path's kept parts are only held to the plain check.
        shortcut_iters: random shortcut attempts after the greedy pass.
        shortcut_time: s, cap on the whole shortcutting stage of one path.
        wide_time: s, the most of the fallback's time RRTConnect plans with the wider checker (`plan_margin`)
            before the plain one takes the rest; None = half the time left (the rule before 2026-12-24). Where a
            passage is narrower than the margin, the wider planner cannot succeed and its share is lost. Chosen
            on the validation sets by the lowest p95 at no lower SR (`experiments.studies.fallback_slice`, 400
            problems, every fallback forced: SR 100 % for each rule; p95 0.52 s for half the time, 0.40 s for 1 s,
            0.44 s for 0.25 s; docs/results.md, "The fallback's wide slice").
        fallback_workers: processes that run the fallback's RRTConnect tries at once (`planning.portfolio`); 1 =
            one try at a time in this process (then `wide_time` applies); None = all cores but one, at most 8.
    """

    num_repair: int = 3
    max_stretches: int = 4
    pad: int = 3
    plan_margin: float = 0.002
    stretch_time: float = 0.3
    shortcut: bool = True
    shortcut_margin: float = 0.01
    shortcut_iters: int = 60
    shortcut_time: float = 0.25
    wide_time: float | None = 1.0
    fallback_workers: int | None = None

    def __post_init__(self):
        if self.num_repair < 0 or self.max_stretches < 1 or self.shortcut_iters < 0 or self.pad < 0:
            raise ConfigurationError(f"RecoveryConfig: num_repair >= 0, max_stretches >= 1, shortcut_iters >= 0 and "
                                     f"pad >= 0 required, got {self.num_repair}, {self.max_stretches}, "
                                     f"{self.shortcut_iters}, {self.pad}")
        if self.fallback_workers is not None and not (isinstance(self.fallback_workers, int)
                                                      and self.fallback_workers >= 1):
            raise ConfigurationError(f"RecoveryConfig: fallback_workers must be an int >= 1 or None, got "
                                     f"{self.fallback_workers!r}")
        if self.wide_time is not None and not self.wide_time > 0:
            raise ConfigurationError(f"RecoveryConfig: wide_time must be > 0 s or None, got {self.wide_time}")
        if not (self.stretch_time > 0 and self.shortcut_time >= 0 and 0 <= self.shortcut_margin < 0.1
                and 0 <= self.plan_margin < 0.1):
            raise ConfigurationError(f"RecoveryConfig: stretch_time > 0 s, shortcut_time >= 0 s, 0 <= shortcut_margin "
                                     f"< 0.1 m and 0 <= plan_margin < 0.1 m required, got {self.stretch_time}, "
                                     f"{self.shortcut_time}, {self.shortcut_margin}, {self.plan_margin}")


def colliding_stretches(checker: HostChecker, path: np.ndarray) -> list[tuple[int, int]]:
    """The colliding stretches of a (T, dof) path whose first and last waypoints are valid.

    A segment ``k`` (waypoint k to k + 1) is bad when either waypoint is invalid or
    `HostChecker.motion_valid` rejects it. A stretch is a maximal run of bad segments ``a .. b - 1``;
    its ends ``a`` and ``b`` are valid waypoints (an invalid waypoint makes both its segments bad).

    Returns:
        [(a, b), ...] waypoint indices in path order; empty when the path is valid.
    """
    p = np.asarray(path, np.float64)
    ok_wp = checker.states_valid(p)
    if not (ok_wp[0] and ok_wp[-1]):
        raise ConfigurationError("colliding_stretches: the path's first and last waypoints must be valid")
    bad = [not (ok_wp[k] and ok_wp[k + 1] and checker.motion_valid(p[k], p[k + 1])) for k in range(len(p) - 1)]
    stretches, k = [], 0
    while k < len(bad):
        if bad[k]:
            a = k
            while k < len(bad) and bad[k]:
                k += 1
            stretches.append((a, k))
        else:
            k += 1
    return stretches


def padded(stretches: list[tuple[int, int]], valid: np.ndarray, pad: int) -> list[tuple[int, int]]:
    """Stretches widened by up to `pad` waypoints each side onto valid waypoints; ones that overlap or
    share an end are merged.

    Args:
        stretches: [(a, b), ...] from `colliding_stretches`, in path order.
        valid: (T,) bool, waypoint validity (a and b are valid).
        pad: waypoints to add on each side.
    """
    out: list[tuple[int, int]] = []
    last = len(valid) - 1
    for a, b in stretches:
        a2, b2 = max(0, a - pad), min(last, b + pad)
        while not valid[a2]:
            a2 += 1
        while not valid[b2]:
            b2 -= 1
        if out and a2 <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], b2))
        else:
            out.append((a2, b2))
    return out


# m: the clearance a sample's kept parts must have in the repair stage. The host checks in float64, `check_paths` in
# float32 (on GPUs with other rounding again), so a segment that grazes an obstacle by less than float32's error can
# pass one and fail the other: on an H100 on 2026-12-22 (commit ba7e34b, numpy host checker), 3 of 800 recovered
# queries kept a sample segment the host passed and the evaluation's float32 re-check failed by one segment
# (results/everyday/test_gpu/gadget_mixed: shelf 54, tabletop_under 92, cage 85). With this margin such a segment
# counts as colliding and is replanned (with `RecoveryConfig.plan_margin`); far above float32's ~1e-6 m on a 1 m arm.
KEEP_MARGIN = 1e-4


def _planner_for(checker: HostChecker, wide: HostChecker | None, q0: np.ndarray, q1: np.ndarray) -> HostChecker:
    """`wide` where both ends are valid under it, else `checker`."""
    return wide if wide is not None and wide.is_valid(q0) and wide.is_valid(q1) else checker


def repair(checker: HostChecker, path: np.ndarray, stretches: list[tuple[int, int]], deadline: float,
           cfg: RecoveryConfig, seed: int, wide: HostChecker | None = None, lead: list[np.ndarray] | None = None,
           tail: list[np.ndarray] | None = None) -> np.ndarray | None:
    """Replace every colliding stretch of `path` by an RRTConnect plan between its free ends.

    Args:
        checker: the query's checker (robot, scene, allowed contacts, resolution).
        path: (T, dof) rad.
        stretches: `colliding_stretches(checker, path)` (widened by `cfg.pad`, see `padded`).
        deadline: `time.perf_counter()` value after which no new stretch is planned.
        cfg: recovery knobs (`stretch_time` caps each stretch).
        seed: seeds OMPL for the first stretch (the k-th uses seed + k).
        wide: the checker RRTConnect plans with where a stretch's ends allow (`cfg.plan_margin`); None = `checker`.
        lead, tail: certified retreats from the start and the goal (`planning.retreat`, from the end outward): a
            stretch that begins at the start (ends at the goal) is planned from (to) the retreat's inner end, and
            the retreat joins it to the end.

    Returns:
        (K, dof) spliced path, valid at the checker's resolution, or None when a stretch could not be
        planned in time or the spliced path fails the whole-path check.
    """
    from gadget_jax.planning.ompl import plan_ompl

    p = np.asarray(path, np.float64)
    pieces, last = [], 0
    for k, (a, b) in enumerate(padded(stretches, checker.states_valid(p), cfg.pad)):
        left = deadline - time.perf_counter()
        if left <= 0:
            return None
        kw = {"simplify": True, "simplify_time": min(0.05, max(left, 1e-3)), "seed": seed + k}
        from_lead, to_tail = a == 0 and lead is not None, b == len(p) - 1 and tail is not None
        qa, qb = lead[-1] if from_lead else p[a], tail[-1] if to_tail else p[b]
        planner = _planner_for(checker, wide, qa, qb)
        res = plan_ompl(checker.robot, None, qa, qb, "rrtconnect", time_limit=min(cfg.stretch_time, left),
                        checker=planner, **kw)
        if not res.success and planner is not checker and deadline - time.perf_counter() > 0:
            res = plan_ompl(checker.robot, None, qa, qb, "rrtconnect",
                            time_limit=min(cfg.stretch_time, deadline - time.perf_counter()), checker=checker, **kw)
        if not res.success:
            return None
        piece = np.asarray(res.path[:-1], np.float64)
        if from_lead:
            piece = np.concatenate([np.asarray(lead[:-1], np.float64), piece])
        if to_tail:
            piece = np.concatenate([piece, np.asarray(tail[::-1][:-1], np.float64)])
        pieces += [p[last:a], piece]
        last = b
    pieces.append(p[last:])
    out = np.concatenate(pieces, axis=0)
    return out if checker.path_valid(out) else None


def shortcut(checker: HostChecker, path: np.ndarray, rng: np.random.Generator, cfg: RecoveryConfig) -> np.ndarray:
    """Shorten a valid (K, dof) path with validity-checked shortcuts; the ends stay exact.

    A greedy pass links each kept vertex to the farthest later vertex reachable by a valid straight
    segment; then up to `cfg.shortcut_iters` random shortcuts between two points along the path (by arc
    length) replace the part between them when the straight segment is valid and shorter. Stops at
    `cfg.shortcut_time`. Every segment of the result passed `HostChecker.motion_valid` (the pieces of old segments
    that a shortcut leaves too), so the result is valid under `checker` where the input was.
    """
    p = np.asarray(path, np.float64)
    if len(p) <= 2:
        return p
    t_end = time.perf_counter() + cfg.shortcut_time
    keep, i = [0], 0
    while i < len(p) - 1:  # greedy: the farthest visible vertex, tried from the far end
        j = len(p) - 1
        while j > i + 1 and not (time.perf_counter() < t_end and checker.motion_valid(p[i], p[j])):
            j -= 1
        keep.append(j)
        i = j
    p = p[keep]
    for _ in range(cfg.shortcut_iters):
        if len(p) <= 2 or time.perf_counter() >= t_end:
            break
        seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        u0, u1 = np.sort(rng.uniform(0.0, s[-1], 2))
        k0, k1 = (int(np.clip(np.searchsorted(s, u, side="right") - 1, 0, len(seg) - 1)) for u in (u0, u1))
        if k0 == k1:
            continue
        a = p[k0] + (p[k0 + 1] - p[k0]) * ((u0 - s[k0]) / max(seg[k0], 1e-12))
        b = p[k1] + (p[k1 + 1] - p[k1]) * ((u1 - s[k1]) / max(seg[k1], 1e-12))
        # the pieces p[k0] -> a and b -> p[k1 + 1] lie on valid segments, but the checker cuts them into other states
        # than it cut those segments into, so they are checked too (a graze between the old states failed
        # tests/test_recovery.py's shortcut test under load, when the timed loop ran further)
        if (np.linalg.norm(b - a) < u1 - u0 - 1e-9 and checker.motion_valid(a, b)
                and checker.motion_valid(p[k0], a) and checker.motion_valid(b, p[k1 + 1])):
            p = np.concatenate([p[: k0 + 1], a[None], b[None], p[k1 + 1:]], axis=0)
    # points that split a straight segment in two add nothing: drop exact duplicates only
    dup = np.concatenate([[False], np.all(np.abs(np.diff(p, axis=0)) < 1e-12, axis=1)])
    return p[~dup]


def rank_for_repair(checker: HostChecker, paths: np.ndarray, intensity: np.ndarray,
                    cfg: RecoveryConfig) -> list[tuple[int, list[tuple[int, int]]]]:
    """The samples to repair, best first: (index, stretches) of up to `cfg.num_repair` samples.

    Samples are screened by collision intensity (the cheapest `4 * num_repair` of them), their stretches
    are found (`colliding_stretches`), and they are ordered by the number of stretches, then by the number
    of colliding segments, then by intensity; samples with more than `cfg.max_stretches` stretches are left out.
    """
    if cfg.num_repair == 0:
        return []
    order = np.argsort(np.asarray(intensity), kind="stable")[: 4 * cfg.num_repair]
    scored = []
    for i in order:
        st = colliding_stretches(checker, paths[i])
        if 0 < len(st) <= cfg.max_stretches:
            scored.append(((len(st), sum(b - a for a, b in st), float(intensity[i]), int(i)), st))
    scored.sort(key=lambda x: x[0])
    return [(key[-1], st) for key, st in scored[: cfg.num_repair]]


def fallback(checker: HostChecker, q_start: np.ndarray, q_goal: np.ndarray, time_left: float,
             seed: int, wide: HostChecker | None = None, accept=None, wide_time: float | None = None,
             pool=None) -> np.ndarray | None:
    """RRTConnect from start to goal within `time_left` s (OMPL's simplifier within a tenth of each try): with
    `wide` (see `repair`) where the ends allow, for half the time or `wide_time` s if less, then with `checker` for
    the rest; with a `portfolio.FallbackPool`, in rounds of one try a worker (`_fallback_rounds`). `accept`
    (path -> the finished path or None, e.g. shortcut and certified) judges each path found; a rejected one
    starts another try with the next seed while time is left. Returns the accepted path or None."""
    if pool is not None:
        return _fallback_rounds(checker, q_start, q_goal, time_left, seed, wide, accept, pool)
    t_end = time.perf_counter() + time_left
    planners = [checker] if _planner_for(checker, wide, q_start, q_goal) is checker else [wide, checker]
    k = 0
    while True:
        left = t_end - time.perf_counter()
        if left <= 1e-3:
            return None
        planner = planners[min(k, len(planners) - 1)]
        budget = min(left / 2, wide_time or np.inf) if k + 1 < len(planners) else left
        path = rrt_try(planner, q_start, q_goal, budget, seed + k)
        k += 1
        if path is not None and checker.path_valid(path):
            out = path if accept is None else accept(path)
            if out is not None:
                return out
        elif k >= len(planners):  # the last planner had all the time left and found nothing
            return None


def rrt_try(planner: HostChecker, q_start: np.ndarray, q_goal: np.ndarray, budget: float, seed: int
            ) -> np.ndarray | None:
    """One RRTConnect try of the fallback with `planner`'s checks within `budget` s (OMPL's simplifier within a
    tenth of it): its path, or None."""
    from gadget_jax.planning.ompl import plan_ompl

    res = plan_ompl(planner.robot, None, q_start, q_goal, "rrtconnect", time_limit=0.9 * budget, simplify=True,
                    simplify_time=max(0.1 * budget, 1e-3), seed=seed, checker=planner)
    return np.asarray(res.path, np.float64) if res.success else None


FIRST_ROUND_S = 0.25  # s, the first round of a pooled fallback; each next round doubles it


def _fallback_rounds(checker: HostChecker, q_start: np.ndarray, q_goal: np.ndarray, time_left: float, seed: int,
                     wide: HostChecker | None, accept, pool) -> np.ndarray | None:
    """`fallback` on a `portfolio.FallbackPool`: rounds of one try a worker (half with `wide` where the ends allow),
    `FIRST_ROUND_S` doubling, until a path passes `checker.path_valid` and `accept` or the time is spent."""
    from gadget_jax.planning.portfolio import CheckerSpec

    t_end = time.perf_counter() + time_left
    specs = [CheckerSpec.of(checker)]
    if _planner_for(checker, wide, q_start, q_goal) is not checker:
        specs = [CheckerSpec.of(wide)] + specs
    slice_s, k = FIRST_ROUND_S, 0
    while (left := t_end - time.perf_counter()) > 1e-3:
        for p in pool.round(specs, q_start, q_goal, min(slice_s, left), seed + k):
            if p is not None and checker.path_valid(p):
                out = p if accept is None else accept(p)
                if out is not None:
                    return out
        k += pool.workers
        slice_s *= 2
    return None


def margin_checker(robot: Robot, scene: Scene | VoxelSet, allowed_contacts: tuple[tuple[str, str], ...], resolution: float,
                   margin: float) -> HostChecker:
    """A `HostChecker` whose robot spheres are `margin` m larger: a segment it accepts keeps `margin` from
    the obstacles (and 2 `margin` between the checked self pairs)."""
    return HostChecker(robot.replace(sphere_radius=robot.sphere_radius + margin), scene, allowed_contacts, resolution)


def finish_path(checker: HostChecker, path: np.ndarray, num_waypoints: int, rng: np.random.Generator,
                cfg: RecoveryConfig, shortcut_checker: HostChecker | None = None) -> np.ndarray | None:
    """Shortcut a path (when `cfg.shortcut`, with shortcuts held to `cfg.shortcut_margin`) and lay it out on at
    least `num_waypoints` points of the same polyline (`resample_path` keeps every vertex), certified free in
    continuous time under `checker` (`checker.path_certified`, `gadget_jax.check.certify`). `shortcut_checker` (e.g. `margin_checker`) judges the shortcuts;
    None = `checker`.

    A check at a fixed resolution is discrete: laying a segment out on other points moves the states it checks,
    and a state between the old ones can touch an obstacle that the old ones missed (by well under a
    millimetre). So the candidates are tried in order, and the first whose continuous path is certified is
    returned: the shortcut path laid out, the shortcut path as it is, the input laid out, the input as it is.

    Returns:
        The finished (K, dof) path, certified; None when no candidate is, which happens only when the input
        itself is not (e.g. a sample that a check at its states accepted at a hair's breadth).
    """
    from gadget_jax.planning.ompl import resample_path

    p = np.asarray(path, np.float64)
    short = shortcut(checker if shortcut_checker is None else shortcut_checker, p, rng, cfg) if cfg.shortcut else p
    candidates = [short, p] if cfg.shortcut else [p]
    for c in candidates:
        laid = resample_path(c, num_waypoints) if len(c) <= num_waypoints else c
        for q in (laid, c) if laid is not c else (c,):
            if checker.path_certified(q):
                return q
    return None


def seed_from(key_data: np.ndarray) -> int:
    """A non-negative 31-bit seed for OMPL and numpy from a JAX key's raw data."""
    return int(np.asarray(key_data, np.uint64).sum() % (2**31 - 2)) + 1


def remaining(deadline: float) -> float:
    """Seconds until `deadline` (a `time.perf_counter()` value), at least 0."""
    return max(0.0, deadline - time.perf_counter())


__all__ = ["KEEP_MARGIN", "SOURCES", "RecoveryConfig", "colliding_stretches", "padded", "repair", "shortcut", "rank_for_repair", "fallback",
           "margin_checker", "finish_path", "seed_from", "remaining"]
