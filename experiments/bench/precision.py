"""How exactly this machine's default JAX backend computes what the checks read: `precision()` -> dict (printed too).

* ``fk``: per arm, the largest distance between `fk_spheres`' sphere centres (float32, jitted on the default backend)
  and MuJoCo's `mj_kinematics` (float64, C) over `num_configs` random configurations, m;
* ``goals``: for the Panda test goals within a millimetre of an obstacle (shelf 54, cage 8, cage 85: 16 um, 0.54 mm
  and 68 um), the smallest sphere distance of the certificate's state vectors (`certify.state_distances`, the
  backend's) against the compiled host checker's (numba, float64), m, and whether a certified retreat
  (`planning.retreat.clear_ends`) is found from them.

On an NVIDIA GPU before 01cc3d1 the kinematic products ran at TF32, ~0.1-0.3 mm off, and shelf 54's goal read
inside its board (docs/results.md, "The device planner"). Full float32 keeps the centres within ~1e-6 m.

Run: `python -m experiments.bench.precision [--num-configs 256] [--out results/bench/x.json]`.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import jax
import numpy as np

from experiments.machine import cpu_description
from gadget_jax.check.certify import state_distances
from gadget_jax.check.host import HostChecker
from gadget_jax.check.reference import reference_sphere_centres
from gadget_jax.planning import retreat
from gadget_jax.planning.recovery import KEEP_MARGIN, RecoveryConfig
from gadget_jax.robot.arm import ROBOT_NAMES, fk_spheres, load_robot, random_configs
from gadget_jax.scene.files import atomic_write_text, load_problems

GOALS = (("shelf", 54), ("cage", 8), ("cage", 85))
# m, the retreat's target and minimum as `planning.stages.fallback_ends` sets them with the default recovery
TARGET = RecoveryConfig().plan_margin + retreat.RETREAT_EXTRA
MINIMUM = KEEP_MARGIN + retreat.RETREAT_EXTRA


def fk_error(robot, num_configs: int) -> float:
    """The largest sphere-centre distance between `fk_spheres` on the default backend and MuJoCo, m."""
    qs = random_configs(robot, jax.random.key(0), num_configs)
    got = np.asarray(jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))(qs), np.float64)
    return float(np.linalg.norm(got - reference_sphere_centres(robot, qs), axis=-1).max())


def goal_rows(panda) -> list[dict]:
    rows = []
    for fam, i in GOALS:
        p = load_problems(f"data/testsets/panda_{fam}.json.gz", panda)[i]
        hc = HostChecker(panda, p.scene, p.allowed_contacts, 0.01)
        goal = np.asarray(p.q_goal)[None]
        ends = retreat.clear_ends(hc, p.q_start, p.q_goal, TARGET, MINIMUM)
        rows.append({"problem": f"{fam} {i}", "host_m": float(hc.scene_distances(goal)[0]),
                     "backend_m": float(state_distances(panda, p.scene, goal, allowed_contacts=p.allowed_contacts)[0].min()),
                     "retreat_found": ends is not None})
    return rows


def precision(num_configs: int = 256) -> dict:
    out = {"cpu": cpu_description(), "backend": jax.default_backend(), "device": str(jax.devices()[0]),
           "fk_max_error_m": {name: fk_error(load_robot(name), num_configs) for name in ROBOT_NAMES},
           "goals": goal_rows(load_robot("panda")), "num_configs": num_configs}
    print(json.dumps(out, indent=1))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description="FK and goal distances on this backend against MuJoCo and the host.")
    ap.add_argument("--num-configs", type=int, default=256)
    ap.add_argument("--out", type=pathlib.Path, default=None)
    a = ap.parse_args(argv)
    if a.num_configs < 1:
        ap.error("--num-configs must be >= 1")
    out = precision(a.num_configs)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(a.out, json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
