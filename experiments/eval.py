"""The paper's benchmark (GADGET Table 1): Bi-RRT, BIT*, MPD and GADGET with and without CBF.

    python -m experiments.eval --robot panda --env all --method gadget,gadget_nocbf,birrt,bitstar,mpd --n 1000
    python -m experiments.eval --robot panda --env shelf --n 20                 # CPU smoke, minutes
    python -m experiments.eval --robot ur5                                      # zero-shot, env = spheres
    python -m experiments.eval --robot panda --problems my_scenes/ --name mine  # user problems

Problems: ``--env`` picks the held-out sets ``data/testsets/<robot>_<env>.json`` (the first ``--n``;
``all`` = the paper's spheres, bin and shelf; ``everyday`` = the task families tabletop, tabletop_under,
crate, cage and bookshelf, Panda only);
``--problems PATH`` takes any problem file or folder in the foundation's format instead.

Methods (``--method``, comma-separated; default all but ``linear``):

* ``gadget``: the checkpoint (``--checkpoint``) with CFG (``--lambda-cfg``) and CBF shaping
  (``--lambda-cbf``, ``--eps``, ``--alpha-cbf``, ``--max-step``; defaults: those of
  `gadget_jax.sampling.cbf`) at the last ``--cbf-last-steps`` reverse steps (``all`` = every step, as in
  the paper) with ``--cbf-iters`` gradient iterations each (defaults: `SamplerConfig.recommended`,
  chosen on the validation sets), ``--samples`` paths per query. ``--settings FILE`` takes all of
  these from a sweep's ``best.json`` (`experiments.studies.sweep_guidance`).
* ``gadget_recover``: `gadget_jax.planning.plan.plan` with recovery (not in the paper; `gadget_jax.planning.recovery`):
  the same samples as ``gadget``; when none is valid, the best samples' colliding stretches are replanned
  with RRTConnect, then RRTConnect from start to goal in the time left of ``--recover-budget`` s; every
  returned path is shortcut. Records say which stage served (``source``) and each stage's time;
  T = sampling + check + the recovery stages (`experiments.evaluation.recover`).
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
* ``mpnet``, ``dp3``: the paper's learned baselines, trained on the same data (``experiments.train
  --model mpnet|dp3``; ``--mpnet-checkpoint``, ``--dp3-checkpoint``); not in the default list. See
  `experiments.evaluation.baselines` and docs/baselines.md.

Metrics: `gadget_jax.check.metrics` (definitions there and in docs/EVAL.md). Every path is checked with
`gadget_jax.check.device.check_paths` rules at 0.01 rad: the diffusion samples by `sample_paths`'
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

Output, under ``--out`` (default ``runs/eval``, ignored by git, so that a first run never meets the
committed records; the committed Table 1 records are in ``results/eval``: pass ``--out results/eval``
to extend or re-aggregate them):

* ``<robot>_<env>/<method>.jsonl``: one JSON record per problem, appended and fsynced line by line.
  A rerun skips the problems already there (a killed run resumes; a truncated last line is dropped);
  records made with another configuration, or timed on another device (``device``: the JAX device
  for diffusion, the host CPU for planners), stop the run (``--fresh`` starts over, ``--restart-stale``
  moves them aside); ``--aggregate-only`` summarises them as they are and names their ids.
* ``<robot>_<env>/<method>.paths.npz``: the returned path of every success (float32, keyed by problem
  index), written atomically with the records and resumed with them; ``python -m experiments.audit <out>``
  re-checks those paths with MuJoCo's collision pipeline.
* ``summary_<robot>.json``: per environment and method the aggregate (`metrics.aggregate`), the
  configuration, devices and timing method; merged with what earlier runs wrote.
* ``table_<robot>.md``: the paper's layout (T, CI, PL, SR per environment) and a second table
  (d_min, free-sample share, T p50/p95, T over all queries, compile time).
* ``bars_<robot>.png``: SR and CI per method and environment.
* ``table_robots.md``: the spheres results of every robot summarised in the same ``--out`` (zero-shot
  transfer of the Panda model) beside the paper's SR, once two robots have results.

Code: this module is the command line; the work is in `experiments.evaluation` (``settings``: names and
`EvalSettings`; ``methods``: the runners; ``records``: JSONL records and config ids; ``run``: resume rules and
`evaluate`; ``aggregate``: summaries; ``tables``: tables and chart). The names other scripts and the tests
import from here are re-exported.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from typing import Any

from experiments.cli import enable_compile_cache, run_main
from experiments.evaluation.aggregate import TIMING_METHOD, summarize_method, update_summary
from experiments.evaluation.methods import (
    diffusion_method,
    gadget_guide,
    guide_record,
    linear_method,
    mpd_guide,
    plan_problem,
    planner_config,
    planner_record,
    watch_compiles,
)
from experiments.evaluation.records import (
    LOCATION_KEYS,
    append_record,
    config_id,
    legacy_config_id,
    load_method_records,
    pack_records,
    read_records,
    record_file,
    unpack_records,
)
from experiments.evaluation.run import (
    device_tag,
    devices_record,
    evaluate,
    file_id,
    problem_sets,
    run_method,
    testset_file,
)
from experiments.evaluation.settings import (
    DEFAULT_CHECKPOINT,
    DEFAULT_METHODS,
    DEFAULT_MPD_CHECKPOINT,
    DIFFUSION_METHODS,
    ENVS,
    LABELS,
    METHODS,
    PAPER,
    PAPER_ROBOTS_SR,
    PLANNER_METHODS,
    PLANNER_WAYPOINTS,
    TASK_ENVS,
    TESTSETS,
    EvalSettings,
    apply_settings_file,
)
from experiments.evaluation.tables import plot_bars, render_robot_table, render_tables
from experiments.plan import last_steps_arg
from gadget_jax.robot.arm import ROBOT_NAMES
from gadget_jax.sampling.reverse import RECOMMENDED_CBF_SUBSTEPS

__all__ = [
    "DEFAULT_CHECKPOINT", "DEFAULT_METHODS", "DEFAULT_MPD_CHECKPOINT", "DIFFUSION_METHODS", "ENVS", "LABELS",
    "LOCATION_KEYS", "METHODS", "PAPER", "PAPER_ROBOTS_SR", "PLANNER_METHODS", "PLANNER_WAYPOINTS", "TESTSETS",
    "TIMING_METHOD", "EvalSettings", "append_record", "apply_settings_file", "config_id", "device_tag",
    "devices_record", "diffusion_method", "evaluate", "file_id", "gadget_guide", "guide_record",
    "legacy_config_id", "linear_method", "testset_file", "load_method_records", "main", "mpd_guide", "pack_records",
    "plan_problem",
    "planner_config", "planner_record", "plot_bars", "problem_sets", "read_records", "record_file", "render_robot_table",
    "render_tables", "run_method", "summarize_method", "unpack_records", "update_summary", "watch_compiles",
]


def env_arg(value: str) -> str:
    """--env: "all", "everyday", or comma-separated family names (argparse type)."""
    names = value.split(",")
    if value in ("all", "everyday") or all(n in ENVS + TASK_ENVS for n in names):
        return value
    raise argparse.ArgumentTypeError(f"unknown family in {value!r}; allowed: all, everyday, "
                                     f"{', '.join(ENVS + TASK_ENVS)} (comma-separated)")


def indices_arg(value: str) -> list[int]:
    """--only: comma-separated non-negative problem indices (argparse type)."""
    try:
        out = [int(v) for v in value.split(",") if v.strip()]
    except ValueError:
        out = []
    if not out or min(out) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated problem indices >= 0 (e.g. 8,85), got {value!r}")
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    enable_compile_cache()  # compile once per machine (GADGET_COMPILE_CACHE=off: never)
    ap = argparse.ArgumentParser(description="GADGET Table 1 benchmark (resumable). See the module docstring.")
    ap.add_argument("--robot", default="panda", choices=ROBOT_NAMES)
    ap.add_argument("--env", default="all", type=env_arg,
                    help=f"all, everyday, or comma-separated families of {','.join(ENVS + TASK_ENVS)}")
    ap.add_argument("--problems", type=pathlib.Path, default=None, help="problem file or folder (instead of --env)")
    ap.add_argument("--name", default=None, help="label of --problems in the outputs (default: its file stem)")
    ap.add_argument("--method", default=",".join(DEFAULT_METHODS),
                    help=f"comma-separated, of {','.join(METHODS)} (default: {','.join(DEFAULT_METHODS)}; "
                         f"mpd is skipped when its checkpoint is missing unless named explicitly)")
    ap.add_argument("--n", type=int, default=1000, help="first n problems of each set")
    ap.add_argument("--only", type=indices_arg, default=None,
                    help="comma-separated problem indices (< --n) to run alone, each with its own key as in a full run "
                         "(e.g. rerun a run's failures into another --out)")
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
                         f"(default {EvalSettings.cbf_last_steps}: gadget_jax.sampling.reverse.RECOMMENDED_CBF_LAST_STEPS)")
    ap.add_argument("--settings", type=pathlib.Path, default=None,
                    help="JSON object of EvalSettings fields (e.g. a sweep's best.json 'settings'); its values "
                         "override the corresponding flags")
    ap.add_argument("--mpd-lambda", type=float, default=None, help="MPD guidance step size (default: GADGET's lambda_cbf)")
    ap.add_argument("--mpd-guide-fraction", type=float, default=EvalSettings.mpd_guide_fraction)
    ap.add_argument("--mpd-guide-iters", type=int, default=EvalSettings.mpd_guide_iters)
    ap.add_argument("--birrt-time", type=float, default=EvalSettings.birrt_time, help="RRTConnect cap, s")
    ap.add_argument("--recover-budget", type=float, default=EvalSettings.recover_budget,
                    help="gadget_recover: plan's time_budget, s")
    ap.add_argument("--n-max", type=int, default=None,
                    help="voxel slots of the encoder and the CBF (default: the checkpoint's num_points, 1024)")
    ap.add_argument("--bitstar-time", type=float, default=EvalSettings.bitstar_time, help="BIT* cap, s")
    ap.add_argument("--simplify-time", type=float, default=None, help="Bi-RRT simplification budget, s (default simplifyMax)")
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT))
    ap.add_argument("--mpd-checkpoint", default=str(DEFAULT_MPD_CHECKPOINT))
    ap.add_argument("--mpnet-checkpoint", default=EvalSettings.mpnet_checkpoint, help="the MPNet baseline's checkpoint")
    ap.add_argument("--dp3-checkpoint", default=EvalSettings.dp3_checkpoint, help="the DP3 baseline's checkpoint")
    ap.add_argument("--workers", type=int, default=1, help="processes for the OMPL planners")
    ap.add_argument("--query-batch", type=int, default=1,
                    help="diffusion methods: sample this many queries per call from problem --timed-first on "
                         "(throughput on a GPU; those records are untimed, see the module docstring)")
    ap.add_argument("--timed-first", type=int, default=100,
                    help="with --query-batch > 1: problems 0..N-1 still run one at a time and give the T statistics")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/eval"),
                    help="records folder (default runs/eval; the committed Table 1 records: results/eval)")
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
                     recover_budget=a.recover_budget, n_max=a.n_max, checkpoint=a.checkpoint, mpd_checkpoint=a.mpd_checkpoint,
                     mpnet_checkpoint=a.mpnet_checkpoint, dp3_checkpoint=a.dp3_checkpoint)
    if a.settings is not None:
        s = apply_settings_file(s, a.settings)
    if a.query_batch < 1 or a.timed_first < 0:
        ap.error(f"--query-batch must be >= 1 and --timed-first >= 0, got {a.query_batch} and {a.timed_first}")
    return evaluate(a.robot, problem_sets(a.robot, a.env, a.problems, a.name), methods, a.n, s, a.out,
                    workers=a.workers, fresh=a.fresh and not a.aggregate_only, plot=not a.no_plot,
                    progress=not a.quiet, stop_after=0 if a.aggregate_only else None,
                    query_batch=a.query_batch, timed_first=a.timed_first, restart_stale=a.restart_stale, only=a.only,
                    command="python -m experiments.eval " + " ".join(sys.argv[1:] if argv is None else argv))


if __name__ == "__main__":
    run_main(main)
