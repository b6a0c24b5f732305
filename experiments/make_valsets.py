"""Validation problems for choosing guidance settings, disjoint from training and from the test sets.

    python -m experiments.make_valsets --out data/valsets --n 50      # panda spheres / bin / shelf
    python -m experiments.make_valsets --robots ur5 --families spheres --n 50   # a zero-shot arm

Same generator as `experiments.make_testsets` (one `sample_problem` per scene, IK goals inside the
bin / shelf goal regions) on scene seeds ``VAL_SEED_BASE + family offset + i``: 20,000,000+ for
spheres, 21,000,000+ for bin, 22,000,000+ for shelf (training uses seeds below 10,000,000, the test
sets 10,000,000-15,999,999). Writes ``<out>/<robot>_<family>.json`` (problems named
``val_<robot>_<family>_<i>``). Tune on these, evaluate on the test sets once. The zero-shot arms
(``--robots``) get the scenes of the same seeds with their own start and goal configurations, as
their test sets do.
"""

from __future__ import annotations

import argparse
import pathlib
import time

from experiments.make_data import TEST_SEED_BASE
from experiments.make_testsets import CHUNK, TestSet, build_chunk
from gadget_jax.robot import ROBOT_NAMES
from gadget_jax.scene import parse_problem, save_problems

VAL_SEED_BASE = 20_000_000
FAMILY_OFFSETS = {"spheres": 0, "bin": 1_000_000, "shelf": 2_000_000}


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
    ap.add_argument("--families", default=",".join(FAMILY_OFFSETS))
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
            path = a.out / f"{robot}_{family}.json"
            save_problems(probs, path)
            print(f"{path}: {len(probs)} problems in {time.perf_counter() - t0:.0f} s", flush=True)


if __name__ == "__main__":
    main()
