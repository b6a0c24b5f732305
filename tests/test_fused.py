"""The fused planner (gadget_jax.sampling.device_plan): one jitted call from query to the best verified sample. Its verdicts,
clearances and choice equal sample_paths' host check for the same key; a batch equals its queries run alone
(verdicts and choice; paths up to the batched network's float rounding); sharding the batch over several
(virtual CPU) devices changes nothing."""

from __future__ import annotations

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.errors import ConfigurationError
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.device_plan import fused_inputs, fused_plan, plan_many, shard_queries
from gadget_jax.sampling.reverse import SamplerConfig, sample_paths
from gadget_jax.scene.files import parse_scene

Q_START = np.array([0.3, -0.5], np.float32)
Q_GOAL = np.array([-1.2, 1.0], np.float32)
# The random network's paths are 40-65 rad long (L-infinity): at the benchmark's 0.01 rad every one is over the
# dense pass's budget ((T - 1) x MAX_SUBSTEPS x resolution = 9.6 rad) and invalid, so the verdicts would only
# ever compare all-invalid with all-invalid. At 0.2 rad they fit, and the scenes below give a mix of verdicts.
RES = 0.2


def ball_scene(x: float, y: float, r: float = 0.08, extra_box: bool = False):
    obs = [{"type": "sphere", "name": "ball", "position": [x, y, 0.1], "radius": r}]
    if extra_box:
        obs.append({"type": "box", "name": "crate", "position": [-0.3, 0.35, 0.1], "quaternion": [1, 0, 0, 0],
                    "half_extents": [0.05, 0.05, 0.05]})
    return parse_scene({"obstacles": obs})


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=6)


def test_fused_call_equals_the_host_check(arm2, tiny_model, cfg):
    scene = ball_scene(0.0, 0.55, 0.06)  # seed 0: 2 of 6 samples valid (the shortest is not), seed 3: 3 of 6
    vox = scene_voxels(scene, n_max=tiny_model.cfg.encoder.num_points)
    guide = GuideParams.create()
    arrays, allow = fused_inputs(arm2, scene)
    for seed in (0, 3):
        key = jax.random.key(seed)
        host = sample_paths(tiny_model.params, arm2, vox, Q_START, Q_GOAL, key, cfg, guide, scene=scene, check="all",
                            resolution=RES)
        # a mix, or the comparisons below prove little: some valid, some invalid with free waypoints (the dense
        # pass decides those), and the best path is a valid one
        assert 0 < host.valid.sum() < cfg.num_samples and host.best >= 0
        assert np.any(~host.valid & (host.collision_intensity == 0))
        out = jax.tree.map(np.asarray, fused_plan(tiny_model.params, arm2, vox, arrays, allow, jnp.asarray(Q_START),
                                                  jnp.asarray(Q_GOAL), key, guide, cfg, jnp.float32(RES)))
        np.testing.assert_allclose(out.paths, host.paths, atol=1e-6)
        np.testing.assert_array_equal(out.paths[:, 0], np.broadcast_to(Q_START, out.paths[:, 0].shape))
        np.testing.assert_array_equal(out.valid, host.valid)
        np.testing.assert_allclose(out.clearance, host.min_clearance, atol=1e-5)
        np.testing.assert_allclose(out.collision_intensity, host.collision_intensity, atol=1e-6)
        np.testing.assert_allclose(out.path_length, host.path_length, rtol=1e-5)
        assert int(out.best) == host.best
        np.testing.assert_allclose(out.path, host.paths[host.best], atol=1e-6)


def test_a_batch_equals_its_queries_alone(arm2, tiny_model, cfg):
    # valid samples per query (of 6): 2, 3 and 2 (RES, above)
    scenes = [ball_scene(0.35, 0.25), ball_scene(-0.2, 0.4, 0.06, extra_box=True), ball_scene(0.0, 0.55, 0.06)]
    n = tiny_model.cfg.encoder.num_points
    voxels = [scene_voxels(s, n_max=n) for s in scenes]
    starts, goals = [Q_START, Q_GOAL, Q_START], [Q_GOAL, Q_START, -Q_GOAL]
    keys = [jax.random.key(i) for i in range(3)]
    many = plan_many(tiny_model.params, arm2, scenes, voxels, starts, goals, keys, cfg, resolution=RES)
    guide = GuideParams.create()
    for i in range(len(scenes)):  # a mix of verdicts in every query, so the comparisons below can fail
        assert 0 < many.valid[i].sum() < cfg.num_samples and many.best[i] >= 0 and many.valid[i, many.best[i]]
    for i, s in enumerate(scenes):
        arrays, allow = fused_inputs(arm2, s)
        one = fused_plan(tiny_model.params, arm2, voxels[i], arrays, allow, jnp.asarray(starts[i]),
                         jnp.asarray(goals[i]), keys[i], guide, cfg, jnp.float32(RES))
        np.testing.assert_array_equal(many.valid[i], np.asarray(one.valid))
        # up to float rounding: the batched network sums in another order, and 20 reverse steps amplify it
        np.testing.assert_allclose(many.clearance[i], np.asarray(one.clearance), atol=2e-3)
        np.testing.assert_allclose(many.paths[i], np.asarray(one.paths), atol=2e-3)
        assert int(many.best[i]) == int(one.best)
        np.testing.assert_allclose(many.path[i], np.asarray(one.path), atol=2e-3)
    with pytest.raises(ConfigurationError, match="one entry per query"):
        plan_many(tiny_model.params, arm2, scenes, voxels[:2], starts, goals, keys, cfg)
    with pytest.raises(ConfigurationError, match="divides over"):
        shard_queries(jnp.zeros((3, 2)), jax.devices() * 2)


SHARD_SCRIPT = textwrap.dedent("""
    import os, numpy as np, jax
    from gadget_jax.model.config import ModelConfig
    from gadget_jax.model.network import init_params
    from gadget_jax.sampling.device_plan import plan_many
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.sampling.reverse import SamplerConfig
    from gadget_jax.scene.files import parse_scene
    from gadget_jax.perception.voxels import scene_voxels
    assert len(jax.devices()) == 4, jax.devices()
    robot = load_robot(os.path.join("tests", "assets", "arm2.xml"))
    mcfg = ModelConfig.tiny()
    params = init_params(mcfg, jax.random.key(0))
    cfg = SamplerConfig(model=mcfg, num_samples=4)
    scenes = [parse_scene({"obstacles": [{"type": "sphere", "name": "b", "position": [0.3 * np.cos(a), 0.3 * np.sin(a), 0.1],
                                          "radius": 0.06}]}) for a in np.linspace(0.3, 2.5, 6)]
    vox = [scene_voxels(s, n_max=mcfg.encoder.num_points) for s in scenes]
    qs = [np.array([0.3, -0.5], np.float32)] * 6
    qg = [np.array([-1.2, 1.0], np.float32)] * 6
    keys = [jax.random.key(i) for i in range(6)]
    a = plan_many(params, robot, scenes, vox, qs, qg, keys, cfg)                       # 6 queries + 2 pads on 4 devices
    b = plan_many(params, robot, scenes, vox, qs, qg, keys, cfg, devices=jax.devices()[:1])
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.best, b.best)
    np.testing.assert_allclose(a.clearance, b.clearance, atol=2e-3)  # per-device batches round differently
    np.testing.assert_allclose(a.paths, b.paths, atol=2e-3)
    print("sharded == unsharded", a.valid.sum(), "valid of", a.valid.size)
""")


@pytest.mark.slow  # slow: a fresh JAX process with 4 virtual devices compiles the fused batch twice (~40-100 s)
def test_sharded_over_four_virtual_devices_equals_one_device(run_on_virtual_devices):
    assert "sharded == unsharded" in run_on_virtual_devices(SHARD_SCRIPT, 4, timeout=600)
