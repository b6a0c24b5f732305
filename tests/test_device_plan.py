"""`plan`'s diffusion stage in one device call (gadget_jax.sampling.device_plan.device_plan): its first-stage samples
and verdicts equal sample_paths' for the same key; the inpainting repair holds its waypoints bit for bit; a returned
path is certified and free at 20x finer states; the shortcut keeps the ends and never lengthens; a batch equals its
queries alone; and `plan(device=True)` on a CPU returns only certified paths."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from gadget_jax.check.certify import CERT_EPS, certify_path
from gadget_jax.check.device import check_paths
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.planning.query import state_checker
from gadget_jax.planning.result import path_clearance
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.device_batch import device_plan_batch, stack_scenes
from gadget_jax.sampling.device_plan import device_plan, device_scene, repair_mask
from gadget_jax.sampling.reverse import SamplerConfig, denoise, sample_paths
from gadget_jax.sampling.smooth import no_contacts, shortcut_device
from gadget_jax.scene.files import parse_scene

Q_START = np.array([0.3, -0.5], np.float32)
Q_GOAL = np.array([-1.2, 1.0], np.float32)
RES = 0.2  # the random network's paths fit the check's budget, with mixed verdicts


def ball_scene(x: float, y: float, r: float = 0.08):
    return parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [x, y, 0.1], "radius": r}]})


def far_boxes(n: int) -> list[dict]:
    """`n` small boxes out of the arm's way: 20 of them take a scene past (16, 16, 16) slots."""
    return [{"type": "box", "position": [-0.5, 0.9, 0.3 + 0.05 * k], "quaternion": [1, 0, 0, 0],
             "half_extents": [0.02] * 3} for k in range(n)]


@pytest.fixture(scope="module")
def cfg(tiny_model) -> SamplerConfig:
    return SamplerConfig(model=tiny_model.cfg, num_samples=6)


def _call(tiny_model, arm2, scene, cfg, key, **kw):
    vox = scene_voxels(scene, n_max=tiny_model.cfg.encoder.num_points)
    ds = device_scene(arm2, scene, vox)
    out = device_plan(tiny_model.params, arm2, ds, jnp.asarray(Q_START), jnp.asarray(Q_GOAL), key, GuideParams.create(),
                      cfg, jnp.float32(RES), **kw)
    return jax.tree.map(np.asarray, out), vox


def test_first_stage_equals_sample_paths_for_the_same_key(arm2, tiny_model, cfg):
    scene = ball_scene(0.0, 0.55, 0.06)
    seen_mix = False
    for seed in (0, 3):
        key = jax.random.key(seed)
        out, vox = _call(tiny_model, arm2, scene, cfg, key, repair=False, shortcut=False)
        k_sample = jax.random.split(key, 3)[0]  # the device call's sampling key
        host = sample_paths(tiny_model.params, arm2, vox, Q_START, Q_GOAL, k_sample, cfg, GuideParams.create(),
                            scene=scene, check="all", resolution=RES)
        seen_mix |= 0 < host.valid.sum() < cfg.num_samples
        np.testing.assert_allclose(out.samples.paths, host.paths, atol=1e-6)
        np.testing.assert_array_equal(out.samples.valid, host.valid)
        np.testing.assert_allclose(out.samples.clearance, host.min_clearance, atol=1e-5)
        assert int(out.sample) == host.best
        if host.best >= 0:
            np.testing.assert_allclose(out.path, host.paths[host.best], atol=1e-6)
            cert = certify_path(arm2, scene, host.paths[host.best], resolution=RES)
            assert bool(out.certified) <= cert.certified  # the device's fixed refinement never certifies more
    assert seen_mix  # a mix of verdicts, or the equalities above prove little


@pytest.mark.slow  # slow: compiles the device call and the sampler again, with the CBF's field form
def test_first_stage_with_the_field_cbf_equals_sample_paths(arm2, tiny_model, cfg):
    """The device call builds the field once for its samples and its repair (`cbf_field_for`); `sample_paths` builds
    it inside `denoise`: the same samples and verdicts for the same key."""
    import dataclasses

    fcfg = dataclasses.replace(cfg, cbf_field=True)
    scene = ball_scene(0.0, 0.55, 0.06)
    key = jax.random.key(0)
    out, vox = _call(tiny_model, arm2, scene, fcfg, key, repair=False, shortcut=False)
    host = sample_paths(tiny_model.params, arm2, vox, Q_START, Q_GOAL, jax.random.split(key, 3)[0], fcfg,
                        GuideParams.create(), scene=scene, check="all", resolution=RES)
    plain = sample_paths(tiny_model.params, arm2, vox, Q_START, Q_GOAL, jax.random.split(key, 3)[0], cfg,
                         GuideParams.create(), scene=scene, check="all", resolution=RES)
    assert np.abs(host.paths - plain.paths).max() > 1e-3  # the field form shaped these samples differently
    np.testing.assert_allclose(out.samples.paths, host.paths, atol=1e-6)
    np.testing.assert_array_equal(out.samples.valid, host.valid)


def test_a_certified_device_path_is_free_at_twenty_times_finer_states(arm2, tiny_model, cfg):
    certified = 0
    for seed, scene in enumerate([ball_scene(0.0, 0.55, 0.06), ball_scene(0.35, 0.25), ball_scene(-0.2, 0.4, 0.06)]):
        out, _ = _call(tiny_model, arm2, scene, cfg, jax.random.key(seed))
        if not out.certified:
            continue
        certified += 1
        np.testing.assert_array_equal(out.path[0], Q_START)
        np.testing.assert_array_equal(out.path[-1], Q_GOAL)
        fine = check_paths(arm2, scene, out.path, resolution=RES / 20)
        assert fine.valid and fine.min_distance >= float(out.clearance) - 1e-6
        host = certify_path(arm2, scene, out.path, resolution=RES)
        assert host.certified and float(out.clearance) > CERT_EPS
    assert certified >= 2


def test_inpainting_holds_its_waypoints_bit_for_bit(arm2, tiny_model, cfg):
    vox = scene_voxels(ball_scene(0.0, 0.55, 0.06), n_max=tiny_model.cfg.encoder.num_points)
    g = GuideParams.create()
    first = np.asarray(denoise(tiny_model.params, arm2, vox, jnp.asarray(Q_START), jnp.asarray(Q_GOAL),
                               jax.random.key(0), g, cfg))
    T = first.shape[1]
    hold = np.ones((cfg.num_samples, T), bool)
    hold[:, 5:10] = False
    out = np.asarray(denoise(tiny_model.params, arm2, vox, jnp.asarray(Q_START), jnp.asarray(Q_GOAL),
                             jax.random.key(1), g, cfg, held=jnp.asarray(first), hold=jnp.asarray(hold)))
    np.testing.assert_array_equal(out[hold], first[hold])
    assert np.abs(out[~hold] - first[~hold]).max() > 1e-3  # the freed stretch is sampled anew


def test_repair_mask_frees_the_colliding_stretch_and_its_neighbours():
    seg = np.zeros((2, 9), bool)
    seg[0, 4] = True  # segment 4 joins waypoints 4 and 5
    hold = np.asarray(repair_mask(jnp.asarray(seg), dilate=2))
    np.testing.assert_array_equal(hold[0], [1, 1, 0, 0, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(hold[1], np.ones(10, bool))


def test_shortcut_keeps_the_ends_and_never_lengthens(arm2, tiny_model, cfg):
    scene = ball_scene(0.0, 0.55, 0.06)
    out, _ = _call(tiny_model, arm2, scene, cfg, jax.random.key(0), repair=False, shortcut=False)
    ds = device_scene(arm2, scene, scene_voxels(scene, n_max=tiny_model.cfg.encoder.num_points))
    x = jnp.asarray(out.samples.paths[int(np.argmin(out.samples.path_length))])
    short = np.asarray(jax.jit(shortcut_device)(arm2, ds.obstacles, no_contacts(ds.allow), x, jax.random.key(2),
                                                jnp.float32(RES)))
    length = lambda p: float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())  # noqa: E731
    np.testing.assert_array_equal(short[[0, -1]], np.asarray(x)[[0, -1]])
    assert length(short) <= length(np.asarray(x)) + 1e-5
    assert length(short) < length(np.asarray(x)) - 1e-3  # the random network's detours leave room to shorten


@pytest.mark.slow  # slow: compiles the batched call (~40 s on the 2-core CPU)
def test_a_batch_equals_its_queries_alone(arm2, tiny_model, cfg):
    scenes = [ball_scene(0.35, 0.25), ball_scene(0.0, 0.55, 0.06)]
    n = tiny_model.cfg.encoder.num_points
    ds = [device_scene(arm2, s, scene_voxels(s, n_max=n)) for s in scenes]
    keys = jax.random.split(jax.random.key(5), 2)
    g = GuideParams.create()
    batch = jax.tree.map(np.asarray, device_plan_batch(
        tiny_model.params, arm2, stack_scenes(ds), jnp.stack([Q_START] * 2), jnp.stack([Q_GOAL] * 2), keys, g, cfg,
        jnp.float32(RES), repair=False))
    for i in range(2):
        one = jax.tree.map(np.asarray, device_plan(tiny_model.params, arm2, ds[i], jnp.asarray(Q_START),
                                                   jnp.asarray(Q_GOAL), keys[i], g, cfg, jnp.float32(RES), repair=False))
        np.testing.assert_array_equal(batch.samples.valid[i], one.samples.valid)
        assert int(batch.sample[i]) == int(one.sample) and bool(batch.certified[i]) == bool(one.certified)
        np.testing.assert_allclose(batch.samples.paths[i], one.samples.paths, atol=2e-3)


def test_plan_on_the_device_returns_only_certified_paths(arm2, tiny_model):
    import gadget_jax as gj

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    scene = ball_scene(0.0, 0.55, 0.06)
    prepared = gj.prepare_scene(arm2, scene, model=tiny_model)
    successes = device_paths = 0
    for seed in range(3):
        res = gj.plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, key=jax.random.key(seed),
                      resolution=RES, device=True, prepared=prepared, time_budget=5.0)
        if res.success:
            successes += 1
            assert res.certified_clearance > CERT_EPS
            assert check_paths(arm2, scene, res.path, resolution=RES / 20).valid
            assert certify_path(arm2, scene, res.path, resolution=RES).certified
            if res.source in ("diffusion", "inpainted"):  # the device's clearance, at the host checker's states
                device_paths += 1
                hc = state_checker(arm2, scene, (), RES)[1]
                assert res.clearance == pytest.approx(path_clearance(hc, res.path), abs=1e-5)
    assert successes >= 1 and device_paths >= 1  # else the assertions above checked nothing
    with pytest.raises(gj.ConfigurationError, match="prepared must be a DeviceScene"):
        gj.plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, device=True, prepared=scene)
    with pytest.raises(gj.ConfigurationError, match="device must be"):
        gj.plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, device="yes")


@pytest.mark.slow  # slow: compiles the batched call's three parts and the single call (~90 s on the 2-core CPU)
def test_a_batch_with_the_repair_equals_its_queries_alone(arm2, tiny_model, cfg):
    """The batch's repair runs only for the queries with no valid sample, `chunk` of them a call (3 here: one
    padded call of 2): each query gets what `device_plan` gives it, repaired or not, certified or not."""
    cases = [((0.35, 0.25, 0.08), 0), ((0.0, 0.4, 0.12), 1), ((0.3, -0.3, 0.1), 0), ((-0.4, 0.0, 0.1), 0)]
    n = tiny_model.cfg.encoder.num_points
    ds = [device_scene(arm2, ball_scene(*c), scene_voxels(ball_scene(*c), n_max=n)) for c, _ in cases]
    keys = jnp.stack([jax.random.key(k) for _, k in cases])
    g = GuideParams.create()
    batch = jax.tree.map(np.asarray, device_plan_batch(
        tiny_model.params, arm2, stack_scenes(ds), jnp.stack([Q_START] * 4), jnp.stack([Q_GOAL] * 4), keys, g, cfg,
        jnp.float32(RES), chunk=2))
    for i in range(4):
        one = jax.tree.map(np.asarray, device_plan(tiny_model.params, arm2, ds[i], jnp.asarray(Q_START),
                                                   jnp.asarray(Q_GOAL), keys[i], g, cfg, jnp.float32(RES)))
        for f in ("sample", "repaired", "certified", "shortcut"):
            assert getattr(batch, f)[i] == getattr(one, f), (i, f)
        np.testing.assert_array_equal(batch.samples.valid[i], one.samples.valid)
        np.testing.assert_allclose(batch.path[i], one.path, atol=2e-3)
        if one.certified:
            assert batch.clearance[i] == pytest.approx(float(one.clearance), abs=1e-5)
    assert batch.repaired.sum() == 3 and batch.certified[batch.repaired].any()  # repairs that succeed and one that fails


@pytest.mark.slow  # slow: compiles the batched call with the repair (~40 s on the 2-core CPU)
def test_plan_batch_equals_plan_per_query(arm2, tiny_model):
    """plan_batch gives each query plan's status on the same samples; a query whose start collides gets its
    status from the host and takes no part in the device call; every success is certified."""
    import gadget_jax as gj

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    scenes = [ball_scene(0.35, 0.25), ball_scene(0.0, 0.55, 0.06), ball_scene(0.0, 0.0, 0.2)]
    keys = [jax.random.key(i) for i in range(3)]
    out = gj.plan_batch(arm2, scenes, [Q_START] * 3, [Q_GOAL] * 3, model=tiny_model, cfg=cfg, keys=keys,
                        resolution=RES, time_budget=5.0)
    assert out[2].status is gj.PlanStatus.START_IN_COLLISION  # the 0.2 m ball holds the base
    for i in range(2):
        one = gj.plan(arm2, scenes[i], Q_START, Q_GOAL, model=tiny_model, cfg=cfg, key=keys[i], resolution=RES,
                      device=True, time_budget=5.0)
        np.testing.assert_array_equal(out[i].samples.valid, one.samples.valid)
        if out[i].source in ("diffusion", "inpainted"):
            assert one.source == out[i].source
        if out[i].success:
            assert out[i].certified_clearance > CERT_EPS
            assert certify_path(arm2, scenes[i], out[i].path, resolution=RES).certified
    assert out[0].success or out[1].success  # else the certificate assertions checked nothing


def test_plan_batch_calls_take_a_few_sizes_whatever_the_batch():
    """`call_size`: a group pads to a power of two over the devices, and larger ones run in calls of
    `DEVICE_BATCH_CHUNK` a device: at most five compiled sizes a device count."""
    from gadget_jax.planning.batch import DEVICE_BATCH_CHUNK, call_size

    assert DEVICE_BATCH_CHUNK == 16
    assert [call_size(n, 1) for n in (1, 2, 3, 5, 16, 17, 1000)] == [1, 2, 4, 8, 16, 16, 16]
    assert [call_size(n, d) for n, d in ((1, 2), (3, 2), (3, 3), (9, 8), (1000, 8))] == [2, 4, 6, 16, 128]
    assert len({call_size(n, 1) for n in range(1, 5000)}) == 5


@pytest.mark.slow  # slow: compiles the batched call for two slot layouts (~60 s on the 2-core CPU)
def test_warmup_batch_compiles_the_batched_call_of_every_layout(arm2, tiny_model, monkeypatch):
    """After `warmup_batch` with two layouts, a batch mixing a small scene and one that needs `STANDARD_CAPACITY`
    compiles no first-stage call; bad input is refused."""
    import gadget_jax as gj
    from gadget_jax.planning import batch as batch_mod
    from gadget_jax.sampling import device_batch
    from gadget_jax.scene import arrays

    monkeypatch.setattr(batch_mod, "BATCH_CAPACITIES", arrays.COMPACT_CAPACITIES)
    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    assert gj.warmup_batch(arm2, tiny_model, cfg=cfg, resolution=RES, max_queries=1) > 0
    before = device_batch._first_batch._cache_size()
    big = parse_scene({"obstacles": far_boxes(20)})
    out = gj.plan_batch(arm2, [ball_scene(0.35, 0.25), big], [Q_START] * 2, [Q_GOAL] * 2, model=tiny_model, cfg=cfg,
                        resolution=RES, time_budget=5.0)
    assert len({r.timings["sample_s"] for r in out}) == 2  # one call a layout
    assert device_batch._first_batch._cache_size() == before
    with pytest.raises(gj.ConfigurationError, match="max_queries"):
        gj.warmup_batch(arm2, tiny_model, cfg=cfg, max_queries=0)


@pytest.mark.slow  # slow: compiles the batched call at two sizes (~40 s on the 2-core CPU)
def test_plan_batch_in_several_calls_gives_what_one_call_gives(arm2, tiny_model, monkeypatch):
    """A batch larger than `call_size` runs as several calls; each query gets what the one-call batch gives it."""
    import gadget_jax as gj
    from gadget_jax.planning import batch as batch_mod

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    scenes = [ball_scene(0.35, 0.25), ball_scene(0.0, 0.55, 0.06), ball_scene(0.3, 0.45, 0.07)]
    keys = [jax.random.key(i) for i in range(3)]
    kw = dict(model=tiny_model, cfg=cfg, keys=keys, resolution=RES, time_budget=5.0)
    one = gj.plan_batch(arm2, scenes, [Q_START] * 3, [Q_GOAL] * 3, **kw)
    monkeypatch.setattr(batch_mod, "DEVICE_BATCH_CHUNK", 1)  # calls of one query
    assert batch_mod.call_size(3, 1) == 1
    several = gj.plan_batch(arm2, scenes, [Q_START] * 3, [Q_GOAL] * 3, **kw)
    for a, b in zip(one, several, strict=True):
        np.testing.assert_array_equal(a.samples.valid, b.samples.valid)
        assert a.status == b.status and a.source == b.source
        if a.success:
            np.testing.assert_allclose(a.path, b.path, atol=2e-3)
    assert any(r.success for r in several)


@pytest.mark.slow  # slow: compiles the batched call for two slot layouts (~80 s on the 2-core CPU)
def test_plan_batch_groups_scenes_by_layout_and_gives_each_query_its_own_result(arm2, tiny_model, monkeypatch):
    """With two layouts (`COMPACT_CAPACITIES`), a batch mixing small scenes and one that needs `STANDARD_CAPACITY`
    runs one call a layout; every query gets what a batch of the standard layout alone gives it."""
    import gadget_jax as gj
    from gadget_jax.planning import batch as batch_mod
    from gadget_jax.scene import arrays

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    big = parse_scene({"obstacles": [ball_scene(0.0, 0.55, 0.06).to_dict()["obstacles"][0], *far_boxes(20)]})
    scenes = [ball_scene(0.35, 0.25), big, ball_scene(0.0, 0.55, 0.06)]
    keys = [jax.random.key(i) for i in range(3)]

    def run(capacities):
        monkeypatch.setattr(batch_mod, "BATCH_CAPACITIES", capacities)
        return gj.plan_batch(arm2, scenes, [Q_START] * 3, [Q_GOAL] * 3, model=tiny_model, cfg=cfg, keys=keys,
                             resolution=RES, time_budget=5.0)

    std, grouped = run((arrays.STANDARD_CAPACITY,)), run(arrays.COMPACT_CAPACITIES)
    walls = {r.timings["sample_s"] for r in grouped}
    assert len(walls) == 2  # two calls: the small scenes together, the big one alone
    assert grouped[0].timings["sample_s"] == grouped[2].timings["sample_s"] != grouped[1].timings["sample_s"]
    for scene, a, b in zip(scenes, std, grouped, strict=True):
        np.testing.assert_array_equal(a.samples.valid, b.samples.valid)
        assert a.status == b.status and a.source == b.source
        if b.success:
            assert certify_path(arm2, scene, b.path, resolution=RES).certified
    assert any(r.success for r in grouped)


@pytest.mark.slow  # slow: compiles the batched call at two sample counts (~90 s on the 2-core CPU)
def test_plan_batch_first_call_of_fewer_samples_sends_on_only_what_it_leaves(arm2, tiny_model):
    """With `first_samples`, the queries the first call certifies keep its samples; the others get what a one-call
    batch gives them for their key folded with 1; every success is certified."""
    import gadget_jax as gj

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=6)
    scenes = [ball_scene(0.35, 0.25), ball_scene(0.0, 0.55, 0.06), ball_scene(0.3, 0.45, 0.07), ball_scene(-0.3, 0.4)]
    keys = [jax.random.key(i) for i in range(4)]
    kw = dict(model=tiny_model, cfg=cfg, resolution=RES, time_budget=5.0)
    two = gj.plan_batch(arm2, scenes, [Q_START] * 4, [Q_GOAL] * 4, keys=keys, first_samples=2, **kw)
    counts = [len(r.samples.valid) for r in two]
    assert set(counts) <= {2, 6} and 2 in counts and 6 in counts  # both calls served some (else nothing is tested)
    rest = [k for k, c in enumerate(counts) if c == 6]
    one = gj.plan_batch(arm2, [scenes[k] for k in rest], [Q_START] * len(rest), [Q_GOAL] * len(rest),
                        keys=[jax.random.fold_in(keys[k], 1) for k in rest], first_samples=0, **kw)
    for k, r in zip(rest, one, strict=True):
        np.testing.assert_array_equal(two[k].samples.valid, r.samples.valid)
        assert two[k].status == r.status and two[k].source == r.source
    for scene, r in zip(scenes, two, strict=True):
        if r.success:
            assert certify_path(arm2, scene, r.path, resolution=RES).certified
    with pytest.raises(gj.ConfigurationError, match="first_samples"):
        gj.plan_batch(arm2, scenes[:1], [Q_START], [Q_GOAL], first_samples=-1, **kw)


SHARD_SCRIPT = """
import os, numpy as np, jax, jax.numpy as jnp
from gadget_jax.model.config import ModelConfig
from gadget_jax.model.network import init_params
from gadget_jax.perception.voxels import scene_voxels
from gadget_jax.planning.query import state_checker
from gadget_jax.planning.result import path_clearance
from gadget_jax.robot.arm import load_robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.device_batch import device_plan_batch, shard_queries, stack_scenes
from gadget_jax.sampling.device_plan import device_scene
from gadget_jax.sampling.reverse import SamplerConfig
from gadget_jax.scene.files import parse_scene
assert len(jax.devices()) == 2, jax.devices()
robot = load_robot(os.path.join("tests", "assets", "arm2.xml"))
mcfg = ModelConfig.tiny()
params = init_params(mcfg, jax.random.key(0))
cfg = SamplerConfig(model=mcfg, num_samples=4)
scenes = [parse_scene({"obstacles": [{"type": "sphere", "name": "b", "position": [0.3 * np.cos(a), 0.3 * np.sin(a), 0.1],
                                      "radius": 0.06}]}) for a in np.linspace(0.3, 2.5, 4)]
ds = stack_scenes([device_scene(robot, s, scene_voxels(s, n_max=mcfg.encoder.num_points)) for s in scenes])
qs, qg = jnp.tile(jnp.array([0.3, -0.5]), (4, 1)), jnp.tile(jnp.array([-1.2, 1.0]), (4, 1))
keys = jax.random.split(jax.random.key(1), 4)
def run(devs):
    batch, (p, r) = shard_queries((ds, qs, qg, keys), devs, (params, robot))
    return jax.tree.map(np.asarray, device_plan_batch(p, r, *batch, GuideParams.create(), cfg, jnp.float32(0.2),
                                                      repair=False, chunk=2))
a, b = run(jax.devices()), run(jax.devices()[:1])
np.testing.assert_array_equal(a.samples.valid, b.samples.valid)
np.testing.assert_array_equal(a.sample, b.sample)
np.testing.assert_array_equal(a.certified, b.certified)
np.testing.assert_allclose(a.samples.paths, b.samples.paths, atol=2e-3)
print("sharded == unsharded", a.samples.valid.sum(), "valid of", a.samples.valid.size)
"""


@pytest.mark.slow  # slow: a fresh JAX process with 2 virtual devices compiles the batched call twice
def test_the_batched_call_sharded_over_two_virtual_devices_equals_one_device(run_on_virtual_devices):
    assert "sharded == unsharded" in run_on_virtual_devices(SHARD_SCRIPT, 2)


def test_scenes_of_any_count_within_the_standard_capacity_share_one_compilation(arm2, tiny_model, cfg):
    """Every scene up to STANDARD_CAPACITY obstacles of each type pads to one layout: five scenes with 1-40 obstacles
    of mixed types compile the device call once."""
    def scene(ns: int, nb: int, nc: int):
        obs = [{"type": "sphere", "position": [0.5 + 0.01 * k, 0.5, 0.3], "radius": 0.02} for k in range(ns)]
        obs += [{"type": "box", "position": [-0.5, 0.5 + 0.01 * k, 0.3], "quaternion": [1, 0, 0, 0],
                 "half_extents": [0.02, 0.02, 0.02]} for k in range(nb)]
        obs += [{"type": "cylinder", "position": [-0.5, -0.5, 0.3 + 0.01 * k], "quaternion": [1, 0, 0, 0],
                 "radius": 0.02, "half_length": 0.02} for k in range(nc)]
        return parse_scene({"obstacles": obs})

    n = tiny_model.cfg.encoder.num_points
    g = GuideParams.create()
    before = None
    for counts in [(1, 0, 0), (0, 3, 0), (0, 0, 5), (2, 17, 9), (16, 32, 40)]:
        s = scene(*counts)
        ds = device_scene(arm2, s, scene_voxels(s, n_max=n))
        jax.block_until_ready(device_plan(tiny_model.params, arm2, ds, jnp.asarray(Q_START), jnp.asarray(Q_GOAL),
                                          jax.random.key(0), g, cfg, jnp.float32(RES), repair=False, shortcut=False))
        before = device_plan._cache_size() if before is None else before
    assert device_plan._cache_size() == before


def test_device_capacity_takes_the_first_layout_that_holds_the_scene(monkeypatch):
    from gadget_jax.scene import arrays

    def boxes(n: int):
        return parse_scene({"obstacles": [{"type": "box", "position": [-0.5, 0.5 + 0.01 * k, 0.3],
                                           "quaternion": [1, 0, 0, 0], "half_extents": [0.02] * 3} for k in range(n)]})

    assert arrays.device_capacity(boxes(3)) == arrays.STANDARD_CAPACITY  # the default: one layout
    monkeypatch.setattr(arrays, "DEVICE_CAPACITIES", arrays.COMPACT_CAPACITIES)
    assert arrays.device_capacity(boxes(3)) == (16, 16, 16)
    assert arrays.device_capacity(boxes(20)) == arrays.STANDARD_CAPACITY
    assert arrays.device_capacity(boxes(40)) == arrays.default_capacity(boxes(40)) == (16, 64, 64)


def test_the_tight_layouts_hold_every_validation_scene_and_each_takes_some(monkeypatch):
    """`TIGHT_CAPACITIES` (for `bench.plan --slot-layouts tight`): every validation scene of the eight families fits one
    of them, each is the first fit of some scene, and a spheres-only scene takes (16, 0, 0)."""
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene import arrays
    from gadget_jax.scene.files import load_problems

    monkeypatch.setattr(arrays, "DEVICE_CAPACITIES", arrays.TIGHT_CAPACITIES)
    panda = load_robot("panda")
    taken = set()
    for fam in ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf"):
        for p in load_problems(f"data/valsets/panda_{fam}.json.gz", panda):
            cap = arrays.device_capacity(p.scene)
            assert cap in arrays.TIGHT_CAPACITIES, (fam, p.name, cap)
            taken.add(cap)
            if fam == "spheres":
                assert cap == (16, 0, 0)
    assert taken == set(arrays.TIGHT_CAPACITIES)


def test_the_batch_warm_up_has_a_far_scene_in_every_layout():
    """`warmup_batch`'s scenes (`planning.batch._layout_scenes`): one for each layout of `COMPACT_CAPACITIES` and of
    `TIGHT_CAPACITIES` (some of which have no slots of a type), each taking its layout, every obstacle more than 1.2 m
    from the arms' base at the origin (their reach is under 0.95 m)."""
    from gadget_jax.planning.batch import _layout_scenes
    from gadget_jax.scene import arrays

    base = np.zeros(3)
    for layouts in (arrays.COMPACT_CAPACITIES, arrays.TIGHT_CAPACITIES):
        scenes = _layout_scenes(layouts)
        assert [arrays.device_capacity(s, layouts) for s in scenes] == list(layouts)
        for s in scenes:
            assert min(np.linalg.norm(np.asarray(o.position) - base) for o in s.obstacles) > 1.2


def test_a_compact_slot_layout_gives_the_standard_layouts_result(arm2, tiny_model, cfg):
    """The same query in a scene padded to (16, 16, 16) slots, to (16, 0, 0) (no box or cylinder slots: a layout of
    `TIGHT_CAPACITIES`) and to `STANDARD_CAPACITY`: the same samples, verdicts, chosen, shortcut and certified path
    (padding slots are masked out of every obstacle pass, and a type without slots is skipped)."""
    n = tiny_model.cfg.encoder.num_points
    g = GuideParams.create()
    seen_certified = 0
    for seed, scene in enumerate([ball_scene(0.0, 0.55, 0.06), ball_scene(0.35, 0.25)]):
        vox = scene_voxels(scene, n_max=n)
        outs = [jax.tree.map(np.asarray, device_plan(tiny_model.params, arm2, device_scene(arm2, scene, vox, (), cap),
                                                     jnp.asarray(Q_START), jnp.asarray(Q_GOAL), jax.random.key(seed),
                                                     g, cfg, jnp.float32(RES)))
                for cap in (None, (16, 16, 16), (16, 0, 0))]
        std = outs[0]
        for compact in outs[1:]:
            np.testing.assert_array_equal(compact.samples.valid, std.samples.valid)
            np.testing.assert_allclose(compact.samples.clearance, std.samples.clearance, atol=1e-6)
            assert bool(compact.certified) == bool(std.certified) and int(compact.sample) == int(std.sample)
            np.testing.assert_allclose(compact.path, std.path, atol=1e-6)
            np.testing.assert_allclose(compact.clearance, std.clearance, atol=1e-6)
        seen_certified += bool(std.certified)
    assert seen_certified >= 1


@pytest.mark.slow  # slow: compiles `plan`'s device call with recovery for 2 and 5 slot layouts (70-90 s each, 2-core CPU)
@pytest.mark.parametrize("layouts", ["COMPACT_CAPACITIES", "TIGHT_CAPACITIES"])
def test_warmup_compiles_every_slot_layout(arm2, tiny_model, cfg, monkeypatch, layouts):
    """With several layouts (`COMPACT_CAPACITIES`; `TIGHT_CAPACITIES`, whose first has no box or cylinder slots),
    `warmup(device=True)` compiles the device call for each: a query in a small scene and one in a scene that needs
    `STANDARD_CAPACITY` compile nothing more."""
    from gadget_jax.planning.plan import plan, warmup
    from gadget_jax.scene import arrays

    monkeypatch.setattr(arrays, "DEVICE_CAPACITIES", getattr(arrays, layouts))
    warmup(arm2, tiny_model, cfg=cfg, resolution=RES, device=True)
    before = device_plan._cache_size()
    big = parse_scene({"obstacles": far_boxes(20)})
    assert arrays.device_capacity(big) == arrays.STANDARD_CAPACITY
    for scene in (ball_scene(0.5, 0.3), big):
        plan(arm2, scene, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=RES, device=True, time_budget=5.0)
    assert device_plan._cache_size() == before


def test_warmup_compiles_what_the_first_host_query_runs(arm2, tiny_model, cfg):
    """`gj.warmup(device=False)` plans once in an empty scene, so the first real query on the host path (a scene
    with obstacles, the same setting) compiles neither the reverse process nor the samples' check again."""
    from gadget_jax.check.device import _check_paths_jit
    from gadget_jax.planning.plan import plan, warmup
    from gadget_jax.sampling.reverse import denoise

    warmup(arm2, tiny_model, cfg=cfg, resolution=RES, device=False)
    before = denoise._cache_size(), _check_paths_jit._cache_size()
    plan(arm2, ball_scene(0.5, 0.3), Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=RES, device=False,
         time_budget=2.0)
    assert (denoise._cache_size(), _check_paths_jit._cache_size()) == before


def test_warmup_on_voxel_input_compiles_the_twins_field_path(arm2, tiny_model, cfg):
    """`gj.warmup(voxel_input=True, voxel_size=, capacities=)` compiles the distance-field path of a twin's size and
    row count, so a query on a real 2 cm set of that count (the encoder's subsample beside it) compiles neither the
    reverse process, the voxel state pass nor the certificate again (a 2 cm shelf twin spent 12 of its 20 s budget
    compiling them, when the warm-up planned on empty sets, which have no field)."""
    from gadget_jax.check.certify import _vectors_jit
    from gadget_jax.check.voxels import _voxel_states
    from gadget_jax.perception.occupancy import twin_grid
    from gadget_jax.perception.voxels import VoxelSet, analytic_occupancy, occupancy_to_voxel_set
    from gadget_jax.planning.plan import plan, warmup

    n_enc = tiny_model.cfg.encoder.num_points
    cap = 2 * n_enc
    warmup(arm2, tiny_model, cfg=cfg, resolution=RES, device=False, voxel_input=True, voxel_size=0.02,
           capacities=(cap,))
    before = denoise._cache_size(), _vectors_jit._cache_size(), _voxel_states._cache_size()
    grid = twin_grid(0.02)
    occ = analytic_occupancy(ball_scene(0.0, 0.5, r=0.05), grid)  # clear of the ends, in the samples' way
    twin, enc = occupancy_to_voxel_set(occ, grid, cap), occupancy_to_voxel_set(occ, grid, n_enc)
    assert 0 < int(np.asarray(twin.mask).sum()) <= cap
    as_numpy = VoxelSet(points=np.asarray(twin.points), mask=np.asarray(twin.mask), voxel_size=twin.voxel_size)
    for obstacles in (twin, as_numpy):  # numpy or JAX arrays: one compilation (`planning.query._as_jax`)
        res = plan(arm2, obstacles, Q_START, Q_GOAL, model=tiny_model, cfg=cfg, resolution=RES, device=False,
                   voxels=enc, time_budget=5.0)
        assert res.success, res.message  # so the stages after sampling ran: the check, shortcut and certificate
    assert (denoise._cache_size(), _vectors_jit._cache_size(), _voxel_states._cache_size()) == before


def test_warmup_refuses_bad_voxel_settings(arm2, tiny_model, cfg):
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.planning.plan import warmup

    with pytest.raises(ConfigurationError, match="voxel_size"):
        warmup(arm2, tiny_model, cfg=cfg, voxel_input=True, voxel_size=0.0)
    with pytest.raises(ConfigurationError, match="capacities"):
        warmup(arm2, tiny_model, cfg=cfg, voxel_input=True, capacities=(1,))


def test_plan_batch_prepares_its_queries_on_threads_as_on_one(arm2, tiny_model, cfg):
    """`planning.batch._prepare` on a pool of threads (as `plan_batch` runs it) gives every query the checks, voxels
    and device scene it gets alone, and the same status for a start in collision."""
    from concurrent.futures import ThreadPoolExecutor

    from gadget_jax.planning import batch

    scenes = [ball_scene(0.35, 0.25), ball_scene(0.0, 0.55, 0.06), ball_scene(0.0, 0.0, 0.2),
              parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.2, 0.5, 0.1],
                                          "radius": 0.05}] + far_boxes(20)})] * 3

    def prep(i):
        return batch._prepare(arm2, tiny_model, scenes[i], Q_START, Q_GOAL, jax.random.key(i), (), cfg=cfg, guide=None,
                              resolution=RES, recover=True, time_budget=5.0, recovery=None, t0=0.0,
                              capacities=((16, 16, 16), (16, 32, 64)))

    alone = [prep(i) for i in range(len(scenes))]
    with ThreadPoolExecutor(4) as pool:
        threaded = list(pool.map(prep, range(len(scenes))))
    for (row_a, fail_a), (row_t, fail_t) in zip(alone, threaded, strict=True):
        assert (fail_a is None) == (fail_t is None)
        if fail_a is not None:
            assert fail_a.status is fail_t.status and fail_a.message == fail_t.message
            continue
        leaves_a, leaves_t = jax.tree.leaves(row_a[-1]), jax.tree.leaves(row_t[-1])
        assert len(leaves_a) == len(leaves_t)
        assert all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves_a, leaves_t, strict=True))
        np.testing.assert_array_equal(row_a[5], row_t[5])  # the goal
    assert sum(f is not None for _, f in alone) == 3  # the 0.2 m ball holds the base in each copy
    assert len({tuple(x.shape for x in jax.tree.leaves(r[-1])) for r, _ in alone if r is not None}) == 2  # two layouts


@pytest.mark.slow  # slow: compiles the batched call with the repair (~40 s on the 2-core CPU)
def test_plan_batch_runs_its_host_stages_on_threads_as_on_one(arm2, tiny_model, monkeypatch):
    """The queries the batched call leaves go through their host stages (the host's shortcut of the valid samples,
    repair, fallback) at once on `HOST_THREADS` threads, and each gets what it gets with one thread: its status,
    source and path, certified. Every query is sent to the host here: its device result is marked uncertified."""
    import gadget_jax as gj
    from gadget_jax.planning import batch as batch_mod

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2)
    # balls the device's own samples get around (marked uncertified below, so the host must do it again)
    scenes = [ball_scene(*c) for c in ((-0.4, 0.3, 0.1), (-0.4, 0.5, 0.1), (-0.2, 0.3, 0.1), (-0.2, 0.5, 0.06),
                                       (0.0, 0.3, 0.1), (0.4, 0.5, 0.1))]
    keys = [jax.random.key(i) for i in range(len(scenes))]
    kw = dict(model=tiny_model, cfg=cfg, keys=keys, resolution=RES, time_budget=120.0)  # a budget no query spends: the same stages run in both
    gj.warmup_batch(arm2, tiny_model, cfg=cfg, resolution=RES, max_queries=len(scenes))  # the deadline counts from the start
    calls = batch_mod._batched_calls

    def uncertified(*a, **k):
        ones, wall = calls(*a, **k)
        return [o.replace(certified=np.False_) for o in ones], wall

    monkeypatch.setattr(batch_mod, "_batched_calls", uncertified)
    monkeypatch.setattr(batch_mod, "HOST_THREADS", 1)
    alone = gj.plan_batch(arm2, scenes, [Q_START] * len(scenes), [Q_GOAL] * len(scenes), **kw)
    monkeypatch.setattr(batch_mod, "HOST_THREADS", 4)
    threaded = gj.plan_batch(arm2, scenes, [Q_START] * len(scenes), [Q_GOAL] * len(scenes), **kw)
    for a, b, scene in zip(alone, threaded, scenes, strict=True):
        assert a.status == b.status and a.source == b.source, (a.message, b.message)
        if a.success:
            np.testing.assert_array_equal(a.path, b.path)
            assert certify_path(arm2, scene, b.path, resolution=RES).certified
    sources = {r.source for r in threaded if r.success}
    assert len([r for r in threaded if r.success]) >= 4 and sources - {"diffusion"}, sources  # host stages' paths


def test_the_stages_loop_chunks_change_no_value_of_the_device_call(arm2, tiny_model, cfg, monkeypatch):
    """The device call's stages walk their states `StageChunks` at a time: with chunks small enough that every stage
    loops several times and with `WIDE_CHUNKS` (the A/B candidate for single queries), its paths, samples and verdicts
    are bit for bit the same and its distances within float32 rounding (the states' FK runs in batches of another
    shape). `device_latency --chunks wide` sets the modules' constants that a call without its own chunks reads: the
    wide call's outputs exactly; an unknown form is refused, and the library's constants are back after it."""
    from experiments.bench import device_latency
    from gadget_jax.check import certify, samples
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling import smooth
    from gadget_jax.sampling.device_plan import WIDE_CHUNKS, StageChunks

    with pytest.raises(ConfigurationError, match="allowed"):
        device_latency.use_chunks("huge")
    scene = ball_scene(0.0, 0.55, 0.06)
    looped, _ = _call(tiny_model, arm2, scene, cfg, jax.random.key(0), chunks=StageChunks(check=80, certify=96, shortcut=5))
    wide, _ = _call(tiny_model, arm2, scene, cfg, jax.random.key(0), chunks=WIDE_CHUNKS)
    for mod, name in ((smooth, "SHORTCUT_CHUNK"), (certify, "CERT_CHUNK"), (samples, "DEVICE_CHECK_CHUNK")):
        monkeypatch.setattr(mod, name, getattr(mod, name))  # restored at the end
    try:
        assert device_latency.use_chunks("wide") == {"samples.DEVICE_CHECK_CHUNK": WIDE_CHUNKS.check,
                                                     "certify.CERT_CHUNK": WIDE_CHUNKS.certify,
                                                     "smooth.SHORTCUT_CHUNK": WIDE_CHUNKS.shortcut}
        patched, _ = _call(tiny_model, arm2, scene, cfg, jax.random.key(0))
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    assert bool(looped.certified)
    distances = ("clearance", "min_distance", "scene_clearance", "state_clearance")
    for (where, a), b, c in zip(jax.tree_util.tree_flatten_with_path(looped)[0], jax.tree.leaves(wide),
                                jax.tree.leaves(patched), strict=True):
        name = jax.tree_util.keystr(where)
        np.testing.assert_array_equal(b, c, err_msg=name)
        if name.split(".")[-1] in distances:
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
    assert smooth.SHORTCUT_CHUNK == 4 and certify.CERT_CHUNK == 1024 and samples.DEVICE_CHECK_CHUNK == 4096


def test_plans_single_query_call_takes_the_wide_chunks_on_accelerators_only(monkeypatch):
    """`plan`'s single-query device call reads its loop chunks at each call (`single_query_chunks`): the wide ones on
    an accelerator, the standard ones on a CPU (where the wide ones were not measured faster), and whatever
    `SINGLE_QUERY_CHUNKS` is set to (the bench's `--single-chunks`) on either."""
    from gadget_jax.sampling import device_plan as dp

    assert dp.single_query_chunks() == (dp.STANDARD_CHUNKS if jax.default_backend() == "cpu" else dp.WIDE_CHUNKS)
    for backend, chunks in (("cpu", dp.STANDARD_CHUNKS), ("gpu", dp.WIDE_CHUNKS), ("tpu", dp.WIDE_CHUNKS)):
        monkeypatch.setattr(jax, "default_backend", lambda b=backend: b)
        assert dp.single_query_chunks() == chunks, backend
        monkeypatch.setattr(dp, "SINGLE_QUERY_CHUNKS", dp.STANDARD_CHUNKS)
        assert dp.single_query_chunks() == dp.STANDARD_CHUNKS, backend
        monkeypatch.setattr(dp, "SINGLE_QUERY_CHUNKS", None)
    assert dp.WIDE_CHUNKS != dp.STANDARD_CHUNKS


def test_unrolled_reverse_loops_give_the_same_samples(arm2, tiny_model, cfg, monkeypatch):
    """`sampling.reverse.UNROLL` unrolls the reverse steps' scans ("steps") and the CBF's iterations too ("all") when
    traced: fewer loop iterations, the same samples (here bit for bit: the same ops on a CPU), from a longer program
    (so the form took effect). `device_latency.use_unroll` sets it for a process and refuses an unknown form."""
    from experiments.bench import device_latency
    from gadget_jax.errors import ConfigurationError
    from gadget_jax.sampling import reverse

    with pytest.raises(ConfigurationError, match="allowed"):
        device_latency.use_unroll("twice")
    vox = scene_voxels(ball_scene(0.0, 0.55, 0.06), n_max=tiny_model.cfg.encoder.num_points)
    ccfg = dataclasses.replace(cfg, num_steps=6, cbf_last_steps=3, cbf_iters=3)
    args = (tiny_model.params, arm2, vox, jnp.asarray(Q_START), jnp.asarray(Q_GOAL), jax.random.key(3),
            GuideParams.create(), ccfg)
    monkeypatch.setattr(reverse, "UNROLL", reverse.UNROLL)  # restored at the end
    out, size = {}, {}
    try:
        for form in ("loops", "steps", "all"):
            device_latency.use_unroll(form)
            out[form] = np.asarray(denoise(*args))
            size[form] = len(denoise.lower(*args).compile().as_text())
    finally:
        monkeypatch.undo()
        jax.clear_caches()
    np.testing.assert_array_equal(out["loops"], out["steps"])
    np.testing.assert_array_equal(out["loops"], out["all"])
    assert reverse.UNROLL is False
    assert size["loops"] < size["steps"] < size["all"], size


def test_plan_batch_runs_a_groups_host_stages_while_the_next_groups_call_runs(arm2, tiny_model, monkeypatch):
    """The host stages of the queries one layout group's calls leave start as soon as those calls return, on
    `HOST_THREADS` threads, while the next group's calls run: with the first group's queries sent to the host and
    their host stage made to take 1 s longer, the second group's call starts before that stage ends; every query
    still gets its status and source, and with one thread (no overlap) the same ones."""
    import threading
    import time as _time

    import gadget_jax as gj
    from gadget_jax.planning import batch as batch_mod
    from gadget_jax.scene import arrays

    cfg = SamplerConfig(model=tiny_model.cfg, num_samples=2)
    big = parse_scene({"obstacles": [ball_scene(0.0, 0.55, 0.06).to_dict()["obstacles"][0], *far_boxes(20)]})
    scenes = [ball_scene(0.35, 0.25), big]  # two layouts: two groups, the small scene's first
    monkeypatch.setattr(batch_mod, "BATCH_CAPACITIES", arrays.COMPACT_CAPACITIES)
    calls, receive = batch_mod._batched_calls, batch_mod._receive
    events: list[tuple[str, float]] = []
    lock = threading.Lock()

    def note(what):
        with lock:
            events.append((what, _time.perf_counter()))

    def batched(robot, model, live, *a, **k):
        note(f"call{len(live[0][1].obstacles.obstacles)}")
        ones, wall = calls(robot, model, live, *a, **k)
        first = len(live[0][1].obstacles.obstacles) == 1  # the small scene's group: to the host
        return [o.replace(certified=np.False_) if first else o for o in ones], wall

    def slow_receive(row, one, passes, out):
        if not bool(one.certified):
            _time.sleep(1.0)
        receive(row, one, passes, out)
        note(f"host{row[0]}")

    monkeypatch.setattr(batch_mod, "_batched_calls", batched)
    monkeypatch.setattr(batch_mod, "_receive", slow_receive)
    kw = dict(model=tiny_model, cfg=cfg, keys=[jax.random.key(i) for i in range(2)], resolution=RES, time_budget=60.0)
    res = {}
    for threads in (4, 1):
        monkeypatch.setattr(batch_mod, "HOST_THREADS", threads)
        events.clear()
        res[threads] = gj.plan_batch(arm2, scenes, [Q_START] * 2, [Q_GOAL] * 2, **kw)
        at = dict(events)
        assert (at[f"call{len(big.obstacles)}"] < at["host0"]) == (threads > 1), (threads, events)
    for a, b in zip(res[1], res[4], strict=True):
        assert a.status == b.status and a.source == b.source
