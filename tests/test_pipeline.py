"""Scan -> twin -> time parameterisation -> physics execution (gadget_jax.perception.twin, timing, execute)."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.cameras import backproject, ray_model, render_depth
from gadget_jax.perception.twin import ee_camera, inside_boxes, merge_boxes, scan, tcp_pose, twin_scene
from gadget_jax.perception.voxels import DEFAULT_GRID
from gadget_jax.scene.primitives import Box, Scene, Sphere
from gadget_jax.sim.execution import execute, execution_model
from gadget_jax.sim.timing import concatenate, joint_limits, max_deviation, time_parameterise


def _configs(robot, num: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lim = np.asarray(robot.q_limits, float)
    home = np.asarray(robot.q_home, float)
    return np.clip(home + rng.normal(0.0, 0.4, (num, robot.dof)), lim[:, 0], lim[:, 1])


def test_ee_camera_follows_mujoco_fk(panda):
    """The camera's centre and axes are the TCP site's pose from MuJoCo's own kinematics."""
    m = panda.mj_model
    d = mujoco.MjData(m)
    site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tcp")
    for q in _configs(panda, 4):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        cam = ee_camera(panda, q)
        np.testing.assert_allclose(cam.position, d.site_xpos[site], atol=2e-5)
        np.testing.assert_allclose(cam.rotation, d.site_xmat[site].reshape(3, 3), atol=2e-5)
        p, r = tcp_pose(panda, q)
        np.testing.assert_allclose(np.asarray(cam.target) - p, 0.5 * r[:, 2], atol=1e-6)  # looks along TCP z


def _wall_scene(panda, qs) -> Scene:
    """A box 0.35 m in front of the first camera, and a sphere in front of the second."""
    obs = []
    for k, q in enumerate(qs[:2]):
        p, r = tcp_pose(panda, q)
        c = p + 0.35 * r[:, 2]
        obs.append(Box(position=tuple(c), quaternion=(1.0, 0.0, 0.0, 0.0), half_extents=(0.12, 0.12, 0.04), name=f"b{k}")
                   if k == 0 else Sphere(position=tuple(c), radius=0.08, name=f"s{k}"))
    return Scene(tuple(obs))


def test_twin_contains_every_seen_obstacle_point(panda):
    """Every return of every scan camera (noise-free, so on a true obstacle surface) lies in a twin box."""
    qs = list(_configs(panda, 3, seed=1))
    scene = _wall_scene(panda, qs)
    carve, cams, depths = scan(panda, scene, qs)
    twin = twin_scene(carve.occupied)
    pts = np.concatenate([backproject(d, c) for d, c in zip(depths, cams)])
    assert len(pts) > 500 and carve.num_out_of_bounds == 0
    assert inside_boxes(pts, twin).all()
    # the points are real: the rays hit the obstacles (not the twin) where the depth says
    m, d = ray_model(panda, scene)
    assert np.array_equal(render_depth(m, d, cams[0]), depths[0])
    # and a point off every obstacle by two voxels is outside the twin (the check can fail)
    far = np.asarray(scene.obstacles[1].position) + np.array([0.0, 0.0, 0.08 + 2.5 * DEFAULT_GRID.voxel_size])
    assert not inside_boxes(far[None], twin)[0]


def test_merge_boxes_covers_exactly_the_occupied_voxels():
    rng = np.random.default_rng(0)
    base = rng.random((9, 7, 6)) < 0.35
    counts = []
    for occ in (base, np.transpose(base, (2, 0, 1)), np.transpose(base, (1, 2, 0))):  # the best order differs
        boxes = merge_boxes(occ)
        cover = np.zeros(occ.shape, int)
        for lo, hi in boxes:
            cover[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] += 1
        assert np.array_equal(cover, occ.astype(int))  # disjoint, union = occupied
        counts.append(len(boxes))
    assert len(set(counts)) == 1  # the fewest over all axis orders does not depend on the array's layout
    slab = np.zeros((6, 6, 4), bool)
    slab[1:5, :, 2] = True
    assert len(merge_boxes(slab)) == 1


def _line(q0, q1, num: int = 32) -> np.ndarray:
    w = np.linspace(0.0, 1.0, num)[:, None]
    return (1 - w) * q0 + w * q1


def test_time_parameterisation_respects_limits_and_rests_at_the_ends(panda):
    rng = np.random.default_rng(2)
    v, a = joint_limits("panda", panda.dof)
    q0, q1 = _configs(panda, 2, seed=3)
    path = _line(q0, q1) + 0.05 * np.sin(np.linspace(0, 3 * np.pi, 32))[:, None] * rng.normal(size=panda.dof)
    tr = time_parameterise(path, v, a, dt=0.002)
    assert np.all(np.abs(tr.qd) <= v * (1 + 1e-9)) and np.all(np.abs(tr.qdd) <= a * (1 + 1e-9))
    # tight: some joint runs close to a limit (not trivially slow)
    assert max(np.max(np.abs(tr.qd) / v), np.sqrt(np.max(np.abs(tr.qdd) / a))) > 0.9
    np.testing.assert_allclose(tr.q[0], path[0], atol=1e-12)
    np.testing.assert_allclose(tr.q[-1], path[-1], atol=1e-12)
    assert np.all(tr.qd[[0, -1]] == 0.0) and np.all(tr.qdd[[0, -1]] == 0.0)
    # the reported velocity and acceleration are those of the reported positions (finite differences)
    fd_v = np.gradient(tr.q, tr.t, axis=0)
    np.testing.assert_allclose(fd_v[2:-2], tr.qd[2:-2], atol=2e-3 * v.max())
    fd_a = np.gradient(tr.qd, tr.t, axis=0)
    np.testing.assert_allclose(fd_a[2:-2], tr.qdd[2:-2], atol=2e-2 * a.max())
    # it passes through every waypoint, at the reported times
    at = np.stack([np.interp(tr.waypoint_times, tr.t, tr.q[:, j]) for j in range(panda.dof)], 1)
    np.testing.assert_allclose(at, path, atol=5e-3)
    assert max_deviation(path, tr) < 0.02
    both = concatenate([tr, time_parameterise(path[::-1], v, a, dt=0.002)])
    assert both.duration == pytest.approx(2 * tr.duration) and np.all(np.diff(both.t) > 0)
    with pytest.raises(ConfigurationError, match="limits must be"):
        time_parameterise(path, -v, a)
    with pytest.raises(ConfigurationError, match=r"T >= 2"):
        time_parameterise(path[:1], v, a)


def test_execution_flags_a_path_through_an_obstacle_and_passes_a_free_one(panda):
    """Physics execution: the same motion is contact-free in free space and flagged with a sphere on its way."""
    q0 = np.asarray(panda.q_home, float)
    q1 = q0 + np.array([1.5, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0])  # the hand sweeps ~0.4 m sideways
    path = _line(q0, q1)
    tr = time_parameterise(path, *joint_limits("panda", panda.dof))
    mid = tcp_pose(panda, path[len(path) // 2])[0]
    free = execute(execution_model(panda, Scene((Sphere(position=(0.0, 0.0, -2.0), radius=0.05, name="far"),))), panda, tr)
    assert not free.contact and free.num_contact_steps == 0 and np.isnan(free.first_contact_s)
    assert free.tracking_error_max < 0.02 and free.final_error < 1e-3  # the servos track the reference
    hit = execute(execution_model(panda, Scene((Sphere(position=tuple(mid), radius=0.06, name="ball"),))), panda, tr)
    assert hit.contact and hit.contact_obstacles == ("ball",) and hit.max_penetration > 0
    assert 0.0 < hit.first_contact_s < tr.duration


def test_execution_does_not_count_allowed_contacts(panda):
    """The ball on the hand's way is a contact, unless every robot body the ball touches may touch it; an allowed
    pair naming a body or obstacle the model lacks is refused."""
    from gadget_jax.sim.execution import allowed_geom_pairs

    q0 = np.asarray(panda.q_home, float)
    path = _line(q0, q0 + np.array([1.5, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0]))
    tr = time_parameterise(path, *joint_limits("panda", panda.dof))
    mid = tcp_pose(panda, path[len(path) // 2])[0]
    m = execution_model(panda, Scene((Sphere(position=tuple(mid), radius=0.06, name="ball"),)))
    hit = execute(m, panda, tr)
    assert hit.contact
    hand_only = execute(m, panda, tr, allowed_contacts=(("hand", "ball"),))
    every = tuple((b, "ball") for b in panda.body_names[1:])
    free = execute(m, panda, tr, allowed_contacts=every)
    assert not free.contact and free.num_contact_steps == 0
    assert hand_only.num_contact_steps <= hit.num_contact_steps
    with pytest.raises(ConfigurationError):
        allowed_geom_pairs(m, (("hand", "no_such_obstacle"),))
    with pytest.raises(ConfigurationError):
        allowed_geom_pairs(m, (("no_such_body", "ball"),))


def test_execution_model_excludes_allowed_pairs_from_collision(panda):
    """An allowed (body, obstacle) pair is a MuJoCo exclude: the hand passes into its target instead of stopping."""
    ball = Sphere(position=(0.5, 0.0, 0.5), radius=0.05, name="ball")
    m = execution_model(panda, Scene((ball,)), allowed_contacts=(("hand", "ball"),))
    plain = execution_model(panda, Scene((ball,)))
    assert m.nexclude == plain.nexclude + 1  # the arm's own self-collision excludes, and this one
    ids = sorted((m.body("hand").id, m.body("obstacle/ball").id))
    assert (ids[0] << 16) + ids[1] in set(m.exclude_signature.tolist())
    assert (ids[0] << 16) + ids[1] not in set(plain.exclude_signature.tolist())
    with pytest.raises(ConfigurationError):
        execution_model(panda, Scene((ball,)), allowed_contacts=(("hand", "nope"),))
