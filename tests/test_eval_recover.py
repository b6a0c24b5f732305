"""experiments.eval's gadget_recover method and a newcomer's first eval: records name the stage that served,
their claimed successes pass the independent check, and the default output folder never meets the
committed records."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np
import pytest

from experiments import eval as ev
from gadget_jax.check.device import check_paths
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.config import ModelConfig
from gadget_jax.scene.files import Problem, parse_scene

REPO = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_gadget(tmp_path_factory) -> str:
    """A random-weight tiny scene-conditioned checkpoint."""
    from gadget_jax.model import checkpoint as ckpt
    from gadget_jax.model.config import TrainConfig
    from gadget_jax.model.train import init_train_state

    root = tmp_path_factory.mktemp("ckpt") / "gadget"
    tcfg = TrainConfig(batch_size=16, num_steps=10, save_every=10, warmup_steps=2)
    mngr = ckpt.make_manager(root / ckpt.CHECKPOINT_SUBDIR)
    ckpt.save(mngr, init_train_state(ModelConfig.tiny(), tcfg), ModelConfig.tiny(), tcfg)
    mngr.wait_until_finished()
    mngr.close()
    return str(root)


def test_gadget_recover_records_the_stage_and_verified_paths(arm2, tmp_path, tiny_gadget):
    wall = parse_scene({"obstacles": [
        {"type": "sphere", "name": f"b{k}", "position": [0.45 * np.cos(a), 0.45 * np.sin(a), 0.1], "radius": 0.06}
        for k, a in enumerate(np.linspace(0.2, 1.2, 5))]})
    probs = [Problem(robot=arm2.name, scene=wall, q_start=(-0.3, 0.2), q_goal=(1.8, -0.4), name="wall"),
             Problem(robot=arm2.name, scene=parse_scene({"obstacles": []}), q_start=(-1.0, 0.3), q_goal=(1.5, -0.7))]
    s = dataclasses.replace(ev.EvalSettings(), samples=4, steps=4, checkpoint=tiny_gadget, recover_budget=60.0)
    cfg = ev.run_method("gadget_recover", arm2, probs, tmp_path, s, set_id="t", progress=False)
    assert cfg["kind"] == "gadget_recover" and cfg["time_budget"] == 60.0 and "shortcut_margin" in cfg["recovery"]
    recs = ev.read_records(tmp_path / "gadget_recover.jsonl")
    assert [r["index"] for r in recs] == [0, 1]
    from experiments.evaluation.records import paths_file, read_paths

    side = read_paths(paths_file(tmp_path / "gadget_recover.jsonl"))
    for r, prob in zip(recs, probs):
        assert r["success"], r["message"]
        assert r["source"] in ("diffusion", "repaired", "fallback")
        stages = ("sample_s", "check_s", "repair_s", "fallback_s", "shortcut_s")
        assert r["time_s"] == pytest.approx(sum(r[k] for k in stages))
        path = side[r["index"]]
        np.testing.assert_allclose(path[[0, -1]], [prob.q_start, prob.q_goal], atol=1e-6)
        assert bool(np.asarray(check_paths(arm2, prob.scene, path[None]).valid)[0])
    assert recs[0]["source"] != "diffusion"  # random weights never clear the wall of balls (see test_recovery)


def test_first_eval_in_a_fresh_clone_runs_and_leaves_committed_records_alone(tmp_path, monkeypatch):
    """`python -m experiments.eval --robot panda --env shelf --n ...` in a checkout whose results/eval holds
    records of another configuration: the default --out is runs/eval, so it runs and touches nothing there."""
    for d in ("data", "checkpoints", "robots"):
        os.symlink(REPO / d, tmp_path / d)
    committed = tmp_path / "results" / "eval" / "panda_shelf" / "linear.jsonl"
    committed.parent.mkdir(parents=True)
    committed.write_text(json.dumps({"index": 0, "config_id": "another", "success": True}) + "\n")
    before = committed.read_bytes()
    monkeypatch.chdir(tmp_path)
    ev.main(["--robot", "panda", "--env", "shelf", "--n", "2", "--method", "linear", "--no-plot", "--quiet"])
    assert committed.read_bytes() == before
    recs = ev.read_records(tmp_path / "runs" / "eval" / "panda_shelf" / "linear.jsonl")
    assert [r["index"] for r in recs] == [0, 1]


def test_a_compressed_problem_file_keeps_its_set_id(tmp_path):
    """Records name their problem set by `file_id`: gzipping a test set must not orphan its records."""
    from gadget_jax.scene.files import load_problems, save_problems

    probs = load_problems(REPO / "data" / "valsets" / "panda_shelf.json")[:3]
    (tmp_path / "a").mkdir()
    save_problems(probs, tmp_path / "a" / "set.json")
    save_problems(probs, tmp_path / "set.json.gz")
    (tmp_path / "b").mkdir()
    save_problems(probs, tmp_path / "b" / "set.json.gz")
    assert ev.file_id(tmp_path / "a" / "set.json") == ev.file_id(tmp_path / "set.json.gz")
    assert ev.file_id(tmp_path / "a") == ev.file_id(tmp_path / "b")
    save_problems(probs[:2], tmp_path / "set.json.gz")
    assert ev.file_id(tmp_path / "a" / "set.json") != ev.file_id(tmp_path / "set.json.gz")


def test_env_takes_families_by_name_or_group():
    import argparse

    assert [e for e, _ in ev.problem_sets("panda", "bin,shelf", None, None)] == ["bin", "shelf"]
    assert [e for e, _ in ev.problem_sets("panda", "everyday", None, None)] == list(ev.TASK_ENVS)
    assert ev.env_arg("tabletop,cage") == "tabletop,cage"
    with pytest.raises(argparse.ArgumentTypeError, match="unknown family"):
        ev.env_arg("tabletop,attic")


def test_recovery_table_uses_the_common_problems_and_counts_the_stages(tmp_path):
    from experiments.studies import recovery_table as rt

    folder = tmp_path / "panda_cage"
    folder.mkdir()

    def rec(i, ok, t, **kw):
        return {"index": i, "success": ok, "time_s": t, "collision_intensity": 0.0, "path_length": 1.0, "d_min": 0.01,
                "free_share": 1.0, "device": "dev", **kw}

    pure = [rec(0, True, 0.2), rec(1, False, 0.2), rec(2, True, 0.2), rec(3, True, 0.2)]
    recover = [rec(0, True, 0.3, source="diffusion"), rec(1, True, 0.5, source="repaired", repair_s=0.2),
               rec(2, True, 0.3, source="diffusion")]  # 3 records: the common prefix is 3
    birrt = [rec(i, i != 2, 1.0) for i in range(4)]
    for m, rs in (("gadget", pure), ("gadget_recover", recover), ("birrt", birrt)):
        (folder / f"{m}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rs))
    table = rt.main([str(tmp_path)])
    e = table["envs"]["cage"]
    assert e["n"] == 3
    assert e["methods"]["gadget"]["sr"] == pytest.approx(2 / 3) and e["methods"]["gadget_recover"]["sr"] == 1.0
    r = e["methods"]["recovery"]
    assert r["shares"] == pytest.approx({"diffusion": 2 / 3, "repaired": 1 / 3, "fallback": 0.0, "none": 0.0})
    assert r["paired_timed"] == 2 and r["t_ratio"] == pytest.approx(1.5)
    assert (tmp_path / "table_recovery_panda.md").read_text().count("| cage (3) |") == 3
    # --birrt-from: Bi-RRT's records of another folder (one run beside several models' folders); read instead of the folder's
    other = tmp_path / "cpu" / "panda_cage"
    other.mkdir(parents=True)
    (other / "birrt.jsonl").write_text("".join(json.dumps(rec(i, False, 1.0)) + "\n" for i in range(4)))
    (folder / "birrt.jsonl").unlink()
    elsewhere = rt.main([str(tmp_path), "--birrt-from", str(tmp_path / "cpu")])
    assert elsewhere["envs"]["cage"]["methods"]["birrt"]["sr"] == 0.0 and elsewhere["envs"]["cage"]["n"] == 3
    assert elsewhere["envs"]["cage"]["birrt_from"] == str(other)
    # several folders: the first that holds the family's records
    (tmp_path / "none").mkdir()
    both = rt.main([str(tmp_path), "--birrt-from", f"{tmp_path / 'none'},{tmp_path / 'cpu'}"])
    assert both["envs"]["cage"]["birrt_from"] == str(other)
    with pytest.raises(SystemExit, match="not a folder"):
        rt.main([str(tmp_path), "--birrt-from", str(tmp_path / "missing")])


@pytest.mark.slow  # ~12 s on 2 cores, a non-default encoder width
def test_n_max_widens_the_encoder_and_cbf_without_new_parameters(arm2, tmp_path, tiny_gadget):
    """--n-max: the same trained weights see N voxel slots (the PointNet's parameters do not depend on N);
    the records carry the new N in their configuration, so they never mix with the trained N's."""
    prob = Problem(robot=arm2.name, scene=parse_scene({"obstacles": []}), q_start=(-1.0, 0.3), q_goal=(1.5, -0.7))
    s = dataclasses.replace(ev.EvalSettings(), samples=2, steps=2, checkpoint=tiny_gadget)
    base = ev.run_method("gadget", arm2, [prob], tmp_path / "a", s, set_id="t", progress=False)
    wide = ev.run_method("gadget", arm2, [prob], tmp_path / "b", dataclasses.replace(s, n_max=128), set_id="t",
                         progress=False)
    assert base["model"]["encoder"]["num_points"] == 64 and wide["model"]["encoder"]["num_points"] == 128
    assert ev.config_id(base) != ev.config_id(wide)
    assert ev.read_records(tmp_path / "b" / "gadget.jsonl")[0]["num_paths"] == 2
    with pytest.raises(ConfigurationError, match="n_max"):
        ev.run_method("gadget", arm2, [prob], tmp_path / "c", dataclasses.replace(s, n_max=0), set_id="t",
                      progress=False)


@pytest.mark.parametrize("method", ["gadget", "gadget_recover", "birrt"])
def test_a_stopped_run_resumes_to_the_uninterrupted_records(arm2, tmp_path, tiny_gadget, method):
    """Stopped after one problem and run again, each method ends with one record per problem, a path for each
    success, and (for the deterministic fields of pure GADGET: same key, same samples) the uninterrupted run's."""
    from experiments.evaluation.records import paths_file, read_paths

    ball = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1], "radius": 0.08}]})
    probs = [Problem(robot=arm2.name, scene=ball, q_start=(-1.0, 0.0), q_goal=(-0.2, -1.0), name="a"),
             Problem(robot=arm2.name, scene=ball, q_start=(-1.5, -1.0), q_goal=(-0.5, 1.0), name="b"),
             Problem(robot=arm2.name, scene=parse_scene({"obstacles": []}), q_start=(-1.0, 0.3), q_goal=(1.5, -0.7))]
    s = dataclasses.replace(ev.EvalSettings(), samples=4, steps=4, checkpoint=tiny_gadget, recover_budget=30.0,
                            birrt_time=2.0)
    ev.run_method(method, arm2, probs, tmp_path / "cut", s, set_id="t", progress=False, stop_after=1)
    assert [r["index"] for r in ev.read_records(tmp_path / "cut" / f"{method}.jsonl")] == [0]
    ev.run_method(method, arm2, probs, tmp_path / "cut", s, set_id="t", progress=False)
    ev.run_method(method, arm2, probs, tmp_path / "full", s, set_id="t", progress=False)
    cut, full = (ev.read_records(tmp_path / d / f"{method}.jsonl") for d in ("cut", "full"))
    assert [r["index"] for r in cut] == [0, 1, 2]
    side = read_paths(paths_file(tmp_path / "cut" / f"{method}.jsonl"))
    assert sorted(side) == [r["index"] for r in cut if r["success"]]
    if method == "gadget":
        keys = ("success", "collision_intensity", "free_share", "path_length", "d_min")
        assert [[r[k] for k in keys] for r in cut] == [[r[k] for k in keys] for r in full]
    else:
        assert all(r["success"] for r in cut) and all(r["success"] for r in full)
