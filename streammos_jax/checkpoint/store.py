"""orbax-checkpoint persistence: the latest state for resume, and the best by validation IoU.

Layout of a workdir (for one stage):
  <workdir>/stage{N}/latest/<step>/   periodic saves and the final step (resume reads these)
  <workdir>/stage{N}/best/<step>/     the single best checkpoint by validation moving IoU
  <workdir>/stage{N}/config.json      the config of that stage's run, as JSON
  <workdir>/config.json               the config of the newest run (a copy)
"""
from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np
import ml_collections
import orbax.checkpoint as ocp

from streammos_jax.config import upgrade_config
from streammos_jax.errors import CheckpointError



def _options(max_to_keep: int, best: bool) -> ocp.CheckpointManagerOptions:
  return ocp.CheckpointManagerOptions(
      max_to_keep=max_to_keep,
      best_fn=(lambda m: m["val_iou"]) if best else None,
      best_mode="max",
      keep_checkpoints_without_metrics=False if best else True,
      enable_async_checkpointing=False,
      create=True,
  )


class Checkpoints:
  """Latest and best checkpoint managers of one training stage."""

  def __init__(self, workdir: str, stage: int, keep: int = 2):
    self.root = os.path.abspath(os.path.join(workdir, f"stage{stage}"))
    self.latest = ocp.CheckpointManager(os.path.join(self.root, "latest"), options=_options(keep, False),
                                        item_names=("state", "meta"))
    self.best = ocp.CheckpointManager(os.path.join(self.root, "best"), options=_options(1, True),
                                      item_names=("state", "meta"))

  def save(self, state: Any, meta: dict, val_iou: float | None = None) -> None:
    step = int(jax.device_get(state.step))
    args = ocp.args.Composite(state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta))
    if step not in self.latest.all_steps():
      self.latest.save(step, args=args, force=True)
    if val_iou is not None and step not in self.best.all_steps():
      self.best.save(step, args=args, metrics={"val_iou": float(val_iou)}, force=True)

  def latest_step(self) -> int | None:
    return self.latest.latest_step()

  def restore_latest(self, target: Any) -> tuple[Any, dict]:
    step = self.latest.latest_step()
    out = self.latest.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target),
                                                            meta=ocp.args.JsonRestore()))
    return out.state, out.meta

  def close(self) -> None:
    self.latest.close()
    self.best.close()


def find_stage_dir(workdir: str, prefer_stage: int | None = None) -> tuple[int, str]:
  """The newest stage with a checkpoint under `workdir`, and the folder of its best (or latest) step."""
  stages = [prefer_stage] if prefer_stage else [2, 1]
  for stage in stages:
    for kind in ("best", "latest"):
      d = os.path.join(workdir, f"stage{stage}", kind)
      if os.path.isdir(d):
        steps = sorted(int(s) for s in os.listdir(d) if s.isdigit())
        if steps:
          if kind == "best":
            steps = [_best_step(d, steps)]
          return stage, os.path.join(d, str(steps[-1]))
  raise CheckpointError(f"{workdir}: no checkpoint found (expected stage1/ or stage2/ written by train.py)")


def _best_step(d: str, steps: list[int]) -> int:
  try:
    with _quiet_absl():
      mgr = ocp.CheckpointManager(d, options=_options(1, True), item_names=("state", "meta"))
      best = mgr.best_step()
      mgr.close()
  except Exception as e:  # a damaged metrics file: the checkpoint is unreadable
    raise CheckpointError(f"{d}: unreadable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
  return best if best is not None else steps[-1]


class _quiet_absl:
  """Silences orbax's absl ERROR lines while we turn its failures into one CheckpointError."""

  def __enter__(self):
    import logging
    self._logger = logging.getLogger("absl")
    self._level = self._logger.level
    self._logger.setLevel(logging.CRITICAL)

  def __exit__(self, *exc):
    self._logger.setLevel(self._level)
    return False


def restore_raw(step_dir: str) -> tuple[dict, dict]:
  """Restores a step folder without a target: ({'params', 'batch_stats', ...} as numpy, meta)."""
  try:
    with _quiet_absl():
      ckptr = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
      out = ckptr.restore(os.path.abspath(step_dir), args=ocp.args.Composite(
          state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
  except Exception as e:  # orbax raises many types; the user needs the path and the reason
    raise CheckpointError(f"{step_dir}: unreadable checkpoint ({type(e).__name__}: {str(e).splitlines()[0][:200]})") from None
  state = jax.tree_util.tree_map(np.asarray, out.state)
  return state, out.meta


def write_config(workdir: str, config, stage: int) -> None:
  text = config.to_json_best_effort(indent=2)
  for d in (os.path.join(workdir, f"stage{stage}"), workdir):
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as f:
      f.write(text)


def read_config(workdir: str, stage: int | None = None):
  """The ConfigDict saved next to a checkpoint (that stage's, else the workdir's), upgraded to
  today's keys (`config.upgrade_config`)."""
  path = os.path.join(workdir, "config.json")
  if stage is not None and os.path.isfile(os.path.join(workdir, f"stage{stage}", "config.json")):
    path = os.path.join(workdir, f"stage{stage}", "config.json")
  if not os.path.isfile(path):
    raise CheckpointError(f"{path}: missing (is {workdir} a workdir written by train.py?)")
  try:
    with open(path) as f:
      saved = ml_collections.ConfigDict(json.load(f))
  except (OSError, ValueError) as e:
    raise CheckpointError(f"{path}: unreadable config ({e})") from None
  return upgrade_config(saved, path)
