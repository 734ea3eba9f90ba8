"""Online use: scans one by one as a driver delivers them; labels and latency per scan."""
import sys
import time

import numpy as np

from streammos_jax import Segmenter
from streammos_jax.data import kitti_io

checkpoint, seq_dir = sys.argv[1], sys.argv[2]   # e.g. ckpt/ ../shared/data/semantickitti-sample/sequences/00
seg = Segmenter.from_checkpoint(checkpoint)
poses = kitti_io.read_poses(seq_dir)             # LiDAR poses in a fixed world frame
for i in kitti_io.list_scans(seq_dir):
  points = np.fromfile(kitti_io.scan_path(seq_dir, i), np.float32).reshape(-1, 4)   # x, y, z, remission
  t0 = time.perf_counter()
  out = seg(points, poses[i])
  total_ms = (time.perf_counter() - t0) * 1e3
  t, final = seg.last.timings, out["VI" if "VI" in out else "V"]
  print(f"scan {i:06d}: {len(points):6d} points, {int((final == 2).sum()):5d} moving; network "
        f"{t['network_ms']:6.1f} ms, voting {t['voting_ms']:5.1f} ms, total {total_ms:6.1f} ms")
