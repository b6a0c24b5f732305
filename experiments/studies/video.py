"""`make video`: a GADGET trajectory planned on the demo problem and executed in MuJoCo physics, as a GIF.

    MUJOCO_GL=osmesa python -m experiments.studies.video                # CPU machine with libosmesa6
    MUJOCO_GL=egl python -m experiments.studies.video                   # GPU machine
    python -m experiments.studies.video --renderer matplotlib           # the fallback that always works

The demo problem (`experiments.demo`: shelf scene ``--seed``, `sample_problem` goal in a compartment) is
planned with GADGET (on a CPU the demo's CPU sampler setting), the best path is time-parameterised within
the arm's limits (`gadget_jax.sim.timing`) and executed with position actuators in physics on the scene
(`gadget_jax.sim.execution`). Frames show the executed arm; the planned TCP path is drawn as a line of
markers. Rendering: MuJoCo's offscreen renderer (`gadget_jax.sim.render.render_frames`, the one behind
`gj.render_path`; the OpenGL back end is chosen by ``MUJOCO_GL``: ``egl`` on a GPU, ``osmesa`` on a CPU), or,
when it cannot start (a `RenderError`, or with ``--renderer matplotlib``), matplotlib 3-D frames of the
collision spheres. The output names the renderer
that ran (``<out>.json`` beside the GIF). GIFs are written with Pillow (no ffmpeg needed).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np

from experiments.plan import add_sampler_args, load_model_or_exit

OUT = pathlib.Path("docs/figures/studies/video_demo.gif")


def render_matplotlib(robot, scene, states: np.ndarray, tcp_path: np.ndarray, width: int, height: int) -> list[np.ndarray]:
    """The fallback: matplotlib 3-D frames of the scene, the arm's collision spheres and the planned TCP path."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.plotting import draw_scene, draw_spheres, set_equal_aspect
    from gadget_jax.robot.arm import fk_spheres

    spheres = jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))(np.asarray(states, np.float32))
    radii = np.asarray(robot.sphere_radius)
    frames = []
    for s in np.asarray(spheres):
        fig = plt.figure(figsize=(width / 80, height / 80), dpi=80)
        ax = fig.add_subplot(projection="3d")
        draw_scene(ax, scene)
        draw_spheres(ax, s, radii, alpha=0.6)
        ax.plot(tcp_path[:, 0], tcp_path[:, 1], tcp_path[:, 2], color="tab:green", linewidth=1.5)
        set_equal_aspect(ax, [-0.6, -0.8, -0.2], [1.0, 0.8, 1.2])
        ax.view_init(elev=25, azim=210)
        fig.tight_layout()
        fig.canvas.draw()
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
        plt.close(fig)
    return frames


def pipeline_video(args, argv) -> int:
    """`--pipeline FAMILY:INDEX`: the pipeline's query planned on the twin, executed and rendered on the true scene."""
    import os

    import gadget_jax as gj
    from experiments.bench.plan import _settings
    from experiments.studies.pipeline_families import PRESET, parser, plan_on_twin
    from gadget_jax.perception.occupancy import TwinConfig
    from gadget_jax.sim.execution import execute, execution_model
    from gadget_jax.sim.render import frame_states, path_camera, render_frames, tcp_positions, write_gif
    from gadget_jax.sim.timing import joint_limits, time_parameterise

    fam, _, index = args.pipeline.partition(":")
    robot, model = gj.load_robot("panda"), gj.load_model()
    cfg, guide, _ = _settings(model, PRESET)
    prob = gj.load_problems(f"data/testsets/panda_{fam}.json.gz")[int(index)]
    pargs = parser().parse_args([])  # the study's defaults, with this query's seed, noise and a budget for rendering
    pargs.seed, pargs.no_noise, pargs.num_points, pargs.time_budget = args.seed, args.no_noise, model.cfg.encoder.num_points, 600.0
    res, rec = plan_on_twin(robot, model, cfg, guide, prob, int(index), pargs, TwinConfig())
    if not res.success:
        print(f"error: {fam} {index} was not planned on the twin ({res.status.value}: {res.message})", file=sys.stderr)
        return 1
    traj = time_parameterise(res.path, *joint_limits(robot.name, robot.dof))
    m = execution_model(robot, prob.scene, allowed_contacts=prob.allowed_contacts)
    ex = execute(m, robot, traj, allowed_contacts=prob.allowed_contacts)
    states = frame_states(ex.t, ex.q, args.fps)
    hold = int(args.fps * 0.5)
    states = np.concatenate([states[:1].repeat(hold, 0), states, states[-1:].repeat(hold, 0)])
    tcp_path = tcp_positions(m, robot, traj.q)
    frames = render_frames(m, robot, states, path_camera(tcp_path), size=(args.width, args.height), markers=tcp_path)
    out = args.out if args.out != OUT else OUT.with_name(f"pipeline_{fam}_{index}.gif")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_gif(frames, out, args.fps, args.colors)
    info = {"command": "python -m experiments.studies.video " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "renderer": f"mujoco ({os.environ.get('MUJOCO_GL', 'default GL')})",
            "problem": prob.name, "depth_noise": None if args.no_noise else "D435", "twin": str(TwinConfig()), "twin_voxels": rec["twin_voxels"], "status": res.status.value,
            "source": res.source, "frames": len(frames), "fps": args.fps, "size": [args.width, args.height],
            "duration_s": traj.duration, "contact": ex.contact, "final_error_rad": ex.final_error,
            "tracking_error_max_rad": ex.tracking_error_max, "bytes": out.stat().st_size}
    out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"{out}: {len(frames)} frames, {info['bytes'] / 1e3:.0f} KB; {prob.name} planned on the twin "
          f"({res.source}), executed {'with' if ex.contact else 'without'} contact on the true scene")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=pathlib.Path, default=OUT, help="GIF path")
    ap.add_argument("--renderer", default="auto", choices=("auto", "mujoco", "matplotlib"),
                    help="auto: MuJoCo's renderer, matplotlib if it cannot start")
    ap.add_argument("--fps", type=float, default=12.0)
    ap.add_argument("--width", type=int, default=400)
    ap.add_argument("--height", type=int, default=300)
    ap.add_argument("--pipeline", default=None, metavar="FAMILY:INDEX",
                    help="render the scan -> twin -> plan -> execute query of experiments.studies.pipeline_families "
                         "(test problem INDEX of FAMILY, D435 noise, the twin's defaults) instead of the demo")
    ap.add_argument("--no-noise", action="store_true", help="with --pipeline: scan clean depth images")
    ap.add_argument("--colors", type=int, default=128, help="GIF palette size (fewer: a smaller file)")
    add_sampler_args(ap)
    args = ap.parse_args(argv)
    if args.pipeline is not None:
        return pipeline_video(args, argv)
    model = load_model_or_exit(args.checkpoint)
    import os

    import jax

    from experiments.demo import demo_problem
    from gadget_jax.errors import RenderError
    from gadget_jax.planning.plan import plan
    from gadget_jax.sim.execution import execute, execution_model
    from gadget_jax.sim.render import frame_states, path_camera, render_frames, tcp_positions, write_gif
    from gadget_jax.sim.timing import joint_limits, time_parameterise

    robot, pr, cfg, guide = demo_problem(args, model)
    scene = pr.scene
    res = plan(robot, scene, pr.q_start, pr.q_goal, model=model, cfg=cfg, guide=guide, key=jax.random.key(args.seed),
               check=args.check)
    if not res.success:
        print(f"error: the demo problem was not solved ({res.status.value}: {res.message}); nothing to render",
              file=sys.stderr)
        return 1
    traj = time_parameterise(res.path, *joint_limits(robot.name, robot.dof))
    m = execution_model(robot, scene)
    ex = execute(m, robot, traj)
    states = frame_states(ex.t, ex.q, args.fps)
    hold = int(args.fps * 0.75)  # rest at the start and the end for a moment
    states = np.concatenate([states[:1].repeat(hold, 0), states, states[-1:].repeat(hold, 0)])
    tcp_path = tcp_positions(m, robot, traj.q)
    used, why = args.renderer, ""
    t0 = time.perf_counter()
    frames = None
    if args.renderer in ("auto", "mujoco"):
        try:
            frames = render_frames(m, robot, states, path_camera(tcp_path), size=(args.width, args.height),
                                   markers=tcp_path)
            used = f"mujoco ({os.environ.get('MUJOCO_GL', 'default GL')})"
        except RenderError as e:  # no OpenGL back end (or a size over the offscreen buffer): fall back
            if args.renderer == "mujoco":
                raise
            why = f"{type(e).__name__}: {e}"
    if frames is None:
        frames = render_matplotlib(robot, scene, states, tcp_path, args.width, args.height)
        used = "matplotlib"
    render_s = time.perf_counter() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_gif(frames, args.out, args.fps, args.colors)
    info = {"command": "python -m experiments.studies.video " + " ".join(sys.argv[1:] if argv is None else argv),
            "date": time.strftime("%Y-%m-%d", time.gmtime()), "renderer": used, "fallback_reason": why or None,
            "frames": len(frames), "fps": args.fps, "size": [args.width, args.height], "render_s": render_s,
            "problem": f"demo shelf seed {args.seed}", "path_length_rad": res.path_length,
            "duration_s": traj.duration, "contact": ex.contact, "tracking_error_max_rad": ex.tracking_error_max,
            "tcp_error_max_m": ex.tcp_error_max, "bytes": args.out.stat().st_size,
            "sampler": {"steps": cfg.steps, "cbf_last_steps": cfg.cbf_last_steps, "samples": cfg.num_samples}}
    args.out.with_suffix(".json").write_text(json.dumps(info, indent=1))
    print(f"{args.out}: {len(frames)} frames, renderer {used}{' (fallback: ' + why + ')' if why else ''}, "
          f"{info['bytes'] / 1e6:.2f} MB; executed {'with' if ex.contact else 'without'} contact, tracking error "
          f"max {ex.tracking_error_max:.4f} rad")
    return 0


if __name__ == "__main__":
    sys.exit(main())
