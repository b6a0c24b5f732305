"""The compiled HostChecker: FK equals MuJoCo's, verdicts equal the numpy reference, bad input, the fallback."""

from __future__ import annotations

import importlib
import sys
import warnings

import jax
import mujoco
import numpy as np
import pytest

from gadget_jax.check import host as hostcheck
from gadget_jax.check.host_numpy import NumpyHostChecker
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.arm import ROBOT_NAMES, random_configs
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import generate_scene
from gadget_jax.scene.primitives import Scene


def _states(robot, key: int, num: int) -> np.ndarray:
    """Random states, a few of them out of limits (by 0.01 rad and by 1e-7 rad, inside the 1e-6 tolerance)
    and one with a NaN joint."""
    qs = np.asarray(random_configs(robot, jax.random.key(key), num), np.float64)
    lim = np.asarray(robot.q_limits, np.float64)
    qs[::37, 0] = lim[0, 1] + 0.01
    qs[5::37, 1] = lim[1, 0] - 1e-7
    qs[7, 2] = np.nan
    return qs


def _every_type(panda, base: str, seed: int) -> tuple[Scene, tuple[tuple[str, str], ...]]:
    """A generated scene plus a tilted cylinder and a can between the Panda's fingers at home that the
    hand and fingers may touch (as a grasp's allowed contacts)."""
    c = NumpyHostChecker(panda, Scene(())).sphere_centres(np.asarray(panda.q_home, np.float64))
    fingers = np.isin(panda.sphere_body, [panda.body_names.index(b) for b in ("left_finger", "right_finger")])
    extra = parse_scene({"obstacles": [
        {"type": "cylinder", "name": "post", "position": [0.45, -0.2, 0.35], "quaternion": [0.9239, 0.3827, 0.0, 0.0],
         "radius": 0.06, "half_length": 0.25},
        {"type": "sphere", "name": "can", "position": c[fingers].mean(axis=0).tolist(), "radius": 0.03}]})
    allowed = tuple((b, "can") for b in ("hand", "left_finger", "right_finger"))
    return Scene(generate_scene(base, seed).obstacles + extra.obstacles), allowed


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_sphere_centres_equal_mj_kinematics(robots, name):
    robot = robots[name]
    hc = hostcheck.HostChecker(robot, generate_scene("spheres", 0))
    m = robot.mj_model
    d = mujoco.MjData(m)
    lim = np.asarray(robot.q_limits, np.float64)
    qs = np.random.default_rng(0).uniform(lim[:, 0] - 0.5, lim[:, 1] + 0.5, (50, robot.dof))  # limits do not matter
    for q in qs:
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        np.testing.assert_allclose(hc.sphere_centres(q), d.geom_xpos[list(robot.sphere_geom_ids)], rtol=0, atol=1e-9)


def test_verdicts_equal_reference(panda):
    """States and motions on scenes with spheres, boxes and cylinders and an allowed contact that matters,
    out-of-limit and NaN states: the compiled checker equals the numpy checker (MuJoCo kinematics) state
    by state and motion by motion; num_checks counts the states checked. (Both checkers against
    check_paths: test_collision.test_host_checker_batches_states_and_chunks_motions, which shares its
    JAX compilation with the other checker tests there.)"""
    for base, seed in (("spheres", 4), ("shelf", 4)):  # scenes where the home pose is free
        scene, allowed = _every_type(panda, base, seed)
        hc, ref = hostcheck.HostChecker(panda, scene, allowed), NumpyHostChecker(panda, scene, allowed)
        near_home = np.asarray(panda.q_home) + np.random.default_rng(seed).normal(0, 0.03, (60, panda.dof))
        qs = np.concatenate([_states(panda, seed, 200), near_home])
        got = hc.states_valid(qs)
        assert 0.2 < got.mean() < 0.9 and not got[7] and not got[:200:37].any()
        np.testing.assert_array_equal(got, ref.states_valid(qs))
        np.testing.assert_array_equal(got, [hc.is_valid(q) for q in qs])
        # the allowed contact changes verdicts here, so the masks are exercised
        assert (NumpyHostChecker(panda, scene).states_valid(qs) != got).any()

        rng = np.random.default_rng(seed)
        free = qs[got]
        verdicts = []
        for k in range(32):  # 0.01 to ~0.4 rad motions from valid states, some ending out of limits
            q0 = free[k]
            q1 = q0 + rng.normal(0, 0.02 * (1 + k % 8), panda.dof)
            c0 = hc.num_checks
            ok = hc.motion_valid(q0, q1)
            assert ok == ref.motion_valid(q0, q1), k
            states = hc.motion_states(q0, q1)
            each = hc.states_valid(states)
            assert ok == each.all()
            assert hc.num_checks - c0 - len(states) == (len(states) if ok else int(np.argmin(each)) + 1)
            verdicts.append(ok)
        assert 0 < sum(verdicts) < len(verdicts)  # both outcomes occur
        path = np.stack([free[0], free[0] + 0.05, free[1], free[2]])
        assert hc.path_valid(path) == ref.path_valid(path) == all(
            ref.motion_valid(a, b) for a, b in zip(path[:-1], path[1:]))
        assert hc.path_valid(free[:1]) and not hc.path_valid(qs[7:8])


def test_scene_distances_equal_reference(panda):
    """The compiled batched scene distance equals the numpy checker's `distances(q)[0]` (MuJoCo kinematics)
    to 1e-9 m on scenes with sphere, box and cylinder obstacles and an allowed contact that changes the
    minimum, for random states (out of limits too: limits do not matter) and states near home whose
    spheres touch or penetrate the allowed can; the numpy checker's batched method is its loop."""
    kinds = {}
    for base, seed in (("spheres", 4), ("shelf", 4)):
        scene, allowed = _every_type(panda, base, seed)
        kinds[base] = {type(o).__name__ for o in scene.obstacles}
        hc, ref = hostcheck.HostChecker(panda, scene, allowed), NumpyHostChecker(panda, scene, allowed)
        near_home = np.asarray(panda.q_home) + np.random.default_rng(seed).normal(0, 0.03, (60, panda.dof))
        qs = np.concatenate([_states(panda, seed, 200), near_home])
        qs[7, 2] = 0.0  # _states' NaN joint: distances are defined for finite states
        want = np.array([ref.distances(q)[0] for q in qs])
        got = hc.scene_distances(qs)
        assert got.shape == (len(qs),) and (want < 0).any() and (want > 0).any()
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ref.scene_distances(qs), want, rtol=0, atol=0)
        np.testing.assert_allclose(hc.scene_distances(qs[3]), want[3:4], rtol=0, atol=1e-9)
        # the allowed contact is honoured: without it the can (which the fingers touch) sets the minimum of
        # near-home states; it can only lower a distance
        strict = hostcheck.HostChecker(panda, scene).scene_distances(near_home)
        assert (strict <= want[-60:] + 1e-9).all() and (strict < want[-60:] - 1e-3).mean() > 0.5
        np.testing.assert_allclose(strict, [NumpyHostChecker(panda, scene).distances(q)[0] for q in near_home],
                                   rtol=0, atol=1e-9)
    assert kinds["shelf"] == {"Sphere", "Box", "Cylinder"}
    assert (hostcheck.HostChecker(panda, Scene(())).scene_distances(qs[:3]) == np.inf).all()


def test_ur5_and_box_only_scene_equal_reference(robots):
    """A 6-dof arm (no allowed contact) on the bin scene (boxes only): states and motions."""
    robot = robots["ur5"]
    scene = generate_scene("bin", 2)
    hc, ref = hostcheck.HostChecker(robot, scene), NumpyHostChecker(robot, scene)
    qs = _states(robot, 1, 400)
    got = hc.states_valid(qs)
    assert 0.2 < got.mean() < 0.95
    np.testing.assert_array_equal(got, ref.states_valid(qs))
    rng = np.random.default_rng(1)
    for q0 in qs[got][:40]:
        q1 = q0 + rng.normal(0, 0.1, robot.dof)
        assert hc.motion_valid(q0, q1) == ref.motion_valid(q0, q1)


def test_bad_input(panda):
    hc = hostcheck.HostChecker(panda, generate_scene("bin", 0))
    with pytest.raises(ConfigurationError, match="shape"):
        hc.is_valid(np.zeros(6))
    with pytest.raises(ConfigurationError, match="shape"):
        hc.states_valid(np.zeros((3, 8)))
    with pytest.raises(ConfigurationError, match="shape"):
        hc.scene_distances(np.zeros((3, 8)))
    with pytest.raises(ConfigurationError, match="q1"):
        hc.motion_valid(np.zeros(7), np.zeros((2, 7)))
    with pytest.raises(ConfigurationError, match="path"):
        hc.path_valid(np.zeros((0, 7)))
    with pytest.raises(ConfigurationError, match="resolution"):
        hostcheck.HostChecker(panda, generate_scene("bin", 0), resolution=0.0)
    q = np.asarray(panda.q_home, np.float64)
    assert hc.is_valid(q)
    assert not hc.motion_valid(q, np.full(7, np.inf)) and not hc.motion_valid(q, np.full(7, np.nan))


def test_without_numba_falls_back_to_numpy_with_a_warning(monkeypatch, panda):
    """Where numba cannot be imported, importing the module warns and HostChecker is NumpyHostChecker."""
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            mod = importlib.reload(hostcheck)
        assert mod.HostChecker is NumpyHostChecker and not mod.COMPILED
        assert any(issubclass(w.category, RuntimeWarning) and "numba" in str(w.message) for w in caught)
    finally:
        monkeypatch.undo()
        mod = importlib.reload(hostcheck)
    assert mod.COMPILED and mod.HostChecker is not NumpyHostChecker
    assert mod.HostChecker(panda, generate_scene("bin", 0)).is_valid(np.asarray(panda.q_home, np.float64))
