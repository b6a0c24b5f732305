"""The recovery table: pure GADGET, GADGET with recovery and Bi-RRT on the same problems of each family.

    python -m experiments.studies.recovery_table results/everyday/test                    # every family found there
    python -m experiments.studies.recovery_table results/everyday/test --envs tabletop,cage --n 200
    python -m experiments.studies.recovery_table results/everyday/test_cpu_mixed --birrt-from results/everyday/test_cpu,results/eval

Reads ``<folder>/<robot>_<env>/<method>.jsonl`` (records of `experiments.eval`), keeps for each family the
first n problems that every method has (the largest common prefix, or ``--n``), and writes
``<folder>/table_recovery_<robot>.md`` and ``.json``: per method SR with its 95 % Wilson interval, CI, PL,
T p50 / p95 over successes, and for ``gadget_recover`` the share of queries each stage served (``source``:
diffusion, repaired, fallback, or none) and its median T against pure GADGET's on the queries both timed
(the same device in the same run).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

import numpy as np

from experiments.evaluation.records import read_records, record_file
from experiments.evaluation.settings import ENVS, LABELS, TASK_ENVS
from gadget_jax.check import metrics
from gadget_jax.errors import GadgetError
from gadget_jax.scene.files import atomic_write_text

METHODS = ("gadget", "gadget_recover", "birrt")
SOURCES = ("diffusion", "repaired", "fallback")


def pure_from_recover(r: dict[str, Any]) -> dict[str, Any]:
    """Pure GADGET's record from a gadget_recover record: its diffusion stage ran the same samples (same key
    and setting) and the same check, so the pure planner succeeded exactly where the samples held a free path."""
    ok = r["pure_success"] if "pure_success" in r else r.get("source") == "diffusion" and r.get("success", False)
    return {"index": r["index"], "success": bool(ok), "device": r.get("device"), "derived": True,
            "time_s": r.get("pure_time_s", (r.get("sample_s") or 0.0) + (r.get("check_s") or 0.0)),
            "collision_intensity": r.get("pure_collision_intensity"), "path_length": r.get("pure_path_length"),
            "d_min": None, "free_share": None}


def common_records(folder: pathlib.Path, methods: tuple[str, ...], n: int | None,
                   elsewhere: dict[str, pathlib.Path] | None = None) -> dict[str, list[dict]]:
    """Each method's records of problems 0 .. k-1, k = the largest prefix all of them hold (at most `n`).
    Without ``gadget.jsonl``, pure GADGET's records are derived from ``gadget_recover.jsonl`` (`pure_from_recover`).
    ``elsewhere`` maps a method to another folder of the same family that holds its records (e.g. Bi-RRT run
    once on the CPU beside GADGET runs of several models)."""
    by_method = {}
    for m in methods:
        path = record_file((elsewhere or {}).get(m, folder), m)
        by_method[m] = {r["index"]: r for r in read_records(path)}
    if not by_method.get("gadget") and by_method.get("gadget_recover") and "gadget" in methods:
        by_method["gadget"] = {i: pure_from_recover(r) for i, r in by_method["gadget_recover"].items()}
    k = 0
    while (n is None or k < n) and all(k in recs for recs in by_method.values()):
        k += 1
    return {m: [recs[i] for i in range(k)] for m, recs in by_method.items()}


def recovery_row(recover: list[dict], pure: list[dict]) -> dict[str, Any]:
    """Stage shares of gadget_recover and its median T against pure GADGET's on the queries both timed."""
    n = len(recover)
    shares = {s: sum(1 for r in recover if r.get("success") and r.get("source") == s) / n if n else None
              for s in SOURCES}
    shares["none"] = sum(1 for r in recover if not r.get("success")) / n if n else None
    both = [(a["time_s"], b["time_s"]) for a, b in zip(recover, pure)
            if a.get("time_s") is not None and b.get("time_s") is not None and a.get("success") and b.get("success")]
    t_rec = float(np.median([a for a, _ in both])) if both else None
    t_pure = float(np.median([b for _, b in both])) if both else None
    stage = {k: metrics.summarize(r.get(k) for r in recover if r.get("source") in ("repaired", "fallback"))
             for k in ("repair_s", "fallback_s", "shortcut_s")}
    return {"n": n, "shares": shares, "paired_timed": len(both), "t_median_recover": t_rec, "t_median_pure": t_pure,
            "t_ratio": t_rec / t_pure if both and t_pure else None, "recovered_stage_times": stage}


def birrt_folder(out: pathlib.Path, robot: str, env: str, baselines: list[pathlib.Path]) -> pathlib.Path:
    """Where a family's Bi-RRT records are: the first of `baselines` that holds ``<robot>_<env>/birrt.jsonl``, else
    the family's own folder under `out`."""
    for b in baselines:
        if record_file(b / f"{robot}_{env}", "birrt").exists():
            return b / f"{robot}_{env}"
    return out / f"{robot}_{env}"


def summarize_folder(out: pathlib.Path, robot: str, envs: list[str], n: int | None,
                     baselines: list[pathlib.Path] | None = None) -> dict[str, Any]:
    table: dict[str, Any] = {"robot": robot, "envs": {}}
    for env in envs:
        folder = out / f"{robot}_{env}"
        if not folder.is_dir():
            continue
        bfolder = birrt_folder(out, robot, env, baselines or [])
        recs = common_records(folder, METHODS, n, {"birrt": bfolder})
        k = len(next(iter(recs.values())))
        if k == 0:
            continue
        row = {m: metrics.aggregate(r) for m, r in recs.items()}
        for m, r in recs.items():
            row[m]["timed_on"] = sorted({x["device"] for x in r if x.get("device")})
        row["recovery"] = recovery_row(recs["gadget_recover"], recs["gadget"])
        table["envs"][env] = {"n": k, "methods": row, "pure_derived": any(r.get("derived") for r in recs["gadget"]),
                              "birrt_from": str(bfolder)}
    return table


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def render(table: dict[str, Any]) -> str:
    lines = ["| family (n) | method | SR [%] (95 % Wilson) | CI [%] | PL [rad] | T p50 / p95 [s] |",
             "| --- | --- | --- | --- | --- | --- |"]
    for env, e in table["envs"].items():
        for m in METHODS:
            a = e["methods"][m]
            lo, hi = a["sr_ci95"] or (None, None)
            t = a["time"]
            tt = "-" if t["p50"] is None else f"{t['p50']:.3f} / {t['p95']:.3f}"
            pl = "-" if a["path_length"]["mean"] is None else f"{a['path_length']['mean']:.2f}"
            lines.append(f"| {env} ({e['n']}) | {LABELS.get(m, m)} | {_pct(a['sr'])} ({_pct(lo)}-{_pct(hi)}) | "
                         f"{_pct(a['ci'])} | {pl} | {tt} |")
    lines += ["", "| family | served by diffusion / repair / fallback / none [%] | median T recover / pure [s] (ratio, "
              "paired n) | repair / fallback / shortcut p50 [s] (recovered queries) |", "| --- | --- | --- | --- |"]
    for env, e in table["envs"].items():
        r = e["methods"]["recovery"]
        sh = " / ".join(_pct(r["shares"][s]) for s in (*SOURCES, "none"))
        tr = ("-" if r["t_ratio"] is None else
              f"{r['t_median_recover']:.3f} / {r['t_median_pure']:.3f} ({r['t_ratio']:.2f}x, {r['paired_timed']})")
        st = " / ".join("-" if r["recovered_stage_times"][k]["p50"] is None else f"{r['recovered_stage_times'][k]['p50']:.3f}"
                        for k in ("repair_s", "fallback_s", "shortcut_s"))
        lines.append(f"| {env} | {sh} | {tr} | {st} |")
    devices = sorted({d for e in table["envs"].values() for m in METHODS for d in e["methods"][m]["timed_on"]})
    derived = [env for env, e in table["envs"].items() if e.get("pure_derived")]
    sources = sorted({str(pathlib.Path(e["birrt_from"]).parent) for e in table["envs"].values()})
    lines += ["", f"Devices: {', '.join(devices) or '-'}. Bi-RRT's records from {', '.join(f'`{x}`' for x in sources)}. "
              "Every method on the same first n problems of each family; "
              "T over successes (GADGET's T from its single-query records; the batched ones are untimed)."]
    if derived:
        lines.append(f"GADGET (pure) in {', '.join(derived)}: from the gadget_recover records' diffusion stage (the same "
                     "samples, key and check as the gadget method; `pure_from_recover`); '-' where those records "
                     "predate the stored CI / PL.")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", type=pathlib.Path)
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--envs", default=None, help="comma-separated families (default: every family in the folder)")
    ap.add_argument("--n", type=int, default=None, help="at most this many problems per family")
    ap.add_argument("--birrt-from", default=None,
                    help="comma-separated folders: a family's Bi-RRT records come from the first that holds "
                         "<folder>/<robot>_<env>/birrt.jsonl (the same test problems), else from the family's own folder")
    a = ap.parse_args(argv)
    baselines = [pathlib.Path(x) for x in a.birrt_from.split(",")] if a.birrt_from else []
    missing = [str(b) for b in baselines if not b.is_dir()]
    if missing:
        sys.exit(f"recovery_table: --birrt-from: not a folder: {', '.join(missing)}")
    envs = a.envs.split(",") if a.envs else [e for e in ENVS + TASK_ENVS if (a.folder / f"{a.robot}_{e}").is_dir()]
    try:
        table = summarize_folder(a.folder, a.robot, envs, a.n, baselines)
    except GadgetError as e:
        sys.exit(f"recovery_table: {e}")
    if not table["envs"]:
        sys.exit(f"recovery_table: no family in {a.folder} has records of all of {', '.join(METHODS)}")
    text = render(table)
    atomic_write_text(a.folder / f"table_recovery_{a.robot}.md", text)
    atomic_write_text(a.folder / f"table_recovery_{a.robot}.json", json.dumps(metrics.json_safe(table), indent=1))
    print(text)
    return table


if __name__ == "__main__":
    main()
