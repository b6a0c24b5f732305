"""Scan -> twin -> plan -> execute on every family's test problems (#31 item 4).

    python -m experiments.studies.pipeline_families                            # 8 families x 50, D435 noise
    python -m experiments.studies.pipeline_families --no-noise                 # clean depth images
    python -m experiments.studies.pipeline_families --families shelf --n 2 --out /tmp/pf   # smoke

Each query is test problem i of a family (`data/testsets/panda_<family>.json.gz`, the first ``--n``; the start,
the goal and the allowed contacts as the problem states them):

1. scan: the fixed rig (`perception.cameras.DEFAULT_RIG`: 8 cameras on a 2 m ring 1.4 m up and one 2.6 m
   overhead, 320 x 240) ray casts the TRUE scene (the robot transparent), with the RealSense D435 depth noise
   (`perception.noise.D435`, key `fold_in(fold_in(key(--seed), 31), i)`; ``--no-noise``: clean images), each image the
   per-pixel median of ``--frames`` noisy frames (`SCAN_FRAMES` by default, docs/studies.md);
   With ``--close goal`` (or ``goal+start``) the end-effector camera also looks at the goal's TCP (and the start's)
   from `perception.twin.CLOSE_VIEWS` configurations valid on the true scene (`twin.close_scan`, the noise key
   `fold_in(key, 7)`), and its carve is merged into the rig's twin (`occupancy.fuse_close_scan`, ``--close-guard``;
   on a finer ``--close-voxel`` twin the rig's voxels are refined, `occupancy.refine_occupancy`);
2. twin: the images carved on the twin's grid and turned into obstacle voxels by `perception.occupancy.TwinConfig`
   (its defaults: the resolution and rule chosen on the validation sets, docs/studies.md; unseen space free unless
   ``--unknown occupied``); where the problem lets the hand touch a grasp target, the target's voxels
   (`occupancy.target_voxels`) are the twin's target voxels (``--target mark``, the default: obstacles for every body
   but the gripper's, which `plan` may bring into contact with them, ``allowed_contacts`` = the gripper bodies with
   "target"), or are left out of the twin (``--target exclude``: no body sees them);
3. plan: `gj.plan` on the twin's voxels (every voxel checked, the encoder's 1,024 of them as its input,
   `occupancy.twin_voxel_sets`) with recovery (repair, then RRTConnect on the voxel cubes) and the ``--preset``
   sampler (CPU: `experiments/presets/cpu_s8_i1.json`); the returned path is also re-checked against the true
   scene (`HostChecker`, the problem's allowed contacts; `audit_free`);
4. execute: the path time-parameterised at the arm's velocity and acceleration limits (`sim.timing`) and run in
   MuJoCo physics (`sim.execution`, position servos) on the TRUE scene, the pairs the problem allows excluded from
   collision (the hand enters its target); *executed without contact*: no robot geom touched an obstacle at any
   step, except the contacts the problem allows, and the arm ends within
   `GOAL_TOL` rad of the goal (every joint) after settling.

Records: ``--out``/``noise.jsonl`` or ``clean.jsonl`` (one per query, appended, fsync'd; a rerun with the same
configuration resumes, another configuration is refused), ``summary_<noise|clean>.json`` and
``table_<noise|clean>.md`` (written atomically at the end, or by ``--report`` from the records so far while a run
goes on), progress on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import pathlib
import sys
import time

import numpy as np

from gadget_jax.scene.files import atomic_write_text

OUT = pathlib.Path("results/studies/pipeline_families")
FAMILIES = ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf")
PRESET = "experiments/presets/cpu_s8_i1.json"
GOAL_TOL = 0.01  # rad: |q - q_goal| after settling, every joint
CLOSE = "rig"  # the close look (`--close`): "rig" (none), "goal" or "goal+start" views of the end-effector camera
CLOSE_GUARD = 1  # `occupancy.fuse_close_scan`'s guard, voxels
SCAN_FRAMES = 1  # frames a rig camera streams, their per-pixel median the image (noise.median_depth); docs/studies.md
TARGET_RULE = "mark"  # a grasp target's twin voxels (`--target`): "mark" (only the gripper may touch) or "exclude"
NOISE_STREAM = 31  # as experiments.studies.pipeline: the scan's noise key is fold_in(fold_in(key(seed), 31), i)


def scan_twin(robot, prob, i: int, args, twin_cfg):
    """Stages 1-2: (full VoxelSet, encoder VoxelSet, record fields)."""
    import jax

    from experiments.studies.pipeline_resolution import close_carve, merge_close
    from gadget_jax.check.host import HostChecker
    from gadget_jax.perception.cameras import DEFAULT_RIG, ray_model, render_rig
    from gadget_jax.perception.carving import carve
    from gadget_jax.perception.noise import D435
    from gadget_jax.perception.occupancy import state_counts, target_voxels, twin_grid, twin_occupancy, twin_voxel_sets

    t = time.perf_counter()
    m, d = ray_model(robot, prob.scene)
    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), NOISE_STREAM), i)
    noise = None if args.no_noise else D435
    depths = render_rig(m, d, DEFAULT_RIG, key, noise, 1 if args.no_noise else args.frames)
    rig_grid = twin_grid(twin_cfg.voxel_size)
    c = carve(depths, DEFAULT_RIG.cameras, rig_grid)
    occ = twin_occupancy(c, twin_cfg, grid=rig_grid)
    grid, cc, views = twin_grid(twin_voxel(args, twin_cfg)), None, 0
    if args.close != "rig":
        true_hc = HostChecker(robot, prob.scene, prob.allowed_contacts)
        cc, views = close_carve(robot, prob, args.close, grid, true_hc, key, noise)
    occ = merge_close(occ, rig_grid, grid, cc, args.close_guard)
    tgt = target_voxels(prob.scene, [o for _, o in prob.allowed_contacts], grid)
    mark = args.target == "mark"
    full, enc = twin_voxel_sets(occ, grid, args.num_points, None if mark else tgt, tgt if mark else None)
    return full, enc, {"scan_s": time.perf_counter() - t, "twin_voxels": int(np.asarray(full.mask).sum()),
                       "target_voxels": 0 if full.target is None else int(np.asarray(full.target).sum()),
                       "carve_states": state_counts(c), "returns": int(c.num_valid), "pixels": int(c.num_rays),
                       "close_views": views}


def twin_voxel(args, twin_cfg) -> float:
    """The planned-on twin's voxel, m: the rig's (`TwinConfig.voxel_size`), or with a close look ``--close-voxel``."""
    return twin_cfg.voxel_size if args.close == "rig" or args.close_voxel is None else args.close_voxel


def plan_on_twin(robot, model, cfg, guide, prob, i: int, args, twin_cfg):
    """Stages 1-3: (the `GadgetPlan`, record fields)."""
    import jax

    from gadget_jax.perception.voxels import TARGET
    from gadget_jax.planning.plan import plan
    from gadget_jax.planning.problems import grasp_contacts

    full, enc, rec = scan_twin(robot, prob, i, args, twin_cfg)
    qs, qg = np.asarray(prob.q_start, np.float64), np.asarray(prob.q_goal, np.float64)
    contacts = grasp_contacts(robot, TARGET) if full.target is not None and bool(np.any(full.target)) else ()
    t = time.perf_counter()
    res = plan(robot, full, qs, qg, model=model, cfg=cfg, guide=guide, key=jax.random.fold_in(jax.random.key(args.seed), i),
               voxels=enc, recover=True, time_budget=args.time_budget, allowed_contacts=contacts)
    rec.update(plan_s=time.perf_counter() - t, status=res.status.value, source=res.source, planned=res.success,
               plan_timings={k: float(v) for k, v in res.timings.items()},
               **({} if res.success else {"message": res.message}))  # e.g. which body enters which twin cube
    return res, rec


def run_query(robot, model, cfg, guide, fam: str, i: int, prob, args, twin_cfg) -> dict:
    from gadget_jax.check.host import HostChecker
    from gadget_jax.sim.execution import execute, execution_model
    from gadget_jax.sim.timing import joint_limits, time_parameterise

    res, rec = plan_on_twin(robot, model, cfg, guide, prob, i, args, twin_cfg)
    rec = {"family": fam, "index": i, "name": prob.name, **rec}
    if not res.success:
        return rec
    path = np.asarray(res.path, np.float64)
    true_hc = HostChecker(robot, prob.scene, prob.allowed_contacts)
    rec["audit_free"] = bool(true_hc.path_valid(path))
    v_max, a_max = joint_limits(robot.name, robot.dof)
    traj = time_parameterise(path, v_max, a_max)
    t = time.perf_counter()
    ex = execute(execution_model(robot, prob.scene, allowed_contacts=prob.allowed_contacts), robot, traj,
                 allowed_contacts=prob.allowed_contacts)
    reached = ex.final_error <= GOAL_TOL
    rec.update(executed=True, contact=ex.contact, reached=bool(reached), success=bool(reached and not ex.contact),
               contact_obstacles=list(ex.contact_obstacles), max_penetration_m=ex.max_penetration,
               num_contact_steps=ex.num_contact_steps, tracking_error_max_rad=ex.tracking_error_max,
               tracking_error_rms_rad=ex.tracking_error_rms, tcp_error_max_m=ex.tcp_error_max,
               final_error_rad=ex.final_error, duration_s=traj.duration, sim_s=time.perf_counter() - t)
    return rec


WARM_CAPACITIES = tuple(1 << k for k in range(12, 16))  # the twins' usual padded voxel counts (sensed.capacity), 4,096-32,768


def warm(robot, model, cfg, guide, voxel_size: float) -> None:
    """`gj.warmup` on voxel input of the twin's voxel size at each of `WARM_CAPACITIES` (the encoder's subsample
    beside it), so that no query's time budget is spent compiling (the sampler, the checks, the distance field and
    the certificate compile per voxel size and count, and with a grasp target's voxels once more)."""
    import gadget_jax as gj

    gj.warmup(robot, model, cfg=cfg, guide=guide, voxel_input=True, voxel_size=voxel_size, capacities=WARM_CAPACITIES,
              grasp=True)


def summarise(records: list[dict]) -> dict[str, dict]:
    out = {}
    for fam in FAMILIES:
        rs = [r for r in records if r["family"] == fam]
        if not rs:
            continue
        ex = [r for r in rs if r.get("executed")]
        pct = lambda xs, q: float(np.percentile(xs, q)) if len(xs) else None  # noqa: E731
        out[fam] = {"n": len(rs), "planned": sum(r["planned"] for r in rs),
                    "executed_without_contact": sum(r.get("success", False) for r in rs),
                    "contact": sum(r.get("contact", False) for r in ex), "not_reached": sum(not r["reached"] for r in ex),
                    "audit_free": sum(r.get("audit_free", False) for r in ex),
                    "statuses": {s: sum(r["status"] == s for r in rs) for s in sorted({r["status"] for r in rs})},
                    "sources": {s: sum(r.get("source") == s for r in ex) for s in sorted({str(r.get("source")) for r in ex})},
                    "tracking_error_max_rad_p50": pct([r["tracking_error_max_rad"] for r in ex], 50),
                    "tracking_error_max_rad_max": max([r["tracking_error_max_rad"] for r in ex], default=None),
                    "tcp_error_max_m_p50": pct([r["tcp_error_max_m"] for r in ex], 50),
                    "scan_s_p50": pct([r["scan_s"] for r in rs], 50), "plan_s_p50": pct([r["plan_s"] for r in rs], 50),
                    "plan_s_p95": pct([r["plan_s"] for r in rs], 95), "twin_voxels_p50": pct([r["twin_voxels"] for r in rs], 50),
                    "duration_s_p50": pct([r["duration_s"] for r in ex], 50)}
    return out


def table(summary: dict[str, dict]) -> str:
    f = lambda x, d=1, s=1.0: "-" if x is None else f"{x * s:.{d}f}"  # noqa: E731
    rows = ["| family | n | planned | not planned: start / goal in collision on the twin, no path | "
            "executed without contact (and at the goal) | planned but contact / not at goal | "
            "path free of the true scene (re-check) | joint tracking error max [mrad] p50 / worst | TCP error [mm] p50 | "
            "scan + twin [s] p50 | plan [s] p50 / p95 | twin voxels p50 | trajectory [s] p50 |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for fam, s in summary.items():
        n = s["n"]
        st = s["statuses"]
        rest = n - s["planned"] - st.get("start_in_collision", 0) - st.get("goal_in_collision", 0)
        rows.append(f"| {fam} | {n} | {s['planned']} ({100 * s['planned'] / n:.0f} %) | {st.get('start_in_collision', 0)} / "
                    f"{st.get('goal_in_collision', 0)} / {rest} | {s['executed_without_contact']} "
                    f"({100 * s['executed_without_contact'] / n:.0f} %) | {s['contact']} / {s['not_reached']} | "
                    f"{s['audit_free']} of {s['planned']} | {f(s['tracking_error_max_rad_p50'], 1, 1e3)} / "
                    f"{f(s['tracking_error_max_rad_max'], 1, 1e3)} | {f(s['tcp_error_max_m_p50'], 1, 1e3)} | "
                    f"{f(s['scan_s_p50'], 2)} | {f(s['plan_s_p50'], 2)} / {f(s['plan_s_p95'], 2)} | "
                    f"{f(s['twin_voxels_p50'], 0)} | {f(s['duration_s_p50'], 2)} |")
    return "\n".join(rows) + "\n"


def run(args, fams, rec_file, have, cid, twin_cfg) -> None:
    """The queries not yet recorded, appended to `rec_file` one by one."""
    import gadget_jax as gj
    from experiments.bench.plan import _settings
    from experiments.eval import append_record

    robot = gj.load_robot("panda")
    model = gj.load_model() if args.checkpoint is None else gj.load_model(args.checkpoint)
    cfg, guide, _ = _settings(model, args.preset)
    args.num_points = model.cfg.encoder.num_points
    t0 = time.perf_counter()
    warm(robot, model, cfg, guide, twin_voxel(args, twin_cfg))
    print(f"[pipeline_families] config {cid} ({rec_file.stem}); warmup {time.perf_counter() - t0:.0f} s", flush=True)
    problems = {fam: gj.load_problems(f"data/testsets/panda_{fam}.json.gz")[: args.n] for fam in fams}
    total, k = sum(len(p) for p in problems.values()), 0
    for i in range(args.n):  # problem i of every family, then i + 1: a run cut short has every family at ~one n
        for fam in fams:
            if i >= len(problems[fam]):
                continue
            prob = problems[fam][i]
            k += 1
            if (fam, i) in have:
                continue
            rec = {**run_query(robot, model, cfg, guide, fam, i, prob, args, twin_cfg), "config_id": cid}
            append_record(rec_file, rec)
            outcome = "" if not rec["planned"] else (", executed without contact" if rec["success"] else
                                                     f", contact {rec['contact_obstacles']}" if rec["contact"] else
                                                     ", executed, not at the goal")
            print(f"[pipeline_families] {k}/{total} {fam} {i}: {rec['status']}{outcome} (plan {rec['plan_s']:.1f} s; "
                  f"{time.perf_counter() - t0:.0f} s)", flush=True)


def parser() -> argparse.ArgumentParser:
    """The study's arguments (also what `experiments.studies.video --pipeline` plans a query with)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--n", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-noise", action="store_true", help="clean depth images (default: the D435 model)")
    ap.add_argument("--unknown", default=None, choices=("free", "occupied"), help="unseen space (default: TwinConfig's)")
    ap.add_argument("--voxel-size", type=float, default=None, help="the twin's voxel, m (default: TwinConfig's)")
    ap.add_argument("--rule", default=None, choices=("hits", "log_odds"), help="occupancy rule (default: TwinConfig's)")
    ap.add_argument("--min-hits", type=int, default=None, help="returns an obstacle voxel needs (default: TwinConfig's)")
    ap.add_argument("--close", default=CLOSE, choices=("rig", "goal", "goal+start"),
                    help="the end-effector camera's close look merged into the rig's twin (default CLOSE)")
    ap.add_argument("--close-guard", type=int, default=CLOSE_GUARD, help="fuse_close_scan's guard, voxels")
    ap.add_argument("--close-voxel", type=float, default=None,
                    help="with a close look, the twin's voxel, m (the rig's refined to it; default: the rig's)")
    ap.add_argument("--frames", type=int, default=SCAN_FRAMES, help="frames a camera, median-filtered (with noise)")
    ap.add_argument("--target", default=TARGET_RULE, choices=("mark", "exclude"),
                    help="a grasp target's twin voxels: marked (only the gripper may touch them) or left out")
    ap.add_argument("--preset", default=PRESET)
    ap.add_argument("--time-budget", type=float, default=20.0)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--report", action="store_true", help="write the summary and table of the records so far, run nothing")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    from experiments.eval import devices_record, read_records
    from gadget_jax.perception.occupancy import TwinConfig

    fams = args.families.split(",")
    bad = [f for f in fams if f not in FAMILIES]
    if bad:
        print(f"error: unknown families {bad}; choose from {FAMILIES}", file=sys.stderr)
        return 2
    from experiments.evaluation.settings import EvalSettings, apply_settings_file

    settings = apply_settings_file(EvalSettings(), pathlib.Path(args.preset)) if args.preset else EvalSettings()
    given = {"unknown": args.unknown, "voxel_size": args.voxel_size, "rule": args.rule, "min_hits": args.min_hits}
    twin_cfg = dataclasses.replace(TwinConfig(), **{k: v for k, v in given.items() if v is not None})
    config = {"twin": dataclasses.asdict(twin_cfg), "noise": None if args.no_noise else "D435", "seed": args.seed,
              "preset": args.preset, "settings": dataclasses.asdict(settings), "checkpoint": args.checkpoint,
              "time_budget": args.time_budget, "scan": "DEFAULT_RIG",
              **({} if args.close == "rig" else {"close": args.close, "close_guard": args.close_guard,
                                                  "close_voxel": twin_voxel(args, twin_cfg)}),
              **({} if args.no_noise or args.frames == 1 else {"frames": args.frames}),
              **({} if args.target == "exclude" else {"target": args.target})}  # records before marking: exclude
    cid = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    tag = "clean" if args.no_noise else "noise"
    args.out.mkdir(parents=True, exist_ok=True)
    rec_file = args.out / f"{tag}.jsonl"
    done = read_records(rec_file, repair=not args.report)  # --report only reads: a running study may be appending
    if any(r["config_id"] != cid for r in done):
        print(f"error: {rec_file} holds records of another configuration; use another --out", file=sys.stderr)
        return 2
    have = {(r["family"], r["index"]) for r in done}
    if not args.report:
        run(args, fams, rec_file, have, cid, twin_cfg)
    records = [r for r in read_records(rec_file) if r["family"] in fams]
    summary = summarise(records)
    dev = devices_record()
    meta = {"command": "python -m experiments.studies.pipeline_families " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "device": f"{dev['cpu_count']}-core {dev['cpu']} CPU",
            "config": config, "config_id": cid}
    atomic_write_text(args.out / f"summary_{tag}.json", json.dumps({**meta, "families": summary}, indent=1))
    text = (f"Command: `{meta['command']}`; {meta['device']}; {meta['date']}; depth noise {config['noise'] or 'off'}; "
            f"twin {twin_cfg}.\n\n" + table(summary))
    atomic_write_text(args.out / f"table_{tag}.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
