"""Shared plumbing of the learned baselines (`gadget_jax.baselines.mpnet`, `gadget_jax.baselines.dp3`): parameter
initialisation, training state, the optimiser step and checkpoints.

The GADGET network keeps its own versions (`gadget_jax.model.init_params`, `gadget_jax.model.train`,
`gadget_jax.model.checkpoint`), which are tied to `ModelConfig`. The baselines reuse their generic parts
(`TrainState`, `make_optimizer`, `ema_update`, `learning_rate_schedule`, the orbax manager and
`checkpoint.save`, `read_config_json`, `restore_item`) and add what depends on the model's config type:

* every baseline config carries a constant `model` field ("mpnet" or "dp3"), saved in the
  checkpoint's `model_config` item; `read_config` dispatches on it, so a GADGET checkpoint (no such
  field) or the other baseline's checkpoint is refused with a `CheckpointError`;
* `fast_init` draws every kernel from one normal draw (the trick of `model.init_params`, whose
  reason is compile time on CPU), for any Flax module.
"""

from __future__ import annotations

import importlib
import math
import os
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from gadget_jax.errors import CheckpointError, ConfigurationError, GadgetError
from gadget_jax.model.checkpoint import check_config, read_config_json, resolve, restore_item
from gadget_jax.model.config import TrainConfig, from_dict
from gadget_jax.model.train import TrainState, ema_update, learning_rate_schedule, make_optimizer

# model name -> (module, config class name)
KINDS = {"mpnet": ("gadget_jax.baselines.mpnet", "MPNetConfig"), "dp3": ("gadget_jax.baselines.dp3", "DP3Config")}


def fast_init(shapes: Any, key: jax.Array) -> dict:
    """Parameters for the abstract `params` tree `shapes` (from `jax.eval_shape` of `Module.init`).

    LeCun-normal kernels (std 1 / sqrt(fan_in), fan_in = all but the last kernel axis), zero biases,
    unit norm scales, PReLU slopes 0.25 (PyTorch's default, which MPNet used). All kernels come from
    one `jax.random.normal` draw, sliced per parameter (see `gadget_jax.model.init_params`).

    Raises:
        GadgetError: a parameter name with no initialiser.
    """
    flat = traverse_util.flatten_dict(shapes)
    kernels = [p for p in flat if p[-1] == "kernel"]
    sizes = [math.prod(flat[p].shape) for p in kernels]
    z = jax.random.normal(key, (max(1, sum(sizes)),), jnp.float32)
    offsets = dict(zip(kernels, np.cumsum([0] + sizes[:-1]).tolist(), strict=True))
    out = {}
    for path, sd in flat.items():
        name, shape = path[-1], sd.shape
        if name == "kernel":
            draw = z[offsets[path]:offsets[path] + math.prod(shape)].reshape(shape)
            out[path] = draw / math.sqrt(max(1, math.prod(shape[:-1])))
        elif name == "bias":
            out[path] = jnp.zeros(shape, sd.dtype)
        elif name == "scale":
            out[path] = jnp.ones(shape, sd.dtype)
        elif name == "negative_slope":
            out[path] = jnp.full(shape, 0.25, sd.dtype)
        else:
            raise GadgetError(f"fast_init: no initialiser for parameter {'/'.join(path)}")
    return traverse_util.unflatten_dict(out)


def init_train_state(params: Any, tcfg: TrainConfig) -> TrainState:
    """A fresh `TrainState` around `params` (EMA copy, optimiser state, base key from `tcfg.seed`)."""
    rng = jax.random.fold_in(jax.random.key(tcfg.seed), 1)
    opt_state = jax.jit(make_optimizer(tcfg, params).init)(params)
    return TrainState(step=jnp.zeros((), jnp.int32), params=params, ema_params=params, opt_state=opt_state,
                      rng=jax.random.key_data(rng))


def apply_step(state: TrainState, loss_fn: Callable[[Any], jax.Array],
               tcfg: TrainConfig) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimiser step of `loss_fn(params)` (clip, AdamW, EMA), as `gadget_jax.model.train.train_step`.

    Call inside a jitted function. Returns the new state and the metrics `loss`, `grad_norm`, `lr`.
    """
    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    tx = make_optimizer(tcfg, state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    new = state.replace(step=state.step + 1, params=params, opt_state=opt_state,
                        ema_params=ema_update(state.ema_params, params, state.step, tcfg.ema_decay))
    return new, {"loss": loss, "grad_norm": optax.global_norm(grads), "lr": learning_rate_schedule(tcfg)(state.step)}


def config_class(kind: str) -> type:
    """The config class of a baseline ("mpnet" or "dp3").

    Raises:
        ConfigurationError: an unknown name.
    """
    if kind not in KINDS:
        raise ConfigurationError(f"unknown baseline model {kind!r}; allowed: {sorted(KINDS)}")
    module, name = KINDS[kind]
    return getattr(importlib.import_module(module), name)


def read_config(path: str | os.PathLike, kind: str | None = None) -> Any:
    """The baseline config saved in a checkpoint (any path `checkpoint.resolve` accepts).

    Args:
        path: run directory, its `checkpoints/` folder or a `<step>/` folder.
        kind: if given, the checkpoint must hold this baseline.

    Raises:
        CheckpointError: missing or unreadable config, no baseline checkpoint (e.g. a GADGET one), or
            another baseline than `kind`.
    """
    d, where = read_config_json(path)
    saved = d.get("model") if isinstance(d, dict) else None
    if saved not in KINDS:
        raise CheckpointError(f"{where}: not a baseline checkpoint (model_config has no 'model' field in "
                              f"{sorted(KINDS)}; a GADGET checkpoint?)")
    if kind is not None and saved != kind:
        raise CheckpointError(f"{where}: holds a {saved} model, {kind} was requested")
    try:
        return from_dict(config_class(saved), d)
    except GadgetError as e:
        raise CheckpointError(f"{where}: invalid {saved} model_config ({e})") from e


def load(path: str | os.PathLike, kind: str | None = None) -> tuple[Any, Any]:
    """(EMA parameters, config) of a baseline checkpoint, for planning.

    Raises:
        CheckpointError: see `read_config`, or missing / corrupt weights.
    """
    root, step = resolve(path)
    where = root / str(step)
    cfg = read_config(where, kind)
    module = importlib.import_module(KINDS[cfg.model][0])
    abstract = jax.eval_shape(lambda: module.init_params(cfg, jax.random.key(0)))
    return restore_item(where, "params_ema", abstract), cfg


def restore_train_state(path: str | os.PathLike, cfg: Any, tcfg: TrainConfig,
                        sharding: jax.sharding.Sharding | None = None) -> TrainState:
    """The full `TrainState` of a baseline checkpoint, to resume training (config must match `cfg`).

    Raises:
        CheckpointError: missing / corrupt checkpoint or a config mismatch (fields listed).
    """
    root, step = resolve(path)
    where = root / str(step)
    check_config(read_config(where, cfg.model), cfg, str(where))
    module = importlib.import_module(KINDS[cfg.model][0])
    abstract = jax.eval_shape(lambda: module.init_train_state(cfg, tcfg))
    return restore_item(where, "train_state", abstract, sharding)


load_baseline = load  # the package-level name (`gadget_jax.load` is GADGET's `checkpoint.load`)
