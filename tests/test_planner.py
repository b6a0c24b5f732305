"""User-facing planner: statuses (success, start/goal in collision, goal unreachable), goal poses by IK,
voxel input, typed errors. A tiny random network on the 2-link arm, so success is only asserted where
every path is valid (an empty scene, where arm2 cannot collide with itself)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError, PlanningError
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.planning.plan import GadgetPlan, PlanStatus, path_clearance, plan
from gadget_jax.robot.arm import fk_tcp
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.primitives import Scene

Q_START = np.array([0.3, -0.5], np.float32)
Q_GOAL = np.array([-1.2, 1.0], np.float32)


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=4)


@pytest.fixture(scope="module")
def colliding_q(arm2, one_sphere) -> np.ndarray:
    """A configuration of arm2 that touches the ball of `one_sphere`."""
    checker = HostChecker(arm2, one_sphere)
    for a in np.linspace(-2.4, 2.4, 49):
        for b in np.linspace(-2.7, 2.7, 55):
            if not checker.is_valid([a, b]):
                return np.array([a, b], np.float32)
    raise AssertionError("no colliding configuration found")


def tcp_pose(arm2, q) -> tuple[np.ndarray, np.ndarray]:
    pos, rot = jax.jit(fk_tcp)(arm2, jnp.asarray(q, jnp.float32))
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.asarray(rot, np.float64).reshape(-1))
    return np.asarray(pos, np.float64), quat


@pytest.mark.parametrize("compiled", [True, False])
def test_path_clearance_is_the_min_distance_over_the_checked_states(arm2, one_sphere, compiled):
    """path_clearance equals the smallest `distances(q)[0]` over every segment's `motion_states` (the states
    the checker checks) and the last waypoint, which `path_states` lists, for the compiled checker and the
    numpy one; one waypoint is its own distance."""
    from gadget_jax.check.host_numpy import NumpyHostChecker

    hc = (HostChecker if compiled else NumpyHostChecker)(arm2, one_sphere, resolution=0.03)
    rng = np.random.default_rng(0)
    for num in (2, 3, 9):
        path = np.cumsum(rng.normal(0, 0.2, (num, 2)), axis=0)
        path[1] = path[0]  # a zero-length segment checks one state
        states = np.concatenate([hc.motion_states(a, b)[:-1] for a, b in zip(path[:-1], path[1:])] + [path[-1:]])
        np.testing.assert_array_equal(hc.path_states(path), states)  # the same floats, in order
        want = min(NumpyHostChecker(arm2, one_sphere).distances(q)[0] for q in states)
        assert path_clearance(hc, path) == pytest.approx(want, abs=1e-9)
    assert path_clearance(hc, path[:1]) == pytest.approx(NumpyHostChecker(arm2, one_sphere).distances(path[0])[0],
                                                         abs=1e-9)


def test_plan_succeeds_where_every_path_is_valid(arm2, tiny_model, cfg):
    res = plan(arm2, Scene(), Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=1.0, recover=False)
    assert isinstance(res, GadgetPlan) and res.success and res.status is PlanStatus.SUCCESS
    assert res.source == "diffusion"
    assert res.samples.valid.all()
    k = int(np.argmin(res.samples.path_length))
    np.testing.assert_array_equal(res.path, res.samples.paths[k])
    np.testing.assert_array_equal(res.path[0], Q_START)
    np.testing.assert_array_equal(res.path[-1], Q_GOAL)
    assert res.path_length == pytest.approx(res.samples.path_length.min())
    assert res.clearance == np.inf  # no obstacles
    assert set(res.timings) == {"ends_s", "ik_s", "voxelize_s", "sample_s", "check_s", "total_s"}
    assert res.timings["ends_s"] > 0 and sum(v for k, v in res.timings.items() if k != "total_s") <= res.timings["total_s"]
    assert res.raise_for_status() is res
    # with recovery on (the default) the same sample comes back shortcut: never longer, same ends
    rec = plan(arm2, Scene(), Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=1.0)
    assert rec.success and rec.source == "diffusion" and len(rec.path) >= len(res.path)
    assert rec.path_length <= res.path_length + 1e-6
    np.testing.assert_array_equal(rec.path[[0, -1]], res.path[[0, -1]])
    assert set(rec.timings) == set(res.timings) | {"repair_s", "fallback_s", "shortcut_s"}
    assert rec.timings["repair_s"] == rec.timings["fallback_s"] == 0.0


@pytest.mark.parametrize("device", [False, True])
def test_start_or_goal_in_collision_is_a_status(arm2, one_sphere, tiny_model, cfg, colliding_q, device):
    """Also with the device call, which `plan` launches before it checks the ends: their status, no path."""
    res = plan(arm2, one_sphere, colliding_q, Q_GOAL, model=tiny_model, cfg=cfg, device=device)
    assert res.status is PlanStatus.START_IN_COLLISION and not res.success
    assert res.path is None and res.samples is None and np.isnan(res.path_length)
    with pytest.raises(PlanningError, match="start_in_collision"):
        res.raise_for_status()
    res = plan(arm2, one_sphere, Q_START, colliding_q, model=tiny_model, cfg=cfg, device=device)
    assert res.status is PlanStatus.GOAL_IN_COLLISION and res.path is None


def test_goal_pose_by_ik(arm2, tiny_model, cfg):
    pos, quat = tcp_pose(arm2, [0.5, 0.8])
    res = plan(arm2, Scene(), Q_START, goal_pose=(pos, quat), model=tiny_model, cfg=cfg, resolution=1.0)
    assert res.success
    reached, _ = tcp_pose(arm2, res.q_goal)
    np.testing.assert_allclose(reached, pos, atol=3e-3)
    np.testing.assert_array_equal(res.path[-1], res.q_goal)
    flat = np.concatenate([[3.0, 0.0, 0.1], quat])  # 3 m away: out of reach
    res = plan(arm2, Scene(), Q_START, goal_pose=flat, model=tiny_model, cfg=cfg, ik_restarts=2)
    assert res.status is PlanStatus.GOAL_UNREACHABLE and res.q_goal is None


def test_voxel_input_checks_against_voxels(arm2, tiny_model, cfg):
    """With a VoxelSet, every sample's verdict is its verdict against the voxel cubes: the same cubes given as a
    Scene of boxes to the primitives checker (`check_paths`, an independent code path) agree sample by sample,
    on a mix of valid and colliding samples; the plan succeeds exactly when one is valid."""
    ball = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.0, 0.55, 0.1], "radius": 0.06}]})
    vox = scene_voxels(ball, n_max=64)
    res = plan(arm2, vox, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=0.5, recover=False)
    valid = np.asarray(res.samples.valid)
    assert 0 < valid.sum() < len(valid), valid
    assert res.success and res.source == "diffusion"
    pts, mask, h = np.asarray(vox.points), np.asarray(vox.mask), 0.5 * vox.voxel_size
    cubes = parse_scene({"obstacles": [{"type": "box", "position": [float(v) for v in c], "quaternion": [1, 0, 0, 0],
                                        "half_extents": [h, h, h]} for c in pts[mask]]})
    exact = check_paths(arm2, cubes, res.samples.paths, resolution=0.5)
    np.testing.assert_array_equal(np.asarray(exact.valid), valid)
    assert np.all(res.samples.min_clearance < 1.0)  # distances to the ball's voxels, not +inf


def test_an_end_in_collision_with_voxels_says_which_body_enters_which_cube(arm2, tiny_model, cfg):
    """On voxels, GOAL_IN_COLLISION names the robot body, the cube and the depth (`explain_voxel_collision`): the
    depth is the deepest sphere-vs-cube overlap (`sphere_voxel_distances`), the cube the one it enters."""
    from gadget_jax.check.voxels import sphere_voxel_distances
    from gadget_jax.perception.voxels import VoxelSet
    from gadget_jax.robot.arm import fk_spheres

    c = np.asarray(fk_spheres(arm2, jnp.asarray(Q_GOAL, jnp.float32)))
    cube = np.round(c[-1] / 0.03) * 0.03 + 0.015  # a 3 cm lattice cube at (or beside) the last sphere
    pts = np.zeros((8, 3), np.float32)
    pts[0] = cube
    vox = VoxelSet(points=jnp.asarray(pts), mask=jnp.arange(8) == 0, voxel_size=0.03)
    depth = -1e3 * float(jnp.min(sphere_voxel_distances(jnp.asarray(c), arm2.sphere_radius, vox)))
    assert depth > 0
    res = plan(arm2, vox, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=0.5)
    assert res.status == PlanStatus.GOAL_IN_COLLISION
    at = ", ".join(f"{x:.3f}" for x in cube)
    assert f"{depth:.1f} mm into the 3 cm voxel cube at ({at}) m" in res.message and "robot body '" in res.message, \
        res.message


def test_malformed_input_raises(arm2, tiny_model, cfg):
    kw = {"model": tiny_model, "cfg": cfg}
    pose = np.array([0.3, 0.2, 0.1, 1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ConfigurationError, match="exactly one"):
        plan(arm2, Scene(), Q_START, **kw)
    with pytest.raises(ConfigurationError, match="exactly one"):
        plan(arm2, Scene(), Q_START, Q_GOAL, goal_pose=pose, **kw)
    with pytest.raises(ConfigurationError, match="non-finite"):
        plan(arm2, Scene(), [np.nan, 0.0], Q_GOAL, **kw)
    with pytest.raises(ConfigurationError, match="shape"):
        plan(arm2, Scene(), Q_START, [0.0, 0.1, 0.2], **kw)
    with pytest.raises(ConfigurationError, match="unit norm"):
        plan(arm2, Scene(), Q_START, goal_pose=pose * 2, **kw)
    with pytest.raises(ConfigurationError, match="cfg.model"):
        plan(arm2, Scene(), Q_START, Q_GOAL, model=tiny_model,
             cfg=SamplerConfig(model=tiny_model.cfg.with_horizon(32)))
    with pytest.raises(ConfigurationError, match="check must be one of"):
        plan(arm2, Scene(), Q_START, Q_GOAL, check="first", **kw)
    with pytest.raises(ConfigurationError, match="lambda_cfg must be 0"):
        plan(arm2, Scene(), Q_START, Q_GOAL, model=tiny_model, cfg=dataclasses.replace(cfg, cond_only=True),
             guide=GuideParams.create(lambda_cfg=1.0))


def test_demo_and_cli_refuse_to_run_without_a_checkpoint(tmp_path, arm2, capsys):
    from experiments import demo
    from experiments import plan as plan_cli
    from gadget_jax.scene.files import Problem, save_problems

    problem = str(tmp_path / "problem.json")
    save_problems([Problem(robot=arm2.xml_path, scene=Scene(), q_start=(0.0, 0.0), q_goal=(0.5, 0.5))], problem)
    missing = str(tmp_path / "no_checkpoint")
    for main in (lambda: demo.main(["--checkpoint", missing]),
                 lambda: plan_cli.main(["--problem", problem, "--checkpoint", missing])):
        with pytest.raises(SystemExit, match="^2$"):  # the CLIs' status for bad input
            main()
        assert "make train" in capsys.readouterr().err
