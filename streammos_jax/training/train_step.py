"""The jitted `train_step(state, batch) -> (state, metrics)`, and train-state creation."""
from __future__ import annotations

from typing import Any, Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax

from streammos_jax.model import streammos as model
from streammos_jax.training import losses, optim
from streammos_jax.training.state import TrainState

BATCH_KEYS = ("feats_BxTxFxPx7", "valid_BxTxFxP", "mos_BxTxP", "movable_BxTxP")
OPTIONAL_BATCH_KEYS = ("coords_BxTxFxPx4",)   # host-computed grid coordinates (data.features)
WINDOW_ORDERS = ("newest_first", "oldest_first")


def create_state(config, stage: int, schedule: Callable, rng: jax.Array) -> tuple[TrainState, optax.GradientTransformation]:
  """A fresh train state (params initialised from `rng`) and its optimiser."""
  init_rng, state_rng = jax.random.split(rng)
  variables = jax.jit(lambda r: model.init_variables(config, r, model.example_window(config)))(init_rng)
  params, batch_stats = variables["params"], variables.get("batch_stats", {})
  tx = optim.make_optimizer(config.train, schedule, params, stage)
  state = TrainState(params=params, batch_stats=batch_stats, opt_state=tx.init(params),
                     step=jnp.zeros((), jnp.int32), rng=state_rng)
  return state, tx


def _window(batch: dict, t: int) -> dict:
  return {"feats_BxFxPx7": batch["feats_BxTxFxPx7"][:, t], "valid_BxFxP": batch["valid_BxTxFxP"][:, t],
          "mos_BxP": batch["mos_BxTxP"][:, t], "movable_BxP": batch["movable_BxTxP"][:, t]}


def _frozen_merge(params, mask):
  """Stops the gradient at every frozen leaf, so XLA drops their backward pass."""
  return jax.tree_util.tree_map(lambda p, m: p if m == "train" else jax.lax.stop_gradient(p), params, mask)


def make_train_step(config, stage: int, tx: optax.GradientTransformation, schedule: Callable) -> Callable:
  """`train_step(state, batch) -> (state, metrics)`: loss averaged over the T windows of a run,
  gradients through the memory across them (backpropagation through time)."""
  run_length = config.data.run_length
  loss_window = losses.stage1_loss if stage == 1 else losses.stage2_loss
  order = config.data.window_order
  if order not in WINDOW_ORDERS:
    raise ValueError(f"data.window_order={order!r}; expected one of {WINDOW_ORDERS}")

  def loss_fn(params, batch_stats, batch, rng, mask):
    params = _frozen_merge(params, mask)
    if order == "newest_first":   # authors: the memory flows from the newest window backwards
      batch = {k: v[:, ::-1] for k, v in batch.items()}
    b = batch["feats_BxTxFxPx7"].shape[0]
    memory = model.initial_memory(params, config, b)
    windows = {k: batch[k] for k in ("feats_BxTxFxPx7", "valid_BxTxFxP") + OPTIONAL_BATCH_KEYS
               if k in batch}
    outputs, _, new_bs = model.stream_scan(config, params, batch_stats, memory, windows,
                                           train=True, rng=rng)
    total, parts = 0.0, {}
    for t in range(run_length):
      out_t = {k.replace("_BxT", "_B"): v[:, t] for k, v in outputs.items()}
      loss_t, parts_t = loss_window(out_t, _window(batch, t), config.train)
      total = total + loss_t / run_length
      for k, v in parts_t.items():
        parts[k] = parts.get(k, 0.0) + v / run_length
    return total, (new_bs, parts)

  def train_step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
    rng, step_rng = jax.random.split(state.rng)
    mask = optim.trainable_mask(state.params, stage)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, (new_bs, parts)), grads = grad_fn(state.params, state.batch_stats, batch, step_rng, mask)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step), **parts}
    new_state = state.replace(params=params, batch_stats=new_bs, opt_state=opt_state,
                              step=state.step + 1, rng=rng)
    return new_state, metrics

  return train_step


def data_mesh() -> jax.sharding.Mesh:
  """A 1-D mesh over every local device; the batch is split along it."""
  return jax.sharding.Mesh(np.array(jax.devices()), ("data",))


def jit_train_step(train_step: Callable, mesh: jax.sharding.Mesh,
                   compiler_options: dict | None = None) -> Callable:
  """Data-parallel jit: state replicated, batch sharded on its leading axis.

  `compiler_options`: `xla_options.compiler_options(config)` (the CPU convolution library).
  """
  repl = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
  return jax.jit(train_step, in_shardings=(repl, batch_sharding(mesh)), out_shardings=(repl, repl),
                 donate_argnums=(0,), compiler_options=compiler_options)


def batch_sharding(mesh: jax.sharding.Mesh) -> jax.sharding.NamedSharding:
  return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))


def put_batch(batch: dict, mesh: jax.sharding.Mesh) -> dict:
  """Moves a host batch onto the mesh (global arrays, split along the batch axis)."""
  sharding = batch_sharding(mesh)
  return {k: jax.device_put(batch[k], sharding) for k in BATCH_KEYS + OPTIONAL_BATCH_KEYS
          if k in batch}
