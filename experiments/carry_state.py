r"""A device study's state between calls: records travel, path sidecars stay here.

    python -m experiments.carry_state keep /work/.device/N/state.tgz --carry .carry/gen_state --paths .carry/gen_paths
    python -m experiments.carry_state assemble --carry .carry/gen_state --paths .carry/gen_paths --out results/generalize/gpu_loo

A study run in device calls (`experiments/device/generalize.sh`) brings back ``state.tgz``: the record files,
curves, splits and logs of every model, and the path sidecars (``<method>.paths.npz``, the returned path of every
success, which the audit re-checks). The next call carries the state back. The records are small, but the sidecars
grow by ~1.7 MB a family of 1,000 problems, and a call carries at most 64 MiB with the tree, the site, the data
pack and a checkpoint, so a full study's sidecars (~30 MB) cannot travel.

``keep`` splits a returned state: a record file the call moved aside (another configuration, or unfinished
records of another device) takes the sidecar kept here for its records along; every sidecar is merged into the ``--paths`` folder here (the union of the paths
by problem index; a problem whose path differs from the one kept stops it with a typed error, since a record is
written once), and the rest is written as ``--carry``/state.tgz without sidecars (atomically, replacing the one
there). On the machine, `experiments.evaluation.run.run_method` finds no sidecar, writes the new paths alone, and
drops none of the records (it keeps only paths of records in the JSONL file, and appends). ``assemble`` puts the
carried state and the merged sidecars together into one folder: the study's records as `experiments.audit` reads
them.
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import tarfile
import tempfile

import numpy as np

from experiments.cli import run_main
from experiments.evaluation.records import paths_file, read_paths, write_paths
from gadget_jax.errors import GadgetError

SIDECAR_SUFFIX = ".paths.npz"
STATE_NAME = "state.tgz"


class StateError(GadgetError):
    """A returned state that cannot be kept: not a readable archive, or a path that differs from the one kept."""


def _extract(archive: pathlib.Path, into: pathlib.Path) -> None:
    try:
        with tarfile.open(archive, "r:gz") as tar:
            tar.extractall(into, filter="data")
    except (OSError, tarfile.TarError) as e:
        raise StateError(f"{archive}: not a readable .tgz state ({e})") from e


def merge_sidecar(src: pathlib.Path, dst: pathlib.Path) -> tuple[int, int]:
    """Merge the paths of sidecar `src` into sidecar `dst` (created if missing). Returns (added, already kept).

    Raises:
        StateError: a problem index whose path in `src` is not bit for bit the one in `dst`.
    """
    new, kept = read_paths(src), read_paths(dst) if dst.exists() else {}
    clash = [i for i in new if i in kept and not np.array_equal(new[i], kept[i])]
    if clash:
        raise StateError(f"{src}: the paths of problems {clash[:5]} differ from those kept in {dst}; "
                         f"a record is written once, so these come from another run")
    added = [i for i in new if i not in kept]
    if added or not dst.exists():
        dst.parent.mkdir(parents=True, exist_ok=True)
        write_paths(dst, kept | new)
    return len(added), len(new) - len(added)


def _write_tgz(folder: pathlib.Path, out: pathlib.Path) -> None:
    tmp = out.with_name(f".{out.name}.tmp")
    with tarfile.open(tmp, "w:gz") as tar:
        for p in sorted(folder.iterdir()):
            tar.add(p, arcname=p.name)
    tmp.replace(out)


def _members(archive: pathlib.Path) -> set[str]:
    """The file names in a .tgz state (none where there is no archive yet)."""
    if not archive.exists():
        return set()
    try:
        with tarfile.open(archive, "r:gz") as tar:
            return {pathlib.PurePosixPath(m.name).as_posix().removeprefix("./") for m in tar.getmembers() if m.isfile()}
    except (OSError, tarfile.TarError) as e:
        raise StateError(f"{archive}: not a readable .tgz state ({e})") from e


def _set_aside_sidecars(root: pathlib.Path, before: set[str], paths: pathlib.Path) -> int:
    """Record files the call moved aside (``<method>.<tag>.stale.jsonl.gz``, new since the carried state `before`):
    the sidecar kept here for the method's live records belongs to the records moved aside, so it moves with them
    (`experiments.evaluation.run.run_method`'s restart_stale and restart_device). Returns how many moved."""
    moved = 0
    for f in sorted(root.rglob("*.stale.jsonl.gz")):
        rel = f.relative_to(root)
        if rel.as_posix() in before:
            continue
        live = paths / rel.parent / (rel.name.split(".", 1)[0] + SIDECAR_SUFFIX)
        if live.exists():
            merge_sidecar(live, paths / rel.parent / paths_file(rel).name)
            live.unlink()
            moved += 1
    return moved


def keep(state: pathlib.Path, carry: pathlib.Path, paths: pathlib.Path) -> dict[str, int]:
    """Split a returned `state` archive: its sidecars merged into `paths`, the rest written as `carry`/state.tgz.
    A record file the call moved aside takes the sidecar kept for it along (`_set_aside_sidecars`).
    Returns counts: sidecars, paths added, paths already kept and sidecars set aside."""
    before = _members(carry / STATE_NAME)
    with tempfile.TemporaryDirectory() as d:
        root = pathlib.Path(d)
        _extract(state, root)
        counts = {"sidecars": 0, "added": 0, "kept": 0, "set_aside": _set_aside_sidecars(root, before, paths)}
        for f in sorted(root.rglob(f"*{SIDECAR_SUFFIX}")):
            added, kept = merge_sidecar(f, paths / f.relative_to(root))
            counts["sidecars"] += 1
            counts["added"] += added
            counts["kept"] += kept
            f.unlink()
        carry.mkdir(parents=True, exist_ok=True)
        _write_tgz(root, carry / STATE_NAME)
    return counts


def assemble(carry: pathlib.Path, paths: pathlib.Path, out: pathlib.Path) -> int:
    """Extract `carry`/state.tgz into `out` and put the merged sidecars of `paths` beside their records. Returns
    how many sidecars were placed.

    Raises:
        StateError: no state in `carry`, or a sidecar whose record file is not in the state.
    """
    state = carry / STATE_NAME
    if not state.exists():
        raise StateError(f"no {STATE_NAME} in {carry}: keep a returned state first")
    _extract(state, out)
    placed = 0
    for f in sorted(paths.rglob(f"*{SIDECAR_SUFFIX}")):
        rel = f.relative_to(paths)
        records = out / rel.parent / (rel.name[: -len(SIDECAR_SUFFIX)] + ".jsonl")
        if not records.exists():
            raise StateError(f"{f}: no record file {records} in the state of {carry}")
        shutil.copyfile(f, out / rel)
        placed += 1
    return placed


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Keep a device study's returned state: records carried, sidecars here.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keep", help="split a returned state.tgz")
    k.add_argument("state", type=pathlib.Path)
    a = sub.add_parser("assemble", help="the carried state and the kept sidecars into one folder")
    a.add_argument("--out", type=pathlib.Path, required=True)
    for p in (k, a):
        p.add_argument("--carry", type=pathlib.Path, default=pathlib.Path(".carry/gen_state"))
        p.add_argument("--paths", type=pathlib.Path, default=pathlib.Path(".carry/gen_paths"))
    args = ap.parse_args(argv)
    if args.cmd == "keep":
        c = keep(args.state, args.carry, args.paths)
        print(f"kept {args.state}: {c['sidecars']} sidecars ({c['added']} paths added, {c['kept']} already kept) "
              f"-> {args.paths}, {c['set_aside']} set aside with their records; the rest -> {args.carry / STATE_NAME}")
    else:
        n = assemble(args.carry, args.paths, args.out)
        print(f"assembled {args.carry / STATE_NAME} and {n} sidecars into {args.out}")


if __name__ == "__main__":
    run_main(main)
