"""Expert dataset: Bi-RRT (OMPL RRTConnect) demonstrations in random sphere scenes, sharded.

    python -m experiments.make_data --out data/train --num-scenes 10000      # the full set (`make data`)
    python -m experiments.make_data --out data/demo --num-scenes 300 --shard-size 50

For each seeded `spheres` scene: sample problems (start/goal collision-free, >= 1.5 rad apart), plan
with RRTConnect, simplify with OMPL's `simplifyMax` (shortcutting + smoothing, deterministic), resample
to T waypoints on the simplified polyline with the exact start and goal, and keep the trajectory
only if `check_paths` (0.01 rad segment resolution) says it is valid. Every failure is recorded
with its reason in the shard and the card.

Shards are independent tasks run by a pool of worker processes, one fresh process per shard (OMPL's
random generator is process-global and can be seeded only before first use), each written
atomically (temp file + rename). A rerun skips shards that exist, so a killed run resumes at the
next missing shard; the same arguments give identical shard arrays, apart from the measured
timings (`plan_time`, `simplify_time`, and the seconds quoted in timeout failure messages).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import pathlib
import sys
import time

import numpy as np

from experiments.machine import cpu_description

SCENE_FAMILY = "spheres"
TRAIN_SEED_BASE = 0  # scene seeds [base, base + num_scenes); test sets use seeds >= TEST_SEED_BASE
TEST_SEED_BASE = 10_000_000


@dataclasses.dataclass(frozen=True)
class DataConfig:
    robot: str = "panda"
    num_scenes: int = 10_000
    problems_per_scene: int = 1
    shard_size: int = 100  # scenes per shard
    horizon: int = 64  # waypoints per trajectory
    time_limit: float = 5.0  # s, RRTConnect budget per problem
    seed_base: int = TRAIN_SEED_BASE
    n_max: int = 1024  # voxels per scene (VoxelSet padding)

    @property
    def num_shards(self) -> int:
        return -(-self.num_scenes // self.shard_size)


def shard_path(out: pathlib.Path, k: int) -> pathlib.Path:
    return out / f"shard_{k:05d}.npz"


def build_shard(cfg: DataConfig, k: int) -> dict[str, np.ndarray]:
    """Generate shard k: scenes [k * shard_size, (k + 1) * shard_size) of the config's seed range."""
    from ompl import util as ou

    from gadget_jax.collision import HostChecker
    from gadget_jax.errors import PlanningError
    from gadget_jax.planners import path_length, plan_ompl, resample_path
    from gadget_jax.problems import sample_problem
    from gadget_jax.robot import load_robot
    from gadget_jax.scenegen import generate_scene
    from gadget_jax.voxels import scene_voxels

    ou.RNG.setSeed(1 + (cfg.seed_base + k) % (2**31 - 2))  # fresh process per shard (see module doc)
    robot = load_robot(cfg.robot)
    first = k * cfg.shard_size
    seeds = list(range(cfg.seed_base + first, cfg.seed_base + min(cfg.num_scenes, first + cfg.shard_size)))
    scenes, voxels, masks = [], [], []
    rows: dict[str, list] = {key: [] for key in ("paths", "q_start", "q_goal", "scene_index", "plan_time",
                                                  "simplify_time", "num_checks", "raw_length", "path_length")}
    failures: list[str] = []
    for si, seed in enumerate(seeds):
        scene = generate_scene(SCENE_FAMILY, seed)
        vs = scene_voxels(scene, n_max=cfg.n_max)
        scenes.append(json.dumps(scene.to_dict(), separators=(",", ":")))
        voxels.append(np.asarray(vs.points, np.float32))
        masks.append(np.asarray(vs.mask, bool))
        checker = HostChecker(robot, scene)
        for p in range(cfg.problems_per_scene):
            tag = f"scene {seed} problem {p}"
            try:
                prob = sample_problem(robot, scene, seed * 1000 + p)
            except PlanningError as e:
                failures.append(f"{tag}: sample_problem: {e}")
                continue
            res = plan_ompl(robot, scene, prob.q_start, prob.q_goal, time_limit=cfg.time_limit, simplify=True,
                            checker=checker)
            if not res.success:
                failures.append(f"{tag}: rrtconnect: {res.status} after {res.solve_time:.2f} s")
                continue
            path = resample_path(res.path, cfg.horizon).astype(np.float32)
            path[0], path[-1] = np.float32(prob.q_start), np.float32(prob.q_goal)
            if not checker.path_valid(path):
                failures.append(f"{tag}: resampled path invalid at {checker.resolution} rad")
                continue
            rows["paths"].append(path)
            rows["q_start"].append(np.asarray(prob.q_start, np.float32))
            rows["q_goal"].append(np.asarray(prob.q_goal, np.float32))
            rows["scene_index"].append(si)
            rows["plan_time"].append(res.solve_time)
            rows["simplify_time"].append(res.simplify_time)
            rows["num_checks"].append(res.num_checks)
            rows["raw_length"].append(res.path_length)
            rows["path_length"].append(path_length(path))
    dof = robot.dof
    out = {
        "paths": np.asarray(rows["paths"], np.float32).reshape(-1, cfg.horizon, dof),
        "q_start": np.asarray(rows["q_start"], np.float32).reshape(-1, dof),
        "q_goal": np.asarray(rows["q_goal"], np.float32).reshape(-1, dof),
        "scene_index": np.asarray(rows["scene_index"], np.int32),
        "plan_time": np.asarray(rows["plan_time"], np.float64),
        "simplify_time": np.asarray(rows["simplify_time"], np.float64),
        "num_checks": np.asarray(rows["num_checks"], np.int64),
        "raw_length": np.asarray(rows["raw_length"], np.float64),
        "path_length": np.asarray(rows["path_length"], np.float64),
        "voxels": np.asarray(voxels, np.float32),
        "voxel_mask": np.asarray(masks, bool),
        "scene_seed": np.asarray(seeds, np.int64),
        "scene_json": np.char.encode(np.asarray(scenes), "utf-8"),  # fixed-width UTF-8 bytes
    }
    out["failures"] = np.asarray(failures, dtype=str)
    return out


def verify_shard(path: pathlib.Path, robot) -> int:
    """Re-check every trajectory of a shard with the JAX `check_paths` (0.01 rad); drop (and record)
    any it rejects by rewriting the shard atomically. Returns the number dropped."""
    from gadget_jax.collision import check_paths
    from gadget_jax.scene import parse_scene

    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "verified" in out:
        return 0
    keep = np.ones(len(out["paths"]), bool)
    failures = out["failures"].tolist()
    for si in np.unique(out["scene_index"]):
        rows = np.nonzero(out["scene_index"] == si)[0]
        scene = parse_scene(json.loads(bytes(out["scene_json"][si])))
        res = check_paths(robot, scene, out["paths"][rows])
        for r, ok, dmin in zip(rows, res.valid, res.min_distance):
            if not ok:
                keep[r] = False
                failures.append(f"scene {out['scene_seed'][si]}: check_paths rejected the path (min distance {dmin:.5f} m)")
    for key in PER_TRAJECTORY:
        out[key] = out[key][keep]
    out["failures"] = np.asarray(failures, dtype=str)
    out["verified"] = np.asarray(True)
    _write_atomic_npz(path, out)
    return int((~keep).sum())


def strip_voxels(src: pathlib.Path, dst: pathlib.Path) -> None:
    """Copy a shard without its voxel arrays (a fraction of the size, for moving data between
    machines); `restore_voxels` recomputes them bit-exactly from the stored scenes."""
    with np.load(src, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files if k not in ("voxels", "voxel_mask")}
    _write_atomic_npz(dst, out)


def restore_voxels(path: pathlib.Path, n_max: int) -> bool:
    """Recompute `voxels`/`voxel_mask` of a stripped shard from its `scene_json` (analytic
    voxelisation, deterministic). Returns False if the shard already had them."""
    from gadget_jax.scene import parse_scene
    from gadget_jax.voxels import scene_voxels

    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "voxels" in out:
        return False
    sets = [scene_voxels(parse_scene(json.loads(bytes(sj))), n_max=n_max) for sj in out["scene_json"]]
    out["voxels"] = np.asarray([np.asarray(v.points, np.float32) for v in sets], np.float32)
    out["voxel_mask"] = np.asarray([np.asarray(v.mask, bool) for v in sets], bool)
    _write_atomic_npz(path, out)
    return True


PER_TRAJECTORY = ("paths", "q_start", "q_goal", "scene_index", "plan_time", "simplify_time", "num_checks",
                  "raw_length", "path_length")


def _write_atomic_npz(path: pathlib.Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _task(args: tuple[DataConfig, int, str]) -> tuple[int, float]:
    cfg, k, out = args
    t0 = time.perf_counter()
    arrays = build_shard(cfg, k)
    _write_atomic_npz(shard_path(pathlib.Path(out), k), arrays)
    return k, time.perf_counter() - t0


def write_card(cfg: DataConfig, out: pathlib.Path, wall_time: float | None, command: str) -> dict:
    """Summarise the shards in `out` into `dataset.json` (counts, failures, timings, lengths)."""
    n_traj, n_fail, reasons = 0, 0, {}
    lengths, plan_t, simp_t, checks = [], [], [], []
    shards = sorted(out.glob("shard_*.npz"))
    for f in shards:
        with np.load(f, allow_pickle=False) as z:
            n_traj += len(z["paths"])
            lengths += z["path_length"].tolist()
            plan_t += z["plan_time"].tolist()
            simp_t += z["simplify_time"].tolist()
            checks += z["num_checks"].tolist()
            for msg in z["failures"].tolist():
                n_fail += 1
                key = msg.split(": ", 1)[1].split(":")[0] if ": " in msg else msg
                key = key.split(" (")[0]  # "check_paths rejected the path (min distance ...)": one reason
                reasons[key] = reasons.get(key, 0) + 1
    attempted = n_traj + n_fail

    def stats(v):
        return {"mean": float(np.mean(v)), "std": float(np.std(v)), "p50": float(np.median(v)),
                "p95": float(np.percentile(v, 95)), "min": float(np.min(v)), "max": float(np.max(v))} if v else None

    card = {
        "name": out.name, "command": command, "config": dataclasses.asdict(cfg),
        "scene_family": SCENE_FAMILY, "shards_present": len(shards), "shards_expected": cfg.num_shards,
        "trajectories": n_traj, "problems_attempted": attempted, "failures": n_fail,
        "failure_rate": n_fail / attempted if attempted else None, "failure_reasons": reasons,
        "path_length_rad": stats(lengths), "rrtconnect_solve_time_s": stats(plan_t),
        "simplify_time_s": stats(simp_t), "validity_checks_per_problem": stats(checks),
        "generation_wall_time_s_last_run": wall_time, "machine": cpu_description(),
    }
    tmp = out / ".dataset.json.tmp"
    tmp.write_text(json.dumps(card, indent=1))
    os.replace(tmp, out / "dataset.json")
    return card


def run(cfg: DataConfig, out: pathlib.Path, workers: int, command: str, shards: range | None = None) -> dict:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    wanted = range(cfg.num_shards) if shards is None else shards
    todo = [k for k in wanted if k < cfg.num_shards and not shard_path(out, k).exists()]
    print(f"{out}: {cfg.num_shards} shards of {cfg.shard_size} scenes, {len(todo)} to build, {workers} workers",
          flush=True)
    t0 = time.perf_counter()
    if todo:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers, maxtasksperchild=1) as pool, tqdm(total=len(todo), unit="shard", file=sys.stdout) as bar:
            for k, dt in pool.imap_unordered(_task, [(cfg, k, str(out)) for k in todo]):
                bar.set_postfix_str(f"shard {k} {dt:.0f}s")
                bar.update()
    wall = time.perf_counter() - t0 if todo else None
    from gadget_jax.robot import load_robot

    robot = load_robot(cfg.robot)
    present = [k for k in range(cfg.num_shards) if shard_path(out, k).exists()]
    dropped = sum(verify_shard(shard_path(out, k), robot) for k in tqdm(present, desc="verify", unit="shard",
                                                                       file=sys.stdout))
    print(f"check_paths verification dropped {dropped} trajectories", flush=True)
    return write_card(cfg, out, wall, command)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Generate the Bi-RRT expert dataset (sharded, resumable).")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("data/train"))
    ap.add_argument("--num-scenes", type=int, default=DataConfig.num_scenes)
    ap.add_argument("--problems-per-scene", type=int, default=DataConfig.problems_per_scene)
    ap.add_argument("--shard-size", type=int, default=DataConfig.shard_size)
    ap.add_argument("--horizon", type=int, default=DataConfig.horizon)
    ap.add_argument("--time-limit", type=float, default=DataConfig.time_limit)
    ap.add_argument("--seed-base", type=int, default=DataConfig.seed_base)
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--shards", type=str, default=None,
                    help="build only shards START:STOP (to split one dataset between machines)")
    ap.add_argument("--strip-to", type=pathlib.Path, default=None,
                    help="only copy the existing shards without voxels into this folder (for transport)")
    ap.add_argument("--restore-voxels", action="store_true",
                    help="only recompute the voxels of stripped shards in --out")
    args = ap.parse_args(argv)
    if args.strip_to is not None:
        args.strip_to.mkdir(parents=True, exist_ok=True)
        for f in sorted(args.out.glob("shard_*.npz")):
            strip_voxels(f, args.strip_to / f.name)
        return
    if args.restore_voxels:
        files = sorted(args.out.glob("shard_*.npz"))
        t0 = time.perf_counter()
        if args.workers > 1 and len(files) > 1:
            with mp.get_context("spawn").Pool(min(args.workers, len(files))) as pool:
                n = sum(pool.starmap(restore_voxels, [(f, DataConfig.n_max) for f in files]))
        else:
            n = sum(restore_voxels(f, DataConfig.n_max) for f in files)
        print(f"restored voxels in {n} of {len(files)} shards in {time.perf_counter() - t0:.1f} s")
        return
    if args.num_scenes < 1 or args.shard_size < 1 or args.problems_per_scene < 1 or args.horizon < 2:
        ap.error("--num-scenes, --shard-size, --problems-per-scene must be >= 1 and --horizon >= 2")
    if args.seed_base + args.num_scenes > TEST_SEED_BASE and args.seed_base < TEST_SEED_BASE:
        ap.error(f"training scene seeds must stay below {TEST_SEED_BASE} (reserved for the test sets)")
    cfg = DataConfig(num_scenes=args.num_scenes, problems_per_scene=args.problems_per_scene,
                     shard_size=args.shard_size, horizon=args.horizon, time_limit=args.time_limit,
                     seed_base=args.seed_base)
    shards = None
    if args.shards:
        try:
            a, b = (int(v) for v in args.shards.split(":"))
        except ValueError:
            ap.error(f"--shards must be START:STOP, got {args.shards!r}")
        shards = range(a, b)
    card = run(cfg, args.out, max(1, args.workers), "python -m experiments.make_data " + " ".join(argv or sys.argv[1:]),
               shards)
    print(json.dumps({k: card[k] for k in ("trajectories", "failures", "failure_rate", "shards_present")}))


if __name__ == "__main__":
    main()
