"""Tests of gadget_jax/planners.py: OMPL RRTConnect and BIT* on easy scenes, typed errors, path
resampling and length.

OMPL's random generator is process-global; `plan_ompl(seed=...)` re-seeds it before each call, which one test
checks (the same path after other OMPL calls); the others assert properties that hold for any run.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.planning.ompl import PLANNERS, path_length, plan_ompl, resample_path
from gadget_jax.planning.plan import path_clearance
from gadget_jax.planning.problems import sample_problem
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import generate_scene

HORIZON = 64

# arm2 in the z = 0.1 plane: the ball lies on the circle link2's sphere sweeps at q2 = 0.65 (0.47 m
# from the base axis) but clear of link1's spheres (reach 0.35 m), so the straight sweep collides
# and a solution must fold or unfold the elbow to pass it.
BALL = {"type": "sphere", "name": "ball", "position": [0.4, 0.25, 0.1], "radius": 0.06}
ARM2_START, ARM2_GOAL = np.array([-0.8, 0.65]), np.array([1.8, 0.65])


def _assert_solution(robot, scene, res, q_start, q_goal) -> None:
    """A successful result: exact ends, length, and a polyline valid at every state OMPL's motion validator
    checks (`HostChecker.motion_states` of each segment at the default resolution), where the JAX checker
    `check_paths` agrees with the host checker's distances.

    Only those states are guaranteed: OMPL's paths (BIT*'s and the simplifier's shortcuts) run tangent to
    obstacles and may graze them by microns between checked states, so another discretisation of the same
    polyline (e.g. `resample_path` to 64 waypoints, which make_data re-checks and drops if invalid) is
    not asserted valid. These properties hold for any solution, whatever the seed.
    """
    assert res.success, res.status
    assert res.path.ndim == 2 and res.path.shape[1] == robot.dof and len(res.path) >= 2
    np.testing.assert_array_equal(res.path[0], np.asarray(q_start, np.float64))
    np.testing.assert_array_equal(res.path[-1], np.asarray(q_goal, np.float64))
    assert res.path_length == pytest.approx(path_length(res.path))
    assert res.path_length >= np.linalg.norm(np.asarray(q_goal) - np.asarray(q_start)) - 1e-9
    assert res.num_checks > 0 and res.solve_time > 0
    hc = HostChecker(robot, scene)
    assert hc.path_valid(res.path)
    states = np.concatenate([hc.motion_states(a, b)[:-1] for a, b in zip(res.path[:-1], res.path[1:])]
                            + [res.path[-1:]])
    # padded with the goal to a power of two (one compilation for similar lengths); steps <= the
    # resolution, so check_paths checks exactly these states
    states = np.concatenate([states, np.repeat(states[-1:], (1 << (len(states) - 1).bit_length()) - len(states), 0)])
    out = check_paths(robot, scene, states)
    assert out.num_substeps == 1
    # float32 (JAX) against float64 (host) distances, as test_collision.test_host_checker_equals_check_paths
    assert float(out.min_scene_distance) == pytest.approx(path_clearance(hc, res.path), abs=1e-5)


@pytest.mark.parametrize("planner", PLANNERS)
def test_arm2_detour_around_a_ball(arm2, planner):
    scene = parse_scene({"obstacles": [BALL]})
    hc = HostChecker(arm2, scene)
    assert hc.is_valid(ARM2_START) and hc.is_valid(ARM2_GOAL)
    assert not hc.motion_valid(ARM2_START, ARM2_GOAL)  # the straight line is blocked
    res = plan_ompl(arm2, scene, ARM2_START, ARM2_GOAL, planner=planner, time_limit=1.0)
    _assert_solution(arm2, scene, res, ARM2_START, ARM2_GOAL)
    assert len(res.path) >= 3  # a detour needs at least one intermediate vertex


@pytest.mark.parametrize("planner", PLANNERS)
def test_panda_spheres_scene(panda, planner):
    scene = generate_scene("spheres", 3)
    prob = sample_problem(panda, scene, 3)
    assert not HostChecker(panda, scene).motion_valid(prob.q_start, prob.q_goal)
    res = plan_ompl(panda, scene, prob.q_start, prob.q_goal, planner=planner, time_limit=1.0)
    _assert_solution(panda, scene, res, prob.q_start, prob.q_goal)


def test_a_seed_gives_the_same_path_whatever_ran_before(panda):
    """`plan_ompl(seed=s)` re-seeds OMPL before each call: the same seed gives the same simplified path after other,
    unseeded OMPL calls in between, and another seed another path (the problem has many solutions)."""
    scene = generate_scene("spheres", 3)
    prob = sample_problem(panda, scene, 3)
    hc = HostChecker(panda, scene)
    run = lambda seed: plan_ompl(panda, None, prob.q_start, prob.q_goal, time_limit=5.0, simplify=False,  # noqa: E731
                                 seed=seed, checker=hc).path
    first = run(7)
    for _ in range(2):
        run(None)
    np.testing.assert_array_equal(run(7), first)
    others = [run(s) for s in (8, 9, 10)]
    assert any(o.shape != first.shape or not np.array_equal(o, first) for o in others)


def test_start_and_goal_at_joint_limits_plan(panda):
    """A start or goal that `validate_configs` accepts is plannable, also exactly at a joint limit given in
    float64 (OMPL's bounds are the float32 limits, a hair inside: Panda joint 2 at 1.7628 rad)."""
    from gadget_jax.scene.primitives import Scene

    lim = np.asarray(panda.q_limits, np.float64)
    qs, qg = np.array(panda.q_home, np.float64), np.array(panda.q_home, np.float64)
    qs[1], qg[0] = 1.7628, 1.0
    assert qs[1] > lim[1, 1]  # the float64 value lies beyond the float32 limit
    qg[3] = lim[3, 0] - 5e-7  # within validate_configs' 1e-6 tolerance below a limit
    for q0, q1 in ((qs, qg), (qg, qs)):
        res = plan_ompl(panda, Scene(), q0, q1, time_limit=2.0, seed=1)
        _assert_solution(panda, Scene(), res, q0, q1)


def test_start_or_goal_in_collision(arm2, one_sphere):
    # link2's sphere centred on the ball (0.43 m out at 35.5 deg): 0.12 m deep
    inside = np.array([0.138, 0.88])
    assert HostChecker(arm2, one_sphere).distances(inside)[0] < -0.1
    free = np.array([-1.5, 0.0])
    assert HostChecker(arm2, one_sphere).is_valid(free)
    with pytest.raises(PlanningError, match="start"):
        plan_ompl(arm2, one_sphere, inside, free)
    with pytest.raises(PlanningError, match="goal"):
        plan_ompl(arm2, one_sphere, free, inside)


def test_bad_input(arm2, one_sphere):
    a, b = np.array([-1.5, 0.0]), np.array([-1.0, 0.5])
    with pytest.raises(ConfigurationError, match="unknown planner"):
        plan_ompl(arm2, one_sphere, a, b, planner="prm")
    with pytest.raises(ConfigurationError, match="expected shape"):
        plan_ompl(arm2, one_sphere, np.zeros(3), b)
    with pytest.raises(ConfigurationError, match="shape"):
        plan_ompl(arm2, one_sphere, np.zeros((2, 2)), b)
    with pytest.raises(ConfigurationError, match="non-finite"):
        plan_ompl(arm2, one_sphere, a, np.array([np.nan, 0.0]))
    with pytest.raises(ConfigurationError, match="outside its limits"):
        plan_ompl(arm2, one_sphere, np.array([3.0, 0.0]), b)  # j1 range is +-2.5
    with pytest.raises(ConfigurationError, match="time_limit"):
        plan_ompl(arm2, one_sphere, a, b, time_limit=0.0)


# ---------------------------------------------------------------------------------------------
# resample_path, path_length


def _on_polyline(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (N,) of each point to the nearest segment of a (K, d) polyline."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.maximum(np.einsum("kd,kd->k", ab, ab), 1e-300)
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - foot, axis=-1), axis=1)


@pytest.mark.parametrize("num_vertices", [2, 5, 17, 64])
def test_resample_keeps_vertices_and_ends(num_vertices):
    poly = np.asarray(jax.random.uniform(jax.random.key(num_vertices), (num_vertices, 7), minval=-2.0, maxval=2.0),
                      np.float64)
    x = resample_path(poly, HORIZON)
    assert x.shape == (HORIZON, 7)
    np.testing.assert_array_equal(x[0], poly[0])
    np.testing.assert_array_equal(x[-1], poly[-1])
    # every vertex appears exactly, in order
    idx = [int(np.nonzero(np.all(x == v, axis=1))[0][0]) for v in poly]
    assert idx == sorted(idx) and len(set(idx)) == num_vertices
    assert np.max(_on_polyline(x, poly)) < 1e-12
    assert path_length(x) == pytest.approx(path_length(poly), rel=1e-12)  # the same polyline
    if num_vertices == HORIZON:
        np.testing.assert_array_equal(x, poly)


@pytest.mark.parametrize("num_vertices", [10, 40, 64])
def test_resample_keeps_every_vertex_of_uneven_segments(num_vertices):
    """Segments of very different lengths (a shortcut path: a few long chords and many short steps) make the
    one-sub-segment minimum overshoot; the excess must come off the long segments, never drop a vertex. With as
    many vertices as waypoints the path comes back unchanged (a check of the returned path checks that path)."""
    rng = np.random.default_rng(num_vertices)
    steps = rng.normal(size=(num_vertices - 1, 7)) * np.where(rng.random(num_vertices - 1) < 0.2, 1.0, 0.01)[:, None]
    poly = np.concatenate([np.zeros((1, 7)), np.cumsum(steps, axis=0)])
    x = resample_path(poly, HORIZON)
    assert x.shape == (HORIZON, 7)
    idx = [int(np.nonzero(np.all(x == v, axis=1))[0][0]) for v in poly]
    assert idx == sorted(idx) and len(set(idx)) == num_vertices
    assert path_length(x) == pytest.approx(path_length(poly), rel=1e-12)
    if num_vertices == HORIZON:
        np.testing.assert_array_equal(x, poly)


def test_resample_more_vertices_than_waypoints():
    poly = np.asarray(jax.random.uniform(jax.random.key(1), (200, 3)), np.float64)
    x = resample_path(poly, 16)
    np.testing.assert_array_equal(x[0], poly[0])
    np.testing.assert_array_equal(x[-1], poly[-1])
    assert np.max(_on_polyline(x, poly)) < 1e-12
    # equally spaced in arc length along the input polyline
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    arc = [_arc_position(p, poly, s) for p in x]
    np.testing.assert_allclose(np.diff(arc), s[-1] / 15, rtol=1e-9)
    assert path_length(x) <= path_length(poly) + 1e-12  # chords never exceed the arcs they cut


def _arc_position(p: np.ndarray, poly: np.ndarray, s: np.ndarray) -> float:
    """Arc-length coordinate of a point lying on the polyline (first segment that holds it)."""
    for k in range(len(poly) - 1):
        d = _on_polyline(p[None], poly[k:k + 2])[0]
        if d < 1e-12:
            return float(s[k] + np.linalg.norm(p - poly[k]))
    raise AssertionError("point is not on the polyline")


def test_resample_degenerate_paths():
    q = np.array([[0.1, 0.2, 0.3]])
    np.testing.assert_array_equal(resample_path(q, 5), np.repeat(q, 5, axis=0))
    still = np.repeat(q, 3, axis=0)
    np.testing.assert_array_equal(resample_path(still, 4), np.repeat(q, 4, axis=0))
    # a repeated vertex (zero-length segment) is kept, and the ends stay exact
    dup = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    x = resample_path(dup, 6)
    assert len(x) == 6 and np.all(_on_polyline(x, dup) < 1e-12)
    np.testing.assert_array_equal(x[[0, -1]], dup[[0, -1]])
    with pytest.raises(ConfigurationError, match="num_waypoints"):
        resample_path(dup, 1)


def test_path_length_analytic():
    path = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0], [6.0, 8.0], [6.0, 9.5]])
    assert path_length(path) == pytest.approx(11.5, abs=1e-12)
    assert path_length(path[:1]) == 0.0
    assert path_length(np.array([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]])) == pytest.approx(3.0, abs=1e-12)
