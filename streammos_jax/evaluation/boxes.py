"""Votes inside axis-aligned boxes, for instance voting (evaluation/voting.py, docs/SPEED.md).

`box_votes(lo, hi, sets)` counts, per box k, the points of `sets` with label 2 (moving) and with
label 1 (static) that lie inside [lo_k, hi_k] (bounds inclusive, compared as float64 numbers).
Instead of one full scan of every point per box, a 2-D owner grid names per cell the box that
covers it (or 'several'): a point is tested against its cell's box only, against z only where the
cell lies inside the box's footprint, and the few points in cells of several boxes against each
of those boxes. `box_votes_columns` does the same on the voxel columns that voxel voting already
computed for the memory (no pass over the memory's coordinates to find the cells).
"""
from __future__ import annotations

import numpy as np

STATIC, MOVING = 1, 2


def f32_bounds(lo_Kx3: np.ndarray, hi_Kx3: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """float32 bounds per axis ([3, K] each) with p >= lo32 <=> p >= lo and p <= hi32 <=> p <= hi
  for every float32 p (lo rounded up, hi rounded down to float32)."""
  lo32, hi32 = lo_Kx3.T.astype(np.float32), hi_Kx3.T.astype(np.float32)
  up, down = lo32 < lo_Kx3.T, hi32 > hi_Kx3.T
  lo32[up] = np.nextafter(lo32[up], np.float32(np.inf))
  hi32[down] = np.nextafter(hi32[down], np.float32(-np.inf))
  return lo32, hi32


class _Owners:
  """The owner grid ([nx, ny] cells, row-major) of boxes given as inclusive cell rectangles
  [c0, c1] (every point inside box k lies in one of its cells) and inner rectangles [i0, i1]
  (every point in one of these cells lies inside box k's x-y footprint)."""

  def __init__(self, nx: int, ny: int, live: np.ndarray, c0, c1, i0, i1, K: int):
    owner = np.full((nx, ny), -1, np.int16 if 2 * K < 32000 else np.int32)  # -1 none, -2 several, k, K + k inner
    for k in live:
      block = owner[c0[k, 0]:c1[k, 0] + 1, c0[k, 1]:c1[k, 1] + 1]
      block[block >= 0] = -2
      block[block == -1] = k
    for k in live:
      block = owner[i0[k, 0]:i1[k, 0] + 1, i0[k, 1]:i1[k, 1] + 1]
      block[block == k] = K + k
    self.overlapping = [k for k in live if np.any(owner[c0[k, 0]:c1[k, 0] + 1, c0[k, 1]:c1[k, 1] + 1] == -2)]
    self.flat, self.ny, self.c0, self.c1, self.K = owner.ravel(), ny, c0, c1, K
    self.shared: list[list] = [[], [], [], [], []]

  def add(self, cols, lab, idx, cell, lo32, hi32, moving, static) -> None:
    """Counts the points `idx` of one set (their cells `cell`) into moving / static."""
    K = self.K
    box = self.flat[cell]
    one = box >= 0
    i1, b1 = idx[one], box[one]
    inner = b1 >= K
    b1[inner] -= K
    p = cols[2][i1]
    inside = (p >= lo32[2][b1]) & (p <= hi32[2][b1])
    edge = np.flatnonzero(~inner)
    be = b1[edge]
    for d in range(2):
      p = cols[d][i1[edge]]
      inside[edge] &= (p >= lo32[d][be]) & (p <= hi32[d][be])
    l1 = lab[i1]
    moving += np.bincount(b1[inside & (l1 == MOVING)], minlength=K)
    static += np.bincount(b1[inside & (l1 == STATIC)], minlength=K)
    two = box == -2
    i2 = idx[two]
    for d in range(3):
      self.shared[d].append(cols[d][i2])
    self.shared[3].append(lab[i2])
    self.shared[4].append(cell[two])

  def finish(self, lo32, hi32, moving, static) -> None:
    """Counts the points in cells of several boxes, box by box."""
    if not self.shared[3]:
      return
    sx, sy, sz, s_lab, s_cell = (np.concatenate(v) for v in self.shared)
    scx, scy = s_cell // self.ny, s_cell % self.ny
    c0, c1 = self.c0, self.c1
    for k in self.overlapping:
      j = np.flatnonzero((scx >= c0[k, 0]) & (scx <= c1[k, 0]) & (scy >= c0[k, 1]) & (scy <= c1[k, 1]))
      inside = np.ones(j.size, bool)
      for d, p in enumerate((sx, sy, sz)):
        inside &= (p[j] >= lo32[d][k]) & (p[j] <= hi32[d][k])
      lab = s_lab[j[inside]]
      moving[k] += np.count_nonzero(lab == MOVING)
      static[k] += np.count_nonzero(lab == STATIC)


def _live(lo_Kx3: np.ndarray, hi_Kx3: np.ndarray) -> np.ndarray:
  return np.flatnonzero(lo_Kx3[:, 2] <= hi_Kx3[:, 2])  # a bottom raised above the top: empty


def box_votes(lo_Kx3: np.ndarray, hi_Kx3: np.ndarray, sets) -> tuple[np.ndarray, np.ndarray]:
  """(moving, static) votes [K] of `sets` ((x, y, z float32 columns), labels) inside each box.

  Owner grid of cells of 0.25 m or more (at most ~4 M cells) over the boxes; a point's cell,
  trunc((p - origin) / c) in float32, errs by far less than 1 % of a cell, the margin used.
  """
  K = lo_Kx3.shape[0]
  lo32, hi32 = f32_bounds(lo_Kx3, hi_Kx3)
  moving, static = np.zeros(K, np.int64), np.zeros(K, np.int64)
  lo2, hi2 = lo_Kx3[:, :2], hi_Kx3[:, :2]
  c = max(0.25, float(np.max(hi2.max(axis=0) - lo2.min(axis=0))) / 2048)
  x0, y0 = np.float32(lo2[:, 0].min() - 2 * c), np.float32(lo2[:, 1].min() - 2 * c)
  org = np.array([x0, y0], np.float64)
  gx, gy = np.floor((hi2.max(axis=0) - org) / c).astype(np.int64) + 4
  owners = _Owners(int(gx), int(gy), _live(lo_Kx3, hi_Kx3),
                   np.floor((lo2 - org) / c - 0.01).astype(np.int64), np.floor((hi2 - org) / c + 0.01).astype(np.int64),
                   np.ceil((lo2 - org) / c + 0.01).astype(np.int64), np.floor((hi2 - org) / c - 0.01).astype(np.int64) - 1, K)
  inv = np.float32(1.0 / c)
  x1, y1 = np.float32(org[0] + (gx - 2) * c), np.float32(org[1] + (gy - 2) * c)
  z0, z1 = np.float32(lo_Kx3[:, 2].min() - 0.01), np.float32(hi_Kx3[:, 2].max() + 0.01)
  for cols, lab in sets:
    x, y = cols[0], cols[1]
    m = x >= x0
    m &= x < x1
    m &= y >= y0
    m &= y < y1
    m &= cols[2] >= z0
    m &= cols[2] <= z1
    m &= (lab == STATIC) | (lab == MOVING)
    idx = np.flatnonzero(m)
    cell = ((x[idx] - x0) * inv).astype(np.int32) * np.int32(gy)  # < gx - 1 (+ rounding): in range
    cell += ((y[idx] - y0) * inv).astype(np.int32)
    owners.add(cols, lab, idx, cell, lo32, hi32, moving, static)
  owners.finish(lo32, hi32, moving, static)
  return moving, static


def _voxel_index(v32: np.ndarray, lo: np.float32, vs: np.float32, dim) -> np.ndarray:
  """Voxel index of float32 values >= lo, exactly as voxel voting computes it."""
  return np.minimum(((v32 - lo) / vs).astype(np.int64), int(dim) - 1)


def box_votes_columns(lo_Kx3: np.ndarray, hi_Kx3: np.ndarray, grid, sets) -> tuple[np.ndarray, np.ndarray] | None:
  """`box_votes` from voxel columns: `sets` holds (columns, labels, idx, col) with `idx` the
  in-crop voters and `col` their voxel column (ix * ny + iy) on `grid` (voting._grid).

  None when a box reaches outside the crop (its points might be missing from `idx`). The voxel
  index is a non-decreasing function of the coordinate, so lo32 <= p <= hi32 puts p in the
  columns from index(lo32) to index(hi32), and p in a column strictly between lies inside.
  """
  K = lo_Kx3.shape[0]
  lo32, hi32 = f32_bounds(lo_Kx3, hi_Kx3)
  live = _live(lo_Kx3, hi_Kx3)
  g_lo, g_hi, vs, dims, _ = grid
  if np.any((lo32[:, live] < g_lo[:, None]) | (hi32[:, live] >= g_hi[:, None])):
    return None
  c0 = np.stack([_voxel_index(lo32[d], g_lo[d], vs[d], dims[d]) for d in range(2)], axis=1)
  c1 = np.stack([_voxel_index(hi32[d], g_lo[d], vs[d], dims[d]) for d in range(2)], axis=1)
  owners = _Owners(int(dims[0]), int(dims[1]), live, c0, c1, c0 + 1, c1 - 1, K)
  moving, static = np.zeros(K, np.int64), np.zeros(K, np.int64)
  for cols, lab, idx, col in sets:
    owners.add(cols, lab, idx, col, lo32, hi32, moving, static)
  owners.finish(lo32, hi32, moving, static)
  return moving, static
