"""Simulator throughput: frames/s and points/frame per sensor preset (single process).

    python benchmarks/bench_simulator.py [--frames 20] [--seed 0]

Times ray casting + labelling (`simulate_frame`) on one world per preset, excluding the world
build (reported separately) and file writing; then times a full `generate` of the small preset
(all 6 sequences, files written, default workers) unless --skip-generate.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from streammos_jax.synthetic import sensor, simulate, world  # noqa: E402


def bench_preset(name: str, frames: int, seed: int) -> dict:
  sp = sensor.PRESETS[name]
  t0 = time.perf_counter()
  w = world.build_world(np.random.default_rng([seed, 0, 0]), frames)
  build = time.perf_counter() - t0
  poses = w.ego_poses()
  simulate.simulate_frame(w, poses[0], 0, sp, np.random.default_rng(0))       # warm-up
  n = []
  t0 = time.perf_counter()
  for t in range(frames):
    pts, _ = simulate.simulate_frame(w, poses[t], t, sp, np.random.default_rng([seed, t]))
    n.append(pts.shape[0])
  dt = time.perf_counter() - t0
  rays = sensor.ray_directions(sp, 0).shape[0]
  return {"preset": name, "rays": rays, "points": float(np.mean(n)), "fps": frames / dt,
          "ms": 1e3 * dt / frames, "build_s": build}


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("--frames", type=int, default=20)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--skip-generate", action="store_true")
  args = ap.parse_args()
  print(f"{'preset':8s} {'rays/frame':>10s} {'points/frame':>12s} {'ms/frame':>9s} "
        f"{'frames/s':>9s} {'world build s':>13s}")
  for name in ("small", "hdl64", "livox"):
    r = bench_preset(name, args.frames, args.seed)
    print(f"{r['preset']:8s} {r['rays']:10d} {r['points']:12.0f} {r['ms']:9.1f} {r['fps']:9.1f} "
          f"{r['build_s']:13.2f}")
  if not args.skip_generate:
    with tempfile.TemporaryDirectory() as out:
      t0 = time.perf_counter()
      s = simulate.generate(out, "small", seed=args.seed)
      dt = time.perf_counter() - t0
      n = sum(q["frames"] for q in s["sequences"].values())
      print(f"generate(preset='small'): {len(s['sequences'])} sequences, {n} frames, written in "
            f"{dt:.1f} s ({n / dt:.1f} frames/s, {os.cpu_count()} CPUs)")


if __name__ == "__main__":
  main()
