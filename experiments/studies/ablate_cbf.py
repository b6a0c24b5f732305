"""CBF ablation (the paper's safety-margin / temporal-factor study): GADGET over a grid of eps x alpha_cbf.

    python -m experiments.studies.ablate_cbf                                   # full n (1000): a GPU job
    python -m experiments.studies.ablate_cbf --n 10 --round 5                  # CPU smoke (hours on 2 cores at n = 20)
    python -m experiments.studies.ablate_cbf --aggregate-only                  # figure and table from the records
    python -m experiments.studies.ablate_cbf --n 100 --round 25 --query-batch 8 --timed-first 20   # a GPU call

Every cell (eps, alpha_cbf) runs GADGET on the first ``--n`` problems of the Panda sphere test set
(``data/testsets/panda_spheres.json``) with the recommended sampler setting (``--settings``, default
``experiments/presets/default.json``) except for the two swept values. Records come from
`experiments.eval.run_method` (one JSONL per cell under ``--out/cells/eps<e>_alpha<a>/gadget.jsonl``, the
same resumable, config-checked records as the benchmark). Cells are filled in rounds of ``--round``
problems (every cell gets problems 0..r-1 before any gets more), so a run cut short leaves a balanced
grid; a rerun resumes. Same problems and keys in every cell (key = fold_in(key(seed), problem index)).

Outputs under ``--out`` (default ``results/studies/ablate_cbf``): ``table.md`` (SR with its Wilson
interval, PL, d_min, CI and T per cell, with n), ``summary.json`` and ``ablate_cbf.png`` (4 panels:
SR, PL, d_min, CI against alpha_cbf, one curve per eps; the title states n and the device).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from typing import Any

from experiments.eval import (
    EvalSettings,
    apply_settings_file,
    devices_record,
    file_id,
    load_method_records,
    run_method,
    summarize_method,
)
from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.sampling.cbf import DEFAULT_ALPHA_CBF, GuideParams
from gadget_jax.scene.files import atomic_write_text, load_problems

DEFAULT_EPS = (0.005, 0.01, 0.02, 0.04)  # m; the default 0.02 (GuideParams.create) in the middle
DEFAULT_ALPHAS = (0.1, 0.25, 0.5, 0.75, 1.0)  # alpha_cbf in (0, 1]; the default 1.0 is the upper end
PROBLEMS = pathlib.Path("data/testsets/panda_spheres.json")
PRESET = pathlib.Path("experiments/presets/default.json")
OUT = pathlib.Path("results/studies/ablate_cbf")


def cell_name(eps: float, alpha: float) -> str:
    return f"eps{eps:g}_alpha{alpha:g}"


def float_list(text: str) -> tuple[float, ...]:
    """argparse type: comma-separated floats."""
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not vals:
        raise argparse.ArgumentTypeError("expected at least one number")
    return vals


def check_grid(eps: tuple[float, ...], alphas: tuple[float, ...]) -> None:
    """Raise `ConfigurationError` for a value `GuideParams` rejects (before any work)."""
    for e in eps:
        for a in alphas:
            GuideParams.create(eps=e, alpha_cbf=a)


def run_grid(robot, problems, set_id: str, s: EvalSettings, eps: tuple[float, ...], alphas: tuple[float, ...],
             out: pathlib.Path, n: int, round_size: int, progress: bool = True, query_batch: int = 1,
             timed_first: int = 100) -> None:
    """Fill every cell up to `n` problems, `round_size` problems per cell per round (resumes). `query_batch` and
    `timed_first` as in `run_method`: problems from index `timed_first` on run `query_batch` at a time (the
    same samples as one at a time; their records carry no T)."""
    cells = [(e, a) for e in eps for a in alphas]
    t0 = time.perf_counter()
    for upto in range(min(round_size, n), n + round_size, round_size):
        upto = min(upto, n)
        for k, (e, a) in enumerate(cells):
            cell_s = dataclasses.replace(s, eps=e, alpha_cbf=a)
            run_method("gadget", robot, problems[:upto], out / "cells" / cell_name(e, a), cell_s, set_id=set_id,
                       progress=False, query_batch=query_batch, timed_first=timed_first)
            if progress:
                print(f"[ablate_cbf] round to n = {upto}: cell {k + 1}/{len(cells)} ({cell_name(e, a)}) done, "
                      f"{time.perf_counter() - t0:.0f} s", flush=True)
        if upto == n:
            break


def collect(out: pathlib.Path, eps: tuple[float, ...], alphas: tuple[float, ...], n: int) -> list[dict[str, Any]]:
    """One row per cell with records: eps, alpha_cbf and `summarize_method` of its first n records."""
    rows = []
    for e in eps:
        for a in alphas:
            recs = load_method_records(out / "cells" / cell_name(e, a), "gadget", n)
            if recs:
                rows.append({"eps": e, "alpha_cbf": a, "devices": sorted({r.get("device") for r in recs}),
                             **summarize_method(recs)})
    return rows


def _v(st: dict | None, key: str = "mean") -> float | None:
    return None if not st or st.get(key) is None else st[key]


def render_table(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    """Markdown table of the grid (every row shares the same problems: indices 0..n-1 of the set)."""
    f = lambda x, s=1.0, d=1: "-" if x is None else f"{x * s:.{d}f}"  # noqa: E731
    lines = [f"# CBF ablation: GADGET on {meta['problems']} (first n problems, the same in every row)", "",
             f"Command: `{meta['command']}`; device {meta['device']}; settings {meta['settings_file']} except eps and "
             f"alpha_cbf; {meta['date']}.", "",
             f"Records made by ({meta.get('out', 'results/studies/ablate_cbf')}/runs.txt; each resumes the last):", "",
             *[f"    {line}" for line in meta["runs"]], "",
             "SR [%] (95 % Wilson), PL [rad] and d_min [cm] mean over successes, CI [%] waypoints in collision over "
             "all samples, T [s] mean over the timed successes (the first --timed-first problems of a cell, each run "
             "alone" + ("; CPU timings shared with other jobs: indicative only" if "cpu" in meta["device"].lower() else "")
             + ").", "",
             "| eps [m] | alpha_cbf | n | SR [%] | SR 95 % | PL [rad] | d_min [cm] | CI [%] | T [s] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lo, hi = r["sr_ci95"]
        lines.append(f"| {r['eps']:g} | {r['alpha_cbf']:g} | {r['n']} | {f(r['sr'], 100)} | {lo * 100:.0f}-{hi * 100:.0f} | "
                     f"{f(_v(r['path_length']), 1, 2)} | {f(_v(r['d_min']), 100, 2)} | {f(r['ci'], 100, 2)} | "
                     f"{f(_v(r['time']), 1, 2)} |")
    return "\n".join(lines) + "\n"


def plot_grid(rows: list[dict[str, Any]], png: pathlib.Path, title: str) -> None:
    """4 panels (SR, PL, d_min, CI) against alpha_cbf, one curve per eps; SR with Wilson bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    panels = (("sr", "success rate SR [%]", 100.0), ("path_length", "path length PL [rad]", 1.0),
              ("d_min", "clearance d_min [cm]", 100.0), ("ci", "collision intensity CI [%]", 100.0))
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.9), constrained_layout=True)
    for e in sorted({r["eps"] for r in rows}):
        rs = sorted((r for r in rows if r["eps"] == e), key=lambda r: r["alpha_cbf"])
        x = np.array([r["alpha_cbf"] for r in rs])
        for ax, (key, label, scale) in zip(axes, panels, strict=True):
            raw = [r[key] if key in ("sr", "ci") else _v(r[key]) for r in rs]
            y = np.array([np.nan if v is None else v * scale for v in raw])
            if key == "sr":
                ci = np.array([r["sr_ci95"] for r in rs]) * 100
                ax.errorbar(x, y, yerr=[y - ci[:, 0], ci[:, 1] - y], marker="o", capsize=3, label=f"eps = {e * 100:g} cm")
            else:
                ax.plot(x, y, marker="o", label=f"eps = {e * 100:g} cm")
            ax.set(xlabel="alpha_cbf", title=label)
            ax.grid(alpha=0.3)
    axes[0].set_ylim(0, 105)
    axes[0].legend(fontsize=8, loc="lower right")
    fig.suptitle(title, fontsize=10)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(png)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--eps", type=float_list, default=DEFAULT_EPS, help="comma-separated margins, m")
    ap.add_argument("--alpha-cbf", type=float_list, default=DEFAULT_ALPHAS, help="comma-separated values in (0, 1]")
    ap.add_argument("--n", type=int, default=1000, help="first n problems of the set per cell")
    ap.add_argument("--round", type=int, default=10, help="problems added to every cell per round")
    ap.add_argument("--problems", type=pathlib.Path, default=PROBLEMS)
    ap.add_argument("--settings", type=pathlib.Path, default=PRESET, help="EvalSettings JSON (the recommended setting)")
    ap.add_argument("--samples", type=int, default=None, help="override the settings' samples per query")
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--aggregate-only", action="store_true", help="run nothing: figure and table from the records")
    ap.add_argument("--query-batch", type=int, default=1,
                    help="problems from --timed-first on run this many per sampler call (a GPU's throughput)")
    ap.add_argument("--timed-first", type=int, default=100, help="the first this many run one at a time, timed")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if a.n < 1 or a.round < 1 or a.query_batch < 1 or a.timed_first < 0:
        ap.error(f"--n, --round and --query-batch must be >= 1 and --timed-first >= 0, got {a.n}, {a.round}, "
                 f"{a.query_batch} and {a.timed_first}")
    try:
        check_grid(a.eps, a.alpha_cbf)
        s = apply_settings_file(EvalSettings(), a.settings)
        if a.samples is not None:
            s = dataclasses.replace(s, samples=a.samples)
        problems = load_problems(a.problems)[:a.n]
        robots = sorted({p.robot for p in problems})
        if len(robots) != 1:
            raise ConfigurationError(f"{a.problems}: expected problems of one robot, got {robots}")
        set_id = file_id(a.problems)
        if not a.aggregate_only:
            from gadget_jax.robot.arm import load_robot

            a.out.mkdir(parents=True, exist_ok=True)
            with (a.out / "runs.txt").open("a") as f:  # which commands made the records (the table lists them)
                f.write(f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC  python -m experiments.studies.ablate_cbf "
                        f"{' '.join(sys.argv[1:] if argv is None else argv)}\n")

            run_grid(load_robot(robots[0]), problems, set_id, s, a.eps, a.alpha_cbf, a.out, len(problems), a.round,
                     progress=not a.quiet, query_batch=a.query_batch, timed_first=a.timed_first)
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    rows = collect(a.out, a.eps, a.alpha_cbf, len(problems))
    if not rows:
        print(f"error: no records under {a.out / 'cells'}", file=sys.stderr)
        return 2
    dev = devices_record()
    devices = sorted({d for r in rows for d in r["devices"]})
    if any(d.endswith("(cpu)") for d in devices):  # the JAX device tag of a CPU says nothing about the machine
        devices = [f"{d}: {dev['cpu_count']}-core {dev['cpu']} CPU" if d.endswith("(cpu)") else d for d in devices]
    ns = sorted({r["n"] for r in rows})
    n_text = f"n = {ns[0]}" if len(ns) == 1 else f"n = {ns[0]}-{ns[-1]}"
    meta = {"problems": str(a.problems), "problem_set_id": set_id, "settings_file": str(a.settings),
            "settings": dataclasses.asdict(s), "device": ", ".join(devices), "devices_this_run": dev,
            "command": "python -m experiments.studies.ablate_cbf " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "default_eps": 0.02, "out": str(a.out),
            "default_alpha_cbf": DEFAULT_ALPHA_CBF,
            "runs": (a.out / "runs.txt").read_text().splitlines() if (a.out / "runs.txt").exists() else []}
    a.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out / "summary.json", json.dumps({"meta": meta, "cells": rows}, indent=1))
    atomic_write_text(a.out / "table.md", render_table(rows, meta))
    plot_grid(rows, a.out / "ablate_cbf.png",
              f"CBF ablation, GADGET on Panda sphere test problems: the first {n_text} problems per cell, "
              f"{a.settings.name} otherwise; device {meta['device']}")
    if not a.quiet:
        print(render_table(rows, meta))
    return 0


if __name__ == "__main__":
    sys.exit(main())
