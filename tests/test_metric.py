"""Moving IoU vs a brute-force count (SPEC 8), predictions of 0 included."""
import math

import numpy as np
import pytest

from streammos_jax.evaluation import metric


def _brute_iou(pred, truth):
  tp = fp = fn = 0
  for p, t in zip(pred, truth):
    if t == 0:
      continue
    if p == 2 and t == 2:
      tp += 1
    elif p == 2:
      fp += 1
    elif t == 2:
      fn += 1  # predicted 1 or 0 with moving truth
  return tp / (tp + fp + fn) if tp + fp + fn else float("nan")


@pytest.mark.parametrize("seed", range(5))
def test_confusion_and_iou_match_brute_force(seed):
  rng = np.random.default_rng(seed)
  pred = rng.integers(0, 3, size=500)
  truth = rng.integers(0, 3, size=500)
  conf = metric.confusion(pred, truth)
  ref = np.zeros((3, 3), np.int64)
  for p, t in zip(pred, truth):
    if t != 0:
      ref[p, t] += 1
  np.testing.assert_array_equal(conf, ref)
  assert conf[:, 0].sum() == 0
  assert math.isclose(metric.moving_iou(conf), _brute_iou(pred, truth))


def test_prediction_of_zero_is_a_miss():
  truth = np.array([2, 2, 2, 1, 0, 0])
  pred = np.array([2, 0, 1, 2, 2, 0])
  # TP 1; FN 2 (pred 0 and pred 1 on moving); FP 1 (pred 2 on static); truth-0 points ignored.
  assert metric.moving_iou(metric.confusion(pred, truth)) == pytest.approx(1 / 4)
  assert math.isnan(metric.moving_iou(metric.confusion(np.array([1, 0]), np.array([1, 0]))))


def test_accumulator_per_sequence_and_overall():
  rng = np.random.default_rng(7)
  acc = metric.IoUAccumulator()
  all_p, all_t, per = [], [], {}
  for seq in ("08", "09"):
    sp, st = [], []
    for _ in range(3):
      n = int(rng.integers(50, 150))
      p, t = rng.integers(0, 3, size=n), rng.integers(0, 3, size=n)
      acc.add(seq, p, t)
      sp.append(p), st.append(t)
    per[seq] = _brute_iou(np.concatenate(sp), np.concatenate(st))
    all_p += sp
    all_t += st
  got = acc.per_sequence()
  assert set(got) == {"08", "09"}
  for seq in per:
    assert got[seq] == pytest.approx(per[seq])
  assert acc.overall() == pytest.approx(_brute_iou(np.concatenate(all_p), np.concatenate(all_t)))
  assert acc.summary()["overall"] == pytest.approx(acc.overall())


def test_confusion_rejects_bad_input():
  with pytest.raises(ValueError):
    metric.confusion(np.array([0, 3]), np.array([1, 1]))
  with pytest.raises(ValueError):
    metric.confusion(np.array([0, 1]), np.array([1]))
