"""The learned baselines of the paper's Table 1 as benchmark methods: ``mpnet`` and ``dp3``.

* ``mpnet``: `gadget_jax.baselines.mpnet_plan.plan_mpnet` with the checkpoint ``--mpnet-checkpoint``
  (default ``checkpoints/mpnet_panda``) and the planner's default budgets (`MPNetPlannerConfig`),
  key = fold_in(key(seed), problem index). Its returned polyline is checked like a planner's
  (`methods.planner_record`: resampled to max(64, K) waypoints on the same polyline, `check_paths`
  at 0.01 rad), so SR, CI, PL and d_min mean what they mean for Bi-RRT; success = the planner's own
  claim and that check. T = the query's wall time (scene encoding, Pnet steps, HostChecker checks),
  the voxelisation separately (``voxelize_s``), JIT compilation excluded as for the diffusion
  methods (a query that compiled is run again with the same key).
* ``dp3``: `gadget_jax.baselines.dp3.sample_dp3` with ``--dp3-checkpoint`` (default ``checkpoints/dp3_panda``),
  ``--samples`` trajectories per query (the same count as the other diffusion methods), checked by
  the samplers' batched check; the record is a diffusion record (`methods.timed_sample_record`: the
  shortest free sample is returned). T = sampling + check, as for GADGET.

The paper's numbers for both (GADGET paper, Table 1, Panda): `PAPER_BASELINES`.

    python -m experiments.evaluation.baselines results/baselines [--n N]

prints the study's table (docs/baselines.md) from the records of an eval folder: per family and method
n, SR with its 95 % Wilson interval beside the paper's SR, CI, PL, T, and the diagnostics behind the
differences (MPNet: successes that are the straight start-goal segment, found before any network
step; DP3: the share of collision-free samples).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from experiments.evaluation.methods import planner_record, timed_sample_record, timed_voxels, watch_compiles
from experiments.evaluation.records import load_method_records
from experiments.evaluation.settings import ENVS, EvalSettings
from gadget_jax.baselines import registry as baselines
from gadget_jax.check import metrics
from gadget_jax.errors import CheckpointError, PlanningError
from gadget_jax.model.config import to_dict
from gadget_jax.robot.arm import Robot
from gadget_jax.scene.files import Problem

BASELINE_METHODS = ("mpnet", "dp3")
DEFAULT_MPNET_CHECKPOINT = pathlib.Path("checkpoints/mpnet_panda")
DEFAULT_DP3_CHECKPOINT = pathlib.Path("checkpoints/dp3_panda")
# the committed baselines' weights are held by this commit, not the tree (their cards and curves stay): Makefile
# target baseline-checkpoints
SEALED_WEIGHTS_COMMIT = "f881af6"
SEALED_WEIGHTS = (DEFAULT_MPNET_CHECKPOINT, DEFAULT_DP3_CHECKPOINT)
# SR [%] in the GADGET paper's Table 1 (Panda; spheres / bin / shelf)
PAPER_BASELINES = {"mpnet": {"spheres": 53.8, "bin": 38.7, "shelf": 35.1},
                   "dp3": {"spheres": 79.4, "bin": 76.3, "shelf": 67.8}}


def _load(method: str, path: str) -> tuple[Any, Any, pathlib.Path, int]:
    from gadget_jax.model.checkpoint import resolve

    if pathlib.Path(path) in SEALED_WEIGHTS and not (pathlib.Path(path) / "checkpoints").is_dir():
        raise CheckpointError(f"--method {method}: the weights of {path} are not in the tree (the tree must fit a "
                              f"device call; docs/results.md): `make baseline-checkpoints` restores them from commit "
                              f"{SEALED_WEIGHTS_COMMIT}, or train them with `make train-baselines`.")
    if not pathlib.Path(path).is_dir():
        raise CheckpointError(f"--method {method} needs a checkpoint at {path}, which does not exist. Train it with "
                              f"`python -m experiments.train --model {method} --data data/train --out {path} "
                              f"--preset small` (or `make train-baselines`), or pass --{method}-checkpoint.")
    root, step = resolve(path)
    params, cfg = baselines.load(path, method)
    return params, cfg, root, step


def params_digest(params: Any) -> str:
    """sha256 (12 hex) of a parameter tree's arrays in tree order: a retrained checkpoint at the same path and
    step gets another configuration id, so its records never resume another network's."""
    h = hashlib.sha256()
    for leaf in jax.tree.leaves(params):
        h.update(np.ascontiguousarray(np.asarray(leaf)).tobytes())
    return h.hexdigest()[:12]


def baseline_method(method: str, robot: Robot, s: EvalSettings) -> tuple[Callable[[int, Problem], dict], dict[str, Any]]:
    """The runner and configuration record of ``mpnet`` or ``dp3``.

    Raises:
        CheckpointError: a missing checkpoint, or one of another model.
    """
    path = s.mpnet_checkpoint if method == "mpnet" else s.dp3_checkpoint
    params, cfg, root, step = _load(method, path)
    n_points = cfg.encoder.num_points if method == "mpnet" else cfg.num_points
    base_key = jax.random.key(s.seed)
    record: dict[str, Any] = {"kind": method, "checkpoint": str(path), "checkpoint_step": step,
                              "checkpoint_dir": str(root), "params_sha256": params_digest(params),
                              "model": to_dict(cfg), "seed": s.seed,
                              "key": "fold_in(key(seed), problem index)", "resolution": s.resolution}

    if method == "mpnet":
        from gadget_jax.baselines.mpnet_plan import MPNetPlannerConfig, plan_mpnet

        pcfg = MPNetPlannerConfig()
        record.update(planner=to_dict(pcfg), variant="pure (no classical fallback)",
                      check="returned polyline resampled to max(64, K) waypoints, check_paths")

        def run(index: int, prob: Problem) -> dict[str, Any]:
            voxels, voxelize_s = timed_voxels(prob, n_points)
            key = jax.random.fold_in(base_key, index)

            def once():
                try:
                    return plan_mpnet(params, cfg, robot, prob.scene, voxels, prob.q_start, prob.q_goal, key, pcfg,
                                      allowed_contacts=prob.allowed_contacts, resolution=s.resolution)
                except PlanningError as e:
                    return e

            plan, compiled = watch_compiles(once)
            compile_s = None
            if compiled and not isinstance(plan, PlanningError):
                first = plan.time_s
                plan, _ = watch_compiles(once)
                compile_s = max(0.0, first - plan.time_s)
            if isinstance(plan, PlanningError):
                out = {"ok": False, "status": f"error: {plan}", "solve_s": 0.0, "simplify_s": 0.0, "path": None,
                       "num_checks": None}
                extra = {}
            else:
                out = {"ok": plan.success, "status": plan.status, "solve_s": plan.time_s, "simplify_s": 0.0,
                       "path": None if plan.path is None else plan.path.tolist(), "num_checks": plan.num_checks}
                extra = {"num_replans": plan.num_replans, "num_net_calls": plan.num_net_calls}
            rec = planner_record(robot, prob, out, s)
            del rec["simplify_s"], rec["solve_s"]
            rec.update(voxelize_s=voxelize_s, compile_s=compile_s, **extra)
            return rec

        return run, record

    from gadget_jax.baselines.dp3 import sample_dp3

    record.update(samples=s.samples, sampler=f"DDIM eta 0, {cfg.inference_steps} steps, no guidance",
                  check="every sample, the samplers' batched check (check_paths rules)")

    def run_dp3(index: int, prob: Problem) -> dict[str, Any]:
        voxels, voxelize_s = timed_voxels(prob, n_points)
        key = jax.random.fold_in(base_key, index)

        def once():
            return sample_dp3(params, cfg, robot, voxels, prob.q_start, prob.q_goal, key, s.samples, scene=prob.scene,
                              allowed_contacts=prob.allowed_contacts, resolution=s.resolution)

        return timed_sample_record(once, prob, voxelize_s)

    return run_dp3, record


def _mean(vals: list[float]) -> float | None:
    return sum(vals) / len(vals) if vals else None


def render_study(folder: pathlib.Path, robot: str = "panda", n: int | None = None) -> str:
    """Markdown: ours beside the paper's SR per family (see the module docstring); the first `n` records
    of each family (None = all there are; the row's n is what it has)."""
    rows = ["| family | method | n | SR [%] | SR 95 % | paper SR [%] | CI [%] | PL [rad] | T [s] | diagnostic |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for env in ENVS:
        for m in BASELINE_METHODS:
            recs = load_method_records(folder / f"{robot}_{env}", m, n if n is not None else 10**9)
            if not recs:
                continue
            agg = metrics.aggregate(recs)
            lo, hi = agg["sr_ci95"]
            ok = [r for r in recs if r["success"]]
            if m == "mpnet":
                straight = sum(1 for r in ok if r.get("num_net_calls") == 0)
                replanned = sum(1 for r in ok if (r.get("num_replans") or 0) > 0)
                diag = (f"{straight} of {len(ok)} successes are the straight segment; {replanned} needed replanning; "
                        f"failures: {sum(1 for r in recs if r['status'] == 'no_connection')} no connection, "
                        f"{sum(1 for r in recs if r['status'] == 'infeasible')} infeasible after replanning")
            else:
                diag = f"free samples {100 * _mean([r['free_share'] for r in recs]):.1f} %"
            fmt = lambda x, k=1: "-" if x is None else f"{x:.{k}f}"  # noqa: E731
            rows.append(f"| {env} | {'MPNet' if m == 'mpnet' else 'DP3'} | {agg['n']} | {100 * agg['sr']:.1f} | "
                        f"{100 * lo:.1f}-{100 * hi:.1f} | {PAPER_BASELINES[m][env]:.1f} | "
                        f"{fmt(None if agg['ci'] is None else 100 * agg['ci'])} | "
                        f"{fmt(_mean([r['path_length'] for r in ok]))} | {fmt(_mean([r['time_s'] for r in ok]), 2)} | "
                        f"{diag} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="The baselines study's table from an eval folder's records.")
    ap.add_argument("folder", type=pathlib.Path)
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--n", type=int, default=None, help="first n records per family (default: all)")
    ap.add_argument("--json", action="store_true", help="print the aggregates as JSON instead")
    a = ap.parse_args(argv)
    if a.json:
        out = {env: {m: metrics.aggregate(load_method_records(a.folder / f"{a.robot}_{env}", m, a.n or 10**9))
                     for m in BASELINE_METHODS} for env in ENVS}
        print(json.dumps(metrics.json_safe(out), indent=1))
        return
    print(render_study(a.folder, a.robot, a.n), end="")


if __name__ == "__main__":
    main()
