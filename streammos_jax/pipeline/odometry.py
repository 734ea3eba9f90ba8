"""LiDAR odometry with KISS-ICP for scans that come without poses; KITTI pose files; ATE.

KISS-ICP (Vizzo et al., RA-L 2023, the `kiss-icp` package) registers each scan, in the LiDAR
frame, to a local voxel map; its poses are LiDAR-frame 4x4 poses relative to the first scan.
Deskewing is off: the per-point timestamps it needs are not in .bin files, and on the KITTI
sample (whose scans are already motion-compensated) azimuth-derived timestamps made the
trajectory worse (ATE 0.46 m against 0.06 m without).

`thin_ground` (off by default, KISS-ICP as published) keeps only every 30th point near the ground
before registration. On the simulator's perfectly flat ground, whose ring pattern moves with the
sensor, plain KISS-ICP stalls (ATE 41 m over the 72 m of sequence 04); thinned, 1.0 m.
"""
from __future__ import annotations

import os
from typing import Callable, Iterable

import numpy as np

from streammos_jax.data import kitti_io


GROUND_MARGIN_M = 0.5   # points up to this far above the ground height count as ground
GROUND_KEEP_EVERY = 30


def thin_ground(xyz_Nx3: np.ndarray) -> np.ndarray:
  """The points without all but every GROUND_KEEP_EVERY-th ground point; the ground height is the
  10th percentile of z over the points 3-15 m away horizontally (a level sensor assumed)."""
  r = np.hypot(xyz_Nx3[:, 0], xyz_Nx3[:, 1])
  near = (r > 3.0) & (r < 15.0)
  if not near.any():
    return xyz_Nx3
  ground = xyz_Nx3[:, 2] <= np.percentile(xyz_Nx3[near, 2], 10) + GROUND_MARGIN_M
  keep = ~ground
  keep[np.nonzero(ground)[0][::GROUND_KEEP_EVERY]] = True
  return xyz_Nx3[keep]


def kiss_icp_poses(scans: Iterable[np.ndarray], max_range: float = 100.0, min_range: float = 0.0,
                   voxel_size: float | None = None, threads: int = 0, thin_ground_points: bool = False,
                   on_frame: Callable[[int], None] | None = None) -> np.ndarray:
  """LiDAR-frame poses float64 [S, 4, 4] of `scans` (each [N, >=3], time order); pose 0 = I.

  voxel_size defaults to KISS-ICP's own choice (max_range / 100); threads 0 = all cores.
  """
  from kiss_icp.config import load_config
  from kiss_icp.kiss_icp import KissICP
  cfg = load_config(None)
  cfg.data.deskew = False
  cfg.data.max_range = float(max_range)
  cfg.data.min_range = float(min_range)
  cfg.mapping.voxel_size = float(voxel_size or max_range / 100.0)
  cfg.registration.max_num_threads = int(threads)
  odometry = KissICP(cfg)
  poses = []
  no_stamps = np.zeros(0, np.float64)
  for k, pts in enumerate(scans):
    xyz = np.asarray(pts, np.float64)[:, :3]
    xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
    if thin_ground_points:
      xyz = thin_ground(xyz)
    odometry.register_frame(np.ascontiguousarray(xyz), no_stamps)
    poses.append(np.array(odometry.last_pose, np.float64))
    if on_frame is not None:
      on_frame(k)
  return np.stack(poses) if poses else np.zeros((0, 4, 4))


def relative_to_first(poses_Sx4x4: np.ndarray) -> np.ndarray:
  """inv(P_0) @ P_s: the trajectory as seen from the first scan."""
  return np.einsum("ij,sjk->sik", np.linalg.inv(poses_Sx4x4[0]), poses_Sx4x4)


def ate_rmse(est_Sx4x4: np.ndarray, ref_Sx4x4: np.ndarray) -> float:
  """Absolute trajectory error (m): RMS of position differences after aligning the first poses."""
  est, ref = relative_to_first(est_Sx4x4), relative_to_first(ref_Sx4x4)
  d = est[:, :3, 3] - ref[:, :3, 3]
  return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


def write_kitti_poses(out_dir: str, poses_lidar_Sx4x4: np.ndarray, tr_4x4: np.ndarray) -> str:
  """Writes OUT/poses.txt (camera frame, KITTI) and OUT/calib.txt (the same Tr) so that
  `kitti_io.read_poses(out_dir)` gives back the LiDAR poses; returns the poses path."""
  kitti_io.write_calib(os.path.join(out_dir, "calib.txt"), tr_4x4)
  path = os.path.join(out_dir, "poses.txt")
  kitti_io.write_poses(path, kitti_io.lidar_to_camera_poses(poses_lidar_Sx4x4, tr_4x4))
  return path
