"""Crop and the 7 per-point input features (SPEC 2)."""
from __future__ import annotations

import numpy as np

NUM_FEATURES = 7  # x, y, z, remission, range, frac BEV row (x), frac BEV column (y)


def crop_mask(xyz_Px3: np.ndarray, grid) -> np.ndarray:
  """True for finite points with crop_min <= p < crop_max on every axis."""
  lo = np.asarray(grid.crop_min, np.float64)
  hi = np.asarray(grid.crop_max, np.float64)
  with np.errstate(invalid="ignore"):
    inside = (xyz_Px3 >= lo) & (xyz_Px3 < hi)
  return np.all(inside, axis=1) & np.all(np.isfinite(xyz_Px3), axis=1)


def bev_cell_size(grid) -> np.ndarray:
  """Cell size (x, y) of the full-resolution BEV grid: (crop_max - crop_min) / bev_size."""
  lo = np.asarray(grid.crop_min[:2], np.float64)
  hi = np.asarray(grid.crop_max[:2], np.float64)
  return (hi - lo) / float(grid.bev_size)


def point_features(xyz_Px3: np.ndarray, remission_P: np.ndarray, grid) -> np.ndarray:
  """[P, 7] float32: x, y, z, remission, |xyz|, frac of the BEV cell coordinate in x and y.

  BEV rows follow x and columns follow y; coord = (p - crop_min) / cell.
  """
  xyz = np.asarray(xyz_Px3, np.float32)
  out_Px7 = np.empty((xyz.shape[0], NUM_FEATURES), np.float32)
  out_Px7[:, :3] = xyz
  out_Px7[:, 3] = remission_P
  out_Px7[:, 4] = np.sqrt(np.sum(xyz * xyz, axis=1))
  cell = bev_cell_size(grid).astype(np.float32)
  lo = np.asarray(grid.crop_min[:2], np.float32)
  coord_Px2 = (xyz[:, :2] - lo) / cell
  out_Px7[:, 5:7] = coord_Px2 - np.floor(coord_Px2)
  return out_Px7
