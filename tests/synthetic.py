"""SYNTHETIC dataset shards for tests only (not robot data: nothing here is planned or collision-checked).

`write_synthetic_shards` writes `shard_XXXXX.npz` files in the format of docs/ARCHITECTURE.md
("Dataset shards"): smooth random trajectories between random start and goal configurations within
the given joint limits (a straight line plus a few low-frequency sine bumps, clipped to the limits),
and per-scene voxel "blobs" (Gaussian clusters of points, padded to N_max with a random fill count).
"""

from __future__ import annotations

import pathlib

import numpy as np

from gadget_jax.model.config import PANDA_Q_LIMITS


def synthetic_arrays(rng: np.random.Generator, num_scenes: int, per_scene: int, horizon: int, n_max: int,
                     q_limits: np.ndarray) -> dict[str, np.ndarray]:
    """One shard's arrays: M = num_scenes * per_scene trajectories (T = horizon) over K = num_scenes scenes."""
    lim = np.asarray(q_limits, np.float64)
    dof = lim.shape[0]
    lo, span = lim[:, 0], lim[:, 1] - lim[:, 0]
    M = num_scenes * per_scene
    inner = lambda u: lo + (0.1 + 0.8 * u) * span  # noqa: E731  (keep away from the limits)
    q_start, q_goal = inner(rng.uniform(size=(M, dof))), inner(rng.uniform(size=(M, dof)))
    s = np.linspace(0.0, 1.0, horizon)[None, :, None]  # (1, T, 1)
    line = q_start[:, None] + s * (q_goal - q_start)[:, None]
    bumps = sum(rng.normal(0.0, 0.05, (M, 1, dof)) * span * np.sin(k * np.pi * s) for k in (1, 2, 3))
    paths = np.clip(line + bumps, lim[:, 0], lim[:, 1])
    paths[:, 0], paths[:, -1] = q_start, q_goal  # exact ends, as the format requires
    voxels = np.zeros((num_scenes, n_max, 3))
    mask = np.zeros((num_scenes, n_max), bool)
    for k in range(num_scenes):
        n = int(rng.integers(n_max // 4, n_max + 1))
        centres = rng.uniform([0.2, -0.5, 0.0], [0.8, 0.5, 0.8], (3, 3))
        pts = centres[rng.integers(0, 3, n)] + rng.normal(0.0, 0.05, (n, 3))
        voxels[k, :n], mask[k, :n] = pts, True
    return {
        "paths": paths.astype(np.float32),
        "q_start": q_start.astype(np.float32),
        "q_goal": q_goal.astype(np.float32),
        "scene_index": np.repeat(np.arange(num_scenes, dtype=np.int32), per_scene),
        "voxels": voxels.astype(np.float32),
        "voxel_mask": mask,
        "scene_seed": np.arange(num_scenes, dtype=np.int64),
        "scene_json": np.array(["{\"synthetic\": true}"] * num_scenes),
        "plan_time": np.zeros(M, np.float32),
        "path_length": np.linalg.norm(np.diff(paths, axis=1), axis=-1).sum(1).astype(np.float32),
    }


def write_synthetic_shards(folder: str | pathlib.Path, num_shards: int = 2, scenes_per_shard: int = 4,
                           per_scene: int = 2, horizon: int = 16, n_max: int = 64,
                           q_limits: tuple[tuple[float, float], ...] = PANDA_Q_LIMITS, seed: int = 0) -> pathlib.Path:
    """Write `num_shards` synthetic shards into `folder` (created) and return it."""
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for k in range(num_shards):
        np.savez(folder / f"shard_{k:05d}.npz",
                 **synthetic_arrays(rng, scenes_per_shard, per_scene, horizon, n_max, np.asarray(q_limits)))
    return folder
