"""Perception cost and quality on this machine: `bench_perception()` -> dict (printed too).

Per scene family, over `num_scenes` generated scenes (seeds 0..num_scenes-1) and the default rig
(9 cameras, 320 x 240) and grid (3 cm):

* ``carve_s``: median wall time per scene of the whole perception path: building the MuJoCo
  model (`ray_model`), ray casting every camera (`render_rig`, `mj_multiRay` on the CPU) and
  carving (`carve`); ``render_s`` and ``carve_only_s`` are the medians of the last two.
* ``analytic_s``: median time per scene of `scene_voxels`, the analytic training-set path
  (voxelisation + surface + `VoxelSet` packing); best of 3 repeats per scene.
* ``recovery`` / ``false_occupancy``: worst (min / max) over the scenes, noise-free, as in the tests.

Run: `python -m experiments.bench.perception [--num-scenes 5]`.
"""

from __future__ import annotations

import argparse
import statistics
import time

from gadget_jax.perception.cameras import DEFAULT_RIG, ray_model, render_rig
from gadget_jax.perception.carving import carve, carving_metrics, visible_surface
from gadget_jax.perception.voxels import DEFAULT_GRID, analytic_occupancy, scene_voxels, surface_mask
from gadget_jax.robot.arm import load_robot
from gadget_jax.scene.generate import FAMILIES, generate_scene


def bench_family(robot, family: str, num_scenes: int) -> dict[str, float]:
    """Timings and carving quality over seeds 0..num_scenes-1 of one family."""
    total, render, carving, analytic, rec, false = [], [], [], [], [], []
    for seed in range(num_scenes):
        scene = generate_scene(family, seed)
        tm = time.perf_counter()
        m, d = ray_model(robot, scene)
        t0 = time.perf_counter()
        depths = render_rig(m, d, DEFAULT_RIG)
        t1 = time.perf_counter()
        result = carve(depths, DEFAULT_RIG.cameras, DEFAULT_GRID)
        t2 = time.perf_counter()
        total.append(t2 - tm)
        render.append(t1 - t0)
        carving.append(t2 - t1)
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            scene_voxels(scene, DEFAULT_GRID)
            best = min(best, time.perf_counter() - t0)
        analytic.append(best)
        occupied = analytic_occupancy(scene, DEFAULT_GRID)
        metrics = carving_metrics(result.occupied, occupied,
                                  visible_surface(m, d, DEFAULT_RIG, DEFAULT_GRID, surface_mask(occupied)))
        rec.append(metrics.recovery)
        false.append(metrics.false_occupancy)
    med = statistics.median
    return {"carve_s": med(total), "render_s": med(render),
            "carve_only_s": med(carving), "analytic_s": med(analytic), "recovery_min": min(rec),
            "false_occupancy_max": max(false), "num_scenes": float(num_scenes)}


def bench_perception(num_scenes: int = 5, robot_name: str = "panda") -> dict[str, dict[str, float]]:
    """`bench_family` for every family; returns {family: {metric: value}} and prints a table."""
    robot = load_robot(robot_name)
    out = {family: bench_family(robot, family, num_scenes) for family in FAMILIES}
    print(f"perception (CPU, {len(DEFAULT_RIG.cameras)} cameras {DEFAULT_RIG.cameras[0].width}x"
          f"{DEFAULT_RIG.cameras[0].height}, {DEFAULT_GRID.voxel_size * 100:.0f} cm grid {DEFAULT_GRID.shape}, "
          f"{num_scenes} scenes per family; medians per scene)")
    for family, r in out.items():
        print(f"  {family:8s} carve {r['carve_s'] * 1e3:7.1f} ms (render {r['render_s'] * 1e3:6.1f} + carve "
              f"{r['carve_only_s'] * 1e3:6.1f})  analytic scene_voxels {r['analytic_s'] * 1e3:6.2f} ms  "
              f"recovery >= {r['recovery_min']:.4f}  false occupancy <= {r['false_occupancy_max']:.4f}")
    return out


def bench_voxelize(num_problems: int = 20, repeats: int = 5) -> dict[str, dict[str, float]]:
    """`plan`'s voxelize stage (`scene_voxels` of a Scene at the encoder's 1,024 points) on the first `num_problems`
    validation scenes of each of `experiments.bench.plan`'s families: per family the median over its scenes of each
    scene's best of `repeats` (after one warm call), ms; and the median over all scenes. The validation sets only."""
    from experiments.bench.plan import FAMILIES as PLAN_FAMILIES
    from experiments.bench.plan import _problems

    def best_ms(scene) -> float:
        scene_voxels(scene, DEFAULT_GRID, 1024)
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            scene_voxels(scene, DEFAULT_GRID, 1024)
            ts.append(time.perf_counter() - t0)
        return 1e3 * min(ts)

    out, every = {}, []
    for fam in PLAN_FAMILIES:
        ms = [best_ms(p.scene) for *_, p in _problems([fam], num_problems, "val")]
        every += ms
        out[fam] = {"median_ms": statistics.median(ms), "max_ms": max(ms), "scenes": len(ms)}
    out["all"] = {"median_ms": statistics.median(every), "max_ms": max(every), "scenes": len(every)}
    print(f"voxelize (scene_voxels, 1,024 points; best of {repeats} a scene, medians): "
          + ", ".join(f"{k} {v['median_ms']:.2f} ms" for k, v in out.items()))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--num-scenes", type=int, default=5)
    ap.add_argument("--robot", default="panda")
    args = ap.parse_args(argv)
    bench_perception(args.num_scenes, args.robot)


if __name__ == "__main__":
    main()
