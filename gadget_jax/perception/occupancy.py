"""What the digital twin treats as an obstacle: its resolution, its occupancy rule and its unseen space.

A carve (`gadget_jax.perception.carving.carve`) leaves every voxel of the grid in one of three states: OCCUPIED
(a return fell in it), FREE (a ray crossed it completely before its return) or UNKNOWN (no ray crossed it:
inside an obstacle, in a shadow, out of every camera's view, or where the rays returned nothing). The twin is
the set of obstacle voxels `twin_occupancy` picks from it, by `TwinConfig`:

* ``voxel_size``: the twin's grid (`twin_grid`: the bounds of `DEFAULT_GRID`, rounded out to a whole number of
  voxels). Default `TWIN_VOXEL_SIZE` = 2 cm with rule ``"hits"`` and ``min_hits`` 2 (`TWIN_MIN_HITS`), chosen on
  the validation sets by the rule in docs/studies.md ("A twin fine enough for shelves", round 2: the rig's images
  with the D435 noise); the 3 cm grid the encoder was trained on inflates every obstacle by up to a voxel per face,
  which closes shelf compartments.
* ``rule``: which carved voxels are obstacles.
  ``"hits"``: every voxel holding >= ``min_hits`` returns (occupied wins over free: a hit lies on a surface).
  ``"log_odds"``: OctoMap's sensor model (Hornung et al. 2013, "OctoMap: an efficient probabilistic 3D
  mapping framework based on octrees", Autonomous Robots 34; the library's defaults p_hit = 0.7,
  p_miss = 0.4), integrated over the whole scan at once: a voxel with h returns that f rays crossed is an
  obstacle iff h >= ``min_hits`` and h logit(0.7) + f logit(0.4) > 0, i.e. h > 0.478 f. Noisy returns that
  land in front of a surface sit in voxels the other rays cross, and drop out; thin walls seen at grazing
  incidence can too.
* ``unknown``: what unseen space is. ``"free"`` (default, as MoveIt's occupancy maps treat it): only
  voxels with returns are obstacles; space no camera saw is free to plan through, so an obstacle no camera
  saw is not in the twin. ``"occupied"``: every UNKNOWN voxel inside the region of interest (``roi``; default
  the bounding box of the obstacle voxels) is an obstacle too: obstacle interiors, shadows and unseen
  pockets are closed, which is safe but can leave no free space around a goal the cameras only half see.

`fuse_close_scan` merges a close look (the end-effector camera at a few configurations around the goal) into the
rig's twin: the close camera's returns are obstacles, and a voxel of the rig's twin that the close camera saw through
(crossed by a close ray, with no close return in it or within ``guard`` voxels) is dropped. At 0.45 m the D435's
axial sigma is ~0.8 mm against the rig's 8-34 mm, so where the close camera looked its word wins.

`twin_voxel_sets` packs an occupancy as `plan` input: every obstacle voxel as the checked `VoxelSet` (the
checks, recovery and the certificate use all of them) and the encoder's `num_points` of them (the Morton
subsample, `occupancy_to_voxel_set`); voxels marked `target` (a grasp target's) stay in both as the set's target
voxels, which only the bodies ``allowed_contacts`` pairs with "target" may touch, and voxels marked `exclude` are
left out of both.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from gadget_jax.errors import ConfigurationError, SceneError
from gadget_jax.perception.carving import FREE, OCCUPIED, UNKNOWN, CarveResult, dilate
from gadget_jax.perception.sensed import capacity
from gadget_jax.perception.voxels import (
    DEFAULT_GRID,
    VoxelGrid,
    VoxelSet,
    analytic_occupancy,
    occupancy_to_voxel_set,
    true_indices,
)
from gadget_jax.scene.primitives import Scene

TWIN_VOXEL_SIZE = 0.02  # m: the twin's default resolution (module docstring)
TWIN_MIN_HITS = 2  # returns a default twin voxel needs (module docstring)
RULES = ("hits", "log_odds")
UNKNOWN_POLICIES = ("free", "occupied")
P_HIT, P_MISS = 0.7, 0.4  # OctoMap's default sensor model (module docstring)
TARGET_MARGIN = 0.02  # m: a grasp target's voxels grown by this before they leave the twin (`target_voxels`)


@dataclasses.dataclass(frozen=True)
class TwinConfig:
    """How a carve becomes the twin's obstacle voxels (module docstring).

    Attributes:
        voxel_size: the twin grid's edge, m (`twin_grid`).
        rule: "hits" or "log_odds".
        unknown: "free" or "occupied": what space no ray crossed is.
        min_hits: returns a voxel needs to be an obstacle (>= 1).

    Raises:
        ConfigurationError: an unknown rule or policy, a voxel size outside 5 mm - 10 cm, min_hits < 1.
    """

    voxel_size: float = TWIN_VOXEL_SIZE
    rule: str = "hits"
    unknown: str = "free"
    min_hits: int = TWIN_MIN_HITS

    def __post_init__(self):
        if not (isinstance(self.voxel_size, int | float) and math.isfinite(self.voxel_size)
                and 0.005 <= self.voxel_size <= 0.1):
            raise ConfigurationError(f"TwinConfig: voxel_size must be 0.005-0.1 m, got {self.voxel_size!r}")
        if self.rule not in RULES:
            raise ConfigurationError(f"TwinConfig: rule must be one of {RULES}, got {self.rule!r}")
        if self.unknown not in UNKNOWN_POLICIES:
            raise ConfigurationError(f"TwinConfig: unknown must be one of {UNKNOWN_POLICIES}, got {self.unknown!r}")
        if not (isinstance(self.min_hits, int) and not isinstance(self.min_hits, bool) and self.min_hits >= 1):
            raise ConfigurationError(f"TwinConfig: min_hits must be an int >= 1, got {self.min_hits!r}")


def twin_grid(voxel_size: float = TWIN_VOXEL_SIZE, base: VoxelGrid = DEFAULT_GRID) -> VoxelGrid:
    """The grid of `base`'s bounds at `voxel_size`: each bound rounded outwards to a whole number of voxels
    counted from the base's lower corner (so 1.5 cm shares the 3 cm grid's corner and every 3 cm voxel is 8 of
    its voxels)."""
    lo = np.asarray(base.lo, float)
    n = np.ceil((np.asarray(base.hi, float) - lo) / voxel_size - 1e-9)
    hi = lo + n * voxel_size
    return VoxelGrid(lo=tuple(float(v) for v in lo), hi=tuple(float(v) for v in hi), voxel_size=float(voxel_size))


def twin_occupancy(carve: CarveResult, cfg: TwinConfig = TwinConfig(),
                   roi: tuple[np.ndarray, np.ndarray] | None = None, grid: VoxelGrid | None = None) -> np.ndarray:
    """The twin's obstacle voxels of a carve (module docstring).

    Args:
        carve: a carve on the twin's grid.
        cfg: the rule and the unseen-space policy.
        roi: (lo (3,), hi (3,)) m, the region where ``unknown="occupied"`` closes unseen voxels; None: the
            bounding box of the obstacle voxels. Needs `grid`.
        grid: the carve's grid (for `roi` and ``unknown="occupied"``).

    Returns:
        (nx, ny, nz) bool.
    """
    hits, free = carve.hit_count, carve.free_count
    obstacle = hits >= cfg.min_hits
    if cfg.rule == "log_odds":
        l_hit, l_miss = math.log(P_HIT / (1 - P_HIT)), math.log(P_MISS / (1 - P_MISS))
        obstacle &= hits * l_hit + free * l_miss > 0
    if cfg.unknown == "occupied":
        if grid is None:
            raise ConfigurationError("twin_occupancy: unknown='occupied' needs the carve's grid")
        unknown = carve.state == UNKNOWN
        if roi is None:
            idx = true_indices(obstacle)
            if len(idx) == 0:
                return obstacle
            lo_i, hi_i = idx.min(0), idx.max(0) + 1
        else:
            lo_i = np.clip(np.floor((np.asarray(roi[0]) - grid.origin) / grid.voxel_size), 0, grid.shape).astype(int)
            hi_i = np.clip(np.ceil((np.asarray(roi[1]) - grid.origin) / grid.voxel_size), 0, grid.shape).astype(int)
        inside = np.zeros_like(obstacle)
        inside[lo_i[0]:hi_i[0], lo_i[1]:hi_i[1], lo_i[2]:hi_i[2]] = True
        obstacle = obstacle | (unknown & inside)
    return obstacle


def state_counts(carve: CarveResult) -> dict[str, int]:
    """Voxels of a carve per state (UNKNOWN, FREE, OCCUPIED), for the record."""
    return {"unknown": int(np.sum(carve.state == UNKNOWN)), "free": int(np.sum(carve.state == FREE)),
            "occupied": int(np.sum(carve.state == OCCUPIED))}


def twin_voxel_sets(occupied: np.ndarray, grid: VoxelGrid, num_encoder: int,
                    exclude: np.ndarray | None = None, target: np.ndarray | None = None) -> tuple[VoxelSet, VoxelSet]:
    """(every obstacle voxel, padded to `sensed.capacity`; the encoder's `num_encoder` of them) (module docstring).

    Args:
        occupied: (nx, ny, nz) bool obstacle voxels of `grid`.
        grid: the twin's grid.
        num_encoder: the encoder's point count.
        exclude: (nx, ny, nz) bool voxels left out of both (None: none).
        target: (nx, ny, nz) bool voxels marked as the grasp target's in both (`VoxelSet.target`: obstacles for
            every body but those ``allowed_contacts`` pairs with "target"); None: no target.
    """
    occ = occupied if exclude is None else occupied & ~exclude
    k = int(occ.sum())
    return (occupancy_to_voxel_set(occ, grid, capacity(k), target),
            occupancy_to_voxel_set(occ, grid, num_encoder, target))


def target_voxels(scene: Scene, names, grid: VoxelGrid, margin: float = TARGET_MARGIN) -> np.ndarray | None:
    """The voxels of the named obstacles (a grasp target the hand may touch), grown by `margin` (rounded up to
    whole voxels): the mask `twin_voxel_sets` marks as the target's (or leaves out). The obstacles' geometry stands for what a grasp pipeline
    knows of its target (its model and pose, or an instance mask of its points); growing it by ~the depth noise
    keeps the target's noisy returns out too. None: no names.

    Raises:
        SceneError: a name the scene does not have.
    """
    names = set(names)
    if not names:
        return None
    missing = names - set(scene.obstacle_names())
    if missing:
        raise SceneError(f"target_voxels: the scene has no obstacle {sorted(missing)}")
    target = Scene(tuple(o for o, n in zip(scene.obstacles, scene.obstacle_names(), strict=True) if n in names))
    return dilate(analytic_occupancy(target, grid), int(math.ceil(margin / grid.voxel_size - 1e-9)))



def fuse_close_scan(far: np.ndarray, close: CarveResult, guard: int = 1, min_hits: int = 1) -> np.ndarray:
    """The rig's twin `far` corrected by a close scan's carve on the same grid (module docstring).

    A voxel is an obstacle iff it holds >= `min_hits` close returns, or `far` holds it and the close scan did not
    see through it: no close ray crossed it, or a close return lies in it or within `guard` voxels
    (26-neighbourhood; it keeps the voxels a close ray only grazed beside a wall it saw).

    Args:
        far: (nx, ny, nz) bool, the rig's obstacle voxels (`twin_occupancy`).
        close: the close camera's carve on the same grid.
        guard: voxels around a close return in which `far` is kept (>= 0).
        min_hits: close returns a voxel needs to be an obstacle (>= 1).

    Raises:
        ConfigurationError: shapes that differ, guard < 0 or min_hits < 1.
    """
    far = np.asarray(far, bool)
    if far.shape != close.hit_count.shape:
        raise ConfigurationError(f"fuse_close_scan: the rig's twin has shape {far.shape} and the close carve "
                                 f"{close.hit_count.shape}: carve both on the same grid")
    if not (isinstance(guard, int | np.integer) and guard >= 0):
        raise ConfigurationError(f"fuse_close_scan: guard must be an int >= 0 voxels, got {guard!r}")
    if not (isinstance(min_hits, int | np.integer) and min_hits >= 1):
        raise ConfigurationError(f"fuse_close_scan: min_hits must be an int >= 1, got {min_hits!r}")
    returns = close.hit_count > 0
    seen_through = (close.free_count > 0) & ~dilate(returns, int(guard))
    return (close.hit_count >= min_hits) | (far & ~seen_through)


def refine_occupancy(occupied: np.ndarray, coarse: VoxelGrid, fine: VoxelGrid) -> np.ndarray:
    """`occupied` on `coarse` as the same union of cubes on `fine`: every coarse voxel becomes its k^3 children
    (k = coarse edge / fine edge, a whole number; the grids share their lower corner, as `twin_grid`'s do), cropped
    to the fine grid.

    Raises:
        ConfigurationError: the grids do not share their corner, or the edges are not a whole multiple.
    """
    k = coarse.voxel_size / fine.voxel_size
    if abs(k - round(k)) > 1e-6 or round(k) < 1 or not np.allclose(coarse.lo, fine.lo, atol=1e-9):
        raise ConfigurationError(f"refine_occupancy: need grids with one lower corner and a whole edge ratio, got "
                                 f"corners {coarse.lo} / {fine.lo} and edges {coarse.voxel_size} / {fine.voxel_size} m")
    k = int(round(k))
    up = np.asarray(occupied, bool).repeat(k, 0).repeat(k, 1).repeat(k, 2)
    out = np.zeros(fine.shape, bool)
    n = [min(a, b) for a, b in zip(up.shape, fine.shape, strict=True)]
    out[: n[0], : n[1], : n[2]] = up[: n[0], : n[1], : n[2]]
    return out


__all__ = ["P_HIT", "P_MISS", "RULES", "TARGET_MARGIN", "TWIN_MIN_HITS", "TWIN_VOXEL_SIZE", "UNKNOWN_POLICIES", "TwinConfig",
           "fuse_close_scan", "refine_occupancy", "state_counts", "target_voxels", "twin_grid", "twin_occupancy", "twin_voxel_sets"]
