"""Training-loader throughput (samples/s, batches/s) for the small and the paper configs.

    python benchmarks/bench_loader.py                       # fake sequences in a temp dir
    python benchmarks/bench_loader.py --data-root data/synthetic --batches 10
    STREAMMOS_SHARED=../shared python benchmarks/bench_loader.py --configs kitti_real   # real scans and data/synthetic

Without --data-root, writes random SemanticKITTI-layout sequences (points_per_scan points per
scan: 30k for small, 125k like an HDL-64E scan for the paper config, with a few car instances so
copy-paste has a bank) and trains on those. `kitti_real` reads what configs/kitti_real.py trains
on ($STREAMMOS_SHARED/data/semantickitti-train and the simulator's data/synthetic) and gives one row for
its real runs and one for its simulated runs.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from configs import kitti_real, small, streammos_v  # noqa: E402
from streammos_jax.data import kitti_io, loader  # noqa: E402
from streammos_jax.data.dataset import SemanticKittiSequences  # noqa: E402


def write_fake(root: str, seqs: list[str], frames: int, points: int, seed: int = 0) -> None:
  """Random scans (ground + clutter + 4 car boxes) with labels and straight-line poses."""
  rng = np.random.default_rng(seed)
  for s in seqs:
    d = os.path.join(root, "sequences", s)
    for t in range(frames):
      n_car = 400
      n_bg = points - 4 * n_car
      xy = rng.uniform(-45, 45, (n_bg, 2))
      ground = rng.random(n_bg) < 0.6
      xy[~ground, 1] = np.sign(xy[~ground, 1]) * rng.uniform(15, 45, (~ground).sum())  # walls
      z = np.where(ground, -1.7, rng.uniform(-1.7, 1.5, n_bg))
      sem = np.where(z < -1.69, 40, 50).astype(np.uint32)
      cars = [np.array([8.0 * k - 12, 5.0, -1.0]) + (rng.random((n_car, 3)) - 0.5) * [4, 1.8, 1.4]
              for k in range(4)]
      xyz = np.r_[np.c_[xy, z], *cars]
      lab = np.r_[sem, *[np.full(n_car, (252 if k % 2 else 10) | ((k + 1) << 16), np.uint32)
                         for k in range(4)]]
      kitti_io.write_scan(kitti_io.scan_path(d, t), np.c_[xyz, rng.random(points)])
      kitti_io.write_labels(kitti_io.label_path(d, t), lab)
    poses = np.tile(np.eye(4), (frames, 1, 1))
    poses[:, 0, 3] = np.arange(frames) * 0.8
    kitti_io.write_poses(os.path.join(d, "poses.txt"), poses)
    kitti_io.write_calib(os.path.join(d, "calib.txt"), np.eye(4))
    kitti_io.write_times(os.path.join(d, "times.txt"), np.arange(frames) * 0.1)


def bench(name: str, cfg, root: str, seqs: list[str], batches: int, workers: int | None,
          backend: str, ds=None) -> dict:
  ds = ds if ds is not None else SemanticKittiSequences(root, seqs, cfg)
  _ = ds.object_bank  # built once per dataset; excluded from the timing
  t0 = time.perf_counter()
  ds.train_sample(0, np.random.default_rng(0))
  single = time.perf_counter() - t0
  bs = cfg.train.batch_size
  ld = loader.TrainLoader(ds, bs, seed=0, num_workers=workers, backend=backend)
  next(ld)  # warm-up (pool start)
  ld.wait_seconds = 0.0
  t0 = time.perf_counter()
  for _ in range(batches):
    next(ld)
  dt = time.perf_counter() - t0
  ld.close()
  return dict(config=name, points=cfg.data.points_per_frame, T=cfg.data.run_length,
              F=cfg.data.num_past_frames + 1, batch=bs, workers=ld.num_workers,
              sample_s=single, samples_per_s=batches * bs / dt, batches_per_s=batches / dt)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--data-root", default=None)
  ap.add_argument("--batches", type=int, default=5)
  ap.add_argument("--workers", type=int, default=None, help="default: config data.num_workers")
  ap.add_argument("--backend", default="thread", choices=["thread", "process"])
  ap.add_argument("--configs", default="small,paper")
  args = ap.parse_args()
  makers = {"small": (small.get_config, 30_000), "paper": (streammos_v.get_config, 125_000)}
  rows = []
  for name in args.configs.split(","):
    if name == "kitti_real":
      from streammos_jax.config import resolve_folders
      from streammos_jax.data.training_data import open_training_data
      cfg = resolve_folders(kitti_real.get_config())   # $STREAMMOS_SHARED/data/semantickitti-train
      mixed = open_training_data(cfg, stage=1).train
      for part, ds in (("real", mixed.primary), ("simulated", mixed.mix)):
        rows.append(bench(f"kitti_real, {part} runs", cfg, "", [], args.batches, args.workers,
                          args.backend, ds=ds))
      continue
    make, pts = makers[name]
    cfg = make()
    with tempfile.TemporaryDirectory() as tmp:
      if args.data_root:
        root, seqs = args.data_root, list(cfg.data.train_sequences)
      else:
        root, seqs = tmp, ["00", "01"]
        write_fake(root, seqs, frames=8, points=pts)
      rows.append(bench(name, cfg, root, seqs, args.batches, args.workers, args.backend))
  print(f"\nloader benchmark (backend {args.backend}, {os.cpu_count()} CPUs, "
        f"data: {args.data_root or 'fake sequences'}"
        + ("; kitti_real: configs/kitti_real.py's folders" if "kitti_real" in args.configs else "") + ")")
  hdr = ("config", "points", "T", "F", "batch", "workers", "1 sample s", "samples/s", "batches/s")
  print("| " + " | ".join(hdr) + " |")
  print("|" + "---|" * len(hdr))
  for r in rows:
    print(f"| {r['config']} | {r['points']} | {r['T']} | {r['F']} | {r['batch']} | "
          f"{r['workers']} | {r['sample_s']:.3f} | {r['samples_per_s']:.2f} | "
          f"{r['batches_per_s']:.2f} |")


if __name__ == "__main__":
  main()
