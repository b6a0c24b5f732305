"""Which checkpoint `plan` loads by default: pure GADGET with each candidate model on every validation set.

    python -m experiments.studies.model_choice                                 # run what is missing, then the table
    python -m experiments.studies.model_choice --models gadget_panda,gadget_mixed --n 50
    python -m experiments.studies.model_choice --table-only

Candidates (``MODELS``): the paper-faithful sphere-only ``gadget_panda``; the same weights reading up to
2,048 surface voxels per scene (``--n-max 2048``: encoder max-pool and CBF over twice the points, the
question of how large scenes are seen); and the generalist ``gadget_mixed`` trained on the mixed set
(`docs/families.md`), where its checkpoint exists. Each runs ``experiments.eval --method gadget`` with the
recommended setting (``experiments/presets/default.json``) on the first n problems of
``data/valsets/panda_<family>.json`` (validation sets only: the test sets are reported once, elsewhere)
into ``<out>/<model>/panda_<family>/`` (records resume), and the table goes to ``<out>/table.{md,json}``.

The rule (fixed before the runs): the default is the candidate with the highest mean SR over the eight
validation families; a candidate more than 5 points below the sphere model on any of the paper's three
families (spheres, bin, shelf) is not eligible, so the default never trades Table 1's setting for the
new scenes.
"""

from __future__ import annotations

import argparse
import json
import pathlib
from typing import Any

import numpy as np

from experiments import eval as eval_cli
from experiments.cli import run_main
from experiments.evaluation.records import load_method_records
from experiments.evaluation.settings import ENVS, TASK_ENVS
from gadget_jax.check import metrics
from gadget_jax.errors import ConfigurationError
from gadget_jax.scene.files import atomic_write_text

# name -> (checkpoint, n_max or None for the checkpoint's own 1,024)
MODELS: dict[str, tuple[str, int | None]] = {
    "gadget_panda": ("checkpoints/gadget_panda", None),
    "gadget_panda_n2048": ("checkpoints/gadget_panda", 2048),
    "gadget_mixed": ("checkpoints/gadget_mixed", None),
}
FAMILIES = ENVS + TASK_ENVS
PAPER_TOLERANCE = 0.05  # eligibility: at most this far below the sphere model on spheres / bin / shelf
SETTINGS = "experiments/presets/default.json"


def run_model(name: str, out: pathlib.Path, families: list[str], n: int, valsets: pathlib.Path) -> None:
    """Evaluate one candidate on each validation family (resumes; skips a missing checkpoint)."""
    ckpt, n_max = MODELS[name]
    if not pathlib.Path(ckpt).is_dir():
        print(f"[model_choice] {name}: no checkpoint at {ckpt}; skipped", flush=True)
        return
    for fam in families:
        argv = ["--robot", "panda", "--problems", str(valsets / f"panda_{fam}.json"), "--name", fam,
                "--method", "gadget", "--checkpoint", ckpt, "--settings", SETTINGS, "--n", str(n),
                "--timed-first", "0", "--out", str(out / name), "--no-plot", "--quiet"]
        if n_max is not None:
            argv += ["--n-max", str(n_max)]
        print(f"[model_choice] {name} on {fam} (n = {n})", flush=True)
        eval_cli.main(argv)


def summarize(out: pathlib.Path, models: list[str], families: list[str], n: int) -> dict[str, Any]:
    """SR (Wilson 95 %), CI, PL and T p50 per (model, family) over the records of its first n problems, and the
    rule's ranking of the candidates that hold all n of every family."""
    table: dict[str, Any] = {"n_requested": n, "settings": SETTINGS, "families": families, "models": {}}
    for m in models:
        rows = {}
        for fam in families:
            recs = load_method_records(out / m / f"panda_{fam}", "gadget", n)
            if recs:
                agg = metrics.aggregate(recs)
                rows[fam] = {"n": len(recs), "sr": agg["sr"], "sr_ci95": agg["sr_ci95"], "ci": agg["ci"],
                             "path_length": agg["path_length"]["mean"], "t_p50": agg["time"]["p50"],
                             "timed_on": sorted({r["device"] for r in recs if r.get("device")})}
        if rows:
            table["models"][m] = rows
    complete = {m: r for m, r in table["models"].items() if all(f in r and r[f]["n"] == n for f in families)}
    ref = complete.get("gadget_panda")
    ranking = []
    for m, rows in complete.items():
        mean = float(np.mean([rows[f]["sr"] for f in families]))
        worst_paper = min((rows[f]["sr"] - ref[f]["sr"] for f in ENVS if f in families and ref), default=0.0)
        ranking.append({"model": m, "mean_sr": mean, "eligible": worst_paper >= -PAPER_TOLERANCE - 1e-9,
                        "worst_paper_delta": worst_paper})
    ranking.sort(key=lambda r: -r["mean_sr"])
    table["ranking"] = ranking
    eligible = [r["model"] for r in ranking if r["eligible"]]
    table["choice"] = eligible[0] if eligible else None
    return table


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def render(table: dict[str, Any]) -> str:
    fams = table["families"]
    lines = [f"Pure GADGET ({table['settings']}) on the first {table['n_requested']} problems of each validation "
             "set; SR [%] (95 % Wilson interval), then CI [%] / T p50 [s].", "",
             "| model | " + " | ".join(fams) + " | mean SR |", "| --- |" + " --- |" * (len(fams) + 1)]
    for m, rows in table["models"].items():
        cells = []
        for f in fams:
            r = rows.get(f)
            if r is None:
                cells.append("-")
                continue
            lo, hi = r["sr_ci95"] or (None, None)
            t = "-" if r["t_p50"] is None else f"{r['t_p50']:.2f}"
            cells.append(f"{_pct(r['sr'])} ({_pct(lo)}-{_pct(hi)}), n {r['n']}<br>{_pct(r['ci'])} / {t}")
        mean = next((x["mean_sr"] for x in table["ranking"] if x["model"] == m), None)
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {_pct(mean)} |")
    devices = sorted({d for rows in table["models"].values() for r in rows.values() for d in r["timed_on"]})
    lines += ["", f"Devices: {', '.join(devices) or '-'}. Rule (module docstring): highest mean SR over the "
              f"families, none more than {100 * PAPER_TOLERANCE:.0f} points below gadget_panda on spheres / bin / shelf.",
              f"The rule's pick at n = {table['n_requested']}: **{table['choice'] or 'none (no complete candidate)'}** "
              "(what `plan` loads is `gadget_jax.planning.plan.DEFAULT_CHECKPOINT`; the README says why)."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default=",".join(MODELS), help=f"comma-separated, of {','.join(MODELS)}")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--n", type=int, default=50, help="first n problems of each validation set (they hold 50)")
    ap.add_argument("--valsets", type=pathlib.Path, default=pathlib.Path("data/valsets"))
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("results/model_choice"))
    ap.add_argument("--table-only", action="store_true", help="only tabulate the records already there")
    a = ap.parse_args(argv)
    models = [m for m in a.models.split(",") if m]
    families = [f for f in a.families.split(",") if f]
    bad = [m for m in models if m not in MODELS] + [f for f in families if f not in FAMILIES]
    if bad:
        raise ConfigurationError(f"unknown model or family {bad}; models: {', '.join(MODELS)}; "
                                 f"families: {', '.join(FAMILIES)}")
    if a.n < 1:
        raise ConfigurationError(f"--n must be >= 1, got {a.n}")
    if not a.table_only:
        for m in models:
            run_model(m, a.out, families, a.n, a.valsets)
    table = summarize(a.out, models, families, a.n)
    a.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out / "table.json", json.dumps(table, indent=1))
    text = render(table)
    atomic_write_text(a.out / "table.md", text)
    print(text)
    return table


if __name__ == "__main__":
    run_main(main)
