"""Validation problems for choosing guidance settings, disjoint from training and from the test sets.

    python -m experiments.data.make_valsets --out data/valsets --n 50      # panda spheres / bin / shelf
    python -m experiments.data.make_valsets --families tabletop,tabletop_under,crate,cage,bookshelf --n 50
    python -m experiments.data.make_valsets --robots ur5 --families spheres --n 50   # a zero-shot arm

Same generator as `experiments.data.make_testsets` (one `sample_problem` per scene, IK goals inside the
bin / shelf goal regions, grasp goals for the task families) on scene seeds
``VAL_SEED_BASE + family offset + i``: 20,000,000+ for spheres, 21,000,000+ for bin, 22,000,000+ for
shelf, 23,000,000+ tabletop, 24,000,000+ tabletop_under, 25,000,000+ crate, 26,000,000+ cage,
27,000,000+ bookshelf, 28,000,000+ composed (training uses seeds below 10,000,000, the test sets 10,000,000-19,999,999 and
30,000,000+). Writes ``<out>/<robot>_<family>.json.gz`` (gzip-compressed JSON, problems named
``val_<robot>_<family>_<i>``; `load_problems` reads it for ``<robot>_<family>.json`` too). Tune on these, evaluate on the test sets once. The zero-shot arms
(``--robots``) get the scenes of the same seeds with their own start and goal configurations, as
their test sets do. ``<out>/valsets.json`` is the card of the sets written (counts, seeds, start
kinds, time, machine, the size and sha256 of the JSON before compression; entries of sets not rewritten are kept).
"""

from __future__ import annotations

import argparse
import gzip
import hashlib
import json
import pathlib
import sys
import time

from experiments.data.make_data import TEST_SEED_BASE
from experiments.data.make_testsets import CHUNK, TestSet, build_chunk
from experiments.machine import cpu_description
from gadget_jax.robot.arm import ROBOT_NAMES
from gadget_jax.scene.files import atomic_write_text, parse_problem, save_problems

VAL_SEED_BASE = 20_000_000
FAMILY_OFFSETS = {"spheres": 0, "bin": 1_000_000, "shelf": 2_000_000, "tabletop": 3_000_000,
                  "tabletop_under": 4_000_000, "crate": 5_000_000, "cage": 6_000_000, "bookshelf": 7_000_000,
                  "composed": 8_000_000}
DEFAULT_FAMILIES = ("spheres", "bin", "shelf")


def validation_set(robot: str, family: str, n: int) -> list:
    """The first n problems of a validation set (chunks of `CHUNK` seeds, in seed order)."""
    ts = TestSet(robot, family, VAL_SEED_BASE - TEST_SEED_BASE + FAMILY_OFFSETS[family])
    out, k = [], 0
    while len(out) < n and k < 20:
        for d in build_chunk(ts, k)["problems"]:
            d["meta"]["set"] = f"val_{robot}_{family}"
            out.append(d)
        k += 1
    return [parse_problem({**d, "name": f"val_{robot}_{family}_{i:04d}"}) for i, d in enumerate(out[:n])]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("data/valsets"))
    ap.add_argument("--n", type=int, default=CHUNK, help="problems per family")
    ap.add_argument("--families", default=",".join(DEFAULT_FAMILIES), help=f"comma-separated, of {', '.join(FAMILY_OFFSETS)}")
    ap.add_argument("--robots", default="panda", help=f"comma-separated, of {', '.join(ROBOT_NAMES)}")
    a = ap.parse_args(argv)
    robots, families = a.robots.split(","), a.families.split(",")
    for given, allowed, what in ((robots, ROBOT_NAMES, "robot"), (families, tuple(FAMILY_OFFSETS), "family")):
        bad = [x for x in given if x not in allowed]
        if bad:
            ap.error(f"unknown {what} {', '.join(bad)}: allowed {', '.join(allowed)}")
    a.out.mkdir(parents=True, exist_ok=True)
    for robot in robots:
        for family in families:
            t0 = time.perf_counter()
            probs = validation_set(robot, family, a.n)
            path = a.out / f"{robot}_{family}.json.gz"
            save_problems(probs, path)
            dt = time.perf_counter() - t0
            print(f"{path}: {len(probs)} problems in {dt:.0f} s", flush=True)
            _update_card(a.out, path, probs, robot, family, dt, argv)


def _update_card(out: pathlib.Path, path: pathlib.Path, probs: list, robot: str, family: str, seconds: float,
                 argv: list[str] | None) -> None:
    """Record a written set in ``<out>/valsets.json`` (counts, seeds, start kinds, time, machine, hash)."""
    try:
        card = json.loads((out / "valsets.json").read_text())
    except (OSError, json.JSONDecodeError):
        card = {"sets": {}}
    seeds = [dict(p.meta)["scene_seed"] for p in probs]
    starts: dict[str, int] = {}
    for p in probs:
        kind = dict(p.meta).get("start")
        if kind is not None:
            starts[kind] = starts.get(kind, 0) + 1
    data = gzip.decompress(path.read_bytes())  # the JSON: its hash is that of the problems, not of the compressor's bytes
    card["sets"][f"{robot}_{family}"] = {
        "robot": robot, "family": family, "file": path.name, "problems": len(probs),
        "first_seed": VAL_SEED_BASE + FAMILY_OFFSETS[family], "last_seed": max(seeds) if seeds else None,
        "seeds_skipped": (max(seeds) - min(seeds) + 1 - len(seeds)) if seeds else None, "starts": starts,
        "with_allowed_contacts": sum(bool(p.allowed_contacts) for p in probs),
        "command": "python -m experiments.data.make_valsets " + " ".join(argv if argv is not None else sys.argv[1:]),
        "wall_time_s": round(seconds, 1), "machine": cpu_description(), "date": time.strftime("%Y-%m-%d"),
        "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    card["sets"] = dict(sorted(card["sets"].items()))
    atomic_write_text(out / "valsets.json", json.dumps(card, indent=1) + "\n")


if __name__ == "__main__":
    main()
