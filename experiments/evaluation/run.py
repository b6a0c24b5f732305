"""Running methods on problem sets: resume rules, device tags, and `evaluate` (run, then aggregate)."""

from __future__ import annotations

import dataclasses
import gzip
import hashlib
import os
import pathlib
import platform
import re
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from experiments.evaluation.aggregate import summarize_method, update_summary
from experiments.evaluation.methods import (
    diffusion_method,
    linear_method,
    planner_config,
    planner_outcomes,
    planner_record,
)
from experiments.evaluation.records import (
    append_record,
    config_id,
    legacy_config_id,
    load_method_records,
    move_aside,
    paths_file,
    read_paths,
    read_records,
    record_file,
    unpack_records,
    write_paths,
)
from experiments.evaluation.settings import (
    DIFFUSION_METHODS,
    ENVS,
    METHODS,
    PLANNER_METHODS,
    TASK_ENVS,
    TESTSETS,
    EvalSettings,
)
from experiments.evaluation.tables import render_tables
from experiments.machine import cpu_model
from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.robot.arm import Robot, load_robot
from gadget_jax.scene.files import Problem, load_problems

PATH_FLUSH_S = 10.0  # the longest a finished record waits for its path to reach the sidecar, s


def run_method(method: str, robot: Robot, problems: list[Problem], out_dir: pathlib.Path, s: EvalSettings, *,
               set_id: str, workers: int = 1, fresh: bool = False, progress: bool = True,
               stop_after: int | None = None, query_batch: int = 1, timed_first: int = 100,
               restart_stale: bool = False, restart_device: bool = False,
               only: Sequence[int] | None = None) -> dict[str, Any]:
    """Evaluate one method on `problems`, appending to ``out_dir/<method>.jsonl``; resumes.

    The returned path of every success goes to the sidecar ``out_dir/<method>.paths.npz`` (`paths_file`),
    keyed by problem index, for `experiments.audit`: a runner puts it in its record as ``"_path"``
    ((K, dof) rad, the polyline the method returns), which is taken out of the JSON record. The sidecar
    is rewritten atomically before the records it covers are appended, at most every `PATH_FLUSH_S`
    seconds (and on the way out, also after an error): a kill loses at most that much work, and
    never leaves a success record without its path.

    Args:
        method: one of `METHODS`.
        robot: the deployed arm.
        problems: the problem set (record i is problem i).
        out_dir: the environment's results folder.
        s: settings.
        set_id: identifies the problem set (file hash): records of another set are not mixed in.
        workers: processes for the planners.
        fresh: delete existing records first.
        restart_stale: existing records made with another configuration or problem set are moved aside
            (compressed, to ``<method>.<their config_id>.stale.jsonl.gz``) and the run starts over, instead of an error.
        restart_device: unfinished records made on another device (`device_tag`) are moved aside in the same way
            (to ``<method>.<device_slug of theirs>.stale.jsonl.gz``) and the run starts over on this one, instead of
            an error; finished ones are kept (nothing runs). For studies whose device calls may come on either GPU
            kind: each record file stays of one device.
        progress: print progress.
        stop_after: stop after this many new records (tests: a simulated kill); 0 (--aggregate-only) also
            accepts records of another configuration (nothing runs), naming their ids in the returned
            configuration as ``records_config_ids``.
        query_batch: diffusion methods: problems with index >= `timed_first` run this many at a time
            (throughput; untimed records, module docstring); 1 = every query alone and timed.
        timed_first: see `query_batch`.
        only: run just these problem indices (each with its own key, as in a full run); None runs them all.

    Returns:
        The method's configuration record (for the summary).

    Raises:
        GadgetError: existing records with another configuration or problem set (unless `stop_after` is 0),
            or a corrupt file.
    """
    if method not in METHODS:
        raise ConfigurationError(f"unknown method {method!r}; allowed: {METHODS}")
    if query_batch < 1 or timed_first < 0:
        raise ConfigurationError(f"query_batch must be >= 1 and timed_first >= 0, got {query_batch}, {timed_first}")
    if only is not None:
        bad = sorted({i for i in only if not 0 <= i < len(problems)})
        if bad:
            raise ConfigurationError(f"problem indices {bad} are outside this set's first {len(problems)} "
                                     f"(allowed: 0..{len(problems) - 1}; raise --n)")
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{method}.jsonl"
    sidecar = paths_file(path)
    if fresh:
        path.unlink(missing_ok=True)
        path.with_name(path.name + ".gz").unlink(missing_ok=True)
        sidecar.unlink(missing_ok=True)
    elif stop_after != 0:
        unpack_records(path)  # packed records (pack_records) resume like plain ones
    if method == "gadget_recover":
        from experiments.evaluation.recover import recover_method

        runner, config = recover_method(robot, s)
    elif method in ("mpnet", "dp3"):
        from experiments.evaluation.baselines import baseline_method

        runner, config = baseline_method(method, robot, s)
    elif method in DIFFUSION_METHODS:
        runner, config = diffusion_method(method, robot, s)
    elif method == "linear":
        runner, config = linear_method(robot, s)
    else:
        runner, config = None, {"kind": "ompl", **planner_config(method, s), "seed": s.seed,
                                "seed_rule": "OMPL's global RNG seeded once per process with seed * 1000003 + its first problem index "
                                "(so planner runs are not reproducible query by query)", "resolution": s.resolution,
                                # since 806a8e0 HostChecker checks motions in vectorised chunks (the same verdicts,
                                # 2-5x faster on box scenes): time-capped planners find more, so a new config_id
                                "checker": "vectorised motions"}
    config = {"method": method, "robot": robot.name, "problem_set": set_id, **config}
    cid = config_id(config)
    accepted = (cid, legacy_config_id(config))
    held = record_file(out_dir, method)  # packed only with --aggregate-only (a run unpacked it above)
    done = read_records(held, repair=not held.name.endswith(".gz"))
    stale = next((r.get("config_id") for r in done if r.get("config_id") not in accepted), None)
    if stale is not None and restart_stale:
        aside = _set_aside(path, sidecar, out_dir / f"{method}.{stale}.stale.jsonl.gz")
        if progress:
            print(f"[eval] {path}: records of another configuration ({stale}) moved to {aside.name}; starting over")
        done = []
    others = sorted({str(r.get("config_id")) for r in done if r.get("config_id") not in accepted})
    if others and stop_after == 0:  # --aggregate-only: summarise the records as they are, and say so
        config = {**config, "records_config_ids": others}
        if progress:
            print(f"[eval] {path}: records of another configuration ({', '.join(others)}, this code: {cid}) "
                  f"summarised as they are; they do not resume", flush=True)
    elif others:
        raise GadgetError(f"{path} holds records made with another configuration or problem set "
                          f"({others[0]} != {cid}); rerun with --fresh, --restart-stale or another --out")

    def left_to_run(done: list[dict[str, Any]]) -> list[int]:
        have = {r["index"] for r in done}
        todo = [i for i in (range(len(problems)) if only is None else sorted(set(only))) if i not in have]
        return todo if stop_after is None else todo[:stop_after]

    todo = left_to_run(done)
    device = device_tag(method)
    other = sorted({str(r.get("device")) for r in done} - {device})
    if todo and other and restart_device:
        aside = _set_aside(path, sidecar, out_dir / f"{method}.{device_slug(other[0])}.stale.jsonl.gz")
        print(f"[eval] {path}: {len(done)} records of another device ({', '.join(other)}) moved to {aside.name}; "
              f"starting over on {device}", flush=True)
        done, other = [], []
        todo = left_to_run(done)
    if todo and other:  # timings of two machines must not mix in one row
        raise GadgetError(f"{path} holds records timed on {other}, this run is on {device!r}; use --fresh or "
                          f"another --out (or --aggregate-only to summarise them)")
    have = {r["index"] for r in done}
    if progress:
        print(f"[eval] {out_dir.name}/{method}: {len(have)} done, {len(todo)} to run", flush=True)
    # paths of records not in the JSONL file (a kill after the sidecar was written) are dropped
    paths = {i: q for i, q in read_paths(sidecar).items() if i in have}
    t0, k = time.perf_counter(), 0
    pending: list[dict[str, Any]] = []
    flushed = time.perf_counter()

    def flush() -> None:
        nonlocal flushed
        if pending:
            if any("_path" in r for r in pending) or sidecar.exists():
                paths.update({r["index"]: r.pop("_path") for r in pending if "_path" in r})
                write_paths(sidecar, paths)
            for r in pending:
                append_record(path, r)
            pending.clear()
        flushed = time.perf_counter()

    def emit(i: int, rec: dict[str, Any]) -> None:
        nonlocal k
        rec = {"index": i, "name": problems[i].name, "method": method, "config_id": cid, "device": device, **rec}
        returned = rec.pop("_path", None)
        if returned is not None and rec.get("success"):
            rec["_path"] = np.asarray(returned, np.float32)
        pending.append(rec)
        k += 1
        if k == len(todo) or time.perf_counter() - flushed >= PATH_FLUSH_S:
            flush()
        if progress and (k % 10 == 0 or k == len(todo)):
            print(f"[eval] {out_dir.name}/{method}: {k}/{len(todo)} ({progress_note(time.perf_counter() - t0, k, len(todo))})",
                  flush=True)

    try:
        if runner is not None:
            batch = query_batch > 1 and hasattr(runner, "batch")
            single = [i for i in todo if i < timed_first] if batch else todo
            batched = [i for i in todo if i >= timed_first] if batch else []
            for i in single:
                emit(i, runner(i, problems[i]))
            for lo in range(0, len(batched), query_batch):
                idx = batched[lo:lo + query_batch]
                for i, rec in zip(idx, runner.batch(idx, [problems[i] for i in idx], query_batch)):
                    emit(i, rec)
        else:
            for outcome in planner_outcomes(robot, problems, todo, method, s, workers):
                i = outcome["index"]
                emit(i, planner_record(robot, problems[i], outcome, s))
    finally:
        flush()
    return config


def devices_record() -> dict[str, Any]:
    """Accelerator (jax.devices()) and host CPU of this run."""
    devs = jax.devices()
    return {"jax_backend": jax.default_backend(), "jax_devices": [d.device_kind for d in devs],
            "jax_version": jax.__version__, "cpu": cpu_model(), "cpu_count": os.cpu_count(), "host": platform.node()}


def _set_aside(path: pathlib.Path, sidecar: pathlib.Path, aside: pathlib.Path) -> pathlib.Path:
    """Move the record file `path` to `aside` (compressed, kept: set-aside records are still results of their own
    configuration or device) and its path sidecar beside it (`paths_file`); returns `aside`."""
    move_aside(path, aside)
    if sidecar.exists():
        os.replace(sidecar, paths_file(aside))
    return aside


def device_slug(tag: str) -> str:
    """A device tag (`device_tag`) as a file-name part: lower case, each run of other characters one '_'."""
    return re.sub(r"[^a-z0-9]+", "_", tag.lower()).strip("_") or "device"


def device_tag(method: str) -> str:
    """What a method's timings depend on: the JAX device for the diffusion methods, the host CPU for
    the planners (and the straight line, whose check runs on the JAX device too)."""
    d = devices_record()
    cpu = f"{d['cpu']} x{d['cpu_count']}"
    jx = f"{d['jax_devices'][0]} ({d['jax_backend']})"
    return jx if method in DIFFUSION_METHODS else cpu if method in PLANNER_METHODS else f"{jx}, {cpu}"


def problem_sets(robot: str, env: str, problems: pathlib.Path | None, name: str | None) -> list[tuple[str, pathlib.Path]]:
    """(env label, problem file) pairs for the arguments."""
    if problems is not None:
        return [(name or problems.stem, problems)]
    if robot != "panda":
        if env not in ("spheres", "all"):
            raise ConfigurationError(f"--robot {robot}: only the spheres test set exists (zero-shot transfer)")
        return [("spheres", testset_file(robot, "spheres"))]
    envs = ENVS if env == "all" else TASK_ENVS if env == "everyday" else tuple(env.split(","))
    return [(e, testset_file(robot, e)) for e in envs]


def testset_file(robot: str, env: str) -> pathlib.Path:
    """``data/testsets/<robot>_<env>.json``, or its gzip-compressed ``.json.gz`` where only that exists."""
    path = TESTSETS / f"{robot}_{env}.json"
    gz = path.with_name(path.name + ".gz")
    return gz if gz.exists() and not path.exists() else path


def file_id(path: pathlib.Path) -> str:
    """sha256 (12 hex) of a problem file, or of a folder's sorted *.json / *.json.gz files. A gzip-compressed
    file counts as its content under its name without ``.gz``: ``x.json`` and ``x.json.gz`` of the same
    problems have the same id, whatever the compressor made of the bytes."""
    h = hashlib.sha256()
    if not path.exists() and path.suffix == ".json" and path.with_name(path.name + ".gz").exists():
        path = path.with_name(path.name + ".gz")  # as load_problems reads it
    files = sorted([*path.glob("*.json"), *path.glob("*.json.gz")]) if path.is_dir() else [path]
    for f in files:
        gz = f.name.endswith(".gz")
        h.update((f.name[:-3] if gz else f.name).encode())
        h.update(gzip.decompress(f.read_bytes()) if gz else f.read_bytes())
    return h.hexdigest()[:12]


def evaluate(robot_name: str, sets: list[tuple[str, pathlib.Path]], methods: list[str], n: int, s: EvalSettings,
             out: pathlib.Path, *, workers: int = 1, fresh: bool = False, plot: bool = True, progress: bool = True,
             command: str = "", stop_after: int | None = None, robot: Robot | None = None, query_batch: int = 1,
             timed_first: int = 100, restart_stale: bool = False, only: Sequence[int] | None = None) -> dict[str, Any]:
    """Run `methods` on the first `n` problems of each set, then aggregate (see the module docstring).

    Args:
        robot: the loaded arm named `robot_name`, to reuse (a freshly loaded `Robot` is a new static
            pytree field, so the jitted sampler would compile again); None loads it.
        restart_stale, only: see `run_method` (`only` applies to every set).

    Returns:
        The merged summary (also written to ``out``).
    """
    robot = load_robot(robot_name) if robot is None else robot
    results: dict[str, dict[str, Any]] = {}
    env_info: dict[str, Any] = {}
    t_all = time.perf_counter()
    devices = devices_record()
    for env, pfile in sets:
        problems = load_problems(pfile)[:n]
        wrong = sorted({p.robot for p in problems} - {robot_name})
        if wrong:
            raise ConfigurationError(f"{pfile}: problems for robot(s) {wrong}, not {robot_name} (--robot)")
        env_dir = out / f"{robot_name}_{env}"
        sid = file_id(pfile)
        env_info[env] = {"problems": str(pfile), "problem_set_id": sid}
        results[env] = {}
        for m in methods:
            t0 = time.perf_counter()
            config = run_method(m, robot, problems, env_dir, s, set_id=sid, workers=workers, fresh=fresh,
                                restart_stale=restart_stale and stop_after != 0,
                                progress=progress, stop_after=stop_after, query_batch=query_batch,
                                timed_first=timed_first, only=only)
            records = load_method_records(env_dir, m, len(problems))
            results[env][m] = {"aggregate": summarize_method(records), "config": config, "devices": devices,
                               "records": str(record_file(env_dir, m)), "wall_s_this_run": time.perf_counter() - t0}
    info = {"devices": devices, "command": command, "settings": dataclasses.asdict(s),
            "envs": env_info, "wall_s_last_run": time.perf_counter() - t_all}
    summary = update_summary(out, robot_name, results, info, plot=plot)
    if progress:
        print(render_tables(summary), flush=True)
    return summary


def progress_note(elapsed: float, done: int, total: int) -> str:
    """"<elapsed> s, ETA <time left>" at the mean rate so far (the first queries include compilation, so the
    estimate starts high and falls)."""
    if done <= 0 or done >= total:
        return f"{elapsed:.0f} s"
    left = elapsed / done * (total - done)
    eta = f"{left / 60:.0f} min" if left >= 120 else f"{left:.0f} s"
    return f"{elapsed:.0f} s, ETA {eta}"
