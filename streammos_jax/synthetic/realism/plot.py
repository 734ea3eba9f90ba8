"""One PNG of the realism report: real and simulated histograms overlaid (no scan is drawn)."""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.realism import stats as rs


def _norm(h):
  h = np.asarray(h, float)
  return h / h.sum() if h.sum() else h


def plot(real: dict, sim: dict, rows: list[dict], path: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  dist = {r["statistic"].split(",")[0]: f"{r['distance']:.3g} ({r['metric']})" for r in rows}
  fig, axs = plt.subplots(3, 4, figsize=(20, 12))
  ax = iter(axs.ravel())
  sides = (("real", real, "tab:blue"), ("sim", sim, "tab:orange"))

  def hist(a, key, bins, title, xlabel, log=False):
    for name, agg, col in sides:
      a.plot(rs.centers(bins), _norm(agg[key]), color=col, label=name, lw=1.2)
    a.set_title(f"{title}\n{dist.get(title, '')}", fontsize=10)
    a.set_xlabel(xlabel)
    if log:
      a.set_yscale("log")
    a.legend(fontsize=8)

  a = next(ax)
  for name, agg, col in sides:
    a.plot(agg["rings"] / agg["scans"], color=col, label=name)
  a.set_title(f"points per ring\n{dist['points per ring']}", fontsize=10)
  a.set_xlabel("ring (0 = top)")
  a.legend(fontsize=8)
  hist(next(ax), "range", rs.RANGE_BINS, "range", "m", log=True)
  hist(next(ax), "remission", rs.REM_BINS, "remission", "remission", log=True)
  hist(next(ax), "elevation", rs.EL_BINS, "elevation", "deg from the LiDAR origin")
  a = next(ax)
  if "classes" in real and "classes" in sim:
    keys, pr, ps = rs.class_vectors(real["classes"], sim["classes"])
    x = np.arange(len(keys))
    a.bar(x - 0.2, 100 * _norm(pr), 0.4, label="real", color="tab:blue")
    a.bar(x + 0.2, 100 * _norm(ps), 0.4, label="sim", color="tab:orange")
    a.set_xticks(x, [rs.CLASS_NAMES.get(k, str(k)) for k in keys], rotation=90, fontsize=7)
    a.set_ylabel("% of points")
    a.set_title(f"class fractions\n{dist['class fractions (SemanticKITTI ids)']}", fontsize=10)
    a.legend(fontsize=8)
  a = next(ax)
  if "moving_pct" in real and "moving_pct" in sim:
    for k, (name, agg, col) in enumerate(sides):
      v = agg["moving_pct"]
      a.scatter(np.full(len(v), k) + np.linspace(-0.2, 0.2, len(v)), v, s=10, color=col,
                label=name)
    a.set_xticks([0, 1], ["real", "sim"])
    a.set_ylabel("% of the scan's points")
    a.set_title(f"moving points per scan\n{dist['moving points per scan']}", fontsize=10)
  a = next(ax)
  if "moving_range" in real and "moving_range" in sim:
    bins = rs.RANGE_BINS[::8]
    for name, agg, col in sides:
      h = np.add.reduceat(agg["moving_range"], np.arange(0, len(agg["moving_range"]), 8))
      a.step(rs.centers(bins), _norm(h), where="mid", color=col, label=name)
    a.set_title(f"range of moving points\n{dist['range of moving points']}", fontsize=10)
    a.set_xlabel("m")
    a.legend(fontsize=8)
  a = next(ax)
  x = np.arange(len(rs.BEV_BANDS))
  a.bar(x - 0.2, 100 * real["bev"], 0.4, label="real", color="tab:blue")
  a.bar(x + 0.2, 100 * sim["bev"], 0.4, label="sim", color="tab:orange")
  a.set_xticks(x, [f"{lo:.0f}-{hi:.0f} m" for lo, hi in rs.BEV_BANDS])
  a.set_ylabel("% of 0.5 m cells occupied")
  a.set_title(f"BEV occupancy\n{dist['BEV occupancy %']}", fontsize=10)
  a.legend(fontsize=8)
  hist(next(ax), "planarity", rs.SHAPE_BINS, "planarity of static points", "(l2 - l3) / l1")
  hist(next(ax), "linearity", rs.SHAPE_BINS, "linearity of static points", "(l1 - l2) / l1")
  a = next(ax)
  for k, (name, agg, col) in enumerate(sides):
    v = agg["points"]
    a.scatter(np.full(len(v), k) + np.linspace(-0.2, 0.2, len(v)), v / 1e3, s=10, color=col)
  a.set_xticks([0, 1], ["real", "sim"])
  a.set_ylabel("thousand points")
  a.set_title(f"points per scan\n{dist['points per scan']}", fontsize=10)
  a = next(ax)
  if "class_remission" in real and "class_remission" in sim:
    keys = [k for k in sorted(real["class_remission"]) if k in sim["class_remission"]]
    x = np.arange(len(keys))
    a.bar(x - 0.2, [real["class_remission"][k] for k in keys], 0.4, color="tab:blue",
          label="real")
    a.bar(x + 0.2, [sim["class_remission"][k] for k in keys], 0.4, color="tab:orange",
          label="sim")
    a.set_xticks(x, [rs.CLASS_NAMES.get(k, str(k)) for k in keys], rotation=90, fontsize=7)
    a.set_title("median remission per class (no distance)", fontsize=10)
    a.legend(fontsize=8)
  fig.suptitle(f"realism: real {real['scans']} scans vs sim {sim['scans']} scans", fontsize=13)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
