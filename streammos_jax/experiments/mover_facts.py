"""What the network is asked to see: every moving object of a labelled folder, against a config's grid.

    python -m streammos_jax.experiments.mover_facts --data-root $STREAMMOS_SHARED/data/semantickitti-mini \\
        --sequences 04,05,07 [--config kitti_real] [--json facts.json]

For each moving instance (SemanticKITTI ids 252-259, one instance id across the scans of a
sequence): points per scan, range from the sensor, speed over the ground (its centroid's
displacement between scans in the world frame of poses.txt, over times.txt), and what the config
makes of it: how far it moves inside the network's window (`data.num_past_frames` scan intervals)
in BEV cells of `grid`, and how many of its points survive training's resample to
`data.points_per_frame`. Labels and poses only, no model; a folder without labels or poses is
refused in one line. Reading facts off the measuring set (mini) is allowed: nothing here trains,
tunes or chooses.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

KINDS = {252: "car", 253: "cyclist", 254: "person", 255: "motorcyclist", 256: "on-rails",
         257: "bus", 258: "truck", 259: "other-vehicle"}


def sequence_movers(seq_dir: str) -> list[dict]:
  """Per moving instance of one sequence: kind, and per scan its points, range and world centroid."""
  from streammos_jax.data import kitti_io, label_maps
  poses = kitti_io.read_poses(seq_dir)
  times = kitti_io.read_times(os.path.join(seq_dir, "times.txt"))
  tracks: dict[tuple[int, int], dict] = {}
  for idx in kitti_io.list_scans(seq_dir):
    pts = kitti_io.read_scan(kitti_io.scan_path(seq_dir, idx))
    lab = kitti_io.read_labels(kitti_io.label_path(seq_dir, idx), len(pts))
    if idx >= len(poses) or idx >= len(times):
      raise ValueError(f"{seq_dir}: scan {idx} has no pose or time (poses.txt / times.txt too short)")
    sem, ins = label_maps.semantic(lab), label_maps.instance(lab)
    for cls in KINDS:
      for k in np.unique(ins[sem == cls]):
        xyz = pts[(sem == cls) & (ins == k), :3].astype(np.float64)
        world = xyz @ poses[idx, :3, :3].T + poses[idx, :3, 3]
        t = tracks.setdefault((cls, int(k)), {"kind": KINDS[cls], "scan": [], "points": [], "range": [],
                                              "time": [], "centroid": [], "scan_points": []})
        t["scan"].append(idx)
        t["points"].append(len(xyz))
        t["range"].append(float(np.median(np.hypot(xyz[:, 0], xyz[:, 1]))))
        t["time"].append(float(times[idx]))
        t["centroid"].append(world.mean(0)[:2])
        t["scan_points"].append(len(pts))
  return list(tracks.values())


def instance_facts(track: dict, cell_m: float, window_scans: int, points_per_frame: int) -> dict:
  """The medians of one instance, and its motion in the window measured in BEV cells."""
  c, t, s = np.asarray(track["centroid"]), np.asarray(track["time"]), np.asarray(track["scan"])
  consecutive = np.diff(s) == 1
  speeds = np.linalg.norm(np.diff(c, axis=0), axis=1)[consecutive] / np.diff(t)[consecutive]
  speed = float(np.median(speeds)) if speeds.size else float("nan")
  dt = float(np.median(np.diff(t))) if t.size > 1 else float("nan")
  points = np.asarray(track["points"], np.float64)
  kept = points * np.minimum(1.0, points_per_frame / np.asarray(track["scan_points"], np.float64))
  return {"kind": track["kind"], "scans": int(len(s)), "points": float(np.median(points)),
          "points_after_resample": float(np.median(kept)), "range_m": float(np.median(track["range"])),
          "speed_mps": speed, "window_shift_m": speed * dt * window_scans,
          "window_shift_cells": speed * dt * window_scans / cell_m}


def folder_facts(root: str, sequences: list[str], config) -> dict:
  """mover facts of every sequence, and the grid they are measured against."""
  from streammos_jax.data import kitti_io
  from streammos_jax.data.window import frame_step
  crop = np.asarray(config.grid.crop_max, np.float64) - np.asarray(config.grid.crop_min, np.float64)
  cell = float(crop[0] / config.grid.bev_size)
  window = int(config.data.num_past_frames) * frame_step(config)
  out = {"root": root, "bev_cell_m": cell, "window_scans": window,
         "points_per_frame": int(config.data.points_per_frame), "sequences": {}}
  for seq in sequences:
    seq_dir = kitti_io.sequence_dir(root, seq)
    out["sequences"][seq] = [instance_facts(tr, cell, window, int(config.data.points_per_frame))
                             for tr in sequence_movers(seq_dir)]
  return out


def markdown(facts: dict, min_points: int = 10) -> str:
  lines = [f"{facts['root']}: BEV cell {facts['bev_cell_m']:.2f} m, window {facts['window_scans']} scan "
           f"intervals, training resample {facts['points_per_frame']} points a frame; instances of at "
           f"least {min_points} points (median)", "",
           "| seq | kind | scans | points | after resample | range m | speed m/s | shift in window: m (cells) |",
           "|---|---|---|---|---|---|---|---|"]
  for seq, rows in facts["sequences"].items():
    for r in sorted(rows, key=lambda r: (r["kind"], r["range_m"])):
      if r["points"] < min_points:
        continue
      lines.append(f"| {seq} | {r['kind']} | {r['scans']} | {r['points']:.0f} | {r['points_after_resample']:.0f} | "
                   f"{r['range_m']:.1f} | {r['speed_mps']:.2f} | {r['window_shift_m']:.2f} "
                   f"({r['window_shift_cells']:.2f}) |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.mover_facts",
                              description=__doc__.splitlines()[0])
  p.add_argument("--data-root", required=True)
  p.add_argument("--sequences", required=True, help="comma-separated, e.g. 04,05,07")
  p.add_argument("--config", default="kitti_real", help="whose grid, window and resample to measure against")
  p.add_argument("--min-points", type=int, default=10)
  p.add_argument("--json", default="")
  args = p.parse_args(argv)
  from streammos_jax.config.files import load_config
  from streammos_jax.errors import USER_ERRORS
  try:
    facts = folder_facts(args.data_root, [s for s in args.sequences.split(",") if s], load_config(args.config))
  except (*USER_ERRORS, ValueError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(markdown(facts, args.min_points))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(facts, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
