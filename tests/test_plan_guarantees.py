"""What `plan` promises, re-checked independently: every path it returns, with or without recovery, on a
toy arm and on the Panda, with and without allowed contacts, is free under MuJoCo's own collision
(`reference_check`) at half the planning resolution; recovery's stages (a forced fallback, a budget that
runs out, `recovery.fallback` itself) keep that promise or say why not."""

from __future__ import annotations

import numpy as np
import pytest

from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.check.reference import reference_check
from gadget_jax.planning import recovery
from gadget_jax.planning.plan import load_model, plan, warmup
from gadget_jax.planning.recovery import RecoveryConfig
from gadget_jax.planning.result import PlanStatus
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import load_problems, parse_scene

RECHECK = 0.005  # rad: half the planning resolution (0.01)
Q_START = np.array([-0.3, 0.2], np.float32)
Q_GOAL = np.array([1.8, -0.4], np.float32)


def mujoco_free(robot, scene, path, allowed_contacts=(), resolution=RECHECK) -> bool:
    """No contact by MuJoCo's C collision at any state of the path with no joint moving more than `resolution`."""
    hc = HostChecker(robot, scene, allowed_contacts, resolution)
    states = np.concatenate([hc.motion_states(path[k], path[k + 1]) for k in range(len(path) - 1)])
    return not reference_check(robot, scene, states, allowed_contacts, with_distances=False)[0].any()


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=4)


def ball_scene(rng: np.random.Generator, n: int = 4):
    return parse_scene({"obstacles": [
        {"type": "sphere", "position": [*(0.45 * np.array([np.cos(a), np.sin(a)])), 0.1], "radius": 0.05}
        for a in rng.uniform(-2.0, 2.5, n)]})


def test_every_recovered_path_in_random_scenes_is_free_under_mujoco(arm2, tiny_model, cfg):
    """A seeded loop of random ball scenes: each path `plan` returns passes `check_paths` and MuJoCo at 0.005 rad."""
    rng = np.random.default_rng(11)
    queries = returned = 0
    for _ in range(10):
        scene = ball_scene(rng)
        hc = HostChecker(arm2, scene)
        if not (hc.is_valid(Q_START) and hc.is_valid(Q_GOAL)):
            continue
        queries += 1
        res = plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=20.0)
        assert res.status in (PlanStatus.SUCCESS, PlanStatus.NO_VALID_SAMPLE), res.message
        if res.success:
            returned += 1
            np.testing.assert_array_equal(res.path[0], Q_START)
            np.testing.assert_array_equal(res.path[-1], Q_GOAL)
            assert bool(np.asarray(check_paths(arm2, scene, res.path[None]).valid)[0]), res.source
            assert mujoco_free(arm2, scene, res.path), (res.source, res.message)
    assert queries >= 6 and returned >= queries - 1, (queries, returned)


def test_a_forced_fallback_returns_a_free_path(arm2, tiny_model, cfg):
    """No sample may be repaired: the RRTConnect fallback serves the query, and its path is free."""
    scene = ball_scene(np.random.default_rng(3), n=5)
    res = plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, recovery=RecoveryConfig(num_repair=0))
    assert res.success and res.source == "fallback", res.message
    assert "RRTConnect fallback" in res.message and res.timings["fallback_s"] > 0.0
    assert mujoco_free(arm2, scene, res.path)


def test_a_budget_that_runs_out_is_a_clear_status(arm2, tiny_model, cfg):
    scene = ball_scene(np.random.default_rng(3), n=5)
    res = plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, time_budget=1e-3)
    assert res.status is PlanStatus.NO_VALID_SAMPLE and res.path is None and res.source is None
    assert "s left of the time budget" in res.message, res.message


def test_fallback_alone_gives_exact_ends_and_a_free_path_or_none(arm2):
    scene = ball_scene(np.random.default_rng(3), n=5)
    hc = HostChecker(arm2, scene)
    path = recovery.fallback(hc, Q_START.astype(np.float64), Q_GOAL.astype(np.float64), 5.0, seed=1)
    assert path is not None
    np.testing.assert_array_equal(path[0], Q_START.astype(np.float64))
    np.testing.assert_array_equal(path[-1], Q_GOAL.astype(np.float64))
    assert hc.path_valid(path) and mujoco_free(arm2, scene, path)
    assert recovery.fallback(hc, Q_START.astype(np.float64), Q_GOAL.astype(np.float64), 0.0, seed=1) is None


def test_plan_on_the_panda_with_allowed_contacts_returns_only_free_paths(panda, tiny_model):
    """A grasp problem (the hand may touch its object): with recovery the returned path is free under MuJoCo with
    the problem's allowed contacts; without them the goal itself is in collision, and plan says so."""
    prob = next(p for p in load_problems("data/valsets/panda_tabletop.json") if p.allowed_contacts)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=4)
    warmup(panda, tiny_model, cfg=cfg, device=False)  # compilation outside the time budget (a loaded CPU spent it all)
    res = plan(panda, prob.scene, prob.q_start, prob.q_goal, model=tiny_model, cfg=cfg,
               allowed_contacts=prob.allowed_contacts, time_budget=30.0)
    assert res.success, res.message
    assert mujoco_free(panda, prob.scene, res.path, prob.allowed_contacts)
    bare = plan(panda, prob.scene, prob.q_start, prob.q_goal, model=tiny_model, cfg=cfg)
    if bare.status is PlanStatus.GOAL_IN_COLLISION:  # the grasp touches its object: only the allowance admits it
        assert "obstacle" in bare.message
    else:
        assert not bare.success or mujoco_free(panda, prob.scene, bare.path)


def test_the_pure_planner_on_the_panda_returns_a_sample_free_under_mujoco(panda):
    """recover=False with the committed generalist at a small setting: the shortest valid sample, as sampled, on a
    bin validation problem, is free under MuJoCo at half the planning resolution."""
    model = load_model()
    cfg = SamplerConfig.recommended(model.cfg, num_steps=10, cbf_last_steps=5, cbf_substeps=2, num_samples=8)
    prob = load_problems("data/valsets/panda_bin.json")[0]
    res = plan(panda, prob.scene, prob.q_start, prob.q_goal, model=model, cfg=cfg, recover=False)
    assert res.success and res.source == "diffusion", res.message
    assert 0 < int(res.samples.valid.sum()) <= len(res.samples.valid)
    assert mujoco_free(panda, prob.scene, res.path)


def _signatures(*modules) -> dict[str, int]:
    """The compiled signatures of every numba function of the modules (name -> count)."""
    return {f"{m.__name__}.{k}": len(v.signatures) for m in modules for k, v in vars(m).items()
            if hasattr(v, "signatures") and hasattr(v, "py_func")}


@pytest.mark.parametrize(("name", "voxel_size", "grasp"), [("panda", None, False), ("ur5", None, False),
                                                          ("panda", 0.02, False), ("panda", 0.02, True)])
def test_the_warm_up_runs_recovery_on_a_blocked_sample_and_its_path_is_free(robots, tiny_model, name, voxel_size,
                                                                              grasp):
    """`warmup`'s recovery stage (`_warm_recovery`): the straight sample collides half-way, the repair takes it
    round the sphere (for voxel input round its 2 cm cubes; with `grasp`, the warm-up box's cubes a target the
    gripper may touch), and the path is free of the sphere under MuJoCo; the
    warm-up scene's three obstacles lie out of the arm's reach
    (no contact at 2,000 random states within the limits), so they change no plan."""
    from gadget_jax.planning.plan import WARMUP_SCENE, _warm_recovery, warm_recovery_problem

    robot = robots[name]
    scene, line = warm_recovery_problem(robot, tiny_model.cfg.denoiser.horizon, 0.01)
    assert not HostChecker(robot, scene, (), 0.01).path_valid(line)  # the straight sample collides
    res = _warm_recovery(robot, tiny_model, SamplerConfig(model=tiny_model.cfg, num_samples=4), None, 0.01, voxel_size,
                         grasp=grasp)
    assert res is not None and res.success and res.source == "repaired", None if res is None else res.message
    assert np.allclose(res.path[[0, -1]], line[[0, -1]], atol=1e-6)  # the ends, to float32
    assert mujoco_free(robot, scene, res.path)
    lim = np.asarray(robot.q_limits)
    qs = np.random.default_rng(0).uniform(lim[:, 0], lim[:, 1], (2000, len(lim)))
    assert np.min(HostChecker(robot, WARMUP_SCENE, (), 0.01).scene_distances(qs)) > 0.05


@pytest.mark.parametrize("device", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_after_the_warm_up_a_repaired_query_compiles_nothing(panda, device):
    """`warmup` compiles every numba kernel and jitted function that a query needing recovery runs, in a scene of
    boxes and cylinders (tabletop_under), so that the first such query does not pay 0.4-16 s of compilation in its
    budget. The committed model at a crude setting (2 samples, 4 steps): its warm-up plan in `WARMUP_SCENE` is
    served by diffusion, as on a GPU, so the recovery stages run first in the query (without `_warm_recovery` the
    repair's three `colliding_stretches` kernels compiled there, 7 s on this CPU; without the warm-up scene's
    box and cylinder the voxeliser's kernels did). Host stages and the device call."""
    import jax

    from gadget_jax.check import host as host_check
    from gadget_jax.perception import voxelize_kernels

    model = load_model()
    cfg = SamplerConfig.recommended(model.cfg, num_steps=4, cbf_last_steps=2, cbf_substeps=2, num_samples=2)
    warmup(panda, model, cfg=cfg, device=device)
    before = _signatures(host_check, voxelize_kernels)
    lowered: list[str] = []

    def listen(event, _s, **kw):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            lowered.append(kw.get("fun_name", "?"))

    # boxes and cylinders; repaired at this setting on the host and with the device call (problem 1 was, until the
    # device certificate's second split let the device's inpainting serve it)
    prob = load_problems("data/valsets/panda_tabletop_under.json")[4]
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        res = plan(panda, prob.scene, prob.q_start, prob.q_goal, model=model, cfg=cfg, time_budget=30.0,
                   allowed_contacts=prob.allowed_contacts, device=device)
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert res.success and res.source in ("repaired", "fallback"), (res.source, res.message)
    after = _signatures(host_check, voxelize_kernels)
    assert after == before, {k: (before.get(k), n) for k, n in after.items() if before.get(k) != n}
    assert not lowered, lowered  # nor any jitted JAX function
