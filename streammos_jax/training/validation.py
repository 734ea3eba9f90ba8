"""In-training validation: the selection set (`data.val_*`) and a watched set (`data.watch_*`).

The selection set chooses the best checkpoint (stage 1: moving IoU, stage 2: movable IoU; with
`train.select_checkpoint = "last"` it is only reported and the last step is used). The watched
set is only reported (configs/kitti_real.py selects on held-out real scans and watches simulated
val 04). Each set reports moving IoU, precision and recall of the raw network, streamed
with its memory carried, no TTA, labelled by the argmax (`eval.moving_threshold` is a test-time
setting, chosen after training on the chosen checkpoint). A fine-tune also validates its
starting model (step 0), so that the collapse check below has a reference and the start itself
stays a candidate checkpoint.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from streammos_jax.data.frames import kitti_frames
from streammos_jax.data.label_maps import movable_lut
from streammos_jax.data.training_data import ValidationSet
from streammos_jax.evaluation.metric import confusion, moving_iou, precision_recall
from streammos_jax.segment import Segmenter
from streammos_jax.segment.network import make_eval_step


def argmax_config(config):
  """`config` with eval.moving_threshold at 0.5 (the argmax), as in-training validation labels."""
  if config.eval.moving_threshold == 0.5:
    return config
  config = config.copy_and_resolve_references()
  with config.unlocked():
    config.eval.moving_threshold = 0.5
  return config


def stream_metrics(config, variables: dict, frames, prefix: str, step_fn=None) -> dict[str, float]:
  """Moving IoU / precision / recall of the raw labels over `frames` (and movable IoU with head 2)."""
  config = argmax_config(config)
  seg = Segmenter(config, variables, tta=False, variants=("raw",), step_fn=step_fn)
  conf = np.zeros((3, 3), np.int64)
  conf_movable = np.zeros((3, 3), np.int64)
  for frame, labels in seg.stream(frames):
    if frame.labels_N is not None:
      conf += confusion(labels["raw"].astype(np.int32), frame.truth_N)
      movable = seg.last.prediction.movable_N
      if movable is not None:
        conf_movable += confusion(movable, movable_lut(frame.labels_N))
  precision, recall = precision_recall(conf)
  out = {f"{prefix}_moving_iou": float(moving_iou(conf)), f"{prefix}_moving_precision": precision,
         f"{prefix}_moving_recall": recall}
  if config.model.head2:
    out[f"{prefix}_movable_iou"] = float(moving_iou(conf_movable))  # class 2 = movable
  return out


class Validator:
  """Validates a state on every configured set with one compiled network step for all calls."""

  def __init__(self, config, sets: list[ValidationSet]):
    self.config = config
    self.sets = sets
    self._step_fn = make_eval_step(config) if sets else None

  def __bool__(self) -> bool:
    return bool(self.sets)

  def __call__(self, params, batch_stats) -> dict[str, float]:
    variables = {"params": params, "batch_stats": batch_stats}
    out = {}
    for s in self.sets:
      out.update(stream_metrics(self.config, variables, kitti_frames(s.root, s.sequences, s.max_frames),
                                s.prefix, self._step_fn))
    return out


def validation_at(metrics_path: str, step: int) -> dict[str, float] | None:
  """The validation row of `step` in a metrics JSON-lines file (None when there is none)."""
  if not os.path.isfile(metrics_path):
    return None
  found = None
  with open(metrics_path) as f:
    for line in f:
      row = json.loads(line)
      if int(row.get("step", -1)) == step and any(k.startswith("val_") for k in row):
        found = {k: float(v) for k, v in row.items() if k.startswith(("val_", "watch_"))}
  return found


def selection_metric(stage: int) -> str:
  """The metric the best checkpoint is chosen on."""
  return "val_movable_iou" if stage == 2 else "val_moving_iou"


def collapse_warning(start: dict[str, float] | None, final: dict[str, float] | None,
                     ratio: float, step: int, best_step: int | None) -> str | None:
  """A warning line when the selection set's moving recall fell below `ratio` of the start's."""
  if not start or not final or ratio <= 0:
    return None
  r0, r1 = start.get("val_moving_recall", math.nan), final.get("val_moving_recall", math.nan)
  if not (math.isfinite(r0) and math.isfinite(r1)) or r0 <= 0 or r1 >= ratio * r0:
    return None
  used = f"; the best checkpoint (step {best_step}) is the one used" if best_step is not None else ""
  return (f"WARNING: validation moving recall fell from {100 * r0:.1f} % (the starting model) to "
          f"{100 * r1:.1f} % at step {step}, below {ratio:.2g} of it: the fine-tune learned to call "
          f"movers static{used}")
