"""Robots: MJCF loading, both FK paths against MuJoCo, gradients, input validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import ARMS_DEFAULT_SUITE

from gadget_jax.check.reference import reference_sphere_centres
from gadget_jax.errors import ConfigurationError, RobotError
from gadget_jax.robot.arm import (
    ROBOT_NAMES,
    fk_spheres,
    fk_spheres_mjx,
    fk_tcp,
    load_robot,
    random_configs,
    validate_configs,
)

# libfranka's documented "ready" pose (0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4) puts the hand TCP
# (flange + 0.1034 m) at O_T_EE translation ~ (0.3069, 0.0, 0.4867) m (libfranka examples'
# printed robot state); robot_facts records the chain and the TCP offset, not this position.
PANDA_READY_TCP = np.array([0.3069, 0.0, 0.4867])


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_fk_spheres_equals_mujoco(robots, name):
    robot = robots[name]
    qs = random_configs(robot, jax.random.key(0), 100)
    got = np.asarray(jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))(qs))
    want = reference_sphere_centres(robot, qs)
    np.testing.assert_allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("name", ARMS_DEFAULT_SUITE)
def test_mjx_reference_equals_fast_fk(robots, name):
    robot = robots[name]
    qs = random_configs(robot, jax.random.key(1), 4)
    fast = jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))(qs)
    ref = jax.jit(jax.vmap(lambda q: fk_spheres_mjx(robot, q)))(qs)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), atol=1e-5)


def test_fk_tcp_equals_mujoco_site(robots):
    for robot in robots.values():
        q = random_configs(robot, jax.random.key(2), 1)[0]
        pos, rot = jax.jit(lambda q, r=robot: fk_tcp(r, q))(q)
        d = mujoco.MjData(robot.mj_model)
        d.qpos[:] = np.asarray(q)
        mujoco.mj_kinematics(robot.mj_model, d)
        np.testing.assert_allclose(np.asarray(pos), d.site_xpos[robot.tcp_site_id], atol=1e-5)
        np.testing.assert_allclose(np.asarray(rot).ravel(), d.site_xmat[robot.tcp_site_id], atol=1e-5)


def test_panda_ready_tcp_position(panda):
    pos, _ = fk_tcp(panda, panda.q_home)
    assert np.linalg.norm(np.asarray(pos) - PANDA_READY_TCP) < 1e-3


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_home_pose_free_of_self_collision(robots, name):
    robot = robots[name]
    m = robot.mj_model
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(robot.q_home)
    mujoco.mj_forward(m, d)
    assert d.ncon == 0, [(m.geom(c.geom1).name, m.geom(c.geom2).name) for c in d.contact[: d.ncon]]
    c = np.asarray(fk_spheres(robot, robot.q_home))
    i, j = np.asarray(robot.self_pairs).T
    r = np.asarray(robot.sphere_radius)
    assert np.all(np.linalg.norm(c[i] - c[j], axis=-1) - r[i] - r[j] > 0)


def test_fk_gradient_matches_finite_differences(panda):
    w = jnp.linspace(-1.0, 1.0, panda.num_spheres * 3).reshape(-1, 3)
    f = jax.jit(lambda q: jnp.sum(w * fk_spheres(panda, q)))
    q = panda.q_home + 0.1
    eps, eye = 1e-3, jnp.eye(panda.dof)
    fd = (jax.vmap(f)(q + eps * eye) - jax.vmap(f)(q - eps * eye)) / (2 * eps)
    np.testing.assert_allclose(np.asarray(jax.grad(f)(q)), np.asarray(fd), atol=2e-3, rtol=2e-3)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_fk_spheres_frames_by_runs_equal_the_gather_bit_for_bit_and_add_no_scatter(robots, name, monkeypatch):
    """`arm.SPHERE_FRAMES = "runs"` gives each sphere its body's frame by broadcasting it over the body's run of
    spheres: the same centres as the gather, bit for bit, and the same gradient up to the order of its sums (a sum
    over each run instead of a scatter-add), with no gather or scatter in the gradient's program (the gather form
    has both); the runs split the spheres wherever the body changes, in any order."""
    from gadget_jax.robot import arm

    robot = robots[name]
    qs = np.asarray(random_configs(robot, jax.random.key(5), 16))
    out, text = {}, {}
    for form in ("gather", "runs"):
        monkeypatch.setattr(arm, "SPHERE_FRAMES", form)
        f = jax.jit(jax.vmap(jax.value_and_grad(lambda q: jnp.sum(jnp.sin(3.0 * fk_spheres(robot, q))))))
        out[form] = jax.tree.map(np.asarray, (f(qs), jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))(qs)))
        text[form] = f.lower(qs).as_text()
    (value_g, grad_g), centres_g = out["gather"]
    (value_r, grad_r), centres_r = out["runs"]
    np.testing.assert_array_equal(centres_g, centres_r)
    np.testing.assert_allclose(value_r, value_g, rtol=1e-5)  # a sum over the spheres, fused otherwise
    np.testing.assert_allclose(grad_r, grad_g, rtol=1e-5, atol=1e-5 * np.abs(grad_g).max())
    assert "scatter" in text["gather"] and "scatter" not in text["runs"] and "gather" not in text["runs"]
    runs = arm._sphere_runs(robot)
    assert [b for b, _, _ in runs] == sorted(set(robot.sphere_body)) and runs[-1][2] == robot.num_spheres

    class Unsorted:
        sphere_body = (1, 1, 2, 1, 3, 3)

    assert arm._sphere_runs(Unsorted) == [(1, 0, 2), (2, 2, 3), (1, 3, 4), (3, 4, 6)]


def test_self_pairs_match_mujoco_filtering(arm2, panda):
    # arm2: base-link1 is excluded, link1-link2 is parent-child -> only base/c0 vs link2/c0 remains
    assert np.asarray(arm2.self_pairs).tolist() == [[0, 3]]
    # Panda: no pair inside one body, none in the recommended exclusions
    bodies = np.asarray(panda.sphere_body)
    i, j = np.asarray(panda.self_pairs).T
    assert np.all(bodies[i] != bodies[j])
    names = {tuple(sorted((panda.body_names[a], panda.body_names[b]))) for a, b in zip(bodies[i], bodies[j])}
    assert ("hand", "link7") not in names and ("link0", "link1") not in names
    assert ("hand", "link5") in names  # the pair the facts report as the closest at home


def test_load_robot_errors(tmp_path):
    with pytest.raises(RobotError, match="unknown robot"):
        load_robot("kuka")
    no_spheres = tmp_path / "bare.xml"
    no_spheres.write_text('<mujoco><worldbody><body><joint type="hinge"/><geom size="0.1"/>'
                          '<site name="tcp"/></body></worldbody></mujoco>')
    with pytest.raises(RobotError, match="no collision spheres"):
        load_robot(no_spheres)
    no_tcp = tmp_path / "notcp.xml"
    no_tcp.write_text('<mujoco><worldbody><body><joint type="hinge"/>'
                      '<geom size="0.1" group="3"/></body></worldbody></mujoco>')
    with pytest.raises(RobotError, match="tcp"):
        load_robot(no_tcp)
    slide = tmp_path / "slide.xml"
    slide.write_text('<mujoco><worldbody><body><joint type="slide"/><geom size="0.1" group="3"/>'
                     '<site name="tcp"/></body></worldbody></mujoco>')
    with pytest.raises(RobotError, match="hinge"):
        load_robot(slide)


def test_validate_configs_errors(panda):
    with pytest.raises(ConfigurationError, match=r"\(\.\.\., 7\)"):
        validate_configs(panda, np.zeros(6))
    q = np.asarray(panda.q_home).copy()
    q[2] = np.nan
    with pytest.raises(ConfigurationError, match="non-finite"):
        validate_configs(panda, q)
    q = np.asarray(panda.q_home).copy()
    q[3] = 0.5  # joint 4 upper limit is -0.0698
    with pytest.raises(ConfigurationError, match=r"q: joint 3 \(panda_joint4\) = 0.5000 rad is outside its limits "
                                                 r"\[-3.0718, -0.0698\] rad"):
        validate_configs(panda, q)
    with pytest.raises(ConfigurationError, match=r"joint 3 \(panda_joint4\) = 0.5000 rad at index \(1, 3\) is outside"):
        validate_configs(panda, np.stack([np.asarray(panda.q_home), q]))
    with pytest.raises(ConfigurationError, match="shape"):
        fk_spheres(panda, jnp.zeros(6))
    np.testing.assert_array_equal(validate_configs(panda, panda.q_home), np.asarray(panda.q_home))


def test_the_robot_pytree_carries_no_mjx_model_yet_its_mx_is_the_model():
    """A jitted call that takes a `Robot` flattens only its four arrays (not the MJX model's ~120, which cost ~0.26 ms
    a call to flatten on the 2-core CPU: `python -m experiments.bench --only dispatch`); `Robot.mx` is still the MJX
    model of its C model, built once an object with concrete arrays even when first asked for inside a trace (a robot
    closed over by a jitted function), and a replaced robot builds its own."""
    import jax
    from mujoco import mjx

    panda = load_robot("panda")  # a fresh object: its `mx` not yet built
    leaves = jax.tree_util.tree_leaves(panda)
    assert len(leaves) == 4, [getattr(x, "shape", x) for x in leaves]
    q = jnp.asarray(panda.q_home)
    np.testing.assert_allclose(jax.jit(lambda x: fk_spheres_mjx(panda, x))(q), fk_spheres(panda, q), atol=1e-5)
    assert isinstance(panda.mx, mjx.Model) and panda.mx is panda.mx  # built inside that trace, concrete
    np.testing.assert_array_equal(np.asarray(panda.mx.geom_pos), panda.mj_model.geom_pos.astype(np.float32))
    grown = panda.replace(sphere_radius=panda.sphere_radius + 0.01)
    assert isinstance(grown.mx, mjx.Model) and len(jax.tree_util.tree_leaves(grown)) == 4
