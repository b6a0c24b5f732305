"""Aggregation of a method's records and the per-robot summary file (with its tables and chart)."""

from __future__ import annotations

import json
import pathlib
from typing import Any

from experiments.evaluation.settings import ENVS, PAPER
from experiments.evaluation.tables import plot_bars, render_robot_table, render_tables
from gadget_jax.check import metrics
from gadget_jax.scene.files import atomic_write_text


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



TIMING_METHOD = ("wall clock (time.perf_counter). Diffusion: T = sampling (encoder + reverse process, "
                 "block_until_ready) + batched check of all samples, after JIT compilation (a query during which JAX "
                 "compiled is run again with the same key; compile_s = first - second); voxelisation separate. Planners: "
                 "T = OMPL solve() time; simplification separate. Failures: time spent. T statistics over successes.")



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


