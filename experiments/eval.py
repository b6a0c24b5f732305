"""The paper's benchmark (GADGET Table 1): Bi-RRT, BIT*, MPD and GADGET with and without CBF.

    python -m experiments.eval --robot panda --env all --method gadget,gadget_nocbf,birrt,bitstar,mpd --n 1000
    python -m experiments.eval --robot panda --env shelf --n 20                 # CPU smoke, minutes
    python -m experiments.eval --robot ur5                                      # zero-shot, env = spheres
    python -m experiments.eval --robot panda --problems my_scenes/ --name mine  # user problems

Problems: ``--env`` picks the held-out sets ``data/testsets/<robot>_<env>.json`` (the first ``--n``);
``--problems PATH`` takes any problem file or folder in the foundation's format instead.

Methods (``--method``, comma-separated; default all but ``linear``):

* ``gadget``: the checkpoint (``--checkpoint``) with CFG (``--lambda-cfg``) and CBF shaping
  (``--lambda-cbf``, ``--eps``, ``--alpha-cbf``, ``--max-step``; defaults: those of
  `gadget_jax.guidance`) at the last ``--cbf-last-steps`` reverse steps (``all`` = every step, as in
  the paper) with ``--cbf-iters`` gradient iterations each (defaults: `SamplerConfig.recommended`,
  chosen on the validation sets), ``--samples`` paths per query. ``--settings FILE`` takes all of
  these from a sweep's ``best.json`` (`experiments.sweep_guidance`).
* ``gadget_nocbf``: the same without CBF (lambda_cbf = 0, and the CBF term is not computed at all).
* ``mpd``: Motion Planning Diffusion (Carvalho et al. 2023): the same denoiser family trained on the
  same data without scene conditioning (``--mpd-checkpoint``, ``experiments.train --no-scene``), no
  CFG, and collision-cost guidance of the DDPM mean in the last ``ceil(--mpd-guide-fraction * steps)``
  reverse steps, ``--mpd-guide-iters`` gradient steps each (MPD's ``t_start_guide`` = 25 % and
  ``n_guide_steps`` = 5). The cost is the sampler's barrier penalty with alpha = 1, i.e. the
  squared hinge ``mean max(0, (eps + r_l + r_vox)^2 - ||c_l - p_o||^2)^2`` over robot spheres and
  scene voxels: a pure collision cost, no decay condition; step size and trust region as GADGET's
  (``--mpd-lambda`` overrides the step size).
* ``birrt``: OMPL RRTConnect (the expert that made the training data), ``--birrt-time`` s cap, then
  OMPL's simplifier (``--simplify-time``; default: `simplifyMax`, as for the training data).
  T = solve time; the simplification time is reported separately; PL is the simplified path's.
* ``bitstar``: OMPL BIT*, capped at ``--bitstar-time`` = 1 s (anytime: it uses the whole budget),
  success = an exact solution within the cap, no extra simplification.
* ``linear``: the straight joint-space line from start to goal (a trivial baseline).

Metrics: `gadget_jax.metrics` (definitions there and in docs/EVAL.md). Every path is checked with
`gadget_jax.collision.check_paths` rules at 0.01 rad: the diffusion samples by `sample_paths`'
batched check, a planner's returned path resampled to ``max(64, K)`` waypoints on the same polyline
(so CI counts 64 waypoints per planner path, like one diffusion sample).

Timing: wall clock (`time.perf_counter`). Diffusion T = sampling (encoder + reverse process,
synchronised) + the batched check of all samples, i.e. the time until the first free trajectory is
known; scene voxelisation is recorded separately (``voxelize_s``). JIT compilation is excluded: a
query during which JAX compiled anything (new shapes: scene capacity, check substeps; seen through
`jax.monitoring` compile events) is run again with the same key, and the first run's extra time is
recorded as ``compile_s``. Planner T = OMPL's solve time.
On a failure T is the time spent (``time_s`` with ``success`` false); the paper's T is over successes.

Throughput (``--query-batch Q``, diffusion methods; for GPUs, where one query leaves the device idle):
problems from index ``--timed-first`` on (default 100) run Q at a time (`sample_paths_batch`: the
same samples up to float rounding, each query checked as alone). Their records carry ``timed``
false, ``time_s`` null and the amortised ``batch_sample_s``: T statistics (the table's T, p50, p95)
come from the first ``--timed-first`` problems, run one query at a time; SR, CI, PL, d_min from all.

Output, under ``--out`` (default ``results/eval``):

* ``<robot>_<env>/<method>.jsonl``: one JSON record per problem, appended and fsynced line by line.
  A rerun skips the problems already there (a killed run resumes; a truncated last line is dropped);
  records made with another configuration, or timed on another device (``device``: the JAX device
  for diffusion, the host CPU for planners), stop the run (``--fresh`` starts over).
* ``summary_<robot>.json``: per environment and method the aggregate (`metrics.aggregate`), the
  configuration, devices and timing method; merged with what earlier runs wrote.
* ``table_<robot>.md``: the paper's layout (T, CI, PL, SR per environment) and a second table
  (d_min, free-sample share, T p50/p95, T over all queries, compile time).
* ``bars_<robot>.png``: SR and CI per method and environment.
* ``table_robots.md``: the spheres results of every robot summarised in the same ``--out`` (zero-shot
  transfer of the Panda model) beside the paper's SR, once two robots have results.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import multiprocessing as mp
import os
import pathlib
import platform
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import jax
import numpy as np

from experiments.machine import cpu_model
from experiments.plan import last_steps_arg
from gadget_jax import checkpoint, metrics
from gadget_jax.collision import check_paths
from gadget_jax.config import to_dict
from gadget_jax.errors import CheckpointError, ConfigurationError, GadgetError, PlanningError
from gadget_jax.guidance import DEFAULT_LAMBDA_CBF, GuideParams
from gadget_jax.robot import ROBOT_NAMES, Robot, load_robot
from gadget_jax.sampler import (
    MAX_SUBSTEPS,
    RECOMMENDED_CBF_ITERS,
    RECOMMENDED_CBF_LAST_STEPS,
    RECOMMENDED_CBF_SUBSTEPS,
    RECOMMENDED_LAMBDA_CFG,
    SamplerConfig,
    sample_paths,
    sample_paths_batch,
)
from gadget_jax.scene import Problem, atomic_write_text, load_problems, parse_problem
from gadget_jax.voxels import scene_voxels

ENVS = ("spheres", "bin", "shelf")
METHODS = ("gadget", "gadget_nocbf", "mpd", "birrt", "bitstar", "linear")
DEFAULT_METHODS = ("gadget", "gadget_nocbf", "mpd", "birrt", "bitstar")
DIFFUSION_METHODS = ("gadget", "gadget_nocbf", "mpd")
PLANNER_METHODS = ("birrt", "bitstar")
LABELS = {"gadget": "GADGET", "gadget_nocbf": "GADGET w/o CBF", "mpd": "MPD", "birrt": "Bi-RRT",
          "bitstar": "BIT*", "linear": "straight line"}
TESTSETS = pathlib.Path("data/testsets")
DEFAULT_CHECKPOINT = pathlib.Path("checkpoints/gadget_panda")
DEFAULT_MPD_CHECKPOINT = pathlib.Path("checkpoints/mpd_panda")
PLANNER_WAYPOINTS = 64  # a planner path is checked on at least this many waypoints (CI denominator)
# GADGET with CBF, paper Table 1 (Panda): spheres / bin / shelf
PAPER = {"spheres": {"sr": 95.5, "ci": 8.2, "time": 0.59, "path_length": 8.3},
         "bin": {"sr": 92.2, "ci": 4.6, "time": 0.60, "path_length": 8.7},
         "shelf": {"sr": 80.1, "ci": 5.9, "time": 0.77, "path_length": 8.7}}
# GADGET with CBF, paper's cross-robot results (spheres scenes, model trained on the Panda only): SR [%]
PAPER_ROBOTS_SR = {"panda": 95.5, "gen3_7dof": 97.7, "gen3_6dof": 97.9, "ur5": 89.7}


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """Everything that defines the records (a change makes existing records incompatible)."""

    samples: int = 30
    seed: int = 0
    steps: int | None = None  # reverse steps (None = the K training steps)
    lambda_cfg: float = RECOMMENDED_LAMBDA_CFG
    lambda_cbf: float | None = None  # None = guidance.DEFAULT_LAMBDA_CBF
    eps: float | None = None  # None: the `GuideParams.create` defaults, for these four
    alpha_cbf: float | None = None
    max_step: float | None = None
    lambda_self: float = 0.0  # GADGET's self-collision barrier weight (0 = off, the paper; guidance module docstring)
    eps_self: float | None = None  # its margin, m (None = guidance.DEFAULT_EPS_SELF)
    end_taper: float = 0.0  # GADGET's end relaxation of the barrier, waypoints (0 = off, the paper; guidance docstring)
    smooth_width: float = 0.0  # GADGET's CBF step spread over neighbouring waypoints (0 = off, the paper; guidance.smooth_step)
    cbf_iters: int = RECOMMENDED_CBF_ITERS
    cbf_substeps: int = RECOMMENDED_CBF_SUBSTEPS  # GADGET's barrier states per segment (1 = the waypoints only, the paper)
    cbf_last_steps: int | None = RECOMMENDED_CBF_LAST_STEPS  # GADGET's CBF only at the last this many steps (None = every step)
    mpd_lambda: float | None = None  # None = the GADGET CBF's lambda_cbf (see `mpd_guide`)
    mpd_guide_fraction: float = 0.25
    mpd_guide_iters: int = 5
    birrt_time: float = 10.0
    bitstar_time: float = 1.0
    simplify_time: float | None = None  # None = OMPL simplifyMax
    resolution: float = 0.01
    checkpoint: str = str(DEFAULT_CHECKPOINT)
    mpd_checkpoint: str = str(DEFAULT_MPD_CHECKPOINT)


# ---------------------------------------------------------------------------------------------
# Per-problem records: JSONL, appended atomically per line, resumable


def read_records(path: pathlib.Path, repair: bool = False) -> list[dict[str, Any]]:
    """Records of a JSONL file; a torn last line (a kill mid-write) is dropped.

    Args:
        path: the file (missing = no records).
        repair: also fix the file for appending: cut a torn last line off, or end a complete last
            record that lacks its newline.

    Raises:
        GadgetError: a line that is not JSON before the last one (corruption, not a torn write).
    """
    if not path.exists():
        return []
    data = path.read_bytes()
    records: list[dict[str, Any]] = []
    pos, torn, unterminated = 0, False, False
    while pos < len(data):
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl
        line = data[pos:end]
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as e:
                if data[end:].strip():
                    raise GadgetError(f"{path}: byte {pos} starts a line that is not JSON ({e}) and more lines "
                                      f"follow: the file is corrupt") from e
                torn = True
                break
        if nl < 0:
            unterminated = bool(line.strip())
            pos = len(data)
            break
        pos = nl + 1
    if repair and (torn or unterminated):
        with path.open("r+b") as f:
            if torn:
                f.truncate(pos)
            else:
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
            f.flush()
            os.fsync(f.fileno())
    return records


def append_record(path: pathlib.Path, record: dict[str, Any]) -> None:
    """Append one record as a JSON line (non-finite floats as null), flushed and fsynced."""
    line = json.dumps(metrics.json_safe(record), separators=(",", ":"), allow_nan=False) + "\n"
    with path.open("a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


LOCATION_KEYS = ("checkpoint_dir",)  # where a clone keeps its files, not what they hold: out of the id


def config_id(config: dict[str, Any]) -> str:
    """Short stable hash of a method's configuration (recorded in every record), without the
    location-only fields (`LOCATION_KEYS`): records resume in any clone of the repository."""
    return legacy_config_id({k: v for k, v in config.items() if k not in LOCATION_KEYS})


def legacy_config_id(config: dict[str, Any]) -> str:
    """The id of records made before session 5, which also hashed the absolute checkpoint folder;
    `run_method` still resumes those (in the clone that made them)."""
    return hashlib.sha256(json.dumps(metrics.json_safe(config), sort_keys=True).encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------------------------
# Methods: run(index, problem) -> record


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
    if method == "mpd" and mcfg.scene_conditioning:
        raise CheckpointError(f"{path}: the MPD baseline needs a model without scene conditioning "
                              f"(experiments.train --no-scene), this one is scene-conditioned")
    if method != "mpd" and not mcfg.scene_conditioning:
        raise CheckpointError(f"{path}: GADGET needs a scene-conditioned model, this one has none (an MPD checkpoint?)")
    if method == "gadget":
        cfg = SamplerConfig(model=mcfg, num_samples=s.samples, num_steps=s.steps, cbf_iters=s.cbf_iters,
                            cbf_substeps=s.cbf_substeps, cbf_last_steps=s.cbf_last_steps, cond_only=s.lambda_cfg == 0.0)
        guide = gadget_guide(s)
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
        t0 = time.perf_counter()
        voxels = scene_voxels(prob.scene, n_max=n_points)
        voxelize_s = time.perf_counter() - t0
        key = jax.random.fold_in(base_key, index)

        def once():
            return sample_paths(params, robot, voxels, prob.q_start, prob.q_goal, key, cfg, guide, scene=prob.scene,
                                allowed_contacts=prob.allowed_contacts, resolution=s.resolution)

        res, compiled = watch_compiles(once)
        compile_s, again = None, 0
        if compiled:  # the run included JIT compilation (new shapes): time a second, identical run
            first = res.timings.sample_s + res.timings.check_s
            res, again = watch_compiles(once)
            compile_s = max(0.0, first - res.timings.sample_s - res.timings.check_s)
        rec = _sample_record(res, prob)
        rec.update(time_s=res.timings.sample_s + res.timings.check_s, sample_s=res.timings.sample_s,
                   check_s=res.timings.check_s, voxelize_s=voxelize_s, compile_s=compile_s,
                   compiled_in_timed_run=bool(again))
        return rec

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
              # (added in session 7) only where it is not 1, so that older records keep their id
              "model": to_dict(mcfg),
              "sampler": {k: v for k, v in dataclasses.asdict(cfg).items()
                          if k not in ("model", "cond_only", "cbf_prune") and not (k == "cbf_substeps" and v == 1)},
              # the self-collision term (session 9) only where it is on, so that older records keep their id
              "guide": guide_record(guide), "seed": s.seed,
              "key": "fold_in(key(seed), problem index)", "resolution": s.resolution,
              # session 8: the dense check verifies any segment within a per-path budget (sampler.MAX_SUBSTEPS);
              # records made before rejected every sample with a segment over 64 x resolution (a new config_id)
              "check_budget": f"(T - 1) x {MAX_SUBSTEPS} states per path"}
    return run, record


def guide_record(guide: GuideParams) -> dict[str, float]:
    """The guidance values of a record; lambda_self and eps_self are left out while lambda_self = 0, and
    end_taper and smooth_width while they are 0 (the records made before those terms existed keep their config_id)."""
    d = {k: float(v) for k, v in dataclasses.asdict(guide).items()}
    if d["lambda_self"] == 0.0:
        del d["lambda_self"], d["eps_self"]
    for k in ("end_taper", "smooth_width"):
        if d[k] == 0.0:
            del d[k]
    return d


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
    return rec


def _check_one(robot: Robot, prob: Problem, path: np.ndarray, resolution: float):
    """Check a (K, dof) polyline on max(PLANNER_WAYPOINTS, K) waypoints of the same polyline."""
    k = max(PLANNER_WAYPOINTS, 1 << (len(path) - 1).bit_length())
    from gadget_jax.planners import resample_path  # OMPL is imported only for the planner methods

    dense = resample_path(path, k)  # K <= k: every vertex kept, the polyline is unchanged
    res = check_paths(robot, prob.scene, dense[None].astype(np.float32), resolution=resolution,
                      allowed_contacts=prob.allowed_contacts, batch_size=1)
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
    # OMPL's RNG is process-global and takes a seed only before its first draw: seed it once per
    # process (with the first problem's index, so that worker processes differ)
    seed = None if _OMPL_SEEDED else s.seed * 1_000_003 + index
    _OMPL_SEEDED.append(True)
    t0 = time.perf_counter()
    try:
        from gadget_jax.planners import plan_ompl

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
        rec.update(time_s=t, compile_s=compile_s, status="success" if rec["success"] else "in_collision")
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


def _planner_outcomes(robot: Robot, problems: list[Problem], todo: list[int], method: str, s: EvalSettings,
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


# ---------------------------------------------------------------------------------------------
# Running a method on a problem set


def run_method(method: str, robot: Robot, problems: list[Problem], out_dir: pathlib.Path, s: EvalSettings, *,
               set_id: str, workers: int = 1, fresh: bool = False, progress: bool = True,
               stop_after: int | None = None, query_batch: int = 1, timed_first: int = 100,
               restart_stale: bool = False) -> dict[str, Any]:
    """Evaluate one method on `problems`, appending to ``out_dir/<method>.jsonl``; resumes.

    Args:
        method: one of `METHODS`.
        robot: the deployed arm.
        problems: the problem set (record i is problem i).
        out_dir: the environment's results folder.
        s: settings.
        set_id: identifies the problem set (file hash): records of another set are not mixed in.
        workers: processes for the planners.
        fresh: delete existing records first.
        restart_stale: existing records made with another configuration or problem set are moved aside
            (to ``<method>.<their config_id>.stale.jsonl``) and the run starts over, instead of an error.
        progress: print progress.
        stop_after: stop after this many new records (tests: a simulated kill).
        query_batch: diffusion methods: problems with index >= `timed_first` run this many at a time
            (throughput; untimed records, module docstring); 1 = every query alone and timed.
        timed_first: see `query_batch`.

    Returns:
        The method's configuration record (for the summary).

    Raises:
        GadgetError: existing records with another configuration or problem set, or a corrupt file.
    """
    if method not in METHODS:
        raise ConfigurationError(f"unknown method {method!r}; allowed: {METHODS}")
    if query_batch < 1 or timed_first < 0:
        raise ConfigurationError(f"query_batch must be >= 1 and timed_first >= 0, got {query_batch}, {timed_first}")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{method}.jsonl"
    if fresh and path.exists():
        path.unlink()
    if method in DIFFUSION_METHODS:
        runner, config = diffusion_method(method, robot, s)
    elif method == "linear":
        runner, config = linear_method(robot, s)
    else:
        runner, config = None, {"kind": "ompl", **planner_config(method, s), "seed": s.seed,
                                "seed_rule": "OMPL's global RNG seeded once per process with seed * 1000003 + its first problem index "
                                "(so planner runs are not reproducible query by query)", "resolution": s.resolution,
                                # session 11: HostChecker checks motions in vectorised chunks (the same verdicts,
                                # 2-5x faster on box scenes): time-capped planners find more, so a new config_id
                                "checker": "vectorised motions"}
    config = {"method": method, "robot": robot.name, "problem_set": set_id, **config}
    cid = config_id(config)
    accepted = (cid, legacy_config_id(config))
    done = read_records(path, repair=True)
    stale = next((r.get("config_id") for r in done if r.get("config_id") not in accepted), None)
    if stale is not None and restart_stale:
        aside = out_dir / f"{method}.{stale}.stale.jsonl"
        os.replace(path, aside)  # kept, not deleted: a stale set is still a result of its own configuration
        if progress:
            print(f"[eval] {path}: records of another configuration ({stale}) moved to {aside.name}; starting over")
        done = []
    for r in done:
        if r.get("config_id") not in accepted:
            raise GadgetError(f"{path} holds records made with another configuration or problem set "
                              f"({r.get('config_id')} != {cid}); rerun with --fresh or another --out")
    have = {r["index"] for r in done}
    todo = [i for i in range(len(problems)) if i not in have]
    if stop_after is not None:
        todo = todo[:stop_after]
    device = device_tag(method)
    other = sorted({str(r.get("device")) for r in done} - {device})
    if todo and other:  # timings of two machines must not mix in one row
        raise GadgetError(f"{path} holds records timed on {other}, this run is on {device!r}; use --fresh or "
                          f"another --out (or --aggregate-only to summarise them)")
    if progress:
        print(f"[eval] {out_dir.name}/{method}: {len(have)} done, {len(todo)} to run", flush=True)
    t0, k = time.perf_counter(), 0

    def emit(i: int, rec: dict[str, Any]) -> None:
        nonlocal k
        rec = {"index": i, "name": problems[i].name, "method": method, "config_id": cid, "device": device, **rec}
        append_record(path, rec)
        k += 1
        if progress and (k % 10 == 0 or k == len(todo)):
            print(f"[eval] {out_dir.name}/{method}: {k}/{len(todo)} ({time.perf_counter() - t0:.0f} s)", flush=True)

    if runner is not None:
        batch = query_batch > 1 and hasattr(runner, "batch")
        single = [i for i in todo if i < timed_first] if batch else todo
        batched = [i for i in todo if i >= timed_first] if batch else []
        for i in single:
            emit(i, runner(i, problems[i]))
        for lo in range(0, len(batched), query_batch):
            idx = batched[lo:lo + query_batch]
            for i, rec in zip(idx, runner.batch(idx, [problems[i] for i in idx], query_batch)):
                emit(i, rec)
    else:
        for outcome in _planner_outcomes(robot, problems, todo, method, s, workers):
            i = outcome["index"]
            emit(i, planner_record(robot, problems[i], outcome, s))
    return config


def load_method_records(out_dir: pathlib.Path, method: str, n: int) -> list[dict[str, Any]]:
    """The records of problems 0..n-1 (first record per index), sorted by index."""
    by_index: dict[int, dict] = {}
    for r in read_records(out_dir / f"{method}.jsonl"):
        if r["index"] < n:
            by_index.setdefault(r["index"], r)
    return [by_index[i] for i in sorted(by_index)]


def summarize_method(records: list[dict[str, Any]]) -> dict[str, Any]:
    """`metrics.aggregate` plus the timing breakdown of a method's records."""
    agg = metrics.aggregate(records)
    agg["n_timed"] = sum(1 for r in records if r.get("timed", True))
    for key in ("sample_s", "check_s", "voxelize_s", "solve_s", "simplify_s"):
        vals = [r.get(key) for r in records if r.get(key) is not None and r.get("timed", True)]
        if vals:
            agg[key] = metrics.summarize(vals)
    comp = [r["compile_s"] for r in records if r.get("compile_s") is not None]
    agg["compile_s"] = {"count": len(comp), "total": float(sum(comp)), "first": comp[0] if comp else None}
    agg["d_min_inf"] = sum(1 for r in records if r["success"] and r.get("d_min_inf"))
    agg["timed_on"] = sorted({r["device"] for r in records if r.get("device")})  # from the records, not this run
    return agg


# ---------------------------------------------------------------------------------------------
# Summary, tables, chart


def devices_record() -> dict[str, Any]:
    """Accelerator (jax.devices()) and host CPU of this run."""
    devs = jax.devices()
    return {"jax_backend": jax.default_backend(), "jax_devices": [d.device_kind for d in devs],
            "jax_version": jax.__version__, "cpu": cpu_model(), "cpu_count": os.cpu_count(), "host": platform.node()}


def device_tag(method: str) -> str:
    """What a method's timings depend on: the JAX device for the diffusion methods, the host CPU for
    the planners (and the straight line, whose check runs on the JAX device too)."""
    d = devices_record()
    cpu = f"{d['cpu']} x{d['cpu_count']}"
    jx = f"{d['jax_devices'][0]} ({d['jax_backend']})"
    return jx if method in DIFFUSION_METHODS else cpu if method in PLANNER_METHODS else f"{jx}, {cpu}"


TIMING_METHOD = ("wall clock (time.perf_counter). Diffusion: T = sampling (encoder + reverse process, "
                 "block_until_ready) + batched check of all samples, after JIT compilation (a query during which JAX "
                 "compiled is run again with the same key; compile_s = first - second); voxelisation separate. Planners: "
                 "T = OMPL solve() time; simplification separate. Failures: time spent. T statistics over successes.")


def _fmt(x: float | None, scale: float = 1.0, digits: int = 2) -> str:
    return "-" if x is None else f"{x * scale:.{digits}f}"


def _pm(st: dict[str, Any], scale: float = 1.0, digits: int = 2) -> str:
    if not st or st.get("mean") is None:
        return "-"
    return f"{st['mean'] * scale:.{digits}f} ± {st['std'] * scale:.{digits}f}"


def _sr95(a: dict[str, Any]) -> str:
    """The Wilson interval of an aggregate's SR as "lo-hi" in %, or "-"."""
    ci95 = a.get("sr_ci95")
    return "-" if not ci95 else f"{100 * ci95[0]:.1f}-{100 * ci95[1]:.1f}"


def render_tables(summary: dict[str, Any]) -> str:
    """Markdown: the paper's layout, then the extra metrics."""
    envs = [e for e in summary["envs"]]
    methods = [m for m in METHODS if any(m in summary["envs"][e]["methods"] for e in envs)]
    robot = summary["robot"]
    out = [f"# Benchmark: {robot}", "",
           "T [s] (mean ± std over successes), CI [%] (waypoints in collision), PL [rad] (returned path, mean ± std "
           "over successes), SR [%]. n = problems per environment.", ""]
    head = "| method | " + " | ".join(f"{e} T [s] | {e} CI [%] | {e} PL [rad] | {e} SR [%]" for e in envs) + " |"
    out += [head, "|" + " --- |" * (1 + 4 * len(envs))]
    for m in methods:
        cells = []
        for e in envs:
            a = summary["envs"][e]["methods"].get(m, {}).get("aggregate")
            if a is None:
                cells += ["-"] * 4
                continue
            cells += [_pm(a["time"]), _fmt(a["ci"], 100, 1), _pm(a["path_length"], 1, 1), _fmt(a["sr"], 100, 1)]
        out.append(f"| {LABELS[m]} | " + " | ".join(cells) + " |")
    if robot == "panda" and any(e in PAPER for e in envs):
        cells = []
        for e in envs:
            p = PAPER.get(e)
            cells += ["-"] * 4 if p is None else [f"{p['time']:.2f}", f"{p['ci']:.1f}", f"{p['path_length']:.1f}",
                                                  f"{p['sr']:.1f}"]
        out.append("| GADGET (paper, Table 1) | " + " | ".join(cells) + " |")
    elif robot in PAPER_ROBOTS_SR and "spheres" in envs:
        cells = []
        for e in envs:
            cells += ["-"] * 3 + [f"{PAPER_ROBOTS_SR[robot]:.1f}" if e == "spheres" else "-"]
        out.append("| GADGET (paper, zero-shot) | " + " | ".join(cells) + " |")
    ns = {e: sorted({a["aggregate"]["n"] for a in summary["envs"][e]["methods"].values()}) for e in envs}
    out += ["", "n: " + ", ".join(f"{e} {'/'.join(map(str, v))}" for e, v in ns.items())]
    aggs = [(e, m, entry.get("aggregate", {})) for e in envs for m, entry in summary["envs"][e]["methods"].items()]
    part = [f"{e}/{LABELS[m]} {a['n_timed']} of {a['n']}" for e, m, a in aggs  # summaries before n_timed: all timed
            if a.get("n_timed", a.get("n")) != a.get("n")]
    if part:
        out += ["", "T statistics from the queries run one at a time (the rest ran batched for throughput, "
                "--query-batch): " + ", ".join(part) + "."]
    out += [""]
    out += ["Extra metrics (not in the paper): d_min [cm] = clearance of the returned path to the obstacles (mean ± "
            "std over successes), free [%] = share of collision-free samples, T p50 / p95 [s] over successes, T all "
            "[s] = mean over every query (failures: time spent), SR 95 % = Wilson interval.", ""]
    out += ["| env | method | d_min [cm] | free [%] | T p50 [s] | T p95 [s] | T all [s] | SR 95 % | compile [s] |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for e in envs:
        for m in methods:
            a = summary["envs"][e]["methods"].get(m, {}).get("aggregate")
            if a is None:
                continue
            comp = a.get("compile_s", {})
            out.append(f"| {e} | {LABELS[m]} | {_pm(a['d_min'], 100, 1)} | {_fmt(a['free_share'], 100, 1)} | "
                       f"{_fmt(a['time']['p50'])} | {_fmt(a['time']['p95'])} | {_fmt(a['time_all']['mean'])} | {_sr95(a)} | "
                       f"{_fmt(comp.get('total') if comp.get('count') else None, 1, 1)} |")
    by_device: dict[str, list[str]] = {}
    for e in envs:
        for m, entry in summary["envs"][e]["methods"].items():
            timed = entry.get("aggregate", {}).get("timed_on")
            if not entry.get("aggregate", {}).get("n"):
                continue  # no records yet: nothing was timed
            dev = entry.get("devices") or summary.get("devices", {})
            text = ("timed on " + " + ".join(timed)) if timed else (
                f"JAX on {', '.join(dev.get('jax_devices', []))} ({dev.get('jax_backend')}), host CPU {dev.get('cpu')} "
                f"({dev.get('cpu_count')} logical cores)")
            if f"{e}/{LABELS[m]}" not in by_device.setdefault(text, []):
                by_device[text].append(f"{e}/{LABELS[m]}")
    out += [""] + [f"Devices: {text}: {', '.join(runs)}." for text, runs in by_device.items()]
    return "\n".join(out) + "\n"


def plot_bars(summary: dict[str, Any], png: pathlib.Path) -> None:
    """Grouped bars of SR and CI per environment and method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    envs = list(summary["envs"])
    methods = [m for m in METHODS if any(m in summary["envs"][e]["methods"] for e in envs)]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    width = 0.8 / max(1, len(methods))
    for ax, key, title in ((axes[0], "sr", "success rate SR [%]"), (axes[1], "ci", "collision intensity CI [%]")):
        for k, m in enumerate(methods):
            vals = []
            for e in envs:
                a = summary["envs"][e]["methods"].get(m, {}).get("aggregate", {})
                vals.append(100 * a[key] if a.get(key) is not None else 0.0)
            ax.bar(np.arange(len(envs)) + (k - (len(methods) - 1) / 2) * width, vals, width, label=LABELS[m])
        if key == "sr" and summary["robot"] == "panda":
            for j, e in enumerate(envs):
                if e in PAPER:
                    ax.hlines(PAPER[e]["sr"], j - 0.45, j + 0.45, colors="k", linestyles="--", linewidth=1,
                              label="GADGET (paper)" if j == 0 else None)
        ax.set_xticks(np.arange(len(envs)), envs)
        ax.set(title=title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 105)
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"{summary['robot']}: n = {max(a['aggregate']['n'] for e in envs for a in summary['envs'][e]['methods'].values())} problems per environment")
    tmp = png.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, png)


def render_robot_table(out: pathlib.Path) -> str | None:
    """Markdown: the spheres results of every robot with a ``summary_<robot>.json`` in ``out`` (zero-shot transfer
    of the Panda model), beside the paper's SR; None when fewer than two robots have spheres results."""
    rows, robots = [], []
    for robot in ROBOT_NAMES:
        path = out / f"summary_{robot}.json"
        if not path.exists():
            continue
        methods = json.loads(path.read_text())["envs"].get("spheres", {}).get("methods", {})
        aggs = {m: methods[m]["aggregate"] for m in METHODS if methods.get(m, {}).get("aggregate", {}).get("n")}
        if not aggs:
            continue
        robots.append(robot)
        for m, a in aggs.items():
            paper = f"{PAPER_ROBOTS_SR[robot]:.1f}" if m == "gadget" else "-"
            rows.append(f"| {robot} | {LABELS[m]} | {a['n']} | {_fmt(a['sr'], 100, 1)} | {_sr95(a)} | {paper} | "
                        f"{_fmt(a['ci'], 100, 1)} | {_pm(a['time'])} | {_pm(a['path_length'], 1, 1)} | "
                        f"{_pm(a['d_min'], 100, 1)} |")
    if len(robots) < 2:
        return None
    return "\n".join([
        "# Spheres scenes per robot (the model is trained on the Panda only; the others are zero-shot)", "",
        "SR [%] (95 % Wilson interval), paper SR = GADGET with CBF in the paper; CI [%] waypoints in collision; "
        "T [s] and PL [rad] mean ± std over successes; d_min [cm] clearance of the returned path.", "",
        "| robot | method | n | SR [%] | SR 95 % | paper SR [%] | CI [%] | T [s] | PL [rad] | d_min [cm] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |", *rows, ""])


def update_summary(out: pathlib.Path, robot: str, results: dict[str, dict[str, dict[str, Any]]],
                   info: dict[str, Any], plot: bool = True) -> dict[str, Any]:
    """Merge this run's (env -> method -> entry) into ``summary_<robot>.json`` and rewrite the table and chart."""
    path = out / f"summary_{robot}.json"
    summary = json.loads(path.read_text()) if path.exists() else {"robot": robot, "envs": {}}
    for env, methods in results.items():
        summary["envs"].setdefault(env, {"methods": {}})
        summary["envs"][env].update({k: v for k, v in info.get("envs", {}).get(env, {}).items()})
        summary["envs"][env]["methods"].update(methods)
    summary["envs"] = {e: summary["envs"][e] for e in sorted(summary["envs"], key=lambda e: (ENVS + (e,)).index(e))}
    summary.update({k: v for k, v in info.items() if k != "envs"})
    summary["timing_method"] = TIMING_METHOD
    summary["paper_gadget_cbf"] = PAPER if robot == "panda" else None
    atomic_write_text(path, json.dumps(metrics.json_safe(summary), indent=1))
    atomic_write_text(out / f"table_{robot}.md", render_tables(summary))
    robots_table = render_robot_table(out)
    if robots_table is not None:
        atomic_write_text(out / "table_robots.md", robots_table)
    if plot:
        plot_bars(summary, out / f"bars_{robot}.png")
    return summary


# ---------------------------------------------------------------------------------------------
# CLI


def problem_sets(robot: str, env: str, problems: pathlib.Path | None, name: str | None) -> list[tuple[str, pathlib.Path]]:
    """(env label, problem file) pairs for the arguments."""
    if problems is not None:
        return [(name or problems.stem, problems)]
    if robot != "panda":
        if env not in ("spheres", "all"):
            raise ConfigurationError(f"--robot {robot}: only the spheres test set exists (zero-shot transfer)")
        return [("spheres", TESTSETS / f"{robot}_spheres.json")]
    envs = ENVS if env == "all" else (env,)
    return [(e, TESTSETS / f"{robot}_{e}.json") for e in envs]


def file_id(path: pathlib.Path) -> str:
    """sha256 (12 hex) of a problem file, or of a folder's sorted *.json files."""
    h = hashlib.sha256()
    files = sorted(path.glob("*.json")) if path.is_dir() else [path]
    for f in files:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description="GADGET Table 1 benchmark (resumable). See the module docstring.")
    ap.add_argument("--robot", default="panda", choices=ROBOT_NAMES)
    ap.add_argument("--env", default="all", choices=ENVS + ("all",))
    ap.add_argument("--problems", type=pathlib.Path, default=None, help="problem file or folder (instead of --env)")
    ap.add_argument("--name", default=None, help="label of --problems in the outputs (default: its file stem)")
    ap.add_argument("--method", default=",".join(DEFAULT_METHODS),
                    help=f"comma-separated, of {','.join(METHODS)} (default: {','.join(DEFAULT_METHODS)}; "
                         f"mpd is skipped when its checkpoint is missing unless named explicitly)")
    ap.add_argument("--n", type=int, default=1000, help="first n problems of each set")
    ap.add_argument("--samples", type=int, default=EvalSettings.samples, help="diffusion samples per query")
    ap.add_argument("--seed", type=int, default=EvalSettings.seed)
    ap.add_argument("--steps", type=int, default=None, help="reverse diffusion steps (default: the K training steps)")
    ap.add_argument("--lambda-cfg", type=float, default=EvalSettings.lambda_cfg)
    ap.add_argument("--lambda-cbf", type=float, default=None, help="CBF step size (default: guidance.DEFAULT_LAMBDA_CBF)")
    ap.add_argument("--eps", type=float, default=None, help="CBF / collision-cost margin, m (default: GuideParams')")
    ap.add_argument("--alpha-cbf", type=float, default=None, help="CBF decay rate (default: guidance.DEFAULT_ALPHA_CBF)")
    ap.add_argument("--max-step", type=float, default=None,
                    help="trust region of the CBF / MPD step per waypoint (default: guidance.DEFAULT_MAX_STEP)")
    ap.add_argument("--lambda-self", type=float, default=EvalSettings.lambda_self,
                    help="GADGET's self-collision barrier weight, in voxel pairs per self pair (default 0 = off, the paper)")
    ap.add_argument("--eps-self", type=float, default=None, help="its margin, m (default: guidance.DEFAULT_EPS_SELF)")
    ap.add_argument("--end-taper", type=float, default=EvalSettings.end_taper,
                    help="GADGET's end relaxation: waypoints over which the barrier relaxes to the start's and "
                         "goal's own clearance (default 0 = off, the paper)")
    ap.add_argument("--smooth-width", type=float, default=EvalSettings.smooth_width,
                    help="GADGET's CBF step spread over neighbouring waypoints, decay length in waypoints "
                         "(default 0 = off, the paper: guidance.smooth_step)")
    ap.add_argument("--cbf-iters", type=int, default=EvalSettings.cbf_iters)
    ap.add_argument("--cbf-substeps", type=int, default=EvalSettings.cbf_substeps,
                    help=f"GADGET's barrier states per path segment (default {RECOMMENDED_CBF_SUBSTEPS}, chosen on the "
                         f"validation sets; 1 = the waypoints only, as in the paper)")
    ap.add_argument("--cbf-last-steps", type=last_steps_arg, default=EvalSettings.cbf_last_steps,
                    help="apply GADGET's CBF only at the last this many reverse steps, or 'all' (the paper) "
                         f"(default {EvalSettings.cbf_last_steps}: gadget_jax.sampler.RECOMMENDED_CBF_LAST_STEPS)")
    ap.add_argument("--settings", type=pathlib.Path, default=None,
                    help="JSON object of EvalSettings fields (e.g. a sweep's best.json 'settings'); its values "
                         "override the corresponding flags")
    ap.add_argument("--mpd-lambda", type=float, default=None, help="MPD guidance step size (default: GADGET's lambda_cbf)")
    ap.add_argument("--mpd-guide-fraction", type=float, default=EvalSettings.mpd_guide_fraction)
    ap.add_argument("--mpd-guide-iters", type=int, default=EvalSettings.mpd_guide_iters)
    ap.add_argument("--birrt-time", type=float, default=EvalSettings.birrt_time, help="RRTConnect cap, s")
    ap.add_argument("--bitstar-time", type=float, default=EvalSettings.bitstar_time, help="BIT* cap, s")
    ap.add_argument("--simplify-time", type=float, default=None, help="Bi-RRT simplification budget, s (default simplifyMax)")
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--mpd-checkpoint", default=str(DEFAULT_MPD_CHECKPOINT))
    ap.add_argument("--workers", type=int, default=1, help="processes for the OMPL planners")
    ap.add_argument("--query-batch", type=int, default=1,
                    help="diffusion methods: sample this many queries per call from problem --timed-first on "
                         "(throughput on a GPU; those records are untimed, see the module docstring)")
    ap.add_argument("--timed-first", type=int, default=100,
                    help="with --query-batch > 1: problems 0..N-1 still run one at a time and give the T statistics")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/eval"))
    ap.add_argument("--fresh", action="store_true", help="discard existing records of the selected runs")
    ap.add_argument("--restart-stale", action="store_true",
                    help="records made with another configuration are moved aside (<method>.<config_id>.stale.jsonl) "
                         "and the run starts over (default: an error)")
    ap.add_argument("--aggregate-only", action="store_true",
                    help="run nothing: aggregate the records on disk into the summary, table and chart")
    ap.add_argument("--no-plot", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    methods = [m.strip() for m in a.method.split(",") if m.strip()]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        ap.error(f"unknown method(s) {bad}; allowed: {','.join(METHODS)}")
    if "mpd" in methods and a.method == ap.get_default("method") and not pathlib.Path(a.mpd_checkpoint).is_dir():
        print(f"[eval] skipping mpd: no checkpoint at {a.mpd_checkpoint} (see --help)", flush=True)
        methods.remove("mpd")
    s = EvalSettings(samples=a.samples, seed=a.seed, steps=a.steps, lambda_cfg=a.lambda_cfg, lambda_cbf=a.lambda_cbf,
                     eps=a.eps, alpha_cbf=a.alpha_cbf, max_step=a.max_step, lambda_self=a.lambda_self,
                     eps_self=a.eps_self, end_taper=a.end_taper, smooth_width=a.smooth_width, cbf_iters=a.cbf_iters, cbf_substeps=a.cbf_substeps, cbf_last_steps=a.cbf_last_steps, mpd_lambda=a.mpd_lambda,
                     mpd_guide_fraction=a.mpd_guide_fraction, mpd_guide_iters=a.mpd_guide_iters,
                     birrt_time=a.birrt_time, bitstar_time=a.bitstar_time, simplify_time=a.simplify_time,
                     checkpoint=a.checkpoint, mpd_checkpoint=a.mpd_checkpoint)
    if a.settings is not None:
        s = apply_settings_file(s, a.settings)
    if a.query_batch < 1 or a.timed_first < 0:
        ap.error(f"--query-batch must be >= 1 and --timed-first >= 0, got {a.query_batch} and {a.timed_first}")
    return evaluate(a.robot, problem_sets(a.robot, a.env, a.problems, a.name), methods, a.n, s, a.out,
                    workers=a.workers, fresh=a.fresh and not a.aggregate_only, plot=not a.no_plot,
                    progress=not a.quiet, stop_after=0 if a.aggregate_only else None,
                    query_batch=a.query_batch, timed_first=a.timed_first, restart_stale=a.restart_stale, command="python -m experiments.eval " + " ".join(sys.argv[1:] if argv is None else argv))


def apply_settings_file(s: EvalSettings, path: pathlib.Path) -> EvalSettings:
    """`s` with the fields given in the JSON object at `path` (a sweep's best.json: its "settings").

    Raises:
        ConfigurationError: unreadable file, not an object, or a key that is no EvalSettings field.
    """
    try:
        d = json.loads(pathlib.Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigurationError(f"--settings {path}: cannot read a JSON object ({e})") from e
    if isinstance(d, dict) and isinstance(d.get("settings"), dict):
        d = d["settings"]
    if not isinstance(d, dict):
        raise ConfigurationError(f"--settings {path}: expected a JSON object of EvalSettings fields")
    fields = {f.name for f in dataclasses.fields(EvalSettings)}
    bad = sorted(set(d) - fields)
    if bad:
        raise ConfigurationError(f"--settings {path}: unknown field(s) {bad}; allowed: {sorted(fields)}")
    return dataclasses.replace(s, **d)


def evaluate(robot_name: str, sets: list[tuple[str, pathlib.Path]], methods: list[str], n: int, s: EvalSettings,
             out: pathlib.Path, *, workers: int = 1, fresh: bool = False, plot: bool = True, progress: bool = True,
             command: str = "", stop_after: int | None = None, robot: Robot | None = None, query_batch: int = 1,
             timed_first: int = 100, restart_stale: bool = False) -> dict[str, Any]:
    """Run `methods` on the first `n` problems of each set, then aggregate (see the module docstring).

    Args:
        robot: the loaded arm named `robot_name`, to reuse (a freshly loaded `Robot` is a new static
            pytree field, so the jitted sampler would compile again); None loads it.
        restart_stale: see `run_method`.

    Returns:
        The merged summary (also written to ``out``).
    """
    robot = load_robot(robot_name) if robot is None else robot
    results: dict[str, dict[str, Any]] = {}
    env_info: dict[str, Any] = {}
    t_all = time.perf_counter()
    devices = devices_record()
    for env, pfile in sets:
        problems = load_problems(pfile)[:n]
        wrong = sorted({p.robot for p in problems} - {robot_name})
        if wrong:
            raise ConfigurationError(f"{pfile}: problems for robot(s) {wrong}, not {robot_name} (--robot)")
        env_dir = out / f"{robot_name}_{env}"
        sid = file_id(pfile)
        env_info[env] = {"problems": str(pfile), "problem_set_id": sid}
        results[env] = {}
        for m in methods:
            t0 = time.perf_counter()
            config = run_method(m, robot, problems, env_dir, s, set_id=sid, workers=workers, fresh=fresh,
                                restart_stale=restart_stale and stop_after != 0,
                                progress=progress, stop_after=stop_after, query_batch=query_batch,
                                timed_first=timed_first)
            records = load_method_records(env_dir, m, len(problems))
            results[env][m] = {"aggregate": summarize_method(records), "config": config, "devices": devices,
                               "records": str(env_dir / f"{m}.jsonl"), "wall_s_this_run": time.perf_counter() - t0}
    info = {"devices": devices, "command": command, "settings": dataclasses.asdict(s),
            "envs": env_info, "wall_s_last_run": time.perf_counter() - t_all}
    summary = update_summary(out, robot_name, results, info, plot=plot)
    if progress:
        print(render_tables(summary), flush=True)
    return summary


if __name__ == "__main__":
    try:
        main()
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(2)
