"""Benchmark metrics (GADGET Table 1) over collision-check results: pure numpy functions, no I/O.

Per query, for B candidate paths (B = 30 samples for the diffusion methods, B = 1 for a planner's
returned path) checked with `gadget_jax.check.device.check_paths` semantics (every waypoint, and every
segment at `resolution` = 0.01 rad):

* a path is **free** when it is within the joint limits, no checked state (waypoint or segment
  state) is in collision (`CheckResult.valid`), and it starts at q_start and ends at q_goal (to
  `END_TOL` rad per joint);
* **success** = at least one of the B paths is free (SR is the share of queries that succeed);
* **collision intensity** = the share of all B x T *waypoints* in collision
  (`CheckResult.waypoint_collision`, the paper's / MPD's waypoint-level metric: a path that only
  touches between two waypoints has CI = 0 but is not free);
* **free-sample share** = the share of the B paths that are free;
* the **returned path** is the shortest free path (joint-space length, rad); its **path length**
  PL = sum_k ||x_{k+1} - x_k||_2 and its clearance **d_min** = the smallest signed distance of any of
  its checked states to the obstacles (self pairs excluded), m; both are None when no path is free.
  d_min is +inf in an empty scene: `json_safe` turns non-finite floats into None (JSON null).

`summarize` gives mean, std (population, ddof = 0), p50, p95, min and max of a list of values, with
None entries (undefined values) dropped; `aggregate` turns per-query records into one method's row.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # numpy-only at run time: no JAX / MuJoCo import for the metrics
    from gadget_jax.check.device import CheckResult

END_TOL = 1e-4  # rad: a path "ends at the goal" when every joint of its last waypoint is this close


@dataclasses.dataclass(frozen=True)
class QueryMetrics:
    """Metrics of one query's B candidate paths (see the module docstring).

    Attributes:
        success: some path is free.
        collision_intensity: share of the B x T waypoints in collision, in [0, 1].
        free_share: share of the B paths that are free, in [0, 1].
        num_paths: B.
        num_free: free paths.
        best: index of the returned (shortest free) path, -1 if none.
        path_length: joint-space length of the returned path, rad (None if none).
        d_min: clearance of the returned path to the obstacles, m (None if none; +inf if no obstacle).
    """

    success: bool
    collision_intensity: float
    free_share: float
    num_paths: int
    num_free: int
    best: int
    path_length: float | None
    d_min: float | None


def path_lengths(paths: np.ndarray) -> np.ndarray:
    """Joint-space lengths sum_k ||x_{k+1} - x_k||_2 of (B, T, dof) paths, (B,) rad (float64)."""
    p = np.asarray(paths, np.float64)
    if p.ndim != 3:
        raise ValueError(f"paths must have shape (B, T, dof), got {p.shape}")
    return np.sum(np.linalg.norm(np.diff(p, axis=1), axis=-1), axis=-1)


def reaches_ends(paths: np.ndarray, q_start: Sequence[float], q_goal: Sequence[float], tol: float = END_TOL) -> np.ndarray:
    """(B,) bool: path b starts at q_start and ends at q_goal, every joint within `tol` rad."""
    p = np.asarray(paths, np.float64)
    qs, qg = np.asarray(q_start, np.float64), np.asarray(q_goal, np.float64)
    return np.all(np.abs(p[:, 0] - qs) <= tol, axis=-1) & np.all(np.abs(p[:, -1] - qg) <= tol, axis=-1)


def free_paths(res: CheckResult, paths: np.ndarray, q_start: Sequence[float], q_goal: Sequence[float]) -> np.ndarray:
    """(B,) bool: collision-free along the whole path (waypoints and segments), within limits, and
    from q_start to q_goal."""
    return np.asarray(res.valid, bool).reshape(-1) & reaches_ends(paths, q_start, q_goal)


def collision_intensity(res: CheckResult) -> float:
    """Share of all B x T waypoints in collision (waypoint level: segment states do not count)."""
    wp = np.asarray(res.waypoint_collision, bool)
    return float(wp.mean()) if wp.size else 0.0


def query_metrics(res: CheckResult, paths: np.ndarray, q_start: Sequence[float], q_goal: Sequence[float]) -> QueryMetrics:
    """All per-query metrics of (B, T, dof) candidate paths and their `CheckResult` (batched, B >= 1).

    Args:
        res: `check_paths` result for `paths` (numpy or JAX arrays; a single-path result is accepted).
        paths: (B, T, dof) or (T, dof) joint paths, rad.
        q_start, q_goal: (dof,) the query, rad.
    """
    p = np.asarray(paths, np.float64)
    if p.ndim == 2:
        p = p[None]
    wp = np.asarray(res.waypoint_collision, bool).reshape(p.shape[0], -1)
    return metrics_from_arrays(p, np.asarray(res.valid, bool).reshape(-1), wp.mean(axis=1),
                               np.asarray(res.min_scene_distance, np.float64).reshape(-1), q_start, q_goal)


def metrics_from_arrays(paths: np.ndarray, valid: np.ndarray, waypoint_share: np.ndarray, min_scene_distance: np.ndarray,
                        q_start: Sequence[float], q_goal: Sequence[float]) -> QueryMetrics:
    """`query_metrics` from per-path arrays (e.g. a `gadget_jax.sampling.reverse.SampleResult`).

    Args:
        paths: (B, T, dof) rad.
        valid: (B,) bool, `CheckResult.valid` (limits, waypoints and segments).
        waypoint_share: (B,) share of each path's T waypoints in collision (all paths have T
            waypoints, so their mean is the share of all B x T waypoints).
        min_scene_distance: (B,) m, each path's clearance over all checked states.
        q_start, q_goal: (dof,) rad.
    """
    p = np.asarray(paths, np.float64)
    share = np.asarray(waypoint_share, np.float64).reshape(-1)
    d_scene = np.asarray(min_scene_distance, np.float64).reshape(-1)
    if p.ndim != 3 or not (len(share) == len(d_scene) == len(np.asarray(valid).reshape(-1)) == p.shape[0]):
        raise ValueError(f"paths (B, T, dof) and per-path arrays of length B expected, got {p.shape}, "
                         f"{np.shape(valid)}, {share.shape}, {d_scene.shape}")
    free = np.asarray(valid, bool).reshape(-1) & reaches_ends(p, q_start, q_goal)
    length = path_lengths(p)
    best = int(np.argmin(np.where(free, length, np.inf))) if free.any() else -1
    return QueryMetrics(
        success=bool(free.any()), collision_intensity=float(share.mean()), free_share=float(free.mean()),
        num_paths=int(p.shape[0]), num_free=int(free.sum()), best=best,
        path_length=float(length[best]) if best >= 0 else None, d_min=float(d_scene[best]) if best >= 0 else None)


# ---------------------------------------------------------------------------------------------
# Aggregation


def _finite(values: Iterable[Any]) -> np.ndarray:
    return np.asarray([float(v) for v in values if v is not None and math.isfinite(float(v))], np.float64)


def summarize(values: Iterable[float | None]) -> dict[str, float | int | None]:
    """mean, std (ddof 0), p50, p95, min, max and count n of the finite values (None and +-inf dropped).

    All statistics are None when no value is finite.
    """
    v = _finite(values)
    if not len(v):
        return {"n": 0, "mean": None, "std": None, "p50": None, "p95": None, "min": None, "max": None}
    return {"n": int(len(v)), "mean": float(v.mean()), "std": float(v.std()), "p50": float(np.percentile(v, 50)),
            "p95": float(np.percentile(v, 95)), "min": float(v.min()), "max": float(v.max())}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """95 % Wilson score interval of a success rate, as fractions (None for n = 0)."""
    if n <= 0:
        return None
    p = successes / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def aggregate(records: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One method's row from its per-query records.

    Each record needs ``success`` (bool), ``time_s`` (s: time to the first free path, or the time
    spent on a failure), ``collision_intensity`` (None where undefined, e.g. a planner with no path),
    ``path_length``, ``d_min`` and ``free_share`` (None where undefined).

    Returns:
        ``n``; ``sr`` (share of successes) and ``sr_ci95`` (Wilson); ``ci`` (mean per-query collision
        intensity over queries where defined: with equal B x T per query this is the share of all
        waypoints); ``free_share`` (mean over queries); ``time`` (over successes: the paper's T),
        ``time_all`` (over every query); ``path_length`` and ``d_min`` (over successes; a d_min of
        +inf, an empty scene, is counted in ``d_min_inf`` and left out of the statistics). Shares
        are fractions in [0, 1].
    """
    n = len(records)
    ok = [r for r in records if r["success"]]
    ci = _finite(r.get("collision_intensity") for r in records)
    fs = _finite(r.get("free_share") for r in records)
    return {
        "n": n,
        "num_success": len(ok),
        "sr": len(ok) / n if n else None,
        "sr_ci95": wilson_interval(len(ok), n),
        "ci": float(ci.mean()) if len(ci) else None,
        "free_share": float(fs.mean()) if len(fs) else None,
        "time": summarize(r["time_s"] for r in ok),
        "time_all": summarize(r["time_s"] for r in records),
        "path_length": summarize(r.get("path_length") for r in ok),
        "d_min": summarize(r.get("d_min") for r in ok),
        "d_min_inf": sum(1 for r in ok if r.get("d_min") is None and r.get("d_min_inf", False)),
    }


def json_safe(x: Any) -> Any:
    """A copy of nested dicts / lists / tuples / numpy scalars with non-finite floats as None (JSON null)."""
    if isinstance(x, Mapping):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, np.bool_ | bool):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, float | np.floating):
        v = float(x)
        return v if math.isfinite(v) else None
    return x
