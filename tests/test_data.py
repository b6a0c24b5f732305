"""Shard loading and deterministic batching (on synthetic shards from tests/synthetic.py)."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic import synthetic_arrays, write_synthetic_shards

from gadget_jax.errors import ConfigurationError
from gadget_jax.model.config import PANDA_Q_LIMITS
from gadget_jax.model.data import Batcher, DatasetError, batch_indices, check_dataset, epoch_permutation, load_shards


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return write_synthetic_shards(tmp_path_factory.mktemp("shards"), num_shards=3, scenes_per_shard=4, per_scene=2)


def test_load_stacks_shards_with_global_scene_index(folder):
    ds = load_shards(folder)
    assert (ds.num_examples, ds.horizon, ds.dof, ds.num_points, ds.num_shards) == (24, 16, 7, 64, 3)
    assert ds.voxels.shape == (12, 64, 3) and ds.voxel_mask.dtype == bool
    # row i of shard k points at scene (k * 4 + local index): its voxels equal the shard's own
    for k in range(3):
        with np.load(folder / f"shard_{k:05d}.npz") as z:
            rows = slice(8 * k, 8 * (k + 1))
            np.testing.assert_array_equal(ds.paths[rows], z["paths"])
            np.testing.assert_array_equal(ds.voxels[ds.scene_index[rows]], z["voxels"][z["scene_index"]])
            np.testing.assert_array_equal(ds.voxel_mask[ds.scene_index[rows]], z["voxel_mask"][z["scene_index"]])
    np.testing.assert_array_equal(ds.paths[:, 0], ds.q_start)
    np.testing.assert_array_equal(ds.paths[:, -1], ds.q_goal)
    check_dataset(ds, 16, 7, 64, np.asarray(PANDA_Q_LIMITS))


def test_several_folders_stack_in_order(folder, tmp_path):
    """A dataset plus a top-up folder: the second folder's rows follow the first's, and its scene indices
    point past the first folder's scenes at its own voxels; an empty folder in the list is an error."""
    more = write_synthetic_shards(tmp_path / "more", num_shards=2, scenes_per_shard=3, per_scene=1, seed=7)
    one, two = load_shards(folder), load_shards(more)
    both = load_shards([folder, more])
    assert (both.num_examples, both.num_shards) == (one.num_examples + two.num_examples, 5)
    np.testing.assert_array_equal(both.paths, np.concatenate([one.paths, two.paths]))
    np.testing.assert_array_equal(both.voxels[both.scene_index], np.concatenate(
        [one.voxels[one.scene_index], two.voxels[two.scene_index]]))
    assert both.scene_index[one.num_examples:].min() >= one.voxels.shape[0]
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no shard_.*empty"):
        load_shards([folder, tmp_path / "empty"])


def test_batches_are_a_function_of_seed_and_step(folder):
    ds = load_shards(folder)
    M, B = ds.num_examples, 10
    # each epoch is a permutation; consecutive batches walk the stream across epoch boundaries
    stream = np.concatenate([batch_indices(M, B, 7, s) for s in range(12)])  # 120 = 5 epochs
    for e in range(5):
        np.testing.assert_array_equal(np.sort(stream[e * M:(e + 1) * M]), np.arange(M))
        np.testing.assert_array_equal(stream[e * M:(e + 1) * M], epoch_permutation(M, 7, e))
    assert not np.array_equal(epoch_permutation(M, 7, 0), epoch_permutation(M, 7, 1))
    assert not np.array_equal(batch_indices(M, B, 8, 0), batch_indices(M, B, 7, 0))
    # the cached Batcher agrees, in any query order (as after a resume)
    b = Batcher(ds, B, 7)
    for s in (5, 0, 11, 3):
        np.testing.assert_array_equal(b.indices(s), batch_indices(M, B, 7, s))
    batch = b.get(3)
    idx = batch_indices(M, B, 7, 3)
    np.testing.assert_array_equal(batch.paths, ds.paths[idx])
    np.testing.assert_array_equal(batch.points, ds.voxels[ds.scene_index[idx]])
    assert batch.mask.shape == (B, 64) and batch.q_start.shape == (B, 7)
    # process slices (multi-host) tile the global batch
    parts = [b.get(3, p, 2).paths for p in range(2)]
    np.testing.assert_array_equal(np.concatenate(parts), batch.paths)
    with pytest.raises(ConfigurationError, match="divisible"):
        b.get(3, 0, 3)


def test_batch_larger_than_dataset(folder):
    ds = load_shards(folder)
    idx = batch_indices(ds.num_examples, 50, 0, 1)
    assert idx.shape == (50,) and idx.max() < ds.num_examples


def test_bad_folders_raise(tmp_path):
    with pytest.raises(DatasetError, match="no shard_"):
        load_shards(tmp_path)
    rng = np.random.default_rng(0)
    a = synthetic_arrays(rng, 2, 1, 16, 64, np.asarray(PANDA_Q_LIMITS))
    np.savez(tmp_path / "shard_00000.npz", **{k: v for k, v in a.items() if k != "voxel_mask"})
    with pytest.raises(DatasetError, match="missing arrays.*voxel_mask"):
        load_shards(tmp_path)
    bad = dict(a, scene_index=np.array([0, 5], np.int32))
    np.savez(tmp_path / "shard_00000.npz", **bad)
    with pytest.raises(DatasetError, match="scene_index out of range"):
        load_shards(tmp_path)
    np.savez(tmp_path / "shard_00000.npz", **a)
    np.savez(tmp_path / "shard_00001.npz", **synthetic_arrays(rng, 2, 1, 32, 64, np.asarray(PANDA_Q_LIMITS)))
    with pytest.raises(DatasetError, match="differ"):
        load_shards(tmp_path)
    (tmp_path / "shard_00001.npz").write_bytes(b"not a zip file")
    with pytest.raises(DatasetError, match="cannot read"):
        load_shards(tmp_path)


def test_check_dataset_rejects_other_model_or_robot(folder):
    ds = load_shards(folder)
    with pytest.raises(ConfigurationError, match="T = 16"):
        check_dataset(ds, 64, 7, 64, np.asarray(PANDA_Q_LIMITS))
    narrow = np.asarray(PANDA_Q_LIMITS) * 0.5
    with pytest.raises(ConfigurationError, match="outside the model's limits"):
        check_dataset(ds, 16, 7, 64, narrow)
