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
# host-computed grid coordinates (data.features), and given dropout keep-masks (model.streammos)
OPTIONAL_BATCH_KEYS = ("coords_BxTxFxPx4",) + tuple(
    k.replace("_BxP", "_BxTxP") for pair in model.DROPOUT_KEYS.values() for k in pair)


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


def pooled_loss(loss_window: Callable, out: dict, window: dict, cfg_train, replicas: int
                ) -> tuple[jax.Array, dict]:
  """One window's loss as the mean over `replicas` equal slices of the batch, each pooled on its
  own (OHEM's top-k and Lovasz over its samples only): the authors' DDP, where every GPU computes
  its loss on its local batch and the gradients are averaged (`train.replicas`; 1: one pool)."""
  b = next(iter(window.values())).shape[0]
  if b % replicas:
    raise ValueError(f"batch of {b} does not split into train.replicas={replicas} equal parts")
  n = b // replicas
  total, parts = 0.0, {}
  for r in range(replicas):
    part = lambda d: {k: v[r * n:(r + 1) * n] for k, v in d.items()}
    loss_r, parts_r = loss_window(part(out), part(window), cfg_train)
    total = total + loss_r / replicas
    for k, v in parts_r.items():
      parts[k] = parts.get(k, 0.0) + v / replicas
  return total, parts


def _frozen_merge(params, mask):
  """Stops the gradient at every frozen leaf, so XLA drops their backward pass."""
  return jax.tree_util.tree_map(lambda p, m: p if m == "train" else jax.lax.stop_gradient(p), params, mask)


def network_order(batch: dict, config) -> dict:
  """The batch's windows (oldest first on axis 1) in the order the network streams them:
  `data.window_order` 'newest_first' (authors: the memory flows backwards in time) reverses them."""
  if config.data.window_order == "newest_first":
    return {k: v[:, ::-1] for k, v in batch.items()}
  return batch


def hide_past_frames(batch: dict, p: float, rng: jax.Array) -> dict:
  """Marks every past frame of a run invalid with probability `p` per run (`train.hide_past_frames`,
  ours): such a run shows the network the current scans only, so that the memory carried through
  its windows is its one cue of motion."""
  valid = batch["valid_BxTxFxP"]
  hidden_B = jax.random.bernoulli(rng, p, (valid.shape[0],))
  past_F = jnp.arange(valid.shape[2]) > 0
  drop = hidden_B[:, None, None, None] & past_F[None, None, :, None]
  return {**batch, "valid_BxTxFxP": jnp.where(drop, jnp.zeros_like(valid), valid)}


def window_losses(outputs: dict, batch: dict, config, stage: int) -> tuple[jax.Array, dict, list]:
  """The step's loss from the T windows' outputs and the batch, both in network order:
  (mean over windows, its parts averaged likewise, [each window's parts])."""
  loss_window = losses.stage1_loss if stage == 1 else losses.stage2_loss
  replicas = int(config.train.replicas)
  run_length = config.data.run_length
  total, parts, per_window = 0.0, {}, []
  for t in range(run_length):
    out_t = {k.replace("_BxT", "_B"): v[:, t] for k, v in outputs.items()}
    loss_t, parts_t = pooled_loss(loss_window, out_t, _window(batch, t), config.train, replicas)
    per_window.append({"total": loss_t, **parts_t})
    total = total + loss_t / run_length
    for k, v in parts_t.items():
      parts[k] = parts.get(k, 0.0) + v / run_length
  return total, parts, per_window


def make_train_step(config, stage: int, tx: optax.GradientTransformation, schedule: Callable,
                    inspect: bool = False) -> Callable:
  """`train_step(state, batch) -> (state, metrics)`: loss averaged over the T windows of a run,
  gradients through the memory across them (backpropagation through time).

  `inspect` (parity tests): returns (state, metrics, extras) with extras' 'grads', the network
  'outputs' (network order) and 'window_parts' (each window's loss parts).
  """
  network_order({}, config)   # checks data.window_order

  hide = float(config.train.hide_past_frames)
  if not 0.0 <= hide <= 1.0:
    raise ValueError(f"train.hide_past_frames={hide}; expected a probability in [0, 1]")

  def loss_fn(params, batch_stats, batch, rng, mask):
    params = _frozen_merge(params, mask)
    batch = network_order(batch, config)
    if hide > 0.0:
      rng, hide_rng = jax.random.split(rng)
      batch = hide_past_frames(batch, hide, hide_rng)
    b = batch["feats_BxTxFxPx7"].shape[0]
    memory = model.initial_memory(params, config, b)
    windows = {k: batch[k] for k in ("feats_BxTxFxPx7", "valid_BxTxFxP") + OPTIONAL_BATCH_KEYS
               if k in batch}
    outputs, _, new_bs = model.stream_scan(config, params, batch_stats, memory, windows,
                                           train=True, rng=rng)
    total, parts, per_window = window_losses(outputs, batch, config, stage)
    return total, (new_bs, parts, (outputs, per_window) if inspect else None)

  def train_step(state: TrainState, batch: dict):
    rng, step_rng = jax.random.split(state.rng)
    mask = optim.trainable_mask(state.params, stage)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, (new_bs, parts, seen)), grads = grad_fn(state.params, state.batch_stats, batch,
                                                   step_rng, mask)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "lr": schedule(state.step), **parts}
    new_state = state.replace(params=params, batch_stats=new_bs, opt_state=opt_state,
                              step=state.step + 1, rng=rng)
    if inspect:
      return new_state, metrics, {"grads": grads, "outputs": seen[0], "window_parts": seen[1]}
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
