"""MPNet's planning algorithm (Qureshi et al. 2019, Alg. 1-3): bidirectional neural growth, lazy states
contraction and neural replanning; the pure variant (no classical fallback).

1. Neural growth between two states a and b: two paths tau_a = [a] and tau_b = [b]; at each step the
   path whose turn it is grows by one Pnet step towards the other path's end (the goal tree uses the
   same network with its arguments swapped), and the two ends are tested for a straight connection;
   the paths alternate. It stops on a connection (tau_a + reversed tau_b) or after `max_steps` steps.
   The intermediate states are not checked while growing (as published): feasibility is checked after.
2. Lazy states contraction (LSC): from each kept state, jump to the farthest later state it connects
   to by a free straight segment, dropping the states in between (removes Pnet's detours).
3. Feasibility: every state and segment free (`HostChecker.path_valid`, 0.01 rad). If not, replanning:
   states in collision are dropped (the start and goal are kept), each pair of consecutive states
   without a free segment is re-connected by neural growth (step 1, `replan_steps` steps: dropout
   makes each attempt different), then LSC and the check again, at most `max_replans` times.

The pure variant stops there and reports failure. The published hybrid variant would hand a segment
that neural replanning could not connect to a classical planner (an RRT* "oracle"), trading the
bounded neural cost for completeness; it is not implemented here, so MPNet's SR is the pure
network's.

Every collision query goes through `gadget_jax.check.device.HostChecker` (states: `is_valid`, segments:
`motion_valid` at the checker's resolution, the same rules as `check_paths`). The network runs one
jitted Pnet call per step (dropout on, a fresh key per call from the query's key); the scene is
encoded once per query.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.baselines.mpnet import MPNet, MPNetConfig
from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError, SceneError
from gadget_jax.model.normalize import normalize, unnormalize
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.scene.primitives import Scene


@dataclasses.dataclass(frozen=True)
class MPNetPlannerConfig:
    """Budgets of the planner (our choices; the paper bounds them without fixing one value for all robots).

    Attributes:
        max_steps: Pnet steps of the first bidirectional growth (both paths together).
        replan_steps: Pnet steps of each re-connection during replanning.
        max_replans: replanning rounds after the first infeasible path.
    """

    max_steps: int = 80
    replan_steps: int = 40
    max_replans: int = 10

    def __post_init__(self) -> None:
        if self.max_steps < 1 or self.replan_steps < 1 or self.max_replans < 0:
            raise ConfigurationError(f"MPNetPlannerConfig: need max_steps, replan_steps >= 1 and max_replans >= 0, "
                                     f"got {self}")


@dataclasses.dataclass(frozen=True)
class MPNetPlan:
    """The outcome of one MPNet query.

    Attributes:
        path: (K, dof) rad, path[0] == q_start and path[-1] == q_goal exactly; the last candidate
            (feasible only when `success`), or None when the first growth never connected.
        success: the path passed the feasibility check (every state and segment free at `resolution`).
        status: "success", "no_connection" (growth ran out of steps) or "infeasible" (replanning ran out).
        num_replans: replanning rounds used.
        num_net_calls: Pnet steps taken.
        num_checks: states checked by the HostChecker.
        time_s: wall time of the query (encoding + planning + checks), s.
    """

    path: np.ndarray | None
    success: bool
    status: str
    num_replans: int
    num_net_calls: int
    num_checks: int
    time_s: float


@functools.partial(jax.jit, static_argnames=("cfg",))
def encode(params: Any, points: jax.Array, mask: jax.Array, cfg: MPNetConfig) -> jax.Array:
    """Z of one scene: points (N, 3), mask (N,) -> (D,)."""
    return MPNet(cfg).apply({"params": params}, points, mask, method=MPNet.encode)


@functools.partial(jax.jit, static_argnames=("cfg",))
def next_state(params: Any, z: jax.Array, q_n: jax.Array, goal_n: jax.Array, key: jax.Array,
               cfg: MPNetConfig) -> jax.Array:
    """One stochastic Pnet step (dropout on), clipped to the normalised joint range: (dof,) -> (dof,)."""
    out = MPNet(cfg).apply({"params": params}, z, q_n, goal_n, method=MPNet.step, rngs={"dropout": key})
    return jnp.clip(out, -1.0, 1.0)


def lazy_contract(path: list[np.ndarray], connects: Callable[[np.ndarray, np.ndarray], bool]) -> list[np.ndarray]:
    """Lazy states contraction: from each kept state, the farthest later state with a free segment.

    Consecutive states are always kept as a fallback, so the ends stay and the result is a sub-sequence.
    """
    out, i, n = [path[0]], 0, len(path)
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not connects(path[i], path[j]):
            j -= 1
        out.append(path[j])
        i = j
    return out


def plan_mpnet(params: Any, cfg: MPNetConfig, robot: Robot, scene: Scene, voxels: VoxelSet, q_start, q_goal,
               key: jax.Array, pcfg: MPNetPlannerConfig = MPNetPlannerConfig(), *,
               allowed_contacts: tuple[tuple[str, str], ...] = (), resolution: float = DEFAULT_RESOLUTION,
               checker: HostChecker | None = None) -> MPNetPlan:
    """Plan one query with MPNet (module docstring).

    Args:
        params: `MPNet(cfg)` parameters (e.g. `gadget_jax.baselines.load(path, "mpnet")[0]`).
        cfg: the model config.
        robot: the arm (dof <= cfg.dof; fewer joints are zero-padded in normalised space).
        scene: the scene, for the collision checks.
        voxels: its occupied voxels (N = cfg.encoder.num_points), the network's input.
        q_start, q_goal: (dof,) rad, within limits.
        key: PRNG key (the dropout masks of every Pnet call derive from it).
        pcfg: the budgets.
        allowed_contacts: (robot body, obstacle) pairs that may touch.
        resolution: max joint step between checked states, rad.
        checker: a `HostChecker` of this scene to reuse (its counter is read, not reset).

    Returns:
        `MPNetPlan`.

    Raises:
        ConfigurationError: bad start/goal (shape, dof, non-finite, out of limits), a robot with more
            joints than the model, or resolution <= 0.
        SceneError: a voxel set of the wrong size.
        PlanningError: the start or the goal is in collision.
    """
    t0 = time.perf_counter()
    qs, qg = _checked_inputs(cfg, robot, voxels, q_start, q_goal, resolution)
    chk = HostChecker(robot, scene, allowed_contacts, resolution) if checker is None else checker
    checks0 = chk.num_checks
    for what, q in (("q_start", qs), ("q_goal", qg)):
        if not chk.is_valid(q):
            raise PlanningError(f"{what} is in collision")

    lim = np.asarray(robot.q_limits, np.float32)
    pad = cfg.dof - robot.dof
    z = encode(params, jnp.asarray(voxels.points), jnp.asarray(voxels.mask), cfg)
    calls = [0]

    def net(q: np.ndarray, goal: np.ndarray) -> np.ndarray:
        k = jax.random.fold_in(key, calls[0])
        calls[0] += 1
        qn = jnp.pad(normalize(jnp.asarray(q, jnp.float32), lim), (0, pad))
        gn = jnp.pad(normalize(jnp.asarray(goal, jnp.float32), lim), (0, pad))
        out = unnormalize(next_state(params, z, qn, gn, k, cfg)[:robot.dof], lim)
        return np.asarray(out, np.float64)

    def grow(a: np.ndarray, b: np.ndarray, steps: int) -> list[np.ndarray] | None:
        tau_a, tau_b, forward = [a], [b], True
        for _ in range(steps):
            if chk.motion_valid(tau_a[-1], tau_b[-1]):
                path = tau_a + tau_b[::-1]
                return path if forward else path[::-1]
            tau_a.append(net(tau_a[-1], tau_b[-1]))
            tau_a, tau_b, forward = tau_b, tau_a, not forward
        if chk.motion_valid(tau_a[-1], tau_b[-1]):
            path = tau_a + tau_b[::-1]
            return path if forward else path[::-1]
        return None

    def finish(path: list[np.ndarray] | None, ok: bool, status: str, replans: int) -> MPNetPlan:
        arr = None
        if path is not None:
            arr = np.asarray(path, np.float64)
            arr[0], arr[-1] = qs, qg  # the exact inputs (they are already: the growth starts from them)
        return MPNetPlan(path=arr, success=ok, status=status, num_replans=replans, num_net_calls=calls[0],
                         num_checks=chk.num_checks - checks0, time_s=time.perf_counter() - t0)

    path = grow(qs, qg, pcfg.max_steps)
    if path is None:
        return finish(None, False, "no_connection", 0)
    return finish(*_neural_replan(lazy_contract(path, chk.motion_valid), chk, grow, pcfg))


def _checked_inputs(cfg: MPNetConfig, robot: Robot, voxels: VoxelSet, q_start, q_goal,
                    resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact (float64) start and goal of a query, after every check of `plan_mpnet`'s Raises."""
    if robot.dof > cfg.dof:
        raise ConfigurationError(f"{robot.name} has {robot.dof} joints but the MPNet model has {cfg.dof}")
    validate_configs(robot, q_start, what="q_start")
    validate_configs(robot, q_goal, what="q_goal")
    qs, qg = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)  # exact inputs (validate: float32)
    if qs.shape != (robot.dof,) or qg.shape != (robot.dof,):
        raise ConfigurationError(f"q_start and q_goal must have shape ({robot.dof},), got {qs.shape}, {qg.shape}")
    if not resolution > 0:
        raise ConfigurationError(f"resolution must be > 0 rad, got {resolution}")
    n = cfg.encoder.num_points
    if tuple(voxels.points.shape) != (n, 3) or tuple(voxels.mask.shape) != (n,):
        raise SceneError(f"voxels: the MPNet model expects points ({n}, 3) and mask ({n},), got "
                         f"{tuple(voxels.points.shape)} and {tuple(voxels.mask.shape)} (scene_voxels(scene, n_max={n}))")
    return qs, qg


def _neural_replan(path: list[np.ndarray], chk: HostChecker, grow, pcfg: MPNetPlannerConfig
                   ) -> tuple[list[np.ndarray], bool, str, int]:
    """Replanning: while the path collides, keep its free states and regrow each colliding segment between
    them with the network (`grow`), up to `pcfg.max_replans` times.

    Returns:
        (path, success, status, replans) for `MPNetPlan`.
    """
    for replans in range(pcfg.max_replans + 1):
        if chk.path_valid(path):
            return path, True, "success", replans
        if replans == pcfg.max_replans:
            break
        free = [path[0]] + [q for q in path[1:-1] if chk.is_valid(q)] + [path[-1]]
        new = [free[0]]
        for a, b in zip(free[:-1], free[1:], strict=True):
            seg = None if chk.motion_valid(a, b) else grow(a, b, pcfg.replan_steps)
            new += [b] if seg is None else seg[1:]
        path = lazy_contract(new, chk.motion_valid)
    return path, False, "infeasible", pcfg.max_replans
