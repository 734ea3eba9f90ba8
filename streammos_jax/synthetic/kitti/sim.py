"""Writes one `kitti` preset sequence (HDL-64E model on a KITTI-like scene).

Scene kinds and ego behaviour per sequence id are fixed (`SCENE_OF`, `EGO_OF`) so that the
splits mix residential, city and highway drives, cruising, stop-and-go and a standing ego;
other ids draw both from the seed. Per sequence the simulator also
draws the ray-drop rate (point density), the LiDAR mount (height, tilt) and a small pose
jitter (per frame, N(0, 1.5 cm) in x, y, N(0, 0.5 cm) in z, N(0, 0.02 deg) in yaw) that is
added to the written poses only, like the error of SuMa poses.
"""
from __future__ import annotations

from typing import Iterator

import numpy as np

from streammos_jax.synthetic import hdl64e, scene
from streammos_jax.synthetic import sensor as sensor_lib
from streammos_jax.synthetic.kitti import world as kitti_world

SENSOR = sensor_lib.SENSORS["kitti"]
SCENE_OF = {"11": "residential", "12": "city", "13": "highway", "14": "residential",
            "15": "city", "16": "residential", "17": "city", "18": "highway",
            "19": "residential", "20": "city", "21": "residential"}
EGO_OF = {"11": "cruise", "12": "stop_and_go", "13": "cruise", "14": "stop_and_go",
          "15": "cruise", "16": "standing", "17": "stop_and_go", "18": "cruise",
          "19": "cruise", "20": "stop_and_go", "21": "cruise"}


def jitter(rng: np.random.Generator, n: int) -> np.ndarray:
  """[n, 4, 4] small independent pose errors (frame 0 exact)."""
  e = rng.normal(0.0, 1.0, (n, 4)) * np.array([0.015, 0.015, 0.005, np.deg2rad(0.02)])
  e[0] = 0.0
  out = np.tile(np.eye(4), (n, 1, 1))
  c, s = np.cos(e[:, 3]), np.sin(e[:, 3])
  out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
  out[:, :3, 3] = e[:, :3]
  return out


def sequence_frames(seq: str, frames: int, seed: int, pose_noise: float = 0.0,
                    density: float = 1.0, columns: int | None = None, drift=None
                    ) -> tuple[np.ndarray, Iterator[tuple[int, np.ndarray, np.ndarray]], object]:
  """Simulates one sequence for both the writer and `source.simulated_frames`: returns (LiDAR
  poses [frames, 4, 4] relative to frame 0 as written, jitter and drift included; a lazy iterator
  of (t, points [N, 4] float32, labels [N] uint32); the world). Arguments as in write_sequence."""
  sp = SENSOR if columns is None else sensor_lib.kitti_sensor(columns)
  seq_i = int(seq)
  rng = np.random.default_rng([seed, seq_i, 0, 64])
  w = kitti_world.build_kitti_world(rng, frames, density=density, scene_kind=SCENE_OF.get(seq),
                                    ego_mode=EGO_OF.get(seq))
  base_drop = float(rng.uniform(0.003, 0.02))
  poses_w = w.ego_poses()
  rel = np.linalg.inv(poses_w[0]) @ poses_w
  rel = rel @ jitter(np.random.default_rng([seed, seq_i, 3]), frames)
  if pose_noise > 0 and drift is not None:
    rel = drift(np.random.default_rng([seed, seq_i, 2]), frames, pose_noise) @ rel

  def sweeps() -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    for t in range(frames):
      frng = np.random.default_rng([seed, seq_i, 1, t, 64])
      pts, lab = hdl64e.simulate_frame(w, poses_w, t, sp, frng, base_drop)
      yield t, pts, lab

  return rel, sweeps(), w


def write_sequence(out: str, seq: str, frames: int, seed: int, pose_noise: float = 0.0,
                   density: float = 1.0, columns: int | None = None, drift=None,
                   calib=None) -> dict:
  """Builds a world for (seed, seq), simulates `frames` sweeps and writes the sequence.
  `columns` reduces the azimuth resolution (tests); `drift(rng, n, sigma)` and `calib()` come
  from `simulate` (pose drift and the KITTI-like Tr)."""
  rel, sweeps, w = sequence_frames(seq, frames, seed, pose_noise, density, columns, drift)
  return scene.write_frames(out, seq, rel, sweeps, w, calib())
