"""The compiled eval window (data/window_kernels.py) against the NumPy code it replaced, bit for bit.

`reference_window` below is data/window.py's eval_window before the kernels (NumPy: one BLAS
product per frame, crop_mask, point_features, point_coords), kept here as the reference.
"""
from __future__ import annotations

import os

import numpy as np
import pytest

from streammos_jax.config import load_config
from streammos_jax.data import features, kitti_io
from streammos_jax.data import window_kernels as K
from streammos_jax.data.window import ScanHistory, eval_pad_size, eval_window, scan_frame
from streammos_jax.segment.network import point_labels

SAMPLE = os.path.join(os.environ.get("STREAMMOS_SHARED", ""), "data", "semantickitti-sample")


def reference_scan_frame(points_Nx4, pose_4x4):
  pts = np.asarray(points_Nx4, np.float32)
  finite = np.all(np.isfinite(pts), axis=1)
  return pts[finite][:, :3], pts[finite][:, 3], np.nonzero(finite)[0].astype(np.int32)


def reference_window(frames, config):
  grid, sensor = config.grid, config.sensor
  inv_t = np.linalg.inv(frames[0].pose_4x4)
  placed = []
  for fr in frames:
    m = inv_t @ fr.pose_4x4
    xyz = fr.xyz_Nx3 @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
    placed.append((xyz, np.nonzero(features.crop_mask(xyz, grid))[0]))
  P = eval_pad_size(max(keep.size for _, keep in placed), config.data.eval_points)
  F = len(frames)
  feats, coords = np.zeros((F, P, 7), np.float32), np.zeros((F, P, 4), np.float32)
  valid, index = np.zeros((F, P), bool), np.full(P, -1, np.int32)
  for n, (fr, (xyz, keep)) in enumerate(zip(frames, placed)):
    valid[n, :keep.size] = True
    feats[n, :keep.size] = features.point_features(xyz[keep], fr.remission_N[keep], grid)
    c = features.point_coords(xyz[keep], grid, sensor)
    coords[n, :keep.size] = c if n == 0 else np.concatenate([c[:, :2], np.zeros_like(c[:, 2:])], axis=1)
    if n == 0:
      index[:keep.size] = fr.orig_index_N[keep]
  return feats, coords, valid, index


def _check(frames, config):
  got = eval_window(frames, config)
  want = reference_window(frames, config)
  for name, a, b in zip(("feats", "coords", "valid", "index"), (got["feats_FxPx7"], got["coords_FxPx4"],
                                                                  got["valid_FxP"], got["index_P"]), want):
    assert a.shape == b.shape, name
    np.testing.assert_array_equal(a.view(np.uint8) if a.dtype == np.float32 else a,
                                  b.view(np.uint8) if b.dtype == np.float32 else b, err_msg=name)


def _pose(rng, shift=5.0):
  a = rng.uniform(-np.pi, np.pi)
  pose = np.eye(4)
  pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
  pose[:3, 3] = rng.uniform(-shift, shift, 3)
  return pose


def test_random_scans_with_bad_points_and_borders():
  config = load_config("kitti_real")
  rng = np.random.default_rng(0)
  history = ScanHistory(config.data.num_past_frames + 1)
  for k in range(5):
    pts = rng.uniform(-40, 40, (20_000 + 37 * k, 4)).astype(np.float32)
    pts[:, 2] = rng.uniform(-5, 3, pts.shape[0])
    pts[:50, 0] = 32.0                 # on the crop's upper x bound: outside
    pts[50:100, 1] = -32.0             # on its lower y bound: inside
    pts[100:110, 2] = np.nan
    pts[110:120, 3] = np.inf
    pts[120:130, :3] = 0.0             # the sensor's own position
    pose = _pose(rng)
    fr = scan_frame(pts, pose)
    ref = reference_scan_frame(pts, pose)
    np.testing.assert_array_equal(fr.xyz_Nx3, ref[0])
    np.testing.assert_array_equal(fr.remission_N, ref[1])
    np.testing.assert_array_equal(fr.orig_index_N, ref[2])
    _check(history.push(fr), config)


def test_empty_and_all_nan_scans():
  config = load_config("kitti_real")
  history = ScanHistory(config.data.num_past_frames + 1)
  for pts in (np.zeros((0, 4), np.float32), np.full((10, 4), np.nan, np.float32)):
    w = eval_window(history.push(scan_frame(pts, np.eye(4))), config)
    assert not w["valid_FxP"].any() and (w["index_P"] == -1).all() and w["num_points"] == len(pts)


def test_unbounded_crop():
  config = load_config("tiny")
  config.grid.crop_min = (-np.inf, -np.inf, -np.inf)
  rng = np.random.default_rng(1)
  pts = rng.normal(0, 20, (3000, 4)).astype(np.float32)
  pts[:5, 0] = np.float32(3e38)      # finite, but moving it may overflow
  history = ScanHistory(config.data.num_past_frames + 1)
  for _ in range(3):
    frames = history.push(scan_frame(pts, _pose(rng)))
  _check(frames, config)


@pytest.mark.skipif(not os.path.isdir(SAMPLE), reason="../shared real sample absent")
def test_real_sample_windows():
  config = load_config("kitti_real")
  seq = kitti_io.sequence_dir(SAMPLE, "00")
  poses = kitti_io.read_poses(seq)
  history = ScanHistory(config.data.num_past_frames + 1)
  for i in kitti_io.list_scans(seq)[:5]:
    _check(history.push(scan_frame(kitti_io.read_scan(kitti_io.scan_path(seq, i)), poses[i])), config)


@pytest.mark.parametrize("raw_label", ["argmax3", "static_moving"])
def test_map_back_matches_point_labels(raw_label):
  rng = np.random.default_rng(2)
  P, N = 4096, 5000
  motion = rng.random((P, 3)).astype(np.float32)
  motion[:300] = np.round(motion[:300] * 2) / 2          # ties
  motion[300:320, rng.integers(0, 3, 20)] = np.nan
  movable = rng.random((P, 3)).astype(np.float32)
  index = np.full(P, -1, np.int32)
  index[:4000] = rng.permutation(N)[:4000]
  probs, raw = np.zeros((N, 3), np.float32), np.zeros(N, np.int32)
  mprobs, mov = np.zeros((N, 3), np.float32), np.zeros(N, np.int32)
  K.map_back(index, motion, movable, raw_label == "static_moving", probs, raw, mprobs, mov)
  keep = index >= 0
  want_raw = np.zeros(N, np.int32)
  want_raw[index[keep]] = point_labels(motion[keep], raw_label)
  want_mov = np.zeros(N, np.int32)
  want_mov[index[keep]] = point_labels(movable[keep], raw_label)
  want_probs = np.zeros((N, 3), np.float32)
  want_probs[index[keep]] = motion[keep]
  np.testing.assert_array_equal(raw, want_raw)
  np.testing.assert_array_equal(mov, want_mov)
  np.testing.assert_array_equal(probs, want_probs)


def test_voxel_thin_keeps_the_first_point_of_every_voxel():
  from streammos_jax.segment.network import voxel_thin
  rng = np.random.default_rng(3)
  pts = rng.normal(0, 10, (30_000, 4)).astype(np.float32)
  pts[:2000, :3] = np.round(pts[:2000, :3])          # many points on voxel borders
  pts[5:9, 1] = np.nan
  pts[9, 3] = -np.inf
  pts[10, 0] = np.float32(1e30)                      # far outside any grid: clamped, still kept once
  for voxel in (0.25, 1.0):
    keep, inverse = voxel_thin(pts, voxel)
    ok = np.isfinite(pts).all(1)
    q = np.floor(pts[ok, :3].astype(np.float64) * (1.0 / voxel))
    q = np.clip(q, -2.0 ** 20, 2.0 ** 20 - 1).astype(np.int64)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    rows = np.nonzero(ok)[0]
    np.testing.assert_array_equal(keep, np.sort(rows[first]))
    assert (inverse[~ok] == -1).all()
    np.testing.assert_array_equal(keep[inverse[ok]], rows[first[inv.ravel()]])
  keep, inverse = voxel_thin(np.zeros((0, 4), np.float32), 0.1)
  assert keep.size == 0 and inverse.size == 0


def test_map_back_spread_is_map_back_then_every_point_its_kept_points_row():
  rng = np.random.default_rng(4)
  P, K_, N = 2048, 2500, 6000
  motion, movable = rng.random((P, 3)).astype(np.float32), rng.random((P, 3)).astype(np.float32)
  index = np.full(P, -1, np.int32)
  index[:2000] = rng.permutation(K_)[:2000]            # 500 kept points outside the window
  inverse = rng.integers(-1, K_, N).astype(np.int32)
  kept = [np.zeros((K_, 3), np.float32), np.zeros(K_, np.int32), np.zeros((K_, 3), np.float32), np.zeros(K_, np.int32)]
  K.map_back(index, motion, movable, False, *kept)
  got = [np.zeros((N, 3), np.float32), np.zeros(N, np.int32), np.zeros((N, 3), np.float32), np.zeros(N, np.int32)]
  K.map_back_spread(index, inverse, K_, motion, movable, False, *got)
  for g, k in zip(got, kept):
    want = k[np.maximum(inverse, 0)]
    want[inverse < 0] = 0
    np.testing.assert_array_equal(g, want)


def test_scan_history_frame_step():
  """`data.frame_step` k: windows hold t, t-k, t-2k; at a sequence start the earliest repeats."""
  from streammos_jax.data.window import frame_step
  from streammos_jax.errors import ConfigError
  history = ScanHistory(3, step=2)
  got = []
  for t in range(7):
    frames = history.push(scan_frame(np.full((1, 4), t, np.float32), np.eye(4)))
    got.append([int(f.xyz_Nx3[0, 0]) for f in frames])
  assert got == [[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 1, 0], [4, 2, 0], [5, 3, 1], [6, 4, 2]]
  one = ScanHistory(3)
  assert [int(f.xyz_Nx3[0, 0]) for t in range(4) for f in [one.push(scan_frame(np.full((1, 4), t, np.float32),
                                                                                np.eye(4)))[2]]] == [0, 0, 0, 1]
  import ml_collections
  assert frame_step(load_config("tiny")) == 1
  for bad in (0, -1, 1.5, True):
    with pytest.raises(ConfigError, match="data.frame_step"):
      frame_step(ml_collections.ConfigDict({"data": {"frame_step": bad}}))
