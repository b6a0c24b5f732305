r"""Expert dataset: Bi-RRT (OMPL RRTConnect) demonstrations in random sphere scenes (or a weighted mix
of scene families), sharded.

    python -m experiments.data.make_data --out data/train --num-scenes 10000      # the full set (`make data`)
    python -m experiments.data.make_data --out data/demo --num-scenes 300 --shard-size 50
    python -m experiments.data.make_data --out data/train_mixed --num-scenes 20000 --families \
        spheres:0.4,bin:0.1,shelf:0.1,tabletop:0.1,tabletop_under:0.075,crate:0.075,cage:0.075,bookshelf:0.075

Mixed sets (``--families``): every shard holds scenes of one family (`shard_plan`: shares by weight,
interleaved), the family's own seeds from ``--seed-base`` (training range, below `TEST_SEED_BASE`),
problems by `sample_problem` with the family's goal regions or grasp targets and start mode; a
grasp's ``allowed_contacts`` go to the planner, the checks and the shard (``allowed_contacts``, JSON
per trajectory), beside ``start_kind``, ``demo_time`` / ``demo_cpu_time`` (s wall / s CPU of the
one-core worker: sample_problem + plan + check, failures excluded), ``family`` and
``num_surface_voxels`` (per scene, before the cut to ``n_max``). The card sums them per family.

For each seeded `spheres` scene: sample problems (start/goal collision-free, >= 1.5 rad apart), plan
with RRTConnect, simplify with OMPL's `simplifyMax` (shortcutting + smoothing, deterministic), resample
to T waypoints on the simplified polyline with the exact start and goal, and keep the trajectory
only if `check_paths` (0.01 rad segment resolution) says it is valid. Every failure is recorded
with its reason in the shard and the card.

Shards are independent tasks run by a pool of worker processes, one fresh process per shard (OMPL's
random generator is process-global; each shard's process seeds it once, with the shard's index), each written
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
    # (family, weight) pairs: with one family the shards hold its seeds [base, base + num_scenes) in
    # order (the original layout); with several, `shard_plan` gives each family a share of the shards
    families: tuple[tuple[str, float], ...] = ((SCENE_FAMILY, 1.0),)

    @property
    def num_shards(self) -> int:
        return -(-self.num_scenes // self.shard_size)


def shard_plan(cfg: DataConfig) -> list[tuple[str, int]]:
    """(family, index of the shard within its family) of every shard of a dataset.

    Each family gets round(weight / sum of weights * num_shards) shards (largest remainders, ties in
    the order given; a family with weight > 0 gets at least one), interleaved so that shard k of the
    whole set is the one whose family-local position (j + 0.5) / count is next: any prefix of the
    shards (a partial run) holds the families in about their weights. Family-local shard j holds the
    scene seeds ``seed_base + j * shard_size + [0, shard_size)``, so the families' seeds never depend on
    the other families' weights' rounding beyond their own shard count.
    """
    n = cfg.num_shards
    if len(cfg.families) == 1:
        return [(cfg.families[0][0], k) for k in range(n)]
    total = sum(w for _, w in cfg.families)
    exact = [w / total * n for _, w in cfg.families]
    counts = [max(1, int(e)) if w > 0 else 0 for e, (_, w) in zip(exact, cfg.families, strict=True)]
    order = sorted(range(len(exact)), key=lambda i: -(exact[i] - int(exact[i])))
    i = 0
    while sum(counts) < n:
        counts[order[i % len(order)]] += 1
        i += 1
    while sum(counts) > n:  # the at-least-one rule overshot: take from the largest
        counts[max(range(len(counts)), key=lambda c: counts[c])] -= 1
    keyed = [((j + 0.5) / c, f, (name, j)) for f, ((name, _), c) in enumerate(zip(cfg.families, counts, strict=True))
             for j in range(c)]
    return [item for _, _, item in sorted(keyed)]


def parse_families(text: str) -> tuple[tuple[str, float], ...]:
    """``spheres:0.4,bin:0.1,...`` -> (("spheres", 0.4), ("bin", 0.1), ...); a name alone weighs 1.

    Raises:
        ConfigurationError: an unknown family, a repeated one, or a weight that is not a number > 0.
    """
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.scene.generate import ALL_FAMILIES

    out: list[tuple[str, float]] = []
    for item in (t.strip() for t in text.split(",") if t.strip()):
        name, _, w = item.partition(":")
        if name not in ALL_FAMILIES:
            raise ConfigurationError(f"--families: unknown family {name!r}; allowed: {', '.join(ALL_FAMILIES)}")
        if name in (n for n, _ in out):
            raise ConfigurationError(f"--families: {name!r} given twice")
        try:
            weight = float(w) if w else 1.0
        except ValueError:
            raise ConfigurationError(f"--families: weight of {name!r} must be a number, got {w!r}") from None
        if not weight > 0 or weight != weight or weight == float("inf"):
            raise ConfigurationError(f"--families: weight of {name!r} must be a finite number > 0, got {w!r}")
        out.append((name, weight))
    if not out:
        raise ConfigurationError("--families: give at least one family")
    return tuple(out)


def shard_path(out: pathlib.Path, k: int) -> pathlib.Path:
    return out / f"shard_{k:05d}.npz"


def build_shard(cfg: DataConfig, k: int) -> dict[str, np.ndarray]:
    """Generate shard k: the scenes of its family (`shard_plan`), family-local shard j holding seeds
    ``seed_base + [j * shard_size, (j + 1) * shard_size)`` (with one family: k = j, the last shard cut
    at num_scenes)."""
    from ompl import util as ou

    from gadget_jax.check.host import HostChecker
    from gadget_jax.errors import PlanningError
    from gadget_jax.perception.voxels import DEFAULT_GRID, analytic_occupancy, occupancy_to_voxel_set, surface_mask
    from gadget_jax.planning.ompl import path_length, plan_ompl, resample_path
    from gadget_jax.planning.problems import sample_problem
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.generate import generate_scene_with_regions, start_mode

    ou.RNG.setSeed(1 + (cfg.seed_base + k) % (2**31 - 2))  # fresh process per shard (see module doc)
    robot = load_robot(cfg.robot)
    family, j = shard_plan(cfg)[k]
    first = j * cfg.shard_size
    stop = min(cfg.num_scenes, first + cfg.shard_size) if len(cfg.families) == 1 else first + cfg.shard_size
    seeds = list(range(cfg.seed_base + first, cfg.seed_base + stop))
    scenes, voxels, masks, num_surface = [], [], [], []
    rows: dict[str, list] = {key: [] for key in ("paths", "q_start", "q_goal", "scene_index", "plan_time",
                                                  "simplify_time", "num_checks", "raw_length", "path_length",
                                                  "demo_time", "demo_cpu_time", "allowed_contacts", "start_kind")}
    failures: list[str] = []
    for si, seed in enumerate(seeds):
        scene, targets = generate_scene_with_regions(family, seed)
        surface = surface_mask(analytic_occupancy(scene, DEFAULT_GRID))  # = scene_voxels, keeping the count
        num_surface.append(int(surface.sum()))
        vs = occupancy_to_voxel_set(surface, DEFAULT_GRID, cfg.n_max)
        scenes.append(json.dumps(scene.to_dict(), separators=(",", ":")))
        voxels.append(np.asarray(vs.points, np.float32))
        masks.append(np.asarray(vs.mask, bool))
        checker = HostChecker(robot, scene)
        for p in range(cfg.problems_per_scene):
            tag = f"scene {seed} problem {p}"
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                prob = sample_problem(robot, scene, seed * 1000 + p, targets, start=start_mode(family))
            except PlanningError as e:
                failures.append(f"{tag}: sample_problem: {e}")
                continue
            # a grasp's contacts hold for the whole path (the hand reaches the object at the goal)
            pc = HostChecker(robot, scene, prob.allowed_contacts) if prob.allowed_contacts else checker
            res = plan_ompl(robot, scene, prob.q_start, prob.q_goal, time_limit=cfg.time_limit, simplify=True,
                            allowed_contacts=prob.allowed_contacts, checker=pc)
            if not res.success:
                failures.append(f"{tag}: rrtconnect: {res.status} after {res.solve_time:.2f} s")
                continue
            path = resample_path(res.path, cfg.horizon).astype(np.float32)
            path[0], path[-1] = np.float32(prob.q_start), np.float32(prob.q_goal)
            if not pc.path_valid(path):
                failures.append(f"{tag}: resampled path invalid at {pc.resolution} rad")
                continue
            rows["demo_time"].append(time.perf_counter() - t0)
            rows["demo_cpu_time"].append(time.process_time() - c0)
            rows["allowed_contacts"].append(json.dumps([list(c) for c in prob.allowed_contacts]))
            rows["start_kind"].append(dict(prob.meta).get("start", "random"))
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
        "demo_time": np.asarray(rows["demo_time"], np.float64),  # s wall: sample_problem + plan + check
        "demo_cpu_time": np.asarray(rows["demo_cpu_time"], np.float64),  # s CPU of this process (one core)
        "allowed_contacts": np.asarray(rows["allowed_contacts"], dtype=str).reshape(-1),  # JSON per trajectory
        "start_kind": np.asarray(rows["start_kind"], dtype=str).reshape(-1),
        "family": np.asarray(family),
        "num_surface_voxels": np.asarray(num_surface, np.int64),  # per scene, before the cut to n_max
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
    from gadget_jax.check.device import check_paths
    from gadget_jax.scene.files import parse_scene

    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "verified" in out:
        return 0
    keep = np.ones(len(out["paths"]), bool)
    failures = out["failures"].tolist()
    contacts = out.get("allowed_contacts", np.full(len(keep), "[]"))
    for si in np.unique(out["scene_index"]):
        scene = parse_scene(json.loads(bytes(out["scene_json"][si])))
        scene_rows = np.nonzero(out["scene_index"] == si)[0]
        for pairs in sorted({str(contacts[r]) for r in scene_rows}):  # one check per set of allowed contacts
            rows = np.asarray([r for r in scene_rows if str(contacts[r]) == pairs])
            allowed = tuple(tuple(p) for p in json.loads(pairs))
            res = check_paths(robot, scene, out["paths"][rows], allowed_contacts=allowed)
            for r, ok, dmin in zip(rows, res.valid, res.min_distance):
                if not ok:
                    keep[r] = False
                    failures.append(f"scene {out['scene_seed'][si]}: check_paths rejected the path (min distance {dmin:.5f} m)")
    for key in PER_TRAJECTORY:
        if key in out:  # shards made before demo_time / allowed_contacts / start_kind lack them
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
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.scene.files import parse_scene

    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    if "voxels" in out:
        return False
    sets = [scene_voxels(parse_scene(json.loads(bytes(sj))), n_max=n_max) for sj in out["scene_json"]]
    out["voxels"] = np.asarray([np.asarray(v.points, np.float32) for v in sets], np.float32)
    out["voxel_mask"] = np.asarray([np.asarray(v.mask, bool) for v in sets], bool)
    _write_atomic_npz(path, out)
    return True


def voxel_stats(families: list[str], num: int, seed_base: int = TRAIN_SEED_BASE,
                n_max: int = DataConfig.n_max) -> dict:
    """Surface voxels per scene (`gadget_jax.perception.voxels.surface_mask` of the analytic occupancy on the
    default grid, what `scene_voxels` packs before cutting to `n_max`) of scene seeds
    ``seed_base + [0, num)`` of each family: median, p95, max, and how many scenes exceed `n_max`."""
    from gadget_jax.perception.voxels import DEFAULT_GRID, analytic_occupancy, surface_mask
    from gadget_jax.scene.generate import generate_scene

    out = {"grid": dataclasses.asdict(DEFAULT_GRID), "n_max": n_max, "scenes_per_family": num,
           "first_seed": seed_base, "machine": cpu_description(), "families": {}}
    for family in families:
        counts = np.asarray([int(surface_mask(analytic_occupancy(generate_scene(family, seed_base + i))).sum())
                             for i in range(num)])
        out["families"][family] = {"median": float(np.median(counts)), "p95": float(np.percentile(counts, 95)),
                                   "max": int(counts.max()), "min": int(counts.min()),
                                   "over_n_max": int((counts > n_max).sum())}
    return out


PER_TRAJECTORY = ("paths", "q_start", "q_goal", "scene_index", "plan_time", "simplify_time", "num_checks",
                  "raw_length", "path_length", "demo_time", "demo_cpu_time", "allowed_contacts", "start_kind")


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
    per_family: dict[str, dict[str, list]] = {}
    shards = sorted(out.glob("shard_*.npz"))
    for f in shards:
        with np.load(f, allow_pickle=False) as z:
            n_traj += len(z["paths"])
            lengths += z["path_length"].tolist()
            plan_t += z["plan_time"].tolist()
            simp_t += z["simplify_time"].tolist()
            checks += z["num_checks"].tolist()
            fam = per_family.setdefault(str(z["family"]) if "family" in z.files else SCENE_FAMILY,
                                        {k: [] for k in ("demo_time", "demo_cpu_time", "plan_time", "surface", "starts",
                                                         "failures")})
            fam["plan_time"] += z["plan_time"].tolist()
            fam["demo_time"] += z["demo_time"].tolist() if "demo_time" in z.files else []
            fam["demo_cpu_time"] += z["demo_cpu_time"].tolist() if "demo_cpu_time" in z.files else []
            fam["surface"] += z["num_surface_voxels"].tolist() if "num_surface_voxels" in z.files else []
            fam["starts"] += z["start_kind"].tolist() if "start_kind" in z.files else []
            fam["failures"] += z["failures"].tolist()
            for msg in z["failures"].tolist():
                n_fail += 1
                key = msg.split(": ", 1)[1].split(":")[0] if ": " in msg else msg
                key = key.split(" (")[0]  # "check_paths rejected the path (min distance ...)": one reason
                reasons[key] = reasons.get(key, 0) + 1
    attempted = n_traj + n_fail

    def stats(v):
        return {"mean": float(np.mean(v)), "std": float(np.std(v)), "p50": float(np.median(v)),
                "p95": float(np.percentile(v, 95)), "min": float(np.min(v)), "max": float(np.max(v))} if v else None

    families = {}
    for name, v in per_family.items():
        ok = len(v["plan_time"])
        families[name] = {
            "trajectories": ok, "failures": len(v["failures"]),
            "starts": {k: v["starts"].count(k) for k in sorted(set(v["starts"]))},
            # s per kept demonstration on one core: sample_problem + RRTConnect + simplify + check
            "demo_time_s": stats(v["demo_time"]),
            "demo_cpu_time_s": stats(v["demo_cpu_time"]),
            "rrtconnect_solve_time_s": stats(v["plan_time"]),
            "surface_voxels_per_scene": stats(v["surface"]),  # before the cut to n_max (scene_voxels)
            "scenes_over_n_max": int(np.sum(np.asarray(v["surface"]) > cfg.n_max)) if v["surface"] else None}
    card = {
        "name": out.name, "command": command, "config": dataclasses.asdict(cfg),
        "scene_family": SCENE_FAMILY if len(cfg.families) == 1 and cfg.families[0][0] == SCENE_FAMILY else "mixed",
        "families": families,
        "shard_families": [f for f, _ in shard_plan(cfg)],
        "shards_present": len(shards), "shards_expected": cfg.num_shards,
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
    from gadget_jax.robot.arm import load_robot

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
    ap.add_argument("--families", type=str, default=None,
                    help="mixed set: family:weight,... e.g. spheres:0.4,bin:0.1,shelf:0.1,tabletop:0.1,"
                         "tabletop_under:0.075,crate:0.075,cage:0.075,bookshelf:0.075 (default: spheres only)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--shards", type=str, default=None,
                    help="build only shards START:STOP (to split one dataset between machines)")
    ap.add_argument("--strip-to", type=pathlib.Path, default=None,
                    help="only copy the existing shards without voxels into this folder (for transport)")
    ap.add_argument("--restore-voxels", action="store_true",
                    help="only recompute the voxels of stripped shards in --out")
    ap.add_argument("--voxel-stats", type=int, default=None, metavar="N",
                    help="only print surface-voxel counts (default grid, before the cut to n_max) of the first N "
                         "training scenes of each family in --families (default: all families), as JSON")
    args = ap.parse_args(argv)
    if args.voxel_stats is not None:
        from gadget_jax.errors import ConfigurationError
        from gadget_jax.scene.generate import ALL_FAMILIES

        try:
            names = [f for f, _ in parse_families(args.families)] if args.families else list(ALL_FAMILIES)
        except ConfigurationError as e:
            ap.error(str(e))
        print(json.dumps(voxel_stats(names, args.voxel_stats, args.seed_base), indent=1))
        return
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
    families = DataConfig.families
    if args.families is not None:
        from gadget_jax.errors import ConfigurationError

        try:
            families = parse_families(args.families)
        except ConfigurationError as e:
            ap.error(str(e))
    cfg = DataConfig(num_scenes=args.num_scenes, problems_per_scene=args.problems_per_scene,
                     shard_size=args.shard_size, horizon=args.horizon, time_limit=args.time_limit,
                     seed_base=args.seed_base, families=families)
    # the highest scene seed of any family (each family counts its own seeds from seed_base)
    top = args.seed_base + (args.num_scenes if len(families) == 1 else
                            max(j + 1 for _, j in shard_plan(cfg)) * args.shard_size)
    if args.seed_base < 0 or args.seed_base < TEST_SEED_BASE < top:
        ap.error(f"training scene seeds must stay below {TEST_SEED_BASE} (reserved for the test sets)")
    shards = None
    if args.shards:
        try:
            a, b = (int(v) for v in args.shards.split(":"))
        except ValueError:
            ap.error(f"--shards must be START:STOP, got {args.shards!r}")
        shards = range(a, b)
    card = run(cfg, args.out, max(1, args.workers), "python -m experiments.data.make_data " + " ".join(argv or sys.argv[1:]),
               shards)
    print(json.dumps({k: card[k] for k in ("trajectories", "failures", "failure_rate", "shards_present")}))


if __name__ == "__main__":
    main()
