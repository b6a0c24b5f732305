"""How many queries any voxel twin can plan: start and goal on a PERFECT twin, by voxel size (#31).

    python -m experiments.studies.twin_ceiling                       # 8 families x the pipeline's 50 test problems
    python -m experiments.studies.twin_ceiling --n 5 --out /tmp/tc   # smoke

A twin built from depth images holds, at best, every voxel the true obstacles touch (the occupancy rule of
`perception.voxels`, a returned point lies on a surface). So the share of queries whose start and goal are valid on
the *analytic* twin (`voxels.analytic_occupancy` of the true scene, its surface voxels `voxels.surface_mask`, less
the grasp target as the pipeline leaves it out, `occupancy.target_voxels`) bounds what any scan at that voxel size
can plan, with no noise and no occlusion. Beside it, each end's clearance on the true scene (`HostChecker`, the
sphere model, the problem's allowed contacts): a cube of edge e that a surface touches reaches up to e (e sqrt(3)
at a corner) past it, so an end whose clearance is below e can fail.

Queries: the first ``--n`` test problems of each family (`data/testsets/panda_<family>.json.gz`), the problems of
`experiments.studies.pipeline_families`. Nothing is chosen from this: it explains that study's "goal in collision
on the twin". Output: ``--out``/ceiling.json.gz (the records) and ceiling.md (the table), each written atomically.
"""

from __future__ import annotations

import argparse
import gzip
import json
import os
import pathlib
import sys

import numpy as np

from gadget_jax.scene.files import atomic_write_text

OUT = pathlib.Path("results/studies/twin_ceiling")
FAMILIES = ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf")
VOXEL_SIZES = (0.02, 0.01, 0.005)  # m
CLEARANCE_BINS = (0.005, 0.01, 0.02)  # m: the table's "clearance below" columns


def measure(robot, prob) -> dict:
    from gadget_jax.check.host import HostChecker
    from gadget_jax.perception.occupancy import target_voxels, twin_grid, twin_voxel_sets
    from gadget_jax.perception.voxels import analytic_occupancy, surface_mask

    ends = np.stack([np.asarray(prob.q_start, np.float64), np.asarray(prob.q_goal, np.float64)])
    clear = HostChecker(robot, prob.scene, prob.allowed_contacts).scene_distances(ends)
    rec = {"start_clearance": float(clear[0]), "goal_clearance": float(clear[1]), "valid": {}}
    for vs in VOXEL_SIZES:
        grid = twin_grid(vs)
        occ = analytic_occupancy(prob.scene, grid)
        full, _ = twin_voxel_sets(occ & surface_mask(occ), grid, 1024,
                                  target_voxels(prob.scene, [o for _, o in prob.allowed_contacts], grid))
        ok = HostChecker(robot, full).states_valid(ends)
        rec["valid"][f"{vs:g}"] = [bool(ok[0]), bool(ok[1])]
    return rec


def table(recs: dict[str, list[dict]]) -> str:
    head = ("| family | n | " + " | ".join(f"start and goal valid, perfect {vs * 100:g} cm twin" for vs in VOXEL_SIZES)
            + " | " + " | ".join(f"goal clearance < {c * 1000:g} mm" for c in CLEARANCE_BINS) + " | goal clearance p50 [mm] |")
    rows = [head, "|" + " --- |" * (head.count("|") - 1)]
    for fam, rs in recs.items():
        n = len(rs)
        both = [sum(all(r["valid"][f"{vs:g}"]) for r in rs) for vs in VOXEL_SIZES]
        low = [sum(r["goal_clearance"] < c for r in rs) for c in CLEARANCE_BINS]
        med = 1000 * float(np.median([r["goal_clearance"] for r in rs]))
        rows.append(f"| {fam} | {n} | " + " | ".join(f"{b} ({100 * b / n:.0f} %)" for b in both) + " | "
                    + " | ".join(f"{x} ({100 * x / n:.0f} %)" for x in low) + f" | {med:.1f} |")
    return "\n".join(rows) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    args = ap.parse_args(argv)
    import gadget_jax as gj

    robot = gj.load_robot("panda")
    recs = {}
    for fam in args.families.split(","):
        probs = gj.load_problems(f"data/testsets/panda_{fam}.json.gz")[: args.n]
        recs[fam] = [measure(robot, p) for p in probs]
        print(f"[ceiling] {fam}: {len(probs)} problems", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / ".ceiling.json.gz.tmp"
    tmp.write_bytes(gzip.compress(json.dumps(recs, indent=1).encode(), mtime=0))
    os.replace(tmp, args.out / "ceiling.json.gz")
    text = table(recs)
    atomic_write_text(args.out / "ceiling.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
