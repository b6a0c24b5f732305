r"""Training shards in a form small enough to travel with a device call, and back (lossless for training).

    python -m experiments.generalize_data pack --data data/train_general --out .carry/gen_pack --shards-per-family 25
    python -m experiments.generalize_data unpack --pack .carry/gen_pack --out /tmp/gen_data --workers 16
    python -m experiments.generalize_data unpack --pack .carry/gen_pack --out /tmp/gen_data_n2048 --n-max 2048

A device call carries at most 64 MiB with the tracked tree (~40 MiB) and the Python site (~8 MiB), and the
shards of ``make_data`` are ~0.5 MB each (stripped of their voxels, `make_data --strip-to`, still ~0.24 MB:
the paths and the scene JSON). A packed shard keeps only what training and the leave-one-out split read,
~30 KB (measured on data/train_general shards 0-2: 31 KB a shard of 100 scenes):

* the paths (M, T, dof) float32 as the second differences along T of their bit patterns (uint32, wrapping
  modulo 2^32), xz-compressed: ~1/6 of the float bytes, since a resampled polyline's second differences are
  zero but for float rounding and its vertices; two cumulative sums modulo 2^32 give back the same bits;
  ``q_start`` / ``q_goal`` are the paths' ends (checked when packing);
* ``scene_index``, ``family``, ``scene_seed`` and each scene's fingerprint (`scene_fingerprint`: the SHA-256
  of its JSON with every number rounded to 1e-6), no scene itself: unpacking regenerates each scene from
  (family, seed) with `gadget_jax.scene.generate`, checks its fingerprint (a generator that changed since the
  data was made stops the unpack with a DatasetError naming the scene) and recomputes its voxels
  (`scene_voxels`, the same numbers as ``make_data``'s) with the packed ``n_max``, or with ``--n-max`` (an
  encoder of another point count). The rounding is there because the same generator gives scenes that differ
  in the last bits on another CPU: a pack of version 1 hashed the exact JSON, made on this project's AMD EPYC
  host on 2026-12-24, and its first shelf scene failed that hash on an H100 machine's Xeon on 2026-12-25
  (not yet shown why; numpy dispatches its float64 sin, cos and exp by the CPU's SIMD extensions, which can
  change last bits, and the machine's numpy version is its own: device_env prints it into the call's log).

Unpacked shards hold ``paths``, ``q_start``, ``q_goal``, ``scene_index``, ``voxels``, ``voxel_mask``,
``family``, ``scene_seed`` and ``scene_json`` (`gadget_jax.model.data.load_shards` reads them; the timings
and failure lists of the source shards stay behind). Each is written atomically and skipped when present,
so a killed unpack resumes. ``pack.json`` names the source shards.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import lzma
import multiprocessing as mp
import os
import pathlib
import sys
import time

import numpy as np

from experiments.cli import run_main
from gadget_jax.model.data import DatasetError, leave_out
from gadget_jax.scene.files import atomic_write_text

PACK_VERSION = 2
FINGERPRINT_DECIMALS = 6  # m and rad: far above float64 rounding (1e-16), far below any generator's step


def _rounded(value):
    if isinstance(value, float):
        return round(value, FINGERPRINT_DECIMALS) + 0.0  # + 0.0: -0.0 and 0.0 are one number here
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_rounded(v) for v in value]
    return value


def scene_fingerprint(scene_json: bytes) -> bytes:
    """SHA-256 (32 bytes) of a scene's JSON with every number rounded to `FINGERPRINT_DECIMALS` decimals: equal for
    the same generator's scene on any CPU, different for any other scene."""
    text = json.dumps(_rounded(json.loads(scene_json)), separators=(",", ":"), sort_keys=True)
    return hashlib.sha256(text.encode()).digest()


def pack_shard(src: pathlib.Path, dst: pathlib.Path) -> int:
    """Write the packed form of shard `src` to `dst` (atomically). Returns the packed bytes.

    Raises:
        DatasetError: a shard without ``family``, ``scene_seed`` or ``scene_json`` (it cannot be regenerated),
            or whose q_start / q_goal are not its paths' ends.
    """
    with np.load(src, allow_pickle=False) as z:
        missing = [k for k in ("paths", "q_start", "q_goal", "scene_index", "family", "scene_seed", "scene_json",
                               "voxels") if k not in z.files]
        if missing:
            raise DatasetError(f"{src}: cannot pack a shard without {missing}")
        a = {k: z[k] for k in ("paths", "q_start", "q_goal", "scene_index", "family", "scene_seed", "scene_json")}
        n_max = int(z["voxels"].shape[1])
    p = np.ascontiguousarray(a["paths"], np.float32)
    if not (np.array_equal(p[:, 0], a["q_start"]) and np.array_equal(p[:, -1], a["q_goal"])):
        raise DatasetError(f"{src}: q_start / q_goal are not the paths' ends; packing would change them")
    deltas = p.view(np.uint32)
    for _ in range(2):  # second differences: a resampled polyline's are zero but for rounding and its vertices
        deltas = np.concatenate([deltas[:, :1], np.diff(deltas, axis=1)], axis=1)  # uint32, wraps modulo 2^32
    raw = np.ascontiguousarray(deltas.transpose(0, 2, 1)).tobytes()
    out = {"version": np.asarray(PACK_VERSION), "path_shape": np.asarray(p.shape, np.int64),
           "path_deltas_xz": np.frombuffer(lzma.compress(raw, preset=9 | lzma.PRESET_EXTREME), np.uint8),
           "scene_index": a["scene_index"].astype(np.int32), "family": a["family"], "scene_seed": a["scene_seed"],
           # (K, 32) uint8, not S32: numpy strips a fixed-width bytes value's trailing NULs (a digest ending in 0)
           "scene_sha256": np.asarray([np.frombuffer(scene_fingerprint(bytes(s)), np.uint8) for s in a["scene_json"]]),
           "n_max": np.asarray(n_max)}
    tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}.npz")
    np.savez(tmp, **out)  # the paths are compressed already; the rest is small
    os.replace(tmp, dst)
    return dst.stat().st_size


def unpack_arrays(packed: pathlib.Path, n_max: int | None = None) -> dict[str, np.ndarray]:
    """The training arrays of a packed shard (scenes regenerated and checked, voxels recomputed at `n_max`
    points a scene; None: the packed shard's own, that is ``make_data``'s).

    Raises:
        DatasetError: an unknown pack version, or a regenerated scene whose fingerprint differs from the packed one.
    """
    from gadget_jax.perception.voxels import scene_voxels
    from gadget_jax.scene.generate import generate_scene

    with np.load(packed, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    if int(a["version"]) != PACK_VERSION:
        raise DatasetError(f"{packed}: pack version {int(a['version'])}, this code reads {PACK_VERSION}; pack the "
                           f"data again (python -m experiments.generalize_data pack)")
    M, T, dof = (int(v) for v in a["path_shape"])
    d = np.frombuffer(lzma.decompress(a["path_deltas_xz"].tobytes()), np.uint32).reshape(M, dof, T).transpose(0, 2, 1)
    paths = np.ascontiguousarray(np.cumsum(np.cumsum(d, axis=1, dtype=np.uint32), axis=1, dtype=np.uint32)).view(np.float32)
    family, n_max = str(a["family"]), int(a["n_max"]) if n_max is None else int(n_max)
    scenes, voxels, masks = [], [], []
    for seed, sha in zip(a["scene_seed"].tolist(), (bytes(h) for h in a["scene_sha256"]), strict=True):
        scene = generate_scene(family, int(seed))
        text = json.dumps(scene.to_dict(), separators=(",", ":")).encode()
        if scene_fingerprint(text) != sha:
            raise DatasetError(f"{packed}: scene {family} seed {seed} regenerates differently from the packed data, "
                               f"beyond {FINGERPRINT_DECIMALS} decimals (the generator changed since the data was "
                               f"made); unpack with the code that made it")
        vs = scene_voxels(scene, n_max=n_max)
        scenes.append(text)
        voxels.append(np.asarray(vs.points, np.float32))
        masks.append(np.asarray(vs.mask, bool))
    return {"paths": paths, "q_start": paths[:, 0].copy(), "q_goal": paths[:, -1].copy(),
            "scene_index": a["scene_index"], "voxels": np.asarray(voxels, np.float32),
            "voxel_mask": np.asarray(masks, bool), "family": a["family"], "scene_seed": a["scene_seed"],
            "scene_json": np.asarray(scenes)}


def _unpack_one(args: tuple[str, str, int | None]) -> str:
    src, dst, n_max = pathlib.Path(args[0]), pathlib.Path(args[1]), args[2]
    arrays = unpack_arrays(src, n_max)
    tmp = dst.with_name(f".{dst.name}.tmp{os.getpid()}.npz")
    np.savez(tmp, **arrays)  # uncompressed: written and read once on the machine that trains
    os.replace(tmp, dst)
    return dst.name


def pack(data: list[str], out: pathlib.Path, shards_per_family: int | None, command: str) -> dict:
    """Pack the shards of `data` (the first `shards_per_family` of each family) into `out` as
    ``shard_XXXXX.npz`` in their order, and write ``pack.json``."""
    files = leave_out(data, (), shards_per_family).train
    out.mkdir(parents=True, exist_ok=True)
    t0, total = time.perf_counter(), 0
    for k, f in enumerate(files):
        total += pack_shard(f, out / f"shard_{k:05d}.npz")
    card = {"command": command, "version": PACK_VERSION, "shards": len(files), "sources": [str(f) for f in files],
            "bytes": total, "seconds": round(time.perf_counter() - t0, 1)}
    atomic_write_text(out / "pack.json", json.dumps(card, indent=1))
    print(f"packed {len(files)} shards into {out}: {total / 2**20:.1f} MiB", flush=True)
    return card


def point_count(folder: pathlib.Path) -> int | None:
    """The voxel points a scene of the shards in `folder` (its first shard's), or None where it holds none."""
    shards = sorted(folder.glob("shard_*.npz")) if folder.is_dir() else []
    if not shards:
        return None
    with np.load(shards[0], allow_pickle=False) as z:
        return int(z["voxels"].shape[1])


def unpack(pack_dir: pathlib.Path, out: pathlib.Path, workers: int, n_max: int | None = None) -> int:
    """Unpack every packed shard of `pack_dir` into `out` (skipping those present), with `n_max` voxel points a
    scene (None: the packed one). Returns how many were written.

    Raises:
        DatasetError: no packed shard, or `out` holds shards of another point count.
    """
    have = point_count(out)
    if have is not None and n_max is not None and have != n_max:
        raise DatasetError(f"{out} holds shards of {have} voxel points, not --n-max {n_max}: unpack into another folder")
    todo = [(str(f), str(out / f.name), n_max) for f in sorted(pack_dir.glob("shard_*.npz")) if not (out / f.name).exists()]
    if not todo and not any(pack_dir.glob("shard_*.npz")):
        raise DatasetError(f"no packed shards in {pack_dir}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if workers > 1 and len(todo) > 1:
        with mp.get_context("spawn").Pool(min(workers, len(todo))) as pool:
            for i, _ in enumerate(pool.imap_unordered(_unpack_one, todo), 1):
                if i % 20 == 0 or i == len(todo):
                    print(f"unpacked {i}/{len(todo)} ({time.perf_counter() - t0:.0f} s)", flush=True)
    else:
        for t in todo:
            _unpack_one(t)
    print(f"unpacked {len(todo)} shards into {out} in {time.perf_counter() - t0:.0f} s", flush=True)
    return len(todo)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Pack training shards for a device call, or unpack them there.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("pack")
    p.add_argument("--data", default="data/train_general", help="shard folder(s), comma-separated")
    p.add_argument("--out", type=pathlib.Path, required=True)
    p.add_argument("--shards-per-family", type=int, default=None)
    u = sub.add_parser("unpack")
    u.add_argument("--pack", type=pathlib.Path, required=True)
    u.add_argument("--out", type=pathlib.Path, required=True)
    u.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    u.add_argument("--n-max", type=int, default=None,
                   help="voxel points a scene (default: the packed data's; the scale study trains encoders of 2,048 and 4,096)")
    a = ap.parse_args(argv)
    if a.cmd == "pack":
        pack([d for d in a.data.split(",") if d], a.out, a.shards_per_family,
             "python -m experiments.generalize_data " + " ".join(sys.argv[1:] if argv is None else argv))
    else:
        if a.n_max is not None and a.n_max < 1:
            ap.error("--n-max must be >= 1")
        unpack(a.pack, a.out, max(1, a.workers), a.n_max)


if __name__ == "__main__":
    run_main(main)
