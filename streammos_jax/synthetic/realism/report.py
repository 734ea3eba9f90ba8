"""Realism report: real and simulated scan statistics side by side, one distance each.

    python -m streammos_jax.synthetic.realism --real ../shared/data/semantickitti-mini \
        --real ../shared/data/semantickitti-sample --sim data/kitti [--out realism_report]

Writes OUT/realism.md (the printed markdown tables), OUT/realism.json and OUT/realism.png
(histograms only, no rendered scan). Up to --max-scans scans per sequence, evenly spaced.
Statistics and distances (W1: Wasserstein-1 between the two normalised histograms or samples,
in the statistic's unit; TV: total variation between normalised vectors, 0..1):

- points per scan (W1, points); points per ring (TV over the 64 mean ring counts; rings from the
  scan order, see `realism.stats.rings_from_order`); range (W1, m); remission (W1);
  elevation seen from the LiDAR origin (W1, deg);
- labelled scans only: class fractions (TV over SemanticKITTI ids), moving points per scan
  (W1, percentage points), range of moving points (W1, m);
- BEV occupancy: fraction of occupied 0.5 m cells in 10 m bands to 50 m (mean absolute
  difference over the bands, percentage points);
- local geometry of static background points (labelled scans; all points otherwise):
  planarity and linearity from the PCA of the 16 nearest neighbours (W1).
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np

from streammos_jax.data import kitti_io, label_maps
from streammos_jax.synthetic import classes as C
from streammos_jax.synthetic.realism import stats as rs

GROUPS = (("road", (C.ROAD, C.LANE_MARKING)),
          *((C.NAMES[c], (c,)) for c in (C.PARKING, C.SIDEWALK, C.OTHER_GROUND, C.BUILDING,
                                         C.FENCE, C.OTHER_STRUCTURE, C.VEGETATION, C.TRUNK,
                                         C.TERRAIN, C.POLE, C.SIGN, C.OTHER_OBJECT)),
          ("vehicles (static)", C.VEHICLES),
          ("two-wheelers, persons (static)",
           (C.BICYCLE, C.MOTORCYCLE, C.PERSON, C.BICYCLIST, C.MOTORCYCLIST)),
          ("moving", label_maps.MOS_MOVING_IDS), ("unlabelled, outlier", (C.UNLABELED, C.OUTLIER)))


def list_scans(root: str, max_scans: int) -> list[tuple[str, int, bool]]:
  """(sequence dir, scan index, has labels) of up to max_scans scans per sequence."""
  if not os.path.isdir(os.path.join(root, "sequences")):
    raise kitti_io.DataError(f"{root}: no 'sequences' folder (expected SemanticKITTI layout)")
  out = []
  for sd in sorted(glob.glob(os.path.join(root, "sequences", "*"))):
    idx = kitti_io.list_scans(sd) if os.path.isdir(os.path.join(sd, "velodyne")) else []
    if not idx:
      continue
    lab = [i for i in idx if os.path.exists(kitti_io.label_path(sd, i))]
    pool = lab if lab else idx
    if len(pool) > max_scans:
      pool = [pool[int(round(k))] for k in np.linspace(0, len(pool) - 1, max_scans)]
    out += [(sd, i, i in lab) for i in pool]
  if not out:
    raise kitti_io.DataError(f"{root}: no scans under sequences/*/velodyne")
  return out


def collect(roots: list[str], max_scans: int, seed: int = 0) -> dict:
  """Aggregated statistics of the scans of one or more SemanticKITTI roots."""
  stats = []
  for root in roots:
    for k, (sd, i, has) in enumerate(list_scans(root, max_scans)):
      pts = kitti_io.read_scan(kitti_io.scan_path(sd, i))
      lab = kitti_io.read_labels(kitti_io.label_path(sd, i), pts.shape[0]) if has else None
      stats.append(rs.scan_stats(pts, lab, np.random.default_rng([seed, k, i])))
  return rs.aggregate(stats)


def _q(h, bins, fmt="{:.2f}", qs=(0.05, 0.25, 0.5, 0.75, 0.95)):
  return " ".join(fmt.format(v + 0.0) for v in np.round(rs.hist_quantiles(h, bins, qs), 2))


def compare(real: dict, sim: dict) -> list[dict]:
  """One row per statistic: summaries of both sides, the distance and its metric."""
  rows = []

  def row(name, a, b, dist, metric):
    rows.append({"statistic": name, "real": a, "sim": b, "distance": dist, "metric": metric})

  p = lambda x: f"{np.mean(x):,.0f} ({np.min(x):,.0f}-{np.max(x):,.0f})"
  row("points per scan, mean (min-max)", p(real["points"]), p(sim["points"]),
      rs.wasserstein_samples(real["points"], sim["points"]), "W1, points")
  ring = lambda a: a["rings"] / a["scans"]
  rp = lambda a: f"{np.min(ring(a)):,.0f} / {np.median(ring(a)):,.0f} / {np.max(ring(a)):,.0f}"
  row("points per ring, min / median / max", rp(real), rp(sim),
      rs.total_variation(real["rings"], sim["rings"]), "TV")
  for key, bins, name, unit in (("range", rs.RANGE_BINS, "range, q5 q25 q50 q75 q95", "m"),
                                ("remission", rs.REM_BINS, "remission, q5 q25 q50 q75 q95", ""),
                                ("elevation", rs.EL_BINS, "elevation, q5 q25 q50 q75 q95", "deg")):
    row(name, _q(real[key], bins), _q(sim[key], bins),
        rs.wasserstein_hist(real[key], sim[key], bins), f"W1{', ' + unit if unit else ''}")
  if "classes" in real and "classes" in sim:
    _, a, b = rs.class_vectors(real["classes"], sim["classes"])
    row("class fractions (SemanticKITTI ids)", f"{len(real['classes'])} ids",
        f"{len(sim['classes'])} ids", rs.total_variation(a, b), "TV")
    m = lambda x: f"{np.median(x):.2f} ({np.min(x):.2f}-{np.max(x):.2f})"
    row("moving points per scan, %, median (min-max)", m(real["moving_pct"]),
        m(sim["moving_pct"]), rs.wasserstein_samples(real["moving_pct"], sim["moving_pct"]),
        "W1, % points")
    row("range of moving points, q25 q50 q75", _q(real["moving_range"], rs.RANGE_BINS,
                                                  qs=(0.25, 0.5, 0.75)),
        _q(sim["moving_range"], rs.RANGE_BINS, qs=(0.25, 0.5, 0.75)),
        rs.wasserstein_hist(real["moving_range"], sim["moving_range"], rs.RANGE_BINS), "W1, m")
  bev = lambda a: " ".join(f"{100 * v:.1f}" for v in a["bev"])
  row("BEV occupancy %, bands 0-10 .. 40-50 m", bev(real), bev(sim),
      float(100 * np.mean(np.abs(real["bev"] - sim["bev"]))), "mean abs diff, % points")
  for key in ("planarity", "linearity"):
    row(f"{key} of static points, q25 q50 q75", _q(real[key], rs.SHAPE_BINS, qs=(.25, .5, .75)),
        _q(sim[key], rs.SHAPE_BINS, qs=(.25, .5, .75)),
        rs.wasserstein_hist(real[key], sim[key], rs.SHAPE_BINS), "W1")
  return rows


def group_fractions(agg: dict) -> dict[str, float]:
  tot = max(sum(agg["classes"].values()), 1)
  return {g: 100.0 * sum(agg["classes"].get(i, 0) for i in ids) / tot for g, ids in GROUPS}


def markdown(rows: list[dict], real: dict, sim: dict) -> str:
  lines = [f"scans: real {real['scans']} ({real['labelled_scans']} labelled), "
           f"sim {sim['scans']} ({sim['labelled_scans']} labelled)", "",
           "| statistic | real | sim | distance | metric |", "|---|---|---|---|---|"]
  for r in rows:
    lines.append(f"| {r['statistic']} | {r['real']} | {r['sim']} | {r['distance']:.3g} | "
                 f"{r['metric']} |")
  if "classes" in real and "classes" in sim:
    gr, gs = group_fractions(real), group_fractions(sim)
    lines += ["", "| class group | real % | sim % |", "|---|---|---|"]
    lines += [f"| {g} | {gr[g]:.2f} | {gs[g]:.2f} |" for g, _ in GROUPS]
  return "\n".join(lines)


def _jsonable(x):
  if isinstance(x, dict):
    return {str(k): _jsonable(v) for k, v in x.items()}
  if isinstance(x, (list, tuple)):
    return [_jsonable(v) for v in x]
  if isinstance(x, np.ndarray):
    return x.tolist()
  if isinstance(x, (np.floating, np.integer)):
    return x.item()
  return x


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.synthetic.realism",
                               description=__doc__.split("\n")[0])
  ap.add_argument("--real", action="append", required=True, help="real SemanticKITTI root "
                  "(repeatable)")
  ap.add_argument("--sim", action="append", required=True, help="simulated root (repeatable)")
  ap.add_argument("--out", default="realism_report", help="folder for realism.{md,json,png}")
  ap.add_argument("--max-scans", type=int, default=10, help="scans per sequence")
  args = ap.parse_args(argv)
  try:
    real = collect(args.real, args.max_scans)
    sim = collect(args.sim, args.max_scans)
  except (kitti_io.DataError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  rows = compare(real, sim)
  md = markdown(rows, real, sim)
  print(md)
  os.makedirs(args.out, exist_ok=True)
  with open(os.path.join(args.out, "realism.md"), "w") as f:
    f.write(md + "\n")
  doc = {"real_roots": args.real, "sim_roots": args.sim, "rows": rows, "real": real,
         "sim": sim, "bins": {"range": rs.RANGE_BINS, "remission": rs.REM_BINS,
                              "elevation": rs.EL_BINS, "shape": rs.SHAPE_BINS}}
  if "classes" in real and "classes" in sim:
    doc["groups"] = {"real": group_fractions(real), "sim": group_fractions(sim)}
  with open(os.path.join(args.out, "realism.json"), "w") as f:
    json.dump(_jsonable(doc), f, indent=1)
  from streammos_jax.synthetic.realism import plot as realism_plot
  realism_plot.plot(real, sim, rows, os.path.join(args.out, "realism.png"))
  print(f"wrote {args.out}/realism.md, realism.json, realism.png")
  return 0


if __name__ == "__main__":
  sys.exit(main())
