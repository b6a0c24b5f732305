"""Plan one problem with GADGET and write the path as JSON and a picture.

    python -m experiments.plan --robot panda --problem problem.json
    python -m experiments.plan --robot panda --problem data/testsets/panda_shelf.json --index 3 \
        --checkpoint checkpoints/gadget_panda --out plan.json --png plan.png --num-steps 20

`--problem` is a file in the foundation's problem format (`gadget_jax.scene.load_problems`: one
problem, a JSON list, or a folder); `--index` picks one. The JSON goes to `--out`, the picture to `--png`
(default: the JSON's path ending in .png; '' for none); without `--out` both go to $GADGET_OUT_DIR, or a
new temporary folder, never the working directory (`experiments.cli.output_file`); the last line printed
names them. The JSON output holds the status and
message, the best path (rad), start and goal, length, clearance, per-sample validity, timings, and
the sampler and guidance settings. Exit status: 0 on success, 1 when planning failed (status in the
JSON), 2 when the checkpoint is missing or the input is malformed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import numpy as np

from experiments.cli import compile_cache_folder, enable_compile_cache, output_file
from gadget_jax.check.samples import CHECK_MODES
from gadget_jax.errors import CheckpointError, GadgetError
from gadget_jax.planning.plan import DEFAULT_CHECKPOINT, GadgetModel, GadgetPlan, load_model, plan
from gadget_jax.robot.arm import Robot, fk_spheres, fk_tcp, load_robot
from gadget_jax.sampling.cbf import GuideParams
from gadget_jax.sampling.reverse import (
    RECOMMENDED_CBF_ITERS,
    RECOMMENDED_CBF_LAST_STEPS,
    RECOMMENDED_CBF_SUBSTEPS,
    RECOMMENDED_LAMBDA_CFG,
    SamplerConfig,
)
from gadget_jax.scene.files import Problem, check_problem, load_problems
from gadget_jax.scene.primitives import Scene


def load_model_or_exit(path: str | pathlib.Path) -> GadgetModel:
    """Load a checkpoint; on failure print why and how to get one, and exit with status 2."""
    try:
        return load_model(path)
    except CheckpointError as e:
        print(f"error: cannot load the GADGET checkpoint at {path}: {e}\n"
              "The shipped ones are checkpoints/gadget_panda and checkpoints/gadget_mixed; `make train` writes "
              "runs/train_small (pass it with --checkpoint).", file=sys.stderr)
        sys.exit(2)


def add_sampler_args(ap: argparse.ArgumentParser) -> None:
    """Sampler and guidance flags shared by the experiment scripts."""
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT), help="run or checkpoint directory")
    ap.add_argument("--num-samples", type=int, default=30)
    ap.add_argument("--num-steps", type=int, default=None, help="reverse steps (default: the K training steps)")
    ap.add_argument("--cbf-last-steps", type=last_steps_arg, default=RECOMMENDED_CBF_LAST_STEPS,
                    help=f"CBF only at the last N reverse steps, or 'all' (the paper; default {RECOMMENDED_CBF_LAST_STEPS}, "
                         f"chosen on the validation sets)")
    ap.add_argument("--cbf-iters", type=int, default=RECOMMENDED_CBF_ITERS,
                    help=f"CBF gradient iterations per step (default {RECOMMENDED_CBF_ITERS})")
    ap.add_argument("--cbf-substeps", type=int, default=RECOMMENDED_CBF_SUBSTEPS,
                    help=f"barrier states per path segment (default {RECOMMENDED_CBF_SUBSTEPS}; 1 = the waypoints only, the paper)")
    g = GuideParams.create()
    ap.add_argument("--lambda-cfg", type=float, default=RECOMMENDED_LAMBDA_CFG,
                    help=f"classifier-free guidance weight (default {RECOMMENDED_LAMBDA_CFG}: the conditional "
                         f"prediction alone, chosen on the validation sets; the unconditional pass is skipped at 0)")
    ap.add_argument("--lambda-cbf", type=float, default=float(g.lambda_cbf))
    ap.add_argument("--eps", type=float, default=float(g.eps), help="CBF safety margin, m")
    ap.add_argument("--alpha-cbf", type=float, default=float(g.alpha_cbf))
    ap.add_argument("--max-step", type=float, default=float(g.max_step),
                    help="trust region of the CBF step per waypoint, normalised units (inf = off)")
    ap.add_argument("--lambda-self", type=float, default=float(g.lambda_self),
                    help="self-collision barrier weight, voxel pairs per self pair (default 0 = off, the paper)")
    ap.add_argument("--eps-self", type=float, default=float(g.eps_self), help="its margin, m")
    ap.add_argument("--end-taper", type=float, default=float(g.end_taper),
                    help="waypoints over which the barrier relaxes to the start's and goal's own clearance "
                         "(default 0 = off, the paper)")
    ap.add_argument("--smooth-width", type=float, default=float(g.smooth_width),
                    help="spread each waypoint's CBF step over neighbours, decay length in waypoints (default 0 = off)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--settings", default=None,
                    help="a preset JSON (experiments/presets/*.json, the eval settings): its sampler and guidance fields "
                         "replace these defaults; flags given as well win")
    ap.add_argument("--check", default="all", choices=CHECK_MODES,
                    help="verify every sample (all), stop once the shortest free one is known (shortest: faster on "
                         "a CPU), or verify every sample in one jitted call (device: for GPUs)")


# eval settings field -> the sampler flag's destination (the other fields are the benchmark's, not plan's)
SETTINGS_FLAGS = {"samples": "num_samples", "steps": "num_steps", "seed": "seed", "lambda_cfg": "lambda_cfg",
                  "lambda_cbf": "lambda_cbf", "eps": "eps", "alpha_cbf": "alpha_cbf", "max_step": "max_step",
                  "lambda_self": "lambda_self", "eps_self": "eps_self", "end_taper": "end_taper",
                  "smooth_width": "smooth_width", "cbf_iters": "cbf_iters", "cbf_substeps": "cbf_substeps",
                  "cbf_last_steps": "cbf_last_steps"}


def parse_sampler_args(ap: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """`ap.parse_args(argv)` where a ``--settings`` preset first replaces the sampler flags' defaults (validated
    as eval settings: an unknown field is a `ConfigurationError`); a value of null keeps the flag's default."""
    from experiments.evaluation.settings import EvalSettings, apply_settings_file

    pre, _ = ap.parse_known_args(argv)
    if pre.settings:
        given = apply_settings_file(EvalSettings(), pathlib.Path(pre.settings))
        defaults = {dest: getattr(given, name) for name, dest in SETTINGS_FLAGS.items()
                    if getattr(given, name) is not None or name in ("steps", "cbf_last_steps")}
        ap.set_defaults(**defaults)
    return ap.parse_args(argv)


def last_steps_arg(text: str) -> int | None:
    """argparse type of --cbf-last-steps: a non-negative integer, or 'all' (None: every step)."""
    if text == "all":
        return None
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer or 'all', got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer or 'all', got {v}")
    return v


def sampler_from_args(args: argparse.Namespace, model: GadgetModel) -> tuple[SamplerConfig, GuideParams]:
    cfg = SamplerConfig(model=model.cfg, num_samples=args.num_samples, num_steps=args.num_steps,
                        cbf_last_steps=args.cbf_last_steps, cbf_iters=args.cbf_iters, cbf_substeps=args.cbf_substeps,
                        cond_only=args.lambda_cfg == 0.0)  # CFG weight 0: skip the unconditional pass
    guide = GuideParams.create(lambda_cfg=args.lambda_cfg, lambda_cbf=args.lambda_cbf, eps=args.eps,
                               alpha_cbf=args.alpha_cbf, max_step=args.max_step, lambda_self=args.lambda_self,
                               eps_self=args.eps_self, end_taper=args.end_taper, smooth_width=args.smooth_width)
    return cfg, guide


def settings_dict(cfg: SamplerConfig, guide: GuideParams) -> dict:
    d = dataclasses.asdict(cfg)
    d.pop("model")
    return {"sampler": d, "guide": guide.values()}


def plan_to_dict(res: GadgetPlan) -> dict:
    """A JSON-ready summary of a `GadgetPlan` (best path and per-sample statistics)."""
    lst = lambda a: None if a is None else np.asarray(a, float).tolist()  # noqa: E731
    s = res.samples
    out = {"status": res.status.value, "success": res.success, "message": res.message, "path": lst(res.path),
           "q_start": lst(res.q_start), "q_goal": lst(res.q_goal),
           "path_length": None if np.isnan(res.path_length) else res.path_length,
           "clearance": None if not np.isfinite(res.clearance) else res.clearance, "source": res.source,
           "certified_clearance": None if not np.isfinite(res.certified_clearance) else res.certified_clearance,
           "timings": res.timings}
    if s is not None:
        out["samples"] = {"num": int(len(s.valid)), "num_valid": int(s.valid.sum()), "best": s.best,
                          "valid": s.valid.tolist(), "path_length": s.path_length.tolist(),
                          "min_clearance": s.min_clearance.tolist(),
                          "collision_intensity": s.collision_intensity.tolist()}
    return out


def draw_plan(path_png: str | pathlib.Path, robot: Robot, scene: Scene, res: GadgetPlan, title: str,
              num_poses: int = 6) -> None:
    """Write a 3-D picture: the scene, the arm's collision spheres at `num_poses` configurations along
    the path (start orange to goal red), the TCP trace of the best path and of the other samples."""
    import jax
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.plotting import draw_scene, draw_spheres, set_equal_aspect

    fig = plt.figure(figsize=(8, 7))
    ax = fig.add_subplot(projection="3d")
    draw_scene(ax, scene)
    spheres = jax.jit(jax.vmap(lambda q: fk_spheres(robot, q)))
    tcp = jax.jit(jax.vmap(lambda q: fk_tcp(robot, q)[0]))
    radii = np.asarray(robot.sphere_radius)
    if res.samples is not None:
        for k, p in enumerate(res.samples.paths):
            if k != res.samples.best:
                t = np.asarray(tcp(p))
                ax.plot(t[:, 0], t[:, 1], t[:, 2], color="tab:green" if res.samples.valid[k] else "tab:gray",
                        linewidth=0.6, alpha=0.5)
    path = res.path if res.path is not None else np.stack([res.q_start] + ([res.q_goal] if res.q_goal is not None else []))
    idx = np.unique(np.linspace(0, len(path) - 1, min(num_poses, len(path))).round().astype(int))
    cmap = plt.get_cmap("autumn_r")
    for n, k in enumerate(idx):
        draw_spheres(ax, np.asarray(spheres(path[k:k + 1]))[0], radii, color=cmap(0.3 + 0.7 * n / max(len(idx) - 1, 1)),
                     alpha=0.35)
    t = np.asarray(tcp(path))
    ax.plot(t[:, 0], t[:, 1], t[:, 2], color="k", linewidth=2.0)
    set_equal_aspect(ax, [-0.8, -0.8, -0.2], [0.8, 0.8, 1.2])
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path_png, dpi=110)
    plt.close(fig)


def summary_line(name: str, res: GadgetPlan, time_s: float) -> str:
    n = "-" if res.samples is None else f"{int(res.samples.valid.sum())}/{len(res.samples.valid)} valid"
    return (f"{name}: {res.status.value} ({n}), time {time_s * 1e3:.0f} ms, path length "
            f"{res.path_length:.3f} rad, clearance {res.clearance * 100:.1f} cm (certified "
            f"{res.certified_clearance * 1000:.2f} mm between the checked states)")


def pick_problem(path: str, index: int) -> Problem:
    problems = load_problems(path)
    if not 0 <= index < len(problems):
        raise GadgetError(f"--index {index}: {path} holds {len(problems)} problems")
    return problems[index]


def plan_outputs(out: str | None, png: str | None) -> tuple[pathlib.Path, pathlib.Path | None]:
    """(JSON path, picture path or None) for `--out` and `--png`: `--out`, else plan.json in the default output
    folder (`experiments.cli.output_file`); `--png`, else the JSON's path ending in .png; `--png ''`: no picture."""
    json_path = output_file(out, "plan.json", "plan")
    if png == "":
        return json_path, None
    return json_path, output_file(png, "plan.png", "plan") if png is not None else json_path.with_suffix(".png")


def main(argv: list[str] | None = None) -> int:
    enable_compile_cache()  # compile once per machine (GADGET_COMPILE_CACHE=off: never)
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default=None, help="robot name or MJCF (default: the problem's)")
    ap.add_argument("--problem", required=True, help="problem JSON (one, a list, or a folder)")
    ap.add_argument("--index", type=int, default=0, help="which problem of a list")
    ap.add_argument("--out", default=None,
                    help="the plan as JSON (default: plan.json in $GADGET_OUT_DIR or a new temporary folder)")
    ap.add_argument("--png", default=None, help="picture (default: the --out path ending in .png; '' for none)")
    ap.add_argument("--goal-pose", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QW", "QX", "QY", "QZ"),
                    help="plan to this TCP pose (base frame, m; unit quaternion) instead of the problem's q_goal")
    add_sampler_args(ap)
    args = parse_sampler_args(ap, argv)
    try:
        pr = pick_problem(args.problem, args.index)
        robot = load_robot(args.robot or pr.robot)
    except GadgetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if robot.name != pr.robot:
        print(f"warning: the problem is for {pr.robot}, planning for {robot.name}", file=sys.stderr)
    else:
        try:
            check_problem(robot, pr, args.problem)
        except GadgetError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    model = load_model_or_exit(args.checkpoint)
    cfg, guide = sampler_from_args(args, model)
    import jax

    cache = compile_cache_folder()
    print(f"planning {pr.name or args.problem} with {robot.name}: the first call compiles the sampler and the checker "
          f"({'cached in ' + str(cache) if cache else 'compile cache off'}) ...", file=sys.stderr, flush=True)
    def once() -> GadgetPlan:
        goal = {"goal_pose": args.goal_pose} if args.goal_pose is not None else {"q_goal": pr.q_goal}
        return plan(robot, pr.scene, pr.q_start, model=model, cfg=cfg, guide=guide, key=jax.random.key(args.seed),
                    allowed_contacts=pr.allowed_contacts, check=args.check, **goal)

    try:
        res = once()
        # the same query again, compiled: its time is the plan's, the difference is what compiling cost
        warm_s = once().timings["total_s"]
    except GadgetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = {"robot": robot.name, "problem": pr.name or args.problem, "checkpoint": args.checkpoint,
           "devices": [str(d) for d in jax.devices()], **plan_to_dict(res), **settings_dict(cfg, guide),
           "warm_total_s": warm_s, "note": "timings: the first call (compilation included); warm_total_s: the same query "
                                              "again, compiled"}
    json_path, png_path = plan_outputs(args.out, args.png)
    json_path.write_text(json.dumps(out, indent=1))
    if png_path is not None:
        draw_plan(png_path, robot, pr.scene, res, summary_line(pr.name or "problem", res, res.timings["total_s"]))
    total = res.timings["total_s"]
    print(summary_line(pr.name or args.problem, res, warm_s) + f" (compiled; the first call took {total:.1f} s: "
          f"compiling {max(total - warm_s, 0.0):.1f} s) -> {json_path}"
          + (f", {png_path}" if png_path is not None else ""))
    return 0 if res.success else 1


if __name__ == "__main__":
    sys.exit(main())
