"""Simulated persons and cyclists against real KITTI HDL-64E instances, at equal range.

    python -m streammos_jax.synthetic.realism.instances --sim data/kitti \
        [--real $STREAMMOS_SHARED/data/kitti-instances] [--every 5] [--plot FIG.png] [--json OUT]

Real: the instance bank of `$STREAMMOS_SHARED/data/kitti-instances` (index.csv and N x 4 float32
.bin crops of KITTI 3D-object boxes, velodyne frame, the lowest 0.1 m of each box cut off).
Simulated: every person (30, moving 254) and bicyclist (31, moving 255) instance in the labelled
scans of one or more SemanticKITTI-layout roots (a written `kitti` preset), every `--every`-th
frame. The same selection is applied to both: points lower than 0.1 m above the ground are
dropped (real: above the box bottom; simulated: above the median height of the ground-labelled
points within 1.5 m of the instance), an instance needs at least 10 points left, as in the bank,
and its centroid must lie in the front camera's field of view (|azimuth| <= 40 deg, `FOV_DEG`):
KITTI labels objects only there, so the bank holds no other.

Per instance: range (horizontal distance of the points' centroid), points, height (z span),
width (extent across the line of sight), remission mean and share of zero remissions, and the
ring pattern: the number of distinct laser rows that hit it and their median vertical spacing
(`ring_rows`: elevation clusters after the HDL-64E's per-laser vertical offset). Instances are
binned by range (`RANGE_BINS`; table of medians), points are fitted against range on a log-log
scale (n = n10 (r / 10 m)^slope; the bank's README gives slopes -1.7 and -1.8), and each real
instance is set against the median of the simulated ones within +-15 % of its range
(`matched`: real / sim for points, real - sim for the others).
Beyond 45 m the simulator leaves a rising share of points unlabelled, as SemanticKITTI does, so
its far instances lose points that the box-cut bank keeps: the fit uses ranges up to 45 m.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import sys

import numpy as np
from scipy.spatial import cKDTree

from streammos_jax.data import kitti_io
from streammos_jax.synthetic import classes as C
from streammos_jax.synthetic import hdl64e

# Simulated semantic ids per compared class, and the bank's class names.
SIM_IDS = {"person": (C.PERSON, C.MOVING_ID[C.PERSON]),
           "cyclist": (C.BICYCLIST, C.MOVING_ID[C.BICYCLIST])}
REAL_NAMES = {"Pedestrian": "person", "Cyclist": "cyclist"}
GROUND_IDS = (C.ROAD, C.PARKING, C.SIDEWALK, C.OTHER_GROUND, C.LANE_MARKING, C.TERRAIN)
RANGE_BINS = (0.0, 12.0, 20.0, 30.0, 45.0, 60.0)
FIT_MAX_RANGE = 45.0
MIN_POINTS = 10
MATCH_REL, MATCH_MIN = 0.15, 5   # `matched`: sim instances within +-15 % of the range, at least 5
GROUND_CUT = 0.1              # m: the bank drops the lowest 0.1 m of each box
GROUND_RADIUS = 1.5           # m: ground points this close (xy) give a simulated instance's ground
FOV_DEG = 40.0                # KITTI's front camera: atan(621 px / 721 px) = 40.7 deg
RING_GAP_DEG = 0.15           # rings are >= 0.25 deg apart; points of one ring within ~0.05
STATS = ("points", "height", "width", "remission", "zero_rem", "rings", "ring_dz")
LABELS = {"points": "points", "height": "height m", "width": "width m",
          "remission": "remission", "zero_rem": "zero rem.", "rings": "rings",
          "ring_dz": "ring dz m"}


def ring_rows(xyz_Nx3: np.ndarray) -> tuple[int, float]:
  """(number of laser rows, median vertical spacing of neighbouring rows in m; nan for one row)
  of an object's points. Each HDL-64E laser sits c m above the LiDAR origin, so a near point's
  elevation from the origin rises by c / r (`hdl64e`); the elevation is taken from the height of
  the laser whose model elevation lies nearest, and the elevations are split into rows where
  sorted neighbours are more than RING_GAP_DEG apart."""
  rxy = np.maximum(np.hypot(xyz_Nx3[:, 0], xyz_Nx3[:, 1]), 1e-6)
  z = xyz_Nx3[:, 2]
  e0, c = np.deg2rad(hdl64e.ELEVATION_DEG), hdl64e.VERT_OFFSET_M
  k = np.abs(np.arctan2(z[:, None] - c, rxy[:, None]) - e0).argmin(axis=1)
  el = np.degrees(np.arctan2(z - c[k], rxy))
  order = np.argsort(el)
  row = np.concatenate([[0], np.cumsum(np.diff(el[order]) > RING_GAP_DEG)])
  n = int(row[-1]) + 1 if row.size else 0
  if n < 2:
    return n, float("nan")
  zs = np.bincount(row, z[order]) / np.bincount(row)
  return n, float(np.median(np.diff(zs)))


def instance_stats(points_Nx4: np.ndarray, ground_z: float) -> dict | None:
  """The statistics of one instance's points after the ground cut (points at or below
  ground_z + GROUND_CUT go), or None when fewer than MIN_POINTS are left."""
  p = np.asarray(points_Nx4, np.float64)
  p = p[p[:, 2] > ground_z + GROUND_CUT]
  if len(p) < MIN_POINTS:
    return None
  cx, cy = p[:, 0].mean(), p[:, 1].mean()
  r = float(np.hypot(cx, cy))
  across = np.array([-cy, cx]) / max(r, 1e-9)           # unit vector across the line of sight
  t = p[:, :2] @ across
  rings, dz = ring_rows(p[:, :3])
  rem = p[:, 3]
  return {"range": r, "azimuth": float(np.degrees(np.arctan2(cy, cx))), "points": int(len(p)),
          "height": float(np.ptp(p[:, 2])), "width": float(np.ptp(t)),
          "remission": float(rem.mean()), "zero_rem": float((rem <= 0.0).mean()),
          "rings": rings, "ring_dz": dz}


def in_fov(stats: dict | None, fov_deg: float = FOV_DEG) -> bool:
  """Whether an instance's statistics exist and its centroid is within fov_deg of straight
  ahead (fov_deg <= 0: everywhere)."""
  return stats is not None and (fov_deg <= 0 or abs(stats["azimuth"]) <= fov_deg)


def real_instances(root: str, fov_deg: float = FOV_DEG) -> list[dict]:
  """Statistics of the bank's pedestrians and cyclists ({'cls', 'source', ...stats})."""
  path = os.path.join(root, "index.csv")
  if not os.path.exists(path):
    raise kitti_io.DataError(f"{root}: no index.csv (expected the kitti-instances bank)")
  out = []
  with open(path, newline="") as f:
    for row in csv.DictReader(f):
      cls = REAL_NAMES.get(row["class"])
      if cls is None:
        continue
      pts = np.fromfile(os.path.join(root, row["file"]), np.float32).reshape(-1, 4)
      bottom = float(row["box_z"]) - float(row["box_h"]) / 2
      # The bank's crop keeps z >= bottom + 0.1 already (1 mm of slack for float rounding).
      s = instance_stats(pts, bottom - 1e-3)
      if in_fov(s, fov_deg):
        out.append({"cls": cls, "source": row["file"], "scan_type": row["scan_type"], **s})
  return out


def scan_instances(points_Nx4: np.ndarray, labels_N: np.ndarray, tag: str = "",
                   fov_deg: float = FOV_DEG) -> list[dict]:
  """Statistics of the person and cyclist instances of one labelled scan."""
  sem = (labels_N & 0xFFFF).astype(np.int64)
  inst = (labels_N >> 16).astype(np.int64)
  ground = np.isin(sem, GROUND_IDS)
  tree = cKDTree(points_Nx4[ground, :2]) if ground.any() else None
  gz = points_Nx4[ground, 2]
  out = []
  for cls, ids in SIM_IDS.items():
    mine = np.isin(sem, ids) & (inst > 0)
    for i in np.unique(inst[mine]):
      p = points_Nx4[mine & (inst == i)]
      near = tree.query_ball_point(p[:, :2].mean(0), GROUND_RADIUS) if tree is not None else []
      g = float(np.median(gz[near])) if len(near) else float(p[:, 2].min()) - GROUND_CUT
      s = instance_stats(p, g)
      if in_fov(s, fov_deg):
        out.append({"cls": cls, "source": f"{tag}#{int(i)}", **s})
  return out


def sim_instances(roots: list[str], every: int = 5, fov_deg: float = FOV_DEG) -> list[dict]:
  """Statistics of the simulated person and cyclist instances of every `every`-th labelled scan
  of each sequence under the roots."""
  out = []
  for root in roots:
    seq_root = os.path.join(root, "sequences")
    if not os.path.isdir(seq_root):
      raise kitti_io.DataError(f"{root}: no 'sequences' folder (expected SemanticKITTI layout)")
    for seq in sorted(os.listdir(seq_root)):
      sd = os.path.join(seq_root, seq)
      if not os.path.isdir(os.path.join(sd, "velodyne")):
        continue
      for t in kitti_io.list_scans(sd)[::every]:
        if not os.path.exists(kitti_io.label_path(sd, t)):
          continue
        pts = kitti_io.read_scan(kitti_io.scan_path(sd, t))
        lab = kitti_io.read_labels(kitti_io.label_path(sd, t), pts.shape[0])
        out += scan_instances(pts, lab, f"{seq}/{t:06d}", fov_deg)
  if not out:
    raise kitti_io.DataError(f"{roots}: no labelled person or cyclist instance found")
  return out


def fit_range(rows: list[dict], max_range: float = FIT_MAX_RANGE) -> dict:
  """Least-squares fit log n = log n10 + slope log(r / 10 m) over instances within max_range:
  {'slope', 'n10', 'n': instances used} (nan with fewer than 3)."""
  r = np.array([x["range"] for x in rows if x["range"] <= max_range])
  n = np.array([x["points"] for x in rows if x["range"] <= max_range])
  if len(r) < 3:
    return {"slope": float("nan"), "n10": float("nan"), "n": int(len(r))}
  slope, icpt = np.polyfit(np.log(r / 10.0), np.log(n), 1)
  return {"slope": float(slope), "n10": float(np.exp(icpt)), "n": int(len(r))}


def bin_medians(rows: list[dict], bins=RANGE_BINS) -> list[dict]:
  """Per range bin: {'lo', 'hi', 'n': instances, and the median of each of STATS}."""
  out = []
  for lo, hi in zip(bins[:-1], bins[1:]):
    sel = [x for x in rows if lo <= x["range"] < hi]
    med = {k: float(np.nanmedian([x[k] for x in sel])) if sel else float("nan") for k in STATS}
    out.append({"lo": lo, "hi": hi, "n": len(sel), **med})
  return out


def matched(real: list[dict], sim: list[dict], rel: float = MATCH_REL,
            min_sim: int = MATCH_MIN) -> dict:
  """Each real instance against the median of the simulated ones within rel of its range (at
  least min_sim of them): {'n': real instances matched, 'points': median real / sim ratio,
  other STATS: median real - sim difference} (nan where none matched)."""
  rs = np.array([x["range"] for x in sim])
  pairs = []
  for x in real:
    near = [sim[i] for i in np.where(np.abs(rs - x["range"]) <= rel * x["range"])[0]]
    if len(near) >= min_sim:
      pairs.append((x, {k: float(np.nanmedian([y[k] for y in near])) for k in STATS}))
  out = {"n": len(pairs)}
  for k in STATS:
    v = [a[k] / b[k] if k == "points" else a[k] - b[k] for a, b in pairs]
    out[k] = float(np.nanmedian(v)) if pairs and np.isfinite(v).any() else float("nan")
  return out


def compare(real: list[dict], sim: list[dict]) -> dict:
  """{cls: {'real': bins, 'sim': bins, 'fit': {'real', 'sim'}, 'matched'}} per class."""
  out = {}
  for cls in SIM_IDS:
    a = [x for x in real if x["cls"] == cls]
    b = [x for x in sim if x["cls"] == cls]
    out[cls] = {"real": bin_medians(a), "sim": bin_medians(b),
                "fit": {"real": fit_range(a), "sim": fit_range(b)}, "matched": matched(a, b)}
  return out


def _fmt(v: float, k: str) -> str:
  if not np.isfinite(v):
    return "-"
  return f"{v:.0f}" if k in ("points", "rings") else f"{v:.2f}"


def markdown(cmp: dict) -> str:
  """The comparison as markdown: per class a table of bin medians (real / sim) and the fits."""
  lines = []
  for cls, c in cmp.items():
    head = " | ".join(LABELS[k] for k in STATS)
    lines += [f"**{cls}** (medians per range bin, real / sim)", "",
              f"| range m | instances | {head} |", "|---" * (len(STATS) + 2) + "|"]
    for br, bs in zip(c["real"], c["sim"]):
      cells = " | ".join(f"{_fmt(br[k], k)} / {_fmt(bs[k], k)}" for k in STATS)
      lines.append(f"| {br['lo']:.0f}-{br['hi']:.0f} | {br['n']} / {bs['n']} | {cells} |")
    fr, fs = c["fit"]["real"], c["fit"]["sim"]
    m = c["matched"]
    diffs = ", ".join(f"{LABELS[k]} {m[k]:+.2f}" for k in STATS if k != "points")
    lines += ["", f"points vs range (r <= {FIT_MAX_RANGE:.0f} m): real slope {fr['slope']:.2f}, "
              f"{fr['n10']:.0f} points at 10 m ({fr['n']} instances); sim slope "
              f"{fs['slope']:.2f}, {fs['n10']:.0f} points at 10 m ({fs['n']} instances)", "",
              f"at each real instance's range (sim within +-{100 * MATCH_REL:.0f} %, {m['n']} real "
              f"matched), median real / sim points {m['points']:.2f}; real - sim: {diffs}", ""]
  return "\n".join(lines)


def plot(real: list[dict], sim: list[dict], cmp: dict, path: str,
         baseline: list[dict] | None = None) -> None:
  """One PNG: per class (rows) points, height, width, remission, zero remissions and rings
  against range; `baseline` (another simulated set, e.g. before a change): its medians in grey."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  from matplotlib.ticker import NullFormatter, ScalarFormatter
  keys = ("points", "height", "width", "remission", "zero_rem", "rings")
  fig, axs = plt.subplots(len(SIM_IDS), len(keys), figsize=(3.6 * len(keys), 7), squeeze=False)
  for i, cls in enumerate(SIM_IDS):
    a = [x for x in real if x["cls"] == cls]
    b = [x for x in sim if x["cls"] == cls]
    for j, k in enumerate(keys):
      ax = axs[i, j]
      ax.scatter([x["range"] for x in b], [x[k] for x in b], s=4, alpha=0.25, color="tab:orange",
                 label=f"sim ({len(b)})")
      ax.scatter([x["range"] for x in a], [x[k] for x in a], s=22, color="tab:blue",
                 edgecolor="k", lw=0.4, label=f"real ({len(a)})")
      mids = [(bb["lo"] + bb["hi"]) / 2 for bb in cmp[cls]["sim"]]
      ax.plot(mids, [bb[k] for bb in cmp[cls]["sim"]], "-o", color="tab:red", ms=3,
              label="sim median")
      if baseline is not None:
        base = bin_medians([x for x in baseline if x["cls"] == cls])
        ax.plot(mids, [bb[k] for bb in base], "--s", color="0.45", ms=3,
                label="baseline sim median")
      ax.plot(mids, [bb[k] for bb in cmp[cls]["real"]], ":", color="tab:blue", lw=1,
              label="real median")
      if k == "points":
        rr = np.linspace(4.0, 60.0, 50)
        for side, col in (("real", "tab:blue"), ("sim", "tab:red")):
          f = cmp[cls]["fit"][side]
          if np.isfinite(f["slope"]):
            ax.plot(rr, f["n10"] * (rr / 10.0) ** f["slope"], "--", color=col, lw=1,
                    label=f"{side} fit, slope {f['slope']:.2f}")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xticks([5, 10, 20, 40])
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
      ax.set_title(f"{cls}: {LABELS[k]}", fontsize=10)
      ax.set_xlabel("range m")
      if j == 0:
        ax.legend(fontsize=7)
  fig.suptitle("simulated vs real KITTI HDL-64E persons and cyclists at equal range (front "
               "camera field of view)", fontsize=12)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  fig.savefig(path, dpi=80)
  plt.close(fig)


def main(argv: list[str] | None = None) -> int:
  """CLI: prints the comparison table; --plot writes the figure, --json the numbers."""
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.synthetic.realism.instances",
                               description=__doc__.split("\n")[0])
  ap.add_argument("--sim", action="append", required=True,
                  help="simulated SemanticKITTI root, e.g. a written kitti preset (repeatable)")
  ap.add_argument("--real", default=None, help="the kitti-instances bank "
                  "(default: $STREAMMOS_SHARED/data/kitti-instances)")
  ap.add_argument("--every", type=int, default=5, help="use every N-th simulated scan")
  ap.add_argument("--fov", type=float, default=FOV_DEG,
                  help="keep instances within this azimuth of straight ahead, deg (0: all)")
  ap.add_argument("--plot", default=None, help="write the figure (PNG) here")
  ap.add_argument("--baseline", action="append", default=None,
                  help="another simulated root (e.g. before a change) whose medians the figure "
                       "shows in grey (repeatable)")
  ap.add_argument("--json", default=None, help="write per-instance statistics and bins here")
  args = ap.parse_args(argv)
  real_root = args.real
  if real_root is None:
    shared = os.environ.get("STREAMMOS_SHARED")
    if not shared:
      print("error: give --real or set STREAMMOS_SHARED", file=sys.stderr)
      return 2
    real_root = os.path.join(shared, "data", "kitti-instances")
  try:
    real = real_instances(real_root, args.fov)
    sim = sim_instances(args.sim, max(args.every, 1), args.fov)
  except (kitti_io.DataError, OSError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  cmp = compare(real, sim)
  print(markdown(cmp))
  if args.plot:
    try:
      base = sim_instances(args.baseline, max(args.every, 1), args.fov) if args.baseline else None
    except (kitti_io.DataError, OSError) as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
    plot(real, sim, cmp, args.plot, base)
    print(f"wrote {args.plot}")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"real_root": real_root, "sim_roots": args.sim, "bins": cmp, "real": real,
                 "sim": sim}, f, indent=1)
    print(f"wrote {args.json}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
