"""kitti_io readers/writers, learning maps, point features, and bad-input errors."""
from __future__ import annotations

import os

import numpy as np
import pytest

from conftest import TR_4x4, lidar_pose, write_sequence
from streammos_jax.data import features, kitti_io, label_maps
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.data.kitti_io import DataError


def test_scan_labels_roundtrip(tmp_path):
  pts = np.random.default_rng(0).normal(size=(50, 4)).astype(np.float32)
  kitti_io.write_scan(str(tmp_path / "v" / "000000.bin"), pts)
  np.testing.assert_array_equal(kitti_io.read_scan(str(tmp_path / "v" / "000000.bin")), pts)
  lab = np.arange(50, dtype=np.uint32) | (3 << 16)
  kitti_io.write_labels(str(tmp_path / "a.label"), lab)
  np.testing.assert_array_equal(kitti_io.read_labels(str(tmp_path / "a.label"), 50), lab)


def test_poses_calib_times_roundtrip(tmp_path):
  lidar = np.stack([lidar_pose(t) for t in range(4)])
  cam = kitti_io.lidar_to_camera_poses(lidar, TR_4x4)
  kitti_io.write_poses(str(tmp_path / "poses.txt"), cam)
  p = {"P2": np.arange(12.0).reshape(3, 4)}
  kitti_io.write_calib(str(tmp_path / "calib.txt"), TR_4x4, p)
  calib = kitti_io.read_calib(str(tmp_path / "calib.txt"))
  assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
  np.testing.assert_allclose(calib["Tr"], TR_4x4)
  np.testing.assert_allclose(calib["P2"][:3], p["P2"])
  np.testing.assert_allclose(kitti_io.read_camera_poses(str(tmp_path / "poses.txt")), cam,
                             atol=1e-10)
  # LiDAR-frame poses are inv(Tr) @ P_cam @ Tr.
  np.testing.assert_allclose(kitti_io.read_poses(str(tmp_path)), lidar, atol=1e-9)
  kitti_io.write_times(str(tmp_path / "times.txt"), [0.0, 0.1, 0.2])
  np.testing.assert_allclose(kitti_io.read_times(str(tmp_path / "times.txt")), [0, 0.1, 0.2])


def test_write_predictions_inverse_map(tmp_path):
  path = str(tmp_path / "pred" / "000000.label")
  kitti_io.write_predictions(path, np.array([0, 1, 2, 2, 1]))
  np.testing.assert_array_equal(kitti_io.read_labels(path), [0, 9, 251, 251, 9])
  with pytest.raises(ValueError):
    kitti_io.write_predictions(path, np.array([3]))


def test_learning_maps():
  ids = np.array([0, 1, 9, 10, 40, 99, 251, 252, 259, 260, 44, 1000], np.uint32)
  np.testing.assert_array_equal(label_maps.mos_lut(ids), [0, 0, 1, 1, 1, 1, 2, 2, 2, 0, 1, 0])
  np.testing.assert_array_equal(label_maps.movable_lut(ids), [0, 0, 0, 2, 1, 1, 0, 2, 2, 0, 1, 0])
  for k in label_maps.MOS_STATIC_IDS:
    assert label_maps.MOS_LUT[k] == 1
  # The instance id (upper 16 bits) is ignored.
  assert label_maps.mos_lut(np.array([255 | (7 << 16)], np.uint32))[0] == 2
  np.testing.assert_array_equal(label_maps.inverse_mos([0, 1, 2]), [0, 9, 251])
  # Round trip: inverse-mapped predictions map back to themselves.
  np.testing.assert_array_equal(label_maps.mos_lut(label_maps.inverse_mos([0, 1, 2])), [0, 1, 2])


def test_point_features(tiny_config):
  g = tiny_config.grid  # 64 m over 64 cells: 1 m cells starting at -32
  xyz = np.array([[0.25, -31.5, 0.0], [3.0, 4.0, 0.0]])
  f = features.point_features(xyz, np.array([0.5, 0.1]), g)
  assert f.shape == (2, 7) and f.dtype == np.float32
  np.testing.assert_allclose(f[0], [0.25, -31.5, 0.0, 0.5, np.hypot(0.25, 31.5), 0.25, 0.5],
                             atol=1e-5)
  np.testing.assert_allclose(f[1, 4], 5.0)
  np.testing.assert_allclose(f[1, 5:], [0.0, 0.0], atol=1e-6)
  m = features.crop_mask(np.array([[0, 0, 0], [32.0, 0, 0], [-32, 0, 0], [0, 0, 2.0],
                                   [np.nan, 0, 0], [0, 0, -4.0]]), g)
  np.testing.assert_array_equal(m, [True, False, True, False, False, True])


# ----------------------------------------------------------------------------- bad input

def _check(exc_info, path):
  msg = str(exc_info.value)
  assert msg.startswith(str(path)), msg
  assert "\n" not in msg


def _seq(tmp_path, **kw):
  seq = tmp_path / "sequences" / "00"
  write_sequence(str(seq), 3, seed=0, **kw)
  return seq


def test_bad_bin_size(tmp_path, tiny_config):
  seq = _seq(tmp_path)
  bad = seq / "velodyne" / "000001.bin"
  with open(bad, "ab") as f:
    f.write(b"\0" * 6)
  with pytest.raises(DataError) as e:
    kitti_io.read_scan(str(bad))
  _check(e, bad)
  assert "multiple of 16" in str(e.value)
  ds = SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  with pytest.raises(DataError) as e:
    ds.window("00", 1)
  _check(e, bad)


def test_label_count_mismatch(tmp_path, tiny_config):
  seq = _seq(tmp_path)
  lab = seq / "labels" / "000002.label"
  kitti_io.write_labels(str(lab), np.zeros(10, np.uint32))
  ds = SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  with pytest.raises(DataError) as e:
    ds.window("00", 2)
  _check(e, lab)
  assert "10 labels" in str(e.value)


def test_fewer_poses_than_scans(tmp_path, tiny_config):
  seq = _seq(tmp_path)
  poses = seq / "poses.txt"
  lines = open(poses).read().splitlines()
  open(poses, "w").write("\n".join(lines[:2]) + "\n")
  with pytest.raises(DataError) as e:
    SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  _check(e, poses)
  assert "2 poses" in str(e.value)


def test_missing_calib_or_tr(tmp_path, tiny_config):
  seq = _seq(tmp_path)
  calib = seq / "calib.txt"
  text = open(calib).read()
  os.remove(calib)
  with pytest.raises(DataError) as e:
    SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  _check(e, calib)
  open(calib, "w").write("".join(l + "\n" for l in text.splitlines() if not l.startswith("Tr")))
  with pytest.raises(DataError) as e:
    SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  _check(e, calib)
  assert "Tr" in str(e.value)


def test_missing_sequence_folder(tmp_path, tiny_config):
  _seq(tmp_path)
  with pytest.raises(DataError) as e:
    SemanticKittiSequences(str(tmp_path), ["00", "07"], tiny_config)
  _check(e, tmp_path / "sequences" / "07")


def test_missing_poses_file(tmp_path, tiny_config):
  seq = _seq(tmp_path)
  os.remove(seq / "poses.txt")
  with pytest.raises(DataError) as e:
    SemanticKittiSequences(str(tmp_path), ["00"], tiny_config)
  _check(e, seq / "poses.txt")


def test_authors_frame_list_filters_training_runs(tiny_root, tiny_config, tmp_path):
  from streammos_jax.data import frame_list
  from streammos_jax.data.dataset import SemanticKittiSequences
  lst = tmp_path / "frames.txt"
  lst.write_text("00 000003 12\n\n00 000005 0\n01 000004 7\n")
  frames = frame_list.read_frame_list(str(lst))
  assert frames == {"00": {3, 5}, "01": {4}}
  ds = SemanticKittiSequences(tiny_root, ["00", "01"], tiny_config, run_frames=frames)
  assert sorted(ds._runs) == [("00", 3), ("00", 5), ("01", 4)]
  tiny_config.data.root = tiny_root
  tiny_config.data.train_frame_list = "authors"
  tiny_config.data.frame_list_file = str(lst)
  assert frame_list.train_frames(tiny_config) == frames        # real layout: applied
  (tmp_path / "bad.txt").write_text("00 x\n")
  with pytest.raises(kitti_io.DataError, match="bad.txt:1"):
    frame_list.read_frame_list(str(tmp_path / "bad.txt"))
  with pytest.raises(kitti_io.DataError, match="not found"):
    frame_list.read_frame_list(str(tmp_path / "missing.txt"))


def test_authors_frame_list_file_is_read(tmp_path):
  from streammos_jax.config import reference_config, resolve_path
  from streammos_jax.data import frame_list
  try:
    path = resolve_path(reference_config().data.frame_list_file, "data.frame_list_file")
  except ValueError as e:   # ConfigError: STREAMMOS_SHARED (../shared) is absent
    pytest.skip(str(e))
  if not os.path.isfile(path):
    pytest.skip(f"{path} absent (../shared)")
  frames = frame_list.read_frame_list(path)
  assert sum(len(v) for v in frames.values()) == 11_284 and "08" not in frames
