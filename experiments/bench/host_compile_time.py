"""First-call cost of the compiled HostChecker: a cold compile (empty numba cache) and a warm cache load.

    JAX_PLATFORMS=cpu python -m experiments.bench.host_compile_time > results/bench/host_checker/compile_time.txt

Runs itself twice in fresh processes on one empty NUMBA_CACHE_DIR (a temporary folder, so the checkout's
own cache in gadget_jax/__pycache__ is neither used nor touched): the first process compiles every
entry point, the second loads them. Each prints the wall time of the import and the wall and CPU time
of the first call of each HostChecker method on a Panda shelf test problem (on a shared machine the
CPU time is what an idle one would take).
"""

import os
import subprocess
import sys
import tempfile
import time


def child() -> None:
    t0 = time.perf_counter()
    import numpy as np

    from gadget_jax.check.host import HostChecker
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.files import load_problems

    t_import = time.perf_counter() - t0
    robot = load_robot("panda")
    p = load_problems("data/testsets/panda_shelf.json")[400]
    hc = HostChecker(robot, p.scene, p.allowed_contacts)
    q0, q1 = np.asarray(p.q_start, np.float64), np.asarray(p.q_goal, np.float64)
    calls = (("is_valid", lambda: hc.is_valid(q0)), ("states_valid", lambda: hc.states_valid(np.stack([q0, q1]))),
             ("motion_valid", lambda: hc.motion_valid(q0, q1)), ("path_valid", lambda: hc.path_valid(np.stack([q0, q1]))),
             ("sphere_centres", lambda: hc.sphere_centres(q0)))
    parts = []
    total = total_cpu = 0.0
    for name, fn in calls:
        t, c = time.perf_counter(), time.process_time()
        fn()
        dt, dc = time.perf_counter() - t, time.process_time() - c
        total += dt
        total_cpu += dc
        parts.append(f"{name} {dt:.2f} s ({dc:.2f} s CPU)")
    print(f"{sys.argv[2]}: import {t_import:.1f} s (jax, mujoco, numba); first calls {total:.1f} s wall, {total_cpu:.1f} s "
          f"CPU: " + ", ".join(parts), flush=True)


def main() -> None:
    from experiments.machine import cpu_description

    print(f"# {time.strftime('%Y-%m-%d %H:%M:%S')} CPU {cpu_description()}", flush=True)
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold (empty cache: compile)", "warm (cache load)"):
            subprocess.run([sys.executable, __file__, "--child", label], env=env, check=True)


if __name__ == "__main__":
    child() if len(sys.argv) > 1 and sys.argv[1] == "--child" else main()
