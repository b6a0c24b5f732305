"""What `plan` returns: `PlanStatus` and `GadgetPlan`, and `outcome`, which assembles a `GadgetPlan` from
the stage that ended the query (its path's length and certified clearance, and the stage timings).
"""

from __future__ import annotations

import dataclasses
import enum
import time

import numpy as np

from gadget_jax.check.host import HostChecker
from gadget_jax.check.metrics import path_lengths
from gadget_jax.errors import PlanningError
from gadget_jax.sampling.reverse import SampleResult


class PlanStatus(enum.Enum):
    """Outcome of `plan`."""

    SUCCESS = "success"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"
    GOAL_UNREACHABLE = "goal_unreachable"  # goal_pose: no collision-free IK solution
    NO_VALID_SAMPLE = "no_valid_sample"


@dataclasses.dataclass(frozen=True)
class GadgetPlan:
    """Result of `plan` (numpy arrays; the per-sample arrays are None when nothing was sampled).

    Attributes:
        status: `PlanStatus`.
        message: a human-readable reason.
        path: (K, dof) rad (None unless success): the shortest valid sample (K = T) with
            ``recover=False``; with recovery on, the path from `source`, shortcut, on K >= T points.
        source: where the path came from (None unless success): ``"diffusion"`` (a valid sample),
            ``"repaired"`` (a sample whose colliding stretches were replanned), ``"fallback"``
            (RRTConnect from start to goal), ``"inpainted"`` (a sample whose colliding stretches the device
            call re-denoised with the rest held).
        q_start, q_goal: (dof,) rad (q_goal from IK for a goal pose; None if unreachable).
        path_length: rad, joint-space length of `path` (nan unless success).
        clearance: m, smallest distance of `path` to the obstacles over all checked states (nan unless
            success; with recovery, over the returned path's waypoints and checked segment states).
        certified_clearance: m, a lower bound of the distance of every point of the continuous path to the
            obstacles and between the self pairs (`gadget_jax.check.certify`; > `CERT_EPS` for every
            returned path; nan unless success).
        samples: the full `SampleResult` (all paths, validity, intensities, lengths, clearances).
        timings: wall times, s: ``ends_s`` (the start and joint-goal validity checks, with building
            their checker), ``ik_s``, ``voxelize_s``, ``sample_s``, ``check_s``, ``total_s``; with recovery
            on also ``repair_s``, ``fallback_s`` (0 when the stage did not run) and ``shortcut_s``.
    """

    status: PlanStatus
    message: str
    path: np.ndarray | None
    q_start: np.ndarray
    q_goal: np.ndarray | None
    path_length: float
    clearance: float
    samples: SampleResult | None
    timings: dict[str, float]
    source: str | None = None
    certified_clearance: float = float("nan")

    @property
    def success(self) -> bool:
        return self.status is PlanStatus.SUCCESS

    def raise_for_status(self) -> GadgetPlan:
        """Return self on success, else raise `PlanningError` with the status and message."""
        if not self.success:
            raise PlanningError(f"{self.status.value}: {self.message}")
        return self


def path_length(path: np.ndarray) -> float:
    """Joint-space length of a (K, dof) path, rad."""
    return float(path_lengths(np.asarray(path, np.float64)[None])[0])


def path_clearance(checker: HostChecker, path: np.ndarray) -> float:
    """Smallest scene distance (m) over a path's waypoints and the states `checker` checks on its segments."""
    return float(checker.scene_distances(checker.path_states(path)).min())


def outcome(t0: float, timings: dict[str, float], hc: HostChecker, q_start: np.ndarray, certify,
            status: PlanStatus, message: str, goal: np.ndarray | None = None, samples: SampleResult | None = None,
            path: np.ndarray | None = None, source: str | None = None,
            certificate: float | None = None, clearance: float | None = None) -> GadgetPlan:
    """The `GadgetPlan` of a query that ends here; `t0` is the call's start (`time.perf_counter()`).

    A success without `path` is the pure planner's answer: the shortest valid sample as sampled, with the
    sampler's length and clearance; a success with `path` gets its length and its clearance under `hc` (the
    query's checker: the Scene's primitives or the voxel cubes). `certificate` is the certified clearance
    of a path the device certified; else `certify` (path -> `Certificate`) computes it: a success whose path
    it does not certify is a bug upstream, and raises. `clearance`: the path's clearance as the device computed it
    at the same states (`DeviceCertificate.state_clearance`), else `path_clearance` here.
    """
    ok = status is PlanStatus.SUCCESS
    cert = float("nan")
    if ok and path is None:
        path, source = samples.best_path, "diffusion"
        length, clear = float(samples.path_length[samples.best]), float(samples.min_clearance[samples.best])
    elif ok:
        length = path_length(path)
        clear = path_clearance(hc, path) if clearance is None else clearance
    else:
        length = clear = float("nan")
    if ok and certificate is not None:
        cert = certificate
    elif ok:
        c = certify(path)
        if not c.certified:
            raise PlanningError(f"internal: a returned path is not certified free (clearance {c.clearance:.2e} m)")
        cert = float(c.clearance)
    timings["total_s"] = time.perf_counter() - t0
    return GadgetPlan(status=status, message=message, q_start=q_start, q_goal=goal, samples=samples, path=path,
                      path_length=length, clearance=clear, timings=dict(timings), source=source if ok else None,
                      certified_clearance=cert)
