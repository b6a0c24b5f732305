"""Matplotlib 3-D drawing helpers for scenes, robot collision spheres and voxels (no algorithms).

Every helper draws into a given ``Axes3D`` (``fig.add_subplot(projection="3d")``) and returns it.
Use a non-interactive backend (``matplotlib.use("Agg")``) in scripts.
"""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from gadget_jax.scene.arrays import quat_to_mat_np
from gadget_jax.scene.primitives import Box, Cylinder, Scene, Sphere

OBSTACLE_COLOR = "tab:blue"
ROBOT_COLOR = "tab:orange"
VOXEL_COLOR = "tab:green"

# the 6 faces of the unit cube [-1, 1]^3 as corner indices (corner k has bits (x, y, z) of k)
_CUBE_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))
_CUBE_CORNERS = np.array([[(k >> 2) & 1, (k >> 1) & 1, k & 1] for k in range(8)], float) * 2 - 1


def _sphere_mesh(centre: np.ndarray, radius: float, n: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n + 1), np.linspace(0, np.pi, n // 2 + 1))
    return (centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
            centre[2] + radius * np.cos(v))


def draw_box(ax: Axes, position, quaternion, half_extents, color: str = OBSTACLE_COLOR,
             alpha: float = 0.3) -> Axes:
    """Draw an oriented box as 6 shaded faces with dark edges.

    Args:
        ax: a 3-D axes.
        position: (3,) centre, m.
        quaternion: (4,) [w, x, y, z] world-from-box.
        half_extents: (3,) half sizes, m.
        color: face colour.
        alpha: face opacity.
    """
    corners = np.asarray(position) + (_CUBE_CORNERS * np.asarray(half_extents)) @ quat_to_mat_np(quaternion).T
    faces = [corners[list(f)] for f in _CUBE_FACES]
    ax.add_collection3d(Poly3DCollection(faces, facecolors=color, edgecolors="k", linewidths=0.3, alpha=alpha))
    return ax


def draw_cylinder(ax: Axes, position, quaternion, radius: float, half_length: float,
                  color: str = OBSTACLE_COLOR, alpha: float = 0.3, n: int = 24) -> Axes:
    """Draw a cylinder (axis = local z) as a shaded side surface with its two rims."""
    rot = quat_to_mat_np(quaternion)
    a = np.linspace(0, 2 * np.pi, n + 1)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a), np.zeros_like(a)], -1)  # (n+1, 3)
    rims = [np.asarray(position) + (ring + [0.0, 0.0, s * half_length]) @ rot.T for s in (-1.0, 1.0)]
    xs, ys, zs = (np.stack([rims[0][:, k], rims[1][:, k]]) for k in range(3))
    ax.plot_surface(xs, ys, zs, color=color, alpha=alpha, linewidth=0)
    for rim in rims:
        ax.plot(rim[:, 0], rim[:, 1], rim[:, 2], color="k", linewidth=0.3)
        ax.add_collection3d(Poly3DCollection([rim], facecolors=color, alpha=alpha))
    return ax


def draw_scene(ax: Axes, scene: Scene, color: str = OBSTACLE_COLOR, alpha: float = 0.3) -> Axes:
    """Draw every obstacle of a scene: spheres as surfaces, boxes as faces, cylinders as surfaces."""
    for o in scene.obstacles:
        if isinstance(o, Sphere):
            ax.plot_surface(*_sphere_mesh(np.asarray(o.position), o.radius), color=color, alpha=alpha, linewidth=0)
        elif isinstance(o, Box):
            draw_box(ax, o.position, o.quaternion, o.half_extents, color, alpha)
        elif isinstance(o, Cylinder):
            draw_cylinder(ax, o.position, o.quaternion, o.radius, o.half_length, color, alpha)
    return ax


def draw_spheres(ax: Axes, centres, radii, color: str = ROBOT_COLOR, alpha: float = 0.5) -> Axes:
    """Draw spheres, e.g. a robot's collision spheres from `gadget_jax.robot.fk_spheres`.

    Args:
        ax: a 3-D axes.
        centres: (S, 3) centres, m.
        radii: (S,) radii, m.
        color: surface colour.
        alpha: opacity.
    """
    for c, r in zip(np.asarray(centres, float), np.asarray(radii, float), strict=True):
        ax.plot_surface(*_sphere_mesh(c, float(r), 8), color=color, alpha=alpha, linewidth=0)
    return ax


def draw_voxels(ax: Axes, points, size: float, color: str = VOXEL_COLOR, alpha: float = 0.6) -> Axes:
    """Draw occupied voxel centres (N, 3) as square markers roughly `size` (m) across."""
    p = np.asarray(points, float).reshape(-1, 3)
    ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=max(1.0, 2000.0 * size), marker="s", c=color, alpha=alpha,
               depthshade=True)
    return ax


def set_equal_aspect(ax: Axes, lo, hi) -> Axes:
    """Fix the view box to [lo, hi] (each (3,), m) with equal scaling on all axes."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(hi - lo)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    return ax


def plot_eval_bars(summary: dict, png, title: str | None = None) -> None:
    """Grouped bars of SR (with its 95 % Wilson interval) and CI per environment and method, from an
    eval summary (``results/eval/summary_<robot>.json``), each bar labelled with its own n.

    Methods can hold different numbers of records per environment (a partial run), so the title
    does not state one n: every bar carries the n of the records it aggregates, and the title gives
    the range per environment.

    Args:
        summary: the summary dict (``envs -> env -> methods -> method -> aggregate``).
        png: output path (written via a temporary file and a rename).
        title: figure title; default: robot, the n range per environment and the devices of the records.
    """
    import os
    import pathlib

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.evaluation.settings import LABELS, METHODS, PAPER

    png = pathlib.Path(png)
    envs = list(summary["envs"])
    methods = [m for m in METHODS if any(m in summary["envs"][e]["methods"] for e in envs)]
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), layout="constrained")
    width = 0.8 / max(1, len(methods))
    for ax, key, label in ((axes[0], "sr", "success rate SR [%] (95 % Wilson)"),
                           (axes[1], "ci", "collision intensity CI [%]")):
        for k, m in enumerate(methods):
            x = np.arange(len(envs)) + (k - (len(methods) - 1) / 2) * width
            aggs = [summary["envs"][e]["methods"].get(m, {}).get("aggregate", {}) for e in envs]
            vals = np.array([100 * a[key] if a.get(key) is not None else np.nan for a in aggs])
            bars = ax.bar(x, np.nan_to_num(vals), width, label=LABELS[m])
            if key == "sr":
                lo = np.array([100 * a["sr_ci95"][0] if a.get("sr_ci95") else np.nan for a in aggs])
                hi = np.array([100 * a["sr_ci95"][1] if a.get("sr_ci95") else np.nan for a in aggs])
                ax.errorbar(x, vals, yerr=[vals - lo, hi - vals], fmt="none", ecolor="k", elinewidth=0.7, capsize=2)
            for b, a in zip(bars, aggs, strict=True):
                if a.get("n"):
                    ax.text(b.get_x() + b.get_width() / 2, 1.0, f"n={a['n']}", rotation=90, ha="center", va="bottom",
                            fontsize=6, color="white" if b.get_height() > 25 else "k")
        if key == "sr" and summary["robot"] == "panda":
            for j, e in enumerate(envs):
                if e in PAPER:
                    ax.hlines(PAPER[e]["sr"], j - 0.45, j + 0.45, colors="k", linestyles="--", linewidth=1,
                              label="GADGET (paper)" if j == 0 else None)
        ax.set_xticks(np.arange(len(envs)), envs)
        ax.set(title=label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0, 105)
    fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=7)
    fig.suptitle(eval_bars_title(summary) if title is None else title, fontsize=9)
    tmp = png.with_name(f".{png.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, png)


def eval_bars_title(summary: dict) -> str:
    """The bar chart's title: robot, the n range of the records per environment, and the devices."""
    parts = []
    for e, env in summary["envs"].items():
        ns = sorted({a["aggregate"]["n"] for a in env["methods"].values() if a.get("aggregate", {}).get("n")})
        if ns:
            parts.append(f"{e} n = {ns[0]}" if len(ns) == 1 else f"{e} n = {ns[0]}-{ns[-1]}")
    devices = sorted({d for env in summary["envs"].values() for a in env["methods"].values()
                      for d in a.get("aggregate", {}).get("timed_on", [])})
    return (f"{summary['robot']}: first n test problems per environment and method (n on each bar; "
            f"{'; '.join(parts)})" + (f"\nrecords timed on {', '.join(devices)}" if devices else ""))


def main(argv: list[str] | None = None) -> int:
    """``python -m experiments.plotting bars SUMMARY.json PNG``: redraw an eval bar chart from its summary."""
    import argparse
    import json
    import pathlib

    ap = argparse.ArgumentParser(description="Redraw figures from committed results.")
    sub = ap.add_subparsers(dest="what", required=True)
    b = sub.add_parser("bars", help="the eval bar chart (SR, CI) from summary_<robot>.json, n on every bar")
    b.add_argument("summary", type=pathlib.Path)
    b.add_argument("png", type=pathlib.Path)
    a = ap.parse_args(argv)
    plot_eval_bars(json.loads(a.summary.read_text()), a.png)
    print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
