"""The ``gadget_recover`` method: `gadget_jax.planning.plan.plan` with recovery on (repair, RRTConnect fallback,
shortcutting; `gadget_jax.planning.recovery`), the same checkpoint, sampler setting and key as ``gadget``.

Its record says which stage served the query (``source``: diffusion / repaired / fallback) and the time of
each stage, and the pure planner's outcome on the same samples (``pure_success``, ``pure_time_s``,
``pure_collision_intensity``, ``pure_path_length``: what ``gadget`` records with the same key and setting).
``time_s`` is on the same basis as ``gadget``'s T (sampling + the check of every sample) plus
the recovery stages (repair, fallback, shortcut); the start/goal checks and the voxelisation are recorded
apart (``ends_s``, ``voxelize_s``). The returned path is checked like a planner's (`_check_one`: 0.01 rad,
at least 64 waypoints of the same polyline), independently of the checks inside `plan`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from experiments.evaluation.methods import (
    _check_one,
    _metric_fields,
    diffusion_method,
    gadget_guide,
    gadget_sampler,
    watch_compiles,
    with_voxel_capacity,
)
from experiments.evaluation.settings import EvalSettings
from gadget_jax.check import metrics
from gadget_jax.model import checkpoint
from gadget_jax.planning.plan import GadgetModel, plan
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.files import Problem

STAGE_KEYS = ("sample_s", "check_s", "repair_s", "fallback_s", "shortcut_s")


def recover_method(robot: Robot, s: EvalSettings) -> tuple[Callable[[int, Problem], dict], dict[str, Any]]:
    """The runner and configuration record of ``gadget_recover`` (GADGET's configuration plus recovery's)."""
    _, gadget_record = diffusion_method("gadget", robot, s)  # validates the checkpoint; the shared part of the id
    params, mcfg = checkpoint.load(s.checkpoint)
    mcfg = with_voxel_capacity(mcfg, s.n_max)
    model = GadgetModel(params=params, cfg=mcfg)
    cfg, guide, rcfg = gadget_sampler(mcfg, s), gadget_guide(s), RecoveryConfig()
    base_key = jax.random.key(s.seed)

    def run(index: int, prob: Problem) -> dict[str, Any]:
        key = jax.random.fold_in(base_key, index)

        def once():
            return plan(robot, prob.scene, prob.q_start, prob.q_goal, model=model, cfg=cfg, guide=guide, key=key,
                        allowed_contacts=prob.allowed_contacts, resolution=s.resolution, recover=True,
                        time_budget=s.recover_budget, recovery=rcfg)

        res, compiled = watch_compiles(once)
        compile_s = None
        if compiled:  # JIT compilation inside the call (new shapes): time a second, identical call
            first = res.timings["total_s"]
            res, _ = watch_compiles(once)
            compile_s = max(0.0, first - res.timings["total_s"])
        stages = {k: res.timings.get(k, 0.0) for k in STAGE_KEYS}
        rec: dict[str, Any] = {"time_s": sum(stages.values()), **stages, "ends_s": res.timings["ends_s"],
                               "voxelize_s": res.timings["voxelize_s"], "total_s": res.timings["total_s"],
                               "compile_s": compile_s, "source": res.source, "message": res.message,
                               "num_free_samples": None if res.samples is None else int(res.samples.valid.sum())}
        if res.samples is not None:  # the pure planner's outcome: the same samples as `gadget` (same key and setting)
            smp = res.samples
            rec.update(pure_success=bool(smp.best >= 0), pure_time_s=stages["sample_s"] + stages["check_s"],
                       pure_collision_intensity=float(np.mean(smp.collision_intensity)),
                       pure_path_length=float(smp.path_length[smp.best]) if smp.best >= 0 else None)
        if res.path is None:
            rec.update(success=False, status=res.status.value, collision_intensity=None, free_share=0.0, num_paths=0,
                       num_free=0, num_waypoints=None, path_length=None, d_min=None, d_min_inf=False)
            return rec
        dense, chk = _check_one(robot, prob, res.path, s.resolution)
        rec.update(_metric_fields(metrics.query_metrics(chk, dense[None], prob.q_start, prob.q_goal), len(dense)))
        rec["status"] = "success" if rec["success"] else "claimed_success_failed_check"
        rec["num_vertices"] = len(res.path)
        rec["_path"] = res.path  # the returned path, to the sidecar (`run_method`)
        return rec

    record = {**gadget_record, "kind": "gadget_recover", "recovery": dataclasses.asdict(rcfg),
              "time_budget": s.recover_budget}
    return run, record
