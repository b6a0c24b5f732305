"""Tests of experiments/data/make_data.py: shard contents, resume after a kill, determinism across
runs, voxel strip/restore, the mixed-family shard plan and a mixed run with grasp contacts.

Every shard is built in a fresh spawned process (OMPL's RNG is process-global), so each costs a
few seconds of start-up plus planning: the runs here are two scenes of one shard each.
"""

from __future__ import annotations

import json
import pathlib
import re
import shutil

import numpy as np
import pytest

from experiments.data.make_data import (
    DataConfig,
    parse_families,
    restore_voxels,
    run,
    shard_path,
    shard_plan,
    strip_voxels,
)
from gadget_jax.check.device import check_paths
from gadget_jax.check.host import HostChecker
from gadget_jax.errors import ConfigurationError
from gadget_jax.robot.ik import gripper_bodies
from gadget_jax.scene.files import parse_scene
from gadget_jax.scene.generate import generate_scene, generate_scene_with_regions

CFG = DataConfig(num_scenes=2, shard_size=1)  # the real settings, two scenes
TIMINGS = ("plan_time", "simplify_time", "demo_time", "demo_cpu_time")  # measurements: differ between runs


def _load(path: pathlib.Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _card(out: pathlib.Path) -> dict:
    return json.loads((out / "dataset.json").read_text())


def _assert_same_shard(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    """Equal arrays (dtype, shape, values), timings and the seconds in failure messages aside."""
    assert sorted(a) == sorted(b)
    for k in a:
        if k in TIMINGS:
            assert a[k].shape == b[k].shape, k
        elif k == "failures":
            strip = [[re.sub(r"[\d.]+ s\b", "", m) for m in x.tolist()] for x in (a[k], b[k])]
            assert strip[0] == strip[1]
        else:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> pathlib.Path:
    """One uninterrupted run of `CFG`."""
    out = tmp_path_factory.mktemp("full")
    run(CFG, out, workers=1, command="test")
    return out


def test_shards_are_valid(uninterrupted, panda):
    robot = panda
    card = _card(uninterrupted)
    total = 0
    for k in range(CFG.num_shards):
        z = _load(shard_path(uninterrupted, k))  # arrays only: loads without pickle
        m = len(z["paths"])
        total += m
        assert z["paths"].shape == (m, CFG.horizon, robot.dof) and z["paths"].dtype == np.float32
        np.testing.assert_array_equal(z["paths"][:, 0], z["q_start"])
        np.testing.assert_array_equal(z["paths"][:, -1], z["q_goal"])
        assert np.all(np.linalg.norm(z["q_goal"] - z["q_start"], axis=-1) >= 1.5)
        assert z["scene_seed"].tolist() == [CFG.seed_base + k]
        scene = parse_scene(json.loads(bytes(z["scene_json"][0])))
        assert scene == generate_scene("spheres", int(z["scene_seed"][0]))  # regenerates exactly
        assert z["voxels"].shape == (1, CFG.n_max, 3) and z["voxel_mask"].shape == (1, CFG.n_max)
        assert z["voxel_mask"].any()
        assert m + len(z["failures"]) == CFG.problems_per_scene
        for si in np.unique(z["scene_index"]):
            rows = z["scene_index"] == si
            assert np.all(check_paths(robot, scene, z["paths"][rows]).valid)
        np.testing.assert_allclose(z["path_length"], np.linalg.norm(np.diff(z["paths"], axis=1), axis=-1).sum(-1),
                                   rtol=1e-5)
    assert total >= 1, "no trajectory in the test run: nothing was checked"
    assert card["trajectories"] == total and card["shards_present"] == CFG.num_shards


def test_resume_after_kill_equals_uninterrupted_run(uninterrupted, tmp_path):
    # a copy of the run as if killed while building shard 1: shard 0 done, a stray temp file left
    out = tmp_path / "killed"
    shutil.copytree(uninterrupted, out)
    shard_path(out, 1).unlink()
    (out / "dataset.json").unlink()
    (out / ".shard_00001.npz.tmp99999.npz").write_bytes(b"truncated")
    shard0 = shard_path(out, 0).read_bytes()
    card = run(CFG, out, workers=1, command="test")  # resumes: builds shard 1 only, in a new process
    assert card["shards_present"] == CFG.num_shards and card["trajectories"] == _card(uninterrupted)["trajectories"]
    assert shard_path(out, 0).read_bytes() == shard0  # finished shards are not rebuilt
    _assert_same_shard(_load(shard_path(out, 1)), _load(shard_path(uninterrupted, 1)))


@pytest.mark.slow
def test_partial_runs_into_a_fresh_folder_equal_one_run(uninterrupted, tmp_path):
    # --shards 0:1, then the rest: the same seeds in another folder give identical arrays
    run(CFG, tmp_path, workers=1, command="test", shards=range(0, 1))
    assert shard_path(tmp_path, 0).exists() and not shard_path(tmp_path, 1).exists()
    run(CFG, tmp_path, workers=1, command="test")
    for k in range(CFG.num_shards):
        _assert_same_shard(_load(shard_path(tmp_path, k)), _load(shard_path(uninterrupted, k)))


def test_strip_and_restore_voxels_round_trip(uninterrupted, tmp_path):
    src = shard_path(uninterrupted, 0)
    dst = tmp_path / src.name
    strip_voxels(src, dst)
    stripped = _load(dst)
    assert "voxels" not in stripped and "voxel_mask" not in stripped
    assert restore_voxels(dst, CFG.n_max)
    assert not restore_voxels(dst, CFG.n_max)  # already has them
    _assert_same_shard(_load(dst), _load(src))
    np.testing.assert_array_equal(_load(dst)["plan_time"], _load(src)["plan_time"])  # a copy, not a rerun


# ---------------------------------------------------------------------------------------------
# Mixed families

MIXED = DataConfig(num_scenes=2, shard_size=1, families=(("tabletop", 1.0), ("cage", 1.0)))


def test_shard_plan_shares_and_interleaving():
    cfg = DataConfig(num_scenes=2000, shard_size=100,
                     families=(("spheres", 0.4), ("bin", 0.1), ("shelf", 0.1), ("tabletop", 0.1), ("crate", 0.3)))
    plan = shard_plan(cfg)
    assert len(plan) == cfg.num_shards == 20
    counts = {f: sum(p[0] == f for p in plan) for f, _ in cfg.families}
    assert counts == {"spheres": 8, "bin": 2, "shelf": 2, "tabletop": 2, "crate": 6}
    for f in counts:  # each family's local shards in order 0, 1, ...: its seeds never overlap
        assert [j for g, j in plan if g == f] == list(range(counts[f]))
    assert {f for f, _ in plan[:5]} >= {"spheres", "crate"}  # a prefix holds the big families already
    # one family: the original layout (shard k = scenes k * shard_size ...)
    assert shard_plan(DataConfig(num_scenes=250, shard_size=100)) == [("spheres", 0), ("spheres", 1), ("spheres", 2)]
    # tiny sets: every family still gets a shard
    tiny = shard_plan(DataConfig(num_scenes=3, shard_size=1, families=(("spheres", 10.0), ("bin", 1.0), ("cage", 1.0))))
    assert sorted(f for f, _ in tiny) == ["bin", "cage", "spheres"]


def test_parse_families():
    assert parse_families("spheres:0.4,bin:0.1, tabletop") == (("spheres", 0.4), ("bin", 0.1), ("tabletop", 1.0))
    for bad, msg in (("kitchen:1", "unknown family"), ("bin:1,bin:2", "twice"), ("bin:x", "must be a number"),
                     ("bin:0", "> 0"), ("bin:-1", "> 0"), ("bin:nan", "> 0"), ("", "at least one")):
        with pytest.raises(ConfigurationError, match=msg):
            parse_families(bad)


@pytest.fixture(scope="module")
def mixed_run(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("mixed")
    run(MIXED, out, workers=1, command="test")
    return out


@pytest.mark.slow  # two shards in fresh processes, IK grasp goals and their check: ~1-4 min on this 2-core CPU
def test_mixed_shards_carry_family_contacts_and_pass_the_check(mixed_run, panda):
    card = _card(mixed_run)
    assert card["scene_family"] == "mixed" and card["shard_families"] == ["tabletop", "cage"]
    total = 0
    for k, (family, j) in enumerate(shard_plan(MIXED)):
        z = _load(shard_path(mixed_run, k))
        assert str(z["family"]) == family and z["scene_seed"].tolist() == [MIXED.seed_base + j]
        scene = parse_scene(json.loads(bytes(z["scene_json"][0])))
        assert scene == generate_scene_with_regions(family, int(z["scene_seed"][0]))[0]
        assert z["num_surface_voxels"].shape == (1,) and z["num_surface_voxels"][0] >= z["voxel_mask"][0].sum()
        m = len(z["paths"])
        total += m
        assert z["allowed_contacts"].shape == z["start_kind"].shape == z["demo_time"].shape == (m,)
        for r in range(m):
            pairs = tuple(tuple(p) for p in json.loads(str(z["allowed_contacts"][r])))
            obstacles = {o for _, o in pairs}
            assert len(obstacles) == 1 and {b for b, _ in pairs} == set(gripper_bodies(panda))  # one grasped object
            assert z["start_kind"][r] in ("random", "ready") and z["demo_time"][r] > 0
            assert bool(check_paths(panda, scene, z["paths"][r], allowed_contacts=pairs).valid)
            assert HostChecker(panda, scene).is_valid(z["paths"][r][0])  # the start touches nothing
        assert card["families"][family]["trajectories"] == m
    assert total >= 1, "no trajectory in the mixed run: nothing was checked"


@pytest.mark.slow
def test_mixed_resume_equals_uninterrupted(mixed_run, tmp_path):
    out = tmp_path / "killed"
    shutil.copytree(mixed_run, out)
    shard_path(out, 1).unlink()
    shard0 = shard_path(out, 0).read_bytes()
    run(MIXED, out, workers=1, command="test")
    assert shard_path(out, 0).read_bytes() == shard0
    _assert_same_shard(_load(shard_path(out, 1)), _load(shard_path(mixed_run, 1)))
