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
and every check (start, goal, IK solutions, samples, recovery, the certificate) uses the exact primitives
(`HostChecker`, `check_paths`). With a `VoxelSet` only (e.g. perception output), the same stages run against
the voxel cubes (`HostChecker` of the `VoxelSet`, `check_paths_voxels`): a path is certified free of the
cubes, which is free of the true scene where the voxels cover it (occupied surface voxels hold every point of
an obstacle's boundary, so a sphere from outside meets a cube before the obstacle).

Sensed geometry (`PointCloud` (N, 3) m base frame, or `DepthImages` with intrinsics and poses;
`gadget_jax.perception.sensed`) is voxelised on the model's grid (`sensed_voxels`, `DEFAULT_GRID`): the checks,
recovery and the certificate run on *every* occupied voxel, the encoder and the CBF get `num_points` of them
(`encoder_voxels`, the Morton subsample). The samples are screened against those `num_points` (the sampler's
check), and every returned path is certified on all of them. Bad shapes, NaN points and clouds mostly
outside the grid (millimetres, another frame) raise `SceneError`.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time

import jax
import numpy as np

from gadget_jax.check.device import DEFAULT_RESOLUTION, check_allowed_contacts
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError
from gadget_jax.model import checkpoint
from gadget_jax.model.config import ModelConfig
from gadget_jax.perception.occupancy import twin_grid
from gadget_jax.perception.sensed import DepthImages, PointCloud, encoder_voxels, sensed_voxels
from gadget_jax.perception.voxels import DEFAULT_GRID, TARGET, VoxelSet, check_voxel_set, mark_target_box, scene_voxels
from gadget_jax.planning import stages
from gadget_jax.planning.portfolio import pool_for
from gadget_jax.planning.problems import grasp_contacts
from gadget_jax.planning.query import prepare_query
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.planning.result import GadgetPlan, PlanStatus, path_clearance, path_length
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.device_plan import DeviceScene, device_scene
from gadget_jax.sampling.reverse import SamplerConfig, SampleResult, Timings
from gadget_jax.scene import arrays
from gadget_jax.scene.primitives import OBSTACLE_TYPES, Box, Cylinder, Scene, Sphere

__all__ = ["DEFAULT_CHECKPOINT", "GadgetModel", "GadgetPlan", "PlanStatus", "load_model", "path_clearance",
           "path_length", "plan", "prepare_scene", "warmup"]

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


def plan(robot: Robot, scene_or_voxels: Scene | VoxelSet | PointCloud | DepthImages, q_start, q_goal=None, goal_pose=None, *,
         model: GadgetModel, cfg: SamplerConfig | None = None, guide: GuideParams | None = None,
         key: jax.Array | None = None, allowed_contacts: tuple[tuple[str, str], ...] = (),
         resolution: float = DEFAULT_RESOLUTION, ik_restarts: int = 8, voxels: VoxelSet | None = None,
         check: str = "all", recover: bool = True, time_budget: float = 20.0,
         recovery: RecoveryConfig | None = None, device: bool | None = None,
         prepared: DeviceScene | None = None) -> GadgetPlan:
    """Plan a collision-free joint path with GADGET.

    Args:
        robot: the deployed arm (dof <= the model's).
        scene_or_voxels: a `Scene` (exact checks, voxelised for the encoder), a `VoxelSet`
            (N = the encoder's `num_points`; checks against the voxel cubes), or sensed geometry, a
            `PointCloud` or `DepthImages` (voxelised on `DEFAULT_GRID`: checks against all its occupied voxels'
            cubes, the encoder gets `num_points` of them; module docstring).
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
        allowed_contacts: (robot body, obstacle name) pairs that may touch. With voxels or sensed input, (robot
            body, "target") pairs (`gj.TARGET`; e.g. `grasp_contacts(robot, gj.TARGET)`): those bodies may touch
            the target voxels (`VoxelSet.target`, or the `target` mask of a `PointCloud` or `DepthImages`).
        resolution: max joint step between checked states, rad.
        ik_restarts: IK attempts for a goal pose.
        voxels: with a `Scene`, use these voxels (e.g. from the cameras, `carved_voxels`, or cached)
            as the encoder and CBF input instead of `scene_voxels(scene)`; checks still use the scene. With a
            `VoxelSet` of any size (e.g. every voxel of a fine twin, `perception.occupancy.twin_voxel_sets`), the
            encoder's `num_points` of them: the samples are screened on these, and the host checks, recovery and
            the certificate run on all of the `VoxelSet`'s cubes. Without it, a `VoxelSet` of more than
            `num_points` voxels gives the encoder its Morton subsample (as sensed input does).
        check: "all" (every sample verified) or "shortest" (stop once the shortest free sample is
            known: the same path, less checking on a CPU; see `sample_paths`).
        recover: when no sample is valid, repair the best samples and then fall back to RRTConnect
            (`gadget_jax.planning.recovery`), and shortcut every returned path, against the Scene's primitives
            or the VoxelSet's cubes; False gives the pure GADGET planner (the paper's).
        time_budget: s from the call's start; the repair stage stops planning new stretches and the
            RRTConnect fallback gets the time left of it. Diffusion itself is not cut short: on a CPU it
            takes ~5 s of the default 20 s, on a GPU ~0.1-0.2 s.
        recovery: the recovery knobs; None = `RecoveryConfig()`.
        device: the diffusion stage as one device call (`sampling.device_plan.device_plan`: sampling, the check,
            an inpainting repair when no sample is valid, the shortcut and the continuous-time certificate), one
            transfer back; the host stages run only without a certified path. None = on an accelerator (on a
            CPU the dense device check costs more than the host's two-pass check).
        prepared: this scene prepared once for repeated device queries (`gj.prepare_scene`, with these
            allowed contacts): its voxels are the encoder input, its arrays go to the device as they are.

    Returns:
        `GadgetPlan` (see the module docstring for statuses and errors).

    Raises:
        ConfigurationError, SceneError: malformed input (module docstring).
    """
    t0 = time.perf_counter()
    if not isinstance(model, GadgetModel):
        raise ConfigurationError(f"plan: model must be a GadgetModel (gj.load_model(path)), got {type(model).__name__}")
    use_device = _device_choice(device, prepared)
    query = prepare_query(robot, scene_or_voxels, q_start, q_goal, goal_pose, model_cfg=model.cfg, cfg=cfg,
                          guide=guide, key=key, allowed_contacts=allowed_contacts, resolution=resolution,
                          ik_restarts=ik_restarts, voxels=voxels, check=check, recover=recover,
                          time_budget=time_budget, recovery=recovery, t0=t0)
    return _on_device(query, model, prepared, t0) if use_device else _on_host(query, model, prepared, t0)


def _on_host(query, model: GadgetModel, prepared: DeviceScene | None, t0: float) -> GadgetPlan:
    """`plan` with its diffusion stage on the host (`stages.sample`, then `stages.conclude`)."""
    timings, hc, certify, done, key, qg, failure = stages.begin(query, t0)
    if failure is not None:
        return done(*failure, qg)
    voxels = prepared.voxels if prepared is not None else stages.encoder_input(query, model.cfg.encoder.num_points,
                                                                                timings)
    res = stages.sample(query, model.params, voxels, qg, key, timings)
    return stages.conclude(query, hc, res, qg, key, timings, done, certify)


def _on_device(query, model: GadgetModel, prepared: DeviceScene | None, t0: float) -> GadgetPlan:
    """`plan` with its diffusion stage as one device call; the host stages only without a certified path. With a
    joint goal (which `ends` leaves as it is, with the key) the call starts first and runs while the host checks the
    ends: a colliding end still returns its status, and the call's result is dropped."""
    on_host = query.recover  # the stages after sampling (repair, shortcut) run on the host too

    def launch(qg: np.ndarray, key: jax.Array, timings: dict[str, float]):
        voxels = prepared.voxels if prepared is not None else stages.encoder_input(query, model.cfg.encoder.num_points,
                                                                                    timings)
        scene = stages.prepare_device_scene(query, voxels, prepared)
        return stages.launch_on_device(query, model.params, scene, qg, key, on_host, on_host)

    early: dict[str, float] = {}
    pending = launch(query.q_goal, query.key, early) if query.pose is None else None
    timings, hc, certify, done, key, qg, failure = stages.begin(query, t0)
    timings |= early
    if failure is not None:
        return done(*failure, qg)
    if pending is None:  # a goal pose: its IK solution is the goal
        pending = launch(qg, key, timings)
    res, dp = stages.receive_from_device(pending, timings)
    if bool(dp.certified):
        return stages.device_success(res, dp, qg, done)
    return stages.conclude(query, hc, res, qg, key, timings, done, certify)


def prepare_scene(robot: Robot, scene_or_voxels: Scene | VoxelSet | PointCloud | DepthImages, *, model: GadgetModel,
                  allowed_contacts: tuple[tuple[str, str], ...] = (), voxels: VoxelSet | None = None,
                  compact: bool = False) -> DeviceScene:
    """A scene prepared once for repeated device queries (`plan(..., prepared=)`): the encoder's voxels
    (`voxels`, else `scene_voxels` of the scene at the model's point count, as `plan` builds them), the padded
    arrays with their allow mask (or the voxel cubes) and the robot's rate bounds, as device arrays. A Scene's
    arrays take `STANDARD_CAPACITY`'s slots (or a larger power of two), the one layout a batch
    (`sampling.device_batch.stack_scenes`) needs; with `compact`, the layout `plan` gives it
    (`scene.arrays.device_capacity`).

    Raises:
        ConfigurationError, SceneError: a bad scene, voxel set or allowed contact (as `plan`).
    """
    if not isinstance(model, GadgetModel):
        raise ConfigurationError(f"prepare_scene: model must be a GadgetModel, got {type(model).__name__}")
    if isinstance(scene_or_voxels, PointCloud | DepthImages):  # as plan: checks on all, the encoder on N
        if voxels is not None:
            raise ConfigurationError("prepare_scene: voxels= goes with a Scene, not sensed input (which builds its own)")
        full = sensed_voxels(scene_or_voxels, DEFAULT_GRID)
        return device_scene(robot, full, encoder_voxels(full, DEFAULT_GRID, model.cfg.encoder.num_points),
                            allowed_contacts)
    if isinstance(scene_or_voxels, VoxelSet):
        check_voxel_set(scene_or_voxels, "scene_or_voxels")
        if voxels is not None:
            raise ConfigurationError("prepare_scene: voxels= goes with a Scene, not a VoxelSet (the set is the "
                                     "encoder's input)")
        return device_scene(robot, scene_or_voxels, scene_or_voxels, allowed_contacts)
    if not isinstance(scene_or_voxels, Scene):
        raise ConfigurationError(f"prepare_scene: expected a Scene or a VoxelSet, got {type(scene_or_voxels).__name__}")
    check_allowed_contacts(robot, scene_or_voxels.obstacle_names(), allowed_contacts)
    if voxels is not None:
        check_voxel_set(voxels, "voxels")
    enc = scene_voxels(scene_or_voxels, n_max=model.cfg.encoder.num_points) if voxels is None else voxels
    return device_scene(robot, scene_or_voxels, enc, allowed_contacts,
                        arrays.device_capacity(scene_or_voxels) if compact else None)


def warmup(robot: Robot, model: GadgetModel, *, cfg: SamplerConfig | None = None, guide: GuideParams | None = None,
           recover: bool = True, resolution: float = DEFAULT_RESOLUTION, voxel_input: bool = False,
           voxel_size: float = 0.03, capacities: tuple[int, ...] | None = None, device: bool | None = None,
           grasp: bool = False) -> float:
    """Compile what `plan` runs for this robot, model, setting and input kind by planning once in `WARMUP_SCENE`
    (obstacles out of reach) and running the recovery stages once on a blocked sample (`_warm_recovery`, with
    `recover`; which also starts the fallback's worker processes, `planning.portfolio.pool_for`), so that the first real query costs only the call and its `time_budget` is not spent compiling. `device` as
    `plan`'s (None: the device call on an accelerator, the host stages on a CPU). Returns the seconds it took.
    With the persistent compilation cache on (the CLIs' default) a later process reads the compiled programs.

    Input kinds: a `Scene` within `scene.arrays.STANDARD_CAPACITY` (default), or with `voxel_input` a `VoxelSet` of
    `voxel_size` voxels padded to each of `capacities` rows (default: the encoder's point count; sensed input and
    twins pad to `perception.sensed.capacity`, so pass the counts you expect, e.g. 4,096-32,768 for a 2 cm twin).
    Each compiles the distance-field path of the checks (`check.field`: one field shape per voxel size within the
    default grid); a set of more rows than the encoder's points is planned with the encoder's subsample beside it,
    as sensed input is. With `grasp`, each voxel set is also planned with a target voxel (`VoxelSet.target`) and the
    gripper allowed to touch it (`grasp_contacts(robot, TARGET)`), which compiles the checks' allowed-contact path.

    Raises:
        ConfigurationError: a voxel size that is not a finite edge > 0 m, or a capacity below 2 rows.
    """
    if not (isinstance(voxel_size, int | float) and np.isfinite(voxel_size) and voxel_size > 0):
        raise ConfigurationError(f"warmup: voxel_size must be a finite edge > 0 m, got {voxel_size!r}")
    n_enc = model.cfg.encoder.num_points
    caps = (n_enc,) if capacities is None else tuple(capacities)
    bad = [c for c in caps if not (isinstance(c, int | np.integer) and c >= len(WARMUP_VOXELS))]
    if bad or not caps:
        raise ConfigurationError(f"warmup: capacities must be row counts >= {len(WARMUP_VOXELS)}, got {capacities!r}")
    t = time.perf_counter()
    q0, q1 = warmup_ends(robot)
    kw = dict(model=model, cfg=cfg, guide=guide, recover=recover, resolution=resolution, device=device,
              time_budget=600.0)  # a slow first compilation must not cut the stages it is there to compile
    if voxel_input:
        contacts = grasp_contacts(robot, TARGET) if grasp else ()
        for n in caps:
            for ac in ((), contacts) if contacts else ((),):
                enc = None if n <= n_enc else _warmup_voxels(n_enc, voxel_size, bool(ac))
                plan(robot, _warmup_voxels(int(n), voxel_size, bool(ac)), q0, q1, voxels=enc, allowed_contacts=ac, **kw)
    else:
        plan(robot, WARMUP_SCENE, q0, q1, **kw)
        if _device_choice(device, None):
            _warm_layouts(robot, model, q0, q1, kw)
    if recover:
        pool_for(RecoveryConfig().fallback_workers)  # the fallback's worker processes, started (planning.portfolio)
        _warm_recovery(robot, model, cfg, guide, resolution, voxel_size if voxel_input else None)
        if voxel_input and grasp:
            _warm_recovery(robot, model, cfg, guide, resolution, voxel_size, grasp=True)
    return time.perf_counter() - t


def warmup_ends(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """The start and goal of the warm-up queries: the arm's home pose and 0.2 rad from it (within the limits)."""
    q0 = np.asarray(robot.q_home, np.float64)
    lim = np.asarray(robot.q_limits, np.float64)
    return q0, np.clip(q0 + 0.2, lim[:, 0], lim[:, 1])


def _warm_layouts(robot: Robot, model: GadgetModel, q0: np.ndarray, q1: np.ndarray, kw: dict) -> None:
    """`plan`'s device call compiled for every slot layout of `DEVICE_CAPACITIES` but the one `WARMUP_SCENE` takes
    (which `warmup` has just planned), by planning it again padded to each; a layout with no slots of a type takes
    `WARMUP_SCENE` without its obstacle of that type."""
    enc = scene_voxels(WARMUP_SCENE, n_max=model.cfg.encoder.num_points)
    for cap in arrays.DEVICE_CAPACITIES:  # read at the call (bench.plan --compact-slots sets it)
        if tuple(cap) != arrays.device_capacity(WARMUP_SCENE):
            fits = Scene(warmup_obstacles(cap))
            plan(robot, fits, q0, q1, prepared=device_scene(robot, fits, enc, (), tuple(cap)), **kw)


WARMUP_VOXELS = ((-0.84, -0.84, 1.2), (-0.84, 0.0, 1.2))  # m: out of every arm's reach (snapped to each lattice)
# one obstacle of each type out of every arm's reach, so that the voxeliser's and the host checker's kernels of
# each type compile (the empty scene left them to the first query with a box or a cylinder: 0.4-1 s); the
# cylinder is tilted and off the lattice so that its band test (`voxelize_kernels.cylinder_band_hits`) runs
WARMUP_SCENE = Scene((Sphere(WARMUP_VOXELS[0], 0.03), Box(WARMUP_VOXELS[1], (1.0, 0.0, 0.0, 0.0), (0.03, 0.03, 0.03)),
                      Cylinder((-0.83, 0.83, 1.19), (0.9239, 0.3827, 0.0, 0.0), 0.045, 0.05)))


def warmup_obstacles(capacity: tuple[int, int, int]) -> tuple:
    """The obstacles of `WARMUP_SCENE` of the types a slot layout (spheres, boxes, cylinders) has slots for."""
    return tuple(o for o in WARMUP_SCENE.obstacles if capacity[OBSTACLE_TYPES.index(o.type)] > 0)


WARM_RECOVERY_VOXELS = 2048  # rows of `_warm_recovery`'s voxel set (its surface voxels at 1.5 cm: ~700)


def warm_recovery_problem(robot: Robot, horizon: int, resolution: float) -> tuple[Scene, np.ndarray]:
    """`_warm_recovery`'s problem: `WARMUP_SCENE` with a 3 cm sphere at one of the arm's sphere centres half-way
    along a 1.2 rad turn of the first joint from home (the one farthest from the arm at both ends), and that
    straight (horizon, dof) path."""
    q0 = np.asarray(robot.q_home, np.float64)
    lim = np.asarray(robot.q_limits, np.float64)
    q1 = q0.copy()
    q1[0] = np.clip(q0[0] + 1.2, lim[0, 0], lim[0, 1])
    line = q0 + np.linspace(0.0, 1.0, horizon)[:, None] * (q1 - q0)
    hc = HostChecker(robot, WARMUP_SCENE, (), resolution)
    mid = hc.sphere_centres(line[horizon // 2])
    ends = np.concatenate([hc.sphere_centres(line[0]), hc.sphere_centres(line[-1])])
    r = np.tile(np.asarray(robot.sphere_radius, np.float64), 2)
    gap = np.min(np.linalg.norm(mid[:, None] - ends[None], axis=-1) - r[None], axis=1)  # to the ends' spheres, m
    return Scene(WARMUP_SCENE.obstacles + (Sphere(tuple(float(c) for c in mid[int(np.argmax(gap))]), 0.03),)), line


def _warm_recovery(robot: Robot, model: GadgetModel, cfg: SamplerConfig | None, guide: GuideParams | None,
                   resolution: float, voxel_size: float | None = None, grasp: bool = False) -> GadgetPlan | None:
    """Run `plan`'s recovery stages once (repair, shortcut, certificate; `stages.recover`) on a straight sample
    that a sphere blocks half-way, so that the host checker's motion kernels and the repair's planner are compiled
    before the first query that needs them (on a GPU the device call serves the warm-up plan, and the first
    repaired query paid 8-16 s: results/device/cbf_field_2026-12-24/). Where the arm's ends touch the sphere
    (an arm this construction does not fit), nothing runs. With `voxel_size`, on the scene's surface voxels of that
    size (the checks of voxel input: its cubes); with `grasp` too, the warm-up box's voxels are a grasp target that
    the gripper may touch (the checks' allowed-contact path on cubes). Returns the warm-up's plan (None: nothing ran)."""
    scene, line = warm_recovery_problem(robot, model.cfg.denoiser.horizon, resolution)
    obstacles = scene if voxel_size is None else scene_voxels(scene, twin_grid(voxel_size), n_max=WARM_RECOVERY_VOXELS)
    contacts = ()
    if grasp and voxel_size is not None:
        box = np.asarray(WARMUP_VOXELS[1])
        obstacles = mark_target_box(obstacles, box - 0.06, box + 0.06)
        contacts = grasp_contacts(robot, TARGET)
    q0, q1 = line[0], line[-1]
    t0 = time.perf_counter()
    query = prepare_query(robot, obstacles, q0, q1, None, model_cfg=model.cfg, cfg=cfg, guide=guide, key=jax.random.key(0),
                          allowed_contacts=contacts, resolution=resolution, ik_restarts=8, voxels=None, check="all",
                          recover=True, time_budget=600.0, recovery=None, t0=t0)
    timings, hc, _, done, key, qg, failure = stages.begin(query, t0)
    if failure is not None:
        return None
    paths = line[None].astype(np.float32)
    hit = ~hc.states_valid(line)
    res = SampleResult(paths=paths, valid=np.zeros(1, bool), collision_intensity=np.asarray([hit.mean()], np.float32),
                       path_length=np.asarray([path_length(line)], np.float64),
                       min_clearance=np.full(1, -0.03, np.float32), min_distance=np.full(1, -0.03, np.float32),
                       within_limits=np.ones(1, bool), best=-1, timings=Timings(sample_s=0.0, check_s=0.0, total_s=0.0))
    return stages.recover(query, hc, res, qg, key, timings, done, "warm-up sample")


def _warmup_voxels(n: int, voxel_size: float = 0.03, target: bool = False) -> VoxelSet:
    """`warmup`'s voxel scene: n rows, two of them voxels out of every arm's reach, at the centres of the lattice
    of `voxel_size` on the default grid's corner (where the twins' and the scenes' voxels lie), so that the checks
    compile their distance-field path (`check.field`); with `target`, the second is a target voxel."""
    lo = np.asarray(DEFAULT_GRID.lo, np.float64)
    centres = lo + (np.floor((np.asarray(WARMUP_VOXELS) - lo) / voxel_size) + 0.5) * voxel_size
    pts = np.zeros((n, 3), np.float32)
    pts[: len(centres)] = centres
    return VoxelSet(points=pts, mask=np.arange(n) < len(centres), voxel_size=float(voxel_size),
                    target=(np.arange(n) == 1) if target else None)


def _device_choice(device: bool | None, prepared) -> bool:
    """Whether the diffusion stage runs as one device call (None: on an accelerator); checks the arguments."""
    if device is not None and not isinstance(device, bool):
        raise ConfigurationError(f"plan: device must be True, False or None (auto), got {device!r}")
    if prepared is not None and not isinstance(prepared, DeviceScene):
        raise ConfigurationError(f"plan: prepared must be a DeviceScene (gj.prepare_scene), got {type(prepared).__name__}")
    if device is False and prepared is not None:
        raise ConfigurationError("plan: prepared= is the device call's scene; it needs device=True or None")
    return jax.default_backend() != "cpu" if device is None else device
