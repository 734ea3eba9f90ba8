"""Per-scan statistics of LiDAR scans (real or simulated) and distances between data sets.

Rings: KITTI .bin files carry no ring field. `rings_from_order` derives it from the scan order:
a KITTI scan lists its 64 rings one after another, top ring first; each ring starts just left of
straight ahead (azimuth ~0), turns counter-clockwise through +-180 deg (where the azimuth jumps
by -360 deg) and ends just right of straight ahead. So the ring of point i is the number of
-360 jumps before it, minus one for points right of ahead (azimuth < 0). Jumps back (+360, from
points jittering about 180 deg) cancel. The `kitti` preset writes its points in the same order.
Elevation alone does not separate KITTI's rings: each laser sits about 0.2 m (upper block) or
0.1 m (lower block) above the LiDAR origin, so a near point's elevation rises by c / r, more than
the 1/3 deg ring spacing.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from streammos_jax.data import label_maps
from streammos_jax.synthetic import classes

RANGE_BINS = np.linspace(0.0, 80.0, 321)          # 0.25 m
REM_BINS = np.linspace(-0.005, 1.005, 102)        # 0.01 (KITTI remission is quantised so)
EL_BINS = np.linspace(-26.0, 6.0, 321)            # 0.1 deg
SHAPE_BINS = np.linspace(0.0, 1.0, 51)
BEV_BANDS = ((0.0, 10.0), (10.0, 20.0), (20.0, 30.0), (30.0, 40.0), (40.0, 50.0))
BEV_CELL = 0.5
KNN = 16
SHAPE_SAMPLES = 4000
STATIC_BACKGROUND = label_maps.BACKGROUND_IDS
CLASS_NAMES = classes.NAMES


def rings_from_order(xyz_Nx3: np.ndarray, beams: int = 64) -> np.ndarray:
  """Ring index [N] (0 = top) of a scan in KITTI point order (see the module docstring)."""
  az = np.arctan2(xyz_Nx3[:, 1], xyz_Nx3[:, 0])
  d = np.diff(az)
  w = np.concatenate([[0], np.cumsum(d < -np.pi) - np.cumsum(d > np.pi)])
  return np.clip(w - (az < 0), 0, beams - 1).astype(np.int64)


def shape_features(xyz_Nx3: np.ndarray, sel: np.ndarray, k: int = KNN) -> np.ndarray:
  """Planarity, linearity, scattering [M, 3] from the PCA of each selected point's k nearest
  neighbours in the whole scan (eigenvalues l1 >= l2 >= l3: (l2-l3)/l1, (l1-l2)/l1, l3/l1)."""
  if sel.size == 0:
    return np.zeros((0, 3))
  tree = cKDTree(xyz_Nx3)
  _, nn = tree.query(xyz_Nx3[sel], k=min(k, len(xyz_Nx3)))
  nb = xyz_Nx3[nn]
  nb = nb - nb.mean(1, keepdims=True)
  cov = np.einsum("mki,mkj->mij", nb, nb) / nb.shape[1]
  ev = np.linalg.eigvalsh(cov)[:, ::-1]
  l1 = np.maximum(ev[:, 0], 1e-12)
  return np.stack([(ev[:, 1] - ev[:, 2]) / l1, (ev[:, 0] - ev[:, 1]) / l1, ev[:, 2] / l1], 1)


def scan_stats(points_Nx4: np.ndarray, labels_N: np.ndarray | None,
               rng: np.random.Generator) -> dict:
  """Raw statistics of one scan (histograms as counts)."""
  xyz = points_Nx4[:, :3].astype(np.float64)
  rem = points_Nx4[:, 3].astype(np.float64)
  r = np.linalg.norm(xyz, axis=1)
  el = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(r, 1e-9), -1, 1)))
  ring = rings_from_order(xyz)
  out = {"points": int(len(xyz)), "rings": np.bincount(ring, minlength=64)[:64],
         "range": np.histogram(r, RANGE_BINS)[0], "remission": np.histogram(rem, REM_BINS)[0],
         "elevation": np.histogram(el, EL_BINS)[0], "labelled": labels_N is not None}
  rxy = np.hypot(xyz[:, 0], xyz[:, 1])
  cells = np.floor(xyz[:, :2] / BEV_CELL).astype(np.int64)
  occ = []
  for lo, hi in BEV_BANDS:
    m = (rxy >= lo) & (rxy < hi)
    n_occ = len(np.unique(cells[m, 0] * 100_003 + cells[m, 1]))
    occ.append(n_occ / (np.pi * (hi ** 2 - lo ** 2) / BEV_CELL ** 2))
  out["bev"] = np.array(occ)
  if labels_N is None:
    sel = rng.choice(len(xyz), min(SHAPE_SAMPLES, len(xyz)), replace=False)
  else:
    sem = (labels_N & 0xFFFF).astype(np.int64)
    ids, cnt = np.unique(sem, return_counts=True)
    out["classes"] = {int(i): int(c) for i, c in zip(ids, cnt)}
    moving = sem >= 251
    out["moving"] = int(moving.sum())
    out["moving_range"] = np.histogram(r[moving], RANGE_BINS)[0]
    out["class_range"] = {int(i): float(np.median(r[sem == i])) for i in ids}
    out["class_remission"] = {int(i): float(np.median(rem[sem == i])) for i in ids}
    static = np.where(np.isin(sem, STATIC_BACKGROUND))[0]
    sel = rng.choice(static, min(SHAPE_SAMPLES, len(static)), replace=False)
  f = shape_features(xyz, np.sort(sel))
  out["planarity"] = np.histogram(f[:, 0], SHAPE_BINS)[0]
  out["linearity"] = np.histogram(f[:, 1], SHAPE_BINS)[0]
  return out


def aggregate(stats: list[dict]) -> dict:
  """Sums of the scans' histograms and lists of their per-scan numbers."""
  lab = [s for s in stats if s["labelled"]]
  agg = {"scans": len(stats), "labelled_scans": len(lab),
         "points": np.array([s["points"] for s in stats], float)}
  for k in ("rings", "range", "remission", "elevation", "planarity", "linearity"):
    agg[k] = np.sum([s[k] for s in stats], axis=0)
  agg["bev"] = np.mean([s["bev"] for s in stats], axis=0)
  if lab:
    classes: dict[int, int] = {}
    for s in lab:
      for c, n in s["classes"].items():
        classes[c] = classes.get(c, 0) + n
    agg["classes"] = classes
    agg["moving_pct"] = np.array([100.0 * s["moving"] / max(s["points"], 1) for s in lab])
    agg["moving_range"] = np.sum([s["moving_range"] for s in lab], axis=0)
    for key in ("class_range", "class_remission"):
      per: dict[int, list] = {}
      for s in lab:
        for c, v in s[key].items():
          per.setdefault(c, []).append(v)
      agg[key] = {c: float(np.median(v)) for c, v in per.items()}
  return agg


# ----------------------------------------------------------------------------- distances

def centers(bins: np.ndarray) -> np.ndarray:
  return 0.5 * (bins[1:] + bins[:-1])


def wasserstein_hist(h1: np.ndarray, h2: np.ndarray, bins: np.ndarray) -> float:
  """Wasserstein-1 distance between two histograms on the same bins (units of the bins)."""
  if h1.sum() == 0 or h2.sum() == 0:
    return float("nan")
  c1, c2 = np.cumsum(h1) / h1.sum(), np.cumsum(h2) / h2.sum()
  return float(np.sum(np.abs(c1 - c2)[:-1] * np.diff(centers(bins))))


def wasserstein_samples(a: np.ndarray, b: np.ndarray) -> float:
  """Wasserstein-1 distance between two 1-D samples."""
  if len(a) == 0 or len(b) == 0:
    return float("nan")
  q = np.linspace(0.0, 1.0, 1001)
  return float(np.mean(np.abs(np.quantile(a, q) - np.quantile(b, q))))


def total_variation(p: np.ndarray, q: np.ndarray) -> float:
  """Total variation 0.5 * sum |p - q| between two non-negative vectors, normalised first."""
  if p.sum() == 0 or q.sum() == 0:
    return float("nan")
  return float(0.5 * np.abs(p / p.sum() - q / q.sum()).sum())


def hist_quantiles(h: np.ndarray, bins: np.ndarray, qs=(0.05, 0.25, 0.5, 0.75, 0.95)):
  """Quantiles of a histogrammed sample (bin centres)."""
  if h.sum() == 0:
    return [float("nan")] * len(qs)
  c = np.cumsum(h) / h.sum()
  x = centers(bins)
  return [float(x[min(np.searchsorted(c, q), len(x) - 1)]) for q in qs]


def class_vectors(a: dict, b: dict) -> tuple[list, np.ndarray, np.ndarray]:
  keys = sorted(set(a) | set(b))
  return keys, np.array([a.get(k, 0) for k in keys], float), np.array([b.get(k, 0) for k in keys],
                                                                          float)
