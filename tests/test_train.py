"""Training: the loss falls on a tiny dataset; kill-and-resume reproduces the uninterrupted run.

All runs here share one tiny config, so `train_step` compiles once per session. Resume tolerance:
metrics and EMA parameters must agree to 1e-6 (absolute; on CPU they are in fact bitwise equal,
since resuming replays the same data order and per-step keys through the same compiled step).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from synthetic import write_synthetic_shards

from experiments.train import configs_for, read_metrics, run
from gadget_jax.errors import CheckpointError
from gadget_jax.model import checkpoint as ckpt
from gadget_jax.model.config import ModelConfig, TrainConfig
from gadget_jax.model.data import load_shards
from gadget_jax.model.train import ema_update, learning_rate_schedule

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESUME_ATOL = 1e-6
CFG, TCFG = configs_for("tiny", "panda", horizon=16, num_points=64)  # 300 steps, batch 16, save every 100


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    return write_synthetic_shards(tmp_path_factory.mktemp("data"), num_shards=3, scenes_per_shard=8, per_scene=2)


@pytest.fixture(scope="module")
def uninterrupted(data_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted")
    summary = run(CFG, TCFG, load_shards(data_dir), out, progress=False)
    return out, summary


def test_tiny_config_matches_preset():
    assert CFG == ModelConfig.tiny()  # Panda limits from the MJCF round to the preset's literals
    assert (TCFG.num_steps, TCFG.batch_size, TCFG.save_every, TCFG.log_every) == (300, 16, 100, 10)


def test_loss_decreases_on_tiny_dataset(uninterrupted):
    out, summary = uninterrupted
    m = read_metrics(out / "metrics.csv")
    np.testing.assert_array_equal(m["step"], np.arange(10, 301, 10))
    first, last = m["loss"][0], m["loss"][-3:].mean()
    assert first > 0.8  # an untrained eps-predictor is near the noise variance, 1
    assert last < 0.5 * first, f"loss {first:.3f} -> {last:.3f}"
    assert np.all(np.isfinite(m["grad_norm"])) and summary["end_step"] == 300
    assert (out / "training_curve.png").stat().st_size > 10_000
    assert ckpt.latest_step(out / "checkpoints") == 300


def test_kill_and_resume_matches_uninterrupted(uninterrupted, data_dir, tmp_path):
    ref_out, _ = uninterrupted
    ds = load_shards(data_dir)
    out = tmp_path / "resumed"
    # "killed" after step 150: checkpoint at 100, CSV rows up to 150 (rows 110-150 must be dropped)
    first = run(CFG, TCFG, ds, out, progress=False, stop_after=150)
    assert first["end_step"] == 150 and ckpt.latest_step(out / "checkpoints") == 100
    assert read_metrics(out / "metrics.csv")["step"][-1] == 150
    second = run(CFG, TCFG, ds, out, progress=False)
    assert second["start_step"] == 100 and second["end_step"] == 300
    ref, got = read_metrics(ref_out / "metrics.csv"), read_metrics(out / "metrics.csv")
    np.testing.assert_array_equal(got["step"], ref["step"])
    for k in ("loss", "grad_norm", "lr"):
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=RESUME_ATOL, err_msg=k)
    p_ref, _ = ckpt.load(ref_out, expected_cfg=CFG)
    p_got, _ = ckpt.load(out, expected_cfg=CFG)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=RESUME_ATOL), p_got, p_ref)


def test_resume_with_another_model_config_raises(uninterrupted, data_dir):
    out, _ = uninterrupted
    before = (out / "metrics.csv").read_text()
    other = CFG.with_horizon(32)
    with pytest.raises(CheckpointError, match=r"denoiser\.horizon: 16 != 32"):
        run(other, TCFG, load_shards(data_dir), out, progress=False)
    assert (out / "metrics.csv").read_text() == before  # nothing touched


@pytest.mark.slow  # ~20 s on 2 cores; train, kill and resume stay in the default suite
def test_init_from_fine_tunes_the_checkpoint_weights(uninterrupted, data_dir, tmp_path):
    """--init-from: the run starts at the trained loss (not an untrained net's ~1), and its record names
    the source; a checkpoint of another model config is refused before anything is written."""
    src, _ = uninterrupted
    trained = read_metrics(src / "metrics.csv")["loss"]
    tcfg = dataclasses.replace(TCFG, num_steps=20, save_every=20)
    out = tmp_path / "ft"
    summary = run(CFG, tcfg, load_shards(data_dir), out, progress=False, init_from=src, data_label=str(data_dir))
    first = read_metrics(out / "metrics.csv")["loss"][0]
    assert first < 0.5 * trained[0] and first < 2.0 * trained[-3:].mean(), (first, trained[0], trained[-3:])
    assert summary["start_step"] == 0 and summary["end_step"] == 20
    record = json.loads((out / "config.json").read_text())
    assert record["init_from"] == str(src) and record["data"] == str(data_dir)
    with pytest.raises(CheckpointError, match=r"denoiser\.horizon: 16 != 32"):
        run(CFG.with_horizon(32), tcfg, load_shards(data_dir), tmp_path / "other", progress=False, init_from=src)
    assert not (tmp_path / "other").exists()


def test_require_resume_without_checkpoint_raises(data_dir, tmp_path):
    with pytest.raises(CheckpointError, match="no finished checkpoint"):
        run(CFG, TCFG, load_shards(data_dir), tmp_path, progress=False, require_resume=True)


def test_learning_rate_schedule():
    tcfg = TrainConfig(learning_rate=1e-3, warmup_steps=10, num_steps=110, end_lr_factor=0.01)
    lr = learning_rate_schedule(tcfg)
    np.testing.assert_allclose([lr(0), lr(5), lr(10), lr(60), lr(110)], [0.0, 5e-4, 1e-3, 0.5 * (1e-3 + 1e-5), 1e-5],
                               rtol=1e-5, atol=1e-9)


def test_ema_update():
    e, p = {"w": jnp.zeros(3)}, {"w": jnp.ones(3)}
    # warm-up: d = min(decay, (1 + n) / (10 + n)); n = 0 -> 0.1, so the EMA moves 90% of the way
    np.testing.assert_allclose(ema_update(e, p, jnp.int32(0), 0.999)["w"], 0.9 * np.ones(3), rtol=1e-6)
    np.testing.assert_allclose(ema_update(e, p, jnp.int32(10**6), 0.99)["w"], 0.01 * np.ones(3), rtol=1e-4)


def _train_cmd(data_dir, out, *extra):
    return [sys.executable, "-m", "experiments.train", "--data", str(data_dir), "--out", str(out), "--preset", "tiny",
            "--no-progress", *extra]


@pytest.mark.slow
def test_sigkill_and_rerun_matches_uninterrupted(uninterrupted, data_dir, tmp_path):
    """A real kill: SIGKILL the CLI once checkpoint 100 exists, rerun the same command, compare."""
    ref_out, _ = uninterrupted
    out = tmp_path / "killed"
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(_train_cmd(data_dir, out), cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 300
        while ckpt.latest_step(out / "checkpoints") is None and proc.poll() is None and time.time() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, "training finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.kill()
    killed_at = ckpt.latest_step(out / "checkpoints")
    assert killed_at is not None and killed_at < 300
    subprocess.run(_train_cmd(data_dir, out), cwd=ROOT, env=env, check=True, capture_output=True)
    ref, got = read_metrics(ref_out / "metrics.csv"), read_metrics(out / "metrics.csv")
    np.testing.assert_array_equal(got["step"], ref["step"])
    for k in ("loss", "grad_norm", "lr"):
        np.testing.assert_allclose(got[k], ref[k], rtol=0, atol=RESUME_ATOL, err_msg=k)


DATA_PARALLEL_SCRIPT = """
import sys, jax, numpy as np
from experiments.train import configs_for, run, read_metrics
from gadget_jax.model.data import load_shards
from gadget_jax.errors import ConfigurationError
assert jax.device_count() == 2, jax.devices()
cfg, tcfg = configs_for("tiny", "panda", horizon=16, num_points=64, num_steps=40, save_every=20)
ds = load_shards(sys.argv[1])
try:
    run(cfg, configs_for("tiny", "panda", 16, 64, batch_size=15)[1], ds, sys.argv[2] + "_odd", progress=False)
    raise SystemExit("odd batch accepted")
except ConfigurationError as e:
    assert "divisible by the number of devices" in str(e)
run(cfg, tcfg, ds, sys.argv[2], progress=False)
"""


@pytest.mark.slow
def test_data_parallel_two_devices_matches_one(data_dir, tmp_path):
    """The same 40 steps on 2 (virtual CPU) devices and on 1 give the same metrics."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=2")
    subprocess.run([sys.executable, "-c", DATA_PARALLEL_SCRIPT, str(data_dir), str(tmp_path / "two")], cwd=ROOT,
                   env=env, check=True)
    cfg, tcfg = configs_for("tiny", "panda", horizon=16, num_points=64, num_steps=40, save_every=20)
    run(cfg, tcfg, load_shards(data_dir), tmp_path / "one", progress=False)
    one, two = read_metrics(tmp_path / "one" / "metrics.csv"), read_metrics(tmp_path / "two" / "metrics.csv")
    np.testing.assert_array_equal(one["step"], two["step"])
    # the batch mean is reduced across devices in a different order: float32 rounding only
    for k in ("loss", "grad_norm", "lr"):
        np.testing.assert_allclose(two[k], one[k], rtol=1e-4, err_msg=k)
