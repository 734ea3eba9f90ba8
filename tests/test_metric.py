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


def test_precision_recall():
  pred = np.array([2, 2, 2, 1, 0, 1, 2])
  truth = np.array([2, 2, 1, 2, 2, 1, 0])   # TP 2, FP 1, FN 2 (one predicted 0), truth-0 ignored
  p, r = metric.precision_recall(metric.confusion(pred, truth))
  assert p == pytest.approx(2 / 3) and r == pytest.approx(2 / 4)
  p, r = metric.precision_recall(metric.confusion(np.ones(3, int), np.ones(3, int)))
  assert math.isnan(p) and math.isnan(r)


@pytest.mark.parametrize("seed", range(3))
def test_semantic_errors_match_confusion(seed):
  rng = np.random.default_rng(seed)
  acc, conf = metric.SemanticErrorAccumulator(), np.zeros((3, 3), np.int64)
  brute_fp, brute_fn = {}, {}
  ids = np.array([0, 1, 40, 48, 70, 10, 252, 254])
  mos_of = {0: 0, 1: 0, 40: 1, 48: 1, 70: 1, 10: 1, 252: 2, 254: 2}
  for _ in range(3):
    sem = ids[rng.integers(0, ids.size, 400)]
    truth = np.array([mos_of[s] for s in sem])
    pred = rng.integers(0, 3, 400)
    acc.add(pred, truth, sem)
    conf += metric.confusion(pred, truth)
    for p, t, s in zip(pred, truth, sem):   # brute force, point by point
      if p == 2 and t == 1:
        brute_fp[s] = brute_fp.get(s, 0) + 1
      elif p != 2 and t == 2:
        brute_fn[s] = brute_fn.get(s, 0) + 1
  for s in ids:
    assert acc.fp_by_id[s] == brute_fp.get(s, 0) and acc.fn_by_id[s] == brute_fn.get(s, 0)
  tp = conf[2, 2]
  assert acc.fp == conf[2].sum() - tp and acc.fn == conf[:, 2].sum() - tp
  assert acc.tp_by_id.sum() == tp
  rows = {r["id"]: r for r in acc.table()}
  assert set(rows) <= set(ids.tolist()) and 0 not in {r["id"] for r in rows.values() if r["fp"]}
  assert sum(r["fp_share"] for r in rows.values()) == pytest.approx(1.0)
  assert all(rows[s]["fp"] == 0 for s in (252, 254) if s in rows)      # moving truth is never an FP
  assert all(rows[s]["fn"] == 0 for s in (40, 48, 70, 10) if s in rows)  # static truth is never an FN
  assert [r["fp"] for r in acc.table()] == sorted((r["fp"] for r in acc.table()), reverse=True)


def test_semantic_errors_counts_by_hand():
  acc = metric.SemanticErrorAccumulator()
  #            road FP, road TN, veg FP, car FN, car TP, unlabeled predicted moving (ignored)
  acc.add(pred_N=[2, 1, 2, 1, 2, 2], truth_N=[1, 1, 1, 2, 2, 0], sem_N=[40, 40, 70, 252, 252, 0])
  assert acc.fp_by_id[40] == 1 and acc.fp_by_id[70] == 1 and acc.fn_by_id[252] == 1
  assert acc.tp_by_id[252] == 1 and acc.ignored_moving == 1 and acc.fp == 2 and acc.fn == 1
  with pytest.raises(ValueError, match="semantic ids"):
    acc.add([2], [1], [1, 2])
