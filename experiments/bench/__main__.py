"""`make bench`: throughput of the building blocks on this machine, written to results/.

    python -m experiments.bench                       # all sections, this machine
    python -m experiments.bench --only fk,check --mjx # MJX side by side (slow to compile on CPU)

Sections (each a function returning a dict; medians over repeats, after a compiling call):
  fk          fast serial-chain FK vs `mjx.kinematics` for 30 x 64 Panda states
  check       `check_paths` for 30 paths x 64 waypoints at 0.01 rad (and MJX collision with --mjx)
  host        `HostChecker` (compiled) beside `NumpyHostChecker`: states/s, ms per 0.3 rad motion, per family
  dispatch    jit's dispatch of `plan`'s device-call arguments: a jitted function that takes them and does nothing
  perception  carving / analytic voxelisation per scene (experiments.bench.perception)
  voxelize    `plan`'s voxelize stage on the validation scenes of the eight families (bench_voxelize there)
  field       the voxel check with and without its distance field, one problem a family (experiments.bench.voxel_field)
  train       training steps/s (experiments.bench.train)
  sampler     GADGET end-to-end latency beside RRTConnect (experiments.bench.sampler, when present)
The device (CPU model or GPU name) is recorded with every result.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pathlib
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.machine import cpu_description

SECTIONS = ("fk", "check", "host", "dispatch", "perception", "voxelize", "field", "train", "sampler")


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "gpu" or d.platform == "cuda":
        return f"{d.device_kind} ({len(jax.devices())}x)"
    return f"CPU {cpu_description()}"


def _time(fn, repeats: int) -> dict[str, float]:
    fn()  # compile / warm up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return {"median_s": statistics.median(ts), "p95_s": float(np.percentile(ts, 95)), "repeats": repeats}


def _smooth_paths(robot, key, num: int, horizon: int) -> np.ndarray:
    """Straight start-goal lines plus a smooth bump: realistic per-step joint motion (~0.05 rad)."""
    from gadget_jax.robot.arm import random_configs

    k1, k2, k3 = jax.random.split(key, 3)
    a, b = random_configs(robot, k1, num), random_configs(robot, k2, num)
    s = jnp.linspace(0, 1, horizon)[None, :, None]
    bump = 0.3 * jnp.sin(jnp.pi * s) * jax.random.normal(k3, (num, 1, robot.dof))
    lim = robot.q_limits
    return np.asarray(jnp.clip(a[:, None] + s * (b - a)[:, None] + bump, lim[:, 0], lim[:, 1]))


def bench_fk(repeats: int = 20, mjx_states: int = 64) -> dict:
    from gadget_jax.robot.arm import fk_spheres, fk_spheres_mjx, load_robot, random_configs

    robot = load_robot("panda")
    q = random_configs(robot, jax.random.key(0), 30 * 64)
    fast = jax.jit(jax.vmap(lambda x: fk_spheres(robot, x)))
    res = {"states": 30 * 64, "fast": _time(lambda: fast(q).block_until_ready(), repeats)}
    qm = q[:mjx_states]
    ref = jax.jit(jax.vmap(lambda x: fk_spheres_mjx(robot, x)))
    res["mjx"] = {"states": mjx_states, **_time(lambda: ref(qm).block_until_ready(), max(3, repeats // 4))}
    per_fast = res["fast"]["median_s"] / res["states"]
    per_mjx = res["mjx"]["median_s"] / mjx_states
    res["fast_us_per_state"] = per_fast * 1e6
    res["mjx_us_per_state"] = per_mjx * 1e6
    res["mjx_over_fast"] = per_mjx / per_fast
    return res


def bench_check(repeats: int = 10, mjx: bool = False) -> dict:
    from gadget_jax.check.device import check_paths, interpolate_path, substeps_for
    from gadget_jax.check.reference import check_states_mjx
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.generate import generate_scene

    robot = load_robot("panda")
    out = {}
    for family in ("spheres", "shelf"):
        scene = generate_scene(family, 0)
        paths = _smooth_paths(robot, jax.random.key(1), 30, 64)
        n = substeps_for(paths)
        r = _time(lambda s=scene, p=paths: check_paths(robot, s, p), repeats)
        states = 30 * (63 * n + 1)
        out[family] = {"paths": 30, "waypoints": 64, "substeps": n, "states": states, **r,
                       "states_per_s": states / r["median_s"]}
        if mjx:
            dense = np.asarray(jax.vmap(lambda x, k=n: interpolate_path(x, k))(jnp.asarray(paths))).reshape(-1, robot.dof)
            sub = dense[:: max(1, len(dense) // 256)][:256]
            t0 = time.perf_counter()
            check_states_mjx(robot, scene, sub)
            compile_s = time.perf_counter() - t0
            rm = _time(lambda s=scene, q=sub: check_states_mjx(robot, s, q), 3)
            out[family]["mjx"] = {"states": len(sub), "first_call_s": compile_s, **rm,
                                  "states_per_s": len(sub) / rm["median_s"]}
    return out


def _stats(ts: list[float], per: float) -> dict[str, float]:
    """Median and p95 of per-repeat times ts (s) divided by `per` (items per repeat)."""
    return {"median": statistics.median(ts) / per, "p95": float(np.percentile(ts, 95)) / per}


def bench_host(num: int = 1000, num_motions: int = 100, repeats: int = 7, scenes: int = 3) -> dict:
    """The compiled `HostChecker` beside the numpy `NumpyHostChecker` in the same run, per family.

    On the first `scenes` scenes of the Panda test sets (data/testsets/panda_<family>.json, with their
    allowed contacts): `is_valid` one state at a time (OMPL's validity callback), `motion_valid` of 0.3 rad
    motions from valid states (OMPL's motion validator; 31 states at 0.01 rad when all are free) and
    `states_valid` of a batch, and building the checker. The two checkers alternate repeat by repeat, so
    load on the machine hits both alike; this process's CPU time is recorded beside the wall time. Medians
    and p95 over repeats x scenes; the verdicts of both are asserted equal.
    """
    from ompl import base as ob

    from gadget_jax.check.host import COMPILED, HostChecker
    from gadget_jax.check.host_numpy import NumpyHostChecker
    from gadget_jax.robot.arm import load_robot, random_configs
    from gadget_jax.scene.files import load_problems

    robot = load_robot("panda")
    lim = np.asarray(robot.q_limits, np.float64)
    rng = np.random.default_rng(3)
    qs = np.asarray(random_configs(robot, jax.random.key(2), num), np.float64)
    # without numba HostChecker is NumpyHostChecker (a warning at import): the "compiled" rows say so
    out = {"states": num, "motions_per_scene": num_motions, "repeats": repeats, "scenes": scenes,
           "checkers": {"compiled": "HostChecker (numba)" if COMPILED else "HostChecker = NumpyHostChecker (numba missing)",
                        "numpy": "NumpyHostChecker (MuJoCo C kinematics + numpy)"}}
    for family in ("spheres", "bin", "shelf"):
        probs = load_problems(f"data/testsets/panda_{family}.json")[:scenes]
        times = {c: {k: [] for k in ("state", "batch", "motion", "motion_states", "build", "state_cpu", "motion_cpu")}
                 for c in ("compiled", "numpy")}
        for p in probs:
            for _ in range(repeats):  # building a checker: plan's start/goal check pays it per query
                for name, cls in (("compiled", HostChecker), ("numpy", NumpyHostChecker)):
                    t0 = time.perf_counter()
                    cls(robot, p.scene, p.allowed_contacts)
                    times[name]["build"].append(time.perf_counter() - t0)
            checkers = {"compiled": HostChecker(robot, p.scene, p.allowed_contacts),
                        "numpy": NumpyHostChecker(robot, p.scene, p.allowed_contacts)}
            valid = checkers["numpy"].states_valid(qs)
            if not np.array_equal(checkers["compiled"].states_valid(qs), valid):
                raise AssertionError(f"{family}: the checkers disagree on a state")
            starts = qs[valid][:num_motions]
            step = rng.normal(size=starts.shape)
            ends = np.clip(starts + 0.3 * step / np.abs(step).max(axis=1, keepdims=True), lim[:, 0], lim[:, 1])
            motion_ok = {}
            for name, hc in checkers.items():  # warm-up (and compile or cache load) outside the timing
                hc.is_valid(qs[0])
                c0 = hc.num_checks
                motion_ok[name] = [hc.motion_valid(a, b) for a, b in zip(starts, ends)]
                if name == "compiled":
                    # the states these motions check up to the first invalid one, as the compiled checker
                    # counts them (the numpy one counts whole chunks of 16): both divide by this
                    n_states = hc.num_checks - c0
            if motion_ok["compiled"] != motion_ok["numpy"]:
                raise AssertionError(f"{family}: the checkers disagree on a motion")
            for _ in range(repeats):
                for name, hc in checkers.items():
                    c0, t0 = time.process_time(), time.perf_counter()
                    for q in qs:
                        hc.is_valid(q)
                    c1, t1 = time.process_time(), time.perf_counter()
                    hc.states_valid(qs)
                    t2, c2 = time.perf_counter(), time.process_time()
                    for a, b in zip(starts, ends):
                        hc.motion_valid(a, b)
                    t3, c3 = time.perf_counter(), time.process_time()
                    times[name]["state_cpu"].append((c1 - c0) / len(qs))
                    times[name]["motion_cpu"].append((c3 - c2) / len(starts))
                    times[name]["state"].append((t1 - t0) / len(qs))
                    times[name]["batch"].append((t2 - t1) / len(qs))
                    times[name]["motion"].append((t3 - t2) / len(starts))
                    times[name]["motion_states"].append((t3 - t2) / n_states)
        row = {}
        for name, t in times.items():
            row[name] = {"is_valid_states_per_s": 1.0 / statistics.median(t["state"]),
                         "is_valid_us": _stats(t["state"], 1e-6),
                         "states_valid_us_per_state": _stats(t["batch"], 1e-6),
                         "motion_ms": _stats(t["motion"], 1e-3),
                         "motion_states_per_s": 1.0 / statistics.median(t["motion_states"]),
                         "motion_us_per_state": _stats(t["motion_states"], 1e-6),
                         "build_ms": _stats(t["build"], 1e-3),
                         # this process's CPU time: what time slicing with other processes does not inflate
                         "is_valid_cpu_us": _stats(t["state_cpu"], 1e-6), "motion_cpu_ms": _stats(t["motion_cpu"], 1e-3)}
        row["speedup_is_valid"] = row["numpy"]["is_valid_us"]["median"] / row["compiled"]["is_valid_us"]["median"]
        row["speedup_motion"] = row["numpy"]["motion_ms"]["median"] / row["compiled"]["motion_ms"]["median"]
        row["speedup_is_valid_cpu"] = row["numpy"]["is_valid_cpu_us"]["median"] / row["compiled"]["is_valid_cpu_us"]["median"]
        row["speedup_motion_cpu"] = row["numpy"]["motion_cpu_ms"]["median"] / row["compiled"]["motion_cpu_ms"]["median"]
        row["valid_share"] = float(valid.mean())
        out[family] = row
    # the Python side of OMPL's validity callback (gadget_jax.planning.ompl: a lambda that reads the state's
    # joints into a list for is_valid), called from Python on an OMPL state, beside is_valid on an array
    space = ob.RealVectorStateSpace(robot.dof)
    state = space.allocState()
    for j in range(robot.dof):
        state[j] = float(robot.q_home[j])
    hc = HostChecker(robot, probs[0].scene, probs[0].allowed_contacts)
    dof = robot.dof

    def callback(s=state, h=hc):
        return h.is_valid([s[i] for i in range(dof)])

    q = np.asarray(robot.q_home, np.float64)
    calls = 20000
    for label, fn in (("ompl_lambda", callback), ("is_valid_array", lambda h=hc: h.is_valid(q))):
        fn()
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            ts.append(time.perf_counter() - t0)
        out[f"callback_{label}_us"] = _stats(ts, calls * 1e-6)
    return out


def bench_dispatch(repeats: int = 300) -> dict:
    """What jit's dispatch of `device_plan`'s arguments costs the host a call (their flattening and hand-over,
    compared with the cached program's signature): a jitted function of the same arguments (the model's parameters,
    the Panda, a prepared Scene, the ends, a key, the guidance) that returns a scalar, median of `repeats` calls,
    and the flattening alone; beside it what flattening the robot's MJX model costs, which `Robot` no longer carries
    as leaves (`Robot.mx`)."""
    import gadget_jax as gj
    from gadget_jax.sampling.cbf import GuideParams, static_switches

    robot, model = gj.load_robot("panda"), gj.load_model()
    p = gj.load_problems("data/valsets/panda_shelf.json")[0]
    scene = gj.prepare_scene(robot, p.scene, model=model, allowed_contacts=p.allowed_contacts)
    args = (model.params, robot, scene, jnp.asarray(p.q_start, jnp.float32), jnp.asarray(p.q_goal, jnp.float32),
            jax.random.key(0), static_switches(GuideParams.create()), jnp.float32(0.01))
    nothing = jax.jit(lambda *a: a[3][0])
    per = lambda fn: 1e6 * _time(fn, repeats)["median_s"]  # noqa: E731  us
    return {"leaves": len(jax.tree_util.tree_leaves(args)), "robot_leaves": len(jax.tree_util.tree_leaves(robot)),
            "dispatch_us": per(lambda: nothing(*args).block_until_ready()),
            "flatten_us": per(lambda: jax.tree_util.tree_flatten(args)),
            "mjx_model_leaves": len(jax.tree_util.tree_leaves(robot.mx)),
            "mjx_model_flatten_us": per(lambda: jax.tree_util.tree_flatten(robot.mx))}


def _optional(module: str, fn: str):
    try:
        return getattr(importlib.import_module(module), fn)
    except (ImportError, AttributeError):
        return None


def run(sections: tuple[str, ...], mjx: bool) -> dict:
    results = {"device": device_name(), "jax": jax.__version__, "time": time.strftime("%Y-%m-%d %H:%M:%S")}
    for s in sections:
        print(f"[bench] {s} ...", flush=True)
        t0 = time.perf_counter()
        if s == "fk":
            results[s] = bench_fk()
        elif s == "check":
            results[s] = bench_check(mjx=mjx)
        elif s == "host":
            results[s] = bench_host()
        elif s == "dispatch":
            results[s] = bench_dispatch()
        elif s == "perception":
            results[s] = _optional("experiments.bench.perception", "bench_perception")()
        elif s == "voxelize":
            results[s] = _optional("experiments.bench.perception", "bench_voxelize")()
        elif s == "field":
            from experiments.bench.voxel_field import bench_voxel_field

            results[s] = bench_voxel_field(num_problems=1)["summary"]
        elif s == "train":
            results[s] = _optional("experiments.bench.train", "bench_train")()
        elif s == "sampler":
            fn = _optional("experiments.bench.sampler", "bench_sampler")
            results[s] = fn() if fn else "experiments.bench.sampler not available"
        print(f"[bench] {s} done in {time.perf_counter() - t0:.1f} s: {json.dumps(results[s], default=str)[:400]}",
              flush=True)
    return results


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", default=",".join(SECTIONS), help=f"comma-separated subset of {SECTIONS}")
    ap.add_argument("--mjx", action="store_true", help="also time MJX collision (minutes of compile on CPU)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="JSON path (default results/bench_<device>.json)")
    args = ap.parse_args(argv)
    sections = tuple(s for s in args.only.split(",") if s)
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        ap.error(f"unknown sections {bad}; allowed: {SECTIONS}")
    res = run(sections, args.mjx)
    tag = "gpu" if jax.devices()[0].platform in ("gpu", "cuda") else "cpu"
    out = args.out or pathlib.Path("results") / f"bench_{tag}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    prev = json.loads(out.read_text()) if out.exists() else {}
    prev.update(res)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(prev, indent=1, default=str))
    os.replace(tmp, out)
    print(f"[bench] wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
