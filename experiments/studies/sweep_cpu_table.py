"""Table of the CPU guidance probes in results/archive/sweep_cpu_probes beside the H100 default on the same problems.

    python -m experiments.studies.sweep_cpu_table

Each ``results/archive/sweep_cpu_probes/<tag>/`` was written by ``experiments.studies.sweep_guidance --configs <that setting>
--n 20 --out results/sweep_cpu`` on a CPU host, one setting per call, so that call's own sweep.md only
holds it (2026-12-16, before the check fix f0bcf46: archived, the records no longer resume). This aggregates every tag's records, adds the default's rows from ``results/archive/sweep_h100_grid``
(H100, the same validation problems and keys) and writes ``results/archive/sweep_cpu_probes/sweep.{json,md}``.
"""

from __future__ import annotations

import json
import pathlib

from experiments import eval as ev
from experiments.studies.sweep_guidance import sweep_table

ENVS = ("shelf", "bin", "spheres")


def rows_of(folder: pathlib.Path, label: str, n: int) -> list[dict]:
    rows = []
    for env in ENVS:
        d = folder / f"panda_{env}"
        if not ev.record_file(d, "gadget").exists():
            continue
        a = ev.summarize_method(ev.load_method_records(d, "gadget", n))
        rows.append({"tag": label, "method": "gadget", "env": env, "n": a["n"], "sr": a["sr"], "ci": a["ci"],
                     "time_mean": a["time_all"]["mean"]})
    return rows


def main(root: pathlib.Path = pathlib.Path("results/archive/sweep_cpu_probes"), n: int = 20) -> str:
    rows = rows_of(pathlib.Path("results/archive/sweep_h100_grid/k100_last10_it3"), "k100_last10_it3 (default, H100)", n)
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        dev = json.loads((d / "summary_panda.json").read_text()).get("devices", {})
        rows += rows_of(d, f"{d.name} ({dev.get('jax_backend')}, {dev.get('cpu')} x{dev.get('cpu_count')})", n)
    out = {"rows": rows, "devices": {"note": "per row, in its tag"}}
    (root / "sweep.json").write_text(json.dumps(out, indent=1))
    text = sweep_table(out)
    (root / "sweep.md").write_text(text)
    return text


if __name__ == "__main__":
    print(main())
