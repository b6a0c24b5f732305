"""The latency of `plan`'s device call and the rate of the batched one, under one process's compiler settings: the
A/B of how the CBF's term switches are compiled (`sampling.cbf.BRANCHES`) and of XLA's flags (`XLA_FLAGS`, read
when the backend starts), on the validation sets.

    python -m experiments.bench.device_latency --branches select --out results/bench/device_latency/select.json
    XLA_FLAGS=--xla_gpu_enable_command_buffer=... python -m experiments.bench.device_latency --branches cond ...

Single queries: `device_plan` (what `plan` calls) and `denoise` alone on the first `--num-problems` validation
problems of each family, each the median of `--repeats` calls after a warm one; the medians over the problems, and
how many samples were valid (the switches change how a value is computed, not the value: the counts agree up to
float rounding). With `--pieces`, the call's parts each jitted alone. Batches (`--batch-samples`): `device_plan_batch` (repair off, then on) on
`--batch-queries` validation queries for each samples-per-query setting: wall seconds of one call after a warm one,
certified paths, verified plans a second. With `--chunk Q`, the batched call's pieces on one chunk of Q queries
(`bench.device_stages.measure_chunk`). With `--products`, the kinematics' 3x3 products in another form for the
whole process (`use_products`): what full float32 costs, and whether a form without dot ops wins it back. With
`--chunks wide`, each stage's loop over states in fewer, larger iterations (`use_chunks`): whether the call is bound
by its loops' iterations. With `--switches traced`, the CBF's terms switched by their traced values as before
`sampling.cbf.static_switches` (`use_switches`). The JSON is rewritten after every row.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import time

import numpy as np

from experiments.bench.device_stages import _time
from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings, timed_calls
from experiments.cli import enable_compile_cache, run_main
from experiments.machine import device_kind
from gadget_jax.scene.files import atomic_write_text

PRODUCTS = ("highest", "default", "elementwise")
# states (or chords) per loop iteration of the device call's stages under each form (`use_chunks`): "standard" is the
# library's (bounded for the batched call, which vmaps 16 queries), "wide" `sampling.device_plan.WIDE_CHUNKS` (each
# stage of one query in 1-6 iterations)
CHUNKS = ("standard", "wide")


def elementwise_mm(a, b):
    """`robot.arm._mm` (a (3, 3) matrix times a (3,) vector or a (3, 3) matrix) as products and sums of elements: no
    dot op, so exact float32 on every backend, and fused with the ops around it."""
    if b.ndim == 1:
        return a[:, 0] * b[0] + a[:, 1] * b[1] + a[:, 2] * b[2]
    return a[:, 0:1] * b[0:1] + a[:, 1:2] * b[1:2] + a[:, 2:3] * b[2:3]


def use_products(form: str) -> None:
    """The kinematics' products (`robot.arm._mm`, read when a program is traced) for this process:
    - ``highest``: the library's, dots at `Precision.HIGHEST`;
    - ``default``: dots at the backend's default precision, TF32 on NVIDIA GPUs, as before 01cc3d1; the primitive
      distances' too (`check.geometry._HI`). A timing reference only: its distances are 0.1-0.2 mm off near contact
      (tests/test_precision.py);
    - ``elementwise``: `elementwise_mm`; the primitive distances keep their dots at `Precision.HIGHEST`."""
    import jax
    import jax.numpy as jnp

    from gadget_jax.check import geometry
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.robot import arm

    if form not in PRODUCTS:
        raise ConfigurationError(f"products {form!r}; allowed: {', '.join(PRODUCTS)}")
    if form == "default":
        arm._mm = lambda a, b: jnp.matmul(a, b)
        geometry._HI = jax.lax.Precision.DEFAULT
    elif form == "elementwise":
        arm._mm = elementwise_mm
    jax.clear_caches()


SWITCH_FORMS = ("known", "traced")


def use_chunks(form: str) -> dict[str, int]:
    """The loop chunks of the device call's stages for this process (`CHUNKS`; read when a program is traced), set as
    the modules' constants that every call without its own `StageChunks` reads: the sample check's states a slice
    (`check.samples.DEVICE_CHECK_CHUNK`), the certificate's (`check.certify.CERT_CHUNK`) and the shortcut's chords
    (`sampling.smooth.SHORTCUT_CHUNK`). Each changes how many states one loop iteration evaluates, not which states or
    their values. Returns the values in effect."""
    import jax

    from gadget_jax.check import certify, samples
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling import smooth
    from gadget_jax.sampling.device_plan import WIDE_CHUNKS

    if form not in CHUNKS:
        raise ConfigurationError(f"chunks {form!r}; allowed: {', '.join(CHUNKS)}")
    where = {"check": (samples, "DEVICE_CHECK_CHUNK"), "certify": (certify, "CERT_CHUNK"),
             "shortcut": (smooth, "SHORTCUT_CHUNK")}
    if form == "wide":
        for field, (mod, attr) in where.items():
            setattr(mod, attr, getattr(WIDE_CHUNKS, field))
    jax.clear_caches()
    return {f"{mod.__name__.rsplit('.', 1)[1]}.{attr}": getattr(mod, attr) for mod, attr in where.values()}


UNROLL_FORMS = ("loops", "steps", "all")
FRAME_FORMS = ("gather", "runs")
LOCAL_FORMS = ("matmul", "elementwise")
FIELD_READS = ("corners", "block")


def _set_form(flag: str, form: str, allowed: tuple[str, ...], module, attr: str, value) -> None:
    """`module.attr = value` for this process (a form the library reads when it traces) once `form` is one of
    `allowed`, then the compiled programs dropped, so that the next call traces with it."""
    import jax

    from gadget_jax.errors import ConfigurationError

    if form not in allowed:
        raise ConfigurationError(f"{flag} {form!r}; allowed: {', '.join(allowed)}")
    setattr(module, attr, value)
    jax.clear_caches()


def use_local(form: str) -> None:
    """How the check's box and cylinder distances rotate the spheres into the primitives' frames for this process
    (`check.geometry.LOCAL_FORM`): ``matmul`` (the library's) or ``elementwise``."""
    from gadget_jax.check import geometry

    _set_form("local", form, LOCAL_FORMS, geometry, "LOCAL_FORM", form)


def use_fieldread(form: str) -> None:
    """How the CBF's field interpolant reads a point's 8 nodes for this process (`check.field.FIELD_READ`):
    ``corners`` (the library's) or ``block`` (one (2, 2, 2) slice a point)."""
    from gadget_jax.check import field

    _set_form("fieldread", form, FIELD_READS, field, "FIELD_READ", form)


def use_frames(form: str) -> None:
    """How `fk_spheres` gives each sphere its body's frame for this process (`robot.arm.SPHERE_FRAMES`): ``gather``
    (the library's) or ``runs`` (each body's frame broadcast over its run of spheres: no gather, no scatter-add in
    the gradient)."""
    from gadget_jax.robot import arm

    _set_form("frames", form, FRAME_FORMS, arm, "SPHERE_FRAMES", form)


def use_unroll(form: str) -> None:
    """How the reverse process's loops are compiled for this process (`sampling.reverse.UNROLL`): ``loops`` (the
    library's), ``steps`` (the reverse steps unrolled) or ``all`` (the CBF's iterations too)."""
    from gadget_jax.sampling import reverse

    _set_form("unroll", form, UNROLL_FORMS, reverse, "UNROLL", False if form == "loops" else form)


def use_switches(form: str) -> None:
    """How the CBF's terms are switched for this process: ``known`` (the library's: each entry point reads which
    terms the guidance values turn on, `sampling.cbf.static_switches`, and traces only those) or ``traced`` (as before
    that: every term switched by its traced value, `sampling.cbf.branch`: on an accelerator both sides computed)."""
    import jax

    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling import cbf

    if form not in SWITCH_FORMS:
        raise ConfigurationError(f"switches {form!r}; allowed: {', '.join(SWITCH_FORMS)}")
    if form == "traced":
        cbf.static_switches = lambda g: g
    jax.clear_caches()


def single(robot, model, cfg, guide, probs, repeats: int, rows: list, emit, compact: bool = False) -> list[dict]:
    """One row a problem, appended to `rows` (then `emit()`): `device_plan` and `denoise` medians, valid samples and
    the certificate; each scene in `plan`'s slot layout with `compact` (`gj.prepare_scene`)."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_plan import device_plan
    from gadget_jax.sampling.reverse import denoise

    res = jnp.float32(0.01)
    for fam, i, p in probs:
        sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts, compact=compact)
        qs, qg, key = jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i)
        t0 = time.perf_counter()
        out = jax.block_until_ready(device_plan(model.params, robot, sc, qs, qg, key, guide, cfg, res))
        first = time.perf_counter() - t0
        rows.append({"family": fam, "index": i, "first_call_s": first,
                     "valid": int(np.asarray(out.samples.valid).sum()), "certified": bool(out.certified),
                     "repaired": bool(out.repaired),
                     "device_plan_s": _time(lambda a=(sc, qs, qg, key): device_plan(
                         model.params, robot, a[0], a[1], a[2], a[3], guide, cfg, res), repeats),
                     "denoise_s": _time(lambda a=(sc, qs, qg, key): denoise(
                         model.params, robot, a[0].voxels, a[1], a[2], a[3], guide, cfg), repeats)})
        emit()
    return rows


def pieces(robot, model, cfg, guide, probs, repeats: int, rows: list, emit, compact: bool = False) -> None:
    """One row a problem, appended to `rows`: the device call's parts, each jitted alone: the encoder and context
    (``encode_s``), the CBF's field (``field_s``), the reverse process without the CBF (``denoise_nocbf_s``), the packed
    check of the samples (``check_s``), the shortcut (``shortcut_s``) and the certificate (``certify_s``) of sample 0."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.check.certify import certify_device
    from gadget_jax.check.samples import check_samples_packed
    from gadget_jax.model.network import GadgetNet
    from gadget_jax.sampling.reverse import cbf_field_for, denoise
    from gadget_jax.sampling.smooth import no_contacts, shortcut_device

    res = jnp.float32(0.01)
    net = GadgetNet(cfg.model)
    encode = jax.jit(lambda v: net.apply({"params": model.params}, v.points, v.mask, method=GadgetNet.encode))
    field = jax.jit(lambda v: cbf_field_for(v, cfg))
    nocbf = dataclasses.replace(cfg, cbf_last_steps=0)
    check = jax.jit(lambda o, a, x: check_samples_packed(robot, o, a, x, res, voxel_check=False))
    short = jax.jit(lambda o, a, x, k: shortcut_device(robot, o, no_contacts(a), x, k, res))
    cert = jax.jit(lambda o, a, lv, x: certify_device(robot, o, a, lv, x, res))
    for fam, i, p in probs:
        sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts, compact=compact)
        qs, qg, key = jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i)
        x = denoise(model.params, robot, sc.voxels, qs, qg, key, guide, cfg).at[:, 0].set(qs).at[:, -1].set(qg)
        a = (sc, x, key)
        rows.append({"family": fam, "index": i,
                     "encode_s": _time(lambda a=a: encode(a[0].voxels), repeats),
                     "field_s": _time(lambda a=a: field(a[0].voxels), repeats),
                     "denoise_nocbf_s": _time(lambda a=a, q=(qs, qg): denoise(
                         model.params, robot, a[0].voxels, q[0], q[1], a[2], guide, nocbf), repeats),
                     "check_s": _time(lambda a=a: check(a[0].obstacles, a[0].allow, a[1]), repeats),
                     "shortcut_s": _time(lambda a=a: short(a[0].obstacles, a[0].allow, a[1][0], a[2]), repeats),
                     "certify_s": _time(lambda a=a: cert(a[0].obstacles, a[0].allow, a[0].levers, a[1][0]),
                                               repeats)})
        emit()


def in_turn(per: list[list], count: int) -> list:
    """`count` items of the lists `per` taken in turn (the first of each, then the second of each, ...), each list
    cycled when it runs out: the families' validation queries of a batched call."""
    return [per[k % len(per)][(k // len(per)) % len(per[k % len(per)])] for k in range(count)]


def batch_inputs(robot, model, probs, compact: bool = False):
    """`device_plan_batch`'s per-query inputs for `probs` ((family, index, problem) rows): their prepared Scenes
    stacked (`STANDARD_CAPACITY`'s slots, or with `compact` the layout `plan` gives them: one for all), starts, goals
    and keys split from key 0."""
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_batch import stack_scenes

    sc = stack_scenes([gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts, compact=compact)
                       for *_, p in probs])
    qs = jnp.asarray(np.stack([p.q_start for *_, p in probs]), jnp.float32)
    qg = jnp.asarray(np.stack([p.q_goal for *_, p in probs]), jnp.float32)
    return sc, qs, qg, jax.random.split(jax.random.key(0), len(probs))


def batched(robot, model, cfg, guide, probs, samples: list[int], rows: list, emit, compact: bool = False) -> list[dict]:
    """One row per samples-per-query setting, appended to `rows` (then `emit()`): `device_plan_batch` over every
    problem of `probs` at once, their Scenes in `STANDARD_CAPACITY`'s slots, or with `compact` in the layout `plan`
    gives them (`gj.prepare_scene`; one layout for all: the caller picks scenes that share it)."""
    import jax.numpy as jnp

    from gadget_jax.sampling.device_batch import device_plan_batch

    res = jnp.float32(0.01)
    sc, qs, qg, keys = batch_inputs(robot, model, probs, compact)
    o = sc.obstacles  # stacked: (Q, slots, ...)
    layout = [int(o.spheres.shape[1]), int(o.boxes_pos.shape[1]), int(o.cyl_pos.shape[1])]
    for s in samples:
        for repair in (False, True):
            c = dataclasses.replace(cfg, num_samples=s)
            call = lambda c=c, r=repair: device_plan_batch(model.params, robot, sc, qs, qg, keys, guide, c, res,  # noqa: E731
                                                           repair=r)
            first, walls, out = timed_calls(call)
            wall = float(np.median(walls))
            cert = int(np.asarray(out.certified).sum())
            rows.append({"samples": s, "repair": repair, "queries": len(probs), "layout": layout,
                         "first_call_s": first, "wall_s": wall, "walls_s": walls,
                         "certified": cert, "repaired": int(np.asarray(out.repaired).sum()),
                         "verified_plans_per_s": cert / wall, "queries_per_s": len(probs) / wall})
            emit()
    return rows


def add_query_args(ap: argparse.ArgumentParser, num_problems: int, repeats: int) -> None:
    """The arguments the device-call benches share: the sampler's preset, which validation problems, the repeats of
    each call, and the process-wide forms (`apply_query_args`)."""
    ap.add_argument("--settings", default=PRESET)
    ap.add_argument("--num-problems", type=int, default=num_problems, help="validation problems a family")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--repeats", type=int, default=repeats)
    ap.add_argument("--products", choices=PRODUCTS, default="highest",
                    help="the kinematics' 3x3 products for this process (`use_products`): %(default)s")
    ap.add_argument("--switches", choices=SWITCH_FORMS, default="known",
                    help="how the CBF's terms are switched for this process (`use_switches`): %(default)s")
    ap.add_argument("--chunks", choices=CHUNKS, default="standard",
                    help="states a loop iteration of the device call's stages (`use_chunks`): %(default)s")
    ap.add_argument("--unroll", choices=UNROLL_FORMS, default="loops",
                    help="the reverse process's loops for this process (`use_unroll`): %(default)s")
    ap.add_argument("--local", choices=LOCAL_FORMS, default="matmul",
                    help="how the check's primitive distances take the spheres into the primitives' frames for this "
                         "process (`use_local`): %(default)s")
    ap.add_argument("--frames", choices=FRAME_FORMS, default="gather",
                    help="how fk_spheres gives each sphere its body's frame for this process (`use_frames`): "
                         "%(default)s")
    ap.add_argument("--fieldread", choices=FIELD_READS, default="corners",
                    help="how the CBF's field interpolant reads its 8 nodes for this process (`use_fieldread`): "
                         "%(default)s")


def apply_query_args(args: argparse.Namespace) -> dict:
    """The process-wide forms `add_query_args` parsed: the products (`use_products`), the loop chunks (`use_chunks`),
    the CBF's switches (`use_switches`), the reverse process's loops (`use_unroll`), the spheres' frames
    (`use_frames`), the primitives' frames (`use_local`) and the field's node reads (`use_fieldread`). Returns them
    for a result file, with the chunks in effect."""
    use_products(args.products)
    chunks = use_chunks(args.chunks)
    use_switches(args.switches)
    use_unroll(args.unroll)
    use_frames(args.frames)
    use_local(args.local)
    use_fieldread(args.fieldread)
    return {"products": args.products, "chunks": args.chunks, "chunks_in_effect": chunks, "switches": args.switches,
            "unroll": args.unroll, "frames": args.frames, "local": args.local, "fieldread": args.fieldread}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--branches", choices=("cond", "select", "auto"), default="auto",
                    help="sampling.cbf.BRANCHES for this process (auto: its per-backend default)")
    add_query_args(ap, num_problems=2, repeats=5)
    ap.add_argument("--batch-samples", type=int, nargs="*", default=[], help="samples a query of each batched call")
    ap.add_argument("--batch-queries", type=int, default=64, help="validation queries of the batched call (cycled)")
    ap.add_argument("--pieces", action="store_true", help="also the device call's parts, each jitted alone")
    ap.add_argument("--chunk", type=int, default=0,
                    help="also the batched call's pieces on one chunk of this many queries "
                         "(`experiments.bench.device_stages.measure_chunk`)")
    ap.add_argument("--compact-slots", action="store_true",
                    help="single queries and parts: each Scene in the smallest of scene.arrays.COMPACT_CAPACITIES "
                         "that holds it (A/B of scene.arrays.DEVICE_CAPACITIES)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    enable_compile_cache()
    import jax

    forms = apply_query_args(args)

    import gadget_jax as gj
    from gadget_jax.sampling import cbf

    cbf.BRANCHES = None if args.branches == "auto" else args.branches
    from gadget_jax.scene import arrays

    if args.compact_slots:
        arrays.DEVICE_CAPACITIES = arrays.COMPACT_CAPACITIES
    dev = device_kind()
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, args.settings)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    summary = {"command": "python -m experiments.bench.device_latency " + " ".join(argv or os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "backend": jax.default_backend(),
               "xla_flags": os.environ.get("XLA_FLAGS", ""), "branches": args.branches, **forms,
               "branches_in_effect": cbf.BRANCHES or ("cond" if jax.default_backend() == "cpu" else "select"),
               "settings": args.settings, "slot_layouts": [list(c) for c in arrays.DEVICE_CAPACITIES],
               "single": [], "pieces": [], "batched": []}

    def emit():
        rows = summary["single"]
        if rows:
            summary["single_median_s"] = {k: float(np.median([r[k] for r in rows])) for k in ("device_plan_s", "denoise_s")}
            summary["single_valid"] = sum(r["valid"] for r in rows)
            summary["single_n"] = len(rows)
        if summary["pieces"]:
            keys = [k for k in summary["pieces"][0] if k.endswith("_s")]
            summary["pieces_median_s"] = {k: float(np.median([r[k] for r in summary["pieces"]])) for k in keys}
        atomic_write_text(out, json.dumps(summary, indent=1))

    probs = _problems(args.families, args.num_problems, "val")
    single(robot, model, cfg, guide, probs, args.repeats, summary["single"], emit, args.compact_slots)
    emit()
    print(json.dumps({k: summary.get(k) for k in ("single_median_s", "single_valid", "single_n")}), flush=True)
    if args.pieces:
        pieces(robot, model, cfg, guide, probs, args.repeats, summary["pieces"], emit, args.compact_slots)
        print(json.dumps(summary["pieces_median_s"]), flush=True)
    if args.batch_samples:
        per = [_problems([f], 50, "val") for f in args.families]  # the families in turn
        if args.compact_slots:  # the same queries in both layouts: those the compact one holds
            small = arrays.COMPACT_CAPACITIES[0]
            per = [[x for x in fam if arrays.device_capacity(x[2].scene) == small] for fam in per]
            per = [fam for fam in per if fam]
        pick = in_turn(per, args.batch_queries)
        for compact in ([False, True] if args.compact_slots else [False]):
            batched(robot, model, cfg, guide, pick, args.batch_samples, summary["batched"], emit, compact)
        for r in summary["batched"]:
            print(json.dumps(r), flush=True)
    if args.chunk:
        from experiments.bench.device_stages import measure_chunk

        summary["chunk"] = measure_chunk([probs[k % len(probs)] for k in range(args.chunk)], robot, model, cfg, guide,
                                         args.repeats)
        print(json.dumps(summary["chunk"]), flush=True)
    emit()
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
