import sys, time, json, numpy as np
from gadget_jax.planners import plan_ompl
from gadget_jax.robot import load_robot
from gadget_jax.scene import load_problems
robot = load_robot("panda")
out = {}
for fam in ("shelf", "bin", "spheres"):
    probs = load_problems(f"data/testsets/panda_{fam}.json")[400:430]   # beyond the first 400 (not used for tuning)
    for planner, tl in (("rrtconnect", 10.0), ("bitstar", 1.0)):
        rs = [plan_ompl(robot, p.scene, p.q_start, p.q_goal, planner, time_limit=tl, allowed_contacts=p.allowed_contacts, seed=0 if k == 0 else None, simplify=False) for k, p in enumerate(probs)]
        out[f"{fam}/{planner}"] = {"sr": float(np.mean([r.success for r in rs])), "solve_med": float(np.median([r.solve_time for r in rs])), "checks_med": float(np.median([r.num_checks for r in rs]))}
        print(sys.argv[1], fam, planner, out[f"{fam}/{planner}"], flush=True)
