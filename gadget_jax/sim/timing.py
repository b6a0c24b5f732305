"""Time parameterisation of a joint path within per-joint velocity and acceleration limits.

A planned path is a polyline of waypoints (T, dof). It becomes a trajectory q(t) in two steps:

1. geometry: a C2 cubic spline q(u) through the waypoints over the chord-length parameter u (the
   cumulative joint-space distance, rad), so the trajectory passes through every waypoint;
2. timing: u(t) = L sigma(t / D), with sigma the quintic smoothstep 10 s^3 - 15 s^4 + 6 s^5 (sigma',
   sigma'' vanish at both ends: the arm starts and stops at rest) and L the path's chord length.

Then qdot = q'(u) L sigma' / D and qddot = q''(u) (L sigma' / D)^2 + q'(u) L sigma'' / D^2: velocity
scales with 1 / D and acceleration with 1 / D^2, so the shortest duration that keeps every joint within
its limits on a dense sample of the path is D = max(V_1, sqrt(A_1)) (V_1, A_1: the largest ratio of
|qdot_j|, |qddot_j| to the limit at D = 1), times a small safety factor for the samples in between.
One uniform time scaling of the whole path, not time-optimal (no TOPP): simple and easy to verify.

Limits: velocities from `shared/robot_facts/<robot>.json` (the URDF `velocity_limit`s); accelerations
from the vendors' published joint limits (the Franka Control Interface documentation's Panda limits
and the ros_kortex MoveIt joint_limits.yaml for the Gen3 arms, the latter also in robot_facts); UR5:
Universal Robots' documented 180 deg/s joint speed, with 5 rad/s^2, a conservative value of ours (no
published per-joint acceleration limit in robot_facts).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gadget_jax.errors import ConfigurationError

# rad/s and rad/s^2, per joint in chain order
JOINT_LIMITS: dict[str, tuple[tuple[float, ...], tuple[float, ...]]] = {
    "panda": ((2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61), (15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0)),
    "gen3_7dof": ((1.3963, 1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218), (1.0, 1.0, 1.0, 1.0, 10.0, 10.0, 10.0)),
    "gen3_6dof": ((1.3963, 1.3963, 1.3963, 1.2218, 1.2218, 1.2218), (1.0, 1.0, 1.0, 10.0, 10.0, 10.0)),
    "ur5": ((3.1416,) * 6, (5.0,) * 6),
}
SAFETY = 1.02  # the duration from the dense samples is stretched by this much (limits hold between samples too)
SAMPLES_PER_SEGMENT = 16


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A time-parameterised path.

    Attributes:
        t: (K,) s, from 0 to `duration`.
        q, qd, qdd: (K, dof) rad, rad/s, rad/s^2 at the times t.
        duration: s.
        waypoint_times: (T,) s at which the trajectory passes the path's waypoints.
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    duration: float
    waypoint_times: np.ndarray


def joint_limits(robot_name: str, dof: int) -> tuple[np.ndarray, np.ndarray]:
    """(velocity (dof,), acceleration (dof,)) limits of a named arm.

    Raises:
        ConfigurationError: unknown arm or a dof that does not match its table.
    """
    if robot_name not in JOINT_LIMITS:
        raise ConfigurationError(f"no joint limits for robot {robot_name!r}; known: {sorted(JOINT_LIMITS)}")
    v, a = (np.asarray(x, np.float64) for x in JOINT_LIMITS[robot_name])
    if len(v) != dof:
        raise ConfigurationError(f"{robot_name}: the limit table has {len(v)} joints, the robot {dof}")
    return v, a


def _smoothstep(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sigma(s), sigma'(s), sigma''(s) of the quintic 10 s^3 - 15 s^4 + 6 s^5 on [0, 1]."""
    return (s ** 3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2, 60 * s * (1 - s) * (1 - 2 * s))


def _evaluate(spline, length: float, duration: float, t: np.ndarray):
    s = np.clip(t / duration, 0.0, 1.0)
    sig, dsig, ddsig = _smoothstep(s)
    u = length * sig
    du, ddu = length * dsig / duration, length * ddsig / duration ** 2
    d1, d2 = spline(u, 1), spline(u, 2)
    return spline(u), d1 * du[:, None], d2 * (du * du)[:, None] + d1 * ddu[:, None], u


def time_parameterise(path, v_max, a_max, dt: float = 0.01) -> Trajectory:
    """The slowest-joint uniform time scaling of a path (module docstring), sampled every `dt`.

    Args:
        path: (T, dof) waypoints, rad, T >= 2 (repeated waypoints are dropped).
        v_max, a_max: (dof,) positive limits, rad/s and rad/s^2.
        dt: output sample period, s.

    Returns:
        `Trajectory`; at rest (qd = qdd = 0) at t = 0 and t = duration, q(0) = path[0], q(duration) = path[-1].

    Raises:
        ConfigurationError: wrong shapes, non-finite values, non-positive limits or dt.
    """
    from scipy.interpolate import CubicSpline

    path = np.asarray(path, np.float64)
    v_max, a_max = np.asarray(v_max, np.float64), np.asarray(a_max, np.float64)
    if path.ndim != 2 or len(path) < 2 or not np.all(np.isfinite(path)):
        raise ConfigurationError(f"time_parameterise: path must be finite (T >= 2, dof), got shape {path.shape}")
    dof = path.shape[1]
    if v_max.shape != (dof,) or a_max.shape != (dof,) or np.any(v_max <= 0) or np.any(a_max <= 0):
        raise ConfigurationError(f"time_parameterise: limits must be ({dof},) and > 0, got {v_max}, {a_max}")
    if not dt > 0:
        raise ConfigurationError(f"time_parameterise: dt must be > 0, got {dt}")
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    path = path[keep]
    if len(path) < 2:  # start == goal: stand still
        return Trajectory(t=np.zeros(1), q=path[:1].copy(), qd=np.zeros((1, dof)), qdd=np.zeros((1, dof)),
                          duration=0.0, waypoint_times=np.zeros(int(keep.size)))
    u_knots = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    length = float(u_knots[-1])
    spline = CubicSpline(u_knots, path, axis=0, bc_type="natural")
    # dense sample at D = 1: every segment SAMPLES_PER_SEGMENT times in u, mapped back to time
    s_dense = np.linspace(0.0, 1.0, SAMPLES_PER_SEGMENT * len(path) * 4 + 1)
    _, qd1, qdd1, _ = _evaluate(spline, length, 1.0, s_dense)
    ratio_v = float(np.max(np.abs(qd1) / v_max))
    ratio_a = float(np.max(np.abs(qdd1) / a_max))
    duration = SAFETY * max(ratio_v, np.sqrt(ratio_a), dt)
    k = max(2, int(np.ceil(duration / dt)) + 1)
    t = np.linspace(0.0, duration, k)
    q, qd, qdd, _ = _evaluate(spline, length, duration, t)
    q[0], q[-1] = path[0], path[-1]
    qd[0] = qd[-1] = qdd[0] = qdd[-1] = 0.0
    # the time of each waypoint: invert u = L sigma(t / D) (sigma is monotone) by bisection on a fine grid
    s_fine = np.linspace(0.0, 1.0, 20001)
    wt = np.interp(u_knots / length, _smoothstep(s_fine)[0], s_fine) * duration
    return Trajectory(t=t, q=q, qd=qd, qdd=qdd, duration=float(duration), waypoint_times=wt)


def concatenate(trajs: list[Trajectory], dt: float = 0.01) -> Trajectory:
    """Legs that each start and end at rest, played one after the other (the next starts where the last ended)."""
    if not trajs:
        raise ConfigurationError("concatenate: no trajectories")
    ts, qs, qds, qdds, wts, offset = [], [], [], [], [], 0.0
    for k, tr in enumerate(trajs):
        sl = slice(0 if k == 0 else 1, None)  # the shared rest state once
        ts.append(tr.t[sl] + offset)
        qs.append(tr.q[sl])
        qds.append(tr.qd[sl])
        qdds.append(tr.qdd[sl])
        wts.append(tr.waypoint_times + offset)
        offset += tr.duration
    return Trajectory(t=np.concatenate(ts), q=np.concatenate(qs), qd=np.concatenate(qds), qdd=np.concatenate(qdds),
                      duration=offset, waypoint_times=np.concatenate(wts))


def max_deviation(path, traj: Trajectory) -> float:
    """Largest joint-space distance (rad) of the trajectory's samples from the polyline `path` (each
    sample's distance to its nearest segment)."""
    path = np.asarray(path, np.float64)
    a, b = path[:-1], path[1:]  # (S, dof)
    ab = b - a
    den = np.maximum((ab * ab).sum(-1), 1e-18)
    rel = traj.q[:, None, :] - a[None]  # (K, S, dof)
    w = np.clip((rel * ab[None]).sum(-1) / den[None], 0.0, 1.0)
    d = np.sqrt(((rel - w[..., None] * ab[None]) ** 2).sum(-1)).min(1)
    return float(d.max())
