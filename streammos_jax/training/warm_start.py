"""Stage 1 from another run's weights (`train.init_from`): a curriculum across simulator presets.

configs/kitti_cpu.py starts from the small model (configs/small.py, `ckpt/`): the network is the
same, only the grids differ, and convolution, dense and norm weights do not depend on the grid
size. The learned memory embedding does (one token per BEV cell at S/8): it is resized
bilinearly to the new token grid. Any other leaf whose shape differs means another network and
stops with one line.
"""
from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.checkpoint import store as ckpt_lib


class WarmStartError(RuntimeError):
  """The source run cannot seed this one."""


def _resize_tokens(old_TxC: np.ndarray, new_shape: tuple) -> jnp.ndarray:
  """A square token grid [s*s, C] resized bilinearly to [S*S, C]."""
  s, big = math.isqrt(old_TxC.shape[0]), math.isqrt(new_shape[0])
  if s * s != old_TxC.shape[0] or big * big != new_shape[0] or old_TxC.shape[1] != new_shape[1]:
    raise ValueError("not square token grids of one width")
  grid = jnp.asarray(old_TxC, jnp.float32).reshape(s, s, -1)
  return jax.image.resize(grid, (big, big, grid.shape[-1]), "linear").reshape(new_shape)


def merge_leaves(new, old, mismatch, path: str = "", counts: dict | None = None):
  """`new` (a tree of arrays) with every leaf of `old` at the same path copied in.

  Leaves `old` lacks stay as in `new`; a leaf of another shape becomes `mismatch(path, old_leaf,
  new_leaf)` (which may raise). `counts` tallies 'copied' and 'kept' leaves.
  """
  counts = {} if counts is None else counts
  if isinstance(new, dict):
    return {k: merge_leaves(v, old.get(k) if isinstance(old, dict) else None, mismatch, f"{path}/{k}", counts)
            for k, v in new.items()}
  if old is None:
    counts["kept"] = counts.get("kept", 0) + 1
    return new
  if tuple(np.shape(old)) != tuple(new.shape):
    return mismatch(path, old, new)
  counts["copied"] = counts.get("copied", 0) + 1
  return jnp.asarray(old, new.dtype)


def warm_start(state, source: str):
  """`state` with every leaf of `source`'s stage-1 best (else latest) checkpoint copied in.

  Returns (state, report line). Leaves the source lacks keep their initial values.
  """
  if not os.path.isdir(source):
    raise WarmStartError(f"{source}: train.init_from names no folder (configs/kitti_cpu.py starts from "
                         f"the small model: run `python train.py --stage 1` first, which writes ckpt/)")
  try:
    _, step_dir = ckpt_lib.find_stage_dir(source, prefer_stage=1)
  except ckpt_lib.CheckpointError as e:
    raise WarmStartError(f"{source}: train.init_from has no stage-1 checkpoint ({e})") from None
  raw, _ = ckpt_lib.restore_raw(step_dir)
  counts = {"copied": 0, "resized": 0, "kept": 0}

  def mismatch(path: str, old, new):
    if path.endswith("memory_embedding"):
      counts["resized"] += 1
      return _resize_tokens(np.asarray(old), tuple(new.shape)).astype(new.dtype)
    raise WarmStartError(f"{step_dir}: {path} has shape {np.shape(old)}, this config wants "
                         f"{tuple(new.shape)}: train.init_from must be a run of the same network")

  params = merge_leaves(jax.device_get(state.params), raw["params"], mismatch, "params", counts)
  batch_stats = merge_leaves(jax.device_get(state.batch_stats), raw.get("batch_stats", {}), mismatch,
                             "batch_stats", counts)
  line = (f"stage 1 starts from {step_dir}: {counts['copied']} leaves copied, {counts['resized']} "
          f"resized (memory embedding), {counts['kept']} initialised here")
  return state.replace(params=params, batch_stats=batch_stats), line
