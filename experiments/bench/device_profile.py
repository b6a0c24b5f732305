"""Where `plan`'s device call spends its time: a profiler trace of `device_plan` on validation problems, summarised
by kernel.

    python -m experiments.bench.device_profile --out results/bench/device_profile/<device>.json
    python -m experiments.bench.device_profile --products elementwise --out ...   # the products' A/B
    python -m experiments.bench.device_profile --batch-queries 64 --out ...       # the batched call

Each problem's call runs once to compile and warm, then `--repeats` times inside `jax.profiler.trace` (Perfetto's
JSON export, which needs no viewer). The summary, per call: the wall time, how many kernels (device events) ran and
for how long in all (the union of their intervals: the device's busy time; the rest of the wall is launch latency,
host work and transfers), the time in matrix-product kernels (cuBLAS / CUTLASS gemms, by name), and the kernels that
took the most time, each with XLA's op name where the trace gives it. On a CPU the XLA thunks stand in for kernels.
The raw trace stays in the run folder unless `--keep-trace` copies it beside the summary.
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import pathlib
import shutil
import tempfile
import time

import numpy as np

from experiments.bench.device_latency import PRODUCTS, use_products
from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import enable_compile_cache, run_main
from gadget_jax.scene.files import atomic_write_text

GEMM_MARKERS = ("gemm", "xmma", "cublas", "cutlass", "dot")  # kernel names of matrix products
TOP_KERNELS = 40


def _busy_us(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of (start, end) intervals."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if a > end:
            total, end = total + (b - a), b
        elif b > end:
            total, end = total + (b - end), b
    return total


def summarise_trace(events: list[dict], calls: int, wall_s: float) -> dict:
    """Per-call figures of a Perfetto trace's complete events ('X'): those of the device processes (names with
    'GPU' or 'device'), or where there are none (a CPU), XLA's thunks (the events that name an HLO op)."""
    names = {e["pid"]: e["args"]["name"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    xs = [e for e in events if e.get("ph") == "X" and "dur" in e]
    dev_pids = {p for p, n in names.items() if "gpu" in n.lower() or "device" in n.lower()}
    if dev_pids:
        kern = [e for e in xs if e["pid"] in dev_pids]
        source = "device: " + ", ".join(sorted(names[p] for p in dev_pids))
    else:
        kern = [e for e in xs if "hlo_op" in (e.get("args") or {})]
        source = "host: XLA's thunks (no device process in the trace)"
    by: dict[str, dict] = {}
    for e in kern:
        r = by.setdefault(e["name"], {"name": e["name"], "count": 0, "total_us": 0.0,
                                      "hlo_op": (e.get("args") or {}).get("hlo_op")})
        r["count"] += 1
        r["total_us"] += float(e["dur"])
    gemm = sum(r["total_us"] for r in by.values() if any(m in r["name"].lower() for m in GEMM_MARKERS))
    gemm_n = sum(r["count"] for r in by.values() if any(m in r["name"].lower() for m in GEMM_MARKERS))
    busy = _busy_us([(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kern])
    top = sorted(by.values(), key=lambda r: -r["total_us"])[:TOP_KERNELS]
    per = max(calls, 1)
    return {"source": source, "calls": calls, "wall_ms_per_call": 1e3 * wall_s / per,
            "kernels_per_call": len(kern) / per, "busy_ms_per_call": busy / 1e3 / per,
            "kernel_ms_per_call": sum(float(e["dur"]) for e in kern) / 1e3 / per,
            "gemm_kernels_per_call": gemm_n / per, "gemm_ms_per_call": gemm / 1e3 / per,
            "distinct_kernels": len(by),
            "top": [dict(r, ms_per_call=r["total_us"] / 1e3 / per) for r in top]}


def read_trace(log_dir: str) -> list[dict]:
    """The complete and metadata events of the newest Perfetto export under `log_dir`."""
    found = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir}: the profiler wrote no trace")
    with gzip.open(found[-1], "rt") as f:
        d = json.load(f)
    return d["traceEvents"] if isinstance(d, dict) else d


def profile_calls(calls: list, repeats: int, log_dir: str) -> tuple[list[dict], int, float]:
    """Run each zero-argument `calls` once (compile, warm), then all of them `repeats` times under the profiler:
    (trace events, calls traced, wall seconds of the traced calls)."""
    import jax

    for c in calls:
        jax.block_until_ready(c())
    wall, n = 0.0, 0
    with jax.profiler.trace(log_dir, create_perfetto_trace=True):
        for _ in range(repeats):
            for c in calls:
                t0 = time.perf_counter()
                jax.block_until_ready(c())
                wall, n = wall + time.perf_counter() - t0, n + 1
    return read_trace(log_dir), n, wall


def _batch_call(robot, model, cfg, guide, families, queries: int):
    """A zero-argument call of `device_plan_batch` (repair on, as `plan_batch` calls it) over `queries` validation
    queries, the families in turn, their Scenes in the standard slots."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_batch import device_plan_batch, stack_scenes

    per = [_problems([f], 50, "val") for f in families]
    pick = [per[k % len(per)][(k // len(per)) % len(per[k % len(per)])][2] for k in range(queries)]
    sc = stack_scenes([gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
                       for p in pick])
    qs = jnp.asarray(np.stack([p.q_start for p in pick]), jnp.float32)
    qg = jnp.asarray(np.stack([p.q_goal for p in pick]), jnp.float32)
    keys = jax.random.split(jax.random.key(0), queries)
    return lambda: device_plan_batch(model.params, robot, sc, qs, qg, keys, guide, cfg, jnp.float32(0.01), repair=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--settings", default=PRESET)
    ap.add_argument("--num-problems", type=int, default=1, help="validation problems a family")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--products", choices=PRODUCTS, default="highest",
                    help="the kinematics' products (`experiments.bench.device_latency.use_products`): %(default)s")
    ap.add_argument("--batch-queries", type=int, default=0,
                    help="profile `device_plan_batch` over this many validation queries (the families in turn) "
                         "instead of single calls")
    ap.add_argument("--keep-trace", action="store_true", help="copy the raw trace beside the summary")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    enable_compile_cache()
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_plan import device_plan

    use_products(args.products)
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, args.settings)
    res = jnp.float32(0.01)
    if args.batch_queries:
        calls = [_batch_call(robot, model, cfg, guide, args.families, args.batch_queries)]
    else:
        calls = []
        for _, i, p in _problems(args.families, args.num_problems, "val"):
            sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
            a = (sc, jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i))
            calls.append(lambda a=a: device_plan(model.params, robot, a[0], a[1], a[2], a[3], guide, cfg, res))
    log_dir = tempfile.mkdtemp(prefix="device_profile_")
    events, n, wall = profile_calls(calls, args.repeats, log_dir)
    dev = str(jax.devices()[0].device_kind) if jax.default_backend() != "cpu" else "cpu"
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = {"command": "python -m experiments.bench.device_profile " + " ".join(argv or os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "settings": args.settings,
               "products": args.products, "batch_queries": args.batch_queries,
               "problems": args.batch_queries or len(calls), **summarise_trace(events, n, wall)}
    if args.keep_trace:
        found = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
        shutil.copy(found[-1], out.with_suffix(".trace.json.gz"))
    atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "top"}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
