"""Readers and writers for the SemanticKITTI file layout (SPEC 1).

sequences/XX/velodyne/NNNNNN.bin (float32 x, y, z, remission), labels/NNNNNN.label (uint32),
poses.txt (3x4 camera-frame poses, row-major), calib.txt (`KEY: 12 floats`), times.txt.
Bad input raises `DataError` with a one-line message that starts with the file path.
"""
from __future__ import annotations

import os

import numpy as np

from streammos_jax.data import label_maps
from streammos_jax.errors import DataError  # noqa: F401 (raised here, caught as kitti_io.DataError too)



def _err(path: str, msg: str) -> DataError:
  return DataError(f"{path}: {msg}")


def _require_file(path: str, what: str) -> None:
  if not os.path.isfile(path):
    raise _err(path, f"missing {what}")


# ----------------------------------------------------------------------------- scans / labels

def read_scan(path: str) -> np.ndarray:
  """Reads a .bin scan -> float32 [N, 4] (x, y, z, remission)."""
  _require_file(path, "scan file")
  size = os.path.getsize(path)
  if size % 16:
    raise _err(path, f"size {size} bytes is not a multiple of 16 (4 float32 per point)")
  return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def write_scan(path: str, points_Nx4: np.ndarray) -> None:
  """Writes float32 [N, 4] points as a .bin scan."""
  points_Nx4 = np.asarray(points_Nx4, np.float32)
  if points_Nx4.ndim != 2 or points_Nx4.shape[1] != 4:
    raise _err(path, f"points must be [N, 4], got {points_Nx4.shape}")
  _makedirs(path)
  np.ascontiguousarray(points_Nx4).tofile(path)


def read_labels(path: str, n_points: int | None = None) -> np.ndarray:
  """Reads a .label file -> uint32 [N]; checks the count against the scan's when given."""
  _require_file(path, "label file")
  size = os.path.getsize(path)
  if size % 4:
    raise _err(path, f"size {size} bytes is not a multiple of 4 (one uint32 per point)")
  labels_N = np.fromfile(path, dtype=np.uint32)
  if n_points is not None and labels_N.shape[0] != n_points:
    raise _err(path, f"has {labels_N.shape[0]} labels but its scan has {n_points} points")
  return labels_N


def write_labels(path: str, labels_N: np.ndarray) -> None:
  """Writes uint32 [N] raw labels (semantic | instance << 16)."""
  labels_N = np.asarray(labels_N)
  if labels_N.ndim != 1:
    raise _err(path, f"labels must be [N], got {labels_N.shape}")
  _makedirs(path)
  np.ascontiguousarray(labels_N.astype(np.uint32)).tofile(path)


def write_predictions(path: str, mos_P: np.ndarray) -> None:
  """Writes MOS predictions (0/1/2) as a .label file with the inverse map {0:0, 1:9, 2:251}."""
  write_labels(path, label_maps.inverse_mos(np.asarray(mos_P).reshape(-1)))


# ----------------------------------------------------------------------------- calib / poses

DEFAULT_P = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0]])


def read_calib(path: str) -> dict[str, np.ndarray]:
  """Reads calib.txt -> {key: 4x4 float64} (3x4 rows padded with [0, 0, 0, 1]); needs Tr."""
  _require_file(path, "calib.txt")
  calib = {}
  with open(path) as f:
    for lineno, line in enumerate(f, 1):
      line = line.strip()
      if not line:
        continue
      if ":" not in line:
        raise _err(path, f"line {lineno}: expected 'KEY: 12 floats'")
      key, vals = line.split(":", 1)
      try:
        v = np.array([float(x) for x in vals.split()], np.float64)
      except ValueError:
        raise _err(path, f"line {lineno}: non-numeric value") from None
      if v.size != 12:
        raise _err(path, f"line {lineno}: {key.strip()} has {v.size} values, expected 12")
      m = np.eye(4)
      m[:3, :4] = v.reshape(3, 4)
      calib[key.strip()] = m
  if "Tr" not in calib:
    raise _err(path, "no 'Tr' (LiDAR-to-camera) entry")
  return calib


def write_calib(path: str, Tr_4x4: np.ndarray, P: dict[str, np.ndarray] | None = None) -> None:
  """Writes calib.txt with P0..P3 (default [I | 0]) and Tr (3x4 or 4x4 accepted)."""
  P = dict(P or {})
  lines = []
  for key in ("P0", "P1", "P2", "P3"):
    m = np.asarray(P.pop(key, DEFAULT_P), np.float64)[:3, :4]
    lines.append(f"{key}: " + " ".join(f"{x:.12e}" for x in m.reshape(-1)))
  for key, m in P.items():
    m = np.asarray(m, np.float64)[:3, :4]
    lines.append(f"{key}: " + " ".join(f"{x:.12e}" for x in m.reshape(-1)))
  tr = np.asarray(Tr_4x4, np.float64)[:3, :4]
  lines.append("Tr: " + " ".join(f"{x:.12e}" for x in tr.reshape(-1)))
  _makedirs(path)
  with open(path, "w") as f:
    f.write("\n".join(lines) + "\n")


def read_camera_poses(path: str) -> np.ndarray:
  """Reads poses.txt -> float64 [S, 4, 4] camera-frame poses."""
  _require_file(path, "poses.txt")
  try:
    raw = np.loadtxt(path, dtype=np.float64, ndmin=2)
  except ValueError as e:
    raise _err(path, f"unreadable poses ({e})") from None
  if raw.size == 0:
    return np.zeros((0, 4, 4))
  if raw.shape[1] != 12:
    raise _err(path, f"each line must hold 12 floats (3x4 pose), got {raw.shape[1]}")
  poses = np.tile(np.eye(4), (raw.shape[0], 1, 1))
  poses[:, :3, :4] = raw.reshape(-1, 3, 4)
  return poses


def read_poses(seq_dir: str) -> np.ndarray:
  """Reads seq_dir/poses.txt + calib.txt -> LiDAR-frame poses float64 [S, 4, 4].

  P_lidar = inv(Tr) @ P_cam @ Tr.
  """
  tr = read_calib(os.path.join(seq_dir, "calib.txt"))["Tr"]
  cam = read_camera_poses(os.path.join(seq_dir, "poses.txt"))
  tr_inv = np.linalg.inv(tr)
  return np.einsum("ij,sjk,kl->sil", tr_inv, cam, tr)


def write_poses(path: str, poses_Sx4x4: np.ndarray) -> None:
  """Writes camera-frame poses [S, 4, 4] (or [S, 3, 4]) as poses.txt."""
  poses = np.asarray(poses_Sx4x4, np.float64)
  if poses.ndim != 3 or poses.shape[1:] not in ((4, 4), (3, 4)):
    raise _err(path, f"poses must be [S, 4, 4] or [S, 3, 4], got {poses.shape}")
  _makedirs(path)
  np.savetxt(path, poses[:, :3, :4].reshape(-1, 12), fmt="%.12e")


def lidar_to_camera_poses(poses_lidar_Sx4x4: np.ndarray, Tr_4x4: np.ndarray) -> np.ndarray:
  """Inverse of the read_poses transform: P_cam = Tr @ P_lidar @ inv(Tr)."""
  tr = np.asarray(Tr_4x4, np.float64)
  return np.einsum("ij,sjk,kl->sil", tr, np.asarray(poses_lidar_Sx4x4, np.float64),
                   np.linalg.inv(tr))


# ----------------------------------------------------------------------------- times

def read_times(path: str) -> np.ndarray:
  """Reads times.txt -> float64 [S] seconds."""
  _require_file(path, "times.txt")
  try:
    return np.loadtxt(path, dtype=np.float64, ndmin=1).reshape(-1)
  except ValueError as e:
    raise _err(path, f"unreadable times ({e})") from None


def write_times(path: str, times_S: np.ndarray) -> None:
  """Writes times.txt, one float per line."""
  _makedirs(path)
  np.savetxt(path, np.asarray(times_S, np.float64).reshape(-1), fmt="%.6e")


# ----------------------------------------------------------------------------- layout

def sequence_dir(root: str, seq: str) -> str:
  """root/sequences/seq; raises DataError when missing."""
  path = os.path.join(root, "sequences", seq)
  if not os.path.isdir(path):
    raise _err(path, f"missing sequence folder (sequence '{seq}' under root '{root}')")
  return path


def scan_path(seq_dir: str, idx: int) -> str:
  return os.path.join(seq_dir, "velodyne", f"{idx:06d}.bin")


def label_path(seq_dir: str, idx: int) -> str:
  return os.path.join(seq_dir, "labels", f"{idx:06d}.label")


def list_scans(seq_dir: str) -> list[int]:
  """Sorted frame indices of seq_dir/velodyne/*.bin."""
  vdir = os.path.join(seq_dir, "velodyne")
  if not os.path.isdir(vdir):
    raise _err(vdir, "missing velodyne folder")
  out = []
  for name in os.listdir(vdir):
    stem, ext = os.path.splitext(name)
    if ext == ".bin" and stem.isdigit():
      out.append(int(stem))
  return sorted(out)


def _makedirs(path: str) -> None:
  d = os.path.dirname(path)
  if d:
    os.makedirs(d, exist_ok=True)
