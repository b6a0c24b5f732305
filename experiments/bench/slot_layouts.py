"""What a Scene's slot layout costs `plan`'s device call: `device_plan` on the same validation queries with the scene
padded to each layout of `--layouts` (`scene.arrays.COMPACT_CAPACITIES` by default), the verdicts compared.

    python -m experiments.bench.slot_layouts --dense --out results/bench/slot_layouts_cpu_dense.json

Accelerators run the obstacle pass dense over every slot (`check.device.sphere_scene_distances`); a CPU skips the
empty slot chunks unless `--dense` traces the dense pass there too (`check.device.CHUNKED_PASS = False`), which
stands in for the accelerators' work on a CPU. Per query: the median of `--repeats` calls after a warm one, the
valid samples and the certificate at each layout. The JSON is rewritten after every query.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import time

import numpy as np

from experiments.bench.device_stages import _time
from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import enable_compile_cache, run_main
from experiments.machine import device_kind
from gadget_jax.scene.files import atomic_write_text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-problems", type=int, default=2, help="validation problems a family")
    ap.add_argument("--families", nargs="+", default=["bin", "shelf", "tabletop", "crate"], choices=FAMILIES)
    ap.add_argument("--layouts", default="16,32,64;16,16,16", help="(spheres, boxes, cylinders) slots, ';'-separated")
    ap.add_argument("--dense", action="store_true", help="the accelerators' dense obstacle pass on a CPU too")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    layouts = [tuple(int(v) for v in s.split(",")) for s in args.layouts.split(";")]
    enable_compile_cache()
    import jax
    import jax.numpy as jnp

    import gadget_jax as gj
    import gadget_jax.check.device as check_device
    from gadget_jax.errors import SceneError
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.sampling.device_plan import device_plan, device_scene

    if args.dense:
        check_device.CHUNKED_PASS = False
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, PRESET)
    res = jnp.float32(0.01)
    dev = device_kind()
    summary = {"command": "python -m experiments.bench.slot_layouts " + " ".join(argv or os.sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "settings": PRESET, "dense_pass": args.dense,
               "layouts": [list(c) for c in layouts], "rows": []}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    n_enc = model.cfg.encoder.num_points
    for fam, i, p in _problems(args.families, args.num_problems, "val"):
        vox = scene_voxels(p.scene, n_max=n_enc)
        qs, qg = jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32)
        key = jax.random.key(i)
        row = {"family": fam, "index": i, "obstacles": len(p.scene.obstacles)}
        for cap in layouts:
            try:
                sc = device_scene(robot, p.scene, vox, p.allowed_contacts, cap)
            except SceneError:  # the scene does not fit this layout
                continue
            call = lambda sc=sc, a=qs, b=qg, k=key: device_plan(  # noqa: E731
                model.params, robot, sc, a, b, k, guide, cfg, res)
            r = jax.device_get(call())
            row[",".join(map(str, cap))] = {"device_plan_s": _time(call, args.repeats), "certified": bool(r.certified),
                                           "valid": int(np.asarray(r.samples.valid).sum())}
        summary["rows"].append(row)
        keys = [",".join(map(str, c)) for c in layouts]
        both = [r for r in summary["rows"] if all(k in r for k in keys)]
        summary["median_s"] = {k: float(np.median([r[k]["device_plan_s"] for r in both])) for k in keys} if both else {}
        summary["same_verdicts"] = all(len({(r[k]["valid"], r[k]["certified"]) for k in keys}) == 1 for r in both)
        atomic_write_text(out, json.dumps(summary, indent=1))
        print(json.dumps(row), flush=True)
    print(json.dumps({k: summary[k] for k in ("median_s", "same_verdicts")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
