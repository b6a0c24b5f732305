"""Re-check every claimed success of the eval records in a results folder with MuJoCo's own collision
pipeline.

    python -m experiments.audit results/table1
    python -m experiments.audit results/robots --json audit.json

For every ``summary_<robot>.json`` under the folder (any depth; `experiments.eval` writes one per robot
beside the ``<robot>_<env>/`` record folders) and every ``<method>.jsonl`` of its environments, each
record with ``success`` true is audited on the path the method returned (the sidecar
``<method>.paths.npz``, `experiments.evaluation.records`, or its sealed copy at the commit
results/SEALED.json names):

* its first and last waypoints are the problem's start and goal (within `END_TOL` rad),
* every waypoint lies within the joint limits (the sampler's 1e-6 rad tolerance),
* every state of the polyline densified so that no joint moves more than ``--resolution`` (default
  0.01 rad, as the benchmark) between consecutive states is free by `gadget_jax.check.device.reference_check`:
  ``mj_collision`` on the combined robot + scene model (`gadget_jax.scene.scene_model`, whose
  ``<exclude>`` entries carry the problem's allowed contacts).

A success that fails any of these is a false claim. A success whose path is not in a sidecar (records
made before sidecars existed, or a method that returns none) is counted as unauditable, not as passing;
so are the records of an environment whose problem file is missing or no longer matches the hash in
the summary. Exit status 1 when there is a false claim, 2 on bad input, else 0.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Any

import numpy as np

from experiments.evaluation.records import paths_file, read_paths, read_records, record_file
from experiments.evaluation.run import file_id
from gadget_jax.check.device import DEFAULT_RESOLUTION
from gadget_jax.check.reference import reference_check
from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.robot.arm import ROBOT_NAMES, Robot, load_robot
from gadget_jax.scene.files import Problem, atomic_write_text, load_problems

END_TOL = 1e-4  # rad: a returned path's ends vs the problem's start and goal (float32 storage rounds at ~1e-7)
LIMIT_TOL = 1e-6  # rad: as the sampler's and check_paths' limit test


def densify(path: np.ndarray, resolution: float = DEFAULT_RESOLUTION) -> np.ndarray:
    """The states of a (K, dof) polyline with no joint moving more than `resolution` between neighbours:
    segment k gets n_k = ceil(max_j |x_{k+1,j} - x_{k,j}| / resolution) steps (no budget: every state)."""
    p = np.asarray(path, np.float64)
    if len(p) < 2:
        return p
    d = np.diff(p, axis=0)
    n = np.maximum(1, np.ceil(np.max(np.abs(d), axis=1) / resolution - 1e-9)).astype(np.int64)
    seg = np.repeat(np.arange(len(d)), n)
    u = (np.arange(len(seg)) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
    return np.concatenate([p[seg] + u[:, None] * d[seg], p[-1:]])


def audit_path(robot: Robot, prob: Problem, path: np.ndarray, resolution: float = DEFAULT_RESOLUTION) -> str | None:
    """None if `path` is a valid solution of `prob` by MuJoCo's collision pipeline, else why not."""
    p = np.asarray(path, np.float64)
    if p.ndim != 2 or p.shape[1] != robot.dof or len(p) < 2:
        return f"path of shape {p.shape}, not (K >= 2, {robot.dof})"
    if not np.all(np.isfinite(p)):
        return "non-finite waypoint"
    for end, q, what in ((p[0], prob.q_start, "start"), (p[-1], prob.q_goal, "goal")):
        err = float(np.max(np.abs(end - np.asarray(q, np.float64))))
        if err > END_TOL:
            return f"does not end at the {what} ({err:.2e} rad off)"
    lim = np.asarray(robot.q_limits, np.float64)
    out = np.flatnonzero(np.any((p < lim[:, 0] - LIMIT_TOL) | (p > lim[:, 1] + LIMIT_TOL), axis=1))
    if len(out):
        return f"waypoint {int(out[0])} outside the joint limits"
    states = densify(p, resolution)
    coll = reference_check(robot, prob.scene, states, prob.allowed_contacts, with_distances=False)[0]
    hit = np.flatnonzero(coll)
    if len(hit):
        return f"{len(hit)} of {len(states)} states in collision (first at state {int(hit[0])})"
    return None


def _method_files(env_dir: pathlib.Path) -> list[pathlib.Path]:
    """The current record files of an environment folder, plain or packed (`record_file`; not the
    ``.stale.jsonl.gz`` ones set aside)."""
    methods = sorted({f.name.split(".")[0] for f in env_dir.glob("*.jsonl*")
                      if f.name.count(".") == 1 or (f.name.count(".") == 2 and f.name.endswith(".jsonl.gz"))})
    return [record_file(env_dir, m) for m in methods]


def audit_folder(folder: pathlib.Path, resolution: float = DEFAULT_RESOLUTION, progress: bool = True,
                 robots: dict[str, Robot] | None = None) -> list[dict[str, Any]]:
    """Audit every record file under `folder` (module docstring).

    Args:
        robots: loaded arms by name, used instead of `load_robot` (and other than `ROBOT_NAMES`: tests).

    Returns:
        One row per (summary, environment, method): robot, env, method, records, claimed (successes),
        audited, false (false claims), unauditable, reason (why unauditable, if so), claims (the false
        claims: index, name, why).

    Raises:
        ConfigurationError: `folder` is not a folder or holds no ``summary_<robot>.json``.
        GadgetError: a corrupt record file or sidecar.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise ConfigurationError(f"{folder}: not a folder")
    summaries = sorted(folder.rglob("summary_*.json"))
    robots = dict(robots or {})
    summaries = [s for s in summaries if s.stem[len("summary_"):] in (*ROBOT_NAMES, *robots)]
    if not summaries:
        raise ConfigurationError(f"{folder}: no summary_<robot>.json below it (is it an experiments.eval --out folder?)")
    rows: list[dict[str, Any]] = []
    for summ in summaries:
        robot_name = summ.stem[len("summary_"):]
        if robot_name not in robots:
            robots[robot_name] = load_robot(robot_name)
        robot = robots[robot_name]
        info = json.loads(summ.read_text())
        for env, env_info in info.get("envs", {}).items():
            env_dir = summ.parent / f"{robot_name}_{env}"
            if not env_dir.is_dir():
                continue
            pfile = pathlib.Path(env_info.get("problems", ""))
            problems: list[Problem] | None = None
            why_not = None
            if not pfile.exists() and not pfile.with_name(pfile.name + ".gz").exists():  # load_problems reads x.json.gz
                why_not = f"problem file {pfile} missing"
            elif env_info.get("problem_set_id") and file_id(pfile) != env_info["problem_set_id"]:
                why_not = f"problem file {pfile} changed since the run"
            else:
                problems = load_problems(pfile)
            for rec_file in _method_files(env_dir):
                records = read_records(rec_file)
                paths = read_paths(paths_file(rec_file))
                row = {"summary": str(summ), "robot": robot_name, "env": env, "method": rec_file.name.split(".")[0],
                       "records": len(records), "claimed": 0, "audited": 0, "false": 0, "unauditable": 0,
                       "reason": None, "claims": []}
                for r in records:
                    if not r.get("success"):
                        continue
                    row["claimed"] += 1
                    i = r["index"]
                    if problems is None or i >= len(problems) or i not in paths:
                        row["unauditable"] += 1
                        row["reason"] = why_not or ("no paths" if not paths else "some paths missing")
                        continue
                    why = audit_path(robot, problems[i], paths[i], resolution)
                    row["audited"] += 1
                    if why is not None:
                        row["false"] += 1
                        row["claims"].append({"index": i, "name": r.get("name"), "why": why})
                rows.append(row)
                if progress:
                    print(f"[audit] {env_dir}/{rec_file.name}: {row['audited']} of {row['claimed']} successes audited, "
                          f"{row['false']} false", flush=True)
    return rows


def render(rows: list[dict[str, Any]]) -> str:
    """Markdown: one line per (folder, robot, environment, method), then every false claim."""
    out = ["| folder | robot | env | method | records | successes | audited | false claims | unauditable |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        un = f"{r['unauditable']} ({r['reason']})" if r["unauditable"] else "0"
        out.append(f"| {pathlib.Path(r['summary']).parent} | {r['robot']} | {r['env']} | {r['method']} | {r['records']} | "
                   f"{r['claimed']} | {r['audited']} | {r['false']} | {un} |")
    claims = [(r, c) for r in rows for c in r["claims"]]
    out += ["", f"False claims: {len(claims)}."]
    out += [f"- {r['robot']}_{r['env']}/{r['method']} problem {c['index']} ({c['name']}): {c['why']}" for r, c in claims]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="Re-check the claimed successes of eval records with MuJoCo's "
                                             "collision pipeline (see the module docstring).")
    ap.add_argument("folder", type=pathlib.Path, help="an experiments.eval --out folder (or a folder above several)")
    ap.add_argument("--resolution", type=float, default=DEFAULT_RESOLUTION,
                    help="largest joint step between checked states, rad (default 0.01, as the benchmark)")
    ap.add_argument("--json", type=pathlib.Path, default=None, help="also write the rows as JSON here")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    if not a.resolution > 0:
        ap.error(f"--resolution must be > 0, got {a.resolution}")
    rows = audit_folder(a.folder, a.resolution, progress=not a.quiet)
    print(render(rows), end="")
    if a.json is not None:
        atomic_write_text(a.json, json.dumps(rows, indent=1))
    return 1 if any(r["false"] for r in rows) else 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(2)
