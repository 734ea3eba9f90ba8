"""The non-learned distance baseline on the tiny fixture sequences (parked car, moving car 252)."""
from __future__ import annotations

import numpy as np
import pytest

import types

from streammos_jax.data import features
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation import baseline, metric, run
from streammos_jax.segment import Segmenter


def _results(config, root, seqs, threshold, **kw):
  """(dataset, per frame: the predictor's output with the frame's seq, idx and truth)."""
  ds = SemanticKittiSequences(root, seqs, config)
  seg = Segmenter(config, predictor=baseline.BaselinePredictor(config, threshold, **kw))
  out = []
  for frame, _ in seg.stream(kitti_frames(root, seqs)):
    p = seg.last.prediction
    out.append(types.SimpleNamespace(seq=frame.seq, idx=frame.idx, raw_N=p.raw_N, probs_Nx3=p.probs_Nx3,
                                     movable_N=p.movable_N, truth_N=frame.truth_N, net_ms=p.net_ms))
  return ds, out


def test_moving_car_is_moving_static_is_static(tiny_root, tiny_config):
  ds, res = _results(tiny_config, tiny_root, ["00", "01"], 0.1)
  assert [(r.seq, r.idx) for r in res] == ds.frames
  for r in res:
    assert r.raw_N.shape == (ds.scan(r.seq, r.idx).shape[0],) and r.raw_N.dtype == np.int32
    assert r.movable_N is None and r.truth_N is not None and r.net_ms >= 0
    np.testing.assert_array_equal(r.probs_Nx3.argmax(1)[r.raw_N > 0], r.raw_N[r.raw_N > 0])
    static = r.truth_N == 1
    if r.idx == 0:   # no previous scan: all static
      assert set(np.unique(r.raw_N)) <= {0, 1}
      continue
    moving = r.truth_N == 2
    assert moving.sum() == 40
    assert np.mean(r.raw_N[moving] == 2) >= 0.9, r.idx
    assert np.mean(r.raw_N[static] == 1) >= 0.98, r.idx


def test_out_of_crop_and_nan_get_zero(tiny_root, tiny_config):
  tiny_config.grid.crop_max = (5.0, 32.0, 2.0)   # cut part of the world away
  ds, res = _results(tiny_config, tiny_root, ["02"], 0.1, past_frames=1)
  assert len(res) == 4
  for r in res:
    scan = ds.scan("02", r.idx)
    inside = features.crop_mask(scan[:, :3], tiny_config.grid)
    assert (~inside).sum() > 7 and not np.isfinite(scan[-7:]).all()
    assert r.raw_N.shape == (scan.shape[0],)
    np.testing.assert_array_equal(r.raw_N == 0, ~inside)
    assert (r.truth_N is None) == (r.idx >= 2)


def test_kd_trees_built_once_per_scan(tiny_root, tiny_config, monkeypatch):
  built = []
  real = baseline.cKDTree

  def counting(data, *a, **k):
    built.append(len(data))
    return real(data, *a, **k)

  monkeypatch.setattr(baseline, "cKDTree", counting)
  ds, _ = _results(tiny_config, tiny_root, ["00", "01"], 0.2, offsets=(1, 2, 3))
  assert len(built) == len(ds.frames)


def test_offsets_clamp_at_sequence_start(tiny_root, tiny_config):
  # Offset 5 reaches before frame 0 for t < 5: the first frame is the reference, so the car,
  # 0.5 m/frame, is still found moving at t = 1..4.
  _, res = _results(tiny_config, tiny_root, ["00"], 0.1, offsets=(5,))
  for r in res[1:]:
    assert np.mean(r.raw_N[r.truth_N == 2] == 2) >= 0.9


def test_select_threshold_picks_best_candidate(tiny_root, tiny_config):
  cands = (2.0, 0.05, 0.3)
  best, scores = baseline.select_threshold(tiny_config, kitti_frames(tiny_root, ["00", "01"]), cands,
                                           past_frames=1)
  assert set(scores) == set(cands)
  for t in cands:   # the one-pass scores equal scoring each threshold's predictions
    conf = sum(metric.confusion(r.raw_N, r.truth_N)
               for r in _results(tiny_config, tiny_root, ["00", "01"], t, past_frames=1)[1])
    assert scores[t] == pytest.approx(metric.moving_iou(conf))
  # Static points coincide exactly and the car moves 0.5 m per frame: 2 m finds nothing moving.
  assert scores[2.0] == 0.0
  assert best == 0.05 == max(scores, key=scores.get)
  assert scores[0.05] > 0.8


def test_through_the_evaluation(tiny_root, tiny_config):
  seg = Segmenter(tiny_config, predictor=baseline.BaselinePredictor(tiny_config, 0.1))
  out = run.evaluate(seg, kitti_frames(tiny_root, ["00"]), progress=False)
  assert out["frames"] == 6 and set(out["moving_iou"]) == {"raw", "V"}
  assert out["moving_iou"]["raw"] > 0.7
