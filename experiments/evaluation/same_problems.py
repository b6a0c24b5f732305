"""Table 1 with every method on the same problems: per family the largest n that all methods' records reach.

    python -m experiments.evaluation.same_problems [--out results/eval] [--robot panda]

Reads ``<out>/<robot>_<env>/<method>.jsonl`` as they are and writes ``summary_<robot>_same.json`` and
``table_<robot>_same.md`` beside them (the layout of `experiments.eval.render_tables`). Unlike ``eval
--aggregate-only`` it does not compare the records' config_id with the current code's (the planner
records on disk may predate a planner change); instead each file must hold one config_id and one
device, both written to the summary, so a mixed file stops it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any

from experiments.cli import run_main
from experiments.eval import ENVS, METHODS, load_method_records, read_records, render_tables, summarize_method
from gadget_jax.check import metrics
from gadget_jax.errors import GadgetError
from gadget_jax.scene.files import atomic_write_text


def prefix_len(path: pathlib.Path) -> int:
    """How many problems 0, 1, ... the file has records of without a gap."""
    have = {r["index"] for r in read_records(path)}
    n = 0
    while n in have:
        n += 1
    return n


def one_value(records: list[dict[str, Any]], key: str, path: pathlib.Path) -> str:
    """The single value of `key` over `records`; a GadgetError if there are several."""
    vals = sorted({str(r.get(key)) for r in records})
    if len(vals) != 1:
        raise GadgetError(f"{path}: records with {len(vals)} values of {key} ({vals}): not one configuration")
    return vals[0]


def same_problems(out: pathlib.Path, robot: str) -> dict[str, Any]:
    """The summary of every method with records in each family, on that family's common first n problems."""
    summary: dict[str, Any] = {"robot": robot, "envs": {}, "rule": "per family: the first n problems, n = the "
                               "largest that every method listed there has records of"}
    for env in ENVS:
        env_dir = out / f"{robot}_{env}"
        files = {m: env_dir / f"{m}.jsonl" for m in METHODS if (env_dir / f"{m}.jsonl").exists()}
        if not files:
            continue
        n = min(prefix_len(p) for p in files.values())
        methods = {}
        for m, p in files.items():
            records = load_method_records(env_dir, m, n)
            methods[m] = {"aggregate": summarize_method(records), "records": str(p),
                          "config_id": one_value(records, "config_id", p), "device": one_value(records, "device", p)}
        summary["envs"][env] = {"n": n, "methods": methods}
    if not summary["envs"]:
        raise GadgetError(f"{out}: no {robot}_<env>/<method>.jsonl records")
    return summary


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/eval"))
    ap.add_argument("--robot", default="panda")
    a = ap.parse_args(argv)
    summary = same_problems(a.out, a.robot)
    atomic_write_text(a.out / f"summary_{a.robot}_same.json", json.dumps(metrics.json_safe(summary), indent=1))
    table = render_tables(summary)
    atomic_write_text(a.out / f"table_{a.robot}_same.md", table)
    print(table)


if __name__ == "__main__":
    run_main(main)
