"""Classical sampling-based planners from OMPL's Python bindings (OMPL 2.0.1), with the project's
collision checker as OMPL's state validity checker and motion validator.

OMPL checks one state at a time from C++, so the validity callbacks use `HostChecker` (compiled kinematics
and overlap tests, the same geometry as `check_paths`, or as `check_paths_voxels` for a `VoxelSet`). Motions
are checked so that no joint moves more than `resolution` rad between checked states, as `check_paths` does.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
from ompl import base as ob
from ompl import geometric as og
from ompl import util as ou

from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.scene.primitives import Scene

PLANNERS = ("rrtconnect", "bitstar")
# held by `plan_ompl` from its seed to its solution: threads that plan at once (`planning.batch.HOST_THREADS`) keep
# each call reproducible for its seed, since OMPL seeds every planner from one process-global generator
OMPL_LOCK = threading.Lock()
ou.setLogLevel(ou.LogLevel.LOG_WARN)


def seed_ompl(seed: int) -> None:
    """Re-seed OMPL's process-global seed generator, from which every planner, sampler and simplifier built after
    this call takes its RNG's seed: the next `plan_ompl` call is reproducible whatever ran before in the process
    (tests/test_planners.py). OMPL logs an error when the generator was used before ("changing seed now will not
    lead to deterministic sampling"), which holds only for the RNGs already built; this call silences it."""
    level = ou.getLogLevel()
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    try:
        ou.RNG.setSeed(int(seed) % (2**31 - 1) + 1)
    finally:
        ou.setLogLevel(level)


@dataclasses.dataclass(frozen=True)
class PlanResult:
    """Outcome of one OMPL query. `path` is (K, dof) rad from q_start to q_goal, or None."""

    success: bool
    path: np.ndarray | None
    status: str  # OMPL's planner status, e.g. "Exact solution", "Timeout"
    planner: str
    solve_time: float  # s, OMPL solve() wall time
    simplify_time: float  # s
    num_checks: int  # state validity checks (solve + simplify)
    path_length: float  # rad, L2 joint-space length of `path` (nan if none)


class _MotionValidator(ob.MotionValidator):
    """Checks the straight segment between two states with `HostChecker.motion_valid`."""

    def __init__(self, si, checker: HostChecker, dof: int):
        super().__init__(si)
        self._checker = checker
        self._dof = dof

    def checkMotion(self, s1, s2):  # noqa: N802 (OMPL's name)
        d = self._dof
        return self._checker.motion_valid([s1[i] for i in range(d)], [s2[i] for i in range(d)])


def path_length(path: np.ndarray) -> float:
    """Joint-space length sum_k ||x_{k+1} - x_k||_2 of a (K, dof) path, rad."""
    p = np.asarray(path, np.float64)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=-1))) if len(p) > 1 else 0.0


def plan_ompl(robot: Robot, scene: Scene | VoxelSet | None, q_start, q_goal, planner: str = "rrtconnect", time_limit: float = 1.0,
              simplify: bool = True, simplify_time: float | None = None, allowed_contacts: tuple[tuple[str, str], ...] = (),
              resolution: float = DEFAULT_RESOLUTION, seed: int | None = None,
              checker: HostChecker | None = None) -> PlanResult:
    """Plan a collision-free joint path with OMPL.

    Args:
        robot, scene: the arm and its obstacles: a `Scene`, or a `VoxelSet` (sensed geometry: its voxel cubes,
            no allowed contacts); None when `checker` is given (the checker holds them).
        q_start, q_goal: (dof,) rad, within limits.
        planner: "rrtconnect" (Bi-RRT) or "bitstar" (BIT*, anytime: returns its best path at
            `time_limit`).
        time_limit: solve time budget, s.
        simplify: run OMPL's path simplifier (shortcutting, vertex reduction, B-spline smoothing,
            all validity-checked) for at most `simplify_time` s, or, with `simplify_time=None`, until
            it stops improving (`simplifyMax`: deterministic for a seed, which a time budget is not).
        allowed_contacts: (robot body, obstacle name) pairs that may touch (a `Scene` only).
        resolution: max joint step between checked states along a motion, rad.
        seed: re-seeds OMPL's process-global seed generator before the planner is built (`seed_ompl`), so that
            the call gives the same path for the same seed and problem whatever ran before it in the process,
            while the solve ends before `time_limit` (a solve cut by the clock differs with the machine's speed);
            None continues the process's RNG stream.
        checker: reuse a `HostChecker` built for this robot and scene.

    Returns:
        `PlanResult`; `success` is False when no exact solution was found in time.

    Raises:
        ConfigurationError: bad shape, dof, non-finite or out-of-limit start/goal; unknown planner; allowed
            contacts with a `VoxelSet`.
        SceneError: a malformed `VoxelSet`.
        PlanningError: the start or the goal is in collision.
    """
    if planner not in PLANNERS:
        raise ConfigurationError(f"unknown planner {planner!r}; allowed: {PLANNERS}")
    if not (time_limit > 0):
        raise ConfigurationError(f"time_limit must be > 0 s, got {time_limit}")
    qs, qg = _validated_ends(robot, q_start, q_goal)
    if checker is None:
        if not isinstance(scene, Scene | VoxelSet):
            raise ConfigurationError(f"plan_ompl: scene must be a Scene or a VoxelSet when no checker is given, got "
                                     f"{type(scene).__name__}")
        checker = HostChecker(robot, scene, allowed_contacts, resolution)
    if not checker.is_valid(qs):
        raise PlanningError("start configuration is in collision")
    if not checker.is_valid(qg):
        raise PlanningError("goal configuration is in collision")
    with OMPL_LOCK:  # the seed is process-global: a planner built in another thread after seed_ompl would take it
        if seed is not None:
            seed_ompl(seed)
        ss = _simple_setup(robot, checker, qs, qg, planner)
        checks0 = checker.num_checks
        t0 = time.perf_counter()
        status = ss.solve(float(time_limit))
        solve_time = time.perf_counter() - t0
        exact = ss.haveExactSolutionPath()
        path, simplify_s = _solution(ss, robot.dof, qs, qg, simplify, simplify_time) if exact else (None, 0.0)
    return PlanResult(success=bool(exact), path=path, status=str(status), planner=planner, solve_time=solve_time,
                      simplify_time=simplify_s, num_checks=checker.num_checks - checks0,
                      path_length=path_length(path) if path is not None else float("nan"))


def _validated_ends(robot: Robot, q_start, q_goal) -> tuple[np.ndarray, np.ndarray]:
    """The caller's start and goal as float64 (dof,) arrays, validated (shape, finite, limits)."""
    validate_configs(robot, q_start, what="q_start")
    validate_configs(robot, q_goal, what="q_goal")
    # the caller's values, not validate_configs' float32 copies: the path ends exactly at them
    qs, qg = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)
    if qs.shape != (robot.dof,) or qg.shape != (robot.dof,):
        raise ConfigurationError(f"q_start and q_goal must have shape ({robot.dof},), got {qs.shape}, {qg.shape}")
    return qs, qg


def _simple_setup(robot: Robot, checker: HostChecker, qs: np.ndarray, qg: np.ndarray, planner: str) -> og.SimpleSetup:
    """OMPL's problem: the joint box, the checker as state and motion validator, the ends, the planner."""
    dof = robot.dof
    space = ob.RealVectorStateSpace(dof)
    bounds = ob.RealVectorBounds(dof)
    lim = np.asarray(robot.q_limits, np.float64)
    for j in range(dof):
        bounds.setLow(j, float(lim[j, 0]))
        bounds.setHigh(j, float(lim[j, 1]))
    space.setBounds(bounds)
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(lambda s: checker.is_valid([s[i] for i in range(dof)]))
    si = ss.getSpaceInformation()
    si.setMotionValidator(_MotionValidator(si, checker, dof))
    start, goal = space.allocState(), space.allocState()
    # OMPL rejects a start or goal outside its bounds, which are the float32 limits (a hair inside the
    # float64 values users pass, e.g. Panda joint 2 at 1.7628); validate_configs accepts up to 1e-6 beyond
    # them. OMPL gets the ends clipped into the bounds; the returned path ends at the exact qs and qg.
    qs_in, qg_in = np.clip(qs, lim[:, 0], lim[:, 1]), np.clip(qg, lim[:, 0], lim[:, 1])
    for j in range(dof):
        start[j] = float(qs_in[j])
        goal[j] = float(qg_in[j])
    ss.setStartAndGoalStates(start, goal)
    ss.setPlanner(og.RRTConnect(si) if planner == "rrtconnect" else og.BITstar(si))
    return ss


def _solution(ss: og.SimpleSetup, dof: int, qs: np.ndarray, qg: np.ndarray, simplify: bool,
              simplify_time: float | None) -> tuple[np.ndarray, float]:
    """The exact solution path (K, dof) with the exact ends, simplified if asked, and the simplifier's time, s."""
    simplify_s = 0.0
    if simplify:
        t1 = time.perf_counter()
        # OMPL: a duration of 0 means simplifyMax (no time limit)
        ss.simplifySolution(0.0 if simplify_time is None else float(simplify_time))
        simplify_s = time.perf_counter() - t1
    p = ss.getSolutionPath()
    path = np.array([[p.getState(k)[j] for j in range(dof)] for k in range(p.getStateCount())])
    path[0], path[-1] = qs, qg  # exact ends (OMPL copies them; this guards rounding)
    return path, simplify_s


def resample_path(path: np.ndarray, num_waypoints: int) -> np.ndarray:
    """Resample a (K, dof) polyline to `num_waypoints` points on the polyline with the exact start
    and goal.

    When K <= num_waypoints every original vertex is kept and each original segment gets a number
    of equal sub-segments proportional to its length (largest remainder, at least one), so the
    result traces exactly the same polyline, hence stays valid where the input was. With more
    vertices than waypoints the points are equally spaced in arc length, which cuts corners:
    callers re-check the result (e.g. with `check_paths`).
    """
    p = np.asarray(path, np.float64)
    if num_waypoints < 2:
        raise ConfigurationError(f"num_waypoints must be >= 2, got {num_waypoints}")
    if len(p) == 1:
        return np.repeat(p, num_waypoints, axis=0)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    total = float(seg.sum())
    if total <= 0:
        return np.repeat(p[:1], num_waypoints, axis=0)
    n_seg = num_waypoints - 1
    if len(seg) <= n_seg:
        share = seg / total * n_seg
        counts = np.maximum(1, np.floor(share).astype(int))
        while counts.sum() > n_seg:  # the minimum of one per segment overshot: take from a segment with more than one
            over = np.flatnonzero(counts > 1)  # (never from one of one: that would drop a vertex and cut its corner)
            counts[over[np.argmax((counts - share)[over])]] -= 1
        remainder = share - counts
        for k in np.argsort(-remainder)[: n_seg - counts.sum()]:
            counts[k] += 1
        pts = [p[k] + (p[k + 1] - p[k]) * (np.arange(c)[:, None] / c) for k, c in enumerate(counts)]
        out = np.concatenate(pts + [p[-1:]], axis=0)
    else:
        s = np.concatenate([[0.0], np.cumsum(seg)])
        u = np.linspace(0.0, total, num_waypoints)
        out = np.stack([np.interp(u, s, p[:, j]) for j in range(p.shape[1])], axis=-1)
    out[0], out[-1] = p[0], p[-1]
    return out
