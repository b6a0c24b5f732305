"""The benchmark's methods: run(index, problem) -> record for the diffusion methods, the OMPL planners
(with their worker pool) and the straight line."""

from __future__ import annotations

import dataclasses
import math
import multiprocessing as mp
import os
import pathlib
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from experiments.evaluation.settings import PLANNER_WAYPOINTS, EvalSettings
from gadget_jax.check import metrics
from gadget_jax.check.device import check_paths
from gadget_jax.check.samples import MAX_SUBSTEPS
from gadget_jax.errors import CheckpointError, ConfigurationError, PlanningError
from gadget_jax.model import checkpoint
from gadget_jax.model.config import to_dict
from gadget_jax.perception.voxels import VoxelSet, scene_voxels
from gadget_jax.robot.arm import Robot, load_robot
from gadget_jax.sampling.cbf import DEFAULT_LAMBDA_CBF, GuideParams
from gadget_jax.sampling.reverse import SamplerConfig, sample_paths, sample_paths_batch
from gadget_jax.scene.files import Problem, parse_problem


def _metric_fields(m: metrics.QueryMetrics, num_waypoints: int) -> dict[str, Any]:
    """The metric fields of a record (d_min: None when undefined or +inf, with the flag d_min_inf)."""
    d = m.d_min
    return {"success": m.success, "collision_intensity": m.collision_intensity, "free_share": m.free_share,
            "num_paths": m.num_paths, "num_free": m.num_free, "num_waypoints": int(num_waypoints),
            "path_length": m.path_length, "d_min": d if d is not None and math.isfinite(d) else None,
            "d_min_inf": d is not None and math.isinf(d)}


def watch_compiles(fn: Callable[[], Any]) -> tuple[Any, int]:
    """(fn(), number of JAX compilation events (tracing, lowering, XLA compile) during the call)."""
    events: list[float] = []

    def listener(event: str, duration: float, **kwargs: Any) -> None:
        if event.startswith(("/jax/core/compile", "/jax/compilation_cache")):
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return out, len(events)


def _guide_kwargs(s: EvalSettings) -> dict[str, float]:
    """The `GuideParams.create` arguments the settings fix (None keeps the library default)."""
    kw = {"eps": s.eps, "alpha_cbf": s.alpha_cbf, "max_step": s.max_step}
    return {k: v for k, v in kw.items() if v is not None}


def gadget_guide(s: EvalSettings, cbf: bool = True) -> GuideParams:
    """GuideParams of GADGET (with or without the CBF term; without it, no self-collision term, end
    relaxation or step smoothing either)."""
    kw = _guide_kwargs(s)
    if cbf:
        kw["lambda_self"] = s.lambda_self
        kw["end_taper"] = s.end_taper
        kw["smooth_width"] = s.smooth_width
        if s.eps_self is not None:
            kw["eps_self"] = s.eps_self
    return GuideParams.create(lambda_cfg=s.lambda_cfg, lambda_cbf=s.lambda_cbf if cbf else 0.0, **kw)


def mpd_guide(s: EvalSettings) -> GuideParams:
    """GuideParams of the MPD baseline: no CFG; alpha = 1, i.e. the pure collision cost
    mean max(0, -h)^2 (no decay condition); the step size and trust region of GADGET's CBF step
    unless `mpd_lambda` is given (the same cost as GADGET's default CBF, alpha = 1, so the same scale)."""
    kw = {**_guide_kwargs(s), "alpha_cbf": 1.0}
    lam = (DEFAULT_LAMBDA_CBF if s.lambda_cbf is None else s.lambda_cbf) if s.mpd_lambda is None else s.mpd_lambda
    return GuideParams.create(lambda_cfg=0.0, lambda_cbf=lam, **kw)


def with_voxel_capacity(mcfg, n_max: int | None):
    """The model config with the encoder (and so the CBF) given `n_max` voxel slots instead of the trained
    `num_points` (None: unchanged). The PointNet is a per-point MLP and a masked max-pool, so its parameters
    do not depend on N: a scene with more surface voxels than the trained N can be seen whole instead of
    subsampled (`gadget_jax.perception.voxels.to_voxel_set`)."""
    if n_max is None or n_max == mcfg.encoder.num_points:
        return mcfg
    if n_max < 1:
        raise ConfigurationError(f"n_max must be >= 1, got {n_max}")
    return dataclasses.replace(mcfg, encoder=dataclasses.replace(mcfg.encoder, num_points=int(n_max)))


def gadget_sampler(mcfg, s: EvalSettings) -> SamplerConfig:
    """GADGET's sampler configuration for a model and the settings (``gadget`` and ``gadget_recover``)."""
    return SamplerConfig(model=mcfg, num_samples=s.samples, num_steps=s.steps, cbf_iters=s.cbf_iters,
                         cbf_substeps=s.cbf_substeps, cbf_last_steps=s.cbf_last_steps, cbf_field=s.cbf_field,
                         cond_only=s.lambda_cfg == 0.0)


def diffusion_method(method: str, robot: Robot, s: EvalSettings) -> tuple[Callable[[int, Problem], dict], dict[str, Any]]:
    """The runner and configuration record of a diffusion method ("gadget", "gadget_nocbf", "mpd").

    Raises:
        CheckpointError: the checkpoint is missing, or an MPD checkpoint has scene conditioning.
    """
    path = s.mpd_checkpoint if method == "mpd" else s.checkpoint
    if method == "mpd" and not pathlib.Path(path).is_dir():
        raise CheckpointError(
            f"--method mpd needs a checkpoint trained without scene conditioning at {path}, which does not exist. "
            f"Train it on the GADGET training data with `python -m experiments.train --data data/train --out {path} "
            f"--preset small --no-scene --p-drop 0` (GPU) or pass --mpd-checkpoint.")
    root, step = checkpoint.resolve(path)
    params, mcfg = checkpoint.load(path)
    mcfg = with_voxel_capacity(mcfg, s.n_max)
    if method == "mpd" and mcfg.scene_conditioning:
        raise CheckpointError(f"{path}: the MPD baseline needs a model without scene conditioning "
                              f"(experiments.train --no-scene), this one is scene-conditioned")
    if method != "mpd" and not mcfg.scene_conditioning:
        raise CheckpointError(f"{path}: GADGET needs a scene-conditioned model, this one has none (an MPD checkpoint?)")
    if method == "gadget":
        cfg, guide = gadget_sampler(mcfg, s), gadget_guide(s)
    elif method == "gadget_nocbf":
        cfg = SamplerConfig(model=mcfg, num_samples=s.samples, num_steps=s.steps, cbf_last_steps=0,
                            cond_only=s.lambda_cfg == 0.0)
        guide = gadget_guide(s, cbf=False)
    else:
        last = math.ceil(s.mpd_guide_fraction * (s.steps or mcfg.diffusion.num_steps))
        cfg = SamplerConfig(model=mcfg, num_samples=s.samples, num_steps=s.steps, cbf_last_steps=last,
                            cbf_iters=s.mpd_guide_iters, cond_only=True)  # MPD has no CFG
        guide = mpd_guide(s)
    n_points = mcfg.encoder.num_points
    base_key = jax.random.key(s.seed)

    def run(index: int, prob: Problem) -> dict[str, Any]:
        voxels, voxelize_s = timed_voxels(prob, n_points)
        key = jax.random.fold_in(base_key, index)

        def once():
            return sample_paths(params, robot, voxels, prob.q_start, prob.q_goal, key, cfg, guide, scene=prob.scene,
                                allowed_contacts=prob.allowed_contacts, resolution=s.resolution)

        return timed_sample_record(once, prob, voxelize_s)

    def run_batch(indices: list[int], probs: list[Problem], query_batch: int) -> list[dict[str, Any]]:
        """Records of `probs` sampled `query_batch` at a time (untimed: see the module docstring)."""
        t0 = time.perf_counter()
        voxels = [scene_voxels(p.scene, n_max=n_points) for p in probs]
        voxelize_s = (time.perf_counter() - t0) / len(probs)
        keys = [jax.random.fold_in(base_key, i) for i in indices]
        results = sample_paths_batch(params, robot, voxels, [p.q_start for p in probs], [p.q_goal for p in probs],
                                     keys, cfg, guide, scenes=[p.scene for p in probs],
                                     allowed_contacts=[p.allowed_contacts for p in probs], resolution=s.resolution,
                                     batch_size=query_batch)
        recs = []
        for res, prob in zip(results, probs):
            rec = _sample_record(res, prob)
            rec.update(time_s=None, timed=False, query_batch=query_batch, batch_sample_s=res.timings.sample_s,
                       check_s=res.timings.check_s, voxelize_s=voxelize_s)
            recs.append(rec)
        return recs

    run.batch = run_batch  # type: ignore[attr-defined]  run_method's --query-batch path
    record = {"kind": "diffusion", "checkpoint": str(path), "checkpoint_step": step, "checkpoint_dir": str(root),
              # cond_only and cbf_prune are execution options (the same samples up to float rounding), like
              # the query batch: kept out of the record so that its config_id stays comparable; cbf_substeps
              # (added in 85a6249) only where it is not 1, so that older records keep their id
              "model": to_dict(mcfg),
              "sampler": {k: v for k, v in dataclasses.asdict(cfg).items()
                          if k not in ("model", "cond_only", "cbf_prune") and not (k == "cbf_substeps" and v == 1)
                          and not (k == "cbf_field" and not v)},  # the field form (2026-12-24) only where it is on
              # the self-collision term (ca13cbf) only where it is on, so that older records keep their id
              "guide": guide_record(guide), "seed": s.seed,
              "key": "fold_in(key(seed), problem index)", "resolution": s.resolution,
              # since f0bcf46 the dense check verifies any segment within a per-path budget (sampler.MAX_SUBSTEPS);
              # records made before rejected every sample with a segment over 64 x resolution (a new config_id)
              "check_budget": f"(T - 1) x {MAX_SUBSTEPS} states per path"}
    return run, record


def guide_record(guide: GuideParams) -> dict[str, float]:
    """The guidance values of a record; lambda_self and eps_self are left out while lambda_self = 0, and
    end_taper and smooth_width while they are 0 (the records made before those terms existed keep their config_id)."""
    d = guide.values()
    if d["lambda_self"] == 0.0:
        del d["lambda_self"], d["eps_self"]
    for k in ("end_taper", "smooth_width"):
        if d[k] == 0.0:
            del d[k]
    return d


def timed_voxels(prob: Problem, n_points: int) -> tuple[VoxelSet, float]:
    """(the problem scene's `scene_voxels` with `n_points` slots, the seconds it took)."""
    t0 = time.perf_counter()
    voxels = scene_voxels(prob.scene, n_max=n_points)
    return voxels, time.perf_counter() - t0


def timed_sample_record(once: Callable[[], Any], prob: Problem, voxelize_s: float) -> dict[str, Any]:
    """The record of a sampling query: `once()` returns its `SampleResult`; T = sampling + check.

    A call that included JIT compilation (new shapes) is timed again by a second, identical call, whose
    result is kept (compile_s: the difference; compiled_in_timed_run: the second call compiled too)."""
    res, compiled = watch_compiles(once)
    compile_s, again = None, 0
    if compiled:
        first = res.timings.sample_s + res.timings.check_s
        res, again = watch_compiles(once)
        compile_s = max(0.0, first - res.timings.sample_s - res.timings.check_s)
    rec = _sample_record(res, prob)
    rec.update(time_s=res.timings.sample_s + res.timings.check_s, sample_s=res.timings.sample_s,
               check_s=res.timings.check_s, voxelize_s=voxelize_s, compile_s=compile_s,
               compiled_in_timed_run=bool(again))
    return rec


def _sample_record(res, prob: Problem) -> dict[str, Any]:
    """The metric fields and status of one query's `SampleResult`."""
    m = metrics.metrics_from_arrays(res.paths, res.valid, res.collision_intensity, res.min_clearance,
                                    prob.q_start, prob.q_goal)
    rec = _metric_fields(m, res.paths.shape[1])
    rec["status"] = "success" if rec["success"] else "no_free_sample"
    # the largest joint-space segment of each sample, rad (a diagnostic of out-and-back spikes; not a metric of the paper)
    seg = np.linalg.norm(np.diff(np.asarray(res.paths, np.float64), axis=1), axis=-1).max(axis=1)
    rec["max_segment_p50"] = float(np.median(seg))
    rec["max_segment_best"] = float(seg[m.best]) if m.best >= 0 else None
    if m.best >= 0:
        rec["_path"] = res.paths[m.best]  # the returned path, to the sidecar (`run_method`)
    return rec


def _check_one(robot: Robot, prob: Problem, path: np.ndarray, resolution: float):
    """Check a (K, dof) polyline on max(PLANNER_WAYPOINTS, K) waypoints of the same polyline."""
    k = max(PLANNER_WAYPOINTS, 1 << (len(path) - 1).bit_length())
    from gadget_jax.planning.ompl import resample_path

    dense = resample_path(path, k)  # K <= k: every vertex kept, the polyline is unchanged
    res = check_paths(robot, prob.scene, dense[None].astype(np.float32), resolution=resolution,
                      allowed_contacts=prob.allowed_contacts)
    return dense, res


def planner_config(method: str, s: EvalSettings) -> dict[str, Any]:
    """The `plan_ompl` arguments of a planner method."""
    if method == "birrt":
        return {"planner": "rrtconnect", "time_limit": s.birrt_time, "simplify": True, "simplify_time": s.simplify_time}
    return {"planner": "bitstar", "time_limit": s.bitstar_time, "simplify": False, "simplify_time": None}


_OMPL_SEEDED: list[bool] = []  # non-empty once this process has seeded OMPL


def plan_problem(robot: Robot, prob: Problem, index: int, method: str, s: EvalSettings) -> dict[str, Any]:
    """Run one OMPL query (host CPU only: safe in a worker process). Returns the raw outcome."""
    kw = planner_config(method, s)
    # OMPL's RNG is process-global: seed it once per process (with the first problem's index, so that worker
    # processes differ), as every committed Bi-RRT and BIT* record was made; `plan_ompl` with a seed per call
    # would make each query reproducible but draw other streams than those records
    seed = None if _OMPL_SEEDED else s.seed * 1_000_003 + index
    _OMPL_SEEDED.append(True)
    t0 = time.perf_counter()
    try:
        from gadget_jax.planning.ompl import plan_ompl

        r = plan_ompl(robot, prob.scene, prob.q_start, prob.q_goal, allowed_contacts=prob.allowed_contacts,
                      resolution=s.resolution, seed=seed, **kw)
    except PlanningError as e:
        return {"index": index, "ok": False, "status": f"error: {e}", "solve_s": time.perf_counter() - t0,
                "simplify_s": 0.0, "path": None, "num_checks": None}
    return {"index": index, "ok": r.success, "status": r.status, "solve_s": r.solve_time, "simplify_s": r.simplify_time,
            "path": None if r.path is None else r.path.tolist(), "num_checks": r.num_checks}


def planner_record(robot: Robot, prob: Problem, out: dict[str, Any], s: EvalSettings) -> dict[str, Any]:
    """A record from `plan_problem`'s outcome: the returned path checked like every other path."""
    rec: dict[str, Any] = {"time_s": out["solve_s"], "solve_s": out["solve_s"], "simplify_s": out["simplify_s"],
                           "num_checks": out["num_checks"], "status": out["status"]}
    if out["path"] is None:
        rec.update(success=False, collision_intensity=None, free_share=0.0, num_paths=0, num_free=0,
                   num_waypoints=None, path_length=None, d_min=None, d_min_inf=False)
        return rec
    path = np.asarray(out["path"], np.float64)
    dense, res = _check_one(robot, prob, path, s.resolution)
    rec.update(_metric_fields(metrics.query_metrics(res, dense[None], prob.q_start, prob.q_goal), len(dense)))
    rec["num_vertices"] = len(path)
    rec["success"] = bool(rec["success"] and out["ok"])
    rec["_path"] = path  # the returned polyline, to the sidecar (`run_method`)
    return rec


def linear_method(robot: Robot, s: EvalSettings) -> tuple[Callable[[int, Problem], dict], dict[str, Any]]:
    """The straight line start -> goal on `PLANNER_WAYPOINTS` waypoints (T = the check time)."""

    def once(prob: Problem) -> tuple[np.ndarray, Any, float]:
        t0 = time.perf_counter()
        w = np.linspace(0.0, 1.0, PLANNER_WAYPOINTS)[:, None]
        qs, qg = np.asarray(prob.q_start, np.float64), np.asarray(prob.q_goal, np.float64)
        path = (1.0 - w) * qs + w * qg
        path[0], path[-1] = qs, qg
        dense, res = _check_one(robot, prob, path, s.resolution)
        return dense, res, time.perf_counter() - t0

    def run(index: int, prob: Problem) -> dict[str, Any]:
        (dense, res, t), compiled = watch_compiles(lambda: once(prob))
        compile_s = None
        if compiled:
            (dense, res, t2), _ = watch_compiles(lambda: once(prob))
            compile_s, t = max(0.0, t - t2), t2
        rec = _metric_fields(metrics.query_metrics(res, dense[None], prob.q_start, prob.q_goal), len(dense))
        rec.update(time_s=t, compile_s=compile_s, status="success" if rec["success"] else "in_collision",
                   _path=dense)
        return rec

    return run, {"kind": "linear", "waypoints": PLANNER_WAYPOINTS, "resolution": s.resolution}


# ---------------------------------------------------------------------------------------------
# Worker pool for the planners (OMPL is single-threaded: one query per core)

_WORKER: dict[str, Any] = {}


def _worker_init(robot_name: str) -> None:
    _WORKER["robot"] = load_robot(robot_name)


def _worker_task(task: tuple[int, dict, str, EvalSettings]) -> dict[str, Any]:
    index, prob, method, s = task
    return plan_problem(_WORKER["robot"], parse_problem(prob), index, method, s)


def planner_outcomes(robot: Robot, problems: list[Problem], todo: list[int], method: str, s: EvalSettings,
                      workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        for i in todo:
            yield plan_problem(robot, problems[i], i, method, s)
        return
    # the workers only plan (HostChecker, MuJoCo C): keep them off the accelerator
    saved = os.environ.get("JAX_PLATFORMS")
    os.environ["JAX_PLATFORMS"] = "cpu"
    try:
        pool = mp.get_context("spawn").Pool(workers, initializer=_worker_init, initargs=(robot.name,))
    finally:
        if saved is None:
            del os.environ["JAX_PLATFORMS"]
        else:
            os.environ["JAX_PLATFORMS"] = saved
    with pool:
        yield from pool.imap_unordered(_worker_task, [(i, problems[i].to_dict(), method, s) for i in todo])


