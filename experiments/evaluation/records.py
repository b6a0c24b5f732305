"""Per-problem records: JSONL files appended and fsynced line by line, resumable; the returned paths of
the successes in a compressed sidecar beside each record file (for `experiments.audit`); configuration ids."""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import pathlib
import subprocess
from typing import Any

import numpy as np

from gadget_jax.check import metrics
from gadget_jax.errors import GadgetError


def read_records(path: pathlib.Path, repair: bool = False) -> list[dict[str, Any]]:
    """Records of a JSONL file; a torn last line (a kill mid-write) is dropped.

    Args:
        path: the file (missing = no records); a name ending in ``.gz`` is a gzip-compressed archive of
            one (records moved aside by ``--restart-stale``, packed record files), read but never written.
        repair: also fix the file for appending: cut a torn last line off, or end a complete last
            record that lacks its newline.

    Raises:
        GadgetError: a line that is not JSON before the last one (corruption, not a torn write), or
            ``repair`` of a compressed archive.
    """
    if not path.exists():
        return []
    compressed = path.name.endswith(".gz")
    if compressed and repair:
        raise GadgetError(f"{path}: compressed records are a read-only archive; gunzip it to append to it")
    data = gzip.decompress(path.read_bytes()) if compressed else path.read_bytes()
    records: list[dict[str, Any]] = []
    pos, torn, unterminated = 0, False, False
    while pos < len(data):
        nl = data.find(b"\n", pos)
        end = len(data) if nl < 0 else nl
        line = data[pos:end]
        if line.strip():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError as e:
                if data[end:].strip():
                    raise GadgetError(f"{path}: byte {pos} starts a line that is not JSON ({e}) and more lines "
                                      f"follow: the file is corrupt") from e
                torn = True
                break
        if nl < 0:
            unterminated = bool(line.strip())
            pos = len(data)
            break
        pos = nl + 1
    if repair and (torn or unterminated):
        with path.open("r+b") as f:
            if torn:
                f.truncate(pos)
            else:
                f.seek(0, os.SEEK_END)
                f.write(b"\n")
            f.flush()
            os.fsync(f.fileno())
    return records


def append_record(path: pathlib.Path, record: dict[str, Any]) -> None:
    """Append one record as a JSON line (non-finite floats as null), flushed and fsynced."""
    line = json.dumps(metrics.json_safe(record), separators=(",", ":"), allow_nan=False) + "\n"
    with path.open("a") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


LOCATION_KEYS = ("checkpoint_dir",)  # where a clone keeps its files, not what they hold: out of the id


def config_id(config: dict[str, Any]) -> str:
    """Short stable hash of a method's configuration (recorded in every record), without the
    location-only fields (`LOCATION_KEYS`): records resume in any clone of the repository."""
    return legacy_config_id({k: v for k, v in config.items() if k not in LOCATION_KEYS})


def legacy_config_id(config: dict[str, Any]) -> str:
    """The id of records made before fa9d964 (2026-12-16), which also hashed the absolute checkpoint folder;
    `run_method` still resumes those (in the clone that made them)."""
    return hashlib.sha256(json.dumps(metrics.json_safe(config), sort_keys=True).encode()).hexdigest()[:12]



def record_file(out_dir: pathlib.Path, method: str) -> pathlib.Path:
    """A method's record file in a folder: ``<method>.jsonl``, or its packed form ``<method>.jsonl.gz``
    where only that exists (`pack_records`)."""
    path = out_dir / f"{method}.jsonl"
    archived = out_dir / f"{method}.jsonl.gz"
    return archived if not path.exists() and archived.exists() else path


def pack_records(path: pathlib.Path) -> pathlib.Path:
    """Compress the record file ``<method>.jsonl`` into ``<method>.jsonl.gz`` beside it (gzip, mtime 0: the
    same records, the same bytes) and remove it; every reader goes through `record_file` and reads either,
    and `unpack_records` restores it before a run appends. An existing packed file is replaced only when
    the plain one holds all of its problems (e.g. records unpacked, extended elsewhere and copied back).
    Returns the packed file.

    Raises:
        GadgetError: not a ``.jsonl`` file, a corrupt one, or a packed file holding problems it lacks.
    """
    if not path.name.endswith(".jsonl"):
        raise GadgetError(f"{path}: not a .jsonl record file")
    plain = {r["index"] for r in read_records(path)}  # a corrupt file stays as it is, where it can be repaired
    packed = path.with_name(path.name + ".gz")
    lost = {r["index"] for r in read_records(packed)} - plain
    if lost:
        raise GadgetError(f"{packed} holds records of problems that {path.name} lacks (e.g. {min(lost)}); "
                          f"packing would lose them: merge the two first")
    move_aside(path, packed)
    return packed


def unpack_records(path: pathlib.Path) -> bool:
    """Before appending to ``<method>.jsonl``: where only its packed form ``<method>.jsonl.gz`` exists, write
    it back decompressed (whole, then renamed) and remove the packed file, so that a resumed run keeps every
    earlier record. Returns whether it unpacked."""
    packed = path.with_name(path.name + ".gz")
    if path.exists() or not packed.exists():
        return False
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(gzip.decompress(packed.read_bytes()))
    os.replace(tmp, path)
    packed.unlink()
    return True


def move_aside(path: pathlib.Path, aside: pathlib.Path) -> None:
    """Compress the record file ``path`` into ``aside`` (a ``.jsonl.gz`` name; written whole, then renamed)
    and remove ``path``: the records stay intact, readable by `read_records`."""
    tmp = aside.with_name(f".{aside.name}.tmp")
    tmp.write_bytes(gzip.compress(path.read_bytes(), mtime=0))
    os.replace(tmp, aside)
    path.unlink()


def load_method_records(out_dir: pathlib.Path, method: str, n: int) -> list[dict[str, Any]]:
    """The records of problems 0..n-1 (first record per index), sorted by index (from `record_file`)."""
    by_index: dict[int, dict] = {}
    for r in read_records(record_file(out_dir, method)):
        if r["index"] < n:
            by_index.setdefault(r["index"], r)
    return [by_index[i] for i in sorted(by_index)]




# ---------------------------------------------------------------------------------------------
# Path sidecars: <method>.paths.npz beside <method>.jsonl, one float32 (K, dof) array per successful
# record, keyed "i<problem index>"


def paths_file(records_path: pathlib.Path) -> pathlib.Path:
    """The sidecar of a record file: ``<method>.jsonl`` (or ``.jsonl.gz``) -> ``<method>.paths.npz``."""
    name = records_path.name
    suffix = next((x for x in (".jsonl.gz", ".jsonl") if name.endswith(x)), None)
    stem = name[: -len(suffix)] if suffix else records_path.stem
    return records_path.with_name(f"{stem}.paths.npz")


def read_paths(path: pathlib.Path) -> dict[int, np.ndarray]:
    """The paths of a sidecar by problem index: the sealed copy (`sealed_paths`) updated by the file in the
    tree (a missing file and no seal: none).

    Raises:
        GadgetError: a file that is not a readable npz of ``i<index>`` arrays, or a sealed sidecar whose
            commit this clone cannot read.
    """
    out = sealed_paths(path)
    if not path.exists():
        return out
    try:
        with np.load(path) as z:
            return out | {int(k[1:]): np.asarray(z[k]) for k in z.files}
    except (OSError, ValueError, KeyError) as e:
        raise GadgetError(f"{path}: not a path sidecar (npz of i<index> arrays): {e}") from e


# Sealed sidecars: the path sidecars of finished record sets leave the tree (they are audit evidence only, and
# the tree must fit beside the wheels on a device machine); results/SEALED.json names the commit that holds
# each, and `read_paths` reads them from there with `git show`.
SEAL_MANIFEST = pathlib.Path("results") / "SEALED.json"


def _repository_root(path: pathlib.Path) -> pathlib.Path | None:
    for d in path.resolve().parents:
        if (d / ".git").exists():
            return d
    return None


def sealed_paths(path: pathlib.Path) -> dict[int, np.ndarray]:
    """The paths of a sidecar sealed at a commit (results/SEALED.json of the repository the path lies in):
    the latest seal that lists it; none when the path is outside a repository or not sealed."""
    root = _repository_root(path)
    if root is None or not (root / SEAL_MANIFEST).exists():
        return {}
    rel = path.resolve().relative_to(root).as_posix()
    seals = json.loads((root / SEAL_MANIFEST).read_text())["seals"]
    commit = next((s["commit"] for s in reversed(seals) if rel in s["files"]), None)
    if commit is None:
        return {}
    try:
        blob = subprocess.run(["git", "-C", str(root), "show", f"{commit}:{rel}"], capture_output=True,
                              check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise GadgetError(f"{rel}: sealed at commit {commit} ({SEAL_MANIFEST}), which this clone cannot read "
                          f"(a shallow clone? `git fetch --unshallow`): {e}") from e
    with np.load(io.BytesIO(blob)) as z:
        return {int(k[1:]): np.asarray(z[k]) for k in z.files}


def seal_sidecars(root: pathlib.Path, commit: str, files: list[str]) -> None:
    """Add a seal to results/SEALED.json: `files` (paths relative to `root`) are read from `commit` from now on."""
    manifest = root / SEAL_MANIFEST
    seals = json.loads(manifest.read_text())["seals"] if manifest.exists() else []
    seals.append({"commit": commit, "files": sorted(files)})
    manifest.write_text(json.dumps({"about": "path sidecars held by a commit, read by experiments.evaluation.records."
                                              "read_paths (git show COMMIT:FILE)", "seals": seals}, indent=1) + "\n")


def write_paths(path: pathlib.Path, paths: dict[int, np.ndarray]) -> None:
    """Write a sidecar atomically (a temporary file beside it, fsynced, then renamed)."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with tmp.open("wb") as f:
        np.savez_compressed(f, **{f"i{i}": np.asarray(paths[i], np.float32) for i in sorted(paths)})
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
