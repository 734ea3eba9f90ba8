"""DBSCAN for instance voting: scikit-learn's labels, computed on a grid (docs/SPEED.md).

`dbscan_labels(xyz, eps, min_samples)` returns what `sklearn.cluster.DBSCAN(eps=eps,
min_samples=min_samples).fit_predict(xyz)` returns (same partition, same cluster numbers, same
noise), at a cost that grows with the number of points rather than the number of neighbour
pairs (dense LiDAR objects have hundreds of neighbours per point within 0.3 m). The per-point
loops are compiled (voting/kernels_dbscan.py).
"""
from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN

from streammos_jax.voting.kernels_dbscan import dbscan as _dbscan_kernel


def dbscan_labels(xyz_Px3: np.ndarray, eps: float, min_samples: int) -> np.ndarray:
  """DBSCAN cluster label per point (-1 noise), identical to scikit-learn's (metric euclidean).

  scikit-learn's rules, reproduced: p and q are neighbours when their squared distance (float64,
  summed x, y, z, as its KD-tree does) is <= eps * eps; a core point has >= min_samples
  neighbours, itself included; clusters are the connected components of the core points,
  numbered in the order of their lowest point index; a border point (not core, next to a core
  point) joins the lowest-numbered cluster among its core neighbours; the rest is noise.

  How: cells of side eps / sqrt(3) (slightly less), so all points of a cell are neighbours and
  every neighbour lies within 2 cells on each axis: a cell with >= min_samples points is all
  core; points of sparser cells count their neighbours (stopping at min_samples); two core
  cells are linked (union-find) at the first pair of their core points found within eps, only
  when not yet in one component; border points look at the core points of their 125 cells.
  Every decision uses the exact arithmetic above. Empty inputs, eps <= 0, min_samples < 2 and
  grids too large for int64 keys go to scikit-learn itself.
  """
  X = np.asarray(xyz_Px3, np.float64).reshape(-1, 3)
  n = X.shape[0]
  if n == 0 or not eps > 0 or min_samples < 2:
    return DBSCAN(eps=eps, min_samples=min_samples).fit_predict(np.asarray(xyz_Px3).reshape(-1, 3))
  if not np.all(np.isfinite(X)):
    raise ValueError("dbscan_labels: non-finite point coordinates")
  labels = _dbscan_kernel(np.ascontiguousarray(X), float(eps), int(min_samples))
  if labels.size != n:                        # cell keys would overflow int64
    return DBSCAN(eps=eps, min_samples=min_samples).fit_predict(np.asarray(xyz_Px3).reshape(-1, 3))
  return labels
