"""DP3 baseline: training lowers the loss, DDIM sampling is deterministic for a key and ends at the query,
the checked result matches `check_paths`, the encoder ignores padding, bad queries raise typed errors."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.baselines.dp3 import (
    DP3Config,
    DP3Encoder,
    ddim_timesteps,
    dp3_loss,
    init_train_state,
    sample_dp3,
    train_step,
)
from gadget_jax.check.device import check_paths
from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.model.config import TrainConfig
from gadget_jax.model.train import Batch
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.scene.files import parse_scene

BALL = {"type": "sphere", "name": "ball", "position": [0.4, 0.25, 0.1], "radius": 0.06}
START, GOAL = np.array([-0.8, 0.65]), np.array([1.8, 0.65])


@pytest.fixture(scope="module")
def setup(arm2):
    """A tiny 2-dof DP3 trained 40 steps on smooth synthetic paths (a line plus a bump) in one scene."""
    scene = parse_scene({"obstacles": [BALL]})
    cfg = dataclasses.replace(DP3Config.tiny(), dof=2, q_limits=tuple(map(tuple, np.asarray(arm2.q_limits).tolist())),
                              robot="arm2")
    vox = scene_voxels(scene, n_max=cfg.num_points)
    rng = np.random.default_rng(0)
    B, T = 16, cfg.horizon
    qs, qg = rng.uniform(-1.5, 1.5, (B, 2)), rng.uniform(-1.5, 1.5, (B, 2))
    s = np.linspace(0, 1, T)[None, :, None]
    paths = (qs[:, None] + s * (qg - qs)[:, None] + 0.3 * np.sin(np.pi * s) * rng.normal(size=(B, 1, 2)))
    paths[:, 0], paths[:, -1] = qs, qg
    batch = Batch(paths=jnp.asarray(paths, jnp.float32), q_start=jnp.asarray(qs, jnp.float32),
                  q_goal=jnp.asarray(qg, jnp.float32), points=jnp.broadcast_to(vox.points, (B, cfg.num_points, 3)),
                  mask=jnp.broadcast_to(vox.mask, (B, cfg.num_points)))
    tcfg = TrainConfig(batch_size=B, num_steps=40, learning_rate=3e-3, warmup_steps=5, ema_decay=0.5)
    state = init_train_state(cfg, tcfg)
    losses = []
    for i in range(tcfg.num_steps):
        state, m = train_step(state, batch, jax.random.fold_in(jax.random.key(1), i), cfg=cfg, tcfg=tcfg)
        losses.append(float(m["loss"]))
    return {"scene": scene, "vox": vox, "cfg": cfg, "state": state, "losses": losses}


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_training_lowers_the_loss(setup):
    first, last = np.mean(setup["losses"][:3]), np.mean(setup["losses"][-5:])  # (random t and noise per step)
    assert np.isfinite(setup["losses"]).all() and last < 0.5 * first, (first, last)


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_loss_rejects_a_batch_of_the_wrong_shape(setup):
    cfg, params = setup["cfg"], setup["state"].params
    B, T, N = 2, cfg.horizon, cfg.num_points
    paths = jnp.zeros((B, T, 2))
    batch = Batch(paths=paths, q_start=paths[:, 0], q_goal=paths[:, -1], points=jnp.zeros((B, N, 3)),
                  mask=jnp.ones((B, N), bool))
    with pytest.raises(ConfigurationError, match="paths"):
        dp3_loss(params, batch.replace(paths=jnp.zeros((B, T + 1, 2))), jax.random.key(0), cfg)


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_sampling_is_deterministic_for_a_key_and_ends_at_the_query(arm2, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    run = lambda key: sample_dp3(params, cfg, arm2, vox, START, GOAL, key, 4, scene=scene)  # noqa: E731
    a, b, c = run(jax.random.key(7)), run(jax.random.key(7)), run(jax.random.key(8))
    np.testing.assert_array_equal(a.paths, b.paths)
    assert not np.allclose(a.paths, c.paths)
    assert a.paths.shape == (4, cfg.horizon, 2)
    np.testing.assert_array_equal(a.paths[:, 0], np.broadcast_to(START.astype(np.float32), (4, 2)))
    np.testing.assert_array_equal(a.paths[:, -1], np.broadcast_to(GOAL.astype(np.float32), (4, 2)))
    lim = np.asarray(arm2.q_limits)
    assert (a.paths >= lim[:, 0] - 1e-6).all() and (a.paths <= lim[:, 1] + 1e-6).all()
    ref = check_paths(arm2, scene, a.paths)  # the sampler's two-pass check gives check_paths' verdicts
    np.testing.assert_array_equal(a.valid, ref.valid)
    assert a.best == (-1 if not a.valid.any() else int(np.argmin(np.where(a.valid, a.path_length, np.inf))))


def test_ddim_timesteps_are_descending_and_end_at_zero():
    cfg = DP3Config()  # K = 100, 10 DDIM steps: 90, 80, ..., 0 (DP3's scheduler)
    np.testing.assert_array_equal(ddim_timesteps(cfg), np.arange(90, -1, -10))


def test_encoder_ignores_padding():
    cfg = DP3Config.tiny()
    rng = np.random.default_rng(0)
    pts = jnp.asarray(rng.normal(size=(cfg.num_points, 3)), jnp.float32)
    mask = jnp.arange(cfg.num_points) < 40
    enc = DP3Encoder(cfg)
    params = jax.jit(enc.init)(jax.random.key(0), pts, mask)
    apply = jax.jit(enc.apply)
    garbage = pts.at[40:].set(1e6)
    np.testing.assert_allclose(apply(params, pts, mask), apply(params, garbage, mask), atol=1e-6)


@pytest.mark.slow  # trains the tiny baseline in its fixture (~25-30 s on 2 cores): `make test-all`
def test_bad_queries_raise_typed_errors(arm2, panda, setup):
    scene, vox, cfg, params = setup["scene"], setup["vox"], setup["cfg"], setup["state"].ema_params
    key = jax.random.key(0)
    with pytest.raises(ConfigurationError, match="q_start: expected shape"):
        sample_dp3(params, cfg, arm2, vox, np.zeros(3), GOAL, key, 2)
    with pytest.raises(ConfigurationError, match="q_goal: joint .* outside its limits"):
        sample_dp3(params, cfg, arm2, vox, START, np.array([0.0, 9.0]), key, 2)
    with pytest.raises(ConfigurationError, match="q_start: non-finite"):
        sample_dp3(params, cfg, arm2, vox, np.array([np.inf, 0.0]), GOAL, key, 2)
    with pytest.raises(ConfigurationError, match="num_samples must be >= 1"):
        sample_dp3(params, cfg, arm2, vox, START, GOAL, key, 0)
    with pytest.raises(ConfigurationError, match="joints"):
        sample_dp3(params, cfg, panda, vox, np.zeros(7), np.zeros(7), key, 2)
    with pytest.raises(SceneError, match="the DP3 model expects points"):
        sample_dp3(params, cfg, arm2, scene_voxels(scene, n_max=32), START, GOAL, key, 2)


def test_gpu_preset_fits_a_returned_file_and_a_commit_and_keeps_the_published_rest():
    """DP3Config.medium: under 16 MiB of float32 EMA weights (a device call's returned file) and 25 MB (a committed
    checkpoint); only the U-Net widths differ from the published configuration."""
    import dataclasses

    import jax

    from gadget_jax.baselines.dp3 import DP3Config, init_params

    medium, full = DP3Config.medium(), DP3Config.full()
    n = sum(int(x.size) for x in jax.tree.leaves(jax.eval_shape(lambda: init_params(medium, jax.random.key(0)))))
    assert 2.5e6 < n and 4 * n < 16 * 2**20 and 4 * n < 25e6
    assert dataclasses.replace(medium, down_dims=full.down_dims) == full


def test_train_cli_refuses_a_preset_a_baseline_lacks():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "experiments.train", "--model", "mpnet", "--preset", "medium",
                          "--data", "data/demo"], capture_output=True, text=True)
    assert out.returncode == 2 and "has no --preset medium" in out.stderr and "small" in out.stderr
