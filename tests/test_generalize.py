"""The leave-one-family-out split (`gadget_jax.model.data.leave_out`) and the study's model folders
(`experiments.generalize`): a held-out family has no scene in the training shards."""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest

from experiments import generalize
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.data import DatasetError, leave_out, load_shards, shard_family
from gadget_jax.scene.generate import generate_scene
from tests.synthetic import synthetic_arrays

FAMILIES = ("bin", "cage", "tabletop")
SCENES = 3  # per shard


def _scene_json(family: str, seed: int) -> str:
    return json.dumps(generate_scene(family, seed).to_dict(), separators=(",", ":"))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> pathlib.Path:
    """Six shards of three families (two each, interleaved as make_data does), each holding real scenes
    of its family (scene_json of the generator, family-local seeds from 0) and synthetic paths; every
    scene's voxels are filled with (family index, shard index, scene index) so that a voxel row names its scene."""
    folder = tmp_path_factory.mktemp("mixed")
    rng = np.random.default_rng(0)
    for k in range(6):
        fi, j = k % 3, k // 3
        fam = FAMILIES[fi]
        a = synthetic_arrays(rng, SCENES, 2, 16, 32, np.asarray([(-1.0, 1.0)] * 7))
        seeds = np.arange(j * SCENES, (j + 1) * SCENES, dtype=np.int64)
        a["voxels"] = np.broadcast_to(np.asarray([[fi, k, i] for i in range(SCENES)], np.float32)[:, None],
                                      a["voxels"].shape).copy()
        a.update(family=np.asarray(fam), scene_seed=seeds,
                 scene_json=np.char.encode(np.asarray([_scene_json(fam, int(s)) for s in seeds]), "utf-8"))
        np.savez(folder / f"shard_{k:05d}.npz", **a)
    return folder


@pytest.mark.parametrize("held", [("cage",), ("bin", "tabletop")])
def test_leave_out_holds_out_every_scene_of_the_family(mixed, held):
    split = leave_out(mixed, held)
    held_scenes = {_scene_json(f, s) for f in held for s in range(2 * SCENES)}
    train_scenes = set()
    for f in split.train:
        with np.load(f) as z:
            train_scenes |= {bytes(b).decode() for b in z["scene_json"]}
    assert not train_scenes & held_scenes  # no scene of a held-out family trains
    others = {_scene_json(f, s) for f in FAMILIES if f not in held for s in range(2 * SCENES)}
    assert train_scenes == others  # and every scene of the other families does
    assert {shard_family(f) for f in split.excluded} == set(held) and len(split.excluded) == 2 * len(held)
    ds = load_shards(list(split.train))  # what training sees: no voxel row of a held-out family's scene
    fam_of_scene = ds.voxels[:, 0, 0].astype(int)
    assert not set(fam_of_scene) & {FAMILIES.index(f) for f in held}
    assert ds.num_examples == 2 * SCENES * 2 * (3 - len(held))
    assert dict(split.families) == {f: 2 for f in FAMILIES if f not in held}


def test_leave_out_all_families_and_cap(mixed):
    full = leave_out(mixed, ())
    assert len(full.train) == 6 and not full.excluded
    capped = leave_out(mixed, (), shards_per_family=1)
    assert [shard_family(f) for f in capped.train] == list(FAMILIES)  # the first shard of each family
    assert [f.name for f in capped.train] == ["shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]


def test_leave_out_refuses_what_measures_nothing(mixed, tmp_path):
    with pytest.raises(DatasetError, match="no shard in the data"):
        leave_out(mixed, ("shelf",))  # not in the data: nothing would be held out
    with pytest.raises(DatasetError, match="no training shard"):
        leave_out(mixed, FAMILIES)
    with pytest.raises(DatasetError, match="no shard_"):
        leave_out(tmp_path, ("cage",))
    with pytest.raises(DatasetError, match="shards_per_family"):
        leave_out(mixed, (), shards_per_family=0)


def test_shard_without_family_is_spheres(tmp_path):
    a = synthetic_arrays(np.random.default_rng(1), 2, 1, 8, 8, np.asarray([(-1.0, 1.0)] * 7))
    np.savez(tmp_path / "shard_00000.npz", **a)
    assert shard_family(tmp_path / "shard_00000.npz") == "spheres"
    np.savez(tmp_path / "shard_00001.npz", **a, family=np.asarray(["a", "b"]))
    with pytest.raises(DatasetError, match="one non-empty name"):
        shard_family(tmp_path / "shard_00001.npz")


def test_model_folders_split_from_the_all_pool_and_refuse_another_definition(mixed, tmp_path):
    data = shutil.copytree(mixed, tmp_path / "data")  # a copy: one of its shards is replaced below
    out = tmp_path / "out"
    study = generalize.Study(data=(str(data),), robot="panda", preset="tiny", mode="scratch", init_from=None,
                             shards_per_family=None, train_overrides=(("num_steps", 4),))
    _, all_split = generalize.prepare_model(out, study, ())
    mdir, split = generalize.prepare_model(out, study, ("cage",), pool=all_split.train)
    rec = json.loads((mdir / "split.json").read_text())
    assert mdir.name == "without_cage" and rec["held_out"] == ["cage"]
    assert set(rec["families"]) == {"bin", "tabletop"} and rec["trajectories"] == 2 * 2 * SCENES * 2
    assert all(shard_family(f) != "cage" for f in map(pathlib.Path, rec["train"]))
    again = generalize.prepare_model(out, study, ("cage",), pool=all_split.train)[1]  # resumed: the same split
    assert again.train == split.train
    victim = pathlib.Path(rec["train"][0])  # another shard under the same name: the recorded split refuses it
    with np.load(victim) as z:
        a = {k: z[k] for k in z.files}
    np.savez(victim, **{**a, "scene_seed": a["scene_seed"] + 100})
    with pytest.raises(DatasetError, match="other scenes"):
        generalize.prepare_model(out, study, ("cage",), pool=all_split.train)
    other = generalize.Study(**{**study.__dict__, "train_overrides": (("num_steps", 8),)})
    with pytest.raises(ConfigurationError, match="defined otherwise"):
        generalize.prepare_model(out, other, ("cage",), pool=all_split.train)


def test_parse_holdouts():
    present = ("spheres", "bin", "shelf", "bookshelf")
    assert generalize.parse_holdouts(None, present) == (("spheres",), ("bin",), ("shelf",), ("bookshelf",))
    assert generalize.parse_holdouts("bin,shelf+bookshelf", present) == (("bin",), ("shelf", "bookshelf"))
    for bad in ("cage", "bin,bin", "bin,", "shelf+"):
        with pytest.raises(ConfigurationError):
            generalize.parse_holdouts(bad, present)


def test_pack_unpack_gives_the_training_arrays_back_bit_for_bit(mixed, tmp_path):
    from experiments import generalize_data
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.scene.files import parse_scene

    generalize_data.pack([str(mixed)], tmp_path / "pack", shards_per_family=1, command="test")
    with np.load(tmp_path / "pack" / "shard_00000.npz") as z:  # whole digests, also one that ends in a NUL byte
        assert z["scene_sha256"].shape == (SCENES, 32)
        assert bytes(z["scene_sha256"][0]) == generalize_data.scene_fingerprint(_scene_json("bin", 0).encode())
    assert generalize_data.unpack(tmp_path / "pack", tmp_path / "out", workers=1) == 3
    for k, src in enumerate(leave_out(mixed, (), shards_per_family=1).train):
        with np.load(src) as a, np.load(tmp_path / "out" / f"shard_{k:05d}.npz") as b:
            for key in ("paths", "q_start", "q_goal", "scene_index", "family", "scene_seed", "scene_json"):
                assert np.array_equal(a[key], b[key]) and a[key].dtype == b[key].dtype, key
            assert b["voxels"].shape == a["voxels"].shape  # recomputed from the regenerated scene
            vs = scene_voxels(parse_scene(json.loads(bytes(b["scene_json"][1]))), n_max=a["voxels"].shape[1])
            assert np.array_equal(b["voxels"][1], np.asarray(vs.points)) and np.array_equal(b["voxel_mask"][1], vs.mask)
    assert generalize_data.unpack(tmp_path / "pack", tmp_path / "out", workers=1) == 0  # resumes: nothing left


def test_unpack_at_another_point_count_recomputes_the_voxels_and_keeps_the_paths(mixed, tmp_path):
    """The scale study's encoders of more points train on the same scenes and paths (`unpack --n-max`)."""
    from experiments import generalize_data
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.scene.files import parse_scene

    generalize_data.pack([str(mixed)], tmp_path / "pack", shards_per_family=1, command="test")
    assert generalize_data.unpack(tmp_path / "pack", tmp_path / "n48", workers=1, n_max=48) == 3
    src = leave_out(mixed, (), shards_per_family=1).train[2]
    with np.load(src) as a, np.load(tmp_path / "n48" / "shard_00002.npz") as b:
        assert a["voxels"].shape[1] == 32 and b["voxels"].shape == (SCENES, 48, 3)
        assert np.array_equal(a["paths"], b["paths"]) and np.array_equal(a["scene_json"], b["scene_json"])
        for i in range(SCENES):
            vs = scene_voxels(parse_scene(json.loads(bytes(b["scene_json"][i]))), n_max=48)
            assert np.array_equal(b["voxels"][i], np.asarray(vs.points)) and np.array_equal(b["voxel_mask"][i], vs.mask)
    with pytest.raises(DatasetError, match="48 voxel points"):  # no folder mixes point counts
        generalize_data.unpack(tmp_path / "pack", tmp_path / "n48", workers=1, n_max=32)


def test_unpack_refuses_a_scene_that_regenerates_differently(mixed, tmp_path):
    from experiments import generalize_data

    generalize_data.pack([str(mixed)], tmp_path / "pack", shards_per_family=1, command="test")
    f = tmp_path / "pack" / "shard_00000.npz"
    with np.load(f) as z:
        a = {k: z[k] for k in z.files}
    a["scene_seed"] = a["scene_seed"] + 1  # another scene than the one the paths were planned in
    np.savez(f, **a)
    with pytest.raises(DatasetError, match="regenerates differently"):
        generalize_data.unpack_arrays(f)


@pytest.mark.slow
def test_study_end_to_end_stops_at_the_deadline_and_resumes(tmp_path):
    """`python -m experiments.generalize` on three families of synthetic paths (real scenes): `--deadline-s 0`
    stops after the first training chunk; the rerun finishes both models and writes the table (~2 min on CPU)."""
    from gadget_jax.model.config import PANDA_Q_LIMITS

    data = tmp_path / "data"
    data.mkdir()
    rng = np.random.default_rng(2)
    for k, fam in enumerate(("bin", "cage", "tabletop")):
        a = synthetic_arrays(rng, 2, 4, 16, 32, np.asarray(PANDA_Q_LIMITS))
        a.update(family=np.asarray(fam), scene_seed=np.arange(2, dtype=np.int64),
                 scene_json=np.char.encode(np.asarray([_scene_json(fam, s) for s in range(2)]), "utf-8"))
        np.savez(data / f"shard_{k:05d}.npz", **a)
    settings = tmp_path / "settings.json"
    d = json.loads(pathlib.Path("experiments/presets/default.json").read_text())["settings"]
    settings.write_text(json.dumps({"settings": {**d, "steps": None}}))  # the tiny model's K = 20 steps
    argv = ["--data", str(data), "--out", str(tmp_path / "out"), "--holdout", "cage", "--preset", "tiny",
            "--steps", "4", "--batch", "8", "--save-every", "2", "--log-every", "2", "--n", "2", "--samples", "2",
            "--query-batch", "1", "--settings", str(settings)]
    first = generalize.main([*argv, "--deadline-s", "0"])
    assert [r["unseen"]["n"] for r in first["rows"]] == [0] and first["rows"][0]["all"]["n"] == 0
    models = tmp_path / "out" / "models"
    assert (models / "all" / "train" / "checkpoints" / "2").is_dir() and not (models / "without_cage").exists()
    summary = generalize.main(argv)
    row = summary["rows"][0]
    assert row["family"] == "cage" and row["unseen"]["complete"] and row["all"]["complete"]
    assert row["unseen"]["n"] == row["all"]["n"] == 2
    split = json.loads((models / "without_cage" / "split.json").read_text())
    assert set(split["families"]) == {"bin", "tabletop"}
    assert "| cage |" in (tmp_path / "out" / "table.md").read_text()
    from experiments.audit import audit_folder

    audited = audit_folder(tmp_path / "out", progress=False)  # both models' records are indexed for the audit
    assert sorted((pathlib.Path(r["summary"]).parent.parent.name, r["env"], r["records"]) for r in audited) == [
        ("all", "cage", 2), ("without_cage", "cage", 2)]
    assert all(r["unauditable"] == 0 for r in audited)
    with pytest.raises(ConfigurationError, match="defined otherwise"):
        generalize.main([*argv[:argv.index("--steps")], "--steps", "6", *argv[argv.index("--steps") + 2:]])


def test_scene_fingerprint_ignores_float_rounding_and_sees_a_moved_obstacle():
    """Another CPU's numpy gives the same generator's scene within a few ulps; the fingerprint must not see that,
    and must see any change a generator's parameter could make."""
    from experiments import generalize_data

    scene = json.loads(_scene_json("bin", 0))
    base = generalize_data.scene_fingerprint(json.dumps(scene).encode())
    box = scene["obstacles"][0]
    ulps = json.loads(json.dumps(scene))
    ulps["obstacles"][0]["position"] = [float(np.nextafter(np.nextafter(x, 1.0), 1.0)) for x in box["position"]]
    assert ulps != scene and generalize_data.scene_fingerprint(json.dumps(ulps).encode()) == base
    moved = json.loads(json.dumps(scene))
    moved["obstacles"][0]["position"][0] += 1e-5
    assert generalize_data.scene_fingerprint(json.dumps(moved).encode()) != base


def test_a_models_records_are_indexed_for_the_audit(tmp_path):
    """`index_for_audit` names the test set beside a model's records, so `experiments.audit` re-checks the study's
    claimed successes with MuJoCo: a Bi-RRT path on Panda bin problem 0 is audited, an unstored one is not."""
    from experiments.audit import audit_folder
    from experiments.evaluation.records import append_record, write_paths
    from experiments.evaluation.run import file_id, testset_file
    from gadget_jax.planning.ompl import plan_ompl
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.files import load_problems

    panda = load_robot("panda")
    problems = load_problems(testset_file("panda", "bin"), panda)[:2]
    mdir = tmp_path / "out" / "models" / "all"
    sid = file_id(testset_file("panda", "bin"))
    generalize.index_for_audit(mdir, "panda", "bin", sid)
    generalize.index_for_audit(mdir, "panda", "bin", sid)  # idempotent
    env_dir = mdir / "eval" / "panda_bin"
    env_dir.mkdir(parents=True)
    res = plan_ompl(panda, problems[0].scene, problems[0].q_start, problems[0].q_goal, "rrtconnect", time_limit=5.0,
                    seed=0, allowed_contacts=problems[0].allowed_contacts)
    assert res.success
    for i in range(2):
        append_record(env_dir / "gadget.jsonl", {"index": i, "name": problems[i].name, "method": "gadget", "success": True})
    write_paths(env_dir / "gadget.paths.npz", {0: np.asarray(res.path, np.float32)})
    rows = audit_folder(tmp_path / "out", progress=False)
    assert [(r["env"], r["method"], r["records"], r["claimed"], r["audited"], r["unauditable"]) for r in rows] == [
        ("bin", "gadget", 2, 2, 1, 1)]
    info = json.loads((mdir / "eval" / "summary_panda.json").read_text())
    assert info["envs"] == {"bin": {"problems": str(testset_file("panda", "bin")), "problem_set_id": sid}}


def test_the_table_names_the_device_of_each_cell_when_the_records_differ():
    """A study whose calls came on two GPU kinds says which cells each made; one kind is named once."""
    def entry(dev):
        return {"n": 10, "num_success": 9, "sr": 0.9, "sr_ci95": (0.6, 0.98), "complete": True, "devices": [dev]}

    rows = [{"family": "bin", "held_out": ["bin"], "unseen": entry("H200"), "all": entry("H100")},
            {"family": "cage", "held_out": ["cage"], "unseen": entry("H200"), "all": entry("H100")}]
    summary = {"method": "gadget", "n": 10, "mode": "scratch", "init_from": None, "device": "H200", "rows": rows}
    text = generalize.render_table(summary)
    assert "records on H100: bin (all), cage (all); H200: bin (unseen), cage (unseen)" in text
    one = [{**r, "all": entry("H200")} for r in rows]
    assert "(records on H200)" in generalize.render_table({**summary, "rows": one})
