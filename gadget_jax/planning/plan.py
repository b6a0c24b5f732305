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
import functools
import os
import pathlib
import time

import jax

from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.errors import ConfigurationError
from gadget_jax.model import checkpoint
from gadget_jax.model.config import ModelConfig
from gadget_jax.perception.voxels import VoxelSet
from gadget_jax.planning import stages
from gadget_jax.planning.query import prepare_query, state_checker
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.planning.result import GadgetPlan, PlanStatus, outcome, path_clearance, path_length
from gadget_jax.robot.arm import Robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.primitives import Scene

__all__ = ["DEFAULT_CHECKPOINT", "GadgetModel", "GadgetPlan", "PlanStatus", "load_model", "path_clearance",
           "path_length", "plan"]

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
    if not isinstance(model, GadgetModel):
        raise ConfigurationError(f"plan: model must be a GadgetModel (gj.load_model(path)), got {type(model).__name__}")
    query = prepare_query(robot, scene_or_voxels, q_start, q_goal, goal_pose, model_cfg=model.cfg, cfg=cfg,
                          guide=guide, key=key, allowed_contacts=allowed_contacts, resolution=resolution,
                          ik_restarts=ik_restarts, voxels=voxels, check=check, recover=recover,
                          time_budget=time_budget, recovery=recovery, t0=t0)
    timings = stages.new_timings(recover)
    t = time.perf_counter()
    is_valid, hc = state_checker(robot, query.obstacles, allowed_contacts, resolution)
    done = functools.partial(outcome, t0, timings, hc, query.q_start)
    key, qg, failure = stages.ends(query, is_valid, timings, t)
    if failure is not None:
        return done(*failure, qg)
    voxels = stages.encoder_input(query, model.cfg.encoder.num_points, timings)
    res = stages.sample(query, model.params, voxels, qg, key, timings)
    if res.best >= 0:
        msg = stages.valid_message(res)
        if not (recover and hc is not None):
            return done(PlanStatus.SUCCESS, msg, qg, res)
        kept = stages.finish_diffusion(query, hc, res, qg, key, timings)
        if kept is not None:
            path, i = kept
            note = "" if i == res.best else f"; sample {i}: the shorter valid ones failed the host check"
            shortcut = "; shortcut" if query.recovery.shortcut else ""
            return done(PlanStatus.SUCCESS, msg + note + shortcut, qg, res, path, "diffusion")
        return stages.recover(query, hc, res, qg, key, timings, done, f"{msg}, but none passed the host check")
    none_valid = f"none of the {len(res.valid)} samples is collision-free"
    if not recover:
        return done(PlanStatus.NO_VALID_SAMPLE, none_valid, qg, res)
    if hc is None:
        return done(PlanStatus.NO_VALID_SAMPLE, none_valid + " (recovery needs a Scene: voxel input has no exact "
                                                             "scene to plan in)", qg, res)
    return stages.recover(query, hc, res, qg, key, timings, done, none_valid)
