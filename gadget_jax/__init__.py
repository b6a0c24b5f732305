"""gadget_jax: GADGET (diffusion-guided, environment-aware trajectory generation) in JAX/Flax.

Subpackages by layer (a lower one never imports a higher one; docs/ARCHITECTURE.md):
`robot -> scene -> perception -> check -> model -> sampling -> planning`, with `baselines` and `sim`
beside `planning`. The public names below are re-exported lazily (PEP 562), so `import gadget_jax`
stays fast and OMPL/mink load only when a planner or IK function is first used.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_EXPORTS = {
    "errors": ("GadgetError", "RobotError", "ConfigurationError", "SceneError", "PlanningError", "CheckpointError",
               "RenderError"),
    "robot.arm": ("Robot", "ROBOT_NAMES", "load_robot", "fk_bodies", "fk_spheres", "fk_spheres_mjx", "fk_tcp",
                  "validate_configs", "random_configs"),
    "robot.ik": ("solve_ik",),
    "scene.primitives": ("Scene", "Sphere", "Box", "Cylinder"),
    "scene.files": ("Problem", "load_scene", "save_scene", "parse_scene", "load_problems", "save_problems"),
    "scene.arrays": ("SceneArrays", "scene_arrays"),
    "scene.mjcf": ("scene_model",),
    "scene.generate": ("FAMILIES", "GoalRegion", "generate_scene", "generate_scene_with_regions", "goal_regions"),
    "perception.voxels": ("VoxelGrid", "VoxelSet", "DEFAULT_GRID", "scene_voxels", "voxels_from_mesh",
                          "voxels_from_points", "to_voxel_set", "occupancy_to_voxel_set", "TARGET",
                          "mark_target_box"),
    "perception.cameras": ("CameraConfig", "RigConfig", "DEFAULT_RIG"),
    "perception.carving": ("carve", "carve_scene", "carved_voxels"),
    "perception.sensed": ("PointCloud", "DepthImages", "sensed_voxels"),
    "perception.noise": ("DepthNoiseConfig", "noisy_depth", "D435", "KINECT_V1", "CLEAN"),
    "perception.twin": ("ee_camera", "scan_configurations", "scan", "merge_boxes", "twin_scene"),
    "check.device": ("CheckResult", "check_paths", "state_distances"),
    "check.host": ("HostChecker",),
    "check.reference": ("check_states_mjx", "reference_check"),
    "check.samples": ("check_samples",),
    "model.config": ("ModelConfig", "EncoderConfig", "DenoiserConfig", "DiffusionConfig", "TrainConfig"),
    "model.network": ("GadgetNet", "init_params"),
    "model.schedule": ("make_schedule", "q_sample", "posterior_mean_from_eps", "posterior_variance"),
    "model.normalize": ("normalize", "unnormalize", "pin_ends"),
    "model.train": ("TrainState", "train_step"),
    "model.checkpoint": ("load",),
    "model.data": ("load_shards",),
    "sampling.cbf": ("GuideParams", "cbf_loss", "cbf_barrier", "cbf_grad", "clip_step"),
    "sampling.reverse": ("SamplerConfig", "SampleResult", "sample_paths", "sample_paths_batch", "denoise",
                         "denoise_batch", "respaced_schedule"),
    "sampling.device_plan": ("SampleChoice", "DeviceScene", "DevicePlan", "device_plan"),
    "sampling.device_batch": ("shard_queries", "device_plan_batch"),
    "check.certify": ("Certificate", "certify_path", "CERT_EPS"),
    "planning.plan": ("plan", "GadgetModel", "load_model", "DEFAULT_CHECKPOINT", "prepare_scene", "warmup"),
    "planning.result": ("PlanStatus", "GadgetPlan"),
    "planning.batch": ("plan_batch", "warmup_batch"),
    "planning.recovery": ("RecoveryConfig",),
    "planning.ompl": ("PlanResult", "plan_ompl", "resample_path", "path_length"),
    "planning.problems": ("sample_problem", "grasp_contacts"),
    "baselines.mpnet": ("MPNetConfig", "MPNet"),
    "baselines.mpnet_plan": ("MPNetPlannerConfig", "MPNetPlan", "plan_mpnet"),
    "baselines.dp3": ("DP3Config", "DP3", "sample_dp3"),
    "baselines.registry": ("load_baseline",),
    "sim.timing": ("Trajectory", "time_parameterise", "joint_limits"),
    "sim.execution": ("ExecutionResult", "execution_model", "execute"),
    "sim.render": ("RenderCamera", "render_path", "render_frames"),
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'gadget_jax' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"gadget_jax.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
