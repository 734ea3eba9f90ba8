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


def precision_recall(conf: np.ndarray, cls: int = MOVING) -> tuple[float, float]:
  """(TP / (TP + FP), TP / (TP + FN)) of class `cls` from conf[pred, truth]; NaN where undefined."""
  conf = np.asarray(conf, np.int64)
  tp = conf[cls, cls]
  predicted, actual = conf[cls, :].sum(), conf[:, cls].sum()
  return (float(tp) / float(predicted) if predicted else float("nan"),
          float(tp) / float(actual) if actual else float("nan"))


class SemanticErrorAccumulator:
  """Moving-class errors counted by the TRUE SemanticKITTI semantic id of each point.

  Over the points the benchmark counts (MOS truth != 0): a false positive is a point predicted
  moving whose truth is static, a false negative a moving point predicted static or unknown, so
  the totals equal the FP / FN of `confusion`. Points predicted moving whose truth is ignored
  (MOS 0: unlabeled, outlier) are not errors; they are counted apart in `ignored_moving`.
  """

  def __init__(self, num_ids: int = 1 << 16):
    self.num_ids = num_ids
    self.fp_by_id = np.zeros(num_ids, np.int64)
    self.fn_by_id = np.zeros(num_ids, np.int64)
    self.tp_by_id = np.zeros(num_ids, np.int64)
    self.ignored_moving = 0

  def add(self, pred_N: np.ndarray, truth_N: np.ndarray, sem_N: np.ndarray) -> None:
    """Adds one frame: predicted MOS, true MOS and true semantic ids, one per point."""
    pred_N, truth_N = np.asarray(pred_N).reshape(-1), np.asarray(truth_N).reshape(-1)
    sem_N = np.asarray(sem_N).reshape(-1).astype(np.int64)
    if not pred_N.size == truth_N.size == sem_N.size:
      raise ValueError(f"SemanticErrorAccumulator: {pred_N.size} predictions, {truth_N.size} labels, "
                       f"{sem_N.size} semantic ids")
    if sem_N.size and (sem_N.min() < 0 or sem_N.max() >= self.num_ids):
      raise ValueError(f"SemanticErrorAccumulator: semantic ids must lie in [0, {self.num_ids})")
    moving_pred, moving_truth = pred_N == MOVING, truth_N == MOVING
    counted = truth_N != 0
    self.fp_by_id += np.bincount(sem_N[moving_pred & counted & ~moving_truth], minlength=self.num_ids)
    self.fn_by_id += np.bincount(sem_N[~moving_pred & moving_truth], minlength=self.num_ids)
    self.tp_by_id += np.bincount(sem_N[moving_pred & moving_truth], minlength=self.num_ids)
    self.ignored_moving += int((moving_pred & ~counted).sum())

  @property
  def fp(self) -> int:
    return int(self.fp_by_id.sum())

  @property
  def fn(self) -> int:
    return int(self.fn_by_id.sum())

  def table(self) -> list[dict]:
    """Rows {'id', 'fp', 'fp_share', 'fn', 'fn_share', 'tp'} for every id with an error or a TP,
    most false positives first (shares are fractions of all FPs / FNs; NaN when there are none)."""
    ids = np.nonzero(self.fp_by_id + self.fn_by_id + self.tp_by_id)[0]
    fp, fn = self.fp, self.fn
    rows = [{"id": int(i), "fp": int(self.fp_by_id[i]), "fn": int(self.fn_by_id[i]),
             "tp": int(self.tp_by_id[i]),
             "fp_share": float(self.fp_by_id[i]) / fp if fp else float("nan"),
             "fn_share": float(self.fn_by_id[i]) / fn if fn else float("nan")} for i in ids]
    return sorted(rows, key=lambda r: (-r["fp"], -r["fn"], r["id"]))
