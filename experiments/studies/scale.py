r"""The generalist's scale study (issue #30, item 4): the denoiser and encoder sizes and the encoder's point count,
each candidate trained from scratch with one recipe on the same scenes, chosen on the validation sets.

    python -m experiments.studies.scale --data '/tmp/gen_data_n{n_max}' --out runs/scale        # GPU (resumes)
    python -m experiments.studies.scale --data '/tmp/gen_data_n{n_max}' --candidates small_n1024,small_n2048

Candidates (`CANDIDATES`: name -> model preset, encoder points):

* ``small_n1024``: today's models (`ModelConfig.small`, 1.3M parameters, 1,024 points), the reference;
* ``medium_n1024``: a larger denoiser and encoder (`ModelConfig.medium`, 4.5M parameters);
* ``small_n2048`` and ``small_n4096``: the small model reading 2,048 and 4,096 surface voxels a scene. Most
  shelf and bookshelf scenes have 4,000-9,000 (the spheres 1,800-2,700), so at 1,024 the encoder sees a
  random fifth of a shelf.

``--data`` names the training shards with ``{n_max}`` in place of the point count: one folder per count, the
same packed shards unpacked with ``experiments.generalize_data unpack --n-max N`` (the voxels are recomputed
from the regenerated scenes, so every candidate trains on the same scenes and paths). The study checks each
folder's point count against its candidate. Every candidate trains on every family of the data (the
``all`` split of `experiments.generalize`, the same shards for all) with the same optimiser settings
(``--steps``, ``--batch``, ``--lr``; default `experiments.generalize`'s recipe, 12,000 steps of 512 at 7e-4).

Evaluation: pure GADGET (`experiments.generalize.METHOD`, no recovery) with Table 1's settings
(`experiments/presets/default.json`) on the first ``--n`` problems of every validation set
(``data/valsets/panda_<family>.json.gz``: the eight training families and ``composed``, which no candidate
saw). The first ``--timed`` problems of each family run alone and timed (the latency column: the median
query time, sampling and the check of every sample, on the study's device); the others in batches of
``--query-batch``, untimed. No test set is read: the winner is reported on the test sets once, by
`experiments.generalize` (its leave-one-out table) and `experiments.studies.model_choice`.

The rule, fixed before the first run (2026-12-24): among the candidates with records for all ``--n`` problems
of every family, the winner is the one of lowest median latency whose mean SR over the families is at most
`SR_TOLERANCE` (1 point) below the best mean SR. A larger model is chosen only where it buys more than that.
The winner then goes to `experiments.studies.model_choice`, whose own rule (no more than 5 points below
`gadget_panda` on spheres, bin and shelf) decides whether `plan` ships it.

Output, under ``--out``: ``models/<candidate>/`` as `experiments.generalize`'s models (``model.json``,
``split.json``, ``train/`` with orbax checkpoints and the training curve, ``eval/panda_<family>/``), and
``table.md`` / ``summary.json``. Rerunning the same command resumes (training from the last checkpoint,
evaluation from the records present); ``--deadline-s`` stops between chunks (a device call's budget).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
from typing import Any

import numpy as np

from experiments import generalize as gen
from experiments.cli import enable_compile_cache, run_main
from experiments.evaluation.records import load_method_records
from experiments.evaluation.run import file_id
from experiments.evaluation.settings import ENVS, TASK_ENVS, EvalSettings, apply_settings_file
from experiments.generalize_data import point_count
from experiments.machine import cpu_description
from gadget_jax.check import metrics
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.data import DatasetError
from gadget_jax.scene.files import atomic_write_text, load_problems

CANDIDATES: dict[str, tuple[str, int]] = {
    "small_n1024": ("small", 1024),
    "medium_n1024": ("medium", 1024),
    "small_n2048": ("small", 2048),
    "small_n4096": ("small", 4096),
}
REFERENCE = "small_n1024"
FAMILIES = ENVS + TASK_ENVS + ("composed",)
SR_TOLERANCE = 0.01  # the rule: the fastest candidate within this much mean SR of the best
RECIPE = (("num_steps", 12000), ("batch_size", 512), ("learning_rate", 7e-4), ("save_every", 2000), ("log_every", 100))


def data_for(template: str, n_max: int) -> str:
    """The shard folder of a candidate: `template` with ``{n_max}`` replaced (`parse_args` refuses a template
    without it where the candidates read several point counts)."""
    return template.replace("{n_max}", str(n_max))


def check_points(data: str, n_max: int) -> None:
    """Raise a DatasetError unless the folder's shards hold `n_max` voxel points a scene."""
    have = point_count(pathlib.Path(data))
    if have is None:
        raise DatasetError(f"no shards in {data} (unpack the pack there: experiments.generalize_data unpack --n-max {n_max})")
    if have != n_max:
        raise DatasetError(f"{data}: shards of {have} voxel points a scene, the candidate reads {n_max}")


def param_count_of(preset: str, n_max: int) -> int:
    """Parameters of a candidate's network (the PointNet's count does not depend on the points)."""
    import jax

    from experiments.train import configs_for
    from gadget_jax.model.network import init_params, param_count

    cfg, _ = configs_for(preset, "panda", 64, n_max)
    return param_count(jax.eval_shape(lambda: init_params(cfg, jax.random.key(0))))


def candidate_row(mdir: pathlib.Path, families: tuple[str, ...], n: int, timed: int) -> dict[str, Any]:
    """SR per family (`generalize.sr_entry`), the mean, the latency of the timed records and the training curve's
    last row, from the files on disk."""
    from experiments.train import read_metrics

    fams = {fam: gen.sr_entry(mdir, "panda", fam, n) for fam in families}
    times, devices = [], set()
    for fam in families:
        env = mdir / "eval" / f"panda_{fam}"
        recs = load_method_records(env, gen.METHOD, n) if env.exists() else []
        times += [r["time_s"] for r in recs if r.get("timed", True) and r.get("time_s") is not None and r["index"] < timed]
        devices |= {r["device"] for r in recs if r.get("device")}
    complete = all(f["complete"] for f in fams.values())
    curve = mdir / "train" / "metrics.csv"
    m = read_metrics(curve) if curve.exists() else {}
    trained = len(m.get("step", ())) > 0
    return {"families": fams, "complete": complete,
            "mean_sr": float(np.mean([f["sr"] for f in fams.values()])) if complete else None,
            "latency_p50_s": float(np.median(times)) if times else None, "num_timed": len(times),
            "latency_p95_s": float(np.percentile(times, 95)) if times else None, "devices": sorted(devices),
            "final_loss": float(m["loss"][-1]) if trained else None,
            "train_s": float(m["time_s"][-1]) if trained else None}


def choose(rows: dict[str, dict[str, Any]]) -> str | None:
    """The rule (module docstring): the fastest complete candidate within `SR_TOLERANCE` of the best mean SR."""
    done = {k: r for k, r in rows.items() if r["complete"] and r["latency_p50_s"] is not None}
    if not done:
        return None
    best = max(r["mean_sr"] for r in done.values())
    near = [k for k, r in done.items() if r["mean_sr"] >= best - SR_TOLERANCE - 1e-12]
    return min(near, key=lambda k: (done[k]["latency_p50_s"], k))


def render(summary: dict[str, Any]) -> str:
    """The scale table (markdown): per candidate, its size, SR per validation family, mean SR and latency."""
    fams = summary["families"]
    lines = [f"Scale study, pure GADGET (`{gen.METHOD}`, no recovery, {summary['settings_file']}), SR [%] on the first "
             f"{summary['n']} problems of each validation set; latency: median / p95 of the first {summary['timed']} "
             f"queries of each family, alone ({summary['device']}). Every candidate trained from scratch "
             f"with one recipe ({summary['recipe']}).", "",
             "| candidate | parameters | points | " + " | ".join(fams) + " | mean SR | latency p50 / p95 [ms] | final loss | train [s] |",
             "| --- |" + " --- |" * (len(fams) + 6)]
    for name, r in summary["rows"].items():
        cells = []
        for f in fams:
            e = r["families"][f]
            cells.append("-" if not e["n"] else f"{100 * e['sr']:.1f}" + ("" if e["n"] == summary["n"] else f" ({e['n']})"))
        lat = ("-" if r["latency_p50_s"] is None
               else f"{1e3 * r['latency_p50_s']:.0f} / {1e3 * r['latency_p95_s']:.0f}")
        mean = "-" if r["mean_sr"] is None else f"{100 * r['mean_sr']:.1f}"
        loss = "-" if r["final_loss"] is None else f"{r['final_loss']:.4f}"
        secs = "-" if r["train_s"] is None else f"{r['train_s']:.0f}"
        mark = " **(chosen)**" if name == summary["choice"] else ""
        lines.append(f"| {name}{mark} | {r['parameters'] / 1e6:.2f}M | {r['n_max']} | " + " | ".join(cells)
                     + f" | {mean} | {lat} | {loss} | {secs} |")
    lines += ["", f"Rule (fixed before the runs): the fastest candidate whose mean SR is at most {100 * SR_TOLERANCE:.0f} "
              f"point below the best; chosen: **{summary['choice'] or 'none yet (incomplete)'}**."]
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="The generalist's scale study (resumable). See the module docstring.")
    ap.add_argument("--data", default="/tmp/gen_data_n{n_max}", help="shard folder, with {n_max} for the point count")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/scale"))
    ap.add_argument("--candidates", default=",".join(CANDIDATES), help=f"comma-separated, of {', '.join(CANDIDATES)}")
    ap.add_argument("--shards-per-family", type=int, default=None)
    ap.add_argument("--steps", type=int, default=None, help="training steps of every candidate (default 12000)")
    ap.add_argument("--batch", type=int, default=None, help="default 512")
    ap.add_argument("--lr", type=float, default=None, help="default 7e-4")
    ap.add_argument("--save-every", type=int, default=None, help="default 2000")
    ap.add_argument("--log-every", type=int, default=None, help="default 100")
    ap.add_argument("--n", type=int, default=50, help="first n problems of each validation set (they hold 50)")
    ap.add_argument("--timed", type=int, default=10, help="the first this many of each family run alone, timed")
    ap.add_argument("--query-batch", type=int, default=16)
    ap.add_argument("--valsets", type=pathlib.Path, default=pathlib.Path("data/valsets"))
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--settings", type=pathlib.Path, default=gen.DEFAULT_SETTINGS)
    ap.add_argument("--samples", type=int, default=None, help="diffusion samples a query (default: the settings')")
    ap.add_argument("--deadline-s", type=float, default=None)
    a = ap.parse_args(argv)
    a.candidates = [c for c in a.candidates.split(",") if c]
    a.families = tuple(f for f in a.families.split(",") if f)
    bad = [c for c in a.candidates if c not in CANDIDATES] + [f for f in a.families if f not in FAMILIES]
    if bad:
        raise ConfigurationError(f"unknown candidate or family {bad}; candidates: {', '.join(CANDIDATES)}; "
                                 f"families: {', '.join(FAMILIES)}")
    if a.n < 1 or a.timed < 0 or a.query_batch < 1:
        raise ConfigurationError(f"--n and --query-batch must be >= 1 and --timed >= 0, got {a.n}, {a.query_batch}, {a.timed}")
    if "{n_max}" not in a.data and len({CANDIDATES[c][1] for c in a.candidates}) > 1:
        raise ConfigurationError(f"--data {a.data!r} has no {{n_max}}, but the candidates read several point counts")
    return a


def main(argv: list[str] | None = None) -> dict[str, Any]:
    enable_compile_cache()
    a = parse_args(argv)
    given = dict(num_steps=a.steps, batch_size=a.batch, learning_rate=a.lr, save_every=a.save_every, log_every=a.log_every)
    overrides = tuple(sorted({**dict(RECIPE), **{k: v for k, v in given.items() if v is not None}}.items()))
    s = apply_settings_file(EvalSettings(), a.settings)
    if a.samples is not None:
        s = dataclasses.replace(s, samples=a.samples)
    sets = {}
    for fam in a.families:  # every validation set first: fail before hours of training
        path = a.valsets / f"panda_{fam}.json.gz"
        if not path.exists():
            raise ConfigurationError(f"no validation set at {path} (experiments.data.make_testsets)")
        sets[fam] = (load_problems(path)[:a.n], file_id(path))

    import jax

    from gadget_jax.robot.arm import load_robot

    robot = load_robot("panda")
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()}), host {cpu_description()}"
    clock, going, rows = gen.Clock(a.deadline_s), True, {}
    for name in a.candidates:
        preset, n_max = CANDIDATES[name]
        data = data_for(a.data, n_max)
        check_points(data, n_max)
        study = gen.Study(data=(data,), robot="panda", preset=preset, mode="scratch", init_from=None,
                          shards_per_family=a.shards_per_family, train_overrides=overrides)
        mdir, split = gen.prepare_model(a.out, study, (), name=name)
        going = going and gen.train_model(mdir, split, study, clock)
        for fam in a.families:
            going = going and gen.evaluate_model(mdir, fam, *sets[fam], robot, s, clock, a.query_batch, a.timed)
        rows[name] = {"preset": preset, "n_max": n_max, "parameters": param_count_of(preset, n_max),
                      **candidate_row(mdir, a.families, a.n, a.timed)}
    summary = {"command": "python -m experiments.studies.scale " + " ".join(sys.argv[1:] if argv is None else argv),
               "device": device, "n": a.n, "timed": a.timed, "families": list(a.families),
               "settings_file": str(a.settings), "settings": dataclasses.asdict(s),
               "recipe": ", ".join(f"{k} {v}" for k, v in overrides), "rows": rows, "choice": choose(rows),
               "rule": f"fastest complete candidate within {SR_TOLERANCE} of the best mean SR"}
    a.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(a.out / "summary.json", json.dumps(metrics.json_safe(summary), indent=1))
    text = render(summary)
    atomic_write_text(a.out / "table.md", text)
    print(text, flush=True)
    print(f"[scale] {'complete' if going else 'stopped at the deadline (rerun to resume)'} ({clock.elapsed():.0f} s)", flush=True)
    return summary


if __name__ == "__main__":
    run_main(main)
