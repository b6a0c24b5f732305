"""End-to-end GADGET planning latency beside OMPL RRTConnect on the same problems, in one run.

    python -m experiments.bench.sampler                      # 10 problems, checkpoints/gadget_panda
    python -m experiments.bench.sampler --num-problems 100 --out bench_sampler.json
    python -m experiments.bench.sampler --random-weights small --num-steps 10   # no checkpoint needed

`bench_sampler()` returns a dict (also printed as JSON):

* ``devices``: `jax.devices()`; ``weights``: the checkpoint path, or "random <preset>" (plumbing
  and latency only: random weights plan nothing useful).
* ``gadget``: per query, the wall time of `gadget_jax.plan` (start check, voxelisation, the jitted
  sampler with 30 samples, the batched check of all samples): median, p95, mean, max, success rate,
  median path length (rad) and clearance (m) of the successes, medians of the breakdown (``ends_s``:
  start/goal checks, ``voxelize_s``, ``sample_s``, ``check_s``, ``other_s``: the rest of the call), and
  ``compile_s``: the first call's time minus the steady-state median (XLA compilation, reported
  separately and excluded from the latencies). By default a warm-up pass plans every problem once
  first, so the timed pass never compiles (the collision check compiles once per substep bucket).
* ``rrtconnect``: `plan_ompl` (RRTConnect, path simplification on, until it stops improving) on the
  same problems: median and p95 of solve + simplify time (``latency_s``) and of the solve alone
  (``solve_only_s``), success rate, median path length.

Problems: ``--problems FILE`` (a problem list, e.g. ``data/testsets/panda_shelf.json``), else the
committed test sets ``data/testsets/panda_{shelf,bin,spheres}.json`` taken round robin when present,
else problems generated from shelf scenes with `sample_problem` (seeds 10_000_000 + i).
Device-agnostic: run it on a GPU host as is (OMPL always runs on the host CPU).
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import platform
import sys
import time
from typing import Any

import numpy as np

from experiments.machine import cpu_model
from experiments.plan import last_steps_arg
from gadget_jax.check.samples import CHECK_MODES
from gadget_jax.sampling.reverse import (
    RECOMMENDED_CBF_ITERS,
    RECOMMENDED_CBF_LAST_STEPS,
    RECOMMENDED_CBF_SUBSTEPS,
    RECOMMENDED_LAMBDA_CFG,
)
from gadget_jax.scene.files import atomic_write_text

TEST_SETS = ("data/testsets/panda_shelf.json", "data/testsets/panda_bin.json", "data/testsets/panda_spheres.json")
GENERATED_SEED_BASE = 10_000_000


def _stats(xs: list[float]) -> dict[str, float]:
    if not xs:
        return {"median": float("nan"), "p95": float("nan"), "mean": float("nan"), "max": float("nan"), "n": 0}
    a = np.asarray(xs, float)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean()),
            "max": float(a.max()), "n": int(len(a))}


def bench_problems(robot, num_problems: int, problems_path: str | None = None) -> list:
    """The benchmark's problems (see the module docstring)."""
    from gadget_jax.planning.problems import sample_problem
    from gadget_jax.scene.files import load_problems
    from gadget_jax.scene.generate import generate_scene_with_regions

    if problems_path:
        return load_problems(problems_path)[:num_problems]
    sets = [load_problems(p) for p in TEST_SETS if pathlib.Path(p).is_file() or pathlib.Path(p + ".gz").is_file()]
    sets = [[pr for pr in s if pr.robot == robot.name] for s in sets]
    if any(sets):
        rr = [pr for group in itertools.zip_longest(*sets) for pr in group if pr is not None]
        return rr[:num_problems]
    out, seed = [], GENERATED_SEED_BASE
    while len(out) < num_problems:
        scene, regions = generate_scene_with_regions("shelf", seed)
        try:
            out.append(sample_problem(robot, scene, seed, regions, name=f"shelf_{seed}"))
        except Exception:  # noqa: BLE001  a scene without a valid problem: skip it
            pass
        seed += 1
    return out


def _time_gadget(robot, model, cfg, guide, key, problems, full_warmup: bool, plan, check: str = "all") -> dict[str, Any]:
    """Latency of the pure GADGET `plan` (``recover=False``: the paper's planner, no recovery or
    shortcutting) with (cfg, guide) on every problem: one warm-up pass (all problems, or the first only),
    then the timed pass."""

    def run(pr):
        t = time.perf_counter()
        res = plan(robot, pr.scene, pr.q_start, pr.q_goal, model=model, cfg=cfg, guide=guide, key=key,
                   allowed_contacts=pr.allowed_contacts, check=check, recover=False)
        return res, time.perf_counter() - t

    first = run(problems[0])[1]
    for pr in problems[1:] if full_warmup else ():
        run(pr)
    lat, ok, lengths, clear = [], [], [], []
    parts = {k: [] for k in ("ends_s", "voxelize_s", "sample_s", "check_s", "other_s")}
    for pr in problems:
        res, dt = run(pr)
        lat.append(dt)
        ok.append(res.success)
        for k in parts:
            parts[k].append(res.timings[k] if k != "other_s" else  # plan's own bookkeeping and the bench's call
                            dt - sum(v for j, v in res.timings.items() if j != "total_s"))
        if res.success:
            lengths.append(res.path_length)
            clear.append(res.clearance)
        print(f"gadget {pr.name}: {res.status.value} {dt * 1e3:.0f} ms", file=sys.stderr)
    gadget = {"latency_s": _stats(lat), "success_rate": float(np.mean(ok)),
              "path_length_median": float(np.median(lengths)) if lengths else None,
              "clearance_median": float(np.median(clear)) if clear else None,
              "breakdown_median_s": {k: float(np.median(v)) for k, v in parts.items()},
              "compile_s": first - float(np.median(lat))}
    return gadget


def bench_sampler(num_problems: int = 10, checkpoint: str | None = None, random_weights: str | None = None,
                  problems_path: str | None = None, robot_name: str = "panda", num_samples: int = 30,
                  num_steps: int | None = None, cbf_last_steps: int | None = RECOMMENDED_CBF_LAST_STEPS,
                  lambda_cbf: float | None = None, lambda_cfg: float = RECOMMENDED_LAMBDA_CFG,
                  full_warmup: bool = True, ompl_time_limit: float = 2.0, seed: int = 0,
                  cbf_iters: int = RECOMMENDED_CBF_ITERS, guide=None, cbf_substeps: int = RECOMMENDED_CBF_SUBSTEPS,
                  variants: tuple[tuple[str, dict[str, Any], Any], ...] = (), check: str = "all",
                  on_partial=None) -> dict[str, Any]:
    """Run the benchmark (module docstring) and return its results as a dict.

    `guide` (a `GuideParams`) replaces `GuideParams.create(lambda_cfg=lambda_cfg, lambda_cbf=lambda_cbf)`
    when given.
    `variants`: further GADGET settings timed on the same problems in the same run, each
    (tag, `SamplerConfig` fields, `GuideParams`); results under ``variants[tag]`` (same keys as
    ``gadget``). `check`: `plan`'s check mode ("shortest": stop once the shortest free sample is known).
    `on_partial(result)`, when given, receives the result so far after every timed section (``gadget``,
    each variant; ``rrtconnect`` is None until its section ends), so a run cut by a deadline keeps them."""
    import jax

    from gadget_jax.model.config import ModelConfig
    from gadget_jax.model.network import init_params
    from gadget_jax.planning.plan import DEFAULT_CHECKPOINT, GadgetModel, load_model, plan
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.sampling.cbf import GuideParams
    from gadget_jax.sampling.reverse import SamplerConfig

    print(f"jax.devices(): {jax.devices()}", file=sys.stderr)
    robot = load_robot(robot_name)
    if random_weights:
        mc = getattr(ModelConfig, random_weights)()
        model, weights = GadgetModel(params=init_params(mc, jax.random.key(seed)), cfg=mc), f"random {random_weights}"
    else:
        path = checkpoint or str(DEFAULT_CHECKPOINT)
        model, weights = load_model(path), path
    guide = GuideParams.create(lambda_cfg=lambda_cfg, lambda_cbf=lambda_cbf) if guide is None else guide
    cfg = SamplerConfig(model=model.cfg, num_samples=num_samples, num_steps=num_steps, cbf_last_steps=cbf_last_steps,
                        cbf_iters=cbf_iters, cbf_substeps=cbf_substeps,
                        cond_only=float(guide.lambda_cfg) == 0.0)  # CFG weight 0: one pass
    problems = bench_problems(robot, num_problems, problems_path)
    key = jax.random.key(seed)

    def time_gadget(cfg, guide) -> dict[str, Any]:
        return _time_gadget(robot, model, cfg, guide, key, problems, full_warmup, plan, check)

    def result(gadget, timed_variants, rrt) -> dict[str, Any]:
        return {"devices": [str(d) for d in jax.devices()], "platform": jax.default_backend(),
                "host": {"machine": platform.machine(), "cpu": cpu_model(), "cpus": os.cpu_count()},
                "weights": weights,
                "robot": robot_name, "num_problems": len(problems), "problems": [pr.name for pr in problems],
                "check": check, "sampler": {"num_samples": num_samples, "num_steps": cfg.steps,
                                            "cbf_last_steps": cbf_last_steps, "cbf_iters": cbf_iters,
                                            "cbf_substeps": cbf_substeps,
                                            "training_steps": model.cfg.diffusion.num_steps},
                "guide": guide.values(),
                "gadget": gadget, "variants": timed_variants, "rrtconnect": rrt}

    gadget = time_gadget(cfg, guide)
    timed_variants = {}
    if on_partial is not None:
        on_partial(result(gadget, timed_variants, None))
    for tag, fields, g in variants:
        vcfg = SamplerConfig(model=model.cfg, num_samples=num_samples, cond_only=float(g.lambda_cfg) == 0.0, **fields)
        timed_variants[tag] = {"sampler": {"num_steps": vcfg.steps, "cbf_last_steps": vcfg.cbf_last_steps,
                                           "cbf_iters": vcfg.cbf_iters, "cbf_substeps": vcfg.cbf_substeps},
                               "guide": g.values(),
                               **time_gadget(vcfg, g)}
        if on_partial is not None:
            on_partial(result(gadget, dict(timed_variants), None))

    if not ompl_time_limit:  # 0: no planner baseline (e.g. a second check mode on problems already timed)
        return result(gadget, timed_variants, None)
    return result(gadget, timed_variants, rrtconnect_reference(robot, problems, ompl_time_limit, seed))


def rrtconnect_reference(robot, problems, time_limit: float, seed: int = 0) -> dict[str, Any]:
    """RRTConnect (`plan_ompl`, simplified) on `problems` in this process, one core: latency (solve plus
    simplify) and solve-only statistics, SR and median path length, the same-run reference of the benchmarks."""
    from gadget_jax.planning.ompl import plan_ompl

    o_lat, o_solve, o_ok, o_len = [], [], [], []
    for k, pr in enumerate(problems):
        r = plan_ompl(robot, pr.scene, pr.q_start, pr.q_goal, "rrtconnect", time_limit=time_limit,
                      allowed_contacts=pr.allowed_contacts,
                      seed=seed if k == 0 else None)  # seeded once: one RNG stream for the run
        o_lat.append(r.solve_time + r.simplify_time)
        o_solve.append(r.solve_time)
        o_ok.append(r.success)
        if r.success:
            o_len.append(r.path_length)
    return {"latency_s": _stats(o_lat), "solve_only_s": _stats(o_solve), "success_rate": float(np.mean(o_ok)),
            "path_length_median": float(np.median(o_len)) if o_len else None, "time_limit_s": time_limit}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-problems", type=int, default=10)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--random-weights", default=None, choices=("tiny", "small", "full"),
                    help="benchmark a randomly initialised preset instead of a checkpoint")
    ap.add_argument("--problems", default=None)
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--num-samples", type=int, default=30)
    ap.add_argument("--num-steps", type=int, default=None)
    ap.add_argument("--cbf-last-steps", type=last_steps_arg, default=RECOMMENDED_CBF_LAST_STEPS,
                    help="CBF at the last N reverse steps, or 'all' (default: SamplerConfig.recommended)")
    ap.add_argument("--lambda-cbf", type=float, default=None)
    ap.add_argument("--lambda-cfg", type=float, default=RECOMMENDED_LAMBDA_CFG,
                    help=f"CFG weight (default {RECOMMENDED_LAMBDA_CFG}, the recommended one; 0 skips the unconditional pass)")
    ap.add_argument("--cbf-iters", type=int, default=RECOMMENDED_CBF_ITERS)
    ap.add_argument("--cbf-substeps", type=int, default=RECOMMENDED_CBF_SUBSTEPS,
                    help=f"barrier states per path segment (default {RECOMMENDED_CBF_SUBSTEPS}; 1 = the waypoints only)")
    ap.add_argument("--no-full-warmup", action="store_true")
    ap.add_argument("--ompl-time-limit", type=float, default=2.0,
                    help="RRTConnect baseline's time cap, s; 0 skips the baseline (rrtconnect: null)")
    ap.add_argument("--settings", type=pathlib.Path, action="append", default=None,
                    help="JSON of experiments.eval EvalSettings fields (a sweep's best.json or a setting's "
                         "summary_panda.json): its samples, steps, CBF window and guidance values replace the flags "
                         "above; repeat it to time more settings on the same problems in the same run (the first is "
                         "``gadget``, the others ``variants[<folder or file stem>]``)")
    ap.add_argument("--check", default="all", choices=CHECK_MODES,
                    help="plan's check mode: every sample verified (all), stop at the shortest free one (shortest), "
                         "or every sample in one jitted call (device: for GPUs)")
    ap.add_argument("--out", default=None, help="also write the result JSON here")
    args = ap.parse_args(argv)
    if args.ompl_time_limit < 0:
        ap.error(f"--ompl-time-limit must be >= 0 (0 skips the baseline), got {args.ompl_time_limit}")
    guide, variants = None, []
    if args.settings:
        from experiments.eval import EvalSettings, apply_settings_file, gadget_guide

        for k, path in enumerate(args.settings):
            s = apply_settings_file(EvalSettings(), path)
            if k == 0:
                args.num_samples, args.num_steps, args.cbf_last_steps, args.cbf_iters, args.cbf_substeps = (
                    s.samples, s.steps, s.cbf_last_steps, s.cbf_iters, s.cbf_substeps)
                guide = gadget_guide(s)
            else:
                if s.samples != args.num_samples:
                    raise SystemExit(f"--settings {path}: samples {s.samples} differs from the first setting's "
                                     f"{args.num_samples}; time one sample count per run")
                tag = path.parent.name if path.stem.startswith(("summary", "best", "settings")) else path.stem
                variants.append((tag, {"num_steps": s.steps, "cbf_last_steps": s.cbf_last_steps,
                                       "cbf_iters": s.cbf_iters, "cbf_substeps": s.cbf_substeps}, gadget_guide(s)))
    res = bench_sampler(args.num_problems, args.checkpoint, args.random_weights, args.problems, args.robot,
                        args.num_samples, args.num_steps, args.cbf_last_steps, args.lambda_cbf, args.lambda_cfg,
                        not args.no_full_warmup, args.ompl_time_limit, cbf_iters=args.cbf_iters, guide=guide,
                        cbf_substeps=args.cbf_substeps, variants=tuple(variants), check=args.check,
                        on_partial=(lambda r: atomic_write_text(pathlib.Path(args.out), json.dumps(r, indent=1), make_parents=True))
                        if args.out else None)
    text = json.dumps(res, indent=1)
    if args.out:
        atomic_write_text(pathlib.Path(args.out), text, make_parents=True)
    print(text)


if __name__ == "__main__":
    main()
