"""Crop and the 7 per-point input features (SPEC 2)."""
from __future__ import annotations

import numpy as np

NUM_FEATURES = 7  # x, y, z, remission, range, frac BEV row (x), frac BEV column (y)


def crop_mask(xyz_Px3: np.ndarray, grid) -> np.ndarray:
  """True for finite points with crop_min <= p < crop_max on every axis."""
  lo = np.asarray(grid.crop_min, np.float64)
  hi = np.asarray(grid.crop_max, np.float64)
  if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
    with np.errstate(invalid="ignore"):
      inside = (xyz_Px3 >= lo) & (xyz_Px3 < hi)
    return np.all(inside, axis=1) & np.all(np.isfinite(xyz_Px3), axis=1)
  # Column by column (a reduction over a length-3 axis is slow in NumPy). With finite bounds
  # the comparisons are False for NaN and +-inf, so no separate finiteness test is needed.
  with np.errstate(invalid="ignore"):
    m = (xyz_Px3[:, 0] >= lo[0]) & (xyz_Px3[:, 0] < hi[0])
    for k in (1, 2):
      m &= (xyz_Px3[:, k] >= lo[k]) & (xyz_Px3[:, k] < hi[k])
  return m


def _sum_sq(xyz_Px3: np.ndarray) -> np.ndarray:
  """x*x + y*y + z*z, summed in that order: the bits of np.sum(xyz * xyz, axis=1), faster."""
  x, y, z = xyz_Px3[:, 0], xyz_Px3[:, 1], xyz_Px3[:, 2]
  out = x * x
  out += y * y
  out += z * z
  return out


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
  out_Px7[:, 4] = np.sqrt(_sum_sq(xyz))
  cell = bev_cell_size(grid).astype(np.float32)
  lo = np.asarray(grid.crop_min[:2], np.float32)
  coord_Px2 = (xyz[:, :2] - lo) / cell
  out_Px7[:, 5:7] = coord_Px2 - np.floor(coord_Px2)
  return out_Px7


def point_coords(xyz_Px3: np.ndarray, grid, sensor) -> np.ndarray:
  """[P, 4] float32: continuous full-resolution BEV (row, col) and range-view (row, col).

  The authors' float32 formulas (their `Quantize` / `SphereQuantize`): BEV row = (x - x_min) /
  cell_x, col = (y - y_min) / cell_y on the `grid.bev_size` grid; range-view row =
  (fov_up - asin(z / d)) / (fov / rv_height), col = (pi - atan2(x, y)) / (2 pi / rv_width),
  d = |xyz| + 1e-12. The network takes these as `coords_BxFxPx4` (streammos_jax/model).
  asin and atan2 are evaluated in float64 and rounded to float32 (the rest is float32 as theirs):
  NumPy's float32 versions are its own SIMD code on AVX-512 CPUs and the C library's elsewhere, and
  differ in the last bit, which moves a point into the next range-view cell on one machine and
  not on another (tests/test_segment_golden.py); the float64 results of both round to the same
  float32 (they would differ only within 1 float64 ulp of a float32 rounding boundary).
  """
  xyz = np.asarray(xyz_Px3, np.float32)
  out_Px4 = np.empty((xyz.shape[0], 4), np.float32)
  cell = bev_cell_size(grid).astype(np.float32)
  lo = np.asarray(grid.crop_min[:2], np.float32)
  out_Px4[:, :2] = (xyz[:, :2] - lo) / cell
  fov_up = np.float32(np.deg2rad(sensor.fov_up_deg))
  d_theta = np.float32(np.deg2rad(sensor.fov_up_deg - sensor.fov_down_deg) / sensor.rv_height)
  d_phi = np.float32(2.0 * np.pi / sensor.rv_width)
  with np.errstate(invalid="ignore", divide="ignore"):
    d = np.sqrt(_sum_sq(xyz)) + np.float32(1e-12)
    asin = np.arcsin((xyz[:, 2] / d).astype(np.float64)).astype(np.float32)
    atan2 = np.arctan2(xyz[:, 0].astype(np.float64), xyz[:, 1].astype(np.float64)).astype(np.float32)
    out_Px4[:, 2] = (fov_up - asin) / d_theta
    out_Px4[:, 3] = (np.float32(np.pi) - atan2) / d_phi
  return out_Px4
