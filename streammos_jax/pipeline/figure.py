"""A picture of a pipeline run: the static map, the moving points over time, the trajectory.

    python -m streammos_jax.pipeline.figure SCANS OUT --png map.png [--reference-poses DIR]

Reads the scans, OUT/predictions/*.label and the poses the run used (OUT/poses.txt when it
estimated them, else SCANS/poses.txt); draws, seen from above in the first scan's frame, every
static point (grey, thinned to one per 0.25 m cell), every moving point coloured by time, and the
trajectory (with DIR/poses.txt + calib.txt dashed, e.g. the simulator's true poses).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.pipeline import formats, odometry, source


def _poses(scans_dir: str, out_dir: str) -> tuple[np.ndarray, str]:
  """(LiDAR poses the run used, a legend label)."""
  summary = json.load(open(os.path.join(out_dir, "summary.json")))
  if summary["poses"]["source"] == "kiss-icp":
    return kitti_io.read_poses(out_dir), "KISS-ICP poses"
  return source.open_folder(scans_dir).given_poses(), "poses.txt"


def _thin(xy_Nx2: np.ndarray, cell: float) -> np.ndarray:
  _, keep = np.unique(np.floor(xy_Nx2 / cell).astype(np.int64), axis=0, return_index=True)
  return xy_Nx2[keep]


def render_map(scans_dir: str, out_dir: str, png: str, reference_dir: str | None = None,
               cell: float = 0.25, title: str | None = None) -> None:
  """Writes the picture described in the module docstring to `png`."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  folder = source.open_folder(scans_dir)
  poses, pose_label = _poses(scans_dir, out_dir)
  poses = odometry.relative_to_first(poses)
  static, moving, times = [], [], []
  for k, (path, stem) in enumerate(zip(folder.files, folder.stems)):
    pts, _ = formats.read_points(path)
    pred = np.fromfile(os.path.join(out_dir, "predictions", stem + ".label"), np.uint32)
    xyz = pts[:, :3] @ poses[k, :3, :3].T + poses[k, :3, 3]
    ok = np.isfinite(xyz).all(axis=1)
    static.append(_thin(xyz[ok & (pred == 9), :2], cell))
    mv = xyz[ok & (pred == 251), :2]
    moving.append(mv)
    times.append(np.full(len(mv), k))
  static_xy = _thin(np.concatenate(static), cell)
  moving_xy, t = np.concatenate(moving), np.concatenate(times)
  span = np.ptp(static_xy, axis=0) if len(static_xy) else np.ones(2)
  width = 9.0
  fig, ax = plt.subplots(figsize=(width, float(np.clip(width * span[1] / span[0] + 1.4, 3.5, 9.0))), dpi=100)
  ax.scatter(static_xy[:, 0], static_xy[:, 1], s=0.15, c="#a0a0a0", linewidths=0, rasterized=True)
  sc = ax.scatter(moving_xy[:, 0], moving_xy[:, 1], s=0.6, c=t, cmap="autumn", linewidths=0, rasterized=True)
  if reference_dir:
    ref = odometry.relative_to_first(kitti_io.read_poses(reference_dir))[:len(poses)]
    ax.plot(ref[:, 0, 3], ref[:, 1, 3], color="black", ls="--", lw=1.2, zorder=4, label="reference poses")
  ax.plot(poses[:, 0, 3], poses[:, 1, 3], color="#1f5fd0", lw=2.0, zorder=3, label=pose_label)
  fig.colorbar(sc, ax=ax, fraction=0.03, pad=0.01, label="frame of moving points")
  ax.set_aspect("equal")
  ax.set_xlabel("x (m)")
  ax.set_ylabel("y (m)")
  ax.legend(loc="lower right", fontsize=8)
  ax.set_title(title or f"{len(poses)} scans: static map (grey), moving points by frame, trajectory",
               fontsize=10)
  fig.tight_layout()
  os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
  fig.savefig(png)
  plt.close(fig)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.pipeline.figure",
                              description=__doc__.splitlines()[0])
  p.add_argument("scans", metavar="SCANS", help="the pipeline's input folder")
  p.add_argument("out", metavar="OUT", help="the pipeline's output folder")
  p.add_argument("--png", required=True, help="picture to write")
  p.add_argument("--reference-poses", default=None, metavar="DIR",
                 help="folder with poses.txt + calib.txt to draw dashed")
  p.add_argument("--title", default=None)
  args = p.parse_args(argv)
  try:
    render_map(args.scans, args.out, args.png, args.reference_poses, title=args.title)
  except (kitti_io.DataError, FileNotFoundError, KeyError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
