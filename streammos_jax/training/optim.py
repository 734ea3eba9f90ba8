"""Optimiser and learning-rate schedule of SPEC 6 (SGD + Nesterov, warm-up, step decay)."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import optax

STAGE2_TRAINABLE = "movable_head"  # the parameter subtree that stage 2 trains


def lr_schedule(base_lr: float, total_steps: int, steps_per_epoch: int, warmup_fraction: float,
                decay_every_epochs: float, decay_factor: float) -> Callable[[jax.Array], jax.Array]:
  """Linear warm-up over the first `warmup_fraction` of steps, then x`decay_factor` every K epochs
  (K may be fractional: the boundary is the nearest whole step)."""
  warmup = max(1, int(round(warmup_fraction * total_steps)))
  decay_steps = max(1, int(round(decay_every_epochs * steps_per_epoch)))

  def schedule(step):
    step = jnp.asarray(step, jnp.float32)
    warm = jnp.minimum(1.0, (step + 1.0) / warmup)
    decay = decay_factor ** jnp.floor(step / decay_steps)
    return base_lr * warm * decay

  return schedule


def trainable_mask(params, stage: int):
  """Pytree of labels: 'train' or 'freeze' per leaf. Stage 2 trains only the movable head."""
  def label(path, _):
    if stage == 1:
      return "train"
    names = [getattr(k, "key", str(k)) for k in path]
    return "train" if STAGE2_TRAINABLE in names else "freeze"
  return jax.tree_util.tree_map_with_path(label, params)


def make_optimizer(train_cfg, schedule, params, stage: int) -> optax.GradientTransformation:
  """SGD(momentum, Nesterov) with coupled weight decay as PyTorch does; frozen leaves get no update."""
  sgd = optax.chain(
      optax.add_decayed_weights(train_cfg.weight_decay),
      optax.sgd(schedule, momentum=train_cfg.momentum, nesterov=train_cfg.nesterov),
  )
  return optax.multi_transform({"train": sgd, "freeze": optax.set_to_zero()},
                               trainable_mask(params, stage))
