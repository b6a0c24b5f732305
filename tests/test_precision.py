"""The safety-critical numbers are computed at full float32 on every backend.

An accelerator's default precision may round the operands of a float32 matrix product to TF32 (10-bit mantissa: a
relative error of ~5e-4, ~0.3 mm at the Panda's reach). The certificate, the retreats and the checks read distances
to micrometres, so every product of the kinematics, the primitive distances, the certificate's state vectors and
interval bounds, and the device check must ask for `Precision.HIGHEST`. On a CPU the setting changes nothing, so the
property is asserted on the traced programs: every ``dot_general`` they hold."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check import certify, device, geometry
from gadget_jax.robot.arm import fk_spheres, fk_tcp, load_robot
from gadget_jax.scene.files import load_problems

HIGHEST = jax.lax.Precision.HIGHEST


def _dots(jaxpr) -> list:
    """Every dot_general equation of a Jaxpr, its sub-programs (scan, cond, pjit, ...) included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(eqn)
        for v in eqn.params.values():
            for sub in v if isinstance(v, tuple | list) else (v,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    out += _dots(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    out += _dots(sub)
    return out


def _dot_precisions(closed) -> list:
    """The precision of every dot_general in a ClosedJaxpr (`_dots`)."""
    return [eqn.params["precision"] for eqn in _dots(closed.jaxpr)]


def _assert_highest(fn, *args):
    precisions = _dot_precisions(jax.make_jaxpr(fn)(*args))
    assert precisions, "no matrix product traced: the test no longer covers this function"
    low = [p for p in precisions if p is None or any(x != HIGHEST for x in (p if isinstance(p, tuple) else (p,)))]
    assert not low, f"{len(low)} of {len(precisions)} products at a lower precision: {low[:3]}"


@pytest.fixture(scope="module")
def panda():
    return load_robot("panda")


@pytest.fixture(scope="module")
def shelf(panda):
    return load_problems("data/testsets/panda_shelf.json.gz", panda)[54]


def test_the_kinematics_ask_for_full_precision(panda):
    q = jnp.zeros(panda.dof, jnp.float32)
    _assert_highest(lambda q: fk_spheres(panda, q), q)
    _assert_highest(lambda q: fk_tcp(panda, q), q)


def test_the_primitive_distances_ask_for_full_precision():
    p = jnp.zeros((5, 3))
    pos, rot, half = jnp.zeros((4, 3)), jnp.tile(jnp.eye(3), (4, 1, 1)), jnp.ones((4, 3))
    _assert_highest(lambda p: geometry.point_box_sdf(p[:, None], pos, rot, half), p)
    _assert_highest(lambda p: geometry.point_cylinder_sdf(p[:, None], pos, rot, half[:, 0], half[:, 1]), p)
    _assert_highest(lambda p: geometry._local_coords(p, pos, rot), p)


def test_the_certificate_and_the_check_ask_for_full_precision(panda, shelf):
    arrays, allow, field = certify._inputs(panda, shelf.scene, shelf.allowed_contacts)
    assert field is None
    qs = jnp.asarray(np.stack([shelf.q_start, shelf.q_goal]), jnp.float32)
    _assert_highest(lambda qs: certify.states_vectors(panda, arrays, allow, qs), qs)
    lev = certify.robot_levers(panda)
    o = jnp.ones((2, lev.spheres.shape[0]))
    pp = jnp.ones((2, lev.pairs.shape[0]))
    _assert_highest(lambda qs: certify.interval_bounds(lev, qs[:1], qs[1:], o[:1], o[1:], pp[:1], pp[1:]), qs)
    full, allow_d = device.scene_check_inputs(panda, shelf.scene, shelf.allowed_contacts)
    _assert_highest(lambda qs: device.check_states_arrays(panda, full, allow_d, qs), qs)


def test_the_voxel_field_path_asks_for_full_precision(panda, shelf):
    from gadget_jax.perception.voxels import scene_voxels

    arrays, allow, field = certify._inputs(panda, scene_voxels(shelf.scene, n_max=1024), shelf.allowed_contacts)
    assert field is not None
    qs = jnp.asarray(np.stack([shelf.q_start, shelf.q_goal]), jnp.float32)
    _assert_highest(lambda qs: certify.states_vectors(panda, arrays, allow, qs, field), qs)


def _tf32(x):
    """float32 rounded to TF32's 10-bit mantissa (round to nearest), as an accelerator's default precision does to
    the operands of a float32 product."""
    b = jax.lax.bitcast_convert_type(jnp.asarray(x, jnp.float32), jnp.uint32)
    return jax.lax.bitcast_convert_type((b + jnp.uint32(0x1000)) & jnp.uint32(0xFFFFE000), jnp.float32)


def test_tf32_products_in_the_kinematics_would_misread_a_grasp_goal(panda, shelf, monkeypatch):
    """Why it matters, on test problem shelf 54 (its goal 16 um from a board): at full precision the JAX distance
    equals the compiled host checker's; with every kinematic product rounded to TF32 the goal reads 0.1 mm inside
    the board, and no retreat from it is found, as happened to shelf 54 and cage 85 (not cage 8, 0.54 mm away) on an
    H100 on 2026-12-25 (docs/results.md, "The device planner"). Every product of the kinematics goes through
    `arm._mm`, so the rounding reaches them all."""
    from experiments.bench.precision import MINIMUM, TARGET
    from gadget_jax.check.host import HostChecker
    from gadget_jax.planning import retreat
    from gadget_jax.robot import arm

    hc = HostChecker(panda, shelf.scene, shelf.allowed_contacts, 0.01)
    goal = np.asarray(shelf.q_goal)[None]
    host = float(hc.scene_distances(goal)[0])
    full = float(certify.state_distances(panda, shelf.scene, goal, allowed_contacts=shelf.allowed_contacts)[0].min())
    assert 0 < host < 3e-5 and abs(full - host) < 2e-6
    assert retreat.clear_ends(hc, shelf.q_start, shelf.q_goal, TARGET, MINIMUM) is not None
    monkeypatch.setattr(arm, "_mm", lambda a, b: jnp.matmul(_tf32(a), _tf32(b), precision=HIGHEST))
    jax.clear_caches()  # the programs compiled above hold the full-precision products
    try:
        rounded = float(certify.state_distances(panda, shelf.scene, goal, allowed_contacts=shelf.allowed_contacts)[0].min())
        assert rounded < -5e-5  # the valid goal misread as 50+ um inside the board
        fresh = HostChecker(panda, shelf.scene, shelf.allowed_contacts, 0.01)  # hc keeps its last certificates
        assert retreat.clear_ends(fresh, shelf.q_start, shelf.q_goal, TARGET, MINIMUM) is None
    finally:  # no rounded program may outlive the test
        monkeypatch.undo()
        jax.clear_caches()


@pytest.mark.parametrize("cbf_field", [False, True])
def test_the_whole_device_call_multiplies_at_full_precision_outside_the_network(arm2, tiny_model, cbf_field):
    """`device_plan` (sampling, CBF in its pair or field form, check, repair, shortcut, certificate in one program):
    every matrix product that is not the network's own (`gadget_jax/model/`, where TF32 is welcome) asks for
    `Precision.HIGHEST`."""
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.sampling.cbf import GuideParams
    from gadget_jax.sampling.device_plan import device_plan, device_scene
    from gadget_jax.sampling.reverse import SamplerConfig
    from gadget_jax.scene.files import parse_scene

    scene = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1], "radius": 0.08}]})
    ds = device_scene(arm2, scene, scene_voxels(scene, n_max=tiny_model.cfg.encoder.num_points))
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2, cbf_field=cbf_field)
    closed = jax.make_jaxpr(lambda qs, qg, key: device_plan(tiny_model.params, arm2, ds, qs, qg, key, GuideParams.create(),
                                                           cfg, jnp.float32(0.2)))(
        jnp.array([0.3, -0.5]), jnp.array([-1.2, 1.0]), jax.random.key(0))
    outside, low = 0, []
    for eqn in _dots(closed.jaxpr):
        tb = eqn.source_info.traceback
        frames = list(tb.frames) if tb is not None else []
        if any("gadget_jax/model/" in f.file_name for f in frames):
            continue
        outside += 1
        if eqn.params["precision"] is None or any(x != HIGHEST for x in eqn.params["precision"]):
            low.append(next((f"{f.file_name}:{f.line_num}" for f in frames if "gadget_jax" in f.file_name), "?"))
    assert outside > 50, outside  # the kinematics, checks and certificate were traced
    assert not low, f"products at a lower precision outside the network: {sorted(set(low))[:5]}"


def test_the_precision_bench_reads_the_near_contact_goals_as_the_host_checker_does(panda):
    """`experiments.bench.precision` (run first by `make bench`): on this backend the three goals within a millimetre
    of an obstacle read as the compiled host checker reads them, and each has a certified retreat."""
    from experiments.bench.precision import fk_error, goal_rows

    rows = goal_rows(panda)
    assert [r["problem"] for r in rows] == ["shelf 54", "cage 8", "cage 85"]
    for r in rows:
        assert 0 < r["host_m"] < 1e-3 and abs(r["backend_m"] - r["host_m"]) < 1e-6 and r["retreat_found"], r
    assert fk_error(panda, 8) < 1e-5


def test_the_latency_bench_s_elementwise_products_keep_the_kinematics_exact(panda, monkeypatch):
    """`experiments.bench.device_latency --products elementwise` (the A/B of the products' form on a GPU) times the same
    kinematics: FK within 1e-6 m of MuJoCo's, no dot op left in it, and the library's form back after the test."""
    from experiments.bench import device_latency
    from experiments.bench.precision import fk_error
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.robot import arm

    a = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)), jnp.float32)
    for b in (a[0], a.T):
        np.testing.assert_allclose(device_latency.elementwise_mm(a, b), np.asarray(a, np.float64) @ np.asarray(b),
                                   atol=1e-6)
    with pytest.raises(ConfigurationError, match="allowed"):
        device_latency.use_products("tf32")
    monkeypatch.setattr(arm, "_mm", arm._mm)  # restored at the end
    monkeypatch.setattr(geometry, "_HI", geometry._HI)
    try:
        device_latency.use_products("elementwise")
        assert arm._mm is device_latency.elementwise_mm
        q = jnp.zeros(panda.dof, jnp.float32)
        kin = _dots(jax.make_jaxpr(lambda q: arm.fk_bodies(panda, q))(q).jaxpr)
        assert not kin, f"{len(kin)} dot ops left in the elementwise kinematics"
        assert fk_error(panda, 8) < 1e-6
    finally:
        monkeypatch.undo()
        jax.clear_caches()
