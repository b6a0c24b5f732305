"""Held-out evaluation problem sets, from scene seeds disjoint from training and from each other.

    python -m experiments.data.make_testsets --out data/testsets --n 1000                # all sets
    python -m experiments.data.make_testsets --out data/testsets --n 1000 --sets panda_bin --workers 2

Sets (`TEST_SETS`): ``spheres``, ``bin`` and ``shelf`` on the Panda, ``spheres`` on each of
gen3_7dof, gen3_6dof and ur5, and the task families ``tabletop``, ``tabletop_under``, ``crate``,
``cage``, ``bookshelf`` and ``composed`` on the Panda (grasp goals with ``allowed_contacts``; starts half random,
half ready-like, and for ``composed`` a third previous-grasp starts, `gadget_jax.scene.generate.start_mode`). One problem per scene. Set ``s`` draws scene seeds
``TEST_SEED_BASE + s.offset, +1, ...`` (training uses seeds below `TEST_SEED_BASE`; offsets are
1e6 apart so the sets never share a scene) and keeps the first `n` seeds for which
`sample_problem(robot, scene, scene_seed * 1000, regions)` succeeds (``scene_seed * 1000`` is
the problem seed `make_data` gives problem 0 of a scene). A seed where it raises `PlanningError` is
skipped and counted as a failure in the card.

Output, per set, ``<out>/<robot>_<family>.json.gz``: a gzip-compressed JSON list of problems (the `gadget_jax.scene`
problem format, compact, full float precision), each named ``<set>_<index>`` with ``meta``
(set, robot, family, scene_seed, problem_seed and, for bin/shelf, the goal region the goal TCP
lies in; for the task families the start kind, the grasp target, its object and approach). ``<out>/testsets.json`` is the card: counts, failures, timings, machine, file sizes and
hashes, and a verification of every problem (start/goal valid per `check_paths` and
`HostChecker` with the problem's allowed contacts, the start also without them, within limits,
>= `MIN_SEPARATION` apart, scenes regenerate from their seeds, goal TCP inside its region, or at
its grasp target inside the grasped object, with the z axis along the approach).

Work is split into chunks of `CHUNK` consecutive seeds, one task each for a pool of spawned
worker processes, written atomically to ``<out>/.work/<set>/chunk_XXXXX.json``. A rerun skips the
chunks that exist (so a killed run resumes) and the merge takes the first `n` successes in seed
order, so the output does not depend on the number of workers or on interruptions: the same
arguments give byte-identical problem files.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import hashlib
import inspect
import json
import math
import multiprocessing as mp
import os
import pathlib
import sys
import time
from typing import Any

import numpy as np

from experiments.data.make_data import TEST_SEED_BASE
from experiments.machine import cpu_description

CHUNK = 50  # seeds per task
MAX_SEEDS_FACTOR = 20  # give up on a set after n * this seeds (e.g. a family its arm cannot reach)
_CHUNK_VERSION = 1  # bump when the generation rule changes: chunks of another version are rebuilt


@dataclasses.dataclass(frozen=True)
class TestSet:
    """One held-out problem set: an arm, a scene family and its seed offset above `TEST_SEED_BASE`."""

    robot: str
    family: str
    offset: int

    @property
    def name(self) -> str:
        return f"{self.robot}_{self.family}"

    @property
    def seed_base(self) -> int:
        return TEST_SEED_BASE + self.offset


TEST_SETS: dict[str, TestSet] = {s.name: s for s in (
    TestSet("panda", "spheres", 0),
    TestSet("panda", "bin", 1_000_000),
    TestSet("panda", "shelf", 2_000_000),
    TestSet("gen3_7dof", "spheres", 3_000_000),
    TestSet("gen3_6dof", "spheres", 4_000_000),
    TestSet("ur5", "spheres", 5_000_000),
    # the task families (grasp goals): 16,000,000-19,999,999 and 30,000,000+ (the validation
    # sets hold 20,000,000-29,999,999)
    TestSet("panda", "tabletop", 6_000_000),
    TestSet("panda", "tabletop_under", 7_000_000),
    TestSet("panda", "crate", 8_000_000),
    TestSet("panda", "cage", 9_000_000),
    TestSet("panda", "bookshelf", 20_000_000),
    TestSet("panda", "composed", 21_000_000),  # gadget_jax.scene.compose: furniture and clutter, grasps inside enclosures
)}


def problem_seed(scene_seed: int) -> int:
    """The `sample_problem` seed of a scene's (only) problem, as `make_data` seeds problem 0."""
    return scene_seed * 1000


def chunk_path(out: pathlib.Path, ts: TestSet, k: int) -> pathlib.Path:
    return out / ".work" / ts.name / f"chunk_{k:05d}.json"


# ---------------------------------------------------------------------------------------------
# Worker side

_ROBOTS: dict[str, Any] = {}  # per worker process: robots load once (MJX put_model is slow)


def _robot(name: str):
    from gadget_jax.robot.arm import load_robot

    if name not in _ROBOTS:
        _ROBOTS[name] = load_robot(name)
    return _ROBOTS[name]


def _tcp_position(robot, q: np.ndarray) -> np.ndarray:
    """TCP position (3,) m by MuJoCo's C kinematics (host side, cheap per call)."""
    import mujoco

    data = mujoco.MjData(robot.mj_model)
    data.qpos[:] = q
    mujoco.mj_kinematics(robot.mj_model, data)
    return data.site_xpos[robot.tcp_site_id].copy()


def build_chunk(ts: TestSet, k: int) -> dict[str, Any]:
    """Sample the problems of chunk k: scene seeds ``seed_base + [k * CHUNK, (k + 1) * CHUNK)``.

    Returns:
        ``{"version", "set", "robot", "family", "first_seed", "stop_seed", "problems", "failures",
        "time_s"}``; problems are problem dicts without a name (given at merge), failures
        ``{"scene_seed", "reason"}``.
    """
    from gadget_jax.errors import PlanningError
    from gadget_jax.planning.problems import sample_problem
    from gadget_jax.scene.generate import GoalRegion, generate_scene_with_regions, start_mode

    t0 = time.perf_counter()
    robot = _robot(ts.robot)
    first = ts.seed_base + k * CHUNK
    problems, failures = [], []
    for seed in range(first, first + CHUNK):
        scene, regions = generate_scene_with_regions(ts.family, seed)
        meta: dict[str, Any] = {"set": ts.name, "robot": ts.robot, "family": ts.family, "scene_seed": seed,
                                "problem_seed": problem_seed(seed)}
        try:
            prob = sample_problem(robot, scene, problem_seed(seed), regions, start=start_mode(ts.family))
        except PlanningError as e:
            failures.append({"scene_seed": seed, "reason": f"sample_problem: {e}"})
            continue
        meta.update(dict(prob.meta))  # start kind and grasp (task families)
        if regions and isinstance(regions[0], GoalRegion):
            tcp = _tcp_position(robot, np.asarray(prob.q_goal))
            inside = [r.name for r in regions if r.contains(_shrunk_to_tolerance(tcp, r))]
            meta["goal_region"] = inside[0] if inside else None
        problems.append(dataclasses.replace(prob, meta=tuple(sorted(meta.items()))).to_dict())
    return {"version": _CHUNK_VERSION, "set": ts.name, "robot": ts.robot, "family": ts.family,
            "first_seed": first, "stop_seed": first + CHUNK, "problems": problems, "failures": failures,
            "time_s": time.perf_counter() - t0}


def _shrunk_to_tolerance(p: np.ndarray, region) -> np.ndarray:
    """Move p up to the IK position tolerance towards a region's centre, so that a TCP that IK put
    within tolerance of a target on the region's boundary counts as inside."""
    c = np.asarray(region.center, float)
    d = float(np.linalg.norm(p - c))
    return c if d <= IK_POS_TOL else p + (c - p) * (IK_POS_TOL / d)


def _task(args: tuple[TestSet, int, str]) -> tuple[str, int]:
    ts, k, out = args
    chunk = build_chunk(ts, k)
    _write_atomic(chunk_path(pathlib.Path(out), ts, k), json.dumps(chunk, separators=(",", ":")))
    return ts.name, k


def _write_atomic(path: pathlib.Path, text: str) -> None:
    _write_atomic_bytes(path, text.encode("utf-8"))


def _write_atomic_bytes(path: pathlib.Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _ik_default(name: str) -> float:
    from gadget_jax.robot.ik import solve_ik

    return float(inspect.signature(solve_ik).parameters[name].default)


IK_POS_TOL = _ik_default("pos_tol")  # m: the TCP is within this of its sampled target
IK_ROT_TOL = _ik_default("rot_tol")  # rad: and its frame within this rotation of the target frame


# ---------------------------------------------------------------------------------------------
# Main process: scheduling, merge, verification, card


def _load_chunk(out: pathlib.Path, ts: TestSet, k: int) -> dict[str, Any] | None:
    """A finished chunk, or None if it is missing, unreadable or from another version/set."""
    try:
        c = json.loads(chunk_path(out, ts, k).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    ok = (c.get("version") == _CHUNK_VERSION and c.get("set") == ts.name and c.get("robot") == ts.robot
          and c.get("family") == ts.family and c.get("first_seed") == ts.seed_base + k * CHUNK)
    return c if ok else None


def _progress(out: pathlib.Path, ts: TestSet, n: int) -> tuple[int, int, int]:
    """(number of leading chunks present, successes in them, seeds in them), stopping early once
    they hold n problems."""
    k = found = 0
    while found < n:
        c = _load_chunk(out, ts, k)
        if c is None:
            break
        found += len(c["problems"])
        k += 1
    return k, found, k * CHUNK


def _next_tasks(out: pathlib.Path, ts: TestSet, n: int) -> list[int]:
    """Chunks to build next so that (at the success rate seen so far) the set reaches n problems."""
    k, found, seeds = _progress(out, ts, n)
    if found >= n:
        return []
    if seeds >= n * MAX_SEEDS_FACTOR:
        raise RuntimeError(f"{ts.name}: only {found} problems in {seeds} seeds; giving up")
    rate = found / seeds if seeds else 1.0
    want = math.ceil((n - found) / max(rate, 0.05) / CHUNK)
    # chunks beyond the leading run may already exist (an earlier run's later chunks): skip them
    return [j for j in range(k, k + want) if _load_chunk(out, ts, j) is None]


def merge_set(out: pathlib.Path, ts: TestSet, n: int) -> dict[str, Any]:
    """Take the first n problems in seed order from the chunks and write ``<out>/<set>.json``.

    Returns:
        the set's card entry (counts, failures among the seeds used, seed range, CPU time).
    """
    from gadget_jax.scene.files import parse_problem

    problems, failures, cpu = [], [], 0.0
    k = 0
    while len(problems) < n:
        c = _load_chunk(out, ts, k)
        if c is None:
            raise RuntimeError(f"{ts.name}: chunk {k} missing while merging")
        cpu += c["time_s"]
        for p in c["problems"]:
            if len(problems) < n:
                problems.append(p)
        failures += c["failures"]
        k += 1
    # the failures among the seeds used: before the last kept problem's seed (a failure at the end of an
    # earlier chunk counts too)
    last_seed = problems[-1]["meta"]["scene_seed"] if problems else None
    failures = [f for f in failures if last_seed is not None and f["scene_seed"] < last_seed]
    named = []
    for i, d in enumerate(problems):
        named.append(dataclasses.replace(parse_problem(d), name=f"{ts.name}_{i:04d}").to_dict())
    # compact (one problem per line) and full precision: exact scenes and configurations, gzip-compressed
    # (2-4 MB of JSON a set; load_problems reads x.json.gz for x.json, and eval's set id is the content's)
    text = "[\n" + ",\n".join(json.dumps(d, separators=(",", ":")) for d in named) + "\n]\n"
    path = out / f"{ts.name}.json.gz"
    _write_atomic_bytes(path, gzip.compress(text.encode("utf-8"), compresslevel=9, mtime=0))
    path.with_name(path.name[:-3]).unlink(missing_ok=True)  # an uncompressed copy of an older run: one file a set
    reasons: dict[str, int] = {}
    for f in failures:
        reasons[f["reason"]] = reasons.get(f["reason"], 0) + 1
    data = path.read_bytes()
    return {"robot": ts.robot, "family": ts.family, "file": path.name, "problems": len(named),
            "first_seed": ts.seed_base, "last_seed": named[-1]["meta"]["scene_seed"] if named else None,
            "failures": len(failures), "failed_seeds": [f["scene_seed"] for f in failures],
            "failure_reasons": reasons, "sampling_cpu_time_s": round(cpu, 3), "bytes": len(data),
            "sha256": hashlib.sha256(data).hexdigest()}


def verify_set(path: pathlib.Path, ts: TestSet) -> dict[str, Any]:
    """Re-check every problem of a set file independently of how it was made.

    Checks: the file loads with `load_problems`; each scene regenerates exactly from its seed;
    start and goal are within limits (`validate_configs`), valid per `check_paths` (single
    waypoints) and `HostChecker`, and >= `MIN_SEPARATION` apart; for bin/shelf the goal TCP
    (`fk_tcp`) is within the IK tolerance of the region named in its meta, with its z axis within
    the IK rotation tolerance of the region's approach.

    Returns:
        counts of problems failing each check (all zero for a good set), and the worst values.
    """
    import jax
    import jax.numpy as jnp

    from gadget_jax.check.device import check_paths
    from gadget_jax.check.host import HostChecker
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.planning.problems import MIN_SEPARATION, grasp_contacts
    from gadget_jax.robot.arm import fk_tcp, validate_configs
    from gadget_jax.scene.arrays import quat_to_mat_np
    from gadget_jax.scene.files import load_problems
    from gadget_jax.scene.generate import GraspTarget, generate_scene_with_regions

    robot = _robot(ts.robot)
    tcp = jax.jit(lambda q: fk_tcp(robot, q))
    problems = load_problems(path)
    bad = {key: 0 for key in ("scene_mismatch", "out_of_limits", "check_paths_invalid", "host_checker_invalid",
                              "separation", "goal_outside_region", "approach_misaligned", "wrong_meta",
                              "start_touches", "wrong_contacts", "grasp_off_target", "tcp_outside_object")}
    min_sep, max_region_excess, max_angle, min_clearance = math.inf, 0.0, 0.0, math.inf
    max_target_error, touching, starts = 0.0, 0, {}
    for i, p in enumerate(problems):
        meta = dict(p.meta)
        if p.name != f"{ts.name}_{i:04d}" or meta.get("robot") != ts.robot or meta.get("family") != ts.family \
                or p.robot != ts.robot:
            bad["wrong_meta"] += 1
        scene, regions = generate_scene_with_regions(ts.family, int(meta["scene_seed"]))
        bad["scene_mismatch"] += scene != p.scene
        qs = np.asarray([p.q_start, p.q_goal])
        try:
            validate_configs(robot, qs)
        except ConfigurationError:
            bad["out_of_limits"] += 1
        res = check_paths(robot, p.scene, qs[:, None, :], allowed_contacts=p.allowed_contacts)
        bad["check_paths_invalid"] += not bool(np.all(res.valid))
        min_clearance = min(min_clearance, float(np.min(res.min_distance)))
        hc = HostChecker(robot, p.scene, p.allowed_contacts)
        bad["host_checker_invalid"] += not (hc.is_valid(qs[0]) and hc.is_valid(qs[1]))
        sep = float(np.linalg.norm(qs[1] - qs[0]))
        min_sep = min(min_sep, sep)
        bad["separation"] += sep < MIN_SEPARATION
        if "start" in meta:
            starts[meta["start"]] = starts.get(meta["start"], 0) + 1
        if regions and isinstance(regions[0], GraspTarget):
            strict = HostChecker(robot, p.scene)  # no contacts allowed
            bad["start_touches"] += not strict.is_valid(qs[0])
            touching += not strict.is_valid(qs[1])
            target = {g.name: g for g in regions}.get(meta.get("grasp"))
            if target is None or p.allowed_contacts != grasp_contacts(robot, target):
                bad["wrong_contacts"] += 1
                continue
            pos, rot = (np.asarray(a, np.float64) for a in tcp(jnp.asarray(p.q_goal, jnp.float32)))
            err = float(np.linalg.norm(pos - np.asarray(target.position)))
            max_target_error = max(max_target_error, err)
            bad["grasp_off_target"] += err > IK_POS_TOL + 1e-4
            obj = next(o for o in p.scene.obstacles if o.name == target.obstacle)
            bad["tcp_outside_object"] += _outside(obj, pos) > IK_POS_TOL + 1e-4
            angle = math.acos(float(np.clip(rot[:, 2] @ np.asarray(target.approach), -1.0, 1.0)))
            max_angle = max(max_angle, angle)
            bad["approach_misaligned"] += angle > IK_ROT_TOL + 1e-3
        elif regions:
            region = {r.name: r for r in regions}.get(meta.get("goal_region"))
            if region is None:
                bad["goal_outside_region"] += 1
                continue
            pos, rot = (np.asarray(a, np.float64) for a in tcp(jnp.asarray(p.q_goal, jnp.float32)))
            local = np.abs((pos - np.asarray(region.center)) @ quat_to_mat_np(region.quaternion))
            excess = float(np.max(local - np.asarray(region.half_extents)))
            max_region_excess = max(max_region_excess, excess)
            bad["goal_outside_region"] += excess > IK_POS_TOL + 1e-4  # + float32 FK rounding
            cos = float(np.clip(rot[:, 2] @ np.asarray(region.approach), -1.0, 1.0))
            angle = math.acos(cos)
            max_angle = max(max_angle, angle)
            bad["approach_misaligned"] += angle > IK_ROT_TOL + 1e-3
    out = {"problems": len(problems), "failed": bad, "ok": not any(bad.values()),
           "min_separation_rad": min_sep, "min_start_goal_clearance_m": min_clearance,
           "max_goal_outside_region_m": max_region_excess if ts.family in ("bin", "shelf") else None,
           "max_approach_angle_rad": max_angle if ts.family != "spheres" else None}
    if starts or touching or max_target_error:
        out.update({"starts": starts, "goals_touching_grasped_object": touching,
                    "max_grasp_tcp_error_m": max_target_error})
    return out


def _outside(o, p: np.ndarray) -> float:
    """Distance (m) of the point p (3,) outside an upright box or cylinder obstacle (0 inside)."""
    from gadget_jax.scene.arrays import quat_to_mat_np
    from gadget_jax.scene.primitives import Box

    local = (p - np.asarray(o.position)) @ quat_to_mat_np(o.quaternion)
    if isinstance(o, Box):
        return float(np.linalg.norm(np.maximum(np.abs(local) - np.asarray(o.half_extents), 0.0)))
    return float(math.hypot(max(math.hypot(local[0], local[1]) - o.radius, 0.0), max(abs(local[2]) - o.half_length, 0.0)))


def run(out: pathlib.Path, n: int, sets: list[TestSet], workers: int, command: str) -> dict[str, Any]:
    """Build (or resume) the chunks of `sets` until each has n problems, merge, verify, write the card."""
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    built = 0
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers) as pool:
        while True:
            todo = [(ts, k, str(out)) for ts in sets for k in _next_tasks(out, ts, n)]
            if not todo:
                break
            with tqdm(total=len(todo), unit="chunk", file=sys.stdout, desc=f"sampling ({CHUNK} seeds/chunk)") as bar:
                for name, k in pool.imap_unordered(_task, todo):
                    bar.set_postfix_str(f"{name} {k}")
                    bar.update()
            built += len(todo)
    wall = time.perf_counter() - t0
    card_path = out / "testsets.json"
    try:
        card = json.loads(card_path.read_text())
    except (OSError, json.JSONDecodeError):
        card = {}
    card.setdefault("sets", {})
    for ts in tqdm(sets, desc="merge + verify", unit="set", file=sys.stdout):
        entry = merge_set(out, ts, n)
        entry["verification"] = verify_set(out / entry["file"], ts)
        card["sets"][ts.name] = entry
    card.update({"command": command, "n": n, "test_seed_base": TEST_SEED_BASE, "chunk_seeds": CHUNK,
                 "chunks_built_last_run": built, "generation_wall_time_s_last_run": round(wall, 3),
                 "workers_last_run": workers, "machine": cpu_description()})
    card["sets"] = dict(sorted(card["sets"].items(), key=lambda kv: list(TEST_SETS).index(kv[0])))
    _write_atomic(card_path, json.dumps(card, indent=1) + "\n")
    return card


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Generate the held-out evaluation problem sets (resumable).")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("data/testsets"))
    ap.add_argument("--n", type=int, default=1000, help="problems per set")
    ap.add_argument("--sets", type=str, default=",".join(TEST_SETS),
                    help=f"comma-separated subset of {','.join(TEST_SETS)}")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = ap.parse_args(argv)
    names = [s for s in args.sets.split(",") if s]
    unknown = sorted(set(names) - set(TEST_SETS))
    if unknown or not names:
        ap.error(f"unknown sets {unknown}; allowed: {','.join(TEST_SETS)}")
    if args.n < 1:
        ap.error("--n must be >= 1")
    card = run(args.out, args.n, [TEST_SETS[s] for s in names], max(1, args.workers),
               "python -m experiments.data.make_testsets " + " ".join(argv if argv is not None else sys.argv[1:]))
    summary = {s: {k: card["sets"][s][k] for k in ("problems", "failures", "bytes")} | {"ok": card["sets"][s]["verification"]["ok"]}
               for s in names}
    print(json.dumps(summary, indent=1))
    if not all(v["ok"] for v in summary.values()):
        sys.exit("verification failed: see " + str(args.out / "testsets.json"))


if __name__ == "__main__":
    main()
