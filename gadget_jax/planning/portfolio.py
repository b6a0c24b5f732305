"""RRTConnect tries of `plan`'s fallback on several cores at once (`recovery.fallback` with a `FallbackPool`).

RRTConnect's solve time on one problem is heavy-tailed over seeds (bookshelf 63 of the test set, six seeds on one
core: 0.9 to 6.9 s; docs/results.md, "The fallback's wide slice"), so several independent tries at once reach a
path sooner than one try for the same wall time. A round runs one try a worker, each with its own seed and at most
the round's time, half of them with the wider checker where the ends allow it; the round's paths come back in seed
order. Rounds double their time (a restart schedule), so a round lost to unlucky seeds costs at most as much as the
rounds before it.

Worker processes are spawned (a process that runs JAX must not fork) and kept: starting one imports the package
(about 5 s on the 2-core development host), so `pool_for` keeps one pool per worker count for the process, which
`gj.warmup` starts and which closes at exit. Each try rebuilds its checker from the query's robot, obstacles,
allowed contacts, resolution and sphere radii (milliseconds); the compiled kernels come from numba's disk cache.
"""

from __future__ import annotations

import atexit
import concurrent.futures
import multiprocessing
import os
import threading
from dataclasses import dataclass

import numpy as np

from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError


@dataclass(frozen=True)
class CheckerSpec:
    """What a worker needs to rebuild a `HostChecker`: the arm's MJCF, its sphere radii (grown by a margin), the
    obstacles, the allowed contacts and the resolution."""

    xml_path: str
    sphere_radius: np.ndarray
    obstacles: object
    allowed_contacts: tuple[tuple[str, str], ...]
    resolution: float

    @staticmethod
    def of(checker: HostChecker) -> CheckerSpec:
        r = checker.robot
        return CheckerSpec(str(r.xml_path), np.asarray(r.sphere_radius), checker.scene, checker.allowed_contacts,
                           float(checker.resolution))


_ROBOTS: dict = {}  # a worker's arms by MJCF path (one load each)


def _checker(spec: CheckerSpec) -> HostChecker:
    from gadget_jax.robot.arm import load_robot

    if spec.xml_path not in _ROBOTS:
        _ROBOTS[spec.xml_path] = load_robot(spec.xml_path)
    robot = _ROBOTS[spec.xml_path].replace(sphere_radius=spec.sphere_radius)
    return HostChecker(robot, spec.obstacles, spec.allowed_contacts, spec.resolution)


def _try(spec: CheckerSpec, q_start: np.ndarray, q_goal: np.ndarray, time_limit: float, seed: int) -> np.ndarray | None:
    """One fallback try (`recovery.rrt_try`) in a worker, with the checker of `spec`: its path, or None."""
    from gadget_jax.planning.recovery import rrt_try

    return rrt_try(_checker(spec), q_start, q_goal, time_limit, seed)


def _ready(_: int) -> str:
    import jax

    return jax.default_backend()


def _worker_init() -> None:
    """A worker runs no JAX computation, but the arm's arrays are JAX arrays: on a GPU machine, JAX in a worker would
    take the device and preallocate its memory, once per worker. So a worker's JAX is the CPU's (set before its first
    array; the worker's own process, not the caller's)."""
    import jax

    os.environ["JAX_PLATFORMS"] = "cpu"
    jax.config.update("jax_platforms", "cpu")


class FallbackPool:
    """`workers` spawned processes that run fallback tries (module docstring); close it, or use it as a context."""

    def __init__(self, workers: int):
        if not (isinstance(workers, int) and workers >= 2):
            raise ConfigurationError(f"FallbackPool: workers must be an int >= 2 (1 runs the fallback in the process), "
                                     f"got {workers!r}")
        self.workers = workers
        self._ex = concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                          initializer=_worker_init)

    def start(self) -> None:
        """Start every worker now (each imports the package once), not in the first query that needs them.

        Raises:
            PlanningError: a worker's JAX is not the CPU's (`_worker_init` did not take)."""
        backends = set(self._ex.map(_ready, range(4 * self.workers)))
        if backends != {"cpu"}:
            raise PlanningError(f"FallbackPool: the workers' JAX backends are {sorted(backends)}, not only the CPU's")

    def round(self, specs: list[CheckerSpec], q_start: np.ndarray, q_goal: np.ndarray, time_limit: float,
              seed: int) -> list[np.ndarray | None]:
        """One try a worker with `specs[k % len(specs)]` and seed `seed + k`, each within `time_limit` s: the paths
        (None where a try found none), in seed order."""
        futs = [self._ex.submit(_try, specs[k % len(specs)], q_start, q_goal, time_limit, seed + k)
                for k in range(self.workers)]
        return [f.result() for f in futs]

    def close(self) -> None:
        self._ex.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> FallbackPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_POOLS: dict[int, FallbackPool] = {}
_POOLS_LOCK = threading.Lock()


def default_workers() -> int:
    """Cores for the fallback when `RecoveryConfig.fallback_workers` is None: all but one, at most 8 (1: no pool)."""
    return max(1, min(8, (os.cpu_count() or 1) - 1))


def pool_for(workers: int | None) -> FallbackPool | None:
    """The process's pool of `workers` (None: `default_workers()`), started on first use; None for one worker."""
    n = default_workers() if workers is None else workers
    if n < 2:
        return None
    with _POOLS_LOCK:  # threads that recover at once (`planning.batch.HOST_THREADS`) share one pool
        if n not in _POOLS:
            pool = FallbackPool(n)
            pool.start()
            _POOLS[n] = pool
        return _POOLS[n]


@atexit.register
def _close_pools() -> None:
    for p in _POOLS.values():
        p.close()
    _POOLS.clear()
