"""Writes a SemanticKITTI sequence as a ROS bag: /points (PointCloud2) and /odom (nav_msgs/Odometry).

    python examples/kitti_to_bag.py ../shared/data/semantickitti-sample/sequences/00 /tmp/sample00.bag
    python examples/kitti_to_bag.py SEQ /tmp/sample00_ros2          # a ROS 2 bag folder (sqlite3)
    python examples/kitti_to_bag.py SEQ /tmp/sample00_mcap --mcap   # a ROS 2 bag folder (MCAP)

For trying the pipeline's bag input on data with known labels. Each scan becomes one cloud of its
.bin points (float32 x, y, z, intensity: 16-byte points, frame "velodyne"), stamped from
times.txt (0.1 s apart without one) after --start-sec; the LiDAR poses (poses.txt with calib.txt's
Tr) become Odometry messages of child frame "velodyne" in frame "odom".
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.pipeline import bag, bag_poses, pointcloud2


def odometry(ts, pose_4x4: np.ndarray, sec: int, nanosec: int):
  """nav_msgs/Odometry of `ts` holding a pose (zero twist, zero covariances)."""
  T = ts.types
  header_t = T["std_msgs/msg/Header"]
  extra = {"seq": 0} if "seq" in header_t.__dataclass_fields__ else {}
  header = header_t(stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec), frame_id="odom", **extra)
  x, y, z, w = bag_poses.matrix_to_quat(pose_4x4[:3, :3])
  pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*pose_4x4[:3, 3]),
                                     orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
  zero = T["geometry_msgs/msg/Vector3"](0.0, 0.0, 0.0)
  cov = np.zeros(36)
  return T["nav_msgs/msg/Odometry"](
      header=header, child_frame_id="velodyne",
      pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
      twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=T["geometry_msgs/msg/Twist"](zero, zero),
                                                       covariance=cov))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("sequence", help="a SemanticKITTI sequence folder (velodyne/, poses.txt, calib.txt)")
  p.add_argument("out", help="OUT.bag (ROS 1) or a new folder (ROS 2)")
  p.add_argument("--mcap", action="store_true", help="ROS 2 storage MCAP instead of sqlite3")
  p.add_argument("--start-sec", type=int, default=1_600_000_000, help="stamp of the first scan (s)")
  args = p.parse_args(argv)
  try:
    indices = kitti_io.list_scans(args.sequence)
    poses = kitti_io.read_poses(args.sequence)
    times_path = os.path.join(args.sequence, "times.txt")
    times = np.loadtxt(times_path, ndmin=1) if os.path.isfile(times_path) else 0.1 * np.arange(len(poses))
    with bag.BagWriter(args.out, "mcap" if args.mcap else "sqlite3") as writer:
      ts = writer.typestore
      fields = [pointcloud2.field(ts, c, 4 * j, "f4") for j, c in enumerate(("x", "y", "z", "intensity"))]
      for k in indices:
        t_ns = args.start_sec * 1_000_000_000 + int(round(float(times[k]) * 1e9))
        sec, nanosec = divmod(t_ns, 1_000_000_000)
        scan = kitti_io.read_scan(kitti_io.scan_path(args.sequence, k))
        cloud = pointcloud2.make_cloud(ts, sec, nanosec, "velodyne", 1, scan.shape[0], fields, False, 16,
                                       scan.view(np.uint8), True)
        writer.write("/points", t_ns, cloud)
        writer.write("/odom", t_ns, odometry(ts, poses[k], sec, nanosec))
  except kitti_io.DataError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(f"{len(indices)} scans of {args.sequence} written to {args.out} (topics /points, /odom)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
