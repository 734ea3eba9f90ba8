"""Simulator throughput: frames/s and points/frame per sensor preset (single process).

    python benchmarks/bench_simulator.py [--frames 20] [--seed 0] [--generate small,kitti]

Times ray casting + labelling (`simulate_frame`) on one world per preset, excluding the world
build (reported separately) and file writing; the kitti row uses the HDL-64E model
(`hdl64e.simulate_frame`, 64 x 2172 firings, motion compensation) on its sequence-11 scene
(residential). Then times a full `generate` of each preset in --generate (every sequence,
files written, one process per sequence on all CPUs; --generate '' skips it). ms/frame is
wall time; CPU s is this process's CPU time, which matters when other jobs share the cores.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from streammos_jax.synthetic import hdl64e  # noqa: E402
from streammos_jax.synthetic.kitti import sim as kitti_sim  # noqa: E402
from streammos_jax.synthetic.kitti import world as kitti_world  # noqa: E402
from streammos_jax.synthetic import sensor, simulate, world  # noqa: E402


def bench_preset(name: str, frames: int, seed: int) -> dict:
  t0 = time.perf_counter()
  if name == "kitti":
    sp = kitti_sim.SENSOR
    w = kitti_world.build_kitti_world(np.random.default_rng([seed, 11, 0, 64]), frames,
                                      scene_kind=kitti_sim.SCENE_OF["11"])
    poses = w.ego_poses()
    step = lambda t, rng: hdl64e.simulate_frame(w, poses, t, sp, rng)
    rays = 64 * sp.columns
  else:
    sp = sensor.PRESETS[name]
    w = world.build_world(np.random.default_rng([seed, 0, 0]), frames)
    poses = w.ego_poses()
    step = lambda t, rng: simulate.simulate_frame(w, poses[t], t, sp, rng)
    rays = sensor.ray_directions(sp, 0).shape[0]
  build = time.perf_counter() - t0
  step(0, np.random.default_rng(0))                                          # warm-up
  n = []
  t0, c0 = time.perf_counter(), time.process_time()
  for t in range(frames):
    pts, _ = step(t, np.random.default_rng([seed, t]))
    n.append(pts.shape[0])
  dt, cpu = time.perf_counter() - t0, time.process_time() - c0
  return {"preset": name, "rays": rays, "points": float(np.mean(n)), "fps": frames / dt,
          "ms": 1e3 * dt / frames, "cpu_ms": 1e3 * cpu / frames, "build_s": build}


def main() -> None:
  ap = argparse.ArgumentParser()
  ap.add_argument("--frames", type=int, default=20)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--presets", default="small,hdl64,livox,kitti")
  ap.add_argument("--generate", default="small,kitti",
                  help="presets to write in full with generate() ('' for none)")
  args = ap.parse_args()
  print(f"{'preset':8s} {'rays/frame':>10s} {'points/frame':>12s} {'ms/frame':>9s} "
        f"{'CPU ms':>7s} {'frames/s':>9s} {'world build s':>13s}")
  for name in [p for p in args.presets.split(",") if p]:
    r = bench_preset(name, args.frames, args.seed)
    print(f"{r['preset']:8s} {r['rays']:10d} {r['points']:12.0f} {r['ms']:9.1f} "
          f"{r['cpu_ms']:7.1f} {r['fps']:9.1f} {r['build_s']:13.2f}", flush=True)
  for preset in [p for p in args.generate.split(",") if p]:
    with tempfile.TemporaryDirectory() as out:
      t0 = time.perf_counter()
      s = simulate.generate(out, preset, seed=args.seed)
      dt = time.perf_counter() - t0
      n = sum(q["frames"] for q in s["sequences"].values())
      print(f"generate(preset='{preset}'): {len(s['sequences'])} sequences, {n} frames, written "
            f"in {dt:.1f} s ({n / dt:.1f} frames/s, {1e3 * dt / n:.0f} ms/frame, "
            f"{os.cpu_count()} CPUs)", flush=True)


if __name__ == "__main__":
  main()
