"""Which twin resolution and occupancy rule for the scan -> twin -> plan pipeline, measured on the VALIDATION sets.

    python -m experiments.studies.pipeline_resolution --round 1 --n 10        # round 1: 10 val problems a family, D435
    python -m experiments.studies.pipeline_resolution --round 2 --n 10        # round 2 (the default)
    python -m experiments.studies.pipeline_resolution --n 2 --out /tmp/res    # smoke

For every validation problem (`data/valsets/panda_<family>.json`, the first ``--n``) the fixed camera rig
(`perception.cameras.DEFAULT_RIG`, 8 ring cameras + 1 overhead, 320 x 240) images the scene with the D435 depth
noise (`perception.noise.D435`, key `fold_in(key(--seed), problem index)`; ``--no-noise``: clean), and each
candidate twin is built from the same images: the carve on `twin_grid(voxel_size)` and the occupancy rule with its
``min_hits`` (`perception.occupancy.TwinConfig`, unseen space free; the carve's time counts in the first candidate
of its voxel size only), less the grasp target's voxels where the problem allows
the hand to touch it (the target's analytic voxels grown by `occupancy.TARGET_MARGIN`, `occupancy.target_voxels`). Per
candidate it records: whether the start and the goal are valid on the twin (the voxel cubes, `HostChecker`);
over `NUM_RANDOM` random configurations (uniform in the joint limits, one seed per problem) the share the twin
calls free that collide with the true scene (false free) and the share collision-free on the true scene the
twin calls blocked (false blocked); the obstacle voxels; and on shelves, per compartment, whether its interior
less `PROBE_CLEARANCE` from every true wall (sampled every 5 mm) is free in the twin.

Round 2 adds ``frames``: 8 frames a camera and their per-pixel median (`noise.median_depth`, a depth camera's temporal
filter), and the false free share against the true scene less the grasp targets (the twin leaves the targets out
by design, so a configuration through a target counts as false free in round 1's figure).

Round 3 adds a close look: the end-effector camera (`perception.twin.ee_camera`, the D435 noise) at `twin.CLOSE_VIEWS`
configurations looking at the goal's TCP (and, for the ``goal+start`` candidates, at the start's), each valid on the
true scene (`twin.scan_configurations`), carved on the twin's grid and merged into the rig's twin (2 cm, `RIG_VOXEL`;
on a 1 cm twin its voxels refined, `occupancy.refine_occupancy`) by `perception.occupancy.fuse_close_scan` with the
candidate's ``guard``.

Records: ``--out``/records[_clean][_r2|_r3].jsonl (one per problem, appended: a rerun resumes), tables table[...].md.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

from gadget_jax.scene.files import atomic_write_text

OUT = pathlib.Path("results/studies/pipeline_resolution")
FAMILIES = ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf")
# (voxel size, rule, min_hits, frames a camera): round 1, then round 2 (docs/studies.md: each rule written before its runs)
ROUNDS = {1: [(vs, rule, min_hits, 1) for min_hits in (1, 2) for vs in (0.03, 0.02, 0.015) for rule in ("hits", "log_odds")],
          2: [(vs, rule, 2, frames) for frames in (1, 8) for vs in (0.02, 0.015) for rule in ("hits", "log_odds")],
          3: [(0.02, "hits", 2, 1, "rig", 0)] + [(vs, "hits", 2, 1, views, guard) for vs in (0.02, 0.01)
                                                  for views in ("goal", "goal+start") for guard in (0, 1)]}
RIG_VOXEL = 0.02  # m: round 3's rig twin (round 2's choice); a finer candidate refines it (`occupancy.refine_occupancy`)
SCANS = ("rig", "goal", "goal+start")  # round 3's views, fewest first (its tie rule)

NUM_RANDOM = 300
PROBE_CLEARANCES = (0.02, 0.03)  # m: a compartment is kept if its interior this far from the true walls is free


def candidate(c) -> tuple:
    """A candidate (a ROUNDS entry, or a record's candidate dict) as (voxel, rule, min_hits, frames, scan, guard)."""
    if isinstance(c, dict):
        return (c["voxel_size"], c["rule"], c["min_hits"], c.get("frames", 1), c.get("scan", "rig"), c.get("guard", 0))
    return tuple(c) + (("rig", 0) if len(c) == 4 else ())


def compartment_probe(region, clearance: float, spacing: float = 0.005) -> np.ndarray:
    """(K, 3) points of a shelf compartment's interior at least `clearance` from its true walls (the region box
    grown back by the generator's `REGION_MARGIN`, less `clearance`; the open front is shrunk too)."""
    from gadget_jax.scene.arrays import quat_to_mat_np
    from gadget_jax.scene.generate import REGION_MARGIN

    half = np.asarray(region.half_extents) + REGION_MARGIN - clearance
    axes = [np.arange(-h, h + 1e-9, spacing) if h > 0 else np.zeros(1) for h in half]
    local = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return np.asarray(region.center) + local @ quat_to_mat_np(region.quaternion).T


def points_in(occ: np.ndarray, grid, points: np.ndarray) -> np.ndarray:
    idx, inside = grid.index(points)
    out = np.zeros(len(points), bool)
    out[inside] = occ[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    return out


def close_carve(robot, prob, views: str, grid, true_hc, key, noise):
    """`perception.twin.close_scan` at the goal's TCP (and for ``goal+start`` the start's): configurations valid on the
    true scene (a workcell's taught scan poses), IK seeds goal, start, home, the noise key `fold_in(key, 7)`."""
    import jax

    from gadget_jax.perception.twin import close_scan, tcp_pose

    ends = [prob.q_goal] + ([prob.q_start] if views == "goal+start" else [])
    seeds = [np.asarray(q, np.float64) for q in (prob.q_goal, prob.q_start, robot.q_home)]
    return close_scan(robot, prob.scene, [tcp_pose(robot, q)[0] for q in ends], lambda x: bool(true_hc.is_valid(x)),
                      seeds, grid, jax.random.fold_in(key, 7), noise)


def merge_close(occ: np.ndarray, rig_grid, grid, close, guard: int) -> np.ndarray:
    """The rig's twin `occ` (on `rig_grid`) on the twin's `grid` (refined where it is finer,
    `occupancy.refine_occupancy`), with a close carve on `grid` merged in (`occupancy.fuse_close_scan`; None: none)."""
    from gadget_jax.perception.occupancy import fuse_close_scan, refine_occupancy

    if grid.voxel_size != rig_grid.voxel_size:
        occ = refine_occupancy(occ, rig_grid, grid)
    return occ if close is None else fuse_close_scan(occ, close, guard)


def measure(robot, fam: str, i: int, prob, args) -> dict:
    import jax

    from gadget_jax.check.host import HostChecker
    from gadget_jax.perception.cameras import DEFAULT_RIG, ray_model, render_rig
    from gadget_jax.perception.carving import carve
    from gadget_jax.perception.noise import D435
    from gadget_jax.perception.occupancy import TwinConfig, target_voxels, twin_grid, twin_occupancy, twin_voxel_sets
    from gadget_jax.scene.generate import generate_scene_with_regions
    from gadget_jax.scene.primitives import Scene

    scene = prob.scene
    t = time.perf_counter()
    m, d = ray_model(robot, scene)
    key = jax.random.fold_in(jax.random.key(args.seed), i)
    noise = None if args.no_noise else D435
    images = {f: render_rig(m, d, DEFAULT_RIG, key, noise, f) for f in sorted({c[3] for c in ROUNDS[args.round]})}
    render_s = time.perf_counter() - t
    true_hc = HostChecker(robot, scene, prob.allowed_contacts)
    lim = np.asarray(robot.q_limits, np.float64)
    rng = np.random.default_rng(1000 + i)
    qs = rng.uniform(lim[:, 0], lim[:, 1], (NUM_RANDOM, robot.dof))
    true_free = np.asarray(true_hc.states_valid(qs), bool)
    targets = {o for _, o in prob.allowed_contacts}  # round 2: false free also against the scene less the targets
    rest = Scene(tuple(o for o, n in zip(scene.obstacles, scene.obstacle_names(), strict=True) if n not in targets))
    rest_free = np.asarray(HostChecker(robot, rest).states_valid(qs), bool) if targets else true_free
    regions = ()
    if fam == "shelf":
        _, regions = generate_scene_with_regions("shelf", int(dict(prob.meta)["scene_seed"]))
    rec = {"family": fam, "index": i, "name": prob.name, "render_s": render_s, "true_free": int(true_free.sum()),
           "candidates": []}
    carves, close = {}, {}
    for vs, rule, min_hits, frames, views, guard in map(candidate, ROUNDS[args.round]):
        grid = twin_grid(vs)
        rig_vs = RIG_VOXEL if args.round == 3 else vs
        t = time.perf_counter()
        if (rig_vs, frames) not in carves:
            carves[rig_vs, frames] = carve(images[frames], DEFAULT_RIG.cameras, twin_grid(rig_vs))
        c = carves[rig_vs, frames]
        occ = twin_occupancy(c, TwinConfig(voxel_size=rig_vs, rule=rule, min_hits=min_hits))
        cc, scan_views = None, 0
        if views != "rig":
            if (vs, views) not in close:
                close[vs, views] = close_carve(robot, prob, views, grid, true_hc, key, noise)
            cc, scan_views = close[vs, views]
        occ = merge_close(occ, twin_grid(rig_vs), grid, cc, guard)
        full, _ = twin_voxel_sets(occ, grid, 1024, target_voxels(scene, [o for _, o in prob.allowed_contacts], grid))
        twin_s = time.perf_counter() - t
        hc = HostChecker(robot, full)
        twin_free = np.asarray(hc.states_valid(qs), bool)
        cand = {"voxel_size": vs, "rule": rule, "min_hits": min_hits, "frames": frames, "scan": views, "guard": guard,
                "scan_views": scan_views, "voxels": int(np.asarray(full.mask).sum()), "twin_s": twin_s,
                "start_valid": bool(hc.is_valid(np.asarray(prob.q_start, np.float64))),
                "goal_valid": bool(hc.is_valid(np.asarray(prob.q_goal, np.float64))),
                "false_free": int((twin_free & ~true_free).sum()),
                "false_free_less_targets": int((twin_free & ~rest_free).sum()), "false_blocked": int((~twin_free & true_free).sum())}
        if regions:
            cand["compartments_kept"] = {f"{cl:.3f}": sum(not points_in(occ, grid, compartment_probe(r, cl)).any()
                                                          for r in regions) for cl in PROBE_CLEARANCES}
            cand["compartments"] = len(regions)
        rec["candidates"].append(cand)
    return rec


def table(records: list[dict], noise: bool, rnd: int) -> str:
    r2 = rnd >= 2
    head = ("| family | n | voxel | rule | min hits | frames | close views | guard | start and goal valid on the twin | false free (twin free, "
            "true collides) | " + ("false free less the grasp targets | " if r2 else "") + "false blocked (true free, "
            "twin blocks) | obstacle voxels p50 | shelf compartments kept at 2 / 3 cm clearance | twin build s p50 |")
    rows = [head, "|" + " --- |" * head.count(" | ") + " --- |"]
    fams = [f for f in FAMILIES if any(r["family"] == f for r in records)]
    for cand in map(candidate, ROUNDS[rnd]):
        vs, rule, min_hits, frames, views, guard = cand
        for fam in fams:
            rs = [r for r in records if r["family"] == fam]
            cs = [next(c for c in r["candidates"] if candidate(c) == cand) for r in rs]
            ends = sum(c["start_valid"] and c["goal_valid"] for c in cs)
            ff = sum(c["false_free"] for c in cs) / (NUM_RANDOM * len(cs))
            fb = sum(c["false_blocked"] for c in cs) / max(1, sum(r["true_free"] for r in rs))
            comp = "-"
            if fam == "shelf":
                tot = sum(c["compartments"] for c in cs)
                comp = " / ".join(f"{sum(c['compartments_kept'][f'{cl:.3f}'] for c in cs)} of {tot}"
                                  for cl in PROBE_CLEARANCES)
            fnt = (f"{100 * sum(c['false_free_less_targets'] for c in cs) / (NUM_RANDOM * len(cs)):.2f} % | "
                   if r2 else "")
            rows.append(f"| {fam} | {len(cs)} | {vs * 100:g} cm | {rule} | {min_hits} | {frames} | {views} | {guard} | "
                        f"{ends} of {len(cs)} | "
                        f"{100 * ff:.2f} % | {fnt}{100 * fb:.1f} % | {int(np.median([c['voxels'] for c in cs]))} | "
                        f"{comp} | {np.median([c['twin_s'] for c in cs]):.2f} |")
    return "\n".join([f"Round {rnd}; depth noise: {'D435' if noise else 'off'}; NUM_RANDOM = {NUM_RANDOM} random "
                      f"configurations a problem.", "", *rows, ""])


MAX_FALSE_FREE = 0.001  # the rules' bound on the false free share, every family


def choose(records: list[dict], rnd: int) -> str:
    """The rule of the round (docs/studies.md), applied: the candidates with the false free share (round 1: F; round
    2-3: F less the grasp targets) <= `MAX_FALSE_FREE` in every family, the largest minimum over the families of E
    (start and goal valid), ties within one problem to fewer frames, the coarser voxel, then ``hits``; round 3:
    to fewer close views (`SCANS`), then the larger guard."""
    key = "false_free" if rnd == 1 else "false_free_less_targets"
    fams = [f for f in FAMILIES if any(r["family"] == f for r in records)]
    scored = []
    for cand in map(candidate, ROUNDS[rnd]):
        e_min, f_max = None, 0.0
        for fam in fams:
            cs = [next(c for c in r["candidates"] if candidate(c) == cand) for r in records if r["family"] == fam]
            e = sum(c["start_valid"] and c["goal_valid"] for c in cs)
            e_min = e if e_min is None else min(e_min, e)
            f_max = max(f_max, sum(c[key] for c in cs) / (NUM_RANDOM * len(cs)))
        scored.append((cand, e_min, f_max))
    passing = [x for x in scored if x[2] <= MAX_FALSE_FREE + 1e-12]
    lines = [f"{c}: min E {e}, max F {100 * f:.2f} %{'' if f <= MAX_FALSE_FREE + 1e-12 else ' (fails the F bound)'}"
             for c, e, f in scored]
    if not passing:
        return "\n".join([*lines, "no candidate passes the F bound"])
    best = max(x[1] for x in passing)
    tied = [x for x in passing if x[1] >= best - 1]
    tied.sort(key=lambda x: (x[0][3], -x[0][0], x[0][1] != "hits", SCANS.index(x[0][4]), -x[0][5]))
    return "\n".join([*lines, f"chosen: {tied[0][0]} (voxel m, rule, min_hits, frames, close views, guard), "
                               f"min E {tied[0][1]}"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-noise", action="store_true")
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--round", type=int, default=2, choices=sorted(ROUNDS), help="the candidate list (ROUNDS)")
    args = ap.parse_args(argv)
    import gadget_jax as gj
    from experiments.eval import append_record, read_records

    robot = gj.load_robot("panda")
    args.out.mkdir(parents=True, exist_ok=True)
    tag = ("_clean" if args.no_noise else "") + ("" if args.round == 1 else f"_r{args.round}")
    rec_file = args.out / f"records{tag}.jsonl"
    done = {(r["family"], r["index"]) for r in read_records(rec_file, repair=True)}
    fams = args.families.split(",")
    total = len(fams) * args.n
    k = 0
    t0 = time.perf_counter()
    for fam in fams:
        probs = gj.load_problems(f"data/valsets/panda_{fam}.json")[: args.n]
        for i, prob in enumerate(probs):
            k += 1
            if (fam, i) in done:
                continue
            append_record(rec_file, measure(robot, fam, i, prob, args))
            print(f"[resolution] {k}/{total} {fam} {i} ({time.perf_counter() - t0:.0f} s)", flush=True)
    records = read_records(rec_file)
    text = table(records, not args.no_noise, args.round)
    text += "\nThe rule (docs/studies.md), applied:\n\n```\n" + choose(records, args.round) + "\n```\n"
    atomic_write_text(args.out / f"table{tag}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
