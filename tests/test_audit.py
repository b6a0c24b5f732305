"""experiments.audit: claimed successes re-checked with MuJoCo's collision pipeline on the returned paths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import audit
from experiments import eval as ev
from experiments.evaluation.records import paths_file, read_paths, write_paths
from gadget_jax.errors import ConfigurationError
from gadget_jax.scene.files import Problem, parse_scene, save_problems

S = ev.EvalSettings()


def _problems(arm2) -> list[Problem]:
    """arm2 queries in a scene with one ball: 0 and 2 have a free straight line, 1 is blocked by the ball."""
    ball = parse_scene({"obstacles": [{"type": "sphere", "name": "ball", "position": [0.35, 0.25, 0.1], "radius": 0.08}]})
    pairs = [((-1.0, 0.0), (-0.2, -1.0)), ((-1.0, 0.5), (1.4, 0.5)), ((-1.5, -1.0), (-0.5, 1.0))]
    return [Problem(robot=arm2.name, scene=ball, q_start=a, q_goal=b, name=f"p{i}") for i, (a, b) in enumerate(pairs)]


@pytest.fixture()
def run_dir(arm2, tmp_path):
    """An eval --out folder with the straight-line method's records and sidecar on `_problems`."""
    pfile = tmp_path / "ball.json"
    save_problems(_problems(arm2), pfile)
    out = tmp_path / "out"
    ev.evaluate(arm2.name, [("ball", pfile)], ["linear"], 3, S, out, plot=False, progress=False, robot=arm2)
    return out


def test_densify_keeps_every_vertex_and_steps_at_most_the_resolution():
    path = np.array([[0.0, 0.0], [0.05, -0.013], [0.05, -0.013], [0.3, 0.2]])
    d = audit.densify(path, 0.01)
    assert np.abs(np.diff(d, axis=0)).max() <= 0.01 + 1e-12
    for v in path:
        assert np.min(np.abs(d - v).max(axis=1)) < 1e-12
    assert len(d) == 1 + 5 + 1 + 25  # ceil(0.05 / 0.01) + one step for the repeated vertex + ceil(0.25 / 0.01)


def test_free_successes_pass_and_a_planted_colliding_success_is_flagged(arm2, run_dir):
    env_dir = run_dir / f"{arm2.name}_ball"
    recs = ev.read_records(env_dir / "linear.jsonl")
    assert [r["success"] for r in recs] == [True, False, True]
    paths = read_paths(paths_file(env_dir / "linear.jsonl"))
    assert sorted(paths) == [0, 2]  # successes only
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert [(r["method"], r["claimed"], r["audited"], r["false"], r["unauditable"]) for r in rows] == [("linear", 2, 2, 0, 0)]
    # plant a false claim: problem 1's straight line (through the ball) recorded as a success
    probs = _problems(arm2)
    w = np.linspace(0.0, 1.0, 64)[:, None]
    line = (1 - w) * np.asarray(probs[1].q_start) + w * np.asarray(probs[1].q_goal)
    write_paths(paths_file(env_dir / "linear.jsonl"), {**paths, 1: line})
    text = (env_dir / "linear.jsonl").read_text().splitlines()
    text[1] = json.dumps({**json.loads(text[1]), "success": True})
    (env_dir / "linear.jsonl").write_text("\n".join(text) + "\n")
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert rows[0]["claimed"] == 3 and rows[0]["audited"] == 3 and rows[0]["false"] == 1
    assert [c["index"] for c in rows[0]["claims"]] == [1] and "collision" in rows[0]["claims"][0]["why"]
    assert "False claims: 1." in audit.render(rows)
    # a success path that does not reach its goal is a false claim too
    write_paths(paths_file(env_dir / "linear.jsonl"), {**paths, 1: line[:40]})
    claims = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})[0]["claims"]
    assert "goal" in claims[0]["why"]


def test_a_problem_file_compressed_since_the_run_is_still_found(arm2, run_dir, tmp_path):
    import gzip

    pfile = tmp_path / "ball.json"
    (tmp_path / "ball.json.gz").write_bytes(gzip.compress(pfile.read_bytes(), mtime=0))
    pfile.unlink()  # the summary still names ball.json; load_problems and file_id read ball.json.gz
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert (rows[0]["audited"], rows[0]["unauditable"]) == (2, 0)
    (tmp_path / "ball.json.gz").unlink()
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert rows[0]["unauditable"] == 2 and "missing" in rows[0]["reason"]


def test_records_without_paths_are_unauditable_not_passing(arm2, run_dir):
    paths_file(run_dir / f"{arm2.name}_ball" / "linear.jsonl").unlink()
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert (rows[0]["claimed"], rows[0]["audited"], rows[0]["unauditable"], rows[0]["reason"]) == (2, 0, 2, "no paths")
    assert "2 (no paths)" in audit.render(rows)


def test_cli_exit_status_and_bad_folder(arm2, run_dir, tmp_path, monkeypatch, capsys):
    with pytest.raises(ConfigurationError, match="no summary"):
        audit.main([str(tmp_path / "out" / f"{arm2.name}_ball"), "--quiet"])
    with pytest.raises(ConfigurationError, match="not a folder"):
        audit.audit_folder(tmp_path / "missing")
    with pytest.raises(SystemExit, match="^2$"):
        audit.main([str(run_dir), "--resolution", "0"])
    assert "--resolution must be > 0" in capsys.readouterr().err
    real = audit.audit_folder
    monkeypatch.setattr(audit, "audit_folder", lambda f, r, progress: real(f, r, progress, robots={arm2.name: arm2}))
    assert audit.main([str(run_dir), "--quiet", "--json", str(tmp_path / "a.json")]) == 0
    assert json.loads((tmp_path / "a.json").read_text())[0]["audited"] == 2
    write_paths(paths_file(run_dir / f"{arm2.name}_ball" / "linear.jsonl"), {0: np.zeros((4, 2)), 2: np.zeros((4, 2))})
    assert audit.main([str(run_dir), "--quiet"]) == 1
    assert "False claims: 2." in capsys.readouterr().out


def _mark_success(rec_file, index: int) -> None:
    """Rewrite record `index` of a method's .jsonl as a claimed success."""
    text = rec_file.read_text().splitlines()
    text[index] = json.dumps({**json.loads(text[index]), "success": True})
    rec_file.write_text("\n".join(text) + "\n")


def test_planted_false_claims_each_caught_by_its_own_rule(arm2, run_dir):
    """Three planted successes, each wrong in one way only: free waypoints joined by a segment through the ball
    (only the densified states between them collide), a detour outside the joint limits (free, ends right), and
    a free straight line from beside the start."""
    from gadget_jax.check.reference import reference_check

    def free(prob, path):  # the polyline at <= 0.002 rad steps (not audit.densify: it is under test)
        fine = np.concatenate([np.linspace(a, b, 2 + int(np.abs(b - a).max() / 0.002)) for a, b in zip(path[:-1], path[1:])])
        return not reference_check(arm2, prob.scene, fine, with_distances=False)[0].any()

    env_dir = run_dir / f"{arm2.name}_ball"
    probs = _problems(arm2)
    paths = read_paths(paths_file(env_dir / "linear.jsonl"))
    # (a) problem 1 as two waypoints, start and goal: both free, the segment between them is not
    seg = np.stack([probs[1].q_start, probs[1].q_goal])
    assert not reference_check(arm2, probs[1].scene, seg, with_distances=False)[0].any() and not free(probs[1], seg)
    # (b) problem 0 by way of j2 = -2.85 rad (the limit is -2.8): collision-free, exact ends
    lim = np.asarray(arm2.q_limits)
    out = np.stack([probs[0].q_start, (-0.6, lim[1, 0] - 0.05), probs[0].q_goal])
    assert free(probs[0], out)
    # (c) problem 2's straight line from 0.05 rad beside its start (END_TOL is 1e-4): free, ends at the goal
    w = np.linspace(0.0, 1.0, 64)[:, None]
    off = (1 - w) * (np.asarray(probs[2].q_start) + [0.05, 0.0]) + w * np.asarray(probs[2].q_goal)
    assert free(probs[2], off)
    write_paths(paths_file(env_dir / "linear.jsonl"), {**paths, 0: out, 1: seg, 2: off})
    _mark_success(env_dir / "linear.jsonl", 1)
    rows = audit.audit_folder(run_dir, progress=False, robots={arm2.name: arm2})
    assert (rows[0]["claimed"], rows[0]["audited"], rows[0]["false"]) == (3, 3, 3)
    why = {c["index"]: c["why"] for c in rows[0]["claims"]}
    assert "waypoint 1 outside the joint limits" in why[0]
    assert "states in collision" in why[1]
    assert "does not end at the start" in why[2]
    assert "False claims: 3." in audit.render(rows)


def test_an_allowed_contact_passes_and_the_same_path_without_it_is_a_false_claim(arm2):
    """Problem 1's two-waypoint path touches the ball with link2 between its waypoints: a valid solution when the
    problem allows (link2, ball), a false claim when it does not."""
    import dataclasses

    blocked = _problems(arm2)[1]
    seg = np.stack([blocked.q_start, blocked.q_goal])
    allowed = dataclasses.replace(blocked, allowed_contacts=(("link2", "ball"),))
    assert audit.audit_path(arm2, allowed, seg) is None
    assert "states in collision" in audit.audit_path(arm2, blocked, seg)
    # another body's contact stays forbidden
    other = dataclasses.replace(blocked, allowed_contacts=(("link1", "ball"),))
    assert "states in collision" in audit.audit_path(arm2, other, seg)
