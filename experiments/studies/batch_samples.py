"""How many samples a query the batched device call (`plan_batch`, `device_plan_batch`) should draw, chosen on the
validation sets: the share of queries its diffusion stage serves (a certified path from the device, with its
inpainting repair) at each sample count, which the GPU's queries a second at that count (`bench.device_latency
--batch-samples`) turn into verified plans a second.

    python -m experiments.studies.batch_samples --num-problems 25 --out results/studies/batch_samples.json

For each validation problem (the first `--num-problems` of each family) and each count of `--samples`, `device_plan`
with the GPU preset (`bench.plan.PRESET`) and that `num_samples`, key = the problem's index: what `device_plan_batch`
gives the query (tests/test_device_plan.py: batched equals single). Per count: the share certified by the first
stage, by the repair, and left to the host, with Wilson 95 % intervals, overall and per family. The summary JSON
and every row (`<out>_rows.json.gz`) are rewritten after every problem; a rerun resumes from them.

The rule, fixed before the runs: the batched call's count is the one of the largest verified plans a second
(its served share here times the GPU's queries a second at that count) among the counts whose served share is at
most 2 points below that of the preset's count (30), so that fewer samples do not send more work to the host.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import json
import pathlib
import sys
import time

import numpy as np

from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import enable_compile_cache, run_main
from gadget_jax.check.metrics import wilson_interval
from gadget_jax.scene.files import atomic_write_bytes, atomic_write_text


def _one(robot, model, cfg, guide, fam: str, i: int, p, sc, samples: int) -> dict:
    """One query's device stage at `samples` samples in its prepared scene `sc`: valid samples, whether the repair
    ran, the certificate."""
    import jax
    import jax.numpy as jnp

    from gadget_jax.sampling.device_plan import device_plan

    c = dataclasses.replace(cfg, num_samples=samples)
    t = time.perf_counter()
    out = jax.device_get(device_plan(model.params, robot, sc, jnp.asarray(p.q_start, jnp.float32),
                                     jnp.asarray(p.q_goal, jnp.float32), jax.random.key(i), guide, c,
                                     jnp.float32(0.01)))
    return {"family": fam, "index": i, "samples": samples, "valid": int(np.asarray(out.samples.valid).sum()),
            "repaired": bool(out.repaired), "certified": bool(out.certified), "wall_s": time.perf_counter() - t}


def _shares(rows: list[dict]) -> dict:
    n = len(rows)
    first = sum(r["certified"] and not r["repaired"] for r in rows)
    served = sum(r["certified"] for r in rows)
    return {"n": n, "served": served, "served_share": served / n, "served_ci95": wilson_interval(served, n),
            "first_stage": first, "by_repair": served - first, "to_host": n - served,
            "mean_valid_samples": float(np.mean([r["valid"] for r in rows]))}


def aggregate(rows: list[dict]) -> dict:
    """Per sample count: `_shares` overall and per family."""
    out = {}
    for s in sorted({r["samples"] for r in rows}):
        rs = [r for r in rows if r["samples"] == s]
        out[str(s)] = _shares(rs) | {"per_family": {f: _shares([r for r in rs if r["family"] == f])
                                                    for f in FAMILIES if any(r["family"] == f for r in rs)}}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-problems", type=int, default=25, help="validation problems a family")
    ap.add_argument("--samples", type=int, nargs="+", default=[4, 8, 16, 30])
    ap.add_argument("--out", default="results/studies/batch_samples.json")
    args = ap.parse_args(argv)
    enable_compile_cache()
    import jax

    import gadget_jax as gj

    out = pathlib.Path(args.out)
    rows_path = out.with_name(out.stem + "_rows.json.gz")
    summary = json.loads(out.read_text()) if out.exists() else {}
    rows = json.loads(gzip.decompress(rows_path.read_bytes())) if rows_path.exists() else []
    command = "python -m experiments.studies.batch_samples " + " ".join(argv if argv is not None else sys.argv[1:])
    summary |= {"commands": sorted(set(summary.get("commands", [])) | {command}), "date": time.strftime("%Y-%m-%d"),
                "split": "val", "settings": PRESET, "device": jax.devices()[0].device_kind if jax.default_backend() != "cpu"
                else "cpu", "rows": str(rows_path)}
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, PRESET)
    out.parent.mkdir(parents=True, exist_ok=True)
    done = {(r["family"], r["index"], r["samples"]) for r in rows}
    problems = sorted(_problems(FAMILIES, args.num_problems, "val"), key=lambda x: (x[1], FAMILIES.index(x[0])))
    for fam, i, p in problems:  # index by index across the families, so that a partial run covers all of them
        todo = [s for s in args.samples if (fam, i, s) not in done]
        sc = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts) if todo else None
        for s in todo:
            rows.append(_one(robot, model, cfg, guide, fam, i, p, sc, s))
            print(json.dumps(rows[-1]), flush=True)
        if not todo:
            continue
        summary["by_samples"] = aggregate(rows)
        atomic_write_bytes(rows_path, gzip.compress(json.dumps(rows).encode()))
        atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps({s: {k: v for k, v in a.items() if k != "per_family"}
                      for s, a in summary.get("by_samples", {}).items()}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
