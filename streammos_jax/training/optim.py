"""Optimiser and learning-rate schedule of SPEC 6 (SGD + Nesterov, warm-up, step decay)."""
from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

STAGE2_TRAINABLE = "movable_head"  # the parameter subtree that stage 2 trains
# Which trained leaves get weight decay (an optax mask). None: all of them (kernels, biases, BN and
# LayerNorm scales and biases, the memory embedding), as the authors' one-group
# `SGD(model.parameters())`. tests/test_authors_training_parity.py changes it to see a failure.
DECAY_MASK: Callable | None = None


def _phases(total_steps: int, steps_per_epoch: int, warmup_fraction: float,
            decay_every_epochs: float) -> tuple[int, int]:
  """(warm-up steps, steps between decays): the authors' `int(E * I * pct)` (floor) and K epochs
  (K may be fractional: the boundary is the nearest whole step)."""
  warmup = max(1, int(warmup_fraction * total_steps))
  decay_steps = max(1, int(round(decay_every_epochs * steps_per_epoch)))
  return warmup, decay_steps


def lr_values(base_lr: float, total_steps: int, steps_per_epoch: int, warmup_fraction: float,
              decay_every_epochs: float, decay_factor: float, steps: np.ndarray) -> np.ndarray:
  """The schedule at integer `steps`, float64 on the host, in the authors' arithmetic
  (utils/builder.py `schedule_with_warmup` under `LambdaLR`): base * ((k + 1) / W) in warm-up,
  then base * decay_factor ** (k // decay_steps)."""
  warmup, decay_steps = _phases(total_steps, steps_per_epoch, warmup_fraction, decay_every_epochs)
  out = []
  for k in np.asarray(steps, np.int64).tolist():
    factor = (k + 1) / warmup if k < warmup else decay_factor ** (k // decay_steps)
    out.append(base_lr * factor)
  return np.asarray(out, np.float64)


def lr_schedule(base_lr: float, total_steps: int, steps_per_epoch: int, warmup_fraction: float,
                decay_every_epochs: float, decay_factor: float) -> Callable[[jax.Array], jax.Array]:
  """Linear warm-up over the first `warmup_fraction` of steps, then x`decay_factor` every K epochs.

  Jittable; each value is the float32 rounding of `lr_values` (float64, the authors'): the
  warm-up values and the decayed levels are tabulated on the host and looked up by step.
  """
  warmup, decay_steps = _phases(total_steps, steps_per_epoch, warmup_fraction, decay_every_epochs)
  args = (base_lr, total_steps, steps_per_epoch, warmup_fraction, decay_every_epochs, decay_factor)
  warm_W = jnp.asarray(lr_values(*args, np.arange(warmup)).astype(np.float32))
  levels = max(0, total_steps) // decay_steps + 1     # steps past the run keep the last level
  level_L = jnp.asarray(np.asarray([base_lr * decay_factor ** j for j in range(levels)],
                                   np.float64).astype(np.float32))

  def schedule(step):
    step = jnp.asarray(step, jnp.int32)
    warm = warm_W[jnp.clip(step, 0, warmup - 1)]
    level = level_L[jnp.clip(step // decay_steps, 0, levels - 1)]
    return jnp.where(step < warmup, warm, level)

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
      optax.add_decayed_weights(train_cfg.weight_decay, mask=DECAY_MASK),
      optax.sgd(schedule, momentum=train_cfg.momentum, nesterov=train_cfg.nesterov),
  )
  return optax.multi_transform({"train": sgd, "freeze": optax.set_to_zero()},
                               trainable_mask(params, stage))
