"""Where `plan`'s device call spends its time: a profiler trace of `device_plan` on validation problems, summarised
by kernel.

    python -m experiments.bench.device_profile --out results/bench/device_profile/<device>.json
    python -m experiments.bench.device_profile --products elementwise --out ...   # the products' A/B
    python -m experiments.bench.device_profile --batch-queries 64 --out ...       # the batched call
    python -m experiments.bench.device_profile --accelerator-shape --out ...      # a GPU's program, on a CPU
    python -m experiments.bench.device_profile --plan --out ...                   # gj.plan end to end

Each problem's call runs once to compile and warm, then `--repeats` times inside `jax.profiler.trace` (Perfetto's
JSON export, which needs no viewer). The summary, per call: the wall time, how many kernels (device events) ran and
for how long in all (the union of their intervals: the device's busy time; the rest of the wall is launch latency,
host work and transfers), the time in matrix-product kernels (cuBLAS / CUTLASS gemms, by name), and the kernels that
took the most time, each with XLA's op name where the trace gives it; and the kernels by stage (the `gadget_jax`
functions below the entry: `_sample_and_choose > denoise`, `_finish > _shortcut`, ...) and by innermost source line, from
the compiled modules' stack frames (`hlo_sites`; the batched call's three programs, `BATCH_PROGRAMS`, each lowered
again with the arguments of its first call). Kernels that XLA runs inside command buffers (CUDA graphs) name the
buffer, not their op, and stay unmapped: `XLA_FLAGS=--xla_gpu_enable_command_buffer=` runs them one by one (a form
for attribution, not for timing; the summary records `XLA_FLAGS`). On a CPU the XLA thunks stand in for kernels.
The raw trace stays in the run folder unless `--keep-trace` copies it beside the summary.
"""

from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import pathlib
import re
import shutil
import tempfile
import time

import numpy as np

from experiments.bench.device_latency import add_query_args, apply_query_args, batch_inputs, in_turn
from experiments.bench.plan import _problems, _settings, single_chunks_in_effect
from experiments.cli import enable_compile_cache, run_main
from experiments.machine import device_kind
from gadget_jax.scene.files import atomic_write_text

GEMM_MARKERS = ("gemm", "xmma", "cublas", "cutlass", "dot")  # kernel names of matrix products
WRAPPERS = ("GuidedJit.",)  # gadget_jax functions that only call the jitted one (`sampling.cbf.GuidedJit`)
TOP_KERNELS = 40
STAGE_DEPTH = 2  # functions below the entry that name a stage ("_finish > _shortcut")
BATCH_PROGRAMS = ("_first_batch", "_repair_chunk", "_certify_chunk")  # the jitted stages of `device_plan_batch`


_TABLE = re.compile(r"^(\d+) (.*)$")
_FIELDS = re.compile(r"(\w+)=(\d+)")
_META = re.compile(r'^\s*(?:ROOT )?%([\w.\-]+) = .*?metadata=\{[^}]*?stack_frame_id=(\d+)')


def hlo_sites(text: str) -> dict[str, tuple[str, str]]:
    """Where each instruction of a compiled module's text (`Compiled.as_text()`) comes from: {instruction name:
    (stage, site)}, read from the module's stack-frame tables. The stage is the first `STAGE_DEPTH` named
    `gadget_jax` functions below the entry function (`_sample_and_choose > denoise`), the site the innermost
    `gadget_jax` frame (`robot/arm.py:fk_bodies:206`). A printed parent frame id p means frame p - 1 (0: none)."""
    tables: dict[str, dict[int, str]] = {}
    name, body = None, text.splitlines()
    for line in body:
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            name = line
            tables[name] = {}
        elif name and (m := _TABLE.match(line)):
            tables[name][int(m.group(1))] = m.group(2)
        elif name and line.strip():
            name = None
    files = {k: v.strip('"') for k, v in tables.get("FileNames", {}).items()}
    funcs = {k: v.strip('"') for k, v in tables.get("FunctionNames", {}).items()}
    locs = {k: dict((a, int(b)) for a, b in _FIELDS.findall(v)) for k, v in tables.get("FileLocations", {}).items()}
    frames = {k: dict((a, int(b)) for a, b in _FIELDS.findall(v)) for k, v in tables.get("StackFrames", {}).items()}

    def where(frame: int) -> tuple[str, str]:
        chain, seen = [], set()
        while frame in frames and frame not in seen:  # innermost first
            seen.add(frame)
            loc = locs.get(frames[frame].get("file_location_id", 0), {})
            path = files.get(loc.get("file_name_id", 0), "?")
            fn = funcs.get(loc.get("function_name_id", 0), "?")
            if "gadget_jax/" in path and not fn.startswith(WRAPPERS):  # the jit wrappers' frames are not stages
                short = path.split("gadget_jax/", 1)[1]
                chain.append((short, fn, loc.get("line", 0)))
            frame = frames[frame].get("parent_frame_id", 0) - 1
        if not chain:
            return "other", "other"
        entry = chain[-1][1]
        names: list[str] = []
        for c in reversed(chain):  # the named functions below the entry, outermost first (its lambdas skipped)
            if c[1] == entry or c[1].startswith(entry + ".<locals>"):
                continue
            f = c[1].split(".<locals>")[0]
            if not names or names[-1] != f:
                names.append(f)
        return " > ".join(names[:STAGE_DEPTH]) or entry, f"{chain[0][0]}:{chain[0][1]}:{chain[0][2]}"

    cache: dict[int, tuple[str, str]] = {}
    out = {}
    for line in body:
        if (m := _META.match(line)):
            fid = int(m.group(2))
            out[m.group(1)] = cache.get(fid) or cache.setdefault(fid, where(fid))
    return out


_MODULE = re.compile(r"^HloModule ([\w.\-]+)", re.M)


def program_sites(texts: list[str]) -> dict:
    """`hlo_sites` of several compiled modules' texts in one lookup: by (module name, instruction name), as the trace's
    kernels name them (`hlo_module`, `hlo_op`), and by instruction name alone where no module is given (the first
    module that has it)."""
    out: dict = {}
    for text in texts:
        m = _MODULE.search(text)
        for op, where in hlo_sites(text).items():
            out[(m.group(1) if m else None, op)] = where
            out.setdefault(op, where)
    return out


class Recorder:
    """Replaces functions of a module by wrappers that keep the arguments of each one's first call, so that the
    programs a multi-call entry point ran (`sampling.device_batch.device_plan_batch`'s jitted stages) can be lowered
    again for their sources (`compiled_texts`). A context manager: the functions are restored on exit."""

    def __init__(self, module, names: tuple[str, ...]):
        self.module, self.names, self.calls, self._saved = module, names, {}, {}

    def __enter__(self):
        for n in self.names:
            fn = self._saved[n] = getattr(self.module, n)

            def wrapper(*a, _n=n, _fn=fn, **k):
                self.calls.setdefault(_n, (a, k))
                return _fn(*a, **k)

            setattr(self.module, n, wrapper)
        return self

    def __exit__(self, *exc):
        for n, fn in self._saved.items():
            setattr(self.module, n, fn)

    def compiled_texts(self) -> list[str]:
        """The compiled text of each recorded function's program, for the arguments of its first call."""
        return [self._saved[n].lower(*a, **k).compile().as_text() for n, (a, k) in self.calls.items()]


def _busy_us(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of (start, end) intervals."""
    total, end = 0.0, -np.inf
    for a, b in sorted(intervals):
        if a > end:
            total, end = total + (b - a), b
        elif b > end:
            total, end = total + (b - end), b
    return total


def summarise_trace(events: list[dict], calls: int, wall_s: float,
                    sites: dict[str, tuple[str, str]] | None = None) -> dict:
    """Per-call figures of a Perfetto trace's complete events ('X'): those of the device processes (names with
    'GPU' or 'device'), or where there are none (a CPU), XLA's thunks (the events that name an HLO op). With
    `sites` (`hlo_sites`), also the kernels and their time by stage and by innermost source line."""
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
    # the host's side of each call: jit's dispatch (argument checks, the buffers' handover, the launch)
    dispatch = sum(float(e["dur"]) for e in xs if e["pid"] not in dev_pids and e["name"].startswith("PjitFunction"))
    gemm = sum(r["total_us"] for r in by.values() if any(m in r["name"].lower() for m in GEMM_MARKERS))
    gemm_n = sum(r["count"] for r in by.values() if any(m in r["name"].lower() for m in GEMM_MARKERS))
    busy = _busy_us([(float(e["ts"]), float(e["ts"]) + float(e["dur"])) for e in kern])
    top = sorted(by.values(), key=lambda r: -r["total_us"])[:TOP_KERNELS]
    per = max(calls, 1)
    grouped = {}
    if sites is not None:
        for key, pos in (("by_stage", 0), ("by_site", 1)):
            g: dict[str, list[float]] = {}
            for e in kern:
                args = e.get("args") or {}
                op = args.get("hlo_op") or e["name"]
                w = sites.get((args.get("hlo_module"), op)) or sites.get(op) or ("unmapped", "unmapped")
                w = w[pos]
                g.setdefault(w, [0, 0.0])
                g[w][0] += 1
                g[w][1] += float(e["dur"])
            rows = sorted(g.items(), key=lambda kv: -kv[1][0])[:TOP_KERNELS]
            grouped[key] = [{"where": w, "kernels_per_call": c / per, "ms_per_call": t / 1e3 / per} for w, (c, t) in rows]
    return {**grouped, "source": source, "calls": calls, "wall_ms_per_call": 1e3 * wall_s / per,
            "kernels_per_call": len(kern) / per, "busy_ms_per_call": busy / 1e3 / per,
            "dispatch_ms_per_call": dispatch / 1e3 / per,
            "kernel_ms_per_call": sum(float(e["dur"]) for e in kern) / 1e3 / per,
            "gemm_kernels_per_call": gemm_n / per, "gemm_ms_per_call": gemm / 1e3 / per,
            "distinct_kernels": len(by),
            "top": [dict(r, ms_per_call=r["total_us"] / 1e3 / per) for r in top]}


def trace_file(log_dir: str) -> str:
    """The newest Perfetto export under `log_dir` (`jax.profiler.trace`'s run folders)."""
    found = sorted(glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir}: the profiler wrote no trace")
    return found[-1]


def read_trace(log_dir: str) -> list[dict]:
    """The complete and metadata events of `trace_file(log_dir)`."""
    with gzip.open(trace_file(log_dir), "rt") as f:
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


def accelerator_shape(cfg):
    """The per-backend choices of the device call set as an accelerator makes them, for this process (a CPU then
    runs the accelerator's program: the same ops and loops, not its speed): the dense obstacle pass
    (`check.device.CHUNKED_PASS`), the CBF's selects (`sampling.cbf.BRANCHES`), 16 states a step in the voxel
    passes (`check.voxels.voxel_state_batch`) and every sample in one CBF gradient (`cbf_batch_size`). Returns the
    sampler setting."""
    import dataclasses

    from gadget_jax.check import device, voxels
    from gadget_jax.sampling import cbf

    device.CHUNKED_PASS = False
    cbf.BRANCHES = "select"
    voxels.voxel_state_batch = lambda: 16
    return dataclasses.replace(cfg, cbf_batch_size=cfg.cbf_batch_size or cfg.num_samples)


def _batch_call(robot, model, cfg, guide, families, queries: int):
    """`device_plan_batch` and its arguments (repair on, its default, as `plan_batch` calls it) for `queries`
    validation queries, the families in turn, their Scenes in the standard slots."""
    import jax.numpy as jnp

    from gadget_jax.sampling.device_batch import device_plan_batch

    probs = in_turn([_problems([f], 50, "val") for f in families], queries)
    sc, qs, qg, keys = batch_inputs(robot, model, probs)
    return device_plan_batch, (model.params, robot, sc, qs, qg, keys, guide, cfg, jnp.float32(0.01))


def _plan_call(robot, model, cfg, guide, index: int, problem, rows: list):
    """`gj.plan` of one validation problem (recovery on, the problem's key index) and its arguments; each call's stage
    timings, source and status go to `rows`."""
    import jax

    import gadget_jax as gj

    def call(*_):
        res = gj.plan(robot, problem.scene, problem.q_start, problem.q_goal, model=model, cfg=cfg, guide=guide,
                      key=jax.random.key(index), allowed_contacts=problem.allowed_contacts)
        rows.append({"status": res.status.name, "source": res.source, **res.timings})
        return res.path

    return call, ()


def _plan_summary(rows: list[dict]) -> dict:
    """The traced `plan` calls' stage medians, ms, with the stages' names as `GadgetPlan.timings` has them, and
    the loop chunks their device call ran with."""
    keys = [k for k in (rows[0] if rows else {}) if k.endswith("_s")]
    return {"plan_stage_median_ms": {k: 1e3 * float(np.median([r[k] for r in rows])) for k in keys},
            "plan_sources": sorted({str(r["source"]) for r in rows}), "plan_calls": len(rows),
            "single_chunks_in_effect": single_chunks_in_effect()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_query_args(ap, num_problems=1, repeats=3)
    ap.add_argument("--batch-queries", type=int, default=0,
                    help="profile `device_plan_batch` over this many validation queries (the families in turn) "
                         "instead of single calls")
    ap.add_argument("--plan", action="store_true",
                    help="profile `gj.plan` end to end (recovery on, its single-query chunks) on the validation "
                         "problems instead of `device_plan` alone: the device's busy time against plan's wall, and "
                         "plan's stage medians")
    ap.add_argument("--accelerator-shape", action="store_true",
                    help="on a CPU, trace the program an accelerator runs (`accelerator_shape`): its kernel counts "
                         "and loops, not its timings")
    ap.add_argument("--keep-trace", action="store_true", help="copy the raw trace beside the summary")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    enable_compile_cache()
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_plan import device_plan

    forms = apply_query_args(args)
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, args.settings)
    if args.accelerator_shape:
        cfg = accelerator_shape(cfg)
    res = jnp.float32(0.01)
    stage_rows: list[dict] = []
    if args.batch_queries:
        jobs = [_batch_call(robot, model, cfg, guide, args.families, args.batch_queries)]
    elif args.plan:
        jobs = [_plan_call(robot, model, cfg, guide, i, p, stage_rows) for _, i, p in
                _problems(args.families, args.num_problems, "val")]
    else:
        jobs = []
        for _, i, p in _problems(args.families, args.num_problems, "val"):
            sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
            jobs.append((device_plan, (model.params, robot, sc, jnp.asarray(p.q_start, jnp.float32),
                                       jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i), guide, cfg, res)))
    calls = [lambda j=j: j[0](*j[1]) for j in jobs]
    log_dir = tempfile.mkdtemp(prefix="device_profile_")
    from gadget_jax.sampling import device_batch

    # the batched call is several jitted programs with host steps between them: the first call of each is recorded
    # (during the warm-up) and lowered again for the kernels' sources
    with Recorder(device_batch, BATCH_PROGRAMS if args.batch_queries else ()) as rec:
        events, n, wall = profile_calls(calls, args.repeats, log_dir)
    traced = stage_rows[len(jobs):]  # the traced calls' plans (after each one's warm call)
    fn, a0 = jobs[0]  # the compiled module of the calls (one layout: one program), for the kernels' sources
    if args.batch_queries:
        sites = program_sites(rec.compiled_texts())
    else:
        sites = program_sites([fn.lower(*a0).compile().as_text()]) if hasattr(fn, "lower") else None
    dev = device_kind()
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = {"command": "python -m experiments.bench.device_profile " + " ".join(argv or os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "settings": args.settings,
               **forms, "batch_queries": args.batch_queries,
               "accelerator_shape": args.accelerator_shape, "plan": args.plan,
               **(_plan_summary(traced) if args.plan else {}),
               "xla_flags": os.environ.get("XLA_FLAGS", ""),
               "problems": args.batch_queries or len(calls), **summarise_trace(events, n, wall, sites)}
    if args.keep_trace:
        shutil.copy(trace_file(log_dir), out.with_suffix(".trace.json.gz"))
    atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k not in ("top", "by_site")}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
