"""`plan` end to end (recovery on) on the eight families' test sets, beside RRTConnect in the same run.

    python -m experiments.bench.plan                                   # 100 problems a family, fast10 preset
    python -m experiments.bench.plan --num-problems 20 --batch-sizes 1 16 --out /tmp/bench_plan.json

For each of the first `--num-problems` problems of every family's test set (`data/testsets/panda_<family>.json.gz`;
`--split val`: its validation set, to choose settings on)
one `plan` call (`--device` auto: one device call on an accelerator, the host stages on a CPU), after
`gj.warmup` (so no query's time budget pays compilation). Per query: the status, the stage that served it (``source``), the wall time, the stage timings,
the certified clearance; the returned paths go to ``<out>.paths.jsonl``. Then RRTConnect (`plan_ompl` with the compiled checker, path
simplification, `--rrt-time` s, one core per problem, the problems spread over the cores) with, beside it,
`experiments.audit`'s re-check of every returned path at `AUDIT_RESOLUTION` (MuJoCo C, 10x the planning
resolution), and the batched
device call (`device_plan_batch` with its device repair, which runs only for the queries that need it; no host stages)
at each of `--batch-sizes`: verified plans a second, i.e. certified paths over the median wall time of
`BATCH_REPEATS` calls; and
`gj.plan_batch` end to end (recovery on: its layout groups' batched calls, then the host stages of the queries
they leave) at each of `--plan-batch-sizes`, over the problems of every family in turn: its successes over the
median wall time of `BATCH_REPEATS` calls (since 7eaf67a; one call before), after one call of the same size with a
0.05 s budget (which compiles the same device calls).

Records go to ``<out>.jsonl`` as they are made (a killed run resumes where it stopped); the summary JSON to
``--out`` (default ``results/bench/plan_<device>.json``): p50 / p95 / p99, SR, the share each stage served,
per-stage medians, RRTConnect's p50 / p95 and the ratio of the medians, the machine and the device.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import functools
import gzip
import json
import os
import pathlib
import time

import numpy as np

from experiments.cli import enable_compile_cache, run_main
from experiments.machine import cpu_model, device_kind
from gadget_jax.scene.files import atomic_write_text

FAMILIES = ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf")
BATCH_REPEATS = 3  # timed calls of a batched setting, after the first (compiling) one; wall_s is their median
AUDIT_RESOLUTION = 0.001  # rad: the re-check of every returned path, 10x the planning resolution
# the sampler presets, each chosen on the validation sets: on an accelerator the CBF's field form with 6 iterations
# (docs/results.md, "The CBF's field form": H200, 2026-12-24, p50 59.5 against 60.8 ms and p95 90 against 779 ms of
# fast10_sub2, SR 100 % both, 96 validation queries), on a CPU the 8-sample preset ("A CPU preset")
PRESET = "experiments/presets/fast10_sub2_field_i6.json"
CPU_PRESET = "experiments/presets/cpu_s8_i1.json"
VOXEL_FAMILIES = ("spheres", "bin", "shelf")  # no allowed contacts: plannable from voxels, which carry no names


def _pct(xs, q):
    return float(np.percentile(np.asarray(xs, float), q)) if len(xs) else float("nan")


SPLITS = {"test": "data/testsets/panda_{}.json.gz", "val": "data/valsets/panda_{}.json"}


def _problems(families, n, split: str = "test"):
    import gadget_jax as gj

    out = []
    for fam in families:
        probs = gj.load_problems(SPLITS[split].format(fam))[:n]
        out += [(fam, i, p) for i, p in enumerate(probs)]
    return out


def _settings(model, preset: str):
    from experiments.evaluation.methods import gadget_guide, gadget_sampler
    from experiments.evaluation.settings import EvalSettings, apply_settings_file

    s = apply_settings_file(EvalSettings(), pathlib.Path(preset)) if preset else EvalSettings()
    return gadget_sampler(model.cfg, s), gadget_guide(s), s


def _read_records(path: pathlib.Path) -> dict[str, dict]:
    if not path.exists():
        return {}
    recs = {}
    for line in path.read_text().splitlines():
        if line.strip():
            r = json.loads(line)
            recs[f"{r['family']}:{r['index']}"] = r
    return recs


def compile_counts() -> dict[str, int]:
    """Programs compiled so far by the jitted functions a query runs (their cache sizes)."""
    from gadget_jax.check import certify, device, samples
    from gadget_jax.sampling import device_plan, reverse

    fns = {"device_plan": device_plan.device_plan, "denoise": reverse.denoise,
           "check_states": device._check_states_jit, "check_paths": device._check_paths_jit,
           "certify_vectors": certify._vectors_jit, "check_samples_device": samples._check_samples_device}
    return {k: int(f._cache_size()) for k, f in fns.items()}


def run_plans(robot, model, cfg, guide, problems, records_path: pathlib.Path, device, voxel_input: bool | str = False
              ) -> tuple[list[dict], int]:
    """One `plan` per problem (resumable: problems already in `records_path` are skipped), on the problem's `Scene`
    or, with `voxel_input`, on its `scene_voxels` only (as perception output would be; with ``"all"``, on every
    surface voxel, padded to `perception.sensed.capacity`, the encoder given its `scene_voxels`; the voxelisation is timed
    in ``wall_s``). Returns the records of every problem and how many this call planned."""
    import jax

    import gadget_jax as gj
    from gadget_jax.perception.voxels import scene_voxels

    done = _read_records(records_path)
    planned = 0
    with records_path.open("a") as f:
        for k, (fam, i, p) in enumerate(problems):
            if f"{fam}:{i}" in done:
                continue
            t = time.perf_counter()
            enc = scene_voxels(p.scene, n_max=model.cfg.encoder.num_points) if voxel_input else None
            obstacles = (enc if voxel_input is True else surface_voxels(p.scene)) if voxel_input else p.scene
            res = gj.plan(robot, obstacles, p.q_start, p.q_goal, model=model, cfg=cfg, guide=guide,
                          key=jax.random.key(i), allowed_contacts=p.allowed_contacts, device=device,
                          voxels=enc if voxel_input == "all" else None)
            wall = time.perf_counter() - t
            rec = {"family": fam, "index": i, "status": res.status.value, "success": res.success,
                   "source": res.source, "wall_s": wall, "timings": res.timings,
                   "certified_clearance": res.certified_clearance, "path_length": res.path_length}
            if not res.success or res.source != "diffusion":  # what the stages did: why a query failed or went to the host
                rec["message"] = res.message
            if res.success:
                with paths_path(records_path).open("a") as fp:
                    fp.write(json.dumps({"family": fam, "index": i, "path": np.round(res.path, 7).tolist()}) + "\n")
            f.write(json.dumps(rec) + "\n")
            f.flush()
            done[f"{fam}:{i}"] = rec
            planned += 1
            if (k + 1) % 20 == 0:
                print(f"plan {k + 1}/{len(problems)}: {fam} {i} {res.status.value} {wall * 1000:.0f} ms", flush=True)
    return [done[f"{fam}:{i}"] for fam, i, _ in problems], planned


def surface_voxels(scene):
    """Every surface voxel of a scene on the 3 cm grid, padded to `perception.sensed.capacity` (a few sizes, so a
    few compilations), as a perception system that keeps all it sees would give them."""
    from gadget_jax.perception.sensed import capacity
    from gadget_jax.perception.voxels import DEFAULT_GRID, analytic_occupancy, occupancy_to_voxel_set, surface_mask

    surf = surface_mask(analytic_occupancy(scene, DEFAULT_GRID))
    return occupancy_to_voxel_set(surf, DEFAULT_GRID, n_max=capacity(int(surf.sum())))


def paths_path(records_path: pathlib.Path) -> pathlib.Path:
    return records_path.with_name(records_path.stem + ".paths.jsonl")


def read_paths(records_path: pathlib.Path) -> dict[str, np.ndarray]:
    """The returned paths of the records ("family:index" -> (K, dof) rad)."""
    p = paths_path(records_path)
    gz = p.with_name(p.name + ".gz")  # as committed
    if not p.exists() and not gz.exists():
        return {}
    text = p.read_text() if p.exists() else gzip.decompress(gz.read_bytes()).decode()
    out = {}
    for line in text.splitlines():
        if line.strip():
            r = json.loads(line)
            out[f"{r['family']}:{r['index']}"] = np.asarray(r["path"], np.float64)
    return out


@functools.cache
def _panda():
    """The Panda, loaded once per worker process (not once per job)."""
    import gadget_jax as gj

    return gj.load_robot("panda")


def _host_job(args):
    """RRTConnect on one problem (one core; None when `time_limit` is None) and `experiments.audit`'s MuJoCo C
    re-check of the path plan returned for it (None when it returned none) at `AUDIT_RESOLUTION`."""
    fam, i, p, time_limit, path = args
    from experiments.audit import audit_path
    from gadget_jax.check.host import HostChecker
    from gadget_jax.planning.ompl import plan_ompl

    robot = _panda()
    out = {"family": fam, "index": i}
    if path is not None:
        out["audit"] = audit_path(robot, p, path, resolution=AUDIT_RESOLUTION) or "ok"
    if time_limit is not None:
        hc = HostChecker(robot, p.scene, p.allowed_contacts)
        t = time.perf_counter()
        r = plan_ompl(robot, p.scene, p.q_start, p.q_goal, "rrtconnect", time_limit=time_limit, simplify=True,
                      seed=i, checker=hc)
        out |= {"success": bool(r.success), "wall_s": time.perf_counter() - t, "solve_s": float(r.solve_time)}
    return out


def run_host_jobs(problems, paths: dict[str, np.ndarray], time_limit: float | None, workers: int) -> list[dict]:
    """RRTConnect and the audit of every problem, one core each, `workers` at a time."""
    jobs = [(fam, i, p, time_limit, paths.get(f"{fam}:{i}")) for fam, i, p in problems]
    import multiprocessing

    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as ex:
        return list(ex.map(_host_job, jobs, chunksize=4))


def timed_calls(fn, repeats: int = BATCH_REPEATS) -> tuple[float, list[float], object]:
    """A compiling call of `fn`, then `repeats` timed ones, each brought to the host (on the H200 the first timed
    batch of a process ran up to 2x slower than the next). Returns (the first call's s, the timed calls' s, the
    last output)."""
    import jax

    t = time.perf_counter()
    out = jax.device_get(fn())
    first, walls = time.perf_counter() - t, []
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.device_get(fn())
        walls.append(time.perf_counter() - t)
    return first, walls, out


def served_shares(sources) -> dict[str, float]:
    """The share of the queries each stage served, from their ``source`` (None: not served)."""
    sources = [s or "none" for s in sources]
    return {k: sources.count(k) / len(sources) for k in sorted(set(sources))}


def run_batches(robot, model, cfg, guide, problems, sizes, compact: bool = False) -> dict[str, dict]:
    """Verified plans a second of `device_plan_batch` at each batch size (warm call first, then a timed one), over
    the problems whose Scenes `STANDARD_CAPACITY` holds, or with `compact` those the first compact layout holds, in
    that layout (`scene.arrays.COMPACT_CAPACITIES`)."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_batch import device_plan_batch, shard_queries, stack_scenes
    from gadget_jax.scene.arrays import COMPACT_CAPACITIES, STANDARD_CAPACITY, default_capacity, device_capacity

    if compact:
        fit = [(f, i, p) for f, i, p in problems if device_capacity(p.scene) == COMPACT_CAPACITIES[0]]
    else:
        fit = [(f, i, p) for f, i, p in problems if default_capacity(p.scene) == STANDARD_CAPACITY]
    out = {}
    for q in sizes:
        pick = [fit[k % len(fit)] for k in range(q)]
        scenes = [gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts, compact=compact)
                  for _, _, p in pick]
        n_dev = len(jax.devices())
        pad = (-q) % n_dev
        scenes += scenes[-1:] * pad
        batch = (stack_scenes(scenes), jnp.asarray(np.stack([p.q_start for *_, p in pick] + [pick[-1][2].q_start] * pad),
                                                   jnp.float32),
                 jnp.asarray(np.stack([p.q_goal for *_, p in pick] + [pick[-1][2].q_goal] * pad), jnp.float32),
                 jax.random.split(jax.random.key(q), q + pad))
        batch, (params, rob, g, res) = shard_queries(batch, None, (model.params, robot, guide, jnp.float32(0.01)))
        try:
            compile_s, walls, dp = timed_calls(functools.partial(device_plan_batch, params, rob, *batch, g, cfg, res))
            wall = float(np.median(walls))
        except jax.errors.JaxRuntimeError as e:  # e.g. out of device memory: recorded, the other sizes still run
            out[str(q)] = {"queries": q, "error": str(e).splitlines()[0][:300]}
            print(f"batch Q={q}: {out[str(q)]['error']}", flush=True)
            continue
        cert = int(np.asarray(dp.certified)[:q].sum())
        out[str(q)] = {"queries": q, "repair": True, "certified": cert, "wall_s": wall, "walls_s": walls, "first_call_s": compile_s,
                       "verified_plans_per_s": cert / wall, "queries_per_s": q / wall}
        print(f"batch Q={q} (B = {cfg.num_samples}): {cert}/{q} certified in {wall:.3f} s: {cert / wall:.1f} verified plans/s", flush=True)
    return out


SLOWEST = 3  # `batch_walls`' slowest queries


def batch_walls(res) -> dict:
    """Where a `plan_batch` call's wall went, from its plans' stage timings: the device calls' wall (the largest
    ``sample_s``: each query's is the sum of its group's calls), the longest host stages of one query (repair,
    fallback and shortcut), and the `SLOWEST` queries by ``total_s`` with their source and stages."""
    host = ("repair_s", "fallback_s", "shortcut_s")
    rows = [{"index": i, "source": r.source, "status": r.status.name,
             **{k: float(r.timings.get(k, 0.0)) for k in ("total_s", "sample_s", *host)}} for i, r in enumerate(res)]
    slow = sorted(rows, key=lambda r: -r["total_s"])[:SLOWEST]
    return {"device_calls_s": max((r["sample_s"] for r in rows), default=0.0),
            "host_stages_max_s": max((sum(r[k] for k in host) for r in rows), default=0.0), "slowest": slow}


def run_plan_batches(robot, model, cfg, guide, problems, sizes, firsts=(0,), repeats: int = BATCH_REPEATS) -> dict[str, dict]:
    """`gj.plan_batch` end to end at each size and first call's samples a query (module docstring; keys ``<Q>``, or
    ``<Q>f<first>`` for a first call of fewer samples), after a warm call: successes a second and the stages that served
    the queries, of the call of median wall among `repeats` (every wall in ``walls_s``)."""
    import gadget_jax as gj

    out = {}
    for q, first in ((q, f) for f in firsts for q in sizes):
        pick = [problems[k % len(problems)][2] for k in range(q)]

        def call(budget: float, pick=pick, first=first):
            return gj.plan_batch(robot, [p.scene for p in pick], [p.q_start for p in pick], [p.q_goal for p in pick],
                                 model=model, cfg=cfg, guide=guide, allowed_contacts=[p.allowed_contacts for p in pick],
                                 time_budget=budget, first_samples=first)

        t = time.perf_counter()
        call(0.05)
        warm_s = time.perf_counter() - t
        walls, runs = [], []
        for _ in range(repeats):  # the median of several, as the batched call's rows (a first timed call can lag)
            t = time.perf_counter()
            runs.append(call(20.0))
            walls.append(time.perf_counter() - t)
        k = int(np.argsort(walls)[len(walls) // 2])
        res, wall = runs[k], walls[k]
        ok = sum(r.success for r in res)
        key = str(q) if not first else f"{q}f{first}"
        out[key] = {"queries": q, "first_samples": first, "successes": ok, "wall_s": wall, "walls_s": walls,
                    "first_call_s": warm_s, "plans_per_s": ok / wall, "served_by": served_shares(r.source for r in res),
                    **batch_walls(res)}
        print(f"plan_batch Q={q}{f' (first call {first} samples)' if first else ''}: {ok}/{q} in {wall:.3f} s"
              f": {ok / wall:.1f} plans/s, served {out[key]['served_by']}", flush=True)
    return out


def summarise(records: list[dict], rrt: list[dict] | None, audits: list[dict] | None = None) -> dict:
    ok = [r for r in records if r["success"]]
    walls = [r["wall_s"] for r in records]
    stages = sorted({k for r in records for k in r["timings"]})
    per_family = {}
    for fam in sorted({r["family"] for r in records}):
        rs = [r for r in records if r["family"] == fam]
        per_family[fam] = {"n": len(rs), "sr": sum(r["success"] for r in rs) / len(rs),
                           "p50_s": _pct([r["wall_s"] for r in rs], 50), "p95_s": _pct([r["wall_s"] for r in rs], 95),
                           "diffusion_share": sum(r["source"] in ("diffusion", "inpainted") for r in rs) / len(rs)}
    out = {"n": len(records), "sr": len(ok) / max(len(records), 1),
           "p50_s": _pct(walls, 50), "p95_s": _pct(walls, 95), "p99_s": _pct(walls, 99),
           "served_by": served_shares(r["source"] for r in records),
           "stage_median_s": {k: _pct([r["timings"][k] for r in records if r["timings"].get(k, 0) > 0], 50)
                              for k in stages},
           "audit": None if audits is None else {
               "by": "experiments.audit.audit_path (MuJoCo C mj_collision, ends and limits)",
               "resolution": AUDIT_RESOLUTION, "checked": sum("audit" in a for a in audits),
               "false_claims": [f"{a['family']}:{a['index']}: {a['audit']}" for a in audits if a.get("audit", "ok") != "ok"]},
           "min_certified_clearance_m": min((r["certified_clearance"] for r in ok), default=float("nan")),
           "per_family": per_family}
    if rrt:
        rw = [r["wall_s"] for r in rrt]
        out["rrtconnect"] = {"n": len(rrt), "sr": sum(r["success"] for r in rrt) / len(rrt),
                             "p50_wall_s": _pct(rw, 50), "p95_wall_s": _pct(rw, 95),
                             "p50_solve_s": _pct([r["solve_s"] for r in rrt if r["success"]], 50),
                             "median_ratio_rrt_over_plan": _pct(rw, 50) / out["p50_s"]}
    return out



def single_chunks_in_effect() -> dict:
    """The loop chunks `plan`'s single-query device call runs with in this process (`single_query_chunks`)."""
    import dataclasses

    from gadget_jax.sampling.device_plan import single_query_chunks

    return dataclasses.asdict(single_query_chunks())

def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-problems", type=int, default=100, help="per family (the first of its test set)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--split", choices=tuple(SPLITS), default="test",
                    help="the test sets (report) or the validation sets (choose settings): %(default)s")
    ap.add_argument("--settings", default=None,
                    help=f"eval preset of the sampler (default: {PRESET} on an accelerator, {CPU_PRESET} on a CPU)")
    ap.add_argument("--checkpoint", default=None, help="default: gj.DEFAULT_CHECKPOINT")
    ap.add_argument("--device", choices=("auto", "on", "off"), default="auto",
                    help="plan's device call: auto = on an accelerator")
    ap.add_argument("--rrt-time", type=float, default=10.0)
    ap.add_argument("--rrt-workers", type=int, default=max(1, (os.cpu_count() or 2) - 2))
    ap.add_argument("--no-rrt", action="store_true")
    ap.add_argument("--batch-sizes", type=int, nargs="*", default=None,
                    help="device_plan_batch sizes (default: 1 16 64 256 1024 on an accelerator, none on a CPU)")
    ap.add_argument("--plan-batch-sizes", type=int, nargs="*", default=None,
                    help="gj.plan_batch sizes, end to end (default: 16 64 256 on an accelerator, none on a CPU)")
    ap.add_argument("--plan-batch-first-samples", type=int, nargs="+", default=[0],
                    help="plan_batch's first call's samples a query, each in turn (0: one call; A/B on --split val)")
    ap.add_argument("--batch-samples", type=int, nargs="*", default=[],
                    help="samples a query in the batched call, each in turn (default: the preset's only)")
    ap.add_argument("--input", choices=("scene", "voxels", "voxels_all"), default="scene",
                    help="plan on each problem's Scene, or on its surface voxels only (as from perception: checks, "
                         "recovery and certificate against the voxel cubes): 'voxels' the encoder's 1,024 of them, "
                         "'voxels_all' every one (the encoder still its 1,024); voxels take the families without "
                         f"allowed contacts ({', '.join(VOXEL_FAMILIES)})")
    ap.add_argument("--no-field", action="store_true",
                    help="voxel input: check with the dense pass, no distance field (check.field.USE_FIELD; A/B)")
    ap.add_argument("--compact-slots", action="store_true",
                    help="plan's device call with each Scene in the smallest of scene.arrays.COMPACT_CAPACITIES that "
                         "holds it (A/B of scene.arrays.DEVICE_CAPACITIES); the batched call on the problems the first "
                         "of them holds, in it")
    ap.add_argument("--slot-layouts", choices=("library", "compact", "tight"), default="library",
                    help="the Scene layouts of plan's device call and of plan_batch's groups (scene.arrays."
                         "DEVICE_CAPACITIES and planning.batch.BATCH_CAPACITIES): the library's, COMPACT_CAPACITIES or "
                         "TIGHT_CAPACITIES for both (A/B); the batched device call's rows keep one layout")
    ap.add_argument("--single-chunks", choices=("auto", "standard", "wide"), default="auto",
                    help="the stages' loop chunks of plan's single-query device call "
                         "(sampling.device_plan.SINGLE_QUERY_CHUNKS; auto: the library's by backend, "
                         "single_query_chunks)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.single_chunks != "auto":
        from gadget_jax.sampling import device_plan

        device_plan.SINGLE_QUERY_CHUNKS = {"standard": device_plan.STANDARD_CHUNKS,
                                           "wide": device_plan.WIDE_CHUNKS}[args.single_chunks]
    if args.compact_slots:
        from gadget_jax.scene import arrays

        arrays.DEVICE_CAPACITIES = arrays.COMPACT_CAPACITIES
    if args.slot_layouts != "library":
        from gadget_jax.planning import batch
        from gadget_jax.scene import arrays

        arrays.DEVICE_CAPACITIES = batch.BATCH_CAPACITIES = {
            "compact": arrays.COMPACT_CAPACITIES, "tight": arrays.TIGHT_CAPACITIES}[args.slot_layouts]
    if args.no_field:
        import gadget_jax.check.field

        gadget_jax.check.field.USE_FIELD = False
    if args.input != "scene":
        args.families = [f for f in args.families if f in VOXEL_FAMILIES]
    enable_compile_cache()
    import jax

    import gadget_jax as gj

    dev = device_kind()
    tag = ("" if args.input == "scene" else "_" + args.input) + ("" if args.split == "test" else "_val")
    out = pathlib.Path(args.out or f"results/bench/plan_{dev.replace(' ', '_').lower()}{tag}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    robot = gj.load_robot("panda")
    model = gj.load_model(args.checkpoint or gj.DEFAULT_CHECKPOINT)
    args.settings = args.settings or (PRESET if jax.default_backend() != "cpu" else CPU_PRESET)
    cfg, guide, s = _settings(model, args.settings)
    device = {"auto": None, "on": True, "off": False}[args.device]
    use_device = jax.default_backend() != "cpu" if device is None else device
    warm = gj.warmup(robot, model, cfg=cfg, guide=guide, device=use_device, voxel_input=args.input != "scene")
    problems = _problems(args.families, args.num_problems, args.split)
    compiled_before = compile_counts()
    records, planned = run_plans(robot, model, cfg, guide, problems, out.with_suffix(".jsonl"), device,
                                 {"scene": False, "voxels": True, "voxels_all": "all"}[args.input])
    host = run_host_jobs(problems, read_paths(out.with_suffix(".jsonl")), None if args.no_rrt else args.rrt_time,
                         args.rrt_workers)
    rrt = None if args.no_rrt else host
    sizes = args.batch_sizes if args.batch_sizes is not None else ([1, 16, 64, 256, 1024] if dev != "cpu" else [])
    sizes = sizes if args.input == "scene" else []  # the batched call is measured on Scenes
    summary = {"command": "python -m experiments.bench.plan " + " ".join(argv if argv is not None else os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "devices": [str(d) for d in jax.devices()],
               "cpu": cpu_model(), "cores": os.cpu_count(), "settings": args.settings, "split": args.split, "input": args.input, "field": not args.no_field, "compact_slots": args.compact_slots, "slot_layouts": args.slot_layouts, "single_chunks": args.single_chunks, "single_chunks_in_effect": single_chunks_in_effect(), "device_call": use_device,
               "warmup_s": warm, "plan": summarise(records, rrt, host), "batched": {},
               "compiled_after_warmup": {k: v - compiled_before[k] for k, v in compile_counts().items()},
               "queries_planned_by_this_process": planned}
    atomic_write_text(out, json.dumps(summary, indent=1))  # before the batches, which may run out of time
    if sizes:
        if args.batch_samples:  # each sample count a query in turn (keys "<Q>x<B>": a batch trades samples for queries)
            summary["batched"] = {f"{q}x{b}": dict(r, samples=b) for b in args.batch_samples for q, r in run_batches(
                robot, model, dataclasses.replace(cfg, num_samples=b), guide, problems, sizes, args.compact_slots).items()}
        else:
            summary["batched"] = run_batches(robot, model, cfg, guide, problems, sizes, args.compact_slots)
        atomic_write_text(out, json.dumps(summary, indent=1))
    plan_sizes = args.plan_batch_sizes if args.plan_batch_sizes is not None else ([16, 64, 256] if dev != "cpu" else [])
    if plan_sizes and args.input == "scene":
        summary["plan_batch"] = run_plan_batches(robot, model, cfg, guide, problems, plan_sizes,
                                                 args.plan_batch_first_samples)
        atomic_write_text(out, json.dumps(summary, indent=1))
    p = summary["plan"]
    print(f"{dev}: plan p50 {p['p50_s'] * 1000:.0f} ms, p95 {p['p95_s'] * 1000:.0f} ms, SR {p['sr'] * 100:.1f} %, "
          f"served {p['served_by']}, audit: {len(p['audit']['false_claims'])} false of {p['audit']['checked']}"
          + (f"; RRTConnect p50 {p['rrtconnect']['p50_wall_s'] * 1000:.0f} ms, SR {p['rrtconnect']['sr'] * 100:.1f} %"
             if rrt else "") + f" -> {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
