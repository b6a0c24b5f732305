"""The user-facing GADGET planner: `plan(robot, scene_or_voxels, q_start, q_goal | goal_pose)`.

Errors and statuses:

* Malformed input raises `ConfigurationError` (start/goal of the wrong shape or dof, non-finite, out
  of the joint limits, a robot with more joints than the model, both or neither of q_goal and
  goal_pose, a bad quaternion) or `SceneError` (a voxel set of the wrong size).
* A well-formed query that cannot be solved is *not* an exception: it returns a `GadgetPlan` whose
  `status` says why (`PlanStatus`): the start or the goal in collision, a goal pose without a
  collision-free IK solution, or no valid sample. `GadgetPlan.raise_for_status()` turns a failure
  into a `PlanningError` for callers that prefer exceptions.

With a `Scene`, the encoder input is its analytic surface voxels (`scene_voxels`, as in training)
and every check (start, goal, IK solutions, samples) uses the exact primitives (`HostChecker`,
`check_paths`). With a `VoxelSet` only (e.g. perception output), checks run against the voxel cubes.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.check.host import HostChecker
from gadget_jax.check.metrics import path_lengths
from gadget_jax.check.samples import CHECK_MODES
from gadget_jax.check.voxels import check_paths_voxels
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.model import checkpoint
from gadget_jax.model.config import ModelConfig, diff_configs
from gadget_jax.perception.voxels import VoxelSet, scene_voxels
from gadget_jax.planning import recovery as recovery_stages
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.robot.ik import solve_ik
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import SamplerConfig, SampleResult, resolve_guide, sample_paths
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.primitives import Scene

# relative to the repository root; the generalist, chosen on the validation sets by experiments/model_choice.py
# (results/model_choice/table.md, README "Which model plan loads"); checkpoints/gadget_panda is the paper-faithful one
DEFAULT_CHECKPOINT = pathlib.Path("checkpoints/gadget_mixed")


@dataclasses.dataclass(frozen=True)
class GadgetModel:
    """A trained network: its parameters and `ModelConfig` (from `load_model`)."""

    params: dict
    cfg: ModelConfig


def load_model(path: str | os.PathLike = DEFAULT_CHECKPOINT, expected_cfg: ModelConfig | None = None) -> GadgetModel:
    """Load the EMA parameters of a checkpoint (`gadget_jax.model.checkpoint.load`).

    Raises:
        CheckpointError: missing or corrupt checkpoint, or a config that differs from `expected_cfg`.
    """
    params, cfg = checkpoint.load(path, expected_cfg)
    return GadgetModel(params=params, cfg=cfg)


class PlanStatus(enum.Enum):
    """Outcome of `plan`."""

    SUCCESS = "success"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"
    GOAL_UNREACHABLE = "goal_unreachable"  # goal_pose: no collision-free IK solution
    NO_VALID_SAMPLE = "no_valid_sample"


@dataclasses.dataclass(frozen=True)
class GadgetPlan:
    """Result of `plan` (numpy arrays; the per-sample arrays are None when nothing was sampled).

    Attributes:
        status: `PlanStatus`.
        message: a human-readable reason.
        path: (K, dof) rad (None unless success): the shortest valid sample (K = T) with
            ``recover=False``; with recovery on, the path from `source`, shortcut, on K >= T points.
        source: where the path came from (None unless success): ``"diffusion"`` (a valid sample),
            ``"repaired"`` (a sample whose colliding stretches were replanned), ``"fallback"``
            (RRTConnect from start to goal).
        q_start, q_goal: (dof,) rad (q_goal from IK for a goal pose; None if unreachable).
        path_length: rad, joint-space length of `path` (nan unless success).
        clearance: m, smallest distance of `path` to the obstacles over all checked states (nan unless
            success; with recovery, over the returned path's waypoints and checked segment states).
        samples: the full `SampleResult` (all paths, validity, intensities, lengths, clearances).
        timings: wall times, s: ``ends_s`` (the start and joint-goal validity checks, with building
            their checker), ``ik_s``, ``voxelize_s``, ``sample_s``, ``check_s``, ``total_s``; with recovery
            on also ``repair_s``, ``fallback_s`` (0 when the stage did not run) and ``shortcut_s``.
    """

    status: PlanStatus
    message: str
    path: np.ndarray | None
    q_start: np.ndarray
    q_goal: np.ndarray | None
    path_length: float
    clearance: float
    samples: SampleResult | None
    timings: dict[str, float]
    source: str | None = None

    @property
    def success(self) -> bool:
        return self.status is PlanStatus.SUCCESS

    def raise_for_status(self) -> GadgetPlan:
        """Return self on success, else raise `PlanningError` with the status and message."""
        if not self.success:
            raise PlanningError(f"{self.status.value}: {self.message}")
        return self


def parse_goal_pose(goal_pose) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,) m, rotation (3, 3)) from [x, y, z, qw, qx, qy, qz] or a (position, quaternion) pair.

    Raises:
        ConfigurationError: wrong sizes, non-finite values, or a quaternion far from unit norm.
    """
    try:
        if isinstance(goal_pose, tuple | list) and len(goal_pose) == 2:
            pos, quat = (np.asarray(v, np.float64).reshape(-1) for v in goal_pose)
        else:
            flat = np.asarray(goal_pose, np.float64).reshape(-1)
            pos, quat = flat[:3], flat[3:]
    except (TypeError, ValueError) as e:
        raise ConfigurationError(f"goal_pose: not numeric ({e})") from e
    if pos.shape != (3,) or quat.shape != (4,):
        raise ConfigurationError(f"goal_pose: expected position (3,) and quaternion [w, x, y, z] (4,), got "
                                 f"{pos.shape} and {quat.shape}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))):
        raise ConfigurationError("goal_pose: non-finite value")
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > 1e-3:
        raise ConfigurationError(f"goal_pose: quaternion must have unit norm, got {norm:.6f}")
    return pos, quat_to_mat_np(quat / norm)


def _state_checker(robot: Robot, obstacles: Scene | VoxelSet, allowed_contacts, resolution: float):
    """(q (dof,) -> bool (valid: within limits, no collision), the `HostChecker` behind it or None for voxels)."""
    if isinstance(obstacles, Scene):
        hc = HostChecker(robot, obstacles, allowed_contacts, resolution)
        return (lambda q: bool(hc.is_valid(np.asarray(q, np.float64)))), hc

    def voxel_valid(q) -> bool:
        path = jnp.asarray(np.asarray(q, np.float32)[None, None].repeat(2, axis=1))
        return bool(np.asarray(check_paths_voxels(robot, obstacles, path, 1).valid)[0])

    return voxel_valid, None


def solve_goal_pose(robot: Robot, position: np.ndarray, rotation: np.ndarray, is_valid, seeds: list[np.ndarray],
                    rng: np.random.Generator, restarts: int) -> np.ndarray | None:
    """A collision-free IK solution for the TCP pose, trying `seeds` then random valid seeds.

    Returns:
        (dof,) rad, or None when none of the `restarts` attempts gives a valid solution.
    """
    lim = np.asarray(robot.q_limits, np.float64)
    for k in range(restarts):
        if k < len(seeds):
            seed = seeds[k]
        else:
            seed = next((q for q in (rng.uniform(lim[:, 0], lim[:, 1]) for _ in range(100)) if is_valid(q)), None)
            if seed is None:
                continue
        q = solve_ik(robot, position, rotation, seed)
        if q is not None and is_valid(q):
            return np.asarray(q, np.float32)
    return None


def plan(robot: Robot, scene_or_voxels: Scene | VoxelSet, q_start, q_goal=None, goal_pose=None, *,
         model: GadgetModel, cfg: SamplerConfig | None = None, guide: GuideParams | None = None,
         key: jax.Array | None = None, allowed_contacts: tuple[tuple[str, str], ...] = (),
         resolution: float = DEFAULT_RESOLUTION, ik_restarts: int = 8, voxels: VoxelSet | None = None,
         check: str = "all", recover: bool = True, time_budget: float = 20.0,
         recovery: RecoveryConfig | None = None) -> GadgetPlan:
    """Plan a collision-free joint path with GADGET.

    Args:
        robot: the deployed arm (dof <= the model's).
        scene_or_voxels: a `Scene` (exact checks, voxelised for the encoder) or a `VoxelSet`
            (N = the encoder's `num_points`; checks against the voxel cubes).
        q_start: (dof,) rad.
        q_goal: (dof,) rad; exactly one of q_goal and goal_pose.
        goal_pose: TCP pose, [x, y, z, qw, qx, qy, qz] or ((3,), (4,)), base frame, m; turned into a
            joint goal by mink IK (`solve_ik`) from q_start, q_home, then random valid seeds, up to
            `ik_restarts` attempts, the first collision-free solution wins.
        model: the network (`load_model`).
        cfg: sampler config; None = `SamplerConfig.recommended(model.cfg)` (CBF at the last 10 of the K
            steps, 3 iterations each). Its `model` must equal `model.cfg`.
        guide: guidance parameters; None = `GuideParams.create()` (lambda_cfg 0 when `cfg.cond_only`).
        key: PRNG key for sampling and IK restarts; None = `jax.random.key(0)`.
        allowed_contacts: (robot body, obstacle name) pairs that may touch (Scene only).
        resolution: max joint step between checked states, rad.
        ik_restarts: IK attempts for a goal pose.
        voxels: with a `Scene`, use these voxels (e.g. from the cameras, `carved_voxels`, or cached)
            as the encoder and CBF input instead of `scene_voxels(scene)`; checks still use the scene.
        check: "all" (every sample verified) or "shortest" (stop once the shortest free sample is
            known: the same path, less checking on a CPU; see `sample_paths`).
        recover: with a `Scene`, when no sample is valid, repair the best samples and then fall back to
            RRTConnect (`gadget_jax.planning.recovery`), and shortcut every returned path; False gives the pure
            GADGET planner (the paper's). With a `VoxelSet` there is no exact scene to plan in, so the
            recovery stages do not run (the message says so).
        time_budget: s from the call's start; the repair stage stops planning new stretches and the
            RRTConnect fallback gets the time left of it. Diffusion itself is not cut short: on a CPU it
            takes ~5 s of the default 20 s, on a GPU ~0.1-0.2 s.
        recovery: the recovery knobs; None = `RecoveryConfig()`.

    Returns:
        `GadgetPlan` (see the module docstring for statuses and errors).

    Raises:
        ConfigurationError, SceneError: malformed input (module docstring).
    """
    t0 = time.perf_counter()
    cfg = SamplerConfig.recommended(model.cfg) if cfg is None else cfg
    if cfg.model != model.cfg:
        raise ConfigurationError("plan: cfg.model differs from model.cfg: " + "; ".join(diff_configs(cfg.model, model.cfg)))
    if (q_goal is None) == (goal_pose is None):
        raise ConfigurationError("plan: give exactly one of q_goal and goal_pose")
    if check not in CHECK_MODES:
        raise ConfigurationError(f"plan: check must be one of {CHECK_MODES}, got {check!r}")
    if not (isinstance(time_budget, int | float) and math.isfinite(time_budget) and time_budget > 0):
        raise ConfigurationError(f"plan: time_budget must be a finite number of seconds > 0, got {time_budget!r}")
    rcfg = RecoveryConfig() if recovery is None else recovery
    if not isinstance(rcfg, RecoveryConfig):
        raise ConfigurationError(f"plan: recovery must be a RecoveryConfig, got {type(rcfg).__name__}")
    guide = resolve_guide(guide, cfg)  # a CFG weight that cfg.cond_only cannot run fails here, before any work
    if not isinstance(scene_or_voxels, Scene | VoxelSet):
        raise ConfigurationError(f"plan: scene_or_voxels must be a Scene or a VoxelSet, got {type(scene_or_voxels).__name__}")
    if robot.dof > model.cfg.denoiser.dof:
        raise ConfigurationError(f"{robot.name} has {robot.dof} joints but the model ({model.cfg.robot}) has "
                                 f"{model.cfg.denoiser.dof}: robots with more joints than the model are not supported")
    key = jax.random.key(0) if key is None else key
    qs = validate_configs(robot, q_start, what="q_start")
    if qs.shape != (robot.dof,):
        raise ConfigurationError(f"q_start must have shape ({robot.dof},), got {qs.shape}")
    qg = None
    if q_goal is not None:
        qg = validate_configs(robot, q_goal, what="q_goal")
        if qg.shape != (robot.dof,):
            raise ConfigurationError(f"q_goal must have shape ({robot.dof},), got {qg.shape}")
    pose = parse_goal_pose(goal_pose) if goal_pose is not None else None
    is_scene = isinstance(scene_or_voxels, Scene)
    if allowed_contacts and not is_scene:
        raise ConfigurationError("allowed_contacts needs a Scene (obstacle names), not voxels")
    if voxels is not None and not is_scene:
        raise ConfigurationError("plan: voxels= goes with a Scene; pass a VoxelSet as scene_or_voxels alone")
    timings = {"ends_s": 0.0, "ik_s": 0.0, "voxelize_s": 0.0, "sample_s": 0.0, "check_s": 0.0}
    if recover:
        timings |= {"repair_s": 0.0, "fallback_s": 0.0, "shortcut_s": 0.0}

    def done(status: PlanStatus, message: str, goal=None, samples: SampleResult | None = None,
             path: np.ndarray | None = None, source: str | None = None) -> GadgetPlan:
        ok = status is PlanStatus.SUCCESS
        if ok and path is None:  # the pure planner's answer: the shortest valid sample as sampled
            path, source = samples.best_path, "diffusion"
            length, clear = float(samples.path_length[samples.best]), float(samples.min_clearance[samples.best])
        elif ok:
            length, clear = path_length(path), path_clearance(hc, path)
        else:
            length = clear = float("nan")
        timings["total_s"] = time.perf_counter() - t0
        return GadgetPlan(status=status, message=message, q_start=qs, q_goal=goal, samples=samples, path=path,
                          path_length=length, clearance=clear, timings=dict(timings), source=source if ok else None)

    def shortcut_checker(rc: RecoveryConfig) -> HostChecker | None:
        """The checker that judges shortcuts: the robot's spheres grown by `rc.shortcut_margin`, and no allowed
        contacts (a shortcut may not pass through the object a grasp goal touches; the path's own approach
        to it is kept)."""
        if rc.shortcut_margin == 0.0 and not allowed_contacts:
            return None
        return recovery_stages.margin_checker(robot, scene_or_voxels, (), resolution, rc.shortcut_margin)

    def keep_checker() -> HostChecker:
        """The checker of the repair and fallback stages: the robot's spheres grown by
        `recovery.KEEP_MARGIN` (allowed contacts kept), where the start and goal are valid under it; else `hc`."""
        keep = recovery_stages.margin_checker(robot, scene_or_voxels, allowed_contacts, resolution,
                                              recovery_stages.KEEP_MARGIN)
        return keep if keep.is_valid(qs) and keep.is_valid(qg) else hc

    def plan_checker(rc: RecoveryConfig) -> HostChecker | None:
        """The checker RRTConnect plans with in the repair and fallback stages: spheres grown by `rc.plan_margin`."""
        if rc.plan_margin == 0.0:
            return None
        return recovery_stages.margin_checker(robot, scene_or_voxels, allowed_contacts, resolution, rc.plan_margin)

    t = time.perf_counter()
    is_valid, hc = _state_checker(robot, scene_or_voxels, allowed_contacts, resolution)
    start_ok, goal_ok = is_valid(qs), qg is None or is_valid(qg)
    timings["ends_s"] = time.perf_counter() - t
    if not start_ok:
        return done(PlanStatus.START_IN_COLLISION, "the start configuration is in collision", qg)
    if pose is not None:
        t = time.perf_counter()
        key, ik_key = jax.random.split(key)
        rng = np.random.default_rng(np.asarray(jax.random.key_data(ik_key)).astype(np.uint32))
        qg = solve_goal_pose(robot, pose[0], pose[1], is_valid, [qs, np.asarray(robot.q_home)], rng, ik_restarts)
        timings["ik_s"] = time.perf_counter() - t
        if qg is None:
            return done(PlanStatus.GOAL_UNREACHABLE, f"no collision-free IK solution for the goal pose in "
                                                     f"{ik_restarts} attempts")
    elif not goal_ok:
        return done(PlanStatus.GOAL_IN_COLLISION, "the goal configuration is in collision", qg)

    t = time.perf_counter()
    n = model.cfg.encoder.num_points
    if not is_scene:
        voxels = scene_or_voxels
    elif voxels is None:
        voxels = scene_voxels(scene_or_voxels, n_max=n)
    timings["voxelize_s"] = time.perf_counter() - t
    res = sample_paths(model.params, robot, voxels, qs, qg, key, cfg, guide,
                       scene=scene_or_voxels if is_scene else None, allowed_contacts=allowed_contacts,
                       resolution=resolution, check=check)
    timings["sample_s"], timings["check_s"] = res.timings.sample_s, res.timings.check_s
    if res.best >= 0:
        msg = f"{int(res.valid.sum())} of {len(res.valid)} samples valid"
        if res.unverified is not None and res.unverified.any():
            msg = (f"{int(res.valid.sum())} of {len(res.valid)} samples verified valid "
                   f"({int(res.unverified.sum())} longer ones left unchecked)")
        if not (recover and hc is not None):
            return done(PlanStatus.SUCCESS, msg, qg, res)
        t = time.perf_counter()
        # the valid samples, shortest first; the host check has the last word (a sample the sampler's float32
        # check passed at a hair's breadth may fail it: then the next one, then the recovery stages)
        # a shortcut or re-laid path must clear the obstacles by KEEP_MARGIN at the host's states and pass the strict
        # check (`HostChecker.path_valid_strict`: also check_paths' states; tabletop 84 of results/everyday/test_cpu
        # failed a check of the returned path by a hair before 672dcaf); else the sample goes out as sampled, if it
        # passes the strict check itself
        keep = keep_checker()
        for i in sorted(np.flatnonzero(res.valid), key=lambda i: (i != res.best, float(res.path_length[i]))):
            path = recovery_stages.finish_path(keep, res.paths[i], res.paths.shape[1], rng_for(key), rcfg,
                                                 shortcut_checker(rcfg))
            if path is None and hc.path_valid_strict(res.paths[i]):
                path = np.asarray(res.paths[i], np.float64)
            if path is not None:
                timings["shortcut_s"] = time.perf_counter() - t
                note = "" if i == res.best else f"; sample {i}: the shorter valid ones failed the host check"
                return done(PlanStatus.SUCCESS, msg + note + ("; shortcut" if rcfg.shortcut else ""), qg, res, path,
                            "diffusion")
        timings["shortcut_s"] = time.perf_counter() - t
        return _recover(hc, res, qs, qg, key, t0 + time_budget, rcfg, timings, done,
                        f"{msg}, but none passed the host check", shortcut_checker, plan_checker, keep_checker())
    none_valid = f"none of the {len(res.valid)} samples is collision-free"
    if not recover:
        return done(PlanStatus.NO_VALID_SAMPLE, none_valid, qg, res)
    if hc is None:
        return done(PlanStatus.NO_VALID_SAMPLE, none_valid + " (recovery needs a Scene: voxel input has no exact "
                                                             "scene to plan in)", qg, res)
    return _recover(hc, res, qs, qg, key, t0 + time_budget, rcfg, timings, done, none_valid, shortcut_checker,
                    plan_checker, keep_checker())


def path_length(path: np.ndarray) -> float:
    """Joint-space length of a (K, dof) path, rad."""
    return float(path_lengths(np.asarray(path, np.float64)[None])[0])


def path_clearance(checker: HostChecker, path: np.ndarray) -> float:
    """Smallest scene distance (m) over a path's waypoints and the states `checker` checks on its segments."""
    return float(checker.scene_distances(checker.path_states(path)).min())


def rng_for(key: jax.Array) -> np.random.Generator:
    """A numpy generator for the host-side stages, derived from the query's key."""
    return np.random.default_rng(recovery_stages.seed_from(np.asarray(jax.random.key_data(key))))


def _recover(hc: HostChecker, res: SampleResult, qs: np.ndarray, qg: np.ndarray, key: jax.Array, deadline: float,
             rcfg: RecoveryConfig, timings: dict[str, float], done, none_valid: str, shortcut_checker,
             plan_checker, keep: HostChecker) -> GadgetPlan:
    """The recovery stages of `plan` after no sample was valid: repair, then fallback (both judged by `keep`: `hc`
    with `recovery.KEEP_MARGIN`), then shortcut and the final check (`hc`)."""
    seed = recovery_stages.seed_from(np.asarray(jax.random.key_data(key)))
    num_wp = res.paths.shape[1]
    wide = plan_checker(rcfg)
    path, source, notes = None, None, []

    def finish(path: np.ndarray) -> np.ndarray | None:
        """The shortcut, laid-out path under `hc`'s strict check (`finish_path`), timed as the shortcut stage."""
        t = time.perf_counter()
        out = recovery_stages.finish_path(hc, path, num_wp, np.random.default_rng(seed), rcfg, shortcut_checker(rcfg))
        timings["shortcut_s"] = timings.get("shortcut_s", 0.0) + time.perf_counter() - t
        return out

    t = time.perf_counter()
    ranked = recovery_stages.rank_for_repair(keep, res.paths, res.collision_intensity, rcfg)
    for n, (i, stretches) in enumerate(ranked):
        if recovery_stages.remaining(deadline) <= 0:
            break
        path = recovery_stages.repair(keep, res.paths[i], stretches, deadline, rcfg, seed + 101 * n, wide)
        if path is not None:
            source = "repaired"
            notes.append(f"sample {i} repaired ({len(stretches)} colliding stretch{'es' if len(stretches) > 1 else ''})")
            break
    timings["repair_s"] = time.perf_counter() - t
    # repair and fallback keep KEEP_MARGIN at `keep`'s states; the final check adds `check_paths`' states, which
    # such a path can fail only where `keep` fell back to `hc` (ends within the margin): then the next stage runs
    finished = None if path is None else finish(path)
    if path is not None and finished is None:
        notes.append("the repaired path failed the final check at check_paths' states")
    if finished is None:
        if path is None:
            notes.append(f"repair failed on {len(ranked)} sample(s)" if ranked else "no sample fit for repair")
        t = time.perf_counter()
        left = recovery_stages.remaining(deadline)
        path = recovery_stages.fallback(keep, qs, qg, left, seed, wide)
        timings["fallback_s"] = time.perf_counter() - t
        finished = None if path is None else finish(path)
        if finished is None:
            why = ("RRTConnect found no path" if path is None else
                   "RRTConnect's path failed the final check at check_paths' states")
            return done(PlanStatus.NO_VALID_SAMPLE, f"{none_valid}; {'; '.join(notes)}; {why} in the "
                                                    f"{left:.2f} s left of the time budget", qg, res)
        source = "fallback"
        notes.append("RRTConnect fallback")
    return done(PlanStatus.SUCCESS, f"{none_valid}; " + "; ".join(notes), qg, res, finished, source)
