"""Benchmark metrics (`gadget_jax.check.metrics`) on hand-built arm2 cases with known verdicts."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gadget_jax.check import metrics
from gadget_jax.check.device import check_paths
from gadget_jax.scene.files import parse_scene

EMPTY = parse_scene({"obstacles": []})
# a small ball on the circle swept by link2's sphere at j2 = 0: both waypoints clear, the motion not
BETWEEN = parse_scene({"obstacles": [{"type": "sphere", "position": [0.0, 0.62, 0.1], "radius": 0.03}]})


def _line(q0, q1, num: int) -> np.ndarray:
    w = np.linspace(0.0, 1.0, num)[:, None]
    return (1.0 - w) * np.asarray(q0, float) + w * np.asarray(q1, float)


def test_path_through_obstacle(arm2, one_sphere):
    # j2 = 0.5, j1 sweeps through the ball: (0.2, 0.5) is in collision (test_collision's geometry)
    path = _line([-1.0, 0.5], [1.4, 0.5], 5)  # j1 = -1.0, -0.4, 0.2, 0.8, 1.4
    res = check_paths(arm2, one_sphere, path[None])
    m = metrics.query_metrics(res, path[None], path[0], path[-1])
    states = check_paths(arm2, one_sphere, path[:, None])  # each waypoint alone
    assert not m.success and m.num_free == 0 and m.best == -1
    assert m.path_length is None and m.d_min is None
    assert m.collision_intensity > 0
    assert m.collision_intensity == pytest.approx(np.mean(~states.valid))
    assert metrics.collision_intensity(res) == pytest.approx(m.collision_intensity)


def test_touch_between_waypoints_only(arm2):
    path = np.array([[0.6, 0.0], [2.2, 0.0]])
    res = check_paths(arm2, BETWEEN, path[None])
    m = metrics.query_metrics(res, path[None], path[0], path[-1])
    assert not m.success and m.free_share == 0.0
    assert m.collision_intensity == 0.0  # waypoint-level: the waypoints themselves are clear


def test_empty_scene_success_and_json_safe_infinity(arm2):
    path = _line([-1.0, 0.3], [1.5, -0.7], 8)
    res = check_paths(arm2, EMPTY, path[None])
    m = metrics.query_metrics(res, path[None], path[0], path[-1])
    assert m.success and m.free_share == 1.0 and m.collision_intensity == 0.0 and m.best == 0
    assert m.path_length == pytest.approx(np.linalg.norm(path[-1] - path[0]))  # a straight line
    assert math.isinf(m.d_min) and m.d_min > 0
    text = json.dumps(metrics.json_safe({"d_min": m.d_min, "x": [np.float32(np.nan), np.int64(3), np.bool_(True)]}),
                      allow_nan=False)
    assert json.loads(text) == {"d_min": None, "x": [None, 3, True]}
    assert metrics.summarize([m.d_min, None])["n"] == 0  # +inf is not averaged


def test_shortest_free_path_is_returned_and_ends_matter(arm2, one_sphere):
    q0, q1 = np.array([-1.0, 0.0]), np.array([-0.2, -1.0])
    straight = _line(q0, q1, 6)
    detour = np.concatenate([_line(q0, [-1.6, -0.5], 3), _line([-1.6, -0.5], q1, 4)[1:]])
    wrong_end = _line(q0, q1 + 0.01, 6)  # collision-free but misses the goal
    paths = np.stack([detour, straight, wrong_end])
    res = check_paths(arm2, one_sphere, paths)
    assert res.valid.all()
    m = metrics.query_metrics(res, paths, q0, q1)
    assert m.success and m.num_free == 2 and m.free_share == pytest.approx(2 / 3)
    assert m.best == 1 and m.path_length == pytest.approx(np.linalg.norm(q1 - q0))
    assert m.d_min == pytest.approx(float(res.min_scene_distance[1]))
    np.testing.assert_allclose(metrics.path_lengths(paths)[1], np.linalg.norm(q1 - q0))
    np.testing.assert_array_equal(metrics.reaches_ends(paths, q0, q1), [True, True, False])


def test_metrics_from_arrays_equals_check_result(arm2, one_sphere):
    paths = np.stack([_line([-1.0, 0.5], [1.4, 0.5], 5), _line([-1.0, 0.0], [-0.2, -1.0], 5)])
    res = check_paths(arm2, one_sphere, paths)
    a = metrics.query_metrics(res, paths, paths[1, 0], paths[1, -1])
    b = metrics.metrics_from_arrays(paths, res.valid, res.waypoint_collision.mean(axis=1), res.min_scene_distance,
                                    paths[1, 0], paths[1, -1])
    assert a == b


def test_summarize_and_aggregate():
    s = metrics.summarize([1.0, 2.0, 3.0, 4.0, None, float("nan")])
    assert s["n"] == 4 and s["mean"] == 2.5 and s["std"] == pytest.approx(np.std([1, 2, 3, 4]))
    assert s["p50"] == 2.5 and s["p95"] == pytest.approx(np.percentile([1, 2, 3, 4], 95))
    assert metrics.summarize([])["mean"] is None
    recs = [
        {"success": True, "time_s": 1.0, "collision_intensity": 0.1, "path_length": 5.0, "d_min": 0.02, "free_share": 0.5},
        {"success": False, "time_s": 9.0, "collision_intensity": 0.3, "path_length": None, "d_min": None, "free_share": 0.0},
        {"success": True, "time_s": 3.0, "collision_intensity": None, "path_length": 7.0, "d_min": 0.04, "free_share": 1.0},
    ]
    a = metrics.aggregate(recs)
    assert a["n"] == 3 and a["sr"] == pytest.approx(2 / 3)
    assert a["ci"] == pytest.approx(0.2)  # undefined CI (a planner without a path) is left out
    assert a["time"]["mean"] == 2.0 and a["time_all"]["mean"] == pytest.approx(13 / 3)
    assert a["path_length"]["mean"] == 6.0 and a["d_min"]["mean"] == pytest.approx(0.03)
    assert a["free_share"] == pytest.approx(0.5)
    lo, hi = a["sr_ci95"]
    assert lo < 2 / 3 < hi
    assert metrics.aggregate([])["sr"] is None


def test_wilson_interval():
    lo, hi = metrics.wilson_interval(955, 1000)
    assert 0.93 < lo < 0.955 < hi < 0.97
    assert metrics.wilson_interval(0, 10)[0] == 0.0 and metrics.wilson_interval(10, 10)[1] == 1.0
    assert metrics.wilson_interval(0, 0) is None
