"""The authors' PyTorch checkpoints as workdirs of this project (docs/USAGE.md, "The authors'
released weights"): `python -m streammos_jax.convert_torch --state-dict FILE --stage 1|2 --out DIR`.

Library use: `load_state_dict(path)` (a `.pth` written by their training scripts, or a `.npz`
of torch names), `convert(state_dict, config, stage)` -> ({'params', 'batch_stats'}, Report),
`write_workdir(out, config, variables, stage, meta)`. torch is not needed (pth_reader.py).
"""
from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np

from streammos_jax.convert_torch.mapping import ConversionError, Report, convert_state_dict
from streammos_jax.convert_torch.pth_reader import PthError, read_pth

__all__ = ["ConversionError", "PthError", "Report", "convert", "load_state_dict", "write_workdir"]


def load_state_dict(path: str) -> dict[str, np.ndarray]:
  """Torch-named float arrays from a `.pth` / `.pt` (zip) or `.npz` file."""
  if not os.path.isfile(path):
    raise ConversionError(f"{path}: state dict file not found")
  if path.endswith(".npz"):
    try:
      with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}
    except (OSError, ValueError) as e:
      raise ConversionError(f"{path}: unreadable .npz ({e})") from None
  obj = read_pth(path)
  for key in ("state_dict", "model", "net", "model_state_dict"):   # checkpoints that wrap it
    if isinstance(obj, dict) and isinstance(obj.get(key), dict):
      obj = obj[key]
  if not isinstance(obj, dict) or not all(isinstance(v, np.ndarray) for v in obj.values()):
    raise ConversionError(f"{path}: holds no state dict of tensors")
  return dict(obj)


def convert(state_dict: dict[str, Any], config, stage: int) -> tuple[dict[str, Any], Report]:
  """The state dict as this project's variables for `config` at `stage` (shapes checked)."""
  from streammos_jax.model import streammos as model
  from streammos_jax.config import stage_config
  c = stage_config(config, stage)
  expected = jax.eval_shape(lambda r: model.init_variables(c, r, model.example_window(c)),
                            jax.random.PRNGKey(0))
  fusion_layers = int(c.model.fusion_layers)
  return convert_state_dict(state_dict, expected, head2=stage == 2, fusion_layers=fusion_layers)


def write_workdir(out: str, config, variables: dict[str, Any], stage: int, meta: dict) -> str:
  """Writes `out/stage{N}/latest/0` (orbax) and the configs, as train.py lays out a workdir."""
  import orbax.checkpoint as ocp
  from streammos_jax.checkpoint import store as ckpt_lib
  step_root = os.path.join(os.path.abspath(out), f"stage{stage}", "latest")
  if os.path.isdir(os.path.join(step_root, "0")):
    raise ConversionError(f"{step_root}/0: already exists; choose another --out (nothing was overwritten)")
  ckpt_lib.write_config(out, config, stage)
  mgr = ocp.CheckpointManager(step_root, options=ocp.CheckpointManagerOptions(
      enable_async_checkpointing=False, create=True), item_names=("state", "meta"))
  state = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
  mgr.save(0, args=ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)))
  mgr.close()
  return os.path.join(step_root, "0")
