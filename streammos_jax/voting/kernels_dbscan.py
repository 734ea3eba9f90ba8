"""Compiled DBSCAN for instance voting (numba; voting/dbscan.py gives the rules it follows).

Distances are float64 squared differences summed x, then y, then z and compared with eps * eps,
as scikit-learn's KD-tree does; compiled without fastmath (voting/kernels.py), so the
labels are scikit-learn's bit for bit.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.voting.kernels import _jit


@_jit
def _rdist(ax, ay, az, bx, by, bz) -> float:
  """Squared distance as scikit-learn's KD-tree sums it: x, then y, then z, float64."""
  d = ax - bx
  s = d * d
  d = ay - by
  s = s + d * d
  d = az - bz
  return s + d * d


@_jit
def _gap(lx, ly, lz, hx, hy, hz, x0, y0, z0, x1, y1, z1) -> float:
  """Squared gap between the boxes [lx, hx] x [ly, hy] x [lz, hz] and [x0, x1] x ... (helpers
  of the hot loops take scalars only: array arguments cost reference counting per call)."""
  gx = max(lx - x1, x0 - hx, 0.0)
  gy = max(ly - y1, y0 - hy, 0.0)
  gz = max(lz - z1, z0 - hz, 0.0)
  return gx * gx + gy * gy + gz * gz


@_jit
def dbscan(X_Px3, eps, min_samples):
  """DBSCAN labels [P] (-1 noise) of float64 points (finite; see dbscan.py for the rules), or
  an empty array when the grid is too large for int64 cell keys.

  Grid of side < eps / sqrt(3), so two points of a cell are neighbours and every neighbour lies
  within 2 cells on each axis; padded by 2 cells on every side so that those cells have valid
  keys. Works on the points sorted by cell (x, y, z: their coordinates in that order)."""
  n = X_Px3.shape[0]
  r2 = eps * eps
  side = eps / np.sqrt(3.0) * (1 - 1e-7)
  o = np.empty(3)
  dims = np.empty(3, np.int64)
  span = 1.0
  for d in range(3):
    o[d] = X_Px3[:, d].min()
    span *= np.floor((X_Px3[:, d].max() - o[d]) / side) + 5
  if span >= 2.0**62:                  # cell keys would overflow: no labels (the caller falls back)
    return np.empty(0, np.int64)
  for d in range(3):
    dims[d] = np.int64(np.floor((X_Px3[:, d].max() - o[d]) / side)) + 5   # floor is monotone
  cell_P = np.empty(n, np.int64)
  for i in range(n):
    i0 = np.int64(np.floor((X_Px3[i, 0] - o[0]) / side)) + 2
    i1 = np.int64(np.floor((X_Px3[i, 1] - o[1]) / side)) + 2
    i2 = np.int64(np.floor((X_Px3[i, 2] - o[2]) / side)) + 2
    cell_P[i] = (i0 * dims[1] + i1) * dims[2] + i2
  order = np.argsort(cell_P)   # any order within a cell will do
  keys = cell_P[order]
  x, y, z = X_Px3[order, 0], X_Px3[order, 1], X_Px3[order, 2]
  starts = np.empty(n + 1, np.int64)   # cell c: sorted points starts[c]:starts[c + 1]
  n_cells = 0
  for j in range(n):
    if j == 0 or keys[j] != keys[j - 1]:
      starts[n_cells] = j
      n_cells += 1
  starts[n_cells] = n
  ukey = keys[starts[:n_cells]]
  # Neighbour cells (CSR, self included), those within 1 on every axis first
  # (nb[nb_start[c]:nb_mid[c]]), then the others. For each of the 25 columns (di, dj) around a
  # cell, the cells within 2 in z have keys in [key + off - 2, key + off + 2]; cells come in
  # increasing key order, so one pointer per column walks the sorted keys once.
  off, ring_d = np.empty(25, np.int64), np.empty(25, np.int64)
  for t in range(25):
    di, dj = t // 5 - 2, t % 5 - 2
    off[t] = (di * dims[1] + dj) * dims[2]
    ring_d[t] = max(abs(di), abs(dj))
  ptr = np.zeros(25, np.int64)
  nb_start = np.zeros(n_cells + 1, np.int64)
  nb_mid = np.zeros(n_cells, np.int64)
  nb = np.empty(32 * n_cells + 128, np.int64)
  far = np.empty(125, np.int64)
  m = 0
  for c in range(n_cells):
    if m + 125 > nb.size:
      nb = np.concatenate((nb, np.empty(nb.size, np.int64)))
    n_far = 0
    for t in range(25):
      base = ukey[c] + off[t]
      q = ptr[t]
      while q < n_cells and ukey[q] < base - 2:
        q += 1
      ptr[t] = q
      while q < n_cells and ukey[q] <= base + 2:
        if max(abs(ukey[q] - base), ring_d[t]) <= 1:
          nb[m] = q
          m += 1
        else:
          far[n_far] = q
          n_far += 1
        q += 1
    nb_mid[c] = m
    for t in range(n_far):
      nb[m] = far[t]
      m += 1
    nb_start[c + 1] = m
  # Bounding boxes of the cells' points (all, then core only), to skip cells beyond eps.
  box = np.empty((n_cells, 12))
  for c in range(n_cells):
    for d in range(6):
      box[c, d] = np.inf if d < 3 else -np.inf
      box[c, 6 + d] = np.inf if d < 3 else -np.inf
    for j in range(starts[c], starts[c + 1]):
      box[c, 0], box[c, 1], box[c, 2] = min(box[c, 0], x[j]), min(box[c, 1], y[j]), min(box[c, 2], z[j])
      box[c, 3], box[c, 4], box[c, 5] = max(box[c, 3], x[j]), max(box[c, 4], y[j]), max(box[c, 5], z[j])
  lim = r2 * (1 + 1e-6)    # a box gap beyond this: every computed rdist is beyond eps * eps
  # Core points: a cell of >= min_samples points is all core; others count their neighbours.
  core = np.zeros(n, np.bool_)
  for c in range(n_cells):
    for j in range(starts[c], starts[c + 1]):
      cnt = starts[c + 1] - starts[c]
      q = nb_start[c]
      while cnt < min_samples and q < nb_start[c + 1]:
        c2 = nb[q]
        q += 1
        if c2 == c or _gap(box[c2, 0], box[c2, 1], box[c2, 2], box[c2, 3], box[c2, 4], box[c2, 5],
                           x[j], y[j], z[j], x[j], y[j], z[j]) > lim:
          continue
        for j2 in range(starts[c2], starts[c2 + 1]):
          if _rdist(x[j], y[j], z[j], x[j2], y[j2], z[j2]) <= r2:
            cnt += 1
            if cnt >= min_samples:
              break
      core[j] = cnt >= min_samples
  has_core = np.zeros(n_cells, np.bool_)
  for c in range(n_cells):
    for j in range(starts[c], starts[c + 1]):
      if core[j]:
        has_core[c] = True
        box[c, 6], box[c, 7], box[c, 8] = min(box[c, 6], x[j]), min(box[c, 7], y[j]), min(box[c, 8], z[j])
        box[c, 9], box[c, 10], box[c, 11] = max(box[c, 9], x[j]), max(box[c, 10], y[j]), max(box[c, 11], z[j])
  # Components of the core cells: linked at the first two of their core points within eps;
  # the nearest cells first, so that most farther pairs are already joined when reached.
  parent = np.arange(n_cells)
  for ring in range(2):
    for c in range(n_cells):
      if not has_core[c]:
        continue
      q0, q1 = (nb_start[c], nb_mid[c]) if ring == 0 else (nb_mid[c], nb_start[c + 1])
      for q in range(q0, q1):
        c2 = nb[q]
        if c2 <= c or not has_core[c2]:
          continue
        ra, rb = c, c2
        while parent[ra] != ra:   # union-find roots, path halving
          parent[ra] = parent[parent[ra]]
          ra = parent[ra]
        while parent[rb] != rb:
          parent[rb] = parent[parent[rb]]
          rb = parent[rb]
        if ra == rb or _gap(box[c2, 6], box[c2, 7], box[c2, 8], box[c2, 9], box[c2, 10], box[c2, 11],
                            box[c, 6], box[c, 7], box[c, 8], box[c, 9], box[c, 10], box[c, 11]) > lim:
          continue
        linked = False
        for j in range(starts[c], starts[c + 1]):
          if core[j]:
            for j2 in range(starts[c2], starts[c2 + 1]):
              if core[j2] and _rdist(x[j], y[j], z[j], x[j2], y[j2], z[j2]) <= r2:
                linked = True
                break
            if linked:
              break
        if linked:
          parent[max(ra, rb)] = min(ra, rb)
  # Clusters numbered by their lowest core point (scikit-learn visits points in index order).
  pos = np.empty(n, np.int64)          # original index -> sorted position
  cell_of = np.empty(n, np.int64)      # sorted position -> cell
  for c in range(n_cells):
    for j in range(starts[c], starts[c + 1]):
      cell_of[j] = c
  pos[order] = np.arange(n)
  for c in range(n_cells):             # every cell straight to its root
    root = c
    while parent[root] != root:
      root = parent[root]
    parent[c] = root
  rank = np.full(n_cells, -1, np.int64)
  lab = np.full(n, -1, np.int64)       # by sorted position
  n_clusters = 0
  for a in range(n):
    j = pos[a]
    if core[j]:
      root = parent[cell_of[j]]
      if rank[root] < 0:
        rank[root] = n_clusters
        n_clusters += 1
      lab[j] = rank[root]
  # Border points: the lowest cluster number among their core neighbours.
  out = np.empty(n, np.int64)
  for c in range(n_cells):
    for j in range(starts[c], starts[c + 1]):
      if not core[j]:
        best = n
        for q in range(nb_start[c], nb_start[c + 1]):
          c2 = nb[q]
          if not has_core[c2] or (c2 != c and _gap(box[c2, 6], box[c2, 7], box[c2, 8], box[c2, 9], box[c2, 10],
                                                   box[c2, 11], x[j], y[j], z[j], x[j], y[j], z[j]) > lim):
            continue
          for j2 in range(starts[c2], starts[c2 + 1]):
            if core[j2] and lab[j2] < best and (
                c2 == c or _rdist(x[j], y[j], z[j], x[j2], y[j2], z[j2]) <= r2):
              best = lab[j2]
        if best < n:
          lab[j] = best
      out[order[j]] = lab[j]
  return out
