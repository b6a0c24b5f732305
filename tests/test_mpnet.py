"""MPNet baseline: training lowers the loss, the planner's paths end exactly at the query and a claimed
success passes `check_paths`, lazy states contraction, bad queries raise typed errors, checkpoints."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.baselines import registry as baselines
from gadget_jax.baselines.mpnet import MPNetConfig, init_train_state, mpnet_loss, train_step, training_pairs
from gadget_jax.baselines.mpnet_plan import MPNetPlannerConfig, lazy_contract, plan_mpnet
from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import CheckpointError, ConfigurationError, PlanningError, SceneError
from gadget_jax.model.checkpoint import make_manager, save
from gadget_jax.model.config import TrainConfig
from gadget_jax.model.train import Batch
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.planning.ompl import resample_path
from gadget_jax.scene.files import parse_scene

# as tests/test_planners.py: the ball blocks arm2's straight sweep at q2 = 0.65
BALL = {"type": "sphere", "name": "ball", "position": [0.4, 0.25, 0.1], "radius": 0.06}
START, GOAL = np.array([-0.8, 0.65]), np.array([1.8, 0.65])
VIA = np.array([0.4, -0.3])  # elbow folded: passes under the ball
N_POINTS = 64


@pytest.fixture(scope="module")
def setup(arm2):
    """A tiny 2-dof MPNet (dropout 0.1) trained 300 steps on 12 detours around the ball (jittered, both directions)."""
    scene = parse_scene({"obstacles": [BALL]})
    vox = scene_voxels(scene, n_max=N_POINTS)
    cfg = dataclasses.replace(MPNetConfig.tiny(), dropout=0.1, stride=1, dof=2, q_limits=tuple(map(tuple, np.asarray(arm2.q_limits).tolist())),
                              robot="arm2")
    rng = np.random.default_rng(0)
    hc = HostChecker(arm2, scene)
    paths = []
    for k in range(12):  # demonstrations: start -> elbow folded under the ball -> goal, jittered, checked
        qs, qg = START + rng.normal(0, 0.05, 2), GOAL + rng.normal(0, 0.05, 2)
        via = VIA + rng.normal(0, 0.03, 2)
        if k % 2:
            qs, qg = qg, qs
        demo = resample_path(np.stack([qs, via, qg]), cfg.horizon)
        assert hc.path_valid(demo)
        paths.append(demo)
    p = np.asarray(paths, np.float32)
    batch = Batch(paths=jnp.asarray(p), q_start=jnp.asarray(p[:, 0]), q_goal=jnp.asarray(p[:, -1]),
                  points=jnp.broadcast_to(vox.points, (len(p), N_POINTS, 3)),
                  mask=jnp.broadcast_to(vox.mask, (len(p), N_POINTS)))
    tcfg = TrainConfig(batch_size=len(p), num_steps=300, learning_rate=3e-3, warmup_steps=10, ema_decay=0.9)
    state = init_train_state(cfg, tcfg)
    key = jax.random.key(1)
    loss0 = float(jax.jit(mpnet_loss, static_argnums=3)(state.params, batch, key, cfg))
    losses = []
    for i in range(tcfg.num_steps):
        state, m = train_step(state, batch, jax.random.fold_in(key, i), cfg=cfg, tcfg=tcfg)
        losses.append(float(m["loss"]))
    return {"scene": scene, "vox": vox, "cfg": cfg, "tcfg": tcfg, "state": state, "loss0": loss0, "losses": losses,
            "batch": batch}


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_training_lowers_the_loss(setup):
    first, last = setup["loss0"], float(np.mean(setup["losses"][-10:]))
    assert np.isfinite(setup["losses"]).all()
    assert last < 0.5 * first, (first, last)


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_training_pairs_are_stride_apart_on_the_path(setup):
    cfg = setup["cfg"]
    x = jnp.asarray(np.random.default_rng(0).normal(size=(5, cfg.horizon, cfg.dof)), jnp.float32)
    cur, goal, nxt = training_pairs(x, jax.random.key(0), cfg)
    for b in range(5):
        for c, g, n in zip(np.asarray(cur[b]), np.asarray(goal[b]), np.asarray(nxt[b]), strict=True):
            fwd, rev = np.asarray(x[b]), np.asarray(x[b])[::-1]
            path = fwd if np.array_equal(g, fwd[-1]) else rev
            assert np.array_equal(g, path[-1])
            k = int(np.flatnonzero((path == c).all(axis=1))[0])
            np.testing.assert_array_equal(n, path[k + cfg.stride])


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_plan_ends_at_the_query_and_success_passes_check_paths(arm2, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    assert not HostChecker(arm2, scene).motion_valid(START, GOAL)  # the straight line is blocked
    successes = 0
    for seed in range(3):
        plan = plan_mpnet(params, cfg, arm2, scene, vox, START, GOAL, jax.random.key(seed))
        assert plan.status in ("success", "no_connection", "infeasible")
        assert plan.num_net_calls >= 1 and plan.num_checks > 0
        if plan.path is not None:
            np.testing.assert_array_equal(plan.path[0], START)
            np.testing.assert_array_equal(plan.path[-1], GOAL)
            assert len(plan.path) >= 3  # it had to go around the ball
        if plan.success:
            successes += 1
            assert check_paths(arm2, scene, plan.path).valid
    assert successes >= 1  # the trained network finds the detour


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_free_straight_line_is_taken_at_once(arm2, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    a, b = np.array([-1.5, 0.0]), np.array([-1.0, 0.5])
    plan = plan_mpnet(params, cfg, arm2, scene, vox, a, b, jax.random.key(0))
    assert plan.success and plan.num_net_calls == 0
    np.testing.assert_array_equal(plan.path, np.stack([a, b]))


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_no_connection_within_budget_is_a_failure(arm2, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    plan = plan_mpnet(params, cfg, arm2, scene, vox, START, GOAL, jax.random.key(0),
                      MPNetPlannerConfig(max_steps=1, max_replans=0))
    assert not plan.success
    if plan.path is not None:  # connected after one step: then it must have failed the check
        assert plan.status == "infeasible" and not check_paths(arm2, scene, plan.path).valid


def test_lazy_contract_keeps_the_ends_and_skips_only_free_spans():
    path = [np.array([float(k)]) for k in range(6)]
    blocked = {(0, 5), (0, 4), (2, 5)}  # pairs (i, j) whose straight segment collides
    ok = lambda a, b: (int(a[0]), int(b[0])) not in blocked  # noqa: E731
    out = [int(q[0]) for q in lazy_contract(path, ok)]
    assert out == [0, 3, 5]


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_bad_queries_raise_typed_errors(arm2, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    key = jax.random.key(0)
    with pytest.raises(ConfigurationError, match="q_start: expected shape"):
        plan_mpnet(params, cfg, arm2, scene, vox, np.zeros(3), GOAL, key)
    with pytest.raises(ConfigurationError, match="q_start: joint .* outside its limits"):
        plan_mpnet(params, cfg, arm2, scene, vox, np.array([9.0, 0.0]), GOAL, key)
    with pytest.raises(ConfigurationError, match="q_start: non-finite"):
        plan_mpnet(params, cfg, arm2, scene, vox, np.array([np.nan, 0.0]), GOAL, key)
    with pytest.raises(SceneError, match="the MPNet model expects points"):
        plan_mpnet(params, cfg, arm2, scene, scene_voxels(scene, n_max=32), START, GOAL, key)
    hc = HostChecker(arm2, scene)
    grid = np.stack(np.meshgrid(np.linspace(-2, 2, 41), np.linspace(-2, 2, 41)), -1).reshape(-1, 2)
    inside = grid[~hc.states_valid(grid)][0]
    with pytest.raises(PlanningError, match="q_goal"):
        plan_mpnet(params, cfg, arm2, scene, vox, START, inside, key)
    with pytest.raises(PlanningError, match="q_start"):
        plan_mpnet(params, cfg, arm2, scene, vox, inside, GOAL, key)
    with pytest.raises(ConfigurationError, match="need max_steps"):
        MPNetPlannerConfig(max_steps=0)


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_checkpoint_round_trip_and_kind_check(setup, tmp_path):
    cfg, tcfg, state = setup["cfg"], setup["tcfg"], setup["state"]
    mngr = make_manager(tmp_path / "checkpoints")
    save(mngr, state, cfg, tcfg)
    mngr.wait_until_finished()
    mngr.close()
    params, loaded = baselines.load(tmp_path, "mpnet")
    assert loaded == cfg
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(state.ema_params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(CheckpointError, match="mpnet"):
        baselines.load(tmp_path, "dp3")
    resumed = baselines.restore_train_state(tmp_path, cfg, tcfg)
    assert int(resumed.step) == tcfg.num_steps
    with pytest.raises(CheckpointError, match="different"):
        baselines.restore_train_state(tmp_path, dataclasses.replace(cfg, dropout=0.3), tcfg)
