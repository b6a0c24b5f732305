"""Where the time of `plan`'s device call goes: each piece of `sampling.device_plan.device_plan` jitted and timed
alone on the same queries (median over queries of the median of `--repeats` calls, after a warm call).

    python -m experiments.bench.device_stages --num-problems 4 --out results/bench/device_stages_<device>.json

Pieces: ``denoise`` (the reverse process with the CBF, as set by the preset, dense and pruned CBF pass),
``check`` (every sample's states at 0.01 rad, `_check_samples_device`, and ``check_packed``, the packed
buffer `device_plan` uses), ``certify`` (`certify_device` of one
path), ``shortcut`` (`shortcut_device`), ``device_plan`` (all of it, one call), for the first problems of
each family's test set. Two layouts of the obstacle pass beside them: ``*_chunked`` (the CPU's chunked pass,
`check.device.CHUNKED_PASS` on, traced afresh) and ``check_packed_own_capacity`` (the scene padded to its own
power-of-two counts instead of `STANDARD_CAPACITY`), to say what the standard layout costs on this device.
With ``--chunk Q``, also the batched call's pieces on one chunk of Q queries (`measure_chunk`): where a batch's
time goes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import time

import numpy as np

from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import enable_compile_cache, run_main
from experiments.machine import device_kind
from gadget_jax.scene.files import atomic_write_text


def _time(fn, repeats: int) -> float:
    import jax

    jax.block_until_ready(fn())
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def _measure(fam, i, p, robot, model, cfg, guide, dense, pruned, repeats):
    """One problem's row of timings and verdict counts."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.check.certify import certify_device
    from gadget_jax.check.samples import _check_samples_device, check_samples_packed
    from gadget_jax.sampling.device_plan import device_plan
    from gadget_jax.sampling.reverse import denoise
    from gadget_jax.sampling.smooth import no_contacts, shortcut_device

    res = jnp.float32(0.01)
    cert = jax.jit(certify_device)
    short = jax.jit(shortcut_device)
    sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
    qs, qg, key = jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i)
    paths = denoise(model.params, robot, sc.voxels, qs, qg, key, guide, dense)
    paths = paths.at[:, 0].set(qs).at[:, -1].set(qg)
    out = device_plan(model.params, robot, sc, qs, qg, key, guide, cfg, res)
    best = out.samples.path
    pr_paths = denoise(model.params, robot, sc.voxels, qs, qg, key, guide, pruned).at[:, 0].set(qs).at[:, -1].set(qg)
    verdict = lambda x: int(np.asarray(check_samples_packed(robot, sc.obstacles, sc.allow, x, res,  # noqa: E731
                                                             voxel_check=False).valid).sum())
    row = {"family": fam, "index": i, "valid": int(np.asarray(out.samples.valid).sum()),
           "certified": bool(out.certified), "valid_dense": verdict(paths), "valid_pruned": verdict(pr_paths),
           "max_abs_diff_pruned_rad": float(np.max(np.abs(np.asarray(paths) - np.asarray(pr_paths)))),
           "denoise_dense_s": _time(lambda: denoise(model.params, robot, sc.voxels, qs, qg, key, guide, dense),
                                    repeats),
           "denoise_pruned_s": _time(lambda: denoise(model.params, robot, sc.voxels, qs, qg, key, guide, pruned),
                                     repeats),
           "check_s": _time(lambda: _check_samples_device(robot, sc.obstacles, sc.allow, paths, res, voxel_check=False),
                            repeats),
           "check_packed_s": _time(lambda: check_samples_packed(robot, sc.obstacles, sc.allow, paths, res,
                                                                voxel_check=False), repeats),
           "certify_s": _time(lambda: cert(robot, sc.obstacles, sc.allow, sc.levers, best, res), repeats),
           "shortcut_s": _time(lambda: short(robot, sc.obstacles, no_contacts(sc.allow), best, key, res),
                               repeats),
           "device_plan_s": _time(lambda: device_plan(model.params, robot, sc, qs, qg, key, guide, cfg, res),
                                  repeats)}
    row |= _layouts(robot, model, p, sc, paths, qs, qg, key, guide, cfg, res, repeats)
    return row


def _layouts(robot, model, p, sc, paths, qs, qg, key, guide, cfg, res, repeats) -> dict[str, float]:
    """The packed check and the whole call with the chunked obstacle pass, and the packed check at the scene's own
    power-of-two capacity."""
    import jax

    from gadget_jax.check import device as check_device
    from gadget_jax.check.device import allow_mask
    from gadget_jax.check.samples import check_samples_packed
    from gadget_jax.sampling.device_plan import plan_scene_on_device
    from gadget_jax.scene.arrays import scene_arrays
    from gadget_jax.scene.primitives import OBSTACLE_TYPES

    def own_capacity(scene):
        counts = [sum(1 for o in scene.obstacles if o.type == k) for k in OBSTACLE_TYPES]
        return tuple(0 if c == 0 else 1 << max(2, (c - 1).bit_length()) for c in counts)

    arrays = scene_arrays(p.scene, own_capacity(p.scene))
    allow = allow_mask(robot, p.scene, arrays, p.allowed_contacts)
    arrays = arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=())
    packed = jax.jit(check_samples_packed, static_argnames=("voxel_check", "per_path"))
    out = {"check_packed_own_capacity_s": _time(lambda: packed(robot, arrays, allow, paths, res, voxel_check=False),
                                                repeats)}
    check_device.CHUNKED_PASS = True
    try:
        packed_c = jax.jit(lambda o, a, x: check_samples_packed(robot, o, a, x, res, voxel_check=False))
        plan_c = jax.jit(lambda s: plan_scene_on_device(model.params, robot, s, qs, qg, key, guide, cfg, res))
        out["check_packed_chunked_s"] = _time(lambda: packed_c(sc.obstacles, sc.allow, paths), repeats)
        out["device_plan_chunked_s"] = _time(lambda: plan_c(sc), repeats)
    finally:
        check_device.CHUNKED_PASS = None
    return out


def measure_chunk(probs, robot, model, cfg, guide, repeats: int) -> dict[str, float]:
    """The pieces of `device_plan_batch`'s work for one chunk of len(probs) queries, each vmapped over the chunk and
    jitted alone, as the batched call runs them (`batch_cbf_config` for the CBF pass): ``chunk_denoise``,
    ``chunk_check`` (the packed check of every sample), ``chunk_shortcut`` and ``chunk_certify`` (of each query's
    sample 0, the chosen one's cost), and ``chunk_device_plan`` (`device_plan_batch` itself, repair off, the chunk
    in one `lax.map` step); median seconds of `repeats` calls after a warm one."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.check.certify import certify_device
    from gadget_jax.check.samples import check_samples_packed
    from gadget_jax.sampling.device_batch import device_plan_batch, stack_scenes
    from gadget_jax.sampling.reverse import batch_cbf_config, denoise
    from gadget_jax.sampling.smooth import no_contacts, shortcut_device

    q = len(probs)
    res = jnp.float32(0.01)
    sc = stack_scenes([gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
                       for *_, p in probs])
    qs = jnp.asarray(np.stack([p.q_start for *_, p in probs]), jnp.float32)
    qg = jnp.asarray(np.stack([p.q_goal for *_, p in probs]), jnp.float32)
    keys = jax.random.split(jax.random.key(0), q)
    bcfg = batch_cbf_config(cfg, q)
    den = jax.jit(jax.vmap(lambda s, a, b, k: denoise(model.params, robot, s.voxels, a, b, k, guide, bcfg)))
    paths = den(sc, qs, qg, keys)
    paths = paths.at[:, :, 0].set(qs[:, None]).at[:, :, -1].set(qg[:, None])
    chk = jax.jit(jax.vmap(lambda s, x: check_samples_packed(robot, s.obstacles, s.allow, x, res, voxel_check=False)))
    short = jax.jit(jax.vmap(lambda s, x, k: shortcut_device(robot, s.obstacles, no_contacts(s.allow), x, k, res)))
    cert = jax.jit(jax.vmap(lambda s, x: certify_device(robot, s.obstacles, s.allow, s.levers, x, res)))
    best = paths[:, 0]
    return {"chunk_queries": q,
            "chunk_denoise_s": _time(lambda: den(sc, qs, qg, keys), repeats),
            "chunk_check_s": _time(lambda: chk(sc, paths), repeats),
            "chunk_shortcut_s": _time(lambda: short(sc, best, keys), repeats),
            "chunk_certify_s": _time(lambda: cert(sc, best), repeats),
            "chunk_device_plan_s": _time(lambda: device_plan_batch(model.params, robot, sc, qs, qg, keys, guide, cfg,
                                                                   res, repair=False, chunk=q), repeats)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-problems", type=int, default=4, help="per family")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--valsets", action="store_true",
                    help="the validation sets (data/valsets/panda_<family>.json) instead of the test sets: for choices")
    ap.add_argument("--settings", default=PRESET)
    ap.add_argument("--chunk", type=int, default=0,
                    help="also time the batched call's pieces on one chunk of this many queries (the first problem of "
                         "each family in turn; `device_plan_batch` runs 16 at a time): where a batch's time goes")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    enable_compile_cache()

    import gadget_jax as gj

    dev = device_kind()
    robot = gj.load_robot("panda")
    model = gj.load_model()
    cfg, guide, _ = _settings(model, args.settings)
    pruned = dataclasses.replace(cfg, cbf_prune=True)
    dense = dataclasses.replace(cfg, cbf_prune=False)
    rows = []
    probs = _problems(args.families, args.num_problems, "val" if args.valsets else "test")
    for fam, i, p in probs:
        row = _measure(fam, i, p, robot, model, cfg, guide, dense, pruned, args.repeats)
        rows.append(row)
        print(json.dumps(row), flush=True)
    chunk = None
    if args.chunk:
        chunk = measure_chunk([probs[k % len(probs)] for k in range(args.chunk)], robot, model, cfg, guide, args.repeats)
        print(json.dumps(chunk), flush=True)
    keys = [k for k in rows[0] if k.endswith("_s")]
    agree = {"valid_dense": sum(r["valid_dense"] for r in rows), "valid_pruned": sum(r["valid_pruned"] for r in rows),
             "max_abs_diff_pruned_rad": max(r["max_abs_diff_pruned_rad"] for r in rows)}
    summary = {"command": "python -m experiments.bench.device_stages " + " ".join(argv or os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "settings": args.settings, "n": len(rows),
               "problems": "valsets" if args.valsets else "testsets", "pruned_vs_dense": agree,
               "median_s": {k: float(np.median([r[k] for r in rows])) for k in keys}, "chunk": chunk, "rows": rows}
    out = pathlib.Path(args.out or f"results/bench/device_stages_{dev.replace(' ', '_').lower()}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps({**summary["median_s"], **agree}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
