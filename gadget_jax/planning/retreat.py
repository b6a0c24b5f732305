"""Ends within a hair of an obstacle: a short certified retreat from each, so that the planner between them can keep
a margin.

A grasp goal often sits a few micrometres from the shelf board or cage bar beside the target (test problems shelf 54,
cage 8 and cage 85 of the Panda's sets: 16 um, 0.54 mm and 68 um). RRTConnect into such an end cannot plan with grown
spheres (the end is invalid under them), so its last edge is judged only at its checked states, and it can graze
the obstacle between them. The continuous-time certificate (`gadget_jax.check.certify`) rightly refuses that: on
2026-12-25 the fallback found 134 and 224 such paths for shelf 54 and cage 85 in its 20 s and returned none.

`retreat` walks from the end, in steps of at most `STEP` rad a joint, until every collision sphere clears the scene
by the target (allowed contacts left out, as the checker has them). A step is the joint motion that raises the
smallest distance of the spheres near an obstacle the most to first order (a small linear program): one sphere's
gradient is not enough, since a grasp inside a cage has several spheres within a millimetre of its bars. Each step
must raise the smallest distance and be certified free in continuous time under the checker. Along such a step the
distance grows away from the end, so the certificate's halvings settle near the end within its depth. `clear_ends`
gives both ends' retreats, whose inner ends the planner joins with its margins; `join` puts the pieces together.
"""

from __future__ import annotations

import numpy as np

from gadget_jax.check.certify import state_distances
from gadget_jax.check.host import HostChecker

STEP = 0.02  # rad, the most a joint moves in one step of a retreat
MAX_STEPS = 20  # steps of one retreat before it is given up (the test problems need 1-2)
FD_EPS = 1e-3  # rad, the finite difference of the distance Jacobian (the distances are float32)
ACTIVE = 0.01  # m, the spheres closer than the target plus this take part in a step's choice
RETREAT_EXTRA = 5e-4  # m, how far past the planner's margin a retreat goes (its inner end is then valid under it)


def _distances(checker: HostChecker, qs: np.ndarray) -> np.ndarray:
    """(K, S) each sphere's scene distance at (K, dof) states, allowed contacts left out, m."""
    return state_distances(checker.robot, checker.scene, qs, allowed_contacts=checker.allowed_contacts)[0]


def _step_direction(checker: HostChecker, q: np.ndarray, d: np.ndarray, target: float) -> np.ndarray | None:
    """The joint step (dof,) within `STEP` rad a joint (and the joint limits) that raises the smallest distance of
    the spheres within `target` + `ACTIVE` of an obstacle the most, to first order: the linear program
    max t s.t. d_i + J_i dq >= t (central-difference Jacobian J, one call). None where no step raises it."""
    from scipy.optimize import linprog

    dof = len(q)
    active = d < target + ACTIVE
    if not np.any(active):
        return None
    probes = np.concatenate([q + FD_EPS * np.eye(dof), q - FD_EPS * np.eye(dof)])
    dd = _distances(checker, probes)
    jac = ((dd[:dof] - dd[dof:]) / (2 * FD_EPS)).T[active]  # (A, dof)
    lim = np.asarray(checker.robot.q_limits, np.float64)
    bounds = [(max(-STEP, lo - x), min(STEP, hi - x)) for x, (lo, hi) in zip(q, lim, strict=True)] + [(None, None)]
    # variables (dq, t): minimise -t subject to t - J_i dq <= d_i
    res = linprog(np.r_[np.zeros(dof), -1.0], A_ub=np.c_[-jac, np.ones(len(jac))], b_ub=d[active], bounds=bounds,
                  method="highs")
    if not res.success or res.x[-1] <= d[active].min() + 1e-9:
        return None
    return res.x[:dof]


def retreat(checker: HostChecker, q_end, target: float, minimum: float | None = None) -> list[np.ndarray] | None:
    """The vertices [q_end, q_1, ..., q_k] of a polyline from `q_end` to a state whose spheres all clear the scene by
    at least `target` m (module docstring); [q_end] when q_end does already. Where the walk stops short (no
    direction, no step that raises the smallest distance and is certified, or `MAX_STEPS`), the polyline so far if
    its last state clears `minimum` (None: `target`), else None."""
    q = np.asarray(q_end, np.float64)
    lim = np.asarray(checker.robot.q_limits, np.float64)
    out = [q]
    d = _distances(checker, q[None])[0]
    for _ in range(MAX_STEPS):
        if d.min() >= target:
            return out
        dq = _step_direction(checker, q, d, target)
        if dq is None:
            break
        step = 1.0
        for _ in range(6):  # halve a step that does not raise the smallest distance or is not certified
            nxt = np.clip(q + step * dq, lim[:, 0], lim[:, 1])
            d_next = _distances(checker, nxt[None])[0]
            if d_next.min() > d.min() and checker.is_valid(nxt) and checker.path_certified(np.stack([q, nxt])):
                break
            step *= 0.5
        else:
            break
        q, d = nxt, d_next
        out.append(q)
    return out if d.min() >= (target if minimum is None else minimum) else None


def clear_ends(checker: HostChecker, q_start, q_goal, target: float, minimum: float
               ) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """(the start's retreat, the goal's retreat), each from its end outward (`retreat` to `target`, or at least
    `minimum`), or None where either end has none. An end that clears `target` already keeps [end]; an end between
    `minimum` and `target` retreats only as far as `target` is reachable."""
    lead = retreat(checker, q_start, target, minimum)
    tail = retreat(checker, q_goal, target, minimum) if lead is not None else None
    return None if tail is None else (lead, tail)


def join(lead: list[np.ndarray], middle: np.ndarray, tail: list[np.ndarray]) -> np.ndarray:
    """The (T, dof) path start -> lead's inner end -> `middle` (planned between the inner ends) -> tail's inner
    end -> goal; `middle`'s ends are the inner ends themselves and are not repeated."""
    parts = [np.asarray(lead[:-1], np.float64).reshape(-1, middle.shape[1]), np.asarray(middle, np.float64),
             np.asarray(tail[::-1][1:], np.float64).reshape(-1, middle.shape[1])]
    return np.concatenate(parts)


__all__ = ["RETREAT_EXTRA", "retreat", "clear_ends", "join"]
