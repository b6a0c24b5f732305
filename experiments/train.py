"""Train GADGET's diffusion model on a folder of dataset shards (data-parallel, resumable).

    python -m experiments.train --data data/train --out runs/train_small --preset small
    python -m experiments.train --data data/train --out runs/train_full --preset full     # GPU

Writes into `--out`:
    checkpoints/<step>/   orbax checkpoints (atomic), every `--save-every` steps and at the end
    metrics.csv           step, loss, lr, grad_norm, time_s, traj_per_s (mean over each log interval)
    training_curve.png    loss, learning rate and gradient norm against step
    config.json           the ModelConfig and TrainConfig of the run

Rerunning the same command after a kill resumes from the latest checkpoint: the same step, the same
data order (a function of seed and step) and the same RNG (folded from the step), so the metrics
continue exactly as in an uninterrupted run; CSV rows past the checkpoint are dropped first. A
checkpoint whose ModelConfig differs from the requested one stops the run with a CheckpointError.

Data parallelism: one `jax.sharding.Mesh` over all devices (axis 'data'); the batch is sharded on
its leading axis, the state replicated. The same code runs on one device, several, or several hosts
(`--distributed` calls `jax.distributed.initialize()`; each process loads its slice of each batch).

`--model mpnet|dp3` trains one of the paper's learned baselines on the same shards instead of GADGET
(`gadget_jax.baselines.mpnet`, `gadget_jax.baselines.dp3`; their configs and presets live there, their checkpoints hold
the same items and load with `gadget_jax.baselines.load`):

    python -m experiments.train --model mpnet --data data/train --out checkpoints/mpnet_panda --preset small
    python -m experiments.train --model dp3 --data data/train --out runs/dp3_full --preset full      # GPU

`--no-scene` trains the same network without scene conditioning (`ModelConfig.scene_conditioning`
False: no encoder, context from start and goal only), the prior of the MPD baseline:

    python -m experiments.train --data data/train --out checkpoints/mpd_panda --preset small --no-scene

`--init-from <checkpoint>` fine-tunes: a fresh run whose weights start from that GADGET checkpoint's EMA
weights (same model config) instead of a random init, e.g. the shipped sphere model on a mixed set:

    python -m experiments.train --data data/train_mixed --out runs/gadget_mixed_ft --preset small \
        --init-from checkpoints/gadget_panda --batch 128 --steps 2000 --lr 2e-4

Presets (model + training): `small` for CPU (`make train`; ~0.5 s per batch of 64 on 2 cores, 2000
steps by default), `full` for a GPU, `tiny` for tests. The horizon T and the point count N_max are
taken from the dataset, the joint limits from `--robot`.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import pathlib
import sys
import time
from collections.abc import Callable

import jax
import numpy as np

from gadget_jax.baselines import registry as baselines
from gadget_jax.errors import CheckpointError, ConfigurationError, GadgetError
from gadget_jax.model.checkpoint import (
    CHECKPOINT_SUBDIR,
    check_config,
    latest_step,
    make_manager,
    read_model_config,
    restore_train_state,
    save,
)
from gadget_jax.model.checkpoint import load as load_checkpoint
from gadget_jax.model.config import ModelConfig, TrainConfig, to_dict
from gadget_jax.model.data import Batcher, Dataset, check_dataset, load_shards
from gadget_jax.model.network import param_count
from gadget_jax.model.train import init_train_state, step_key, train_step

PRESETS = ("tiny", "small", "medium", "full")  # medium: GADGET's scale-study candidate, DP3's GPU preset (no MPNet)
MODELS = ("gadget", "mpnet", "dp3")
# training presets of the baselines (the model presets are MPNetConfig / DP3Config.<preset>()):
# small = CPU (2 cores); full = GPU: DP3's published optimisation (batch 128, lr 1e-4, 500 warm-up steps,
# weight decay 1e-6, EMA 0.9999, 3000 epochs of the 9,873 training trajectories ~ 231k steps; AdamW's
# betas are optax's (0.9, 0.999), DP3 used (0.95, 0.999)); MPNet's with AdamW instead of its Adagrad
BASELINE_TRAIN = {
    ("mpnet", "tiny"): TrainConfig(batch_size=16, num_steps=300, warmup_steps=20, save_every=100, learning_rate=1e-3),
    ("mpnet", "small"): TrainConfig(batch_size=32, num_steps=1500, learning_rate=1e-3, warmup_steps=100,
                                    save_every=100, log_every=10),
    # full: 40,000 steps, so that the training fits one device call (a partial training cannot travel: its Adam state
    # is ~30 MB). On 2026-12-25 an H100 ran 87 steps/s with DP3 training beside it, likely a lower bound for MPNet
    # alone: 40,000 steps <= 460 s. The preset of 2026-12-18 had 100,000 steps (~1,150 s at that rate).
    ("mpnet", "full"): TrainConfig(batch_size=256, num_steps=40_000, learning_rate=5e-4, warmup_steps=1000,
                                   save_every=5000, log_every=100),
    ("dp3", "tiny"): TrainConfig(batch_size=16, num_steps=300, warmup_steps=20, save_every=100, learning_rate=1e-3),
    # 2400 steps: at 600 (the preset of 2026-12-18) the loss was still falling and samples jumped off their ends
    ("dp3", "small"): TrainConfig(batch_size=32, num_steps=2400, learning_rate=1e-3, warmup_steps=100,
                                  save_every=100, log_every=10),
    # medium (the GPU preset that fits one device call): DP3's published batch, lr, warm-up and weight decay for 16k
    # steps (~210 epochs of the 9,873 trajectories against the published 3,000), EMA 0.999 (the published 0.9999
    # would average over most of so short a run). 16,000 steps <= 430 s at the 37 steps/s an H100 ran with MPNet
    # beside it on 2026-12-25, likely a lower bound for DP3 alone (the preset of 2026-12-24 had 30,000, ~810 s at that rate)
    ("dp3", "medium"): TrainConfig(batch_size=128, num_steps=16_000, learning_rate=1e-4, warmup_steps=500,
                                   weight_decay=1e-6, ema_decay=0.999, save_every=2000, log_every=100),
    ("dp3", "full"): TrainConfig(batch_size=128, num_steps=231_000, learning_rate=1e-4, warmup_steps=500,
                                 weight_decay=1e-6, ema_decay=0.9999, save_every=5000, log_every=100),
}
CSV_FIELDS = ("step", "loss", "lr", "grad_norm", "time_s", "traj_per_s")


def configs_for(preset: str, robot: str, horizon: int, num_points: int, **train_overrides) -> tuple[ModelConfig,
                                                                                                  TrainConfig]:
    """Model and training configs of a preset, for a robot and a dataset's T and N_max.

    Args:
        preset: one of `PRESETS`.
        robot: robot name (its joint limits define the normalisation).
        horizon, num_points: the dataset's T and N_max.
        **train_overrides: TrainConfig fields to override (None values are ignored).
    """
    from gadget_jax.robot.arm import load_robot

    cfg = getattr(ModelConfig, preset)().with_robot(robot, np.asarray(load_robot(robot).q_limits)).with_horizon(horizon)
    cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, num_points=num_points))
    tcfg = TrainConfig.full() if preset == "full" else TrainConfig.small()
    if preset == "tiny":
        tcfg = dataclasses.replace(tcfg, batch_size=16, num_steps=300, save_every=100, warmup_steps=20)
    tcfg = dataclasses.replace(tcfg, **{k: v for k, v in train_overrides.items() if v is not None})
    return cfg, tcfg


def baseline_configs_for(model: str, preset: str, robot: str, horizon: int, num_points: int,
                         **train_overrides) -> tuple:
    """Model and training configs of a baseline ("mpnet" or "dp3") preset, for a robot and a dataset's T
    and N_max (the baseline's `robot`, `q_limits`, `dof`, `horizon` and point count are set from them)."""
    from gadget_jax.robot.arm import load_robot

    cls = baselines.config_class(model)
    cfg = getattr(cls, preset)()
    lims = tuple((round(float(lo), 6), round(float(hi), 6)) for lo, hi in np.asarray(load_robot(robot).q_limits))
    cfg = dataclasses.replace(cfg, robot=robot, q_limits=lims, dof=len(lims), horizon=int(horizon))
    if model == "mpnet":
        cfg = dataclasses.replace(cfg, encoder=dataclasses.replace(cfg.encoder, num_points=num_points))
    else:
        cfg = dataclasses.replace(cfg, num_points=num_points)
    tcfg = dataclasses.replace(BASELINE_TRAIN[(model, preset)],
                               **{k: v for k, v in train_overrides.items() if v is not None})
    return cfg, tcfg


@dataclasses.dataclass(frozen=True)
class ModelAPI:
    """What `run` needs of a model family: its training functions, checkpoint reader and shapes."""

    name: str
    init_train_state: Callable
    train_step: Callable
    restore_train_state: Callable
    read_config: Callable
    dims: Callable  # cfg -> (T, dof, N_max) the dataset must have
    loss_title: str


def model_api(cfg) -> ModelAPI:
    """The `ModelAPI` of a config: GADGET for a `ModelConfig`, else the baseline named by `cfg.model`."""
    if isinstance(cfg, ModelConfig):
        return ModelAPI("gadget", init_train_state, train_step, restore_train_state, read_model_config,
                        lambda c: (c.denoiser.horizon, c.denoiser.dof, c.encoder.num_points),
                        "DDPM loss (interior waypoints)")
    import importlib

    mod = importlib.import_module(baselines.KINDS[cfg.model][0])
    if cfg.model == "mpnet":
        dims, title = (lambda c: (c.horizon, c.dof, c.encoder.num_points)), "MPNet next-state MSE (dropout on)"
    else:
        dims, title = (lambda c: (c.horizon, c.dof, c.num_points)), "DP3 x0 MSE (interior waypoints)"
    return ModelAPI(cfg.model, mod.init_train_state, mod.train_step, baselines.restore_train_state,
                    lambda path: baselines.read_config(path, cfg.model), dims, title)


def make_mesh() -> jax.sharding.Mesh:
    """A 1-D mesh over every device of every process, axis name 'data'."""
    return jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))


def _prepare_csv(path: pathlib.Path, keep_upto: int | None) -> float:
    """Start a fresh CSV, or (resuming) keep only rows with step <= keep_upto. Returns the time offset."""
    rows = []
    if keep_upto is not None and path.exists():
        with path.open() as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= keep_upto]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)
    return float(rows[-1]["time_s"]) if rows else 0.0


def read_metrics(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """metrics.csv as columns of float arrays."""
    with pathlib.Path(path).open() as f:
        rows = list(csv.DictReader(f))
    return {k: np.asarray([float(r[k]) for r in rows]) for k in CSV_FIELDS}


def plot_curves(csv_path: pathlib.Path, png_path: pathlib.Path, loss_title: str = "DDPM loss (interior waypoints)",
                suptitle: str | None = None) -> None:
    """Loss (log scale), learning rate and gradient norm against step, from metrics.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(csv_path)
    if not len(m["step"]):
        return
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.6), constrained_layout=True)
    ax[0].semilogy(m["step"], m["loss"])
    ax[0].set(title=loss_title, xlabel="step", ylabel="MSE")
    ax[1].plot(m["step"], m["lr"])
    ax[1].set(title="learning rate", xlabel="step")
    ax[2].semilogy(m["step"], m["grad_norm"])
    ax[2].set(title="gradient norm (before clipping)", xlabel="step")
    for a in ax:
        a.grid(alpha=0.3)
    if suptitle:
        fig.suptitle(suptitle)
    tmp = png_path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, png_path)


def run(cfg, tcfg: TrainConfig, data: Dataset | str | os.PathLike | list, out_dir: str | os.PathLike, *,
        progress: bool = True, require_resume: bool = False, stop_after: int | None = None,
        init_from: str | os.PathLike | None = None, data_label: str | None = None) -> dict:
    """Train (or resume) into `out_dir`. See the module docstring for what is written.

    Args:
        cfg, tcfg: the model and training configs (a `ModelConfig` for GADGET, an `MPNetConfig` or
            `DP3Config` for a baseline: `model_api` picks the training functions).
        data: a loaded `Dataset`, a folder of `shard_*.npz` or a list of such folders.
        out_dir: run directory.
        progress: show a tqdm bar (process 0 only).
        require_resume: raise CheckpointError if there is no checkpoint to resume from.
        stop_after: stop once this many steps are done, without a final checkpoint (simulates a kill;
            used by the resume tests).
        init_from: fine-tune: a GADGET checkpoint (run dir, its checkpoints/ or a step dir) whose EMA
            weights start a fresh run instead of a random init; its ModelConfig must equal `cfg`. Used only
            when `out_dir` holds no checkpoint yet (a resumed run continues from its own).
        data_label: what `config.json` names as the data when `data` is a loaded `Dataset` (the CLI
            passes its --data).

    Returns:
        Summary dict: start_step, end_step, last logged loss, parameter count, and the median over
        log intervals of this run's trajectories per second.

    Raises:
        ConfigurationError: batch not divisible by the device count, or data not matching the model.
        CheckpointError: a checkpoint in `out_dir` (or `init_from`) saved with a different ModelConfig.
        DatasetError: missing or malformed shards.
    """
    out = pathlib.Path(out_dir)
    api = model_api(cfg)
    lead = jax.process_index() == 0
    num_dev = jax.device_count()
    if tcfg.batch_size % num_dev:
        raise ConfigurationError(f"batch size {tcfg.batch_size} must be divisible by the number of devices "
                                 f"({num_dev}) for data parallelism")
    ckpt_dir = out / CHECKPOINT_SUBDIR
    start = latest_step(ckpt_dir)
    if start is None and require_resume:
        raise CheckpointError(f"--resume given but there is no finished checkpoint in {ckpt_dir}")
    if start is not None:  # a config mismatch is the most useful error: report it before anything else
        check_config(api.read_config(ckpt_dir), cfg, str(ckpt_dir / str(start)))
    if init_from is not None and api.name != "gadget":
        raise ConfigurationError(f"init_from (fine-tuning) is for GADGET checkpoints, not for model {api.name!r}")
    init_params = None
    if init_from is not None and start is None:
        init_params, _ = load_checkpoint(init_from, expected_cfg=cfg)  # CheckpointError names the differing fields
    ds = data if isinstance(data, Dataset) else load_shards(data)
    check_dataset(ds, *api.dims(cfg), np.asarray(cfg.q_limits))
    curve_title = (f"{api.name}: {ds.num_examples} training trajectories, batch {tcfg.batch_size}, "
                   f"{num_dev} x {jax.devices()[0].device_kind}")
    mesh = make_mesh()
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    batch_sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    out.mkdir(parents=True, exist_ok=True)
    if start is not None:
        state = api.restore_train_state(ckpt_dir, cfg, tcfg, sharding=replicated)
        start = int(jax.device_get(state.step))
    elif init_params is not None:
        state = jax.device_put(init_train_state(cfg, tcfg, params=init_params), replicated)
    else:
        state = jax.device_put(api.init_train_state(cfg, tcfg), replicated)
    start_step = start or 0
    csv_path, png_path = out / "metrics.csv", out / "training_curve.png"
    time_offset = _prepare_csv(csv_path, start) if lead else 0.0
    if lead:
        record = {"model_family": api.name, "model": to_dict(cfg), "train": to_dict(tcfg), "devices": num_dev,
                  "data": ((data_label or "<in memory>") if isinstance(data, Dataset) else
                           str(data) if isinstance(data, str | os.PathLike) else ",".join(map(str, data)))}
        if init_from is not None:
            record["init_from"] = str(init_from)
        (out / "config.json").write_text(json.dumps(record, indent=1))
        what = (f"resuming at step {start_step}" if start is not None
                else f"fine-tuning {init_from}" if init_from is not None else "starting")
        print(f"[train] {api.name} {what}: {param_count(state.params) / 1e6:.2f}M params, {ds.num_examples} trajectories "
              f"({ds.num_shards} shards), batch {tcfg.batch_size} over {num_dev} x {jax.devices()[0].device_kind}, "
              f"{tcfg.num_steps} steps -> {out}", flush=True)

    mngr = make_manager(ckpt_dir, keep=tcfg.keep_checkpoints)
    batcher = Batcher(ds, tcfg.batch_size, tcfg.seed)
    end = tcfg.num_steps if stop_after is None else min(tcfg.num_steps, stop_after)
    bar = None
    if progress and lead:
        from tqdm import tqdm

        bar = tqdm(total=tcfg.num_steps, initial=min(start_step, tcfg.num_steps), unit="step", dynamic_ncols=True)
    t_run = time.perf_counter()
    t_log, pending, last, rates = t_run, [], {}, []
    csv_file = csv_path.open("a", newline="") if lead else None
    writer = csv.DictWriter(csv_file, CSV_FIELDS) if lead else None
    try:
        for step in range(start_step, end):
            local = batcher.get(step, jax.process_index(), jax.process_count())
            batch = jax.tree.map(lambda v: jax.make_array_from_process_local_data(batch_sharding, v), local)
            state, metrics = api.train_step(state, batch, step_key(state), cfg=cfg, tcfg=tcfg)
            pending.append(metrics)
            done = step + 1
            if done % tcfg.log_every == 0 or done == tcfg.num_steps:
                vals = jax.device_get(pending)
                now = time.perf_counter()
                rate = len(pending) * tcfg.batch_size / (now - t_log)
                rates.append(rate)
                last = {k: float(np.mean([v[k] for v in vals])) for k in ("loss", "grad_norm")}
                last["lr"] = float(vals[-1]["lr"])
                if lead:
                    writer.writerow({"step": done, **last, "time_s": time_offset + now - t_run, "traj_per_s": rate})
                    csv_file.flush()
                pending, t_log = [], now
                if bar is not None:
                    bar.set_postfix(loss=f"{last['loss']:.4f}", lr=f"{last['lr']:.2e}", gnorm=f"{last['grad_norm']:.2f}")
            if bar is not None:
                bar.update()
            if done % tcfg.save_every == 0 or done == tcfg.num_steps:
                save(mngr, state, cfg, tcfg)
                if lead:
                    plot_curves(csv_path, png_path, api.loss_title, curve_title)
        mngr.wait_until_finished()
    finally:
        mngr.close()
        if bar is not None:
            bar.close()
        if csv_file is not None:
            csv_file.close()
    if lead:
        plot_curves(csv_path, png_path, api.loss_title, curve_title)
    end_step = int(jax.device_get(state.step))
    summary = {"start_step": start_step, "end_step": end_step, "loss": last.get("loss"),
               "params": param_count(state.params), "traj_per_s": float(np.median(rates)) if rates else None}
    if lead:
        print(f"[train] done: step {end_step}, loss {summary['loss']}, {summary['traj_per_s'] or 0:.0f} traj/s, "
              f"curve {png_path}", flush=True)
    return summary


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description="Train the GADGET diffusion model (resumes from --out automatically).")
    ap.add_argument("--data", default="data/train",
                    help="folder of shard_*.npz, or several separated by commas (their shards in that order)")
    ap.add_argument("--out", type=pathlib.Path, default=None, help="run directory (default runs/train_<preset>)")
    ap.add_argument("--model", choices=MODELS, default="gadget",
                    help="gadget (default) or one of the learned baselines: mpnet, dp3")
    ap.add_argument("--preset", choices=PRESETS, default="small")
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--steps", type=int, default=None, help="total optimiser steps (preset default)")
    ap.add_argument("--batch", type=int, default=None, help="global batch size (preset default)")
    ap.add_argument("--lr", type=float, default=None, help="peak learning rate (preset default)")
    ap.add_argument("--save-every", type=int, default=None)
    ap.add_argument("--log-every", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--p-drop", type=float, default=None, help="CFG condition dropout probability")
    ap.add_argument("--no-scene", action="store_true",
                    help="no scene conditioning: context from (q_start, q_goal) only (the MPD baseline's prior)")
    ap.add_argument("--resume", action="store_true", help="require a checkpoint in --out to resume from")
    ap.add_argument("--init-from", type=pathlib.Path, default=None,
                    help="fine-tune: start from this GADGET checkpoint's EMA weights (same model config; "
                         "e.g. checkpoints/gadget_panda) instead of a random init")
    ap.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() (multi-host)")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if a.distributed:
        jax.distributed.initialize()
    if a.model != "gadget" and (a.no_scene or a.p_drop is not None):
        ap.error(f"--no-scene and --p-drop are GADGET options, not for --model {a.model}")
    if a.model != "gadget" and (a.model, a.preset) not in BASELINE_TRAIN:
        ap.error(f"--model {a.model} has no --preset {a.preset}; it has "
                 f"{', '.join(p for m, p in BASELINE_TRAIN if m == a.model)}")
    ds = load_shards([pathlib.Path(d) for d in a.data.split(",") if d])
    overrides = dict(num_steps=a.steps, batch_size=a.batch, learning_rate=a.lr, save_every=a.save_every,
                     log_every=a.log_every, seed=a.seed)
    if a.model == "gadget":
        cfg, tcfg = configs_for(a.preset, a.robot, ds.horizon, ds.num_points, p_drop=a.p_drop, **overrides)
        if a.no_scene:
            cfg = dataclasses.replace(cfg, scene_conditioning=False)
        default_out = pathlib.Path("runs") / f"train_{a.preset}"
    else:
        cfg, tcfg = baseline_configs_for(a.model, a.preset, a.robot, ds.horizon, ds.num_points, **overrides)
        default_out = pathlib.Path("runs") / f"{a.model}_{a.preset}"
    return run(cfg, tcfg, ds, a.out or default_out, progress=not a.no_progress, require_resume=a.resume,
               init_from=a.init_from, data_label=a.data)


if __name__ == "__main__":
    try:
        main()
    except GadgetError as e:  # typed, explained errors: no traceback
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(2)
