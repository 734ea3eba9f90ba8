"""The one train-state pytree: params, batch statistics, optimiser state, step, RNG."""
from __future__ import annotations

from typing import Any

import flax
import jax


@flax.struct.dataclass
class TrainState:
  params: Any
  batch_stats: Any
  opt_state: Any
  step: jax.Array
  rng: jax.Array
