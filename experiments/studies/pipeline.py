"""Scan -> digital twin -> plan -> execute: the paper's real-world pipeline, in simulation.

    python -m experiments.studies.pipeline                              # bin scene, 50 trajectories (the paper's count)
    python -m experiments.studies.pipeline --num-samples 10 --out /tmp/pipe     # CPU smoke
    python -m experiments.studies.pipeline --no-noise                   # clean depth images

1. Scan: an end-effector depth camera (`gadget_jax.perception.twin.ee_camera`, posed by the arm's FK) takes one depth
   image from each of several arm configurations (`scan_configurations`: IK to viewpoints around the
   scene's goal region, or each shelf compartment, kept if valid; `VIEWS`) of a generated ``--family`` scene (``--scene-seed``); the depth is
   carved into the 3 cm voxel grid (`gadget_jax.perception.carve`). The depth images carry a real camera's noise
   by default (`gadget_jax.perception.noise`, the RealSense D435 model `D435`: range-dependent axial noise, 1 % dropped
   pixels, edge drops and flying pixels; key `fold_in(key(--seed), NOISE_STREAM)`); ``--no-noise`` scans clean images.
   The configuration (hence ``plan.npz``'s config id), ``summary.json`` and ``table.md`` record which was used.
2. Twin: the occupied voxels merged into boxes (`twin_scene`): MuJoCo box geoms.
3. Plan: the waypoint cycle start -> intermediate -> target -> start (start and target from
   `sample_problem` on the scene's goal region, the intermediate another goal there; drawn until all three are
   valid on the twin, up to 20 draws); GADGET samples ``--num-samples`` trajectories per leg on the twin
   (encoder input: the carved voxels; checks: the twin's boxes). Trajectory k is the k-th sample of every
   leg; it is *planned* if all three are valid on the twin.
4. Execute: each planned trajectory is time-parameterised leg by leg within the arm's velocity and
   acceleration limits (`gadget_jax.sim.timing`, at rest at every cycle waypoint) and executed in MuJoCo physics
   (`mj_step`) on the TRUE scene with position actuators (`gadget_jax.sim.execution`); a trajectory is
   *executed without contact* if no robot geom touched an obstacle at any step.

Sampler: as `experiments.plan` (flags shared); on a CPU, unless ``--num-steps`` is given, the demo's CPU
setting (`experiments.demo.CPU_STEPS` respaced steps, CBF at the last `CPU_CBF_STEPS`).

Outputs under ``--out`` (default ``results/studies/pipeline``): ``plan.npz`` (scan, twin and planned
paths: a rerun with the same configuration resumes from it), ``executions.jsonl`` (one record per planned
trajectory, appended: resumes), ``summary.json``, ``table.md`` and ``pipeline.png``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import pathlib
import sys
import time

import numpy as np

from experiments.plan import add_sampler_args, load_model_or_exit, sampler_from_args, settings_dict
from gadget_jax.errors import GadgetError, PlanningError
from gadget_jax.scene.files import atomic_write_text

OUT = pathlib.Path("results/studies/pipeline")
MAX_DRAWS = 20
NOISE_STREAM = 31  # fold_in tag of the scan's depth noise key (apart from the planner's keys fold_in(key, leg))
# scan viewpoints per family (distance m, elevation deg, azimuth spread deg about the direction back to the base):
# into the bin from above; into each shelf compartment from the front, nearly level (boards block steep views)
VIEWS = {"bin": (0.55, 55.0, 70.0), "shelf": (0.45, 10.0, 60.0)}


def _cycle(robot, scene, regions, twin_valid, seed: int):
    """(start, intermediate, target, draws): the first draw whose three configurations are valid on the twin."""
    from gadget_jax.planning.problems import sample_problem

    for k in range(MAX_DRAWS):
        p1 = sample_problem(robot, scene, seed * 1000 + 2 * k, regions)
        p2 = sample_problem(robot, scene, seed * 1000 + 2 * k + 1, regions)
        qs = [np.asarray(p1.q_start), np.asarray(p2.q_goal), np.asarray(p1.q_goal)]
        if all(twin_valid(q) for q in qs):
            return (*qs, k + 1)
    raise PlanningError(f"no start / intermediate / target valid on the twin in {MAX_DRAWS} draws")


def depth_noise(args):
    """The scan's depth noise model: the D435 model, or None with --no-noise."""
    from gadget_jax.perception.noise import D435

    return None if args.no_noise else D435


def noise_record(args) -> dict | None:
    """What the configuration records of the depth noise (None: clean images, the configuration as before)."""
    import dataclasses

    noise = depth_noise(args)
    return None if noise is None else {"model": "D435", "key": f"fold_in(key({args.seed}), {NOISE_STREAM})",
                                       **dataclasses.asdict(noise)}


def scan_and_plan(args, robot, model, cfg, guide) -> dict:
    """Stages 1-3; returns the arrays saved in plan.npz."""
    import jax

    from gadget_jax.check.host import HostChecker
    from gadget_jax.perception.carving import carved_voxels
    from gadget_jax.perception.twin import scan, scan_configurations, twin_scene, viewpoints
    from gadget_jax.perception.voxels import DEFAULT_GRID, analytic_occupancy, surface_mask
    from gadget_jax.planning.plan import plan
    from gadget_jax.scene.generate import generate_scene_with_regions

    t0 = time.perf_counter()
    scene, regions = generate_scene_with_regions(args.family, args.scene_seed)
    true_hc = HostChecker(robot, scene)
    distance, elevation, spread = VIEWS[args.family]
    scan_qs = []
    for region in regions if args.family == "shelf" else regions[:1]:  # every shelf compartment, the bin once
        centre = np.asarray(region.center, float)
        scan_qs += scan_configurations(robot, centre, lambda q: bool(true_hc.is_valid(np.asarray(q, np.float64))),
                                       [np.asarray(robot.q_home, np.float64)],
                                       positions=viewpoints(centre, distance, 6, elevation, spread))
    if len(scan_qs) < 2:
        raise PlanningError(f"only {len(scan_qs)} scan viewpoints reachable for {args.family} seed {args.scene_seed}")
    noise_key = jax.random.fold_in(jax.random.key(args.seed), NOISE_STREAM)
    carve, cams, _ = scan(robot, scene, scan_qs, key=noise_key, noise=depth_noise(args))
    twin = twin_scene(carve.occupied)
    surface = surface_mask(analytic_occupancy(scene, DEFAULT_GRID))
    scan_s = time.perf_counter() - t0
    twin_hc = HostChecker(robot, twin)
    twin_valid = lambda q: bool(twin_hc.is_valid(np.asarray(q, np.float64)))  # noqa: E731
    q_start, q_mid, q_target, draws = _cycle(robot, scene, regions, twin_valid, args.seed)
    voxels = carved_voxels(carve, n_max=model.cfg.encoder.num_points)
    legs = [(q_start, q_mid), (q_mid, q_target), (q_target, q_start)]
    paths, valid, plan_s = [], [], []
    key = jax.random.key(args.seed)
    for i, (a, b) in enumerate(legs):
        t = time.perf_counter()
        res = plan(robot, twin, a, b, model=model, cfg=cfg, guide=guide, key=jax.random.fold_in(key, i),
                   voxels=voxels, check="all")
        plan_s.append(time.perf_counter() - t)
        if res.samples is None:
            raise PlanningError(f"leg {i}: {res.status.value}: {res.message}")
        paths.append(res.samples.paths)
        valid.append(res.samples.valid)
        print(f"[pipeline] leg {i}: {int(res.samples.valid.sum())}/{len(res.samples.valid)} samples valid on the twin "
              f"({plan_s[-1]:.1f} s incl. compilation)", flush=True)
    return {"scene": json.dumps(scene.to_dict()), "twin": json.dumps(twin.to_dict()), "scan_q": np.stack(scan_qs),
            "cam_pos": np.array([c.position for c in cams]), "occupied": np.argwhere(carve.occupied).astype(np.int16),
            "num_surface": int(surface.sum()), "num_carved_surface": int((carve.occupied & surface).sum()),
            "num_carved": int(carve.occupied.sum()), "num_valid_px": carve.num_valid, "num_px": carve.num_rays,
            "cycle": np.stack([q_start, q_mid, q_target]), "draws": draws, "paths": np.stack(paths),
            "valid": np.stack(valid), "plan_s": np.array(plan_s), "scan_s": scan_s}


def execute_one(robot, m, paths_k: np.ndarray) -> dict:
    """Time-parameterise the three legs of one trajectory and execute them in physics."""
    from gadget_jax.sim.execution import execute
    from gadget_jax.sim.timing import concatenate, joint_limits, max_deviation, time_parameterise

    v_max, a_max = joint_limits(robot.name, robot.dof)
    legs = [time_parameterise(p, v_max, a_max) for p in paths_k]
    traj = concatenate(legs)
    t = time.perf_counter()
    ex = execute(m, robot, traj)
    return {"duration_s": traj.duration, "max_v_ratio": float(np.max(np.abs(traj.qd) / v_max)),
            "max_a_ratio": float(np.max(np.abs(traj.qdd) / a_max)),
            "max_deviation_rad": max(max_deviation(p, tr) for p, tr in zip(paths_k, legs, strict=True)),
            "contact": ex.contact, "num_contact_steps": ex.num_contact_steps,
            "first_contact_s": None if np.isnan(ex.first_contact_s) else ex.first_contact_s,
            "contact_obstacles": list(ex.contact_obstacles), "max_penetration_m": ex.max_penetration,
            "tracking_error_max_rad": ex.tracking_error_max, "tracking_error_rms_rad": ex.tracking_error_rms,
            "tcp_error_max_m": ex.tcp_error_max, "final_error_rad": ex.final_error,
            "sim_wall_s": time.perf_counter() - t}


def draw(png: pathlib.Path, robot, data: dict, records: list[dict], title: str) -> None:
    """3 panels: the true scene and the scan cameras; the twin; the executed TCP traces on the true scene."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.plotting import draw_scene, draw_voxels, set_equal_aspect
    from gadget_jax.perception.voxels import DEFAULT_GRID
    from gadget_jax.robot.arm import fk_tcp
    from gadget_jax.scene.files import parse_scene

    scene, twin = parse_scene(json.loads(str(data["scene"]))), parse_scene(json.loads(str(data["twin"])))
    tcp = jax.jit(jax.vmap(lambda q: fk_tcp(robot, q)[0]))
    pts = np.asarray(data["occupied"])
    centre = pts.mean(0) * DEFAULT_GRID.voxel_size + DEFAULT_GRID.origin if len(pts) else np.zeros(3)
    lo, hi = np.array([-0.8, -0.8, -0.3]), np.array([0.8, 0.8, 1.1])
    fig = plt.figure(figsize=(15, 5.6))
    ax1 = fig.add_subplot(1, 3, 1, projection="3d")
    draw_scene(ax1, scene)
    cp = np.asarray(data["cam_pos"])
    ax1.scatter(cp[:, 0], cp[:, 1], cp[:, 2], c="k", marker="^", s=30, label="EE camera (FK)")
    for c in cp:
        ax1.plot(*np.stack([c, centre]).T, color="k", linewidth=0.4, alpha=0.5)
    ax1.legend(fontsize=7, loc="upper left")
    ax1.set_title(f"true scene, {len(cp)} scan poses", fontsize=9)
    ax2 = fig.add_subplot(1, 3, 2, projection="3d")
    draw_scene(ax2, twin, color="tab:green", alpha=0.25)
    ax2.set_title(f"twin: {len(twin.obstacles)} boxes from {int(data['num_carved'])} carved voxels\n"
                  f"({int(data['num_carved_surface'])}/{int(data['num_surface'])} true surface voxels seen)", fontsize=9)
    ax3 = fig.add_subplot(1, 3, 3, projection="3d")
    draw_scene(ax3, scene, alpha=0.15)
    paths = np.asarray(data["paths"])
    for r in records:
        k = r["index"]
        full = np.concatenate(list(paths[:, k]))
        t = np.asarray(tcp(full))
        ax3.plot(t[:, 0], t[:, 1], t[:, 2], color="tab:red" if r["contact"] else "tab:green", linewidth=0.7, alpha=0.7)
    ax3.set_title("executed TCP traces on the true scene (green no contact, red contact)", fontsize=9)
    for ax in (ax1, ax2, ax3):
        set_equal_aspect(ax, lo, hi)
    draw_voxels(ax2, pts * DEFAULT_GRID.voxel_size + DEFAULT_GRID.origin + DEFAULT_GRID.voxel_size / 2,
                DEFAULT_GRID.voxel_size, alpha=0.15)
    fig.suptitle(title, fontsize=10)
    fig.subplots_adjust(left=0.01, right=0.99, bottom=0.03, top=0.86, wspace=0.05)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(png)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="bin", choices=("bin", "shelf"))
    ap.add_argument("--scene-seed", type=int, default=0)
    ap.add_argument("--out", type=pathlib.Path, default=OUT)
    ap.add_argument("--fresh", action="store_true", help="discard plan.npz and the execution records")
    ap.add_argument("--no-noise", action="store_true",
                    help="scan clean depth images (default: a RealSense D435's depth noise, gadget_jax.perception.noise)")
    add_sampler_args(ap)
    ap.set_defaults(num_samples=50)
    args = ap.parse_args(argv)
    model = load_model_or_exit(args.checkpoint)
    import jax

    from experiments.demo import CPU_CBF_STEPS, CPU_STEPS
    from experiments.eval import append_record, devices_record, read_records
    from gadget_jax.robot.arm import load_robot
    from gadget_jax.scene.files import parse_scene
    from gadget_jax.sim.execution import execution_model

    if jax.default_backend() == "cpu" and args.num_steps is None:
        args.num_steps, args.cbf_last_steps = CPU_STEPS, CPU_CBF_STEPS
    robot = load_robot("panda")
    cfg, guide = sampler_from_args(args, model)
    config = {"family": args.family, "scene_seed": args.scene_seed, "seed": args.seed, "checkpoint": args.checkpoint,
              **settings_dict(cfg, guide)}
    if not args.no_noise:  # a clean run keeps the configuration (and config id) of the runs before the noise model
        config["depth_noise"] = noise_record(args)
    cid = hashlib.sha256(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    plan_file, rec_file = out / "plan.npz", out / "executions.jsonl"
    if args.fresh:
        for f in (plan_file, rec_file):
            f.unlink(missing_ok=True)
    if not plan_file.exists() and read_records(rec_file):  # the executions would be summarised against another plan
        raise GadgetError(f"{plan_file} is missing, but {rec_file} holds executions of it: restore it (a committed "
                          f"study's plan.npz is held by a commit: results/README.md) or use --fresh")
    try:
        data = dict(np.load(plan_file, allow_pickle=False)) if plan_file.exists() else None
        if data is not None and str(data["config_id"]) != cid:
            raise GadgetError(f"{plan_file} was made with another configuration ({data['config_id']} != {cid}); "
                              f"use --fresh or another --out")
        if data is None:
            data = scan_and_plan(args, robot, model, cfg, guide)
            data["config_id"] = cid
            tmp = out / ".plan.tmp.npz"
            np.savez_compressed(tmp, **data)
            tmp.replace(plan_file)
        valid = np.asarray(data["valid"])
        planned = np.flatnonzero(valid.all(axis=0))
        done = read_records(rec_file, repair=True)
        if any(r.get("config_id") != cid for r in done):
            raise GadgetError(f"{rec_file} holds records of another configuration; use --fresh or another --out")
        have = {r["index"] for r in done}
        scene = parse_scene(json.loads(str(data["scene"])))
        m = execution_model(robot, scene)
        paths = np.asarray(data["paths"], np.float64)
        t0 = time.perf_counter()
        for n, k in enumerate(planned):
            if int(k) in have:
                continue
            rec = {"index": int(k), "config_id": cid, **execute_one(robot, m, paths[:, k])}
            append_record(rec_file, rec)
            if (n + 1) % 10 == 0 or n + 1 == len(planned):
                print(f"[pipeline] executed {n + 1}/{len(planned)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    except GadgetError as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 2
    records = sorted(read_records(rec_file), key=lambda r: r["index"])
    n_samples = valid.shape[1]
    free = [r for r in records if not r["contact"]]
    arr = lambda key: np.array([r[key] for r in records], float)  # noqa: E731
    dev = devices_record()
    device = (f"{dev['cpu_count']}-core {dev['cpu']} CPU" if dev["jax_backend"] == "cpu"
              else f"{dev['jax_devices'][0]} ({dev['jax_backend']})")
    twin = parse_scene(json.loads(str(data["twin"])))
    summary = {
        "command": "python -m experiments.studies.pipeline " + " ".join(sys.argv[1:] if argv is None else argv),
        "date": time.strftime("%Y-%m-%d", time.gmtime()), "device": device, "config": config, "config_id": cid,
        "scan": {"poses": int(len(data["scan_q"])), "pixels": int(data["num_px"]), "returns": int(data["num_valid_px"]),
                 "carved_voxels": int(data["num_carved"]), "true_surface_voxels": int(data["num_surface"]),
                 "true_surface_voxels_carved": int(data["num_carved_surface"]), "twin_boxes": len(twin.obstacles),
                 "scan_s": float(data["scan_s"]), "depth_noise": config.get("depth_noise", "off")},
        "cycle_draws": int(data["draws"]), "plan_s_per_leg": [float(x) for x in data["plan_s"]],
        "valid_per_leg": [int(v.sum()) for v in valid], "sampled": int(n_samples), "planned": int(len(planned)),
        "legs_solved_as_queries": int(valid.any(axis=1).sum()),
        "executed": len(records), "executed_without_contact": len(free),
        "tracking_error_max_rad": {"median": float(np.median(arr("tracking_error_max_rad"))) if records else None,
                                   "max": float(arr("tracking_error_max_rad").max()) if records else None},
        "tracking_error_rms_rad_median": float(np.median(arr("tracking_error_rms_rad"))) if records else None,
        "tcp_error_max_m": {"median": float(np.median(arr("tcp_error_max_m"))) if records else None,
                            "max": float(arr("tcp_error_max_m").max()) if records else None},
        "duration_s_median": float(np.median(arr("duration_s"))) if records else None,
        "max_v_ratio": float(arr("max_v_ratio").max()) if records else None,
        "max_a_ratio": float(arr("max_a_ratio").max()) if records else None,
        "max_penetration_m": float(arr("max_penetration_m").max()) if records else None,
        "paper": {"sampled": 50, "planned": 38, "executed_without_collision": 30, "robot": "Kinova Gen3 (real)"},
    }
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    s = summary
    table = "\n".join([
        f"# Scan -> twin -> plan -> execute ({args.family} scene seed {args.scene_seed}, Panda, MuJoCo physics)", "",
        f"Command: `{s['command']}`; {device}; {s['date']}; sampler {cfg.steps} steps, CBF at the last "
        f"{'all' if cfg.cbf_last_steps is None else cfg.cbf_last_steps}.", "",
        "| stage | value |", "| --- | --- |",
        f"| scan | {s['scan']['poses']} end-effector camera poses, {s['scan']['returns']} of {s['scan']['pixels']} pixels "
        f"returned, {s['scan']['carved_voxels']} voxels carved ({s['scan']['true_surface_voxels_carved']} of "
        f"{s['scan']['true_surface_voxels']} true surface voxels) |",
        f"| depth noise | {'off (clean images)' if args.no_noise else 'RealSense D435 model (gadget_jax.perception.noise)'} |",
        f"| twin | {s['scan']['twin_boxes']} merged boxes (MuJoCo box geoms) |",
        f"| valid samples per leg (on the twin) | {' / '.join(str(v) for v in s['valid_per_leg'])} of {n_samples} |",
        f"| planned (all 3 legs of sample k valid) | {s['planned']} of {n_samples} (paper: 38 of 50) |",
        f"| legs with a valid sample (plan() queries solved) | {s['legs_solved_as_queries']} of 3 |",
        f"| executed without contact (true scene, physics) | {s['executed_without_contact']} of {s['executed']} "
        f"(paper: 30 of 38) |",
        f"| tracking error, max over a trajectory [rad] | median {_f(s['tracking_error_max_rad']['median'], 4)}, "
        f"worst {_f(s['tracking_error_max_rad']['max'], 4)} |",
        f"| TCP tracking error [mm] | median of maxima {_f(s['tcp_error_max_m']['median'], 2, 1e3)}, worst "
        f"{_f(s['tcp_error_max_m']['max'], 2, 1e3)} |",
        f"| cycle duration [s] (median) | {_f(s['duration_s_median'], 2)} |",
        f"| peak qd / v_max, qdd / a_max (max over joints and time) | {_f(s['max_v_ratio'], 3)}, {_f(s['max_a_ratio'], 3)} |",
        f"| deepest contact [mm] | {_f(s['max_penetration_m'], 2, 1e3)} |", ""])
    atomic_write_text(out / "table.md", table)
    draw(out / "pipeline.png", robot, data, records,
         f"scan -> twin -> plan -> execute, {args.family} seed {args.scene_seed}: {s['planned']}/{n_samples} planned on "
         f"the twin, {s['executed_without_contact']}/{s['executed']} executed without contact (MuJoCo physics, true "
         f"scene); {device}")
    print(table)
    return 0


def _f(x, digits: int, scale: float = 1.0) -> str:
    return "-" if x is None else f"{x * scale:.{digits}f}"


if __name__ == "__main__":
    sys.exit(main())
