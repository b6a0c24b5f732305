"""Benchmark of the fused planner (`gadget_jax.sampling.device_plan`): latency of one call from query to verified path, and
verified plans per second for Q queries in one sharded call, beside the host-checked `plan` (recover=False)
on the same problems in the same run. Devices and setting are named in the result.

    python -m experiments.bench.fused --num-problems 16 --batches 1,4,16 --out bench_fused.json
    python -m experiments.bench --only fused                       # the same, as a `make bench` section

Setting: the checkpoint's model with `SamplerConfig.recommended(num_steps=--steps, cbf_last_steps=--cbf-last,
cbf_substeps=2)`, 30 samples; the default (10 steps, CBF at the last 5) is the README's CPU example. Each timed
call runs after a warm-up call of the same shapes (JIT compilation excluded). Plans per second = Q / the wall
time of one `plan_many` call of Q queries (the sharding over the devices present included); a plan counts as
verified when its best sample passed the device check.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np


def _stats(ts: list[float]) -> dict[str, float]:
    return {"median_s": float(np.median(ts)), "p95_s": float(np.percentile(ts, 95)), "n": len(ts)}


def bench_fused(num_problems: int = 8, batches: tuple[int, ...] = (1, 4, 8), steps: int = 10, cbf_last: int = 5,
                checkpoint: str = "checkpoints/gadget_panda", cbf_prune: bool | None = None,
                ompl_time_limit: float = 1.0, on_update: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
    """Run the benchmark (module docstring); returns a JSON-able dict.

    `on_update` receives the result so far after the latency part and after each Q (a run cut short keeps
    what it measured); a Q whose call runs out of device memory is recorded as such and the next one runs.
    """
    import jax
    import jax.numpy as jnp

    from experiments.bench.sampler import bench_problems, rrtconnect_reference
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.planning.plan import load_model, plan
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.sampling.cbf import GuideParams
    from gadget_jax.sampling.device_plan import fused_inputs, fused_plan, plan_many
    from gadget_jax.sampling.reverse import SamplerConfig

    robot, model = load_robot("panda"), load_model(checkpoint)
    cfg = SamplerConfig.recommended(model.cfg, num_steps=steps, cbf_last_steps=cbf_last, cbf_substeps=2)
    cfg = dataclasses.replace(cfg, cbf_prune=cbf_prune)
    guide = GuideParams.create(lambda_cfg=0.0) if cfg.cond_only else GuideParams.create()
    probs = bench_problems(robot, num_problems)
    n = model.cfg.encoder.num_points
    vox = [scene_voxels(p.scene, n_max=n) for p in probs]
    keys = [jax.random.key(i) for i in range(len(probs))]

    def one(i: int):
        arrays, allow = fused_inputs(robot, probs[i].scene, probs[i].allowed_contacts)
        t = time.perf_counter()
        out = fused_plan(model.params, robot, vox[i], arrays, allow, jnp.asarray(probs[i].q_start, jnp.float32),
                         jnp.asarray(probs[i].q_goal, jnp.float32), keys[i], guide, cfg, jnp.float32(0.01))
        best = int(jax.block_until_ready(out.best))
        return time.perf_counter() - t, best >= 0

    fused_t, fused_ok, host_t, host_ok = [], [], [], []
    for i, pr in enumerate(probs):
        one(i)  # warm-up: compiles for this scene's capacity
        dt, ok = one(i)
        fused_t.append(dt)
        fused_ok.append(ok)
        kw = {"model": model, "cfg": cfg, "guide": guide, "key": keys[i], "allowed_contacts": pr.allowed_contacts,
              "recover": False}
        plan(robot, pr.scene, pr.q_start, pr.q_goal, **kw)
        res = plan(robot, pr.scene, pr.q_start, pr.q_goal, **kw)
        host_t.append(res.timings["total_s"])
        host_ok.append(res.success)
        print(f"[bench_fused] latency {i + 1}/{len(probs)}: fused {dt * 1e3:.1f} ms, host "
              f"{host_t[-1] * 1e3:.1f} ms", file=sys.stderr, flush=True)
    fused, host = _stats(fused_t), _stats(host_t)
    throughput: dict[str, Any] = {}
    result = {"devices": [str(d) for d in jax.devices()], "setting": {"num_steps": steps, "cbf_last_steps": cbf_last,
              "cbf_substeps": 2, "num_samples": cfg.num_samples, "checkpoint": checkpoint,
              "cbf_prune": "auto (on for CPUs)" if cbf_prune is None else cbf_prune},
              "problems": len(probs), "fused": fused | {"success_rate": float(np.mean(fused_ok))},
              "host_plan": host | {"success_rate": float(np.mean(host_ok))},
              "latency_ratio_host_over_fused": host["median_s"] / fused["median_s"], "throughput": throughput}
    if ompl_time_limit:  # the same-run classical reference (one core)
        result["rrtconnect"] = rrtconnect_reference(robot, probs, ompl_time_limit)
    if on_update is not None:
        on_update(result)
    for q in batches:
        idx = [i % len(probs) for i in range(q)]
        args = ([probs[i].scene for i in idx], [vox[i] for i in idx], [probs[i].q_start for i in idx],
                [probs[i].q_goal for i in idx], [keys[i] for i in idx], cfg, guide)
        kw = {"allowed_contacts": [probs[i].allowed_contacts for i in idx]}
        try:
            plan_many(model.params, robot, *args, **kw)  # warm-up
            t = time.perf_counter()
            out = plan_many(model.params, robot, *args, **kw)
            wall = time.perf_counter() - t
            throughput[str(q)] = {"wall_s": wall, "plans_per_s": q / wall, "verified": int((out.best >= 0).sum())}
        except jax.errors.JaxRuntimeError as e:
            if "RESOURCE_EXHAUSTED" not in str(e):
                raise
            throughput[str(q)] = {"error": "out of device memory", "detail": str(e).splitlines()[0][:300]}
        print(f"[bench_fused] Q = {q}: {throughput[str(q)]}", file=sys.stderr, flush=True)
        if on_update is not None:
            on_update(result)
    return result


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Latency and throughput of the fused planner beside plan().")
    ap.add_argument("--num-problems", type=int, default=8)
    ap.add_argument("--batches", default="1,4,8", help="comma-separated Q values")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--cbf-last", type=int, default=5)
    ap.add_argument("--checkpoint", default="checkpoints/gadget_panda")
    ap.add_argument("--cbf-prune", choices=("auto", "on", "off"), default="auto",
                    help="the CBF pass over the sphere centres near a voxel only (SamplerConfig.cbf_prune; auto: on for CPUs)")
    ap.add_argument("--ompl-time-limit", type=float, default=1.0,
                    help="the same-run RRTConnect reference's time cap, s (simplified, one core); 0 skips it")
    ap.add_argument("--out", type=pathlib.Path, default=None)
    a = ap.parse_args(argv)
    try:
        batches = tuple(int(b) for b in a.batches.split(","))
    except ValueError:
        ap.error(f"--batches: comma-separated integers, got {a.batches!r}")
    if a.num_problems < 1 or any(b < 1 for b in batches):
        ap.error("--num-problems and every --batches value must be >= 1")
    if a.ompl_time_limit < 0:
        ap.error(f"--ompl-time-limit must be >= 0 (0 skips the reference), got {a.ompl_time_limit}")
    def write(res: dict[str, Any]) -> None:
        if a.out is not None:
            tmp = a.out.with_name(f".{a.out.name}.tmp")
            tmp.write_text(json.dumps(res, indent=1))
            tmp.replace(a.out)

    res = bench_fused(a.num_problems, batches, a.steps, a.cbf_last, a.checkpoint,
                      {"auto": None, "on": True, "off": False}[a.cbf_prune], a.ompl_time_limit, on_update=write)
    write(res)
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main(sys.argv[1:])
