"""How long the RRTConnect fallback of `plan` should plan with the wider checker (`RecoveryConfig.plan_margin`)
before the plain one takes over (`RecoveryConfig.wide_time`), chosen on the validation sets.

    python -m experiments.studies.fallback_slice --num-problems 10 --out results/studies/fallback_slice.json

For each validation problem (the first `--num-problems` of each family) and each rule of `--wide-times` ("half":
half the time left, the rule before; a number: at most that many seconds; with `--workers N`, the rounds of N
processes of `planning.portfolio` instead), the fallback as `plan`'s recovery runs
it (`recovery.fallback` with the query's keep and margin checkers, every path it finds finished by
`recovery.finish_path` under the query's checker, 20 s), forced: it runs whether or not the diffusion stage would
have served the problem, so it is a superset of the queries that reach it. Per rule: SR, wall p50 / p95 / max and
the paths tried. The summary JSON and every problem's row (`<out>_rows.json.gz`) are rewritten after every problem; a
rerun resumes from them.
"""

from __future__ import annotations

import argparse
import gzip
import json
import pathlib
import sys
import time

import numpy as np

from experiments.bench.plan import FAMILIES, PRESET, _problems, _settings
from experiments.cli import run_main
from gadget_jax.scene.files import atomic_write_bytes, atomic_write_text


def _one(robot, model, cfg, guide, fam: str, i: int, p, wide_time: float | None, budget: float, pool=None) -> dict:
    import jax

    from gadget_jax.planning import recovery, stages
    from gadget_jax.planning.query import prepare_query
    from gadget_jax.planning.recovery import RecoveryConfig

    t0 = time.perf_counter()
    q = prepare_query(robot, p.scene, p.q_start, p.q_goal, None, model_cfg=model.cfg, cfg=cfg, guide=guide,
                      key=jax.random.key(i), allowed_contacts=p.allowed_contacts, resolution=0.01, ik_restarts=8,
                      voxels=None, check="all", recover=True, time_budget=budget,
                      recovery=RecoveryConfig(wide_time=wide_time), t0=t0)
    _, hc, _, _, key, qg, failure = stages.begin(q, t0)
    if failure is not None:
        return {"family": fam, "index": i, "skipped": failure[1]}
    keep, wide = stages.keep_checker(q, hc, qg), stages.plan_checker(q)
    seed = recovery.seed_from(np.asarray(jax.random.key_data(key)))
    tries: list[float] = []

    def accept(path):
        t = time.perf_counter()
        out = recovery.finish_path(hc, path, model.cfg.denoiser.horizon, np.random.default_rng(seed), q.recovery,
                                   stages.shortcut_checker(q))
        tries.append(time.perf_counter() - t)
        return out

    t = time.perf_counter()
    out = recovery.fallback(keep, q.q_start, qg, budget, seed, wide, accept=accept, wide_time=wide_time, pool=pool)
    wall = time.perf_counter() - t
    return {"family": fam, "index": i, "success": out is not None, "wall_s": wall, "tries": len(tries),
            "finish_s": float(sum(tries)), "wide": wide is not None}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--num-problems", type=int, default=10, help="validation problems a family")
    ap.add_argument("--wide-times", nargs="+", default=["half", "1.0", "0.25"])
    ap.add_argument("--budget", type=float, default=20.0, help="s, the fallback's time (plan's time_budget)")
    ap.add_argument("--workers", type=int, default=1,
                    help="the fallback's processes (`planning.portfolio`); >= 2 labels each rule <rule>_w<workers>")
    ap.add_argument("--out", default="results/studies/fallback_slice.json")
    args = ap.parse_args(argv)
    import gadget_jax as gj

    out = pathlib.Path(args.out)
    rows_path = out.with_name(out.stem + "_rows.json.gz")  # every problem's row, beside the summary
    summary = json.loads(out.read_text()) if out.exists() else {}
    all_rows = json.loads(gzip.decompress(rows_path.read_bytes())) if rows_path.exists() else {}
    command = "python -m experiments.studies.fallback_slice " + " ".join(argv or sys.argv[1:])
    summary |= {"commands": sorted(set(summary.get("commands", [])) | {command}), "date": time.strftime("%Y-%m-%d"),
                "split": "val", "budget_s": args.budget, "rows": str(rows_path)}
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, PRESET)
    out.parent.mkdir(parents=True, exist_ok=True)
    from gadget_jax.planning.portfolio import pool_for

    pool = pool_for(args.workers)
    tag = f"_w{args.workers}" if pool is not None else ""
    for fam, i, p in _problems(FAMILIES, args.num_problems, "val"):
        for rule in args.wide_times:
            rows = all_rows.setdefault(rule + tag, [])
            if any(r["family"] == fam and r["index"] == i for r in rows):
                continue
            rows.append(_one(robot, model, cfg, guide, fam, i, p, None if rule == "half" else float(rule),
                             args.budget, pool))
            print(rule + tag, json.dumps(rows[-1]), flush=True)
        summary["by_rule"] = {rule: _aggregate(rows) for rule, rows in all_rows.items()}
        atomic_write_bytes(rows_path, gzip.compress(json.dumps(all_rows).encode()))
        atomic_write_text(out, json.dumps(summary, indent=1))
    print(json.dumps(summary["by_rule"], indent=1))
    return 0


def _aggregate(rows: list[dict]) -> dict:
    done = [r for r in rows if "success" in r]
    if not done:
        return {"n": 0}
    wall = np.array([r["wall_s"] for r in done])
    return {"n": len(done), "sr": float(np.mean([r["success"] for r in done])), "p50_s": float(np.median(wall)),
            "p95_s": float(np.percentile(wall, 95)), "max_s": float(wall.max()),
            "mean_tries": float(np.mean([r["tries"] for r in done]))}


if __name__ == "__main__":
    raise SystemExit(run_main(main))
