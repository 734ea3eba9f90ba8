"""DBSCAN for instance voting: scikit-learn's labels, computed on a grid (docs/SPEED.md).

`dbscan_labels(xyz, eps, min_samples)` returns what `sklearn.cluster.DBSCAN(eps=eps,
min_samples=min_samples).fit_predict(xyz)` returns (same partition, same cluster numbers, same
noise), at a cost that grows with the number of points rather than the number of neighbour
pairs (dense LiDAR objects have hundreds of neighbours per point within 0.3 m).
"""
from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree
from sklearn.cluster import DBSCAN

SMALL = 64  # inputs up to this size go to scikit-learn itself


def _rdist(X: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
  """Squared distances of point pairs, summed as scikit-learn's KD-tree does (x, then y, then z)."""
  d = X[a] - X[b]
  return (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
  g = coo_matrix((np.ones(a.size, np.int8), (a, b)), shape=(n, n))
  return connected_components(g, directed=False)[1]


def _exact_neighbours(X: np.ndarray, tree: cKDTree, i: int, r_hi: float, r2: float) -> np.ndarray:
  nb = np.asarray(tree.query_ball_point(X[i], r_hi), np.intp)
  return nb[_rdist(X, np.full(nb.size, i), nb) <= r2]


def dbscan_labels(xyz_Px3: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
  """DBSCAN cluster label per point (-1 noise), identical to scikit-learn's (metric euclidean).

  scikit-learn's rules, reproduced: p and q are neighbours when their squared distance (float64,
  summed x, y, z, as its KD-tree does) is <= eps * eps; a core point has >= min_samples
  neighbours, itself included; clusters are the connected components of the core points,
  numbered in the order of their lowest point index; a border point (not core, next to a core
  point) joins the lowest-numbered cluster among its core neighbours; the rest is noise.

  How: cells of side eps / sqrt(3) (slightly less), so all points of a cell are neighbours: a
  cell with >= min_samples points is all core and its core points are connected. Points of the
  sparser cells get a k-nearest-neighbour query (k = min_samples). Cells are linked first by one
  representative core point each (pairs of representatives within eps), then exactly, point by
  point, only between neighbouring cells (within 2 cells on each axis) still in different
  components. Border points ask for their min_samples - 1 nearest core points (a non-core
  point has at most min_samples - 2 neighbours besides itself). The KD-trees only propose
  candidates with a relative margin of 1e-9 on eps; every decision is taken with the exact
  arithmetic above, and any candidate that lands within that margin is settled with an exact
  neighbour list. Inputs of up to SMALL points go to scikit-learn itself.
  """
  X = np.asarray(xyz_Px3, np.float64).reshape(-1, 3)
  n = X.shape[0]
  if n <= SMALL or not eps > 0 or min_samples < 2:
    return DBSCAN(eps=eps, min_samples=min_samples).fit_predict(np.asarray(xyz_Px3).reshape(-1, 3))
  if not np.all(np.isfinite(X)):
    raise ValueError("dbscan_labels: non-finite point coordinates")
  r2, r_hi, r_lo = eps * eps, eps * (1 + 1e-9), eps * (1 - 1e-9)
  side = eps / np.sqrt(3.0) * (1 - 1e-7)
  origin = X.min(axis=0)
  ijk = np.floor((X - origin) / side).astype(np.int64)
  dims = ijk.max(axis=0) + 1
  _, cell, count = np.unique((ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2],
                             return_inverse=True, return_counts=True)
  core = count[cell] >= min_samples
  tree = cKDTree(X, balanced_tree=False)
  sparse = np.flatnonzero(~core)
  exact: dict[int, np.ndarray] = {}      # rows of `sparse` settled with an exact neighbour list
  if sparse.size:
    d, j = tree.query(X[sparse], k=min_samples, distance_upper_bound=r_hi)
    d, j = d.reshape(sparse.size, min_samples), j.reshape(sparse.size, min_samples)
    core[sparse[d[:, -1] < r_lo]] = True
    for r in np.flatnonzero((d[:, -1] >= r_lo) & (d[:, -1] <= r_hi)):
      exact[int(r)] = nb = _exact_neighbours(X, tree, int(sparse[r]), r_hi, r2)
      core[sparse[r]] = nb.size >= min_samples
  labels = np.full(n, -1, np.intp)
  ci = np.flatnonzero(core)
  if ci.size == 0:
    return labels
  # Core cells, each represented by one of its core points nearest to the cell centre.
  cc = cell[ci]
  dc = (((X[ci] - origin) - (ijk[ci] + 0.5) * side) ** 2).sum(axis=1)
  best = np.full(count.size, np.inf)
  np.minimum.at(best, cc, dc)
  rep_of = np.full(count.size, -1, np.intp)
  is_best = dc == best[cc]
  rep_of[cc[is_best]] = ci[is_best]
  core_cells = np.flatnonzero(rep_of >= 0)
  reps, n_cells = rep_of[core_cells], core_cells.size
  node = np.full(count.size, -1, np.intp)
  node[core_cells] = np.arange(n_cells)
  pairs = cKDTree(X[reps], balanced_tree=False).query_pairs(r_hi, output_type="ndarray").reshape(-1, 2)
  pairs = pairs[_rdist(X, reps[pairs[:, 0]], reps[pairs[:, 1]]) <= r2]
  comp = _components(n_cells, pairs[:, 0], pairs[:, 1])
  # Neighbouring core cells (within 2 cells on every axis) still in different components:
  # exact checks between all their core points.
  near = cKDTree(ijk[reps], balanced_tree=False).query_pairs(2.5, p=np.inf, output_type="ndarray")
  near = near.reshape(-1, 2)
  near = near[comp[near[:, 0]] != comp[near[:, 1]]]
  if near.size:
    cn = node[cc]
    involved = np.zeros(n_cells, bool)
    involved[near.ravel()] = True
    sel = involved[cn]
    grouped = ci[sel][np.argsort(cn[sel], kind="stable")]
    size = np.bincount(cn[sel], minlength=n_cells)
    start = np.cumsum(size) - size
    A, B = near[:, 0], near[:, 1]
    nB = size[B]
    tot = size[A] * nB
    pid = np.repeat(np.arange(A.size), tot)
    loc = np.arange(int(tot.sum())) - np.repeat(np.cumsum(tot) - tot, tot)
    ia = grouped[start[A][pid] + loc // nB[pid]]
    ib = grouped[start[B][pid] + loc % nB[pid]]
    linked = np.unique(pid[_rdist(X, ia, ib) <= r2])
    if linked.size:
      comp = _components(n_cells, np.r_[pairs[:, 0], A[linked]], np.r_[pairs[:, 1], B[linked]])
  # Clusters numbered by their lowest core index (scikit-learn visits points in order).
  pc = comp[node[cc]]
  first = np.full(comp.max() + 1, n, np.intp)
  np.minimum.at(first, pc, ci)
  used = np.flatnonzero(first < n)
  rank = np.empty(first.size, np.intp)
  rank[used[np.argsort(first[used])]] = np.arange(used.size)
  labels[ci] = rank[pc]
  # Border points: a non-core point has fewer than min_samples neighbours, itself included, so
  # its k-nearest query above returned all of them (or it was settled exactly).
  if sparse.size:
    big = np.iinfo(np.intp).max
    best_label = np.full(n, big, np.intp)
    rows = ~core[sparse]
    rows[list(exact)] = False
    r_, c_ = np.nonzero(rows[:, None] & np.isfinite(d))
    a, b = sparse[r_], j[r_, c_]
    keep = core[b]
    a, b = a[keep], b[keep]
    keep = _rdist(X, a, b) <= r2
    np.minimum.at(best_label, a[keep], labels[b[keep]])
    for r, nb in exact.items():
      nb = nb[core[nb]]
      if not core[sparse[r]] and nb.size:
        best_label[sparse[r]] = labels[nb].min()
    hit = best_label < big
    labels[hit] = best_label[hit]
  return labels
