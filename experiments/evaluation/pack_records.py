"""Pack finished record files: every ``<method>.jsonl`` below the given folders becomes ``<method>.jsonl.gz``.

Records compress about 8x. Every reader takes either form (`experiments.evaluation.records.record_file`), and
`experiments.eval` unpacks a packed file before it appends, so a packed set still resumes. The sidecars
(``<method>.paths.npz``) are compressed already and stay as they are. Only files named after a method of
`experiments.eval` are packed (not, e.g., the pipeline's ``executions.jsonl``).

    python -m experiments.evaluation.pack_records results/eval results/model_choice
    python -m experiments.evaluation.pack_records --unpack results/eval/panda_bin
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from experiments.evaluation.records import pack_records, unpack_records
from experiments.evaluation.settings import METHODS
from gadget_jax.errors import ConfigurationError


def record_files(folder: pathlib.Path, suffix: str) -> list[pathlib.Path]:
    """The record files of `METHODS` below `folder` whose name is ``<method><suffix>``."""
    return sorted(p for p in folder.rglob(f"*{suffix}") if p.name[: -len(suffix)] in METHODS)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", nargs="+", type=pathlib.Path)
    ap.add_argument("--unpack", action="store_true", help="the other way: every <method>.jsonl.gz back to .jsonl")
    a = ap.parse_args(argv)
    for f in a.folders:
        if not f.is_dir():
            raise ConfigurationError(f"{f}: not a folder")
    n = 0
    for f in a.folders:
        for p in record_files(f, ".jsonl.gz" if a.unpack else ".jsonl"):
            if a.unpack:
                n += unpack_records(p.with_name(p.name[: -len(".gz")]))
            else:
                pack_records(p)
                n += 1
    print(f"{'unpacked' if a.unpack else 'packed'} {n} record files")
    return 0


if __name__ == "__main__":
    sys.exit(main())
