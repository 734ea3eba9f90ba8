"""Writes simulated sequences in SemanticKITTI layout: `generate(out, preset, seed, ...)`.

out/sequences/XX/velodyne/NNNNNN.bin, labels/NNNNNN.label, poses.txt (camera frame:
P_cam = Tr @ P_lidar @ inv(Tr), relative to frame 0), calib.txt (KITTI-like Tr and P0-P3),
times.txt, and out/synthetic.json (preset, seed, splits, per-sequence statistics).
Every sequence, test ones included, carries labels: the simulator knows the truth.
`source.simulated_frames` streams the same frames in memory (nothing written), from the same
per-sequence generator `sequence_frames`.
"""
from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import time
from typing import Iterator

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.synthetic import raycast, scene
from streammos_jax.synthetic import sensor as sensor_lib
from streammos_jax.synthetic import world as world_lib
from streammos_jax.synthetic.kitti import sim as kitti_sim


@dataclasses.dataclass(frozen=True)
class DatasetPreset:
  """A sensor plus the sequences to write: {seq id: (split, frames)}, and the street world's
  mover profile (`world.build_world`; "memory": slow, stop-and-go and occluded movers)."""
  sensor: str
  sequences: dict
  movers: str = "default"


def _seqs(ids, split, frames):
  return {f"{i:02d}": (split, frames) for i in ids}


DATASETS = {
    # configs/small.py: train 00-03, val 04, test 05.
    "small": DatasetPreset("small", {**_seqs(range(4), "train", 100), **_seqs([4], "val", 100),
                                     **_seqs([5], "test", 100)}),
    # small's sensor and sequences in the "memory" world (memory/movers.py): more slow,
    # stop-and-go and briefly occluded movers; configs point data.root at data/synthetic_memory.
    "small_memory": DatasetPreset("small", {**_seqs(range(4), "train", 100),
                                            **_seqs([4], "val", 100),
                                            **_seqs([5], "test", 100)}, movers="memory"),
    # SemanticKITTI ids: train 00-07, 09, 10; val 08; test 11-21 (short, labelled).
    "hdl64": DatasetPreset("hdl64", {**_seqs([0, 1, 2, 3, 4, 5, 6, 7, 9, 10], "train", 30),
                                     **_seqs([8], "val", 30),
                                     **_seqs(range(11, 22), "test", 10)}),
    # Sipailou-style: 5 train, 1 val, 2 test sequences.
    "livox": DatasetPreset("livox", {**_seqs(range(5), "train", 50), **_seqs([5], "val", 50),
                                     **_seqs([6, 7], "test", 50)}),
    # KITTI's HDL-64E on KITTI-like scenes (kitti/sim.py); ids apart from the real 00-10.
    "kitti": DatasetPreset("kitti", {**_seqs(range(11, 20), "train", 50),
                                     **_seqs([20], "val", 50), **_seqs([21], "test", 50)}),
}

PRESETS = tuple(DATASETS)

# Start method of generate's worker processes. Not "fork": a caller such as train.py has often
# started JAX (and its thread pools) before it generates data, and forking a multithreaded
# process can deadlock the child. "spawn" starts each worker as a fresh interpreter, is
# available on every platform and costs ~0.4 s of imports per worker, nothing next to the
# seconds a sequence takes; "forkserver" would save only that and is Unix-only.
START_METHOD = "spawn"


def kitti_calib() -> tuple[np.ndarray, dict]:
  """A KITTI-like velodyne->camera Tr (exactly orthonormal) and the P0-P3 of sequence 00."""
  base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
  ax, ay, az = 0.0072, 0.0081, 0.0004           # small mounting misalignment (rad)
  rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
  ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
  rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
  tr = np.eye(4)
  tr[:3, :3] = rx @ ry @ rz @ base
  tr[:3, 3] = (-0.01198459927713, -0.05403984729748, -0.2921968648686)
  f, cx, cy = 718.856, 607.1928, 185.2157
  k = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
  p = {}
  for key, t in (("P0", (0.0, 0.0, 0.0)), ("P1", (-386.1448, 0.0, 0.0)),
                 ("P2", (45.38225, -0.1130887, 3.779761e-3)),
                 ("P3", (-337.2877, 2.369057, 4.915215e-3))):
    m = np.zeros((3, 4))
    m[:, :3] = k
    m[:, 3] = t
    p[key] = m
  return tr, p


def _drift(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
  """[n, 4, 4] accumulated pose error: random walk in x, y (sigma m/frame), z (sigma/4) and
  yaw (sigma / 20 rad/frame); frame 0 exact."""
  steps = rng.normal(0.0, 1.0, (n, 4)) * np.array([sigma, sigma, sigma / 4, sigma / 20])
  steps[0] = 0.0
  acc = np.cumsum(steps, axis=0)
  out = np.tile(np.eye(4), (n, 1, 1))
  c, s = np.cos(acc[:, 3]), np.sin(acc[:, 3])
  out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
  out[:, :3, 3] = acc[:, :3]
  return out


def simulate_frame(w: world_lib.World, pose: np.ndarray, t: int, sp: sensor_lib.SensorSpec,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
  """Casts one sweep at LiDAR pose `pose` (4x4 LiDAR->world): points [N,4], labels [N]."""
  dirs_l = sensor_lib.ray_directions(sp, t)
  dirs = dirs_l @ pose[:3, :3].T
  origin = pose[:3, 3]
  prims = w.tables(t)
  h = raycast.cast(origin, dirs, prims, w.cast_ground, sp.max_range, rng, sp.cast)
  t_hit, best, pts = h.t, h.prim, h.xyz
  sem = np.concatenate([p.sem for p in prims])
  inst = np.concatenate([p.inst for p in prims])
  refl = np.concatenate([p.refl for p in prims])
  keep = np.isfinite(t_hit) & (t_hit >= sp.min_range) & (rng.random(t_hit.size) >= sp.dropout)
  idx = np.where(keep)[0]
  b = best[idx]
  g_sem, g_refl = w.ground_class(pts[idx, 0], pts[idx, 1])
  obj = b >= 0
  bs = np.where(obj, b, 0)
  lab_sem = np.where(obj, sem[bs], g_sem)
  lab_inst = np.where(obj, inst[bs], 0)
  rem = np.where(obj, refl[bs], g_refl * (0.6 + 0.4 * np.abs(dirs[idx, 2]) * 4).clip(0, 1))
  rem = np.clip(rem + rng.normal(0.0, sp.remission_noise, idx.size), 0.0, 1.0)
  rng_noisy = t_hit[idx] + rng.normal(0.0, sp.range_noise, idx.size)
  xyz = dirs_l[idx] * rng_noisy[:, None]
  points = np.concatenate([xyz, rem[:, None]], axis=1).astype(np.float32)
  labels = (lab_sem.astype(np.uint32) & 0xFFFF) | (lab_inst.astype(np.uint32) << 16)
  return points, labels


def sequence_frames(seq: str, frames: int, sensor: str, seed: int, pose_noise: float = 0.0,
                    density: float = 1.0, movers: str = "default"
                    ) -> tuple[np.ndarray, Iterator[tuple[int, np.ndarray, np.ndarray]], object]:
  """Simulates one sequence for both write_sequence and `source.simulated_frames`: returns
  (LiDAR poses [frames, 4, 4] relative to frame 0 as written to poses.txt, drift included; a
  lazy iterator of (t, points [N, 4] float32, labels [N] uint32); the world). movers picks the
  street world's mover profile (the kitti sensor has only "default")."""
  if sensor == "kitti":
    if movers != "default":
      raise ValueError(f"the kitti sensor's world has no movers profile {movers!r}")
    return kitti_sim.sequence_frames(seq, frames, seed, pose_noise, density, drift=_drift)
  sp = sensor_lib.PRESETS[sensor]
  seq_i = int(seq)
  rng = np.random.default_rng([seed, seq_i, 0])
  w = world_lib.build_world(rng, frames, density=density, movers=movers)
  poses_w = w.ego_poses()
  rel = np.linalg.inv(poses_w[0]) @ poses_w                       # LiDAR poses, frame 0 = I
  if pose_noise > 0:
    rel = _drift(np.random.default_rng([seed, seq_i, 2]), frames, pose_noise) @ rel

  def sweeps() -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    for t in range(frames):
      frng = np.random.default_rng([seed, seq_i, 1, t])
      pts, lab = simulate_frame(w, poses_w[t], t, sp, frng)
      yield t, pts, lab

  return rel, sweeps(), w


def write_sequence(out: str, seq: str, frames: int, sensor: str, seed: int,
                   pose_noise: float = 0.0, density: float = 1.0, movers: str = "default") -> dict:
  """Builds a world for (seed, seq), simulates `frames` frames and writes the sequence."""
  if sensor == "kitti" and movers == "default":
    return kitti_sim.write_sequence(out, seq, frames, seed, pose_noise, density, drift=_drift,
                                    calib=kitti_calib)
  rel, sweeps, w = sequence_frames(seq, frames, sensor, seed, pose_noise, density, movers)
  return scene.write_frames(out, seq, rel, sweeps, w, kitti_calib())


def preset_jobs(preset: str, frames: int | None = None, sequences: list[str] | None = None
                ) -> tuple[DatasetPreset, dict, dict]:
  """Checks preset and sequences for generate and the source: (preset, {seq: (split, frames)}
  picked, {seq: frames to simulate}); ValueError on an unknown preset or sequence."""
  if preset not in DATASETS:
    raise ValueError(f"unknown preset {preset!r}; choose one of {PRESETS}")
  ds = DATASETS[preset]
  seqs = dict(ds.sequences)
  if sequences is not None:
    missing = [s for s in sequences if s not in seqs]
    if missing:
      raise ValueError(f"preset {preset!r} has no sequences {missing}; it has {sorted(seqs)}")
    seqs = {s: seqs[s] for s in sequences}
  jobs = {s: (frames if frames is not None else n) for s, (_, n) in seqs.items()}
  return ds, seqs, jobs


def generate(out: str, preset: str = "small", seed: int = 0, frames: int | None = None,
             sequences: list[str] | None = None, pose_noise: float = 0.0,
             workers: int | None = None, verbose: bool = False) -> dict:
  """Writes the preset's sequences under out/sequences; returns the summary (also in
  out/synthetic.json). frames overrides every sequence's length; sequences picks a subset of
  the preset's ids; pose_noise (m/frame) adds drift to the written poses only; workers
  processes write sequences in parallel (output is identical for any count)."""
  ds, seqs, jobs = preset_jobs(preset, frames, sequences)
  workers = workers or min(len(jobs), os.cpu_count() or 1)
  t0 = time.perf_counter()
  stats = {}
  if workers <= 1:
    for s, n in jobs.items():
      stats[s] = write_sequence(out, s, n, ds.sensor, seed, pose_noise, movers=ds.movers)
      if verbose:
        print(f"sequence {s}: {n} frames", flush=True)
  else:
    ctx = multiprocessing.get_context(START_METHOD)
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as ex:
      futs = {s: ex.submit(write_sequence, out, s, n, ds.sensor, seed, pose_noise,
                           movers=ds.movers)
              for s, n in jobs.items()}
      for s, f in futs.items():
        stats[s] = f.result()
        if verbose:
          print(f"sequence {s}: {jobs[s]} frames", flush=True)
  summary = {
      "preset": preset, "sensor": sensor_lib.SENSORS[ds.sensor].summary(),
      "seed": seed, "pose_noise": pose_noise,
      **({"movers": ds.movers} if ds.movers != "default" else {}),
      "splits": {sp: sorted(s for s, (x, _) in seqs.items() if x == sp)
                 for sp in ("train", "val", "test")},
      "sequences": stats, "seconds": round(time.perf_counter() - t0, 2),
  }
  os.makedirs(out, exist_ok=True)
  with open(os.path.join(out, "synthetic.json"), "w") as f:
    json.dump(summary, f, indent=1)
  return summary


# Folder names that belong to one preset: generating another preset into them is refused.
ROOT_PRESETS = {"synthetic_memory": "small_memory"}


def ensure_generated(config) -> None:
  """Generates the simulator's data set (preset data.synthetic_preset) when the config points at an
  absent simulator root (data.root, and data.mix_root when a mix is configured): one whose folder
  name starts with "synthetic" (data/synthetic, data/synthetic_memory) or ends with it; a missing
  root that is not the simulator's is a one-line DataError."""
  from streammos_jax.data.training_data import training_roots
  for root in training_roots(config):
    if os.path.isdir(os.path.join(root, "sequences")):
      continue
    name = os.path.basename(os.path.normpath(root))
    if not (name.startswith("synthetic") or root.endswith("synthetic")):
      raise kitti_io.DataError(f"{root}: no sequences/ folder (give the SemanticKITTI root: "
                               f"--set data.root=DIR for train.py, --data-root for evaluate.py)")
    want = ROOT_PRESETS.get(name)
    if want and config.data.synthetic_preset != want:
      raise kitti_io.DataError(f"{root}: this folder holds the simulator's '{want}' preset, but "
                               f"data.synthetic_preset is '{config.data.synthetic_preset}' (set both)")
    print(f"generating the simulator's '{config.data.synthetic_preset}' data set into {root} ...", flush=True)
    generate(root, preset=config.data.synthetic_preset, seed=0)
