"""A `plan` query, validated where it enters: `prepare_query` turns the user's arguments into a frozen
`Query` (numpy ends, resolved sampler config, guidance and recovery knobs, a deadline) or raises a
typed error that says what was wrong and what is allowed. Also the goal-pose helpers (`parse_goal_pose`,
`solve_goal_pose`) and the state check of the ends (`state_checker`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from gadget_jax.check.device import check_allowed_contacts
from gadget_jax.check.host import HostChecker
from gadget_jax.check.samples import CHECK_MODES
from gadget_jax.check.voxels import voxel_allow
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.config import ModelConfig, diff_configs
from gadget_jax.perception.sensed import DepthImages, PointCloud, encoder_voxels, sensed_voxels
from gadget_jax.perception.voxels import DEFAULT_GRID, VoxelSet, check_voxel_set, to_voxel_set
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.robot.arm import Robot, validate_configs
from gadget_jax.robot.ik import solve_ik
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import SamplerConfig, resolve_guide
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.primitives import Scene

MIN_RESOLUTION = 1e-3  # rad: the audit's step; finer checks cost 10x the states and had not returned after 30 s
MAX_RESOLUTION = math.pi  # rad: no joint step between checked states is meaningful beyond half a turn


@dataclasses.dataclass(frozen=True)
class Query:
    """One validated `plan` query (see `plan` for the meaning of each field)."""

    robot: Robot
    obstacles: Scene | VoxelSet  # what the checks run against (sensed input: all its occupied voxels)
    q_start: np.ndarray  # (dof,) rad
    q_goal: np.ndarray | None  # (dof,) rad; None when the goal is a pose (solved by `solve_goal_pose`)
    pose: tuple[np.ndarray, np.ndarray] | None  # (position (3,) m, rotation (3, 3)) of the TCP goal
    voxels: VoxelSet | None  # the encoder input given with a Scene, or sensed input's subsample (None: the scene's
    # voxels, or the VoxelSet itself)
    allowed_contacts: tuple[tuple[str, str], ...]
    resolution: float  # rad
    cfg: SamplerConfig
    guide: GuideParams
    key: jax.Array
    check: str
    recover: bool
    recovery: RecoveryConfig
    ik_restarts: int
    deadline: float  # time.perf_counter() value by which the recovery stages stop

    @property
    def is_scene(self) -> bool:
        return isinstance(self.obstacles, Scene)


def _joint_vector(robot: Robot, q, what: str) -> np.ndarray:
    arr = validate_configs(robot, q, what=what)
    if arr.shape != (robot.dof,):
        raise ConfigurationError(f"{what} must have shape ({robot.dof},), got {arr.shape}")
    return arr


def _encoder_subset(voxels: VoxelSet, n: int) -> VoxelSet | None:
    """None (the set itself is the encoder's input) for a set of at most n voxels; else its n-voxel Morton
    subsample, as sensed input's (`encoder_voxels` on the 3 cm grid, `to_voxel_set` at the set's own edge)."""
    mask = np.asarray(voxels.mask, bool)
    if mask.sum() <= n:
        return None
    pts = np.asarray(voxels.points)[mask]
    if math.isclose(voxels.voxel_size, DEFAULT_GRID.voxel_size) and np.all(DEFAULT_GRID.index(pts)[1]):
        return encoder_voxels(voxels, DEFAULT_GRID, n)
    return to_voxel_set(pts, n, voxels.voxel_size, None if voxels.target is None else np.asarray(voxels.target)[mask])


def prepare_query(robot: Robot, scene_or_voxels, q_start, q_goal, goal_pose, *, model_cfg: ModelConfig,
                  cfg: SamplerConfig | None, guide: GuideParams | None, key: jax.Array | None,
                  allowed_contacts: tuple[tuple[str, str], ...], resolution: float, ik_restarts: int,
                  voxels: VoxelSet | None, check: str, recover: bool, time_budget: float,
                  recovery: RecoveryConfig | None, t0: float) -> Query:
    """Validate `plan`'s arguments (the module docstring of `gadget_jax.planning.plan` lists the errors).

    Raises:
        ConfigurationError: any malformed argument, before any work is done.
    """
    if not isinstance(robot, Robot):
        raise ConfigurationError(f"plan: robot must be a Robot (gj.load_robot('panda')), got {type(robot).__name__}")
    cfg = SamplerConfig.recommended(model_cfg) if cfg is None else cfg
    if cfg.model != model_cfg:
        raise ConfigurationError("plan: cfg.model differs from model.cfg: " + "; ".join(diff_configs(cfg.model, model_cfg)))
    if (q_goal is None) == (goal_pose is None):
        raise ConfigurationError("plan: give exactly one of q_goal and goal_pose")
    if check not in CHECK_MODES:
        raise ConfigurationError(f"plan: check must be one of {CHECK_MODES}, got {check!r}")
    if not (isinstance(time_budget, int | float) and math.isfinite(time_budget) and time_budget > 0):
        raise ConfigurationError(f"plan: time_budget must be a finite number of seconds > 0, got {time_budget!r}")
    rcfg = RecoveryConfig() if recovery is None else recovery
    if not isinstance(rcfg, RecoveryConfig):
        raise ConfigurationError(f"plan: recovery must be a RecoveryConfig, got {type(rcfg).__name__}")
    guide = resolve_guide(guide, cfg, robot)  # a setting cfg cannot run fails here, before any work
    if not isinstance(scene_or_voxels, Scene | VoxelSet | PointCloud | DepthImages):
        hint = " (wrap an (N, 3) array of base-frame metres as gj.PointCloud(points))" if isinstance(
            scene_or_voxels, np.ndarray | jax.Array) else ""
        raise ConfigurationError(f"plan: scene_or_voxels must be a Scene, a VoxelSet, a PointCloud or DepthImages, "
                                 f"got {type(scene_or_voxels).__name__}{hint}")
    if robot.dof > model_cfg.denoiser.dof:
        raise ConfigurationError(f"{robot.name} has {robot.dof} joints but the model ({model_cfg.robot}) has "
                                 f"{model_cfg.denoiser.dof}: robots with more joints than the model are not supported")
    if not (isinstance(resolution, int | float) and math.isfinite(resolution)
            and MIN_RESOLUTION <= resolution <= MAX_RESOLUTION):
        raise ConfigurationError(f"plan: resolution must be a joint step in [{MIN_RESOLUTION}, {MAX_RESOLUTION}] rad, "
                                 f"got {resolution!r}")
    if isinstance(scene_or_voxels, VoxelSet):
        check_voxel_set(scene_or_voxels, "scene_or_voxels")
    if voxels is not None:
        if not isinstance(voxels, VoxelSet):
            raise ConfigurationError(f"plan: voxels must be a VoxelSet or None, got {type(voxels).__name__}")
        check_voxel_set(voxels, "voxels")
    qs = _joint_vector(robot, q_start, "q_start")
    qg = None if q_goal is None else _joint_vector(robot, q_goal, "q_goal")
    pose = parse_goal_pose(goal_pose) if goal_pose is not None else None
    is_scene = isinstance(scene_or_voxels, Scene)
    if voxels is not None and not is_scene and not isinstance(scene_or_voxels, VoxelSet):
        raise ConfigurationError("plan: voxels= goes with a Scene or a VoxelSet, not with sensed input (which "
                                 "builds its own)")
    if is_scene:  # before any work; the checkers' `allow_mask` would refuse them too, later
        check_allowed_contacts(robot, scene_or_voxels.obstacle_names(), allowed_contacts)
    if isinstance(scene_or_voxels, VoxelSet):
        scene_or_voxels = _as_jax(scene_or_voxels)
    voxels = None if voxels is None else _as_jax(voxels)
    if isinstance(scene_or_voxels, VoxelSet) and voxels is None:  # checks on every voxel, the encoder on N of them
        voxels = _encoder_subset(scene_or_voxels, model_cfg.encoder.num_points)
    if isinstance(scene_or_voxels, PointCloud | DepthImages):  # checks on every occupied voxel, the encoder on N
        scene_or_voxels = sensed_voxels(scene_or_voxels, DEFAULT_GRID)
        voxels = encoder_voxels(scene_or_voxels, DEFAULT_GRID, model_cfg.encoder.num_points)
    if not is_scene:  # (robot body, "target") pairs with target voxels (the encoder's too: samples are screened on
        voxel_allow(robot, scene_or_voxels, allowed_contacts)  # them), before any work
        if voxels is not None:
            voxel_allow(robot, voxels, allowed_contacts)
    return Query(robot=robot, obstacles=scene_or_voxels, q_start=qs, q_goal=qg, pose=pose, voxels=voxels,
                 allowed_contacts=allowed_contacts, resolution=resolution, cfg=cfg, guide=guide,
                 key=_prng_key(key), check=check, recover=recover, recovery=rcfg,
                 ik_restarts=ik_restarts, deadline=t0 + time_budget)


def _as_jax(voxels: VoxelSet) -> VoxelSet:
    """The set with JAX arrays (float32 points, bool mask): numpy and JAX arrays then share one compilation of
    every jitted stage (a set of numpy arrays compiled them all again after a warm-up on JAX arrays)."""
    return VoxelSet(points=jnp.asarray(voxels.points, jnp.float32), mask=jnp.asarray(voxels.mask, bool),
                    voxel_size=voxels.voxel_size,
                    target=None if voxels.target is None else jnp.asarray(voxels.target, bool))


def _prng_key(key) -> jax.Array:
    """A typed PRNG key: None -> `jax.random.key(0)`; a legacy uint32 (2,) key is wrapped, so both kinds share
    one compilation (a legacy key would otherwise recompile the sampler)."""
    if key is None:
        return jax.random.key(0)
    if isinstance(key, jax.Array) and jnp.issubdtype(key.dtype, jax.dtypes.prng_key) and key.shape == ():
        return key
    if isinstance(key, jax.Array | np.ndarray) and key.dtype == np.uint32 and key.shape == (2,):
        return jax.random.wrap_key_data(jnp.asarray(key))
    raise ConfigurationError(f"plan: key must be a PRNG key (jax.random.key(seed)) or None, got "
                             f"{type(key).__name__} {getattr(key, 'dtype', '')}{getattr(key, 'shape', '')}")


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


def state_checker(robot: Robot, obstacles: Scene | VoxelSet, allowed_contacts, resolution: float):
    """(q (dof,) -> bool (valid: within limits, no collision), the `HostChecker` behind it): against the exact
    primitives of a `Scene` or the voxel cubes of a `VoxelSet` (`check_paths_voxels`' verdicts)."""
    hc = HostChecker(robot, obstacles, allowed_contacts, resolution)
    return (lambda q: bool(hc.is_valid(np.asarray(q, np.float64)))), hc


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
