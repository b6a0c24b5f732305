"""The voxel check with and without its distance field (`gadget_jax.check.field`), on this machine:
`bench_voxel_field()` -> dict (printed too).

For the first `num_problems` Panda test problems of the shelf, bin and spheres test sets, each as its analytic
surface voxels (`surface_mask(analytic_occupancy(scene))`, every one of them) at 3 cm and at 1.5 cm, and at 3 cm
as the encoder's 1,024-voxel subsample (`scene_voxels`):

* ``field_build_s``: `voxel_field` (host numpy, once per scene);
* ``dense_s`` / ``field_s``: median wall time of the state pass over the same `states` Panda states
  (`check.voxels._voxel_states` without and with the field, compiled first), and their ratio ``speedup``;
* ``same_verdicts`` and ``max_abs_diff_m`` (over the states whose clearance is below `FIELD_EXACT_BELOW`): the
  field's pass against the dense one.

The states are the straight start-goal line of each problem with Gaussian joint noise (0.3 rad), clipped to
the limits: near the obstacles, as sampled paths are.

Run: `python -m experiments.bench.voxel_field [--num-problems 3] [--states 4096] [--out results/bench/x.json]`.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import time

import jax.numpy as jnp
import numpy as np

from experiments.bench.device_stages import _time
from experiments.bench.plan import _problems
from gadget_jax.check.field import FIELD_EXACT_BELOW, voxel_field
from gadget_jax.check.voxels import _voxel_states
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    VoxelGrid,
    analytic_occupancy,
    occupancy_to_voxel_set,
    scene_voxels,
    surface_mask,
)
from gadget_jax.robot.arm import load_robot

FINE_GRID = VoxelGrid(lo=(-1.0425, -1.0425, -0.3225), hi=(1.0425, 1.0425, 1.3725), voxel_size=0.015)
FAMILIES = ("shelf", "bin", "spheres")


def _sets(scene):
    """(name, VoxelSet) of one scene: every surface voxel at 3 and 1.5 cm, and the encoder's 1,024 at 3 cm."""
    out = []
    for name, grid in (("surface_3cm", DEFAULT_GRID), ("surface_1.5cm", FINE_GRID)):
        surf = surface_mask(analytic_occupancy(scene, grid))
        out.append((name, occupancy_to_voxel_set(surf, grid, n_max=int(surf.sum()))))
    out.append(("encoder_1024_3cm", scene_voxels(scene, n_max=1024)))
    return out


def bench_voxel_field(num_problems: int = 3, states: int = 4096, repeats: int = 3) -> dict:
    robot = load_robot("panda")
    lim = np.asarray(robot.q_limits)
    rows = []
    for fam, i, p in _problems(FAMILIES, num_problems, "test"):
        rng = np.random.default_rng(i)
        u = np.linspace(0.0, 1.0, states)[:, None]
        qs = np.asarray(p.q_start) * (1 - u) + np.asarray(p.q_goal) * u + rng.normal(0.0, 0.3, (states, robot.dof))
        qs = jnp.asarray(np.clip(qs, lim[:, 0], lim[:, 1]), jnp.float32)
        for kind, vox in _sets(p.scene):
            t0 = time.perf_counter()
            field = voxel_field(vox)
            build = time.perf_counter() - t0
            dense = _time(lambda v=vox, q=qs: _voxel_states(robot, v, q), repeats)
            fast = _time(lambda v=vox, f=field, q=qs: _voxel_states(robot, v, q, f), repeats)
            a0, s0 = (np.asarray(x) for x in _voxel_states(robot, vox, qs))
            a1, s1 = (np.asarray(x) for x in _voxel_states(robot, vox, qs, field))
            near = s0 < FIELD_EXACT_BELOW
            row = {"family": fam, "index": i, "voxels": kind, "num_voxels": int(np.asarray(vox.mask).sum()),
                   "field_nodes": list(field.values.shape), "field_build_s": build, "dense_s": dense,
                   "field_s": fast, "speedup": dense / fast, "same_verdicts": bool(np.all((a0 < 0) == (a1 < 0))),
                   "max_abs_diff_m": float(np.abs(s0[near] - s1[near]).max(initial=0.0)),
                   "states_in_collision": int((a0 < 0).sum())}
            rows.append(row)
            print(json.dumps(row), flush=True)
    summary = {}
    for kind in sorted({r["voxels"] for r in rows}):
        rs = [r for r in rows if r["voxels"] == kind]
        summary[kind] = {"n": len(rs), "num_voxels_median": statistics.median(r["num_voxels"] for r in rs),
                         "dense_s_median": statistics.median(r["dense_s"] for r in rs),
                         "field_s_median": statistics.median(r["field_s"] for r in rs),
                         "speedup_median": statistics.median(r["speedup"] for r in rs),
                         "speedup_min": min(r["speedup"] for r in rs),
                         "field_build_s_median": statistics.median(r["field_build_s"] for r in rs),
                         "all_same_verdicts": all(r["same_verdicts"] for r in rs),
                         "max_abs_diff_m": max(r["max_abs_diff_m"] for r in rs)}
    return {"states": states, "repeats": repeats, "problems_per_family": num_problems, "summary": summary,
            "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--num-problems", type=int, default=3)
    ap.add_argument("--states", type=int, default=4096)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="also write the dict as JSON here (atomically)")
    args = ap.parse_args()
    from experiments.bench.__main__ import device_name

    res = {"device": device_name(), "date": time.strftime("%Y-%m-%d"),
           **bench_voxel_field(args.num_problems, args.states, args.repeats)}
    print(json.dumps(res["summary"], indent=1))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(res, indent=1))
        tmp.replace(args.out)


if __name__ == "__main__":
    main()
