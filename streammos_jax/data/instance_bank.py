"""Real objects cut from other scans by their 3D boxes, for copy-paste (`data.augment.instance_bank`).

The folder's layout is `../shared/data/kitti-instances`' (its README): `index.csv` with one row an
object (class, file, n_points, box_h, box_x, box_y, box_z, ...) and `<class>/<name>.bin`, float32
N x 4 (x, y, z, remission) in the source scan's sensor frame, not re-centred, with the lowest
0.1 m of the box cut away. Each object keeps where it was seen (its centre, and the lift of its
lowest point above the box bottom), so that a same-range paste (`data.augment.paste_placement`)
shows it at the range, height and ring pattern it was scanned at.
"""
from __future__ import annotations

import csv
import os

import numpy as np

from streammos_jax.data.augment import BankObject, object_heading
from streammos_jax.data.kitti_io import DataError

# KITTI box class -> (static SemanticKITTI id, kind)
CLASSES = {"Pedestrian": (30, "person"), "Person_sitting": (30, "person"), "Cyclist": (31, "two_wheeler"),
           "Car": (10, "vehicle"), "Van": (10, "vehicle"), "Truck": (18, "vehicle")}
REQUIRED = ("class", "file", "n_points", "box_h", "box_x", "box_y", "box_z")


def _read_bin(path: str) -> np.ndarray:
  """A float32 N x 4 object cloud, or a one-line DataError naming the file."""
  try:
    size = os.path.getsize(path)
  except OSError:
    raise DataError(f"{path}: instance file not found (listed in index.csv)") from None
  if size == 0 or size % 16:
    raise DataError(f"{path}: {size} bytes is not a whole number of float32 x, y, z, remission "
                    "points (16 bytes each)")
  pts = np.fromfile(path, np.float32).reshape(-1, 4)
  if not np.all(np.isfinite(pts)):
    raise DataError(f"{path}: holds non-finite coordinates")
  return pts


def load_instance_bank(folder: str, min_points: int = 10, classes=None) -> list[BankObject]:
  """The folder's objects of at least `min_points` points (classes: KITTI names, None: all known)."""
  index = os.path.join(folder, "index.csv")
  if not os.path.isdir(folder):
    raise DataError(f"{folder}: instance bank folder not found (data.augment.instance_bank)")
  if not os.path.isfile(index):
    raise DataError(f"{folder}: instance bank holds no index.csv (data.augment.instance_bank)")
  with open(index, newline="") as f:
    rows = list(csv.DictReader(f))
  if not rows:
    raise DataError(f"{index}: the instance bank is empty (no object rows)")
  missing = [c for c in REQUIRED if c not in rows[0]]
  if missing:
    raise DataError(f"{index}: lacks column(s) {', '.join(missing)}")
  out = []
  for line, row in enumerate(rows, start=2):
    if row["class"] not in CLASSES or (classes is not None and row["class"] not in classes):
      continue
    path = os.path.join(folder, row["file"])
    pts = _read_bin(path).astype(np.float64)
    try:
      listed = int(row["n_points"])
      box_bottom = float(row["box_z"]) - 0.5 * float(row["box_h"])
    except ValueError:
      raise DataError(f"{index}:{line}: n_points / box_z / box_h is not a number") from None
    if pts.shape[0] != listed:
      raise DataError(f"{path}: {pts.shape[0]} points, index.csv says {listed}")
    if pts.shape[0] < min_points:
      continue
    centre = np.array([pts[:, 0].mean(), pts[:, 1].mean(), pts[:, 2].min()])
    xyz = pts[:, :3] - centre
    sid, kind = CLASSES[row["class"]]
    out.append(BankObject(xyz.astype(np.float32), pts[:, 3].astype(np.float32), sid, kind,
                          object_heading(xyz), float(np.max(np.linalg.norm(xyz[:, :2], axis=1))),
                          source_xyz=centre, base_lift=float(centre[2] - box_bottom)))
  if not out:
    raise DataError(f"{folder}: no object of a known class with at least {min_points} points")
  return out
