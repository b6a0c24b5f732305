"""RRTConnect with the compiled HostChecker vs the numpy NumpyHostChecker, in one run on one core.

    JAX_PLATFORMS=cpu python -m experiments.bench.host_checker_ab [first] [count] > results/bench/host_checker/ompl_checker_ab.txt

Panda test problems first..first+count-1 (default 400, 20) of the shelf and bin test sets, each planned
with RRTConnect (10 s cap, no simplification) once per checker, the two alternating problem by problem, with
the same OMPL seed: with equal verdicts both grow the same tree, so the paths must come out identical (the
script says where they do not). Prints one line per problem and a summary per family: share solved, median
and p95 solve time, median state checks, and solve time per check (the planner's own work included).
"""

import statistics
import sys
import time

import numpy as np

from experiments.machine import cpu_description
from gadget_jax.check.host import HostChecker
from gadget_jax.check.host_numpy import NumpyHostChecker
from gadget_jax.planning.ompl import plan_ompl
from gadget_jax.robot.arm import load_robot
from gadget_jax.scene.files import load_problems


def main() -> None:
    first = int(sys.argv[1]) if len(sys.argv) > 1 else 400
    count = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    robot = load_robot("panda")
    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} CPU {cpu_description()}; problems {first}..{first + count - 1}", flush=True)
    for fam in ("shelf", "bin"):
        probs = load_problems(f"data/testsets/panda_{fam}.json")[first:first + count]
        rows = {"numpy": [], "compiled": []}
        same_path = 0
        for k, p in enumerate(probs):
            paths = {}
            for name, cls in (("numpy", NumpyHostChecker), ("compiled", HostChecker)):
                hc = cls(robot, p.scene, p.allowed_contacts)
                hc.is_valid(p.q_start)  # the compiled code's cache load, outside the timing
                r = plan_ompl(robot, p.scene, p.q_start, p.q_goal, "rrtconnect", time_limit=10.0,
                              allowed_contacts=p.allowed_contacts, seed=first + k, simplify=False, checker=hc)
                rows[name].append(r)
                paths[name] = r.path
            same = (paths["numpy"] is None and paths["compiled"] is None) or (
                paths["numpy"] is not None and paths["compiled"] is not None
                and paths["numpy"].shape == paths["compiled"].shape and np.array_equal(paths["numpy"], paths["compiled"]))
            same_path += same
            print(fam, first + k, " ".join(f"{n}: ok={r[-1].success} solve={r[-1].solve_time:.3f}s checks={r[-1].num_checks}"
                                           for n, r in rows.items()), f"same_path={same}", flush=True)
        for name, rs in rows.items():
            solve = [r.solve_time for r in rs]
            ok = [r.success for r in rs]
            per_check = [r.solve_time / r.num_checks * 1e6 for r in rs if r.num_checks]
            print(f"SUMMARY {fam} {name}: n={len(rs)} solved={np.mean(ok):.2f} solve_median_s={statistics.median(solve):.4f} "
                  f"solve_p95_s={np.percentile(solve, 95):.4f} checks_median={statistics.median([r.num_checks for r in rs]):.0f} "
                  f"us_per_check_median={statistics.median(per_check):.2f}", flush=True)
        print(f"SUMMARY {fam}: identical paths {same_path}/{len(probs)}", flush=True)


if __name__ == "__main__":
    main()
