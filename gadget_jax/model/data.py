"""Host-side dataset: load trajectory shards (`shard_*.npz`, docs/ARCHITECTURE.md) and batch them.

This is I/O, not library math: arrays stay numpy on the host and batches are gathered there, then
placed on devices by the training script. The data order is a pure function of (seed, step): the
stream of examples is a fresh permutation per epoch, drawn from a numpy Generator seeded by
(seed, epoch), and step n takes stream positions [n B, (n + 1) B). Resuming at step n therefore
replays exactly the same batches as an uninterrupted run.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Callable, Sequence

import numpy as np

from gadget_jax.errors import ConfigurationError, GadgetError
from gadget_jax.model.train import Batch

REQUIRED_KEYS = ("paths", "q_start", "q_goal", "scene_index", "voxels", "voxel_mask")
# the family of a shard without a ``family`` array (single-family sets made before mixed sets, e.g. data/demo)
DEFAULT_SHARD_FAMILY = "spheres"


class DatasetError(GadgetError):
    """Missing, unreadable or malformed dataset shards; the message names the shard and array."""


@dataclasses.dataclass(frozen=True, eq=False)
class Dataset:
    """All shards of a folder, stacked (host numpy arrays; `scene_index` is global).

    Attributes:
        paths: (M, T, dof) float32, rad.
        q_start, q_goal: (M, dof) float32, rad.
        scene_index: (M,) int64 row of each trajectory's scene in `voxels`.
        voxels: (K, N_max, 3) float32 occupied-voxel centres, m (robot base frame).
        voxel_mask: (K, N_max) bool.
        num_shards: how many shard files were read.
    """

    paths: np.ndarray
    q_start: np.ndarray
    q_goal: np.ndarray
    scene_index: np.ndarray
    voxels: np.ndarray
    voxel_mask: np.ndarray
    num_shards: int

    @property
    def num_examples(self) -> int:
        return int(self.paths.shape[0])

    @property
    def horizon(self) -> int:
        return int(self.paths.shape[1])

    @property
    def dof(self) -> int:
        return int(self.paths.shape[2])

    @property
    def num_points(self) -> int:
        return int(self.voxels.shape[1])


def load_shards(folder: str | os.PathLike | Sequence[str | os.PathLike]) -> Dataset:
    """Load and stack every `shard_*.npz` of `folder` (sorted by name), or of several folders in the order
    given (e.g. a dataset and a top-up generated with another `--seed-base`). An entry that is a file is
    taken as one shard (e.g. the training shards of a `leave_out` split).

    Raises:
        DatasetError: a folder without shards, an unreadable shard, a missing array, or inconsistent
            shapes (the message names the shard and the array).
    """
    files = shard_files(folder)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in REQUIRED_KEYS}
    num_scenes = 0
    ref = None
    for f in files:
        try:
            with np.load(f, allow_pickle=False) as z:
                arrs = {k: z[k] for k in REQUIRED_KEYS if k in z.files}
        except Exception as e:  # zipfile / OSError / ValueError from a truncated or foreign file
            raise DatasetError(f"{f}: cannot read shard ({e})") from e
        missing = [k for k in REQUIRED_KEYS if k not in arrs]
        if missing:
            raise DatasetError(f"{f}: missing arrays {missing} (need {REQUIRED_KEYS})")
        _check_shard(f, arrs)
        shapes = (arrs["paths"].shape[1:], arrs["voxels"].shape[1:])
        if ref is None:
            ref = (f, shapes)
        elif shapes != ref[1]:
            raise DatasetError(f"{f}: paths/voxels trailing shapes {shapes} differ from {ref[0].name}'s {ref[1]}")
        for k in REQUIRED_KEYS:
            parts[k].append(arrs[k])
        parts["scene_index"][-1] = arrs["scene_index"].astype(np.int64) + num_scenes
        num_scenes += arrs["voxels"].shape[0]
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return Dataset(
        paths=cat["paths"].astype(np.float32), q_start=cat["q_start"].astype(np.float32),
        q_goal=cat["q_goal"].astype(np.float32), scene_index=cat["scene_index"],
        voxels=cat["voxels"].astype(np.float32), voxel_mask=cat["voxel_mask"].astype(bool), num_shards=len(files))


def _check_shard(f: pathlib.Path, a: dict[str, np.ndarray]) -> None:
    p = a["paths"]
    if p.ndim != 3 or p.shape[0] == 0:
        raise DatasetError(f"{f}: paths must be (M > 0, T, dof), got {p.shape}")
    M, _, dof = p.shape
    for k in ("q_start", "q_goal"):
        if a[k].shape != (M, dof):
            raise DatasetError(f"{f}: {k} must be {(M, dof)} to match paths {p.shape}, got {a[k].shape}")
    if a["scene_index"].shape != (M,) or not np.issubdtype(a["scene_index"].dtype, np.integer):
        raise DatasetError(f"{f}: scene_index must be ({M},) integer, got {a['scene_index'].shape} "
                           f"{a['scene_index'].dtype}")
    v, vm = a["voxels"], a["voxel_mask"]
    if v.ndim != 3 or v.shape[2] != 3 or vm.shape != v.shape[:2]:
        raise DatasetError(f"{f}: voxels must be (K, N_max, 3) and voxel_mask (K, N_max), got {v.shape} and {vm.shape}")
    si = a["scene_index"]
    if si.min() < 0 or si.max() >= v.shape[0]:
        raise DatasetError(f"{f}: scene_index out of range [0, {v.shape[0]}) (min {si.min()}, max {si.max()})")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v[vm]))):
        raise DatasetError(f"{f}: non-finite values in paths or in unmasked voxels")


def check_dataset(ds: Dataset, horizon: int, dof: int, num_points: int, q_limits: np.ndarray,
                  tol: float = 1e-3) -> None:
    """Check a dataset against a model's shapes and joint limits.

    Raises:
        ConfigurationError: T, dof or N_max differ from the model's, or a waypoint is outside the joint
            limits by more than `tol` rad (a dataset for another robot).
    """
    if (ds.horizon, ds.dof, ds.num_points) != (horizon, dof, num_points):
        raise ConfigurationError(
            f"dataset has T = {ds.horizon}, dof = {ds.dof}, N_max = {ds.num_points}; the model expects "
            f"T = {horizon}, dof = {dof}, N_max = {num_points}")
    lim = np.asarray(q_limits, np.float64)
    lo = ds.paths.min(axis=(0, 1)) < lim[:, 0] - tol
    hi = ds.paths.max(axis=(0, 1)) > lim[:, 1] + tol
    if np.any(lo | hi):
        j = int(np.argmax(lo | hi))
        raise ConfigurationError(
            f"dataset joint {j} spans [{ds.paths[..., j].min():.4f}, {ds.paths[..., j].max():.4f}] rad, outside the "
            f"model's limits [{lim[j, 0]:.4f}, {lim[j, 1]:.4f}] (wrong robot?)")


def shard_files(folders: str | os.PathLike | Sequence[str | os.PathLike]) -> list[pathlib.Path]:
    """The shards `load_shards` would read, in its order (a folder's `shard_*.npz` sorted by name, a file as itself).

    Raises:
        DatasetError: no folder given, or one without shards.
    """
    entries = [folders] if isinstance(folders, str | os.PathLike) else list(folders)
    if not entries:
        raise DatasetError("no dataset folder given")
    out = []
    for d in map(pathlib.Path, entries):
        found = [d] if d.is_file() else sorted(d.glob("shard_*.npz"))
        if not found:
            raise DatasetError(f"no shard_*.npz files in {d} (generate a dataset first, e.g. `make data`)")
        out += found
    return out


def shard_family(path: str | os.PathLike) -> str:
    """The scene family of a shard: its ``family`` array (every shard of a mixed set holds one family,
    `experiments.data.make_data`), else `DEFAULT_SHARD_FAMILY` (single-family sets made before mixed sets).

    Raises:
        DatasetError: an unreadable shard, or a ``family`` that is not one name.
    """
    try:
        with np.load(path, allow_pickle=False) as z:
            if "family" not in z.files:
                return DEFAULT_SHARD_FAMILY
            fam = z["family"]
    except Exception as e:  # zipfile / OSError / ValueError from a truncated or foreign file
        raise DatasetError(f"{path}: cannot read shard ({e})") from e
    if fam.shape != () or fam.dtype.kind != "U" or not str(fam):
        raise DatasetError(f"{path}: family must be one non-empty name, got {fam!r}")
    return str(fam)


@dataclasses.dataclass(frozen=True)
class FamilySplit:
    """A leave-family-out split of a set of shards (`leave_out`).

    Attributes:
        held_out: the families left out (empty: every family trains).
        train: the shards of every other family, in `load_shards` order.
        excluded: the shards of the held-out families.
        families: (family, number of training shards) per training family, in order of first appearance.
    """

    held_out: tuple[str, ...]
    train: tuple[pathlib.Path, ...]
    excluded: tuple[pathlib.Path, ...]
    families: tuple[tuple[str, int], ...]


def leave_out(folders: str | os.PathLike | Sequence[str | os.PathLike], held_out: Sequence[str],
              shards_per_family: int | None = None) -> FamilySplit:
    """Split shards by scene family: the training shards hold no scene of a held-out family.

    A shard holds the scenes of one family (its ``family`` array, `shard_family`), so leaving out whole
    shards leaves out every scene of the family. With `shards_per_family`, every family first keeps only
    its first that many shards (in `load_shards` order), so that the splits of one set of folders train
    on the same shards of every family they share, and the all-families split (``held_out=()``) on all of
    them.

    Raises:
        DatasetError: no shards; a held-out family with no shard in the data (nothing would be held out:
            the message lists the families present); no training shard left; `shards_per_family` < 1.
    """
    if shards_per_family is not None and shards_per_family < 1:
        raise DatasetError(f"shards_per_family must be >= 1 or None, got {shards_per_family}")
    held = tuple(dict.fromkeys(held_out))
    kept: list[tuple[pathlib.Path, str]] = []
    count: dict[str, int] = {}
    for f in shard_files(folders):
        fam = shard_family(f)
        if shards_per_family is None or count.get(fam, 0) < shards_per_family:
            kept.append((f, fam))
            count[fam] = count.get(fam, 0) + 1
    absent = [h for h in held if h not in count]
    if absent:
        raise DatasetError(f"held-out families {absent} have no shard in the data, so nothing would be held out "
                           f"(families present: {', '.join(count)})")
    train = tuple(f for f, fam in kept if fam not in held)
    if not train:
        raise DatasetError(f"leaving out {list(held)} leaves no training shard (families present: {', '.join(count)})")
    return FamilySplit(held_out=held, train=train, excluded=tuple(f for f, fam in kept if fam in held),
                       families=tuple((fam, n) for fam, n in count.items() if fam not in held))


def epoch_permutation(num_examples: int, seed: int, epoch: int) -> np.ndarray:
    """The example order of one epoch, (num_examples,) int64, a function of (seed, epoch) only."""
    return np.random.Generator(np.random.PCG64([seed, epoch])).permutation(num_examples)


def batch_indices(num_examples: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Example indices (batch_size,) of global batch `step`: stream positions [step B, (step + 1) B)."""
    return _stream_indices(num_examples, batch_size, step, lambda e: epoch_permutation(num_examples, seed, e))


def _stream_indices(num_examples: int, batch_size: int, step: int,
                    perm_of_epoch: Callable[[int], np.ndarray]) -> np.ndarray:
    pos = step * batch_size + np.arange(batch_size, dtype=np.int64)
    epochs, within = np.divmod(pos, num_examples)
    out = np.empty(batch_size, np.int64)
    for e in np.unique(epochs):  # at most a few epochs (several if batch_size > num_examples)
        sel = epochs == e
        out[sel] = perm_of_epoch(int(e))[within[sel]]
    return out


class Batcher:
    """Deterministic batches of a `Dataset` by step number (caches the current epochs' permutations).

    Args:
        ds: the dataset.
        batch_size: global batch size B.
        seed: data-order seed.
    """

    def __init__(self, ds: Dataset, batch_size: int, seed: int) -> None:
        self.ds, self.batch_size, self.seed = ds, batch_size, seed
        self._perms: dict[int, np.ndarray] = {}

    def _perm(self, epoch: int) -> np.ndarray:
        if epoch not in self._perms:
            if len(self._perms) >= 2:
                self._perms.pop(min(self._perms))
            self._perms[epoch] = epoch_permutation(self.ds.num_examples, self.seed, epoch)
        return self._perms[epoch]

    def indices(self, step: int) -> np.ndarray:
        """Same as `batch_indices(M, B, seed, step)`, with cached permutations."""
        return _stream_indices(self.ds.num_examples, self.batch_size, step, self._perm)

    def get(self, step: int, process_index: int = 0, process_count: int = 1) -> Batch:
        """This process's slice of global batch `step`, as a `Batch` of host numpy arrays.

        With several processes (multi-host), process p gets rows [p B / P, (p + 1) B / P).
        """
        idx = self.indices(step)
        if self.batch_size % process_count:
            raise ConfigurationError(f"batch size {self.batch_size} is not divisible by {process_count} processes")
        n = self.batch_size // process_count
        idx = idx[process_index * n:(process_index + 1) * n]
        scene = self.ds.scene_index[idx]
        return Batch(paths=self.ds.paths[idx], q_start=self.ds.q_start[idx], q_goal=self.ds.q_goal[idx],
                     points=self.ds.voxels[scene], mask=self.ds.voxel_mask[scene])
