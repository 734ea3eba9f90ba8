"""Loading a trained model for evaluation: its config, its variables, and a shape check."""
from __future__ import annotations

import os

import jax
import numpy as np

from streammos_jax.checkpoint import store as ckpt_lib
from streammos_jax.config import apply_overrides, load_config, stage_config
from streammos_jax.model import streammos as model


def load_model(checkpoint: str, config_path: str | None = None, stage: int | None = None,
               overrides=()):
  """(config, variables, stage, step_dir) of the best (else latest) checkpoint under `checkpoint`.

  The config is the checkpoint's own unless `config_path` names another, with `overrides`
  ("KEY=VALUE", a command's --set) applied; it must then describe the same network (same
  parameter shapes), or a one-line CheckpointError says where they differ.
  """
  if not os.path.isdir(checkpoint):
    raise ckpt_lib.CheckpointError(f"{checkpoint}: checkpoint folder not found")
  stage, step_dir = ckpt_lib.find_stage_dir(checkpoint, prefer_stage=stage)
  config = load_config(config_path) if config_path else ckpt_lib.read_config(checkpoint, stage)
  config = stage_config(config, stage)
  overrides = list(overrides)
  if overrides:
    apply_overrides(config, overrides)
  raw, _ = ckpt_lib.restore_raw(step_dir)
  expected = jax.eval_shape(lambda r: model.init_variables(config, r, model.example_window(config)),
                            jax.random.PRNGKey(0))
  variables = {"params": raw["params"], "batch_stats": raw.get("batch_stats", {})}
  name = config_path or os.path.join(checkpoint, "config.json")
  _check_shapes(expected, variables, step_dir, f"{name} with --set {' '.join(overrides)}" if overrides else name)
  return config, variables, stage, step_dir


def _check_shapes(expected, got, step_dir: str, config_name: str) -> None:
  exp = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_flatten_with_path(
      {"params": expected["params"], "batch_stats": expected.get("batch_stats", {})})[0]}
  have = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_flatten_with_path(got)[0]}
  for key in sorted(set(exp) | set(have)):
    if exp.get(key) != have.get(key):
      raise ckpt_lib.CheckpointError(
          f"{step_dir}: checkpoint does not match config {config_name} at {key} "
          f"(checkpoint {have.get(key, 'missing')}, config {exp.get(key, 'missing')}): "
          f"a checkpoint from another config, or a --set that changes the network")
