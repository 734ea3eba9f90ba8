"""Moving IoU exactly as the SemanticKITTI-MOS benchmark computes it (SPEC 8), NumPy.

The benchmark's `iouEval` (semantic-kitti-api) fills `conf[pred, truth]` and zeroes the column of
the ignored truth class 0 before taking TP = diag, FP = row sum - TP, FN = column sum - TP. We use
the same orientation: **rows are predictions, columns are ground truth**, and only points whose
truth != 0 are counted (the same as zeroing column 0). A point predicted 0 (unknown, e.g. outside
the crop) whose truth is moving lands in conf[0, 2]: it is a false negative for the moving class.
"""
from __future__ import annotations

from typing import Hashable

import numpy as np

MOVING = 2


def confusion(pred_N: np.ndarray, truth_N: np.ndarray, n: int = 3) -> np.ndarray:
  """int64 [n, n] confusion matrix conf[pred, truth] over the points with truth != 0."""
  pred_N = np.asarray(pred_N).reshape(-1).astype(np.int64)
  truth_N = np.asarray(truth_N).reshape(-1).astype(np.int64)
  if pred_N.shape != truth_N.shape:
    raise ValueError(f"confusion: {pred_N.size} predictions for {truth_N.size} labels")
  for name, v in (("pred", pred_N), ("truth", truth_N)):
    if v.size and (v.min() < 0 or v.max() >= n):
      raise ValueError(f"confusion: {name} values must lie in [0, {n}), got [{v.min()}, {v.max()}]")
  keep_N = truth_N != 0
  flat = pred_N[keep_N] * n + truth_N[keep_N]
  return np.bincount(flat, minlength=n * n).reshape(n, n).astype(np.int64)


def class_iou(conf: np.ndarray, cls: int) -> float:
  """TP / (TP + FP + FN) of class `cls` from conf[pred, truth]; NaN when TP + FP + FN = 0.

  (The benchmark adds 1e-15 to the denominator and so reports 0 there; we return NaN so that an
  undefined IoU is not mistaken for a bad one. Overall IoUs come from summed matrices.)
  """
  conf = np.asarray(conf, np.int64)
  tp = conf[cls, cls]
  fp = conf[cls, :].sum() - tp
  fn = conf[:, cls].sum() - tp
  union = tp + fp + fn
  return float(tp) / float(union) if union > 0 else float("nan")


def moving_iou(conf: np.ndarray) -> float:
  """Moving-class IoU (class 2) of a confusion matrix conf[pred, truth] (SPEC 8)."""
  return class_iou(conf, MOVING)


class IoUAccumulator:
  """Sums confusion matrices per sequence; gives per-sequence and overall moving IoU.

  Overall IoU is computed from the summed matrix over all points (as the benchmark does), not as
  a mean of per-sequence IoUs.
  """

  def __init__(self, n: int = 3):
    self.n = n
    self._conf: dict[Hashable, np.ndarray] = {}

  def add(self, seq: Hashable, pred_N: np.ndarray, truth_N: np.ndarray) -> np.ndarray:
    """Adds one frame of sequence `seq`; returns that frame's confusion matrix."""
    c = confusion(pred_N, truth_N, self.n)
    self.add_confusion(seq, c)
    return c

  def add_confusion(self, seq: Hashable, conf: np.ndarray) -> None:
    """Adds a precomputed confusion matrix to sequence `seq`."""
    if seq not in self._conf:
      self._conf[seq] = np.zeros((self.n, self.n), np.int64)
    self._conf[seq] += np.asarray(conf, np.int64)

  def reset(self) -> None:
    self._conf.clear()

  @property
  def sequences(self) -> list:
    return sorted(self._conf, key=str)

  def confusion(self, seq: Hashable | None = None) -> np.ndarray:
    """The matrix of one sequence, or the sum over all sequences when `seq` is None."""
    if seq is not None:
      return self._conf[seq].copy()
    total = np.zeros((self.n, self.n), np.int64)
    for c in self._conf.values():
      total += c
    return total

  def per_sequence(self) -> dict:
    """{seq: moving IoU}."""
    return {s: moving_iou(self._conf[s]) for s in self.sequences}

  def overall(self) -> float:
    """Moving IoU of all points of all sequences."""
    return moving_iou(self.confusion())

  def summary(self) -> dict:
    """{'per_sequence': {seq: iou}, 'overall': iou} (JSON-friendly once keys are strings)."""
    return {"per_sequence": {str(k): v for k, v in self.per_sequence().items()},
            "overall": self.overall()}
