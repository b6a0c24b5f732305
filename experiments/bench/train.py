"""Training throughput on this machine: `bench_train()` -> dict of measured numbers (printed too).

For each preset (`small` at batch 64, the `make train` config; `full` at batch 64 for comparison), it
builds the model, runs one compiling step, then times `num_steps` jitted `train_step`s on a fixed
synthetic batch and reports the median step time and trajectories per second (median of the
per-step numbers after compile). Run: `python -m experiments.bench.train [--presets small full]`.
"""

from __future__ import annotations

import argparse
import functools
import statistics
import time

import jax
import numpy as np

from gadget_jax.model.config import ModelConfig, TrainConfig
from gadget_jax.model.network import param_count
from gadget_jax.model.train import Batch, init_train_state, step_key, train_step


def _fake_batch(cfg: ModelConfig, batch_size: int, seed: int = 0) -> Batch:
    """A batch of the right shapes and ranges (values do not affect speed)."""
    rng = np.random.default_rng(seed)
    T, dof, N = cfg.denoiser.horizon, cfg.denoiser.dof, cfg.encoder.num_points
    lim = np.asarray(cfg.q_limits, np.float32)
    q = lambda *s: (lim[:, 0] + rng.uniform(size=s + (dof,)) * (lim[:, 1] - lim[:, 0])).astype(np.float32)  # noqa: E731
    paths = q(batch_size, T)
    return Batch(paths=paths, q_start=paths[:, 0], q_goal=paths[:, -1],
                 points=rng.uniform(-0.5, 1.0, (batch_size, N, 3)).astype(np.float32),
                 mask=rng.uniform(size=(batch_size, N)) < 0.5)


def bench_preset(cfg: ModelConfig, batch_size: int, num_steps: int = 10) -> dict[str, float]:
    """Time `num_steps` training steps of `cfg` at `batch_size` after one compiling step."""
    tcfg = TrainConfig(batch_size=batch_size, num_steps=1000)
    t0 = time.perf_counter()
    state = init_train_state(cfg, tcfg)
    jax.block_until_ready(state)
    t_init = time.perf_counter() - t0
    batch = jax.device_put(_fake_batch(cfg, batch_size))
    step = functools.partial(train_step, cfg=cfg, tcfg=tcfg)
    t0 = time.perf_counter()
    state, m = step(state, batch, step_key(state))
    jax.block_until_ready(m)
    t_compile = time.perf_counter() - t0
    times = []
    for _ in range(num_steps):
        t0 = time.perf_counter()
        state, m = step(state, batch, step_key(state))
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"params": float(param_count(state.params)), "batch": float(batch_size), "init_s": t_init,
            "compile_s": t_compile, "step_s": med, "steps_per_s": 1.0 / med, "traj_per_s": batch_size / med}


def bench_train(presets: tuple[str, ...] = ("small", "full"), batch_size: int = 64,
                num_steps: int = 10) -> dict[str, float | str]:
    """Measure training throughput of the named `ModelConfig` presets on the default device.

    Returns:
        Flat dict `train_<preset>_<metric>`: params, batch, init_s, compile_s, step_s (median),
        steps_per_s and traj_per_s; plus `train_device`.
    """
    out: dict[str, float | str] = {"train_device": f"{jax.devices()[0].device_kind} x {jax.device_count()}"}
    for name in presets:
        r = bench_preset(getattr(ModelConfig, name)(), batch_size, num_steps)
        out.update({f"train_{name}_{k}": v for k, v in r.items()})
        print(f"train {name:5s}: {r['params'] / 1e6:.2f}M params, batch {batch_size}: {r['step_s'] * 1e3:.0f} ms/step "
              f"= {r['steps_per_s']:.2f} steps/s = {r['traj_per_s']:.0f} traj/s (compile {r['compile_s']:.0f} s)",
              flush=True)
    print(f"train device: {out['train_device']}")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["small", "full"])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    a = ap.parse_args(argv)
    bench_train(tuple(a.presets), a.batch, a.steps)


if __name__ == "__main__":
    main()
