"""Recovery in `plan` (gadget_jax.planning.recovery): colliding stretches equal the per-segment check, repaired and
fallback paths pass `check_paths` and MuJoCo's own collision at 0.01 rad, shortcuts keep paths valid and
never longer, and `plan` reports the source and stage times; `recover=False` stays the pure planner."""

from __future__ import annotations

import numpy as np
import pytest

from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.check.reference import reference_check
from gadget_jax.errors import ConfigurationError
from gadget_jax.planning import recovery
from gadget_jax.planning.ompl import resample_path
from gadget_jax.planning.plan import PlanStatus, path_clearance, plan
from gadget_jax.planning.recovery import (
    RecoveryConfig,
    colliding_stretches,
    finish_path,
    margin_checker,
    padded,
    rank_for_repair,
    repair,
    shortcut,
)
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import load_problems, parse_scene


@pytest.fixture(scope="module")
def shelf_case(panda):
    """A Panda shelf validation problem whose straight joint line collides (found, not assumed)."""
    for prob in load_problems("data/valsets/panda_shelf.json")[:20]:
        line = resample_path(np.stack([prob.q_start, prob.q_goal]), 24)
        hc = HostChecker(panda, prob.scene, prob.allowed_contacts)
        if not hc.path_valid(line):
            return prob, hc, line
    raise AssertionError("no colliding straight line among the first 20 shelf problems")


def mujoco_free(robot, scene, path, resolution=0.01, allowed_contacts=()) -> bool:
    """MuJoCo's own collision (mj_collision on the combined model) at every state of every segment."""
    hc = HostChecker(robot, scene, allowed_contacts, resolution)
    states = np.concatenate([hc.motion_states(path[k], path[k + 1]) for k in range(len(path) - 1)])
    coll, _, _ = reference_check(robot, scene, states, allowed_contacts, with_distances=False)
    return not coll.any()


def test_stretches_equal_the_per_segment_check(panda, shelf_case):
    prob, hc, line = shelf_case
    st = colliding_stretches(hc, line)
    assert st, "the straight line collides, so it has a stretch"
    seg_ok = np.asarray(check_paths(panda, prob.scene, np.stack([line[:-1], line[1:]], axis=1)).valid)
    bad = np.zeros(len(line) - 1, bool)
    for a, b in st:
        bad[a:b] = True
        assert a < b and hc.is_valid(line[a]) and hc.is_valid(line[b])
    np.testing.assert_array_equal(bad, ~seg_ok)
    assert colliding_stretches(hc, line[:1].repeat(3, axis=0)) == []


def test_padded_stretches_stay_on_valid_waypoints_and_merge():
    valid = np.array([1, 1, 0, 1, 1, 1, 0, 1, 1, 1], bool)
    assert padded([(1, 3), (5, 7)], valid, 0) == [(1, 3), (5, 7)]
    assert padded([(1, 3), (5, 7)], valid, 1) == [(0, 8)]  # (0, 4) and (4, 8) touch: one plan
    assert padded([(1, 3), (5, 7)], valid, 2) == [(0, 9)]
    assert padded([(1, 3)], np.array([0, 1, 0, 1], bool), 5) == [(1, 3)]


def test_repaired_path_is_free_under_check_paths_and_mujoco(panda, shelf_case):
    import time

    prob, hc, line = shelf_case
    st = colliding_stretches(hc, line)
    cfg = RecoveryConfig(stretch_time=5.0)
    wide = margin_checker(panda, prob.scene, prob.allowed_contacts, hc.resolution, cfg.plan_margin)
    out = repair(hc, line, st, time.perf_counter() + 20.0, cfg, seed=3, wide=wide)
    assert out is not None
    np.testing.assert_array_equal(out[0], line[0])
    np.testing.assert_array_equal(out[-1], line[-1])
    assert bool(np.asarray(check_paths(panda, prob.scene, out[None], allowed_contacts=prob.allowed_contacts).valid)[0])
    assert mujoco_free(panda, prob.scene, out, allowed_contacts=prob.allowed_contacts)
    # the waypoints outside the padded stretches are kept as they were
    a0 = padded(st, hc.states_valid(line), RecoveryConfig().pad)[0][0]
    np.testing.assert_array_equal(out[: a0 + 1], line[: a0 + 1])


def test_repair_gives_up_past_its_deadline(shelf_case):
    prob, hc, line = shelf_case
    assert repair(hc, line, colliding_stretches(hc, line), 0.0, RecoveryConfig(), seed=0) is None


def test_shortcut_keeps_the_path_valid_and_never_longer(panda, shelf_case):
    import time

    prob, hc, line = shelf_case
    path = repair(hc, line, colliding_stretches(hc, line), time.perf_counter() + 20.0,
                  RecoveryConfig(stretch_time=5.0), seed=3)
    zigzag = resample_path(path, 3 * len(path))
    zigzag[1:-1] += np.random.default_rng(0).normal(0, 0.02, zigzag[1:-1].shape)  # detours to cut
    zigzag = zigzag[[k for k in range(len(zigzag)) if k in (0, len(zigzag) - 1) or hc.is_valid(zigzag[k])]]
    if not hc.path_valid(zigzag):
        zigzag = path
    out = shortcut(hc, zigzag, np.random.default_rng(1), RecoveryConfig(shortcut_time=600.0))  # iterations, not time, end it
    length = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=-1).sum())  # noqa: E731
    assert length(out) <= length(zigzag) + 1e-9
    np.testing.assert_array_equal(out[0], zigzag[0])
    np.testing.assert_array_equal(out[-1], zigzag[-1])
    assert hc.path_valid(out)
    assert mujoco_free(panda, prob.scene, out, allowed_contacts=prob.allowed_contacts)


def test_shortcuts_keep_the_margin(panda, shelf_case):
    """Shortcuts judged by the inflated checker keep >= the margin wherever they replace the path, so the
    finished path's clearance is at least min(the input's clearance, the margin)."""
    import time

    prob, hc, line = shelf_case
    path = repair(hc, line, colliding_stretches(hc, line), time.perf_counter() + 20.0,
                  RecoveryConfig(stretch_time=5.0), seed=3)
    margin = 0.02
    wide = margin_checker(panda, prob.scene, prob.allowed_contacts, hc.resolution, margin)
    cfg = RecoveryConfig(shortcut_time=2.0)
    out = finish_path(hc, path, 24, np.random.default_rng(2), cfg, shortcut_checker=wide)
    c_in, c_out = path_clearance(hc, path), path_clearance(hc, out)
    # up to re-discretisation: the laid-out path's segments are checked at other states than the input's
    assert c_out >= min(c_in, margin) - 2e-4
    assert hc.path_valid(out) and len(out) >= 24


def test_shortcuts_never_cut_through_an_allowed_contact(arm2):
    """A grasped object's contact is allowed along the path, but a strict shortcut checker keeps a path that
    went around it from being straightened through it (the allowed checker alone would)."""
    from gadget_jax.planning.ompl import plan_ompl

    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.4, 0.25, 0.1], "radius": 0.06}]})
    q0, q1 = np.array([-0.8, 0.65]), np.array([1.8, 0.65])
    strict = HostChecker(arm2, scene)
    allowed = HostChecker(arm2, scene, (("link2", "ball"),))
    assert allowed.motion_valid(q0, q1) and not strict.motion_valid(q0, q1)  # the straight sweep hits the ball
    around = plan_ompl(arm2, scene, q0, q1, time_limit=5.0, seed=4, simplify=False).path
    cfg = RecoveryConfig(shortcut_time=2.0)
    cut = finish_path(allowed, around, 16, np.random.default_rng(0), cfg)
    assert not strict.path_valid(cut)  # straightened through the allowed ball
    kept = finish_path(allowed, around, 16, np.random.default_rng(0), cfg,
                      shortcut_checker=margin_checker(arm2, scene, (), allowed.resolution, 0.0))
    assert strict.path_valid(kept) and allowed.path_valid(kept)


def test_one_discretisation_and_the_certificate_catches_what_the_states_miss(arm2):
    """HostChecker, check_paths and certify visit the same states (a 1.5 rad sweep at 0.5 rad: -1, -0.5, 0, 0.5);
    a 1 mm ball at q1 = -0.25 lies between them, so both discrete checks pass the sweep, but the continuous-time
    certificate does not, and finish_path returns no path that is not certified (before this commit a second
    check at check_paths' power-of-two states was the guard; tabletop 84 of results/everyday/test_cpu)."""
    from gadget_jax.check.certify import path_states

    probe = HostChecker(arm2, parse_scene({"obstacles": []}))
    tip = probe.sphere_centres(np.array([-0.25, 0.0]))[3]
    radial = np.r_[tip[:2] / np.linalg.norm(tip[:2]), 0.0]
    ball = tip + radial * (float(arm2.sphere_radius[3]) + 0.001)  # overlaps the tip sphere by 1 mm
    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": ball.tolist(), "radius": 0.002}]})
    hc = HostChecker(arm2, scene, resolution=0.5)
    sweep = np.array([[-1.0, 0.0], [0.5, 0.0]])
    np.testing.assert_allclose(hc.path_states(sweep), path_states(sweep, 0.5), atol=1e-7)
    np.testing.assert_allclose(path_states(sweep, 0.5)[:, 0], [-1.0, -0.5, 0.0, 0.5], atol=1e-7)
    assert hc.path_valid(sweep)  # the states miss the ball
    assert check_paths(arm2, scene, sweep, resolution=0.5).valid  # the same states
    assert not hc.path_certified(sweep)
    assert finish_path(hc, sweep, 2, np.random.default_rng(0), RecoveryConfig(shortcut=False)) is None
    assert finish_path(hc, sweep, 4, np.random.default_rng(0), RecoveryConfig(shortcut=False)) is None


def test_finish_path_never_returns_a_path_that_fails_its_check(arm2):
    """A check at a fixed resolution is discrete: a segment valid at its own states can fail once laid out on
    more points (a 5 mm ball between the states of a 2 rad sweep checked at 0.5 rad, met by the states of
    the 4-point layout). The continuous sweep hits the ball, so finish_path returns no path (before this commit
    it returned the sweep as it was checked), while a sweep away from the ball comes back certified."""
    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.0955, -0.02955, 0.1],
                                        "radius": 0.005}]})
    hc = HostChecker(arm2, scene, resolution=0.5)
    sweep = np.array([[-1.0, 0.0], [1.0, 0.0]])
    assert hc.path_valid(sweep) and not hc.path_valid(resample_path(sweep, 4))
    for cfg in (RecoveryConfig(), RecoveryConfig(shortcut=False)):
        assert finish_path(hc, sweep, 4, np.random.default_rng(0), cfg) is None
    away = np.array([[0.5, 0.0], [1.5, 0.0]])
    assert hc.path_certified(away)
    out = finish_path(hc, away, 4, np.random.default_rng(0), RecoveryConfig(shortcut=False))
    assert out is not None and hc.path_certified(out)
    fine = HostChecker(arm2, scene, resolution=0.01)
    assert not fine.path_valid(sweep)
    assert finish_path(fine, sweep, 4, np.random.default_rng(0), RecoveryConfig()) is None


def test_repair_replans_segments_that_graze_closer_than_the_keep_margin(arm2):
    """A sample segment that clears an obstacle by less than `KEEP_MARGIN` passes the float64 host check but can
    fail a float32 re-check: under plan's repair checker (`margin_checker` with KEEP_MARGIN) it is a colliding
    stretch, and the repaired path clears the obstacle by at least KEEP_MARGIN at every checked state."""
    import time

    from gadget_jax.planning.recovery import KEEP_MARGIN

    path = resample_path(np.array([[-1.2, 0.4], [1.2, 0.4]]), 16)

    def ball(r):
        return parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.75, 0.0, 0.1], "radius": r}]})

    probe = HostChecker(arm2, ball(0.02))
    gap = float(probe.scene_distances(probe.path_states(path)).min())
    assert gap > 0.01  # the ball is beside the sweep; grow it until the sweep grazes it by 0.3 KEEP_MARGIN
    scene = ball(0.02 + gap - 0.3 * KEEP_MARGIN)
    hc = HostChecker(arm2, scene)
    keep = margin_checker(arm2, scene, (), hc.resolution, KEEP_MARGIN)
    assert hc.path_valid(path) and not keep.path_valid(path)
    assert colliding_stretches(hc, path) == [] and colliding_stretches(keep, path)
    out = repair(keep, path, colliding_stretches(keep, path), time.perf_counter() + 10.0,
                 RecoveryConfig(stretch_time=2.0), seed=1)
    assert out is not None and hc.path_valid(out)
    assert float(hc.scene_distances(hc.path_states(out)).min()) >= KEEP_MARGIN - 1e-9


def test_rank_prefers_fewer_stretches(panda, shelf_case):
    prob, hc, line = shelf_case
    free = resample_path(np.stack([prob.q_start, prob.q_start]), len(line))
    paths = np.stack([line, free, line])
    ranked = rank_for_repair(hc, paths, np.array([0.5, 0.0, 0.4]), RecoveryConfig(num_repair=2))
    # the free path (no stretch) is no repair candidate; equal stretch counts keep intensity order
    assert [i for i, _ in ranked] == [2, 0]
    assert rank_for_repair(hc, paths, np.zeros(3), RecoveryConfig(num_repair=0)) == []


# -------------------------------------------------------------------------------------------
# plan() on the 2-link arm with the tiny random network: its samples collide with a wall of balls


@pytest.fixture(scope="module")
def wall():
    """Balls across the arm2 workspace between Q_START's and Q_GOAL's links, with a gap to pass."""
    return parse_scene({"obstacles": [
        {"type": "sphere", "name": f"b{k}", "position": [0.45 * np.cos(a), 0.45 * np.sin(a), 0.1], "radius": 0.06}
        for k, a in enumerate(np.linspace(0.2, 1.2, 5))]})


Q_START = np.array([-0.3, 0.2], np.float32)
Q_GOAL = np.array([1.8, -0.4], np.float32)


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=4)


def test_plan_recovers_when_every_sample_collides(arm2, wall, tiny_model, cfg):
    pure = plan(arm2, wall, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, recover=False)
    assert pure.status is PlanStatus.NO_VALID_SAMPLE and pure.source is None and pure.path is None
    assert "repair_s" not in pure.timings
    res = plan(arm2, wall, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=60.0)
    assert res.success and res.source in ("repaired", "fallback"), res.message
    np.testing.assert_array_equal(res.path[0], Q_START)
    np.testing.assert_array_equal(res.path[-1], Q_GOAL)
    assert len(res.path) >= cfg.model.denoiser.horizon
    assert bool(np.asarray(check_paths(arm2, wall, res.path[None]).valid)[0])
    assert mujoco_free(arm2, wall, res.path)
    assert {"repair_s", "fallback_s", "shortcut_s"} <= set(res.timings)
    parts = sum(v for k, v in res.timings.items() if k != "total_s")
    assert parts <= res.timings["total_s"] + 1e-6
    assert res.path_length == pytest.approx(float(np.linalg.norm(np.diff(res.path, axis=0), axis=-1).sum()))
    assert res.clearance >= 0.0


def test_recovered_paths_always_pass_the_fine_check(arm2, tiny_model, cfg):
    """Random ball scenes: whatever recovery returns passes the 0.01 rad check (never a colliding path)."""
    rng = np.random.default_rng(7)
    returned = 0
    for _ in range(3):
        balls = [{"type": "sphere", "position": [*(0.45 * np.array([np.cos(a), np.sin(a)])), 0.1], "radius": 0.05}
                 for a in rng.uniform(-2.0, 2.5, 4)]
        scene = parse_scene({"obstacles": balls})
        hc = HostChecker(arm2, scene)
        if not (hc.is_valid(Q_START) and hc.is_valid(Q_GOAL)):
            continue
        res = plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=30.0)
        if res.success:
            returned += 1
            assert bool(np.asarray(check_paths(arm2, scene, res.path[None]).valid)[0]), res.source
    assert returned >= 1


def test_plan_rejects_a_bad_budget_or_recovery_config(arm2, tiny_model, cfg):
    for bad in (0.0, -1.0, float("nan"), float("inf"), "5"):
        with pytest.raises(ConfigurationError, match="time_budget"):
            plan(arm2, parse_scene({"obstacles": []}), Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=bad)
    with pytest.raises(ConfigurationError, match="recovery"):
        plan(arm2, parse_scene({"obstacles": []}), Q_START, Q_GOAL, model=tiny_model, cfg=cfg, recovery={"pad": 1})
    with pytest.raises(ConfigurationError, match="RecoveryConfig"):
        RecoveryConfig(stretch_time=0.0)


class _GrazeChecker:
    """A checker of 2-D points that cuts a segment into states no more than `res` apart from its first end (as
    `HostChecker.motion_valid` does) and forbids two discs: a thin one that a segment can pass between its states
    while a piece of it fails, and one that keeps the L's diagonal from being a shortcut."""

    res = 0.1
    discs = ((np.array([0.55, 0.0]), 0.012), (np.array([0.4, 0.4]), 0.3))  # the thin one, and one in the L's corner

    def motion_valid(self, q0, q1) -> bool:
        n = max(1, int(np.ceil(np.max(np.abs(q1 - q0)) / self.res)))
        states = q0 + np.linspace(0.0, 1.0, n + 1)[:, None] * (q1 - q0)
        return all(bool(np.all(np.linalg.norm(states - c, axis=1) > r)) for c, r in self.discs)

    def path_valid(self, path) -> bool:
        return all(self.motion_valid(path[k], path[k + 1]) for k in range(len(path) - 1))


def test_shortcut_checks_the_pieces_of_the_segments_it_cuts():
    """An L-shaped path whose first segment misses a thin disc between its states: every shortcut of it, over 200
    seeds, passes the same checker segment by segment (the pieces p[k0] -> a and b -> p[k1 + 1] that a shortcut
    leaves are cut into other states than their segments were; before the fix some outputs failed here)."""
    hc = _GrazeChecker()
    path = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    assert hc.path_valid(path) and not hc.motion_valid(path[0], np.array([0.56, 0.0]))  # a piece that hits it
    for seed in range(200):
        out = shortcut(hc, path, np.random.default_rng(seed), RecoveryConfig(shortcut_time=600.0, shortcut_iters=5))
        assert hc.path_valid(out), (seed, out)


def test_the_fallback_on_a_pool_of_workers_returns_a_valid_path(arm2):
    """`recovery.fallback` with a `portfolio.FallbackPool`: rounds of tries in two spawned processes, the wider
    checker for one of them, reach a path the query's checker accepts; no time gives None; one worker is refused."""
    from gadget_jax.planning.portfolio import FallbackPool

    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1],
                                        "radius": 0.08}]})
    hc = HostChecker(arm2, scene, (), 0.05)
    wide = recovery.margin_checker(arm2, scene, (), 0.05, 0.002)
    qs, qg = np.array([0.3, -0.5]), np.array([-1.2, 1.0])
    with FallbackPool(2) as pool:
        pool.start()
        path = recovery.fallback(hc, qs, qg, 30.0, seed=3, wide=wide, pool=pool)
        assert path is not None and hc.path_valid(path)
        np.testing.assert_allclose(path[[0, -1]], np.stack([qs, qg]), atol=1e-9)
        assert recovery.fallback(hc, qs, qg, 0.0, seed=3, wide=wide, pool=pool) is None
    with pytest.raises(ConfigurationError, match="workers must be an int >= 2"):
        FallbackPool(1)
    with pytest.raises(ConfigurationError, match="fallback_workers"):
        recovery.RecoveryConfig(fallback_workers=0)
