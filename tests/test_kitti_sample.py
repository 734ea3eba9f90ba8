"""Checks on the real SemanticKITTI sample (sequence 00, scans 0-9; labels for 0-2)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import sample_root
from streammos_jax.data import augment, features, kitti_io, label_maps
from streammos_jax.data.dataset import SemanticKittiSequences

ROOT = sample_root()
pytestmark = pytest.mark.skipif(
    ROOT is None, reason="real SemanticKITTI sample not found at ../shared/data/"
    "semantickitti-sample (set STREAMMOS_SAMPLE to its path)")


@pytest.fixture(scope="module")
def ds():
  from configs import streammos_v
  c = streammos_v.get_config()
  c.data.eval_points = 160_000  # real scans hold ~124k points
  c.data.points_per_frame = 8_000
  return SemanticKittiSequences(ROOT, ["00"], c)


def test_loads(ds):
  assert ds.frames == [("00", i) for i in range(10)]
  assert [ds.has_labels("00", i) for i in range(10)] == [True] * 3 + [False] * 7
  scan = ds.scan("00", 0)
  assert scan.dtype == np.float32 and 120_000 < scan.shape[0] < 126_000
  sem = np.unique(label_maps.semantic(ds.raw_labels("00", 0)))
  np.testing.assert_array_equal(
      sem, [0, 1, 10, 40, 44, 48, 50, 51, 52, 60, 70, 71, 72, 80, 81, 99, 255])
  assert kitti_io.read_times(f"{ROOT}/sequences/00/times.txt").shape == (10,)


def test_moving_points_frame0(ds):
  assert [(ds.labels("00", i) == 2).sum() for i in range(3)] == [88, 73, 72]
  w = ds.window("00", 0, "eval")
  assert w["has_labels"] and (w["mos_P"] == 2).sum() == 88
  assert not ds.window("00", 5, "eval")["has_labels"]


def test_poses_align_scans(ds):
  s0, s9 = ds.scan("00", 0)[:, :3], ds.scan("00", 9)[:, :3]
  rel = np.linalg.inv(ds.pose("00", 0)) @ ds.pose("00", 9)
  s9_in0 = augment.transform(s9, rel)
  tree = cKDTree(s0)
  rng = np.random.default_rng(0)
  pick = rng.choice(s9.shape[0], 20_000, replace=False)
  d_raw = np.median(tree.query(s9[pick])[0])
  d_pose = np.median(tree.query(s9_in0[pick])[0])
  assert d_pose < 0.12 and d_raw > 0.17 and d_pose < 0.6 * d_raw, (d_pose, d_raw)


def test_window_frame9_holds_9_8_7(ds):
  w = ds.window("00", 9, "eval")
  p9 = ds.pose("00", 9)
  for n, q in enumerate((9, 8, 7)):
    xyz = augment.transform(ds.scan("00", q)[:, :3], np.linalg.inv(p9) @ ds.pose("00", q))
    keep = features.crop_mask(xyz, ds.grid)
    want = features.point_features(xyz[keep], ds.scan("00", q)[keep, 3], ds.grid)
    m = w["valid_FxP"][n].sum()
    assert m == keep.sum()
    np.testing.assert_allclose(w["feats_FxPx7"][n, :m], want, atol=1e-4)
  assert w["num_points"] == ds.scan("00", 9).shape[0]


def test_train_sample_real(ds):
  s = ds.train_sample(0, np.random.default_rng(0))
  assert s["feats_TxFxPx7"].shape == (3, 3, 8_000, 7)
  assert (s["mos_TxP"] == 2).any()  # the motorcyclist (or pasted objects)
