"""What a simulated world provides the sensors and the writer (`SceneModel`), and the one
sequence writer `write_frames` for every preset.

Two worlds implement it: `world.World` (small, hdl64, livox presets: the procedural street) and
`kitti.world.KittiWorld` (kitti preset: residential, city and highway scenes). Per frame a world
gives its primitive tables in cast order (static, then agents placed at frame t with moving ids
where they move) and the ground the caster intersects; its ground labels are read by the
sensor's return model (`World.ground_class`: id and remission; `KittiWorld.ground_material`: id,
albedo and roughness).
"""
from __future__ import annotations

import os
from typing import Iterator, Protocol

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.synthetic import classes

DT = 0.1                      # s between frames (10 Hz), both worlds


class SceneModel(Protocol):
  """One sequence's world as the sensors and the writer use it."""
  ego_speed: np.ndarray       # [T] m/s

  def ego_poses(self) -> np.ndarray:
    """[T, 4, 4] LiDAR-to-world poses at the frames' (mid-sweep) times."""

  def tables(self, t: int) -> list:
    """Primitive tables (`primitives.Prims` or `Parts`) of frame t in cast order."""

  @property
  def cast_ground(self):
    """The height field `raycast.cast` intersects (height, height_grad)."""

  def summary_fields(self) -> tuple[dict, dict]:
    """The world's own fields of its synthetic.json entry: before the point counts and after
    the ego speeds (in the file's order)."""


def write_frames(out: str, seq: str, rel: np.ndarray,
                 sweeps: Iterator[tuple[int, np.ndarray, np.ndarray]], world: SceneModel,
                 calib: tuple[np.ndarray, dict]) -> dict:
  """Writes one simulated sequence in SemanticKITTI layout: scans and labels as `sweeps` yields
  them, poses.txt (LiDAR poses `rel` in the camera frame of calib's Tr), calib.txt and
  times.txt; returns the sequence's synthetic.json statistics."""
  seq_dir = os.path.join(out, "sequences", seq)
  head, tail = world.summary_fields()
  stats = {"points": 0, "moving": 0, "vehicle_static": 0, "background": 0, **head}
  frames = 0
  for t, pts, lab in sweeps:
    kitti_io.write_scan(kitti_io.scan_path(seq_dir, t), pts)
    kitti_io.write_labels(kitti_io.label_path(seq_dir, t), lab)
    for k, n in classes.frame_stats(lab & 0xFFFF).items():
      stats[k] += n
    frames += 1
  tr, p = calib
  kitti_io.write_poses(os.path.join(seq_dir, "poses.txt"), kitti_io.lidar_to_camera_poses(rel, tr))
  kitti_io.write_calib(os.path.join(seq_dir, "calib.txt"), tr, p)
  kitti_io.write_times(os.path.join(seq_dir, "times.txt"), np.arange(frames) * DT)
  stats["frames"] = frames
  stats["ego_speed_max"] = float(world.ego_speed.max())
  stats["ego_speed_min"] = float(world.ego_speed.min())
  stats.update(tail)
  return stats
