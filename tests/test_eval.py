"""experiments.eval: per-problem JSONL records, resume after a kill, aggregation, tables, baselines."""

from __future__ import annotations

import dataclasses
import gzip
import json
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import eval as ev
from gadget_jax.errors import CheckpointError, ConfigurationError, GadgetError
from gadget_jax.model.config import ModelConfig
from gadget_jax.model.network import GadgetNet, example_inputs, init_params
from gadget_jax.scene.files import Problem, parse_scene

S = ev.EvalSettings()
TIMING = ("time", "time_s", "time_all", "compile_s", "sample_s", "check_s", "voxelize_s", "solve_s", "simplify_s")


def _problems(arm2) -> list[Problem]:
    """Six arm2 queries: free and blocked straight lines, one in an empty scene."""
    ball = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1], "radius": 0.08}]})
    empty = parse_scene({"obstacles": []})
    pairs = [((-1.0, 0.0), (-0.2, -1.0)), ((-1.0, 0.5), (1.4, 0.5)), ((-1.5, -1.0), (-0.5, 1.0)),
             ((1.5, 1.0), (-1.2, 0.9)), ((-2.0, 0.0), (-1.0, -2.0))]
    out = [Problem(robot=arm2.name, scene=ball, q_start=a, q_goal=b, name=f"p{i}") for i, (a, b) in enumerate(pairs)]
    return out + [Problem(robot=arm2.name, scene=empty, q_start=(-1.0, 0.3), q_goal=(1.5, -0.7), name="empty")]


def _agg(out_dir: pathlib.Path, method: str, n: int) -> dict:
    a = ev.summarize_method(ev.load_method_records(out_dir, method, n))
    return {k: v for k, v in a.items() if k not in TIMING}


def test_linear_records_and_resume_after_kill(arm2, tmp_path):
    probs = _problems(arm2)
    full, cut = tmp_path / "full", tmp_path / "cut"
    ev.run_method("linear", arm2, probs, full, S, set_id="t", progress=False)
    recs = ev.read_records(full / "linear.jsonl")
    assert [r["index"] for r in recs] == list(range(len(probs)))
    assert [r["success"] for r in recs] == [True, False, True, False, True, True]
    assert recs[1]["collision_intensity"] > 0 and recs[0]["collision_intensity"] == 0
    assert recs[5]["d_min"] is None and recs[5]["d_min_inf"]  # empty scene: +inf stored as null
    # a kill in the middle of writing record 3: records 0-2 complete, record 3 torn
    data = (full / "linear.jsonl").read_bytes()
    lines = data.split(b"\n")
    cut.mkdir()
    (cut / "linear.jsonl").write_bytes(b"\n".join(lines[:3]) + b"\n" + lines[3][: len(lines[3]) // 2])
    assert len(ev.read_records(cut / "linear.jsonl")) == 3
    ev.run_method("linear", arm2, probs, cut, S, set_id="t", progress=False)
    resumed = ev.read_records(cut / "linear.jsonl")
    assert [r["index"] for r in resumed] == list(range(len(probs)))
    assert resumed[:3] == recs[:3]  # kept, not recomputed
    assert _agg(cut, "linear", len(probs)) == _agg(full, "linear", len(probs))
    # a rerun with everything done appends nothing
    ev.run_method("linear", arm2, probs, cut, S, set_id="t", progress=False)
    assert len(ev.read_records(cut / "linear.jsonl")) == len(probs)


def test_stop_and_resume_equals_uninterrupted(arm2, tmp_path):
    probs = _problems(arm2)
    ev.run_method("linear", arm2, probs, tmp_path / "a", S, set_id="t", progress=False)
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False, stop_after=2)
    assert len(ev.read_records(tmp_path / "b" / "linear.jsonl")) == 2
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False)
    assert _agg(tmp_path / "b", "linear", len(probs)) == _agg(tmp_path / "a", "linear", len(probs))


def test_only_runs_the_named_problems_with_their_own_records(arm2, tmp_path, capsys):
    """`only` (--only) runs just those indices, and each record equals the full run's record of that index;
    an index outside the set is a ConfigurationError that names the allowed range."""
    probs = _problems(arm2)
    ev.run_method("linear", arm2, probs, tmp_path / "a", S, set_id="t", progress=False)
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False, only=[4, 1, 4])
    full = {r["index"]: r for r in ev.read_records(tmp_path / "a" / "linear.jsonl")}
    part = ev.read_records(tmp_path / "b" / "linear.jsonl")
    assert [r["index"] for r in part] == [1, 4]
    for r in part:
        assert {k: v for k, v in r.items() if k not in TIMING} == {k: v for k, v in full[r["index"]].items()
                                                                   if k not in TIMING}
    with pytest.raises(ConfigurationError, match=r"0\.\.5"):
        ev.run_method("linear", arm2, probs, tmp_path / "c", S, set_id="t", progress=False, only=[6])
    with pytest.raises(SystemExit, match="^2$"):  # argparse's usage error
        ev.main(["--only", "3,x", "--method", "linear"])
    assert "expected comma-separated problem indices" in capsys.readouterr().err


def test_success_paths_sidecar_resumes_with_the_records(arm2, tmp_path):
    """<method>.paths.npz holds the returned path of every success, keyed by problem index; a stopped run
    resumed gives the same sidecar as an uninterrupted one; --fresh removes it, restart_stale moves it aside."""
    from experiments.evaluation.records import paths_file, read_paths

    probs = _problems(arm2)
    ev.run_method("linear", arm2, probs, tmp_path / "a", S, set_id="t", progress=False)
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False, stop_after=2)
    assert sorted(read_paths(paths_file(tmp_path / "b" / "linear.jsonl"))) == [0]
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False)
    a, b = (read_paths(paths_file(tmp_path / d / "linear.jsonl")) for d in ("a", "b"))
    recs = ev.read_records(tmp_path / "a" / "linear.jsonl")
    assert sorted(a) == sorted(b) == [r["index"] for r in recs if r["success"]]
    for i, q in a.items():
        np.testing.assert_array_equal(q, b[i])
        assert q.dtype == np.float32 and q.shape == (ev.PLANNER_WAYPOINTS, 2)
        np.testing.assert_allclose(q[[0, -1]], [probs[i].q_start, probs[i].q_goal], atol=1e-6)
    assert all("_path" not in r for r in recs)
    # a sidecar entry whose record never reached the JSONL file (a kill between the two) is dropped on resume
    from experiments.evaluation.records import write_paths

    write_paths(paths_file(tmp_path / "b" / "linear.jsonl"), {**b, 4: np.zeros((3, 2))})
    lines = (tmp_path / "b" / "linear.jsonl").read_text().splitlines()
    (tmp_path / "b" / "linear.jsonl").write_text("\n".join(lines[:4]) + "\n")
    ev.run_method("linear", arm2, probs, tmp_path / "b", S, set_id="t", progress=False)
    np.testing.assert_array_equal(read_paths(paths_file(tmp_path / "b" / "linear.jsonl"))[4], a[4])
    ev.run_method("linear", arm2, probs, tmp_path / "a", S, set_id="other", progress=False, restart_stale=True)
    assert len(list((tmp_path / "a").glob("linear.*.stale.paths.npz"))) == 1
    ev.run_method("linear", arm2, probs[:1], tmp_path / "a", S, set_id="t2", progress=False, fresh=True)
    assert sorted(read_paths(paths_file(tmp_path / "a" / "linear.jsonl"))) == [0]


def test_packed_records_are_read_resumed_and_never_lost(arm2, tmp_path):
    """`experiments.evaluation.pack_records`: a packed record set reads the same, --aggregate-only summarises it without
    touching it, a run unpacks it and appends (the earlier records kept byte for byte), and packing over a
    packed file that holds more problems is refused."""
    from experiments import audit
    from experiments.evaluation import pack_records

    probs = _problems(arm2)
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="t", progress=False, stop_after=3)
    plain = tmp_path / "linear.jsonl"
    before, agg = plain.read_bytes(), _agg(tmp_path, "linear", 3)
    assert pack_records.main([str(tmp_path)]) == 0
    packed = tmp_path / "linear.jsonl.gz"
    assert not plain.exists() and gzip.decompress(packed.read_bytes()) == before
    assert _agg(tmp_path, "linear", 3) == agg
    assert audit._method_files(tmp_path) == [packed]
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="t", progress=False, stop_after=0)
    assert not plain.exists() and gzip.decompress(packed.read_bytes()) == before
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="t", progress=False)
    assert not packed.exists() and plain.read_bytes().startswith(before)
    assert [r["index"] for r in ev.read_records(plain)] == list(range(len(probs)))
    ev.pack_records(plain)
    (tmp_path / "linear.jsonl").write_bytes(before)  # a copy holding fewer problems than the packed set
    with pytest.raises(GadgetError, match="would lose them"):
        ev.pack_records(plain)
    assert pack_records.main(["--unpack", str(tmp_path)]) == 0 and packed.exists()  # both kept: nothing merged


def test_other_config_is_refused_and_fresh_restarts(arm2, tmp_path):
    probs = _problems(arm2)[:2]
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="t", progress=False)
    with pytest.raises(GadgetError, match="another configuration"):
        ev.run_method("linear", arm2, probs, tmp_path, S, set_id="other problems", progress=False)
    # --aggregate-only (stop_after=0) summarises them as they are and names their id
    before = (tmp_path / "linear.jsonl").read_bytes()
    agg = ev.run_method("linear", arm2, probs, tmp_path, S, set_id="other problems", progress=False, stop_after=0)
    assert agg["records_config_ids"] == [ev.read_records(tmp_path / "linear.jsonl")[0]["config_id"]]
    assert (tmp_path / "linear.jsonl").read_bytes() == before
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="other problems", progress=False, fresh=True)
    assert len(ev.read_records(tmp_path / "linear.jsonl")) == 2
    # restart_stale: the other configuration's records move aside intact and the run starts over; a
    # second run of the same configuration then resumes (nothing moved, nothing appended)
    st = tmp_path / "stale"
    st.mkdir()
    (st / "linear.jsonl").write_bytes(before := (tmp_path / "linear.jsonl").read_bytes())
    old_id = ev.read_records(st / "linear.jsonl")[0]["config_id"]
    ev.run_method("linear", arm2, probs, st, S, set_id="third problems", progress=False, restart_stale=True)
    aside = st / f"linear.{old_id}.stale.jsonl.gz"
    assert gzip.decompress(aside.read_bytes()) == before
    assert ev.read_records(aside) == [json.loads(line) for line in before.splitlines()]
    with pytest.raises(GadgetError, match="read-only archive"):
        ev.read_records(aside, repair=True)
    new = ev.read_records(st / "linear.jsonl")
    assert len(new) == 2 and all(r["config_id"] != old_id for r in new)
    ev.run_method("linear", arm2, probs, st, S, set_id="third problems", progress=False, restart_stale=True)
    assert ev.read_records(st / "linear.jsonl") == new and len(list(st.glob("*.stale.jsonl.gz"))) == 1
    # records timed on another machine are not resumed (but can be summarised)
    f = tmp_path / "linear.jsonl"
    f.write_text(f.read_text().replace(ev.device_tag("linear"), "another machine"))
    more = probs + _problems(arm2)[2:3]
    with pytest.raises(GadgetError, match="timed on"):
        ev.run_method("linear", arm2, more, tmp_path, S, set_id="other problems", progress=False)
    ev.run_method("linear", arm2, more, tmp_path, S, set_id="other problems", progress=False, stop_after=0)
    # restart_device: finished records of another machine stay (nothing runs); unfinished ones move aside intact
    # and the set starts over on this machine, so a record file holds one device's records
    two = f.read_bytes()
    ev.run_method("linear", arm2, probs, tmp_path, S, set_id="other problems", progress=False, restart_device=True)
    assert f.read_bytes() == two and not list(tmp_path.glob("linear.*.stale.jsonl.gz"))
    ev.run_method("linear", arm2, more, tmp_path, S, set_id="other problems", progress=False, restart_device=True)
    aside = tmp_path / "linear.another_machine.stale.jsonl.gz"
    assert gzip.decompress(aside.read_bytes()) == two
    recs = ev.read_records(f)
    assert [r["index"] for r in recs] == [0, 1, 2] and {r["device"] for r in recs} == {ev.device_tag("linear")}


def test_config_id_ignores_where_the_checkpoint_lies_but_not_what_it_is():
    """Records resume in another clone: the absolute checkpoint folder is not part of the id; the
    checkpoint as given, its step and every setting are."""
    c = {"method": "gadget", "checkpoint": "checkpoints/gadget_panda", "checkpoint_step": 23000,
         "checkpoint_dir": "/work/main/checkpoints/gadget_panda/checkpoints", "sampler": {"num_steps": 100}}
    moved = {**c, "checkpoint_dir": "/home/user/gadget_jax/checkpoints/gadget_panda/checkpoints"}
    assert ev.config_id(c) == ev.config_id(moved)
    assert ev.legacy_config_id(c) != ev.legacy_config_id(moved)  # the ids before fa9d964 did not
    assert ev.config_id({**c, "checkpoint_step": 22000}) != ev.config_id(c)
    assert ev.config_id({**c, "sampler": {"num_steps": 10}}) != ev.config_id(c)


def test_read_records_torn_unterminated_and_corrupt(tmp_path):
    f = tmp_path / "r.jsonl"
    ev.append_record(f, {"index": 0, "x": float("inf")})
    ev.append_record(f, {"index": 1})
    assert ev.read_records(f) == [{"index": 0, "x": None}, {"index": 1}]
    with f.open("a") as fh:
        fh.write('{"index": 2')  # torn
    assert len(ev.read_records(f, repair=True)) == 2
    assert f.read_text().endswith("}\n")
    with f.open("a") as fh:
        fh.write('{"index": 2}')  # complete but unterminated
    assert len(ev.read_records(f, repair=True)) == 3
    ev.append_record(f, {"index": 3})
    assert [r["index"] for r in ev.read_records(f)] == [0, 1, 2, 3]
    f.write_text('{"index": 0}\nnot json\n{"index": 2}\n')
    with pytest.raises(GadgetError, match="corrupt"):
        ev.read_records(f)


def test_birrt_on_arm2(arm2, tmp_path):
    probs = _problems(arm2)[:2]
    ev.run_method("birrt", arm2, probs, tmp_path, dataclasses.replace(S, birrt_time=2.0), set_id="t", progress=False)
    recs = ev.read_records(tmp_path / "birrt.jsonl")
    assert all(r["success"] for r in recs)
    for r, p in zip(recs, probs):
        assert r["collision_intensity"] == 0.0 and r["num_waypoints"] >= ev.PLANNER_WAYPOINTS
        assert r["path_length"] >= np.linalg.norm(np.subtract(p.q_goal, p.q_start)) - 1e-9
        assert r["d_min"] >= 0 and r["time_s"] == r["solve_s"] > 0


def test_summary_table_and_chart(arm2, tmp_path):
    probs = _problems(arm2)
    env_dir = tmp_path / "arm2_toy"
    cfg = ev.run_method("linear", arm2, probs, env_dir, S, set_id="t", progress=False)
    entry = {"aggregate": ev.summarize_method(ev.load_method_records(env_dir, "linear", len(probs))), "config": cfg}
    summary = ev.update_summary(tmp_path, "arm2", {"toy": {"linear": entry}}, {"devices": ev.devices_record()})
    assert (tmp_path / "bars_arm2.png").stat().st_size > 0
    table = (tmp_path / "table_arm2.md").read_text()
    assert "| straight line | " in table and "toy SR [%]" in table
    sr = summary["envs"]["toy"]["methods"]["linear"]["aggregate"]["sr"]
    assert sr == pytest.approx(4 / 6) and f"{100 * sr:.1f}" in table
    saved = json.loads((tmp_path / "summary_arm2.json").read_text())  # strict JSON (no NaN / Infinity)
    assert saved["envs"]["toy"]["methods"]["linear"]["aggregate"]["n"] == len(probs)
    # a later run of another environment merges into the same summary
    ev.update_summary(tmp_path, "arm2", {"toy2": {"linear": entry}}, {}, plot=False)
    assert set(json.loads((tmp_path / "summary_arm2.json").read_text())["envs"]) == {"toy", "toy2"}


def test_robot_table_collects_the_spheres_results_of_each_robot(arm2, tmp_path):
    probs = _problems(arm2)
    env_dir = tmp_path / "arm2_toy"
    ev.run_method("linear", arm2, probs, env_dir, S, set_id="t", progress=False)
    agg = ev.summarize_method(ev.load_method_records(env_dir, "linear", len(probs)))
    for robot, n in (("panda", len(probs)), ("ur5", 3)):
        a = agg if n == len(probs) else ev.summarize_method(ev.load_method_records(env_dir, "linear", n))
        ev.update_summary(tmp_path, robot, {"spheres": {"linear": {"aggregate": a}}}, {}, plot=False)
        assert (tmp_path / "table_robots.md").exists() == (robot == "ur5")  # needs two robots
    rows = [r for r in (tmp_path / "table_robots.md").read_text().splitlines() if r.startswith("| panda") or
            r.startswith("| ur5")]
    assert [r.split(" | ")[:3] for r in rows] == [["| panda", "straight line", str(len(probs))],
                                                  ["| ur5", "straight line", "3"]]
    assert f"{100 * agg['sr']:.1f}" in rows[0]
    assert "GADGET (paper, zero-shot) | - | - | - | 89.7 |" in (tmp_path / "table_ur5.md").read_text()


def test_mpd_without_checkpoint_fails_clearly(arm2, tmp_path):
    s = dataclasses.replace(S, mpd_checkpoint=str(tmp_path / "missing"))
    with pytest.raises(CheckpointError, match="--no-scene"):
        ev.run_method("mpd", arm2, _problems(arm2)[:1], tmp_path, s, set_id="t", progress=False)


def test_scene_free_model_ignores_the_scene():
    cfg = dataclasses.replace(ModelConfig.tiny(), scene_conditioning=False)
    params = init_params(cfg, jax.random.key(0))
    assert "encoder" not in params
    x, t, qs, qg, pts, mask, drop = example_inputs(cfg, (2,))
    x = jax.random.normal(jax.random.key(1), x.shape)
    net = GadgetNet(cfg)
    apply = jax.jit(lambda p, m: net.apply({"params": params}, x, t, qs, qg, p, m, drop))
    other = jax.random.normal(jax.random.key(2), pts.shape)
    np.testing.assert_array_equal(apply(pts, mask), apply(other, jnp.zeros_like(mask)))


def test_problem_sets_and_cli_errors(tmp_path, capsys):
    assert ev.problem_sets("panda", "all", None, None) == [(e, ev.testset_file("panda", e)) for e in ev.ENVS]
    assert ev.problem_sets("ur5", "all", None, None) == [("spheres", ev.testset_file("ur5", "spheres"))]
    assert ev.testset_file("ur5", "spheres").name in ("ur5_spheres.json", "ur5_spheres.json.gz")
    with pytest.raises(GadgetError, match="only the spheres test set exists"):
        ev.problem_sets("ur5", "shelf", None, None)
    f = tmp_path / "mine.json"
    f.write_text("[]")
    assert ev.problem_sets("panda", "all", f, None) == [("mine", f)]
    with pytest.raises(SystemExit, match="^2$"):
        ev.main(["--method", "nope"])
    assert "unknown method(s) ['nope']" in capsys.readouterr().err


@pytest.fixture(scope="module")
def tiny_checkpoints(tmp_path_factory):
    """Random-weight tiny checkpoints: a scene-conditioned one (GADGET) and a scene-free one (MPD)."""
    from gadget_jax.model import checkpoint as ckpt
    from gadget_jax.model.config import TrainConfig
    from gadget_jax.model.train import init_train_state

    root = tmp_path_factory.mktemp("ckpt")
    tcfg = TrainConfig(batch_size=16, num_steps=10, save_every=10, warmup_steps=2)
    out = {}
    for name, cfg in (("gadget", ModelConfig.tiny()), ("mpd", dataclasses.replace(ModelConfig.tiny(), scene_conditioning=False))):
        mngr = ckpt.make_manager(root / name / ckpt.CHECKPOINT_SUBDIR)
        ckpt.save(mngr, init_train_state(cfg, tcfg), cfg, tcfg)
        mngr.wait_until_finished()
        mngr.close()
        out[name] = str(root / name)
    return out


@pytest.mark.slow
def test_diffusion_methods_plumbing(arm2, tmp_path, tiny_checkpoints):
    # random weights: only the record plumbing is checked (shapes, determinism, compile excluded)
    probs = _problems(arm2)[:2]
    s = dataclasses.replace(S, samples=4, steps=4, checkpoint=tiny_checkpoints["gadget"],
                            mpd_checkpoint=tiny_checkpoints["mpd"])
    for m in ("gadget", "gadget_nocbf", "mpd"):
        cfg = ev.run_method(m, arm2, probs, tmp_path / "a", s, set_id="t", progress=False)
        recs = ev.read_records(tmp_path / "a" / f"{m}.jsonl")
        assert [r["num_paths"] for r in recs] == [4, 4] and recs[0]["num_waypoints"] == 16
        assert all(0.0 <= r["collision_intensity"] <= 1.0 and r["time_s"] > 0 for r in recs)
        assert recs[0]["compile_s"] is not None and not recs[1]["compiled_in_timed_run"]
        assert cfg["sampler"]["num_samples"] == 4 and cfg["checkpoint_step"] == 0
    ev.run_method("gadget", arm2, probs, tmp_path / "b", s, set_id="t", progress=False)
    a, b = (ev.read_records(tmp_path / d / "gadget.jsonl") for d in ("a", "b"))
    keys = ("success", "collision_intensity", "free_share", "path_length", "d_min")
    assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]  # same key, same samples
    from experiments.evaluation.records import paths_file, read_paths

    side = read_paths(paths_file(tmp_path / "a" / "gadget.jsonl"))
    assert sorted(side) == [r["index"] for r in a if r["success"]]
    for i, q in side.items():
        assert q.shape == (16, 2)
        np.testing.assert_allclose(q[[0, -1]], [probs[i].q_start, probs[i].q_goal], atol=1e-6)
    with pytest.raises(CheckpointError, match="scene conditioning"):
        ev.run_method("mpd", arm2, probs, tmp_path / "c", dataclasses.replace(s, mpd_checkpoint=s.checkpoint),
                      set_id="t", progress=False)



@pytest.mark.slow  # slow: ~30 s of compiling; --query-batch is the device runs' throughput path (the single-query path stays)
def test_query_batch_records_match_single_queries_and_time_only_the_first(arm2, tmp_path, tiny_checkpoints):
    """--query-batch: the same verdicts as one query at a time; only problems < timed_first are timed,
    and the aggregate's T comes from them alone."""
    probs = _problems(arm2)[-4:]  # the last one in an empty scene
    s = dataclasses.replace(S, samples=4, steps=4, checkpoint=tiny_checkpoints["gadget"])
    ev.run_method("gadget", arm2, probs, tmp_path / "one", s, set_id="t", progress=False)
    ev.run_method("gadget", arm2, probs, tmp_path / "bat", s, set_id="t", progress=False, query_batch=2, timed_first=1)
    one, bat = (ev.read_records(tmp_path / d / "gadget.jsonl") for d in ("one", "bat"))
    assert [r["index"] for r in bat] == list(range(4))
    keys = ("success", "free_share", "num_paths")
    assert [[r[k] for k in keys] for r in one] == [[r[k] for k in keys] for r in bat]
    for a, b in zip(one, bat):
        assert b["collision_intensity"] == pytest.approx(a["collision_intensity"], abs=1 / 64)
    assert all(r.get("timed", True) and r["time_s"] > 0 for r in bat[:1])
    assert all(r["timed"] is False and r["time_s"] is None and r["query_batch"] == 2 and r["batch_sample_s"] > 0
               for r in bat[1:])
    agg = ev.summarize_method(bat)
    assert agg["n"] == 4 and agg["n_timed"] == 1 and agg["time_all"]["n"] == 1 and agg["sample_s"]["n"] == 1
    with pytest.raises(ConfigurationError, match="query_batch"):
        ev.run_method("gadget", arm2, probs, tmp_path / "x", s, set_id="t", progress=False, query_batch=0)

def test_settings_file_overrides_and_rejects_unknown_fields(tmp_path):
    f = tmp_path / "best.json"
    f.write_text(json.dumps({"tag": "x", "settings": {"steps": 25, "cbf_last_steps": 5, "lambda_cbf": 2e9}}))
    s = ev.apply_settings_file(ev.EvalSettings(samples=7), f)
    assert (s.steps, s.cbf_last_steps, s.lambda_cbf, s.samples) == (25, 5, 2e9, 7)
    f.write_text(json.dumps({"steps": 25, "lambda_typo": 1.0}))
    with pytest.raises(ConfigurationError, match="lambda_typo"):
        ev.apply_settings_file(S, f)
    f.write_text("[1, 2]")
    with pytest.raises(ConfigurationError, match="JSON object"):
        ev.apply_settings_file(S, f)
    with pytest.raises(ConfigurationError, match="cannot read"):
        ev.apply_settings_file(S, tmp_path / "missing.json")


def test_sweep_pick_best_ranks_by_sr_then_ci_then_time():
    from experiments.studies.sweep_guidance import pick_best

    def row(tag, method, env, sr, ci, t):
        return {"tag": tag, "method": method, "env": env, "sr": sr, "ci": ci, "time_mean": t, "n": 20,
                "settings": {"steps": 100, "checkpoint": "ck", "mpd_checkpoint": "m", "cbf_last_steps": len(tag)}}

    rows = [row("nocbf", "gadget_nocbf", "bin", 1.0, 0.0, 0.1), row("nocbf", "gadget_nocbf", "shelf", 1.0, 0.0, 0.1),
            row("a", "gadget", "bin", 0.8, 0.05, 0.5), row("a", "gadget", "shelf", 0.6, 0.05, 0.5),
            row("bb", "gadget", "bin", 0.7, 0.01, 0.2), row("bb", "gadget", "shelf", 0.7, 0.01, 0.2),
            row("ccc", "gadget", "bin", 0.7, 0.01, 0.1), row("ccc", "gadget", "shelf", 0.7, 0.01, 0.1)]
    best = pick_best(rows)
    assert best["tag"] == "ccc"  # a ties on mean SR (0.7) but has the higher CI; bb ties on CI but is slower
    assert "checkpoint" not in best["settings"] and best["settings"]["cbf_last_steps"] == 3
    assert best["per_env"]["shelf"]["sr"] == 0.7
    assert pick_best([r for r in rows if r["method"] == "gadget_nocbf"]) is None


def test_sweep_table_marks_the_best_and_averages_sr():
    from experiments.studies.sweep_guidance import sweep_table

    rows = [{"tag": t, "method": "gadget", "env": e, "sr": sr, "ci": 0.01, "time_mean": 0.2, "n": 20}
            for t, e, sr in (("a", "bin", 1.0), ("a", "shelf", 0.5), ("b", "bin", 0.5), ("b", "shelf", 0.5))]
    text = sweep_table({"rows": rows, "best": {"tag": "a"}, "devices": {"jax_backend": "cpu"}})
    lines = text.splitlines()
    assert lines[0].startswith("| setting | method | bin SR") and "shelf SR" in lines[0]
    assert lines[2].startswith("| **a** |") and lines[2].endswith("| 75.0 |")
    assert lines[3].startswith("| b |") and lines[3].endswith("| 50.0 |")
    assert "n = [20]" in text


def test_guide_record_keeps_old_ids_while_the_self_term_is_off():
    from gadget_jax.sampling.cbf import GuideParams

    off = ev.guide_record(GuideParams.create(lambda_cfg=0.0))
    assert set(off) == {"lambda_cfg", "lambda_cbf", "eps", "alpha_cbf", "max_step"}  # the keys before ca13cbf
    on = ev.guide_record(GuideParams.create(lambda_cfg=0.0, lambda_self=1.0))
    assert on["lambda_self"] == 1.0 and on["eps_self"] > 0.0
    # GADGET takes the self term from the settings; w/o CBF and MPD never carry it
    s = dataclasses.replace(S, lambda_self=2.0, eps_self=0.01)
    g = ev.gadget_guide(s)
    assert float(g.lambda_self) == 2.0 and float(g.eps_self) == pytest.approx(0.01)
    assert float(ev.gadget_guide(s, cbf=False).lambda_self) == 0.0
    assert float(ev.mpd_guide(s).lambda_self) == 0.0


def test_guide_record_keeps_old_ids_while_the_end_relaxation_is_off():
    from gadget_jax.sampling.cbf import GuideParams

    assert "end_taper" not in ev.guide_record(GuideParams.create(lambda_cfg=0.0))
    assert ev.guide_record(GuideParams.create(lambda_cfg=0.0, end_taper=3.0))["end_taper"] == 3.0
    s = dataclasses.replace(S, end_taper=4.0)
    assert float(ev.gadget_guide(s).end_taper) == 4.0
    assert float(ev.gadget_guide(s, cbf=False).end_taper) == 0.0  # w/o CBF and MPD never carry it
    assert float(ev.mpd_guide(s).end_taper) == 0.0


def test_default_preset_still_resumes_the_committed_records(robots):
    """The committed Table 1 records (results/table1/cpu_n50, commit af32f54) were made with the default preset:
    guidance fields added since (self term, end relaxation) must leave its config_id as it was."""
    root = pathlib.Path(__file__).resolve().parents[1]
    rec = ev.read_records(ev.record_file(root / "results/table1/cpu_n50/panda_shelf", "gadget"))[0]
    s = ev.apply_settings_file(S, root / "experiments/presets/default.json")
    _, config = ev.diffusion_method("gadget", robots["panda"], s)
    stored = json.loads((root / "results/table1/cpu_n50/summary_panda.json").read_text())
    set_id = stored["envs"]["shelf"]["methods"]["gadget"]["config"]["problem_set"]
    assert ev.config_id({"method": "gadget", "robot": "panda", "problem_set": set_id, **config}) == rec["config_id"]


def test_sweep_and_valsets_name_the_missing_or_unknown_robot_set(tmp_path, capsys):
    from experiments.data import make_valsets
    from experiments.studies import sweep_guidance

    with pytest.raises(ConfigurationError, match="make_valsets --robots ur5"):
        sweep_guidance.main(["--robot", "ur5", "--valsets", str(tmp_path), "--envs", "spheres", "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match="^2$"):
        make_valsets.main(["--robots", "kuka", "--out", str(tmp_path)])
    assert "unknown robot kuka" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="^2$"):
        make_valsets.main(["--families", "attic", "--out", str(tmp_path)])
    assert "unknown family attic" in capsys.readouterr().err


@pytest.mark.parametrize("name", sorted(p.name for p in (pathlib.Path(__file__).resolve().parents[1]
                                                         / "experiments/presets").glob("*.json")))
def test_every_preset_is_a_valid_settings_file(name):
    """Each committed preset loads into EvalSettings and gives GADGET guidance that passes the range checks."""
    path = pathlib.Path(__file__).resolve().parents[1] / "experiments/presets" / name
    s = ev.apply_settings_file(S, path)
    assert json.loads(path.read_text()).get("note"), f"{name}: a preset says what it is for"
    g = ev.gadget_guide(s)
    assert float(g.lambda_cbf) > 0.0  # GADGET with the CBF on


@pytest.mark.slow  # a study harness (~18 s on 2 cores)
def test_ablate_cbf_cells_hold_their_own_eps_alpha_and_resume(arm2, tmp_path, tiny_checkpoints):
    """experiments.studies.ablate_cbf: every cell runs the same problems with its own (eps, alpha_cbf) in the records'
    configuration, a rerun with other rounds resumes without new records, and a bad --query-batch exits 2."""
    from experiments.studies import ablate_cbf as ab

    probs = _problems(arm2)[-2:]
    s = dataclasses.replace(S, samples=2, steps=2, checkpoint=tiny_checkpoints["gadget"])
    ab.run_grid(arm2, probs, "t", s, (0.01, 0.02), (0.5,), tmp_path, n=2, round_size=1, progress=False)
    cells = [tmp_path / "cells" / ab.cell_name(e, 0.5) for e in (0.01, 0.02)]
    recs = [ev.read_records(c / "gadget.jsonl") for c in cells]
    assert [[r["index"] for r in rs] for rs in recs] == [[0, 1], [0, 1]]
    assert recs[0][0]["config_id"] != recs[1][0]["config_id"]
    before = [(c / "gadget.jsonl").read_bytes() for c in cells]
    ab.run_grid(arm2, probs, "t", s, (0.01, 0.02), (0.5,), tmp_path, n=2, round_size=2, progress=False)
    assert [(c / "gadget.jsonl").read_bytes() for c in cells] == before
    rows = ab.collect(tmp_path, (0.01, 0.02), (0.5,), 2)
    assert [(r["eps"], r["n"]) for r in rows] == [(0.01, 2), (0.02, 2)]
    with pytest.raises(SystemExit, match="^2$"):
        ab.main(["--query-batch", "0", "--out", str(tmp_path / "x")])


def test_baseline_records_name_the_weights_they_ran():
    """A retrained MPNet / DP3 checkpoint at the same path and step must not resume another network's records:
    the configuration holds a digest of the weights, which one changed value changes."""
    from experiments.evaluation.baselines import params_digest

    a = {"dense": {"kernel": np.arange(6, dtype=np.float32).reshape(2, 3), "bias": np.zeros(3, np.float32)}}
    b = jax.tree.map(np.copy, a)
    assert params_digest(a) == params_digest(b)
    b["dense"]["kernel"][1, 2] += 1e-3
    assert params_digest(a) != params_digest(b)


def test_a_sealed_sidecar_is_read_from_its_commit(tmp_path):
    """A sidecar that left the tree is read from the commit results/SEALED.json names; a sidecar written
    later (a resumed run) adds to it; a seal whose commit the clone lacks is a clear error."""
    import subprocess

    from experiments.evaluation.records import paths_file, read_paths, seal_sidecars, write_paths

    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True, text=True).stdout.strip()

    git("init", "-q")
    git("config", "user.email", "test@example.com")
    git("config", "user.name", "test")
    rec = tmp_path / "results" / "x" / "m.jsonl"
    rec.parent.mkdir(parents=True)
    rec.write_text("")
    side = paths_file(rec)
    paths = {0: np.arange(6, dtype=np.float32).reshape(3, 2), 5: np.ones((2, 2), np.float32)}
    write_paths(side, paths)
    git("add", "-A")
    git("commit", "-qm", "records")
    seal_sidecars(tmp_path, git("rev-parse", "HEAD"), ["results/x/m.paths.npz"])
    side.unlink()
    got = read_paths(side)
    assert sorted(got) == [0, 5]
    np.testing.assert_array_equal(got[0], paths[0])
    write_paths(side, {7: np.zeros((2, 2), np.float32)})
    assert sorted(read_paths(side)) == [0, 5, 7]
    seal_sidecars(tmp_path, "0" * 40, ["results/x/m.paths.npz"])
    with pytest.raises(GadgetError, match="sealed at commit 0000"):
        read_paths(side)


def test_a_baseline_without_its_weights_names_the_restore_command(tmp_path, monkeypatch):
    """The committed MPNet / DP3 weights are held by a commit: a run that needs them says how to restore them."""
    from experiments.evaluation import baselines as bl

    monkeypatch.chdir(tmp_path)
    (tmp_path / "checkpoints" / "mpnet_panda").mkdir(parents=True)
    (tmp_path / "checkpoints" / "mpnet_panda" / "CARD.md").write_text("card")
    with pytest.raises(CheckpointError, match=f"make baseline-checkpoints.*{bl.SEALED_WEIGHTS_COMMIT}"):
        bl._load("mpnet", "checkpoints/mpnet_panda")
