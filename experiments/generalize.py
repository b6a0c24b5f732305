r"""Leave-one-family-out transfer (issue #30, item 1): for each held-out scene family, a model trained on
the other families only, evaluated (pure GADGET: diffusion with CBF, no recovery) on the test set of the
family it never saw, beside the model trained the same way on every family.

    python -m experiments.generalize --data data/train_general --out runs/generalize          # GPU (resumes)
    python -m experiments.generalize --data data/train_general --out runs/generalize \
        --mode finetune --init-from checkpoints/gadget_panda --steps 2000 --batch 128 --lr 2e-4
    python -m experiments.generalize --holdout cage,shelf+bookshelf --n 200                   # chosen units

Models (``--holdout``: comma-separated units, each a family or ``a+b`` for several held out together;
default every family in the data alone): ``all`` trains on every family's shards, ``without_<unit>`` on
the shards of the families not in the unit (`gadget_jax.model.data.leave_out`: a shard holds one family,
so no scene of a held-out family is in the training shards; ``split.json`` lists the shards used).
``--shards-per-family N`` keeps the first N shards of each family for every model, so that all models
train on the same shards of the families they share. ``--mode scratch`` (default) trains from a random
init; ``--mode finetune`` starts every model from the EMA weights of ``--init-from``, and the table says
so, with the families those weights had seen where `INIT_FAMILIES` knows them (a held-out family seen
by the initial weights is not unseen, and its row is marked).

Evaluation: `experiments.evaluation.run.run_method` (the benchmark's runner, records and resume rules),
method ``gadget``, on the first ``--n`` problems of ``data/testsets/panda_<family>.json[.gz]``, with
the settings of ``--settings`` (default `experiments/presets/default.json`, Table 1's, fixed on the
validation sets before this study; the study itself chooses nothing, so no validation set is read).
Queries run ``--query-batch`` at a time, untimed: the table reports success rates only.

Output, under ``--out``:

    models/<model>/model.json          what defines the model (data, split rule, mode, training config)
    models/<model>/split.json          the training shards, their families and trajectory counts
    models/<model>/train/              `experiments.train.run`'s run dir (orbax checkpoints, metrics.csv, curve)
    models/<model>/eval/panda_<family>/gadget.jsonl   one record per test problem (+ .paths.npz)
    models/<model>/eval/summary_panda.json            the test sets of those records (`experiments.audit <out>`)
    summary.json, table.md             per held-out family: SR of the model that never saw it and of ``all``

Rerunning the same command resumes: training from the latest checkpoint (every ``--save-every`` steps),
evaluation from the records present (appended per problem). A model folder made with another
``model.json`` stops the run with a ConfigurationError (use another ``--out``). ``--deadline-s`` starts
no training chunk (``--save-every`` steps) or evaluation chunk (`EVAL_CHUNK` problems) that the time
measured so far says would end after that many seconds (a device call's budget); then the table is
written from the records there are. Order of work: ``all`` is trained and evaluated on every held-out
family first (so its checkpoint need not travel with later device calls), then each unit's model is
trained and evaluated; a model whose training has not started starts only if the longest training of
the study so far fits before the deadline (`trained_seconds`).

Code: the split is `gadget_jax.model.data.leave_out`, training `experiments.train.run`, evaluation
`experiments.evaluation.run.run_method`; this module assembles them and writes the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from experiments.cli import enable_compile_cache, run_main
from experiments.evaluation.records import load_method_records
from experiments.evaluation.run import file_id, run_method, testset_file
from experiments.evaluation.settings import EvalSettings, apply_settings_file
from experiments.machine import cpu_description
from experiments.train import PRESETS, configs_for
from experiments.train import run as train_run
from gadget_jax.check import metrics
from gadget_jax.errors import ConfigurationError
from gadget_jax.model.checkpoint import CHECKPOINT_SUBDIR, latest_step, read_model_config
from gadget_jax.model.config import diff_configs
from gadget_jax.model.data import DatasetError, FamilySplit, leave_out, load_shards, shard_family
from gadget_jax.scene.files import atomic_write_text, load_problems

METHOD = "gadget"  # pure diffusion with CBF, no recovery (experiments.eval's method of that name)
EVAL_CHUNK = 50  # about this many problems per run_method call, whole query batches (the deadline is checked between chunks)
TRAIN_OVERHEAD_S = 30.0  # s, loading the shards and compiling, which metrics.csv's time_s leaves out
DEFAULT_SETTINGS = pathlib.Path("experiments/presets/default.json")
ALL = "all"
# the scene families the shipped checkpoints were trained on (their CARD.md files), for --mode finetune
INIT_FAMILIES = {
    "gadget_panda": ("spheres",),
    "gadget_mixed": ("spheres", "bin", "shelf", "tabletop", "tabletop_under", "crate", "cage", "bookshelf"),
}


def parse_holdouts(text: str | None, present: tuple[str, ...]) -> tuple[tuple[str, ...], ...]:
    """``cage,shelf+bookshelf`` -> (("cage",), ("shelf", "bookshelf")); None: every family present, alone.

    Raises:
        ConfigurationError: an empty unit, a family given twice, or one with no shard in the data.
    """
    if text is None:
        return tuple((f,) for f in present)
    units, seen = [], set()
    for item in (t.strip() for t in text.split(",")):
        unit = tuple(f.strip() for f in item.split("+"))
        if not item or not all(unit):
            raise ConfigurationError(f"--holdout {text!r}: empty unit (units are families or a+b, comma-separated)")
        for f in unit:
            if f not in present:
                raise ConfigurationError(f"--holdout: family {f!r} has no shard in the data (present: {', '.join(present)})")
            if f in seen:
                raise ConfigurationError(f"--holdout: family {f!r} given twice")
            seen.add(f)
        units.append(unit)
    return tuple(units)


def model_name(held: tuple[str, ...]) -> str:
    """``all`` for no held-out family, else ``without_<a>+<b>``."""
    return ALL if not held else "without_" + "+".join(held)


@dataclasses.dataclass(frozen=True)
class Study:
    """What defines the study's models (the evaluation settings define its records, `run_method`)."""

    data: tuple[str, ...]
    robot: str
    preset: str
    mode: str  # "scratch" or "finetune"
    init_from: str | None
    shards_per_family: int | None
    train_overrides: tuple[tuple[str, Any], ...]  # TrainConfig fields given on the command line


def model_record(study: Study, held: tuple[str, ...]) -> dict[str, Any]:
    """The ``model.json`` of a model (compared on resume)."""
    init = study.init_from
    saw = INIT_FAMILIES.get(pathlib.Path(init).name) if init else None
    return {"held_out": list(held), "data": list(study.data), "robot": study.robot, "preset": study.preset,
            "mode": study.mode, "init_from": init, "init_families": list(saw) if saw is not None else None,
            "shards_per_family": study.shards_per_family, "train_overrides": dict(study.train_overrides),
            "split_rule": "gadget_jax.model.data.leave_out: whole shards by their family array"}


def shard_key(path: pathlib.Path) -> str:
    """What identifies a shard's content for a resumed split: SHA-256 (16 hex) of its family, scene seeds
    and path array shape (a repacked or regenerated folder under the same file names changes it)."""
    import hashlib

    with np.load(path, allow_pickle=False) as z:
        seeds = z["scene_seed"] if "scene_seed" in z.files else np.zeros(0, np.int64)
        h = hashlib.sha256(f"{shard_family(path)}|{z['paths'].shape}|".encode() + np.asarray(seeds, np.int64).tobytes())
    return h.hexdigest()[:16]


def prepare_model(out: pathlib.Path, study: Study, held: tuple[str, ...],
                  pool: tuple[pathlib.Path, ...] | None = None, name: str | None = None) -> tuple[pathlib.Path, FamilySplit]:
    """The model's folder with its ``model.json`` and ``split.json`` (written on the first run, checked after).

    Args:
        pool: the shards to split (the ``all`` model's training shards, so that a folder that grows between
            runs gives every model the same pool); None: the study's data, cut to ``shards_per_family``.
        name: the folder's name under ``out/models`` (default `model_name(held)`; the scale study names its
            candidates).

    Raises:
        ConfigurationError: the folder holds a model of another definition.
        DatasetError: a recorded training shard is missing, or its family changed.
    """
    mdir = out / "models" / (name or model_name(held))
    mdir.mkdir(parents=True, exist_ok=True)
    rec = model_record(study, held)
    mfile, sfile = mdir / "model.json", mdir / "split.json"
    if mfile.exists():
        old = json.loads(mfile.read_text())
        diff = sorted(k for k in set(old) | set(rec) if old.get(k) != rec.get(k))
        if diff:
            raise ConfigurationError(f"{mdir} holds a model defined otherwise ({', '.join(f'{k}: {old.get(k)!r} != {rec.get(k)!r}' for k in diff)}); "
                                     f"rerun with the same arguments or another --out")
    if sfile.exists():
        s = json.loads(sfile.read_text())
        split = FamilySplit(held_out=tuple(s["held_out"]), train=tuple(map(pathlib.Path, s["train"])),
                            excluded=tuple(map(pathlib.Path, s["excluded"])),
                            families=tuple((f, v["shards"]) for f, v in s["families"].items()))
        for f, key in zip(split.train, s["shard_keys"], strict=True):
            if not f.is_file():
                raise DatasetError(f"{sfile}: training shard {f} is missing (the split is fixed at the first run)")
            if shard_key(f) != key:
                raise DatasetError(f"{sfile}: training shard {f} holds other scenes than at the first run "
                                   f"(another data folder or pack under the same name); use the same data or another --out")
    else:
        split = (leave_out(list(study.data), held, study.shards_per_family) if pool is None
                 else leave_out(list(pool), held))
        trajectories: dict[str, int] = {}
        for f in split.train:
            with np.load(f, allow_pickle=False) as z:
                trajectories[shard_family(f)] = trajectories.get(shard_family(f), 0) + int(z["scene_index"].shape[0])
        atomic_write_text(sfile, json.dumps({
            "held_out": list(held), "train": [str(f) for f in split.train], "excluded": [str(f) for f in split.excluded],
            "shard_keys": [shard_key(f) for f in split.train],
            "families": {f: {"shards": n, "trajectories": trajectories[f]} for f, n in split.families},
            "trajectories": sum(trajectories.values())}, indent=1))
    if not mfile.exists():
        atomic_write_text(mfile, json.dumps(rec, indent=1))
    for f in split.train:  # the guarantee the study rests on, checked on every run
        if shard_family(f) in held:
            raise DatasetError(f"{f}: a shard of held-out family {shard_family(f)!r} is in the training split")
    return mdir, split


def train_configs(study: Study, horizon: int, num_points: int):
    """(ModelConfig, TrainConfig) of every model of the study.

    Raises:
        ConfigurationError: --mode finetune with an --init-from whose model differs from the preset's.
    """
    cfg, tcfg = configs_for(study.preset, study.robot, horizon, num_points, **dict(study.train_overrides))
    if study.mode == "finetune":
        saved = read_model_config(study.init_from)
        diffs = diff_configs(saved, cfg)
        if diffs:
            raise ConfigurationError(f"--init-from {study.init_from}: its model differs from --preset {study.preset}'s "
                                     f"for this data ({'; '.join(diffs)})")
    return cfg, tcfg


class Clock:
    """Wall time since the start and the deadline (None: none)."""

    def __init__(self, deadline_s: float | None) -> None:
        self.t0, self.deadline_s = time.perf_counter(), deadline_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def allows(self, estimate_s: float) -> bool:
        """Whether a chunk estimated to take `estimate_s` ends before the deadline."""
        return self.deadline_s is None or self.elapsed() + estimate_s <= self.deadline_s


def num_steps_of(study: Study) -> int:
    """The training steps of the study's models (the preset's unless --steps is given)."""
    return configs_for(study.preset, study.robot, 64, 1, **dict(study.train_overrides))[1].num_steps  # T, N: any valid


def trained_seconds(models: pathlib.Path, total: int) -> float | None:
    """The longest training time (``metrics.csv``'s last ``time_s``) of the study's finished models, or None:
    the estimate for a model that has not started (a partial training cannot travel between device calls,
    so a model starts only where it can finish)."""
    times = []
    for f in models.glob("*/train/metrics.csv"):
        rows = f.read_text().strip().splitlines()
        if len(rows) > 1 and (latest_step(f.parent / CHECKPOINT_SUBDIR) or 0) >= total:
            times.append(float(rows[-1].split(",")[4]))
    return max(times) if times else None


def train_model(mdir: pathlib.Path, split: FamilySplit, study: Study, clock: Clock) -> bool:
    """Train (or resume) the model in ``mdir/train`` in chunks of ``save_every`` steps while the deadline
    allows. Returns whether training is complete."""
    tdir = mdir / "train"
    total = num_steps_of(study)
    done = latest_step(tdir / CHECKPOINT_SUBDIR) or 0
    if done >= total:
        return True
    before = trained_seconds(mdir.parent, total) if done == 0 else None
    if before is not None and not clock.allows(before + TRAIN_OVERHEAD_S):
        print(f"[generalize] {mdir.name}: deadline: a model took {before:.0f} s to train here, not starting", flush=True)
        return False
    t0 = time.perf_counter()
    ds = load_shards(list(split.train))
    cfg, tcfg = train_configs(study, ds.horizon, ds.num_points)
    print(f"[generalize] {mdir.name}: training {'from ' + study.init_from if study.mode == 'finetune' else 'from scratch'} "
          f"on {ds.num_examples} trajectories ({', '.join(f'{f} {n}' for f, n in split.families)} shards), step {done}/{total}, "
          f"data loaded in {time.perf_counter() - t0:.0f} s", flush=True)
    chunk_s = None
    while done < total:
        if chunk_s is not None and not clock.allows(chunk_s):
            print(f"[generalize] {mdir.name}: deadline: stopping training at step {done}/{total}", flush=True)
            return False
        stop = min(total, (done // tcfg.save_every + 1) * tcfg.save_every)
        t0 = time.perf_counter()
        train_run(cfg, tcfg, ds, tdir, progress=False, stop_after=None if stop >= total else stop,
                  init_from=study.init_from if study.mode == "finetune" else None,
                  data_label=",".join(str(f) for f in split.train[:3]) + f",... ({len(split.train)} shards, split.json)")
        chunk_s = time.perf_counter() - t0
        done = latest_step(tdir / CHECKPOINT_SUBDIR) or 0
        print(f"[generalize] {mdir.name}: step {done}/{total} ({chunk_s:.0f} s this chunk, {clock.elapsed():.0f} s in all)",
              flush=True)
    return True


def index_for_audit(mdir: pathlib.Path, robot_name: str, family: str, set_id: str) -> None:
    """Name a family's test set in ``<mdir>/eval/summary_<robot>.json`` (its file and id), the index by which
    `experiments.audit` finds the problems of the record files beside it (``python -m experiments.audit <out>``)."""
    f = mdir / "eval" / f"summary_{robot_name}.json"
    info = json.loads(f.read_text()) if f.exists() else {
        "about": "the test sets of this model's records, for experiments.audit (experiments.generalize)", "envs": {}}
    entry = {"problems": str(testset_file(robot_name, family)), "problem_set_id": set_id}
    if info["envs"].get(family) != entry:
        info["envs"][family] = entry
        f.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(f, json.dumps(info, indent=1) + "\n")


def evaluate_model(mdir: pathlib.Path, family: str, problems: list, set_id: str, robot, s: EvalSettings,
                   clock: Clock, query_batch: int, timed_first: int = 0) -> bool:
    """Run ``gadget`` with the model's checkpoint on `problems`, in chunks while the deadline allows; the first
    `timed_first` problems alone and timed, the others `query_batch` at a time (`run_method`). A family's records
    are of one device: an unfinished family begun on another device starts over here, its records moved aside
    (`run_method`'s restart_device), so the study's calls may come on either GPU kind.
    Returns whether every problem has a record."""
    env_dir = mdir / "eval" / f"{robot.name}_{family}"
    index_for_audit(mdir, robot.name, family, set_id)
    s = dataclasses.replace(s, checkpoint=str(mdir / "train"))
    chunk_s = None
    while True:
        left = len(problems) - len(load_method_records(env_dir, METHOD, len(problems))) if env_dir.exists() else len(problems)
        if left <= 0:
            return True
        if chunk_s is not None and not clock.allows(chunk_s):
            print(f"[generalize] {mdir.name} on {family}: deadline: {left} problems left", flush=True)
            return False
        t0 = time.perf_counter()
        # whole query batches per chunk: a short last batch is padded to the full batch (sample_paths_batch)
        run_method(METHOD, robot, problems, env_dir, s, set_id=set_id, progress=False,
                   stop_after=query_batch * max(1, round(EVAL_CHUNK / query_batch)), query_batch=query_batch,
                   timed_first=timed_first, restart_device=True)
        chunk_s = time.perf_counter() - t0
        have = len(load_method_records(env_dir, METHOD, len(problems)))
        print(f"[generalize] {mdir.name} on {family}: {have}/{len(problems)} ({chunk_s:.0f} s this chunk, "
              f"{clock.elapsed():.0f} s in all)", flush=True)


def sr_entry(mdir: pathlib.Path, robot_name: str, family: str, n: int) -> dict[str, Any]:
    """SR of a model's records on a family's first n test problems (``complete``: all n have a record)."""
    env_dir = mdir / "eval" / f"{robot_name}_{family}"
    recs = load_method_records(env_dir, METHOD, n) if env_dir.exists() else []
    agg = metrics.aggregate(recs) if recs else {"n": 0, "num_success": 0, "sr": None, "sr_ci95": None}
    return {"n": agg["n"], "num_success": agg["num_success"], "sr": agg["sr"], "sr_ci95": agg["sr_ci95"],
            "complete": len(recs) == n, "records": str(env_dir / f"{METHOD}.jsonl"),
            "devices": sorted({str(r.get("device")) for r in recs})}


def summarize(out: pathlib.Path, study: Study, units: tuple[tuple[str, ...], ...], n: int, s: EvalSettings,
              command: str, device: str) -> dict[str, Any]:
    """Write ``summary.json`` and ``table.md`` from the records on disk."""
    rows = []
    saw = INIT_FAMILIES.get(pathlib.Path(study.init_from).name) if study.init_from else ()
    for unit in units:
        for fam in unit:
            rows.append({"family": fam, "held_out": list(unit), "model": model_name(unit),
                         "unseen": sr_entry(out / "models" / model_name(unit), study.robot, fam, n),
                         "all": sr_entry(out / "models" / ALL, study.robot, fam, n),
                         "init_saw_family": None if saw is None else fam in saw})
    summary = {"command": command, "device": device, "n": n, "method": METHOD, "mode": study.mode,
               "init_from": study.init_from, "data": list(study.data), "shards_per_family": study.shards_per_family,
               "settings": dataclasses.asdict(s), "rows": rows}
    atomic_write_text(out / "summary.json", json.dumps(metrics.json_safe(summary), indent=1))
    atomic_write_text(out / "table.md", render_table(summary))
    return summary


def _devices_note(summary: dict[str, Any]) -> str:
    """Where the table's records were made: the one device of them all, or each device with the cells it made."""
    cells: dict[str, list[str]] = {}
    for r in summary["rows"]:
        for col in ("unseen", "all"):
            for d in r[col].get("devices", []):
                cells.setdefault(d, []).append(f"{r['family']} ({'unseen' if col == 'unseen' else 'all'})")
    if not cells:
        return f"this call on {summary['device']}"
    if len(cells) == 1:
        return f"records on {next(iter(cells))}"
    return "records on " + "; ".join(f"{d}: {', '.join(c)}" for d, c in sorted(cells.items()))


def render_table(summary: dict[str, Any]) -> str:
    """The leave-one-out table (markdown): per family, SR of the model that never saw it and of ``all``."""

    def cell(e: dict[str, Any]) -> str:
        if not e["n"]:
            return "-"
        lo, hi = e["sr_ci95"]
        text = f"{100 * e['sr']:.1f} ({e['num_success']}/{e['n']}; {100 * lo:.1f}-{100 * hi:.1f})"
        return text if e["complete"] else text + " partial"

    how = ("trained from scratch" if summary["mode"] == "scratch"
           else f"fine-tuned from `{summary['init_from']}`")
    lines = [f"Leave-one-family-out, pure GADGET (`{summary['method']}`, no recovery), SR [%] (successes/n; Wilson 95 %) "
             f"on the first {summary['n']} test problems of each family; every model {how} "
             f"({_devices_note(summary)}). Both columns of a row share its problems.", "",
             "| held-out family | model that never saw it | model that saw every family | difference [points] |"
             + (" initial weights saw it |" if summary["mode"] == "finetune" else ""),
             "| --- | --- | --- | --- |" + (" --- |" if summary["mode"] == "finetune" else "")]
    for r in summary["rows"]:
        u, a = r["unseen"], r["all"]
        diff = f"{100 * (u['sr'] - a['sr']):+.1f}" if u["n"] and a["n"] and u["complete"] and a["complete"] else "-"
        fam = r["family"] if len(r["held_out"]) == 1 else f"{r['family']} (held out with {'+'.join(r['held_out'])})"
        row = f"| {fam} | {cell(u)} | {cell(a)} | {diff} |"
        if summary["mode"] == "finetune":
            row += " unknown |" if r["init_saw_family"] is None else (" yes |" if r["init_saw_family"] else " no |")
        lines.append(row)
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    enable_compile_cache()
    ap = argparse.ArgumentParser(description="Leave-one-family-out transfer (resumable). See the module docstring.")
    ap.add_argument("--data", default="data/train_general", help="shard folder(s), comma-separated (make_data output)")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/generalize"))
    ap.add_argument("--holdout", default=None,
                    help="comma-separated held-out units, each a family or a+b (default: every family in the data, alone)")
    ap.add_argument("--shards-per-family", type=int, default=None,
                    help="keep the first N shards of each family for every model (default: all)")
    ap.add_argument("--mode", choices=("scratch", "finetune"), default="scratch")
    ap.add_argument("--init-from", default=None, help="--mode finetune: the checkpoint whose EMA weights start every model")
    ap.add_argument("--preset", choices=PRESETS, default="small", help="model and training preset (experiments.train)")
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--steps", type=int, default=None, help="training steps per model (preset default)")
    ap.add_argument("--batch", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--save-every", type=int, default=None, help="checkpoint interval (= the deadline's training chunk)")
    ap.add_argument("--log-every", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--n", type=int, default=1000, help="first n test problems of each held-out family")
    ap.add_argument("--settings", type=pathlib.Path, default=DEFAULT_SETTINGS, help="EvalSettings JSON (a preset)")
    ap.add_argument("--samples", type=int, default=None, help="diffusion samples per query (default: the settings')")
    ap.add_argument("--query-batch", type=int, default=16, help="queries sampled per device call")
    ap.add_argument("--deadline-s", type=float, default=None,
                    help="start no chunk that would end after this many seconds from the start (device calls)")
    ap.add_argument("--train-only", action="store_true", help="train the models, evaluate nothing")
    a = ap.parse_args(argv)
    if a.mode == "finetune" and not a.init_from:
        ap.error("--mode finetune needs --init-from (e.g. checkpoints/gadget_panda)")
    if a.mode == "scratch" and a.init_from:
        ap.error("--init-from is for --mode finetune")
    if a.n < 1 or a.query_batch < 1 or (a.shards_per_family is not None and a.shards_per_family < 1):
        ap.error("--n, --query-batch and --shards-per-family must be >= 1")
    command = "python -m experiments.generalize " + " ".join(sys.argv[1:] if argv is None else argv)
    overrides = {k: v for k, v in dict(num_steps=a.steps, batch_size=a.batch, learning_rate=a.lr, save_every=a.save_every,
                                       log_every=a.log_every, seed=a.seed).items() if v is not None}
    study = Study(data=tuple(d for d in a.data.split(",") if d), robot=a.robot, preset=a.preset, mode=a.mode,
                  init_from=a.init_from, shards_per_family=a.shards_per_family,
                  train_overrides=tuple(sorted(overrides.items())))
    present = leave_out(list(study.data), (), study.shards_per_family).families
    units = parse_holdouts(a.holdout, tuple(f for f, _ in present))
    s = apply_settings_file(EvalSettings(), a.settings)
    if a.samples is not None:
        s = dataclasses.replace(s, samples=a.samples)
    clock = Clock(a.deadline_s)
    a.out.mkdir(parents=True, exist_ok=True)
    print(f"[generalize] {len(units)} held-out units ({', '.join('+'.join(u) for u in units)}) and '{ALL}'; "
          f"{'from scratch' if a.mode == 'scratch' else 'fine-tuned from ' + a.init_from}; n = {a.n} -> {a.out}", flush=True)

    import jax

    from gadget_jax.robot.arm import load_robot

    robot = load_robot(a.robot)
    device = f"{jax.devices()[0].device_kind} ({jax.default_backend()}), host {cpu_description()}"
    all_dir, all_split = prepare_model(a.out, study, ())
    sets: dict[str, tuple[list, str]] = {}

    def test_set(fam: str) -> tuple[list, str]:
        if fam not in sets:
            path = testset_file(a.robot, fam)
            if not path.exists() and not path.with_name(path.name + ".gz").exists():
                raise ConfigurationError(f"no test set for family {fam!r} at {path} (experiments.data.make_testsets)")
            sets[fam] = (load_problems(path)[:a.n], file_id(path))
        return sets[fam]

    for unit in units:  # fail early on a missing test set, before hours of training
        for fam in unit:
            test_set(fam)
    going = train_model(all_dir, all_split, study, clock)
    for fam in (f for unit in units for f in unit):  # the reference first: its checkpoint then need not travel on
        going = going and (a.train_only or evaluate_model(all_dir, fam, *test_set(fam), robot, s, clock, a.query_batch))
    for unit in units:
        if not going:
            break
        mdir, split = prepare_model(a.out, study, unit, pool=all_split.train)
        going = train_model(mdir, split, study, clock)
        for fam in unit:
            going = going and (a.train_only or evaluate_model(mdir, fam, *test_set(fam), robot, s, clock, a.query_batch))
    summary = summarize(a.out, study, units, a.n, s, command, device)
    print(render_table(summary), flush=True)
    print(f"[generalize] {'complete' if going else 'stopped at the deadline (rerun to resume)'}: "
          f"{a.out / 'table.md'} ({clock.elapsed():.0f} s)", flush=True)
    return summary


if __name__ == "__main__":
    run_main(main)
