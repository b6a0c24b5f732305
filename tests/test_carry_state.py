"""experiments.carry_state: a returned study state keeps its records in the carried archive and its path sidecars
here, merged by problem index, and assembles back into the folder the audit reads."""

from __future__ import annotations

import gzip
import json
import pathlib
import tarfile

import numpy as np
import pytest

from experiments.carry_state import StateError, assemble, keep
from experiments.evaluation.records import read_paths, write_paths

REL = pathlib.Path("models/all/eval/panda_bin")


def _state(tmp: pathlib.Path, name: str, paths: dict[int, np.ndarray], aside: str | None = None) -> pathlib.Path:
    """A returned state.tgz: one record file with a record per path and its sidecar, and a log; with `aside`, also
    a record file of that name moved aside (run_method's restart_stale, restart_device)."""
    root = tmp / f"{name}_src"
    (root / REL).mkdir(parents=True)
    if aside:
        (root / REL / aside).write_bytes(gzip.compress(b'{"index": 0, "success": true}\n'))
    (root / REL / "gadget.jsonl").write_text("".join(json.dumps({"index": i, "success": True}) + "\n" for i in paths))
    write_paths(root / REL / "gadget.paths.npz", paths)
    (root / "logs").mkdir()
    (root / "logs" / "call.log").write_text(name)
    out = tmp / f"{name}.tgz"
    with tarfile.open(out, "w:gz") as tar:
        for p in root.iterdir():
            tar.add(p, arcname=p.name)
    return out


def _path(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(64, 7)).astype(np.float32)


def test_keep_moves_sidecars_out_of_the_carried_state_and_merges_calls(tmp_path):
    carry, kept = tmp_path / "carry", tmp_path / "paths"
    c1 = keep(_state(tmp_path, "one", {0: _path(0), 1: _path(1)}), carry, kept)
    assert c1 == {"sidecars": 1, "added": 2, "kept": 0, "set_aside": 0}
    with tarfile.open(carry / "state.tgz") as tar:
        names = tar.getnames()
    assert any(n.endswith("gadget.jsonl") for n in names)
    assert not any(n.endswith(".paths.npz") for n in names)
    # the next call returns its new paths, and on a warm machine the old ones again (bit for bit)
    c2 = keep(_state(tmp_path, "two", {1: _path(1), 2: _path(2)}), carry, kept)
    assert c2 == {"sidecars": 1, "added": 1, "kept": 1, "set_aside": 0}
    merged = read_paths(kept / REL / "gadget.paths.npz")
    assert sorted(merged) == [0, 1, 2]
    for i in merged:
        np.testing.assert_array_equal(merged[i], _path(i))


def test_a_record_file_moved_aside_takes_its_kept_sidecar_along(tmp_path):
    """A call that restarted a family on another device (or configuration) returns the old records under a stale
    name and new paths that differ from the kept ones: the kept sidecar goes with the old records, once."""
    carry, kept = tmp_path / "carry", tmp_path / "paths"
    keep(_state(tmp_path, "one", {0: _path(0), 1: _path(1)}), carry, kept)
    stale = "gadget.nvidia_h100_gpu.stale.jsonl.gz"
    c2 = keep(_state(tmp_path, "two", {0: _path(7)}, aside=stale), carry, kept)
    assert c2 == {"sidecars": 1, "added": 1, "kept": 0, "set_aside": 1}
    old = read_paths(kept / REL / "gadget.nvidia_h100_gpu.stale.paths.npz")
    assert sorted(old) == [0, 1] and np.array_equal(old[1], _path(1))
    assert np.array_equal(read_paths(kept / REL / "gadget.paths.npz")[0], _path(7))
    # the next call carries the stale file back: nothing more moves, the new paths merge as before
    c3 = keep(_state(tmp_path, "three", {0: _path(7), 2: _path(2)}, aside=stale), carry, kept)
    assert c3 == {"sidecars": 1, "added": 1, "kept": 1, "set_aside": 0}
    assert sorted(read_paths(kept / REL / "gadget.paths.npz")) == [0, 2]


def test_keep_refuses_a_path_that_differs_from_the_kept_one(tmp_path):
    carry, kept = tmp_path / "carry", tmp_path / "paths"
    keep(_state(tmp_path, "one", {0: _path(0)}), carry, kept)
    before = (carry / "state.tgz").read_bytes()
    with pytest.raises(StateError, match=r"problems \[0\] differ"):
        keep(_state(tmp_path, "two", {0: _path(5)}), carry, kept)
    assert (carry / "state.tgz").read_bytes() == before  # the carried state is untouched
    np.testing.assert_array_equal(read_paths(kept / REL / "gadget.paths.npz")[0], _path(0))


def test_assemble_puts_the_sidecars_beside_their_records(tmp_path):
    carry, kept, out = tmp_path / "carry", tmp_path / "paths", tmp_path / "out"
    keep(_state(tmp_path, "one", {3: _path(3)}), carry, kept)
    keep(_state(tmp_path, "two", {4: _path(4)}), carry, kept)
    assert assemble(carry, kept, out) == 1
    assert (out / "logs" / "call.log").read_text() == "two"
    got = read_paths(out / REL / "gadget.paths.npz")
    assert sorted(got) == [3, 4]
    np.testing.assert_array_equal(got[4], _path(4))


def test_bad_inputs_are_typed_errors(tmp_path):
    bad = tmp_path / "bad.tgz"
    bad.write_bytes(b"not a tar")
    with pytest.raises(StateError, match="not a readable"):
        keep(bad, tmp_path / "carry", tmp_path / "paths")
    with pytest.raises(StateError, match="no state.tgz"):
        assemble(tmp_path / "nothing", tmp_path / "paths", tmp_path / "out")
