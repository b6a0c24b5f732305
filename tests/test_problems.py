"""Tests of gadget_jax/problems.py: valid, separated, deterministic problems; goal-region goals
by mink IK; grasp goals with their allowed contacts (task families); ready-like starts; `solve_ik`;
`PlanningError` when no problem exists."""

from __future__ import annotations

import inspect
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.planning.problems import MIN_SEPARATION, READY_NOISE, grasp_contacts, sample_problem
from gadget_jax.robot.arm import fk_tcp, random_configs, validate_configs
from gadget_jax.robot.ik import gripper_bodies, solve_ik
from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import GoalRegion, generate_scene, generate_scene_with_regions

_IK = inspect.signature(solve_ik).parameters
POS_TOL, ROT_TOL = _IK["pos_tol"].default, _IK["rot_tol"].default  # m, rad
FK_TOL = 1e-5  # float32 FK vs the float64 IK


@pytest.fixture(scope="module")
def panda_tcp(panda):
    """Jitted float32 TCP forward kinematics of the Panda: q (7,) -> (position (3,), rotation (3, 3))."""
    return jax.jit(lambda q: fk_tcp(panda, q))


def _assert_valid_problem(robot, scene, prob) -> None:
    qs, qg = np.asarray(prob.q_start), np.asarray(prob.q_goal)
    assert prob.robot == robot.name and prob.scene == scene
    assert qs.shape == qg.shape == (robot.dof,)
    validate_configs(robot, np.stack([qs, qg]))  # raises outside the joint limits
    hc = HostChecker(robot, scene)
    assert hc.is_valid(qs) and hc.is_valid(qg)
    assert np.all(check_paths(robot, scene, np.stack([qs, qg])[:, None, :]).valid)
    assert np.linalg.norm(qg - qs) >= MIN_SEPARATION


@pytest.mark.parametrize("name", ["panda", "gen3_6dof", "ur5"])
def test_spheres_problems_are_valid(robots, name):
    robot = robots[name]
    for seed in (0, 1):
        scene = generate_scene("spheres", seed)
        prob = sample_problem(robot, scene, seed, name=f"p{seed}", meta=(("seed", seed),))
        _assert_valid_problem(robot, scene, prob)
        assert prob.name == f"p{seed}" and prob.meta == (("seed", seed),)


def test_same_seed_same_problem(panda):
    scene, regions = generate_scene_with_regions("spheres", 5)
    a, b, c = (sample_problem(panda, scene, s) for s in (11, 11, 12))
    assert a == b
    assert a.q_start != c.q_start and a.q_goal != c.q_goal
    shelf, regions = generate_scene_with_regions("shelf", 5)  # mink IK (daqp) is deterministic too
    assert sample_problem(panda, shelf, 3, regions) == sample_problem(panda, shelf, 3, regions)


# seeds whose scenes hold 5-8 boxes and nothing else: they share one check_paths compilation
@pytest.mark.parametrize("family,seeds", [("shelf", (1, 2, 3)), ("bin", (1, 2, 3))])
def test_region_goals(panda, panda_tcp, family, seeds):
    for seed in seeds:
        scene, regions = generate_scene_with_regions(family, seed)
        assert regions
        prob = sample_problem(panda, scene, seed, regions)
        _assert_valid_problem(panda, scene, prob)
        pos, rot = (np.asarray(a, np.float64) for a in panda_tcp(jnp.asarray(prob.q_goal, jnp.float32)))
        # the IK target was drawn inside some region: the TCP is within POS_TOL of it ...
        excess = [np.max(np.abs((pos - np.asarray(r.center)) @ quat_to_mat_np(r.quaternion)) - np.asarray(r.half_extents))
                  for r in regions]
        k = int(np.argmin(excess))
        assert excess[k] <= POS_TOL + FK_TOL, f"{family} {seed}: TCP {pos} outside every region by {min(excess):.4f} m"
        # ... and the TCP z axis points along that region's approach
        angle = math.acos(float(np.clip(rot[:, 2] @ np.asarray(regions[k].approach), -1.0, 1.0)))
        assert angle <= ROT_TOL + FK_TOL, f"{family} {seed}: approach off by {angle:.4f} rad"


def test_solve_ik_reaches_a_reachable_pose(panda, panda_tcp):
    lim = np.asarray(panda.q_limits)
    qs = np.asarray(random_configs(panda, jax.random.key(0), 3), np.float64)
    offsets = np.asarray(jax.random.uniform(jax.random.key(1), (3, panda.dof), minval=-0.3, maxval=0.3))
    for q_true, dq in zip(qs, offsets):
        pos, rot = (np.asarray(a, np.float64) for a in panda_tcp(jnp.asarray(q_true, jnp.float32)))
        q_init = np.clip(q_true + dq, lim[:, 0], lim[:, 1])
        q = solve_ik(panda, pos, rot, q_init)
        assert q is not None
        assert np.all((q >= lim[:, 0]) & (q <= lim[:, 1]))
        got_pos, got_rot = (np.asarray(a, np.float64) for a in panda_tcp(jnp.asarray(q, jnp.float32)))
        assert np.linalg.norm(got_pos - pos) <= POS_TOL + FK_TOL
        # rotation angle of got_rot^T rot
        cos = np.clip((np.trace(got_rot.T @ rot) - 1.0) / 2.0, -1.0, 1.0)
        assert math.acos(cos) <= ROT_TOL + 1e-3  # acos near 1 amplifies float32 rounding


def test_solve_ik_unreachable_returns_none(panda):
    assert solve_ik(panda, np.array([3.0, 0.0, 0.5]), np.eye(3), np.asarray(panda.q_home), max_iters=30) is None


def test_planning_error_when_impossible(panda):
    filled = parse_scene({"obstacles": [{"type": "sphere", "position": [0.0, 0.0, 0.5], "radius": 2.0}]})
    with pytest.raises(PlanningError, match="no valid start/goal"):
        sample_problem(panda, filled, 0, max_tries=2)
    free = generate_scene("spheres", 0)
    with pytest.raises(PlanningError, match="no valid start/goal pair found in 5 tries"):
        sample_problem(panda, free, 0, max_tries=5, min_separation=100.0)  # beyond the joint-space diameter
    far = (GoalRegion(name="far", center=(3.0, 0.0, 0.5), half_extents=(0.05, 0.05, 0.05)),)
    with pytest.raises(PlanningError, match="no valid start/goal pair found in 2 tries"):
        sample_problem(panda, free, 0, far, max_tries=2)


# ---------------------------------------------------------------------------------------------
# Grasp goals (task families)


def test_gripper_bodies_and_grasp_contacts(panda):
    assert gripper_bodies(panda) == ("hand", "left_finger", "right_finger")
    scene, targets = generate_scene_with_regions("crate", 0)
    assert grasp_contacts(panda, targets[0]) == tuple((b, targets[0].obstacle) for b in gripper_bodies(panda))


def test_bad_start_kind_and_mixed_targets(panda):
    scene, targets = generate_scene_with_regions("crate", 0)
    with pytest.raises(ConfigurationError, match="start must be one of"):
        sample_problem(panda, scene, 0, targets, start="home")
    region = GoalRegion(name="r", center=(0.5, 0.0, 0.3), half_extents=(0.05, 0.05, 0.05))
    with pytest.raises(ConfigurationError, match="cannot be mixed"):
        sample_problem(panda, scene, 0, (*targets, region))


# (family, scene seeds): a few seeds per family, Panda only (each problem costs IK calls)
_GRASP_CASES = [("tabletop", (1,)), ("tabletop_under", (1,)), ("crate", (1,)), ("cage", (0,)), ("bookshelf", (0,))]


@pytest.fixture(scope="module")
def grasp_problems(panda):
    """(family, scene, targets, problem) for the `_GRASP_CASES` (problem seed = scene seed * 1000)."""
    out = []
    for family, seeds in _GRASP_CASES:
        for seed in seeds:
            scene, targets = generate_scene_with_regions(family, seed)
            out.append((family, scene, targets, sample_problem(panda, scene, seed * 1000, targets, start="mixed")))
    return out


def test_grasp_problems_are_valid_with_their_contacts_only(panda, panda_tcp, grasp_problems):
    touching = 0
    for family, scene, targets, prob in grasp_problems:
        meta = dict(prob.meta)
        target = {t.name: t for t in targets}[meta["grasp"]]
        assert meta["grasp_object"] == target.obstacle and meta["approach"] == list(target.approach)
        assert meta["start"] in ("random", "ready")
        # the allowed contacts name the gripper bodies and the grasped object only
        assert prob.allowed_contacts == tuple((b, target.obstacle) for b in ("hand", "left_finger", "right_finger"))
        qs, qg = np.asarray(prob.q_start), np.asarray(prob.q_goal)
        validate_configs(panda, np.stack([qs, qg]))
        assert np.linalg.norm(qg - qs) >= MIN_SEPARATION
        both = np.stack([qs, qg])[:, None, :]
        with_contacts = check_paths(panda, scene, both, allowed_contacts=prob.allowed_contacts)
        hc = HostChecker(panda, scene, prob.allowed_contacts)
        assert np.all(with_contacts.valid) and hc.is_valid(qs) and hc.is_valid(qg), family
        # the start touches nothing; the goal touches nothing but the grasped object
        strict = check_paths(panda, scene, both)
        assert strict.valid[0] and HostChecker(panda, scene).is_valid(qs)
        others = tuple((b, o.name) for o in scene.obstacles for b in ("hand", "left_finger", "right_finger")
                       if o.name != target.obstacle)
        assert np.all(check_paths(panda, scene, both, allowed_contacts=others).valid == strict.valid)
        if not strict.valid[1]:  # the fingers touch the object: invalid without the contacts, both checkers
            touching += 1
            assert not HostChecker(panda, scene).is_valid(qg)
        # the TCP is at the target, its z axis along the stated approach
        pos, rot = (np.asarray(a, np.float64) for a in panda_tcp(jnp.asarray(qg, jnp.float32)))
        assert np.linalg.norm(pos - np.asarray(target.position)) <= POS_TOL + FK_TOL
        angle = math.acos(float(np.clip(rot[:, 2] @ np.asarray(target.approach), -1.0, 1.0)))
        assert angle <= ROT_TOL + 1e-3
    assert touching >= 1, "no goal in the cases touches its object: the contact rule went untested"


def test_grasp_problems_are_deterministic(panda, grasp_problems):
    family, scene, targets, prob = grasp_problems[0]
    seed = _GRASP_CASES[0][1][0]
    again = sample_problem(panda, scene, seed * 1000, targets, start="mixed")
    assert json.dumps(again.to_dict()) == json.dumps(prob.to_dict())
    other = sample_problem(panda, scene, seed * 1000 + 1, targets, start="mixed")
    assert other.to_dict() != prob.to_dict()


def test_ready_starts_are_near_home_and_valid(panda):
    scene, targets = generate_scene_with_regions("bookshelf", 0)
    prob = sample_problem(panda, scene, 5, targets, start="ready")
    assert dict(prob.meta)["start"] == "ready"
    assert np.max(np.abs(np.asarray(prob.q_start) - np.asarray(panda.q_home))) <= READY_NOISE + 1e-12
    assert HostChecker(panda, scene).is_valid(np.asarray(prob.q_start))
    # the original sampler's draws are unchanged with the default start: no start entry in the meta
    sphere_scene = generate_scene("spheres", 5)
    assert "start" not in dict(sample_problem(panda, sphere_scene, 11).meta)


# ---------------------------------------------------------------------------------------------
# Previous-grasp starts (start="previous_grasp" / "varied"; the composed family's start mode)


@pytest.fixture(scope="module")
def previous_grasp_problems(panda):
    """(scene, targets, seed, problem) for the first three composed scenes (from seed 0) where a
    previous-grasp start exists (about four in five scenes have one)."""
    out = []
    for seed in range(12):
        scene, targets = generate_scene_with_regions("composed", seed)
        try:
            out.append((scene, targets, seed, sample_problem(panda, scene, seed * 1000, targets, start="previous_grasp")))
        except PlanningError:
            continue
        if len(out) == 3:
            return out
    raise AssertionError(f"only {len(out)} of 12 composed scenes gave a previous-grasp start")


def test_previous_grasp_starts_are_valid_under_mujoco_and_at_another_grasp(panda, panda_tcp, previous_grasp_problems):
    from gadget_jax.check.reference import reference_check
    from gadget_jax.planning.problems import PREVIOUS_GRASP_RETREAT

    for scene, targets, seed, prob in previous_grasp_problems:
        meta = dict(prob.meta)
        assert meta["start"] == "previous_grasp" and meta["start_grasp"] != meta["grasp"], seed
        assert meta["start_retreat"] in PREVIOUS_GRASP_RETREAT
        qs, qg = np.asarray(prob.q_start), np.asarray(prob.q_goal)
        validate_configs(panda, np.stack([qs, qg]))
        assert np.linalg.norm(qg - qs) >= MIN_SEPARATION
        # MuJoCo C: the start touches nothing (no allowed contacts), the goal nothing but its grasped object
        coll, dscene, dself = reference_check(panda, scene, qs[None])
        assert not coll[0] and dscene[0] > 0 and dself[0] > 0, seed
        coll, _, dself = reference_check(panda, scene, qg[None], prob.allowed_contacts)
        assert not coll[0] and dself[0] > 0, seed
        assert HostChecker(panda, scene).is_valid(qs)
        # the start's TCP is where the hand grasped the other target, backed off along its approach
        other = {t.name: t for t in targets}[meta["start_grasp"]]
        pos, rot = (np.asarray(a, np.float64) for a in panda_tcp(jnp.asarray(qs, jnp.float32)))
        want = np.asarray(other.position) - meta["start_retreat"] * np.asarray(other.approach)
        assert np.linalg.norm(pos - want) <= POS_TOL + FK_TOL
        assert math.acos(float(np.clip(rot[:, 2] @ np.asarray(other.approach), -1.0, 1.0))) <= ROT_TOL + 1e-3


def test_previous_grasp_starts_are_deterministic(panda, previous_grasp_problems):
    scene, targets, seed, prob = previous_grasp_problems[0]
    again = sample_problem(panda, scene, seed * 1000, targets, start="previous_grasp")
    assert json.dumps(again.to_dict()) == json.dumps(prob.to_dict())


def test_varied_start_shares_and_mixed_unchanged(panda):
    from experiments.data.make_testsets import problem_seed
    from gadget_jax.planning.problems import PREVIOUS_GRASP_SHARE, _start_kind
    from gadget_jax.scene.files import load_problems

    kinds = [_start_kind("varied", np.random.default_rng([s, 0x9A0B1E]), 2) for s in range(3000)]
    share = kinds.count("previous_grasp") / len(kinds)
    assert abs(share - PREVIOUS_GRASP_SHARE) < 0.03 and abs(kinds.count("ready") - kinds.count("random")) < 150
    assert "previous_grasp" not in {_start_kind("varied", np.random.default_rng([s, 0x9A0B1E]), 1) for s in range(300)}
    # "mixed" draws as before previous-grasp starts existed: the committed test sets' problems regenerate exactly
    prob = load_problems("data/testsets/panda_tabletop.json")[0]
    meta = dict(prob.meta)
    scene, targets = generate_scene_with_regions("tabletop", meta["scene_seed"])
    again = sample_problem(panda, scene, problem_seed(meta["scene_seed"]), targets, start="mixed")
    assert again.q_start == prob.q_start and again.q_goal == prob.q_goal and dict(again.meta)["start"] == meta["start"]


def test_previous_grasp_needs_two_targets(panda):
    scene, targets = generate_scene_with_regions("composed", 0)
    with pytest.raises(ConfigurationError, match="two grasp targets"):
        sample_problem(panda, scene, 0, targets[:1], start="previous_grasp")
