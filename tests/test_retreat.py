"""Certified retreats from ends within a hair of an obstacle (`gadget_jax.planning.retreat`), on the test problem whose
fallback paths the certificate refused on 2026-12-25: Panda shelf 54, its goal 16 um from a board."""

import numpy as np
import pytest

from experiments.audit import audit_path
from gadget_jax.check.certify import state_distances
from gadget_jax.check.host import HostChecker
from gadget_jax.model.config import ModelConfig
from gadget_jax.planning import retreat, stages
from gadget_jax.planning.query import prepare_query
from gadget_jax.planning.recovery import KEEP_MARGIN, margin_checker, rrt_try
from gadget_jax.robot.arm import load_robot
from gadget_jax.scene.files import load_problems

TARGET = 0.0025  # m, `plan`'s default planning margin (2 mm) plus `RETREAT_EXTRA`


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def shelf54(panda):
    prob = load_problems("data/testsets/panda_shelf.json.gz", panda)[54]
    return prob, HostChecker(panda, prob.scene, prob.allowed_contacts, 0.01)


def test_the_goal_retreats_to_the_margin_in_certified_steps(panda, shelf54):
    prob, hc = shelf54
    d_goal = float(hc.scene_distances(np.asarray(prob.q_goal)[None])[0])
    assert 0 < d_goal < 1e-4  # the case: valid, but too close for any grown-sphere planner
    tail = retreat.retreat(hc, prob.q_goal, TARGET)
    assert tail is not None and len(tail) >= 2 and np.array_equal(tail[0], np.asarray(prob.q_goal, np.float64))
    d = state_distances(panda, prob.scene, np.stack(tail), allowed_contacts=prob.allowed_contacts)[0].min(axis=1)
    assert d[-1] >= TARGET and np.all(np.diff(d) > 0)  # every step raises the smallest distance
    assert hc.path_certified(np.stack(tail))
    assert margin_checker(panda, prob.scene, prob.allowed_contacts, 0.01, 0.002).is_valid(tail[-1])


def test_an_end_that_is_clear_already_keeps_itself(shelf54):
    prob, hc = shelf54
    lead = retreat.retreat(hc, prob.q_start, TARGET)  # the start clears the shelf by 28 cm
    assert len(lead) == 1 and np.array_equal(lead[0], np.asarray(prob.q_start, np.float64))


def test_a_retreat_short_of_its_minimum_is_none(panda, shelf54):
    prob, hc = shelf54
    assert retreat.retreat(hc, prob.q_goal, 0.5) is None  # half a metre from everything: out of a retreat's reach
    partial = retreat.retreat(hc, prob.q_goal, 0.5, minimum=0.003)
    assert partial is not None and len(partial) >= 2 and hc.path_certified(np.stack(partial))
    d = state_distances(panda, prob.scene, np.stack(partial), allowed_contacts=prob.allowed_contacts)[0].min(axis=1)
    assert 0.003 <= d[-1] < 0.5


def test_a_grasp_inside_a_cage_retreats_with_its_spheres_near_the_bars_together(panda):
    """Cage 8's goal has two spheres within 0.62 mm of the bars and five within 5 mm: a step up one sphere's gradient
    brings another closer (it stalled at 1.9 mm), the linear program's step clears them all."""
    prob = load_problems("data/testsets/panda_cage.json.gz", panda)[8]
    hc = HostChecker(panda, prob.scene, prob.allowed_contacts, 0.01)
    tail = retreat.retreat(hc, prob.q_goal, TARGET)
    assert tail is not None and hc.path_certified(np.stack(tail))
    assert state_distances(panda, prob.scene, tail[-1][None], allowed_contacts=prob.allowed_contacts)[0].min() >= TARGET


def test_rrtconnect_between_the_retreats_is_certified_and_passes_mujoco_at_a_finer_resolution(panda, shelf54):
    """Plain RRTConnect into this goal grazes the board between its states (0 of 10 seeds certified on 2026-12-25);
    planned with 2 mm spheres between the retreats' inner ends, the joined path is certified and MuJoCo C finds no
    contact at 0.0005 rad."""
    prob, hc = shelf54
    lead, tail = retreat.clear_ends(hc, prob.q_start, prob.q_goal, TARGET, KEEP_MARGIN + retreat.RETREAT_EXTRA)
    wide = margin_checker(panda, prob.scene, prob.allowed_contacts, 0.01, 0.002)
    middle = rrt_try(wide, lead[-1], tail[-1], 5.0, seed=3)
    assert middle is not None
    path = retreat.join(lead, middle, tail)
    assert np.array_equal(path[0], prob.q_start) and np.array_equal(path[-1], prob.q_goal)
    assert hc.path_certified(path)
    assert audit_path(panda, prob, path, resolution=0.0005) is None


def test_the_fallback_plans_between_the_retreats_only_where_an_end_is_close(panda, shelf54):
    prob, hc = shelf54
    q = prepare_query(panda, prob.scene, prob.q_start, prob.q_goal, None, model_cfg=ModelConfig(), cfg=None, guide=None, key=None,
                      allowed_contacts=prob.allowed_contacts, resolution=0.01, ik_restarts=8, voxels=None, check="all",
                      recover=True, time_budget=5.0, recovery=None, t0=0.0)
    goal = np.asarray(prob.q_goal, np.float64)
    keep, wide = stages.keep_checker(q, hc, goal), stages.plan_checker(q)
    a, b, lead, tail, _ = stages.fallback_ends(q, hc, goal, keep)
    assert np.array_equal(a, q.q_start) and not np.array_equal(b, goal) and len(tail) >= 2
    assert wide.is_valid(a) and wide.is_valid(b)  # the fallback can plan between them with grown spheres
    # the same query to a goal 1 cm back along the retreat: no retreat, the ends and checkers unchanged
    far = retreat.retreat(hc, goal, 0.01)[-1]
    a, b, lead, tail, f_keep = stages.fallback_ends(q, hc, far, keep)
    assert np.array_equal(b, far) and len(lead) == len(tail) == 1 and f_keep is keep


def test_a_repaired_stretch_that_ends_at_the_goal_arrives_by_its_retreat(panda):
    """Bin 78's goal is 5 um from the bin: the repair plans the colliding stretch that ends there to the retreat's
    inner end, and the retreat joins it to the goal."""
    import time

    from gadget_jax.planning.recovery import RecoveryConfig, colliding_stretches, repair

    prob = load_problems("data/testsets/panda_bin.json.gz", panda)[78]
    hc = HostChecker(panda, prob.scene, prob.allowed_contacts, 0.01)
    path = np.linspace(prob.q_start, prob.q_goal, 64)
    stretches = colliding_stretches(hc, path)
    assert stretches and stretches[-1][1] == len(path) - 1  # the last stretch ends at the goal
    lead, tail = retreat.clear_ends(hc, prob.q_start, prob.q_goal, TARGET, KEEP_MARGIN + retreat.RETREAT_EXTRA)
    assert len(lead) == 1 and len(tail) >= 2
    wide = margin_checker(panda, prob.scene, prob.allowed_contacts, 0.01, 0.002)
    out = repair(hc, path, stretches, time.perf_counter() + 10.0, RecoveryConfig(), 0, wide, None, tail)
    assert out is not None and np.array_equal(out[-len(tail):], np.stack(tail[::-1]))
    assert np.array_equal(out[0], path[0]) and hc.path_certified(out)


def test_an_end_near_sensed_voxels_retreats_from_the_cubes(panda):
    """From a `VoxelSet` (perception output) the retreat reads the cubes' distances: shelf 1's goal is 0.23 mm from
    the cubes of every surface voxel."""
    from gadget_jax.perception.voxels import scene_voxels

    prob = load_problems("data/testsets/panda_shelf.json.gz", panda)[1]
    vox = scene_voxels(prob.scene, n_max=8192)
    hc = HostChecker(panda, vox, prob.allowed_contacts, 0.01)
    assert 0 < hc.scene_distances(np.asarray(prob.q_goal)[None])[0] < 1e-3
    tail = retreat.retreat(hc, prob.q_goal, TARGET)
    assert tail is not None and len(tail) >= 2 and hc.path_certified(np.stack(tail))
    assert hc.scene_distances(tail[-1][None])[0] >= TARGET
