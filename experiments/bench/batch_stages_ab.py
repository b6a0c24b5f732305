"""The batched device call in stages (`sampling.device_batch.device_plan_batch`) against the one-call form it
replaced (every query's repair and both certificates under vmap: `git show b2ff480:gadget_jax/sampling/device_plan.py`,
given as a file), on the same validation queries and keys: wall seconds of a warm call, certified and repaired
counts, and whether the two agree on each query's verdicts.

    git show b2ff480:gadget_jax/sampling/device_plan.py > /tmp/old_device_plan.py
    python -m experiments.bench.batch_stages_ab --old /tmp/old_device_plan.py --queries 8 --out results/bench/batch_stages_ab_cpu.json
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import pathlib
import sys
import time

import numpy as np

from experiments.bench.device_latency import batch_inputs, in_turn
from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import enable_compile_cache, run_main
from experiments.machine import device_kind
from gadget_jax.scene.files import atomic_write_text


def _timed(fn) -> tuple[float, object]:
    import jax

    jax.block_until_ready(fn())
    t = time.perf_counter()
    out = jax.device_get(fn())
    return time.perf_counter() - t, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--old", required=True, help="the one-call module (git show b2ff480:gadget_jax/sampling/device_plan.py)")
    ap.add_argument("--queries", type=int, default=8, help="validation queries, the families in turn")
    ap.add_argument("--settings", default=PRESET)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    enable_compile_cache()
    import jax.numpy as jnp

    import gadget_jax as gj
    from gadget_jax.sampling.device_batch import device_plan_batch

    spec = importlib.util.spec_from_file_location("old_device_plan", args.old)
    old = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = old  # its dataclasses look their module up
    spec.loader.exec_module(old)
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, args.settings)
    probs = in_turn([_problems([f], 50, "val") for f in FAMILIES], args.queries)
    sc, qs, qg, keys = batch_inputs(robot, model, probs)
    res = jnp.float32(0.01)
    dev = device_kind()
    rows = {}
    for repair in (False, True):
        for name, fn in (("one_call", old.device_plan_batch), ("stages", device_plan_batch)):
            wall, out = _timed(lambda fn=fn, r=repair: fn(model.params, robot, sc, qs, qg, keys, guide, cfg, res,
                                                          repair=r))
            rows[f"{name}_repair_{repair}"] = {"wall_s": wall, "certified": np.asarray(out.certified).tolist(),
                                               "sample": np.asarray(out.sample).tolist(),
                                               "repaired": np.asarray(out.repaired).tolist()}
            print(name, repair, f"{wall:.2f} s", rows[f"{name}_repair_{repair}"], flush=True)
    summary = {"command": "python -m experiments.bench.batch_stages_ab " + " ".join(argv or sys.argv[1:]),
               "date": time.strftime("%Y-%m-%d"), "device": dev, "settings": args.settings, "queries": len(probs),
               "rows": rows,
               "agree": {str(r): rows[f"one_call_repair_{r}"]["certified"] == rows[f"stages_repair_{r}"]["certified"]
                         and rows[f"one_call_repair_{r}"]["sample"] == rows[f"stages_repair_{r}"]["sample"]
                         for r in (False, True)}}
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps({k: v["wall_s"] for k, v in rows.items()} | {"agree": summary["agree"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
