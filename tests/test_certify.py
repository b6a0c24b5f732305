"""The continuous-time certificate (gadget_jax.check.certify): its rate bounds hold on every arm, a path it certifies
has no contact at 20x finer states (MuJoCo's C collision at 0.0005 rad on the Panda), it catches a graze that the
checked states miss, and the device's fixed refinement never certifies what the host's adaptive one does not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.certify import (
    CERT_EPS,
    certify_device,
    certify_path,
    lever_arms,
    ordered_states,
    pair_lever_arms,
    path_states,
    robot_levers,
)
from gadget_jax.check.device import check_paths, scene_check_inputs, self_distances
from gadget_jax.check.reference import reference_check
from gadget_jax.robot.arm import fk_spheres
from gadget_jax.scene.files import parse_scene


@pytest.mark.parametrize("name", ["panda", "gen3_7dof", "gen3_6dof", "ur5"])
def test_rate_bounds_hold(robots, name):
    """|c_s(q + dq) - c_s(q)| <= sum_j |dq_j| R_sj for every sphere, and the same for the self pairs' distances,
    over random configurations and steps up to 0.3 rad (float64 MuJoCo-free FK in float32: 1e-6 m slack)."""
    robot = robots[name]
    R, P = lever_arms(robot), pair_lever_arms(robot)
    assert np.all(R >= 0) and R.max() < 2.0
    rng = np.random.default_rng(0)
    lim = np.asarray(robot.q_limits, np.float64)
    q = rng.uniform(lim[:, 0], lim[:, 1], size=(200, robot.dof))
    dq = rng.normal(size=q.shape) * rng.uniform(0.001, 0.3, size=(200, 1))
    fk = jax.jit(jax.vmap(lambda x: fk_spheres(robot, x)))
    c0, c1 = np.asarray(fk(jnp.asarray(q, jnp.float32))), np.asarray(fk(jnp.asarray(q + dq, jnp.float32)))
    moved = np.linalg.norm(c1 - c0, axis=-1)  # (200, S)
    assert np.all(moved <= np.abs(dq) @ R.T + 1e-6)
    sd = jax.jit(jax.vmap(lambda c: self_distances(robot, c)))
    changed = np.abs(np.asarray(sd(jnp.asarray(c1))) - np.asarray(sd(jnp.asarray(c0))))
    assert np.all(changed <= np.abs(dq) @ P.T + 1e-6)
    bound = np.abs(dq) @ R.T
    live = bound.max(axis=0) > 0  # the base's spheres never move
    assert np.median((moved / np.maximum(bound, 1e-12)).max(axis=0)[live]) > 0.3  # not vacuously loose


def test_ordered_states_are_the_checked_states(panda):
    rng = np.random.default_rng(1)
    p = np.cumsum(rng.normal(0, 0.03, size=(16, 7)), axis=0).astype(np.float32)
    states, used, over = ordered_states(jnp.asarray(p), jnp.float32(0.01))
    np.testing.assert_allclose(np.asarray(states)[: int(used)], path_states(p, 0.01), atol=1e-6)
    assert not bool(over)
    np.testing.assert_array_equal(path_states(p, 0.01)[[0, -1]], p[[0, -1]])


def test_the_certificate_catches_a_graze_between_the_checked_states(arm2):
    """A 1 mm ball between the 0.5 rad states of a sweep: both discrete checks pass, the certificate does not; a
    sweep clear of it certifies, with a clearance no larger than the true one at 1000x finer states."""
    from gadget_jax.check.host import HostChecker

    tip = HostChecker(arm2, parse_scene({"obstacles": []})).sphere_centres(np.array([-0.25, 0.0]))[3]
    radial = np.r_[tip[:2] / np.linalg.norm(tip[:2]), 0.0]
    ball = tip + radial * (float(arm2.sphere_radius[3]) + 0.001)
    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": ball.tolist(), "radius": 0.002}]})
    sweep = np.array([[-1.0, 0.0], [0.5, 0.0]])
    assert check_paths(arm2, scene, sweep, resolution=0.5).valid
    cert = certify_path(arm2, scene, sweep, resolution=0.5)
    assert not cert.certified and cert.clearance < 0  # a refined state lies in the ball
    clear = np.array([[0.5, 0.0], [1.5, 0.3]])
    cert = certify_path(arm2, scene, clear, resolution=0.5)
    fine = check_paths(arm2, scene, clear, resolution=0.0005)
    assert cert.certified and CERT_EPS < cert.clearance <= fine.min_distance + 1e-6


def test_certified_panda_paths_have_no_contact_at_half_a_milliradian(panda):
    """Bi-RRT-like paths through a shelf of the validation set: each certified one passes MuJoCo's C collision at
    every state 0.0005 rad apart, and the device's certificate certifies no path the host's does not."""
    import gadget_jax as gj
    from gadget_jax.planning.ompl import plan_ompl, resample_path

    probs = gj.load_problems("data/valsets/panda_shelf.json")[:3]
    certified = 0
    for k, p in enumerate(probs):
        res = plan_ompl(panda, p.scene, p.q_start, p.q_goal, "rrtconnect", time_limit=30.0, simplify=True, seed=k)
        if not res.success:
            continue
        path = resample_path(res.path, 24).astype(np.float32)
        cert = certify_path(panda, p.scene, path, allowed_contacts=p.allowed_contacts)
        arrays, allow = scene_check_inputs(panda, p.scene, p.allowed_contacts)
        arrays = arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=())
        dev = jax.jit(certify_device)(panda, arrays, allow, robot_levers(panda), jnp.asarray(path), jnp.float32(0.01))
        assert bool(dev.certified) <= cert.certified
        if not cert.certified:
            continue
        certified += 1
        dense = path_states(path, 0.0005)
        coll, dscene, dself = reference_check(panda, p.scene, dense, allowed_contacts=p.allowed_contacts)
        assert not coll.any(), f"problem {k}: {coll.sum()} of {len(dense)} states in contact"
        assert min(dscene.min(), dself.min()) >= cert.clearance - 1e-6  # the certified clearance is a lower bound
    assert certified >= 2


def test_the_device_certifies_a_path_into_a_goal_a_hair_from_an_obstacle(panda):
    """Crate 8 and shelf 54 of the Panda test sets end 123 um and 16 um from an obstacle: the last interval needs
    7-10 halvings, more than one 64-way split gives, so the device certifies them only with its second split.
    Such a path passes MuJoCo at 0.0005 rad, with the device's clearance below MuJoCo's smallest distance; plain
    RRTConnect into shelf 54's goal grazes the board and neither certificate accepts it."""
    from gadget_jax.check.host import HostChecker
    from gadget_jax.planning import retreat
    from gadget_jax.planning.ompl import plan_ompl, resample_path
    from gadget_jax.planning.recovery import KEEP_MARGIN, margin_checker, rrt_try
    from gadget_jax.scene.files import load_problems

    run = jax.jit(certify_device)
    for fam, idx in (("crate", 8), ("shelf", 54)):
        p = load_problems(f"data/testsets/panda_{fam}.json.gz", panda)[idx]
        hc = HostChecker(panda, p.scene, p.allowed_contacts, 0.01)
        arrays, allow = scene_check_inputs(panda, p.scene, p.allowed_contacts)
        arrays = arrays.replace(sphere_ids=(), box_ids=(), cyl_ids=())
        lead, tail = retreat.clear_ends(hc, p.q_start, p.q_goal, 0.0025, KEEP_MARGIN + retreat.RETREAT_EXTRA)
        middle = rrt_try(margin_checker(panda, p.scene, p.allowed_contacts, 0.01, 0.002), lead[-1], tail[-1], 5.0, 1)
        path = resample_path(retreat.join(lead, middle, tail), 64).astype(np.float32)
        dev = run(panda, arrays, allow, robot_levers(panda), jnp.asarray(path), jnp.float32(0.01))
        assert bool(dev.certified) and certify_path(panda, p.scene, path, allowed_contacts=p.allowed_contacts).certified
        dense = path_states(path, 0.0005)
        coll, dscene, dself = reference_check(panda, p.scene, dense, allowed_contacts=p.allowed_contacts)
        assert not coll.any() and min(dscene.min(), dself.min()) >= float(dev.clearance) - 1e-6
    for seed in (1, 2):  # OMPL's paths as found (laid out on other waypoints, one of them happens to clear the board)
        graze = np.asarray(plan_ompl(panda, p.scene, p.q_start, p.q_goal, "rrtconnect", time_limit=5.0, simplify=True,
                                     seed=seed).path, np.float32)
        assert not certify_path(panda, p.scene, graze, allowed_contacts=p.allowed_contacts).certified
        assert not bool(run(panda, arrays, allow, robot_levers(panda), jnp.asarray(graze), jnp.float32(0.01)).certified)
