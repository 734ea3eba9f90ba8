"""Long-term voting per frame, before (tests/reference_voting.py) and after, against the network.

    python benchmarks/bench_voting.py                 # sim small + sim hdl64 + real scan (if ../shared)
    python benchmarks/bench_voting.py --no-network    # skip the network timing (2 compilations)
    python benchmarks/bench_voting.py --frames 4 --repeats 5

Each row streams one sequence with M = 8 memory frames: frames 0-7 fill the memory, then the next
`--frames` frames are timed as evaluation's `refine` does them (memory.get, voxel_vote, then
instance_vote on its output, then memory.push of the raw labels), with the frozen reference
("before") and streammos_jax.voting.long_term ("after") on a copy of the same memory, each frame
`--repeats` times (minimum kept; the median over frames is printed). Labels are checked equal.
Predictions are noisy truth: 3 % of the MOS and movable labels flipped, points outside the crop
(and 2 % at random) unlabelled, plus 3 random movable blobs on simulated frames.
`network ms`: the small model's jitted eval step (random init, head 2 on) on the window that the
small config's data layer builds for the same frame (min of 3 after a warm-up).
The "after" kernels are compiled with numba (voting/kernels*.py): the first frame's
wall time (compilation, or loading them from numba's on-disk cache) is printed apart, never
counted in the table.
"""
from __future__ import annotations

import argparse
import copy
import os
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "tests"))

import numpy as np  # noqa: E402

import reference_voting  # noqa: E402
from helpers import fake_predictions  # noqa: E402
from configs import small, streammos_v  # noqa: E402
from streammos_jax.data import kitti_io, label_maps  # noqa: E402
from streammos_jax.voting import long_term as voting  # noqa: E402

REAL = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "..", "shared", "data",
                    "semantickitti-mini")


def _frames(root, seq, n, cfg, blobs):
  sd = kitti_io.sequence_dir(root, seq)
  poses = kitti_io.read_poses(sd)
  rng = np.random.default_rng(0)
  out = []
  for t in range(n):
    xyz = kitti_io.read_scan(kitti_io.scan_path(sd, t))[:, :3]
    rl = kitti_io.read_labels(kitti_io.label_path(sd, t), len(xyz))
    out.append((t, xyz, *fake_predictions(xyz, label_maps.mos_lut(rl), label_maps.movable_lut(rl), cfg.grid,
                                           rng, blobs), poses[t]))
  return out


def _refine(lib, memory, frame, cfg, instance: bool):
  """evaluation.run.refine with the voting module `lib` (memory stores the raw labels)."""
  _, xyz, raw, mov, pose = frame
  e = cfg.eval
  mx, ml = memory.get(pose)
  out = lib.voxel_vote(xyz, raw, mx, ml, tuple(e.voxel_size), tuple(cfg.grid.crop_min), tuple(cfg.grid.crop_max))
  if instance:
    out = lib.instance_vote(xyz, out, mov, mx, ml, eps=e.dbscan_eps, min_samples=e.dbscan_min_samples,
                            min_cluster_points=e.min_cluster_points, bottom_raise=e.box_bottom_raise)
  seen = raw > 0
  memory.push(xyz[seen], raw[seen], pose)
  return out


def first_call_s(frames, cfg) -> float:
  """Wall seconds of the very first refine (memory of 2 frames, instance voting on) in this
  process: numba compiles the kernels here, or loads them from its cache."""
  mem = voting.LongTermMemory(cfg.eval.vote_frames)
  for f in frames[:2]:
    _refine(voting, mem, f, cfg, instance=False)
  t0 = time.perf_counter()
  _refine(voting, mem, frames[2], cfg, instance=True)
  return time.perf_counter() - t0


def bench_case(frames, cfg, timed: int, repeats: int) -> dict:
  """ms per frame (median over the timed frames of the min over repeats) for V and V+I."""
  mems = {lib: lib.LongTermMemory(cfg.eval.vote_frames) for lib in (reference_voting, voting)}
  for f in frames[:cfg.eval.vote_frames]:
    for lib, mem in mems.items():
      _refine(lib, mem, f, cfg, instance=False)
  res = {(lib, inst): [] for lib in mems for inst in (False, True)}
  for f in frames[cfg.eval.vote_frames:cfg.eval.vote_frames + timed]:
    for inst in (False, True):
      outs = {}
      for lib, mem in mems.items():
        ts = []
        for _ in range(repeats):
          m = copy.deepcopy(mem)
          t0 = time.perf_counter()
          outs[lib] = _refine(lib, m, f, cfg, inst)
          ts.append(time.perf_counter() - t0)
        res[lib, inst].append(1e3 * min(ts))
      if not np.array_equal(outs[reference_voting], outs[voting]):
        raise SystemExit(f"labels differ from the reference at frame {f[0]} (instance={inst})")
    for lib, mem in mems.items():
      _refine(lib, mem, f, cfg, instance=False)
  return {"points": int(np.median([len(f[1]) for f in frames])),
          "mem": sum(len(f[1]) for f in frames[:cfg.eval.vote_frames]),
          **{(lib.__name__.split(".")[-1], inst): statistics.median(v) for (lib, inst), v in res.items()}}


_NET: dict = {}


def network_ms(root, seq, idx) -> tuple[float, int]:
  """The small model's eval step (head 2) on the small config's window for this frame."""
  import jax
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.segment.network import flip_window as _flip_window, make_eval_step
  from streammos_jax.model import streammos as model
  cfg = small.get_config()
  cfg.model.head2 = True
  ds = SemanticKittiSequences(root, [seq], cfg)
  w = ds.window(seq, idx, mode="eval")
  window = _flip_window(w, cfg, False)   # as evaluation feeds it (host grid coordinates included)
  pad = int(window["valid_BxFxP"].shape[-1])
  if pad not in _NET:
    if "step" not in _NET:
      v = jax.jit(lambda r: model.init_variables(cfg, r, window))(jax.random.PRNGKey(0))
      _NET["vars"] = {"params": v["params"], "batch_stats": v.get("batch_stats", {})}
      _NET["step"] = make_eval_step(cfg)
    variables, step = _NET["vars"], _NET["step"]
    memory = model.initial_memory(variables["params"], cfg, 1)
    jax.block_until_ready(step(variables, memory, window))
    ts = []
    for _ in range(3):
      t0 = time.perf_counter()
      jax.block_until_ready(step(variables, memory, window))
      ts.append(time.perf_counter() - t0)
    _NET[pad] = 1e3 * min(ts)
  return _NET[pad], pad


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--frames", type=int, default=2, help="timed frames per row (after 8 memory frames)")
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--no-network", action="store_true")
  args = ap.parse_args()
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()   # a rerun loads the compiled steps
  from streammos_jax.synthetic.simulate import generate
  tmp = tempfile.mkdtemp(prefix="bench_voting_")
  n = 8 + args.frames
  cases = []
  for preset, cfg_mod, name in (("small", small, "sim small (32 beams)"), ("hdl64", streammos_v, "sim hdl64")):
    root = os.path.join(tmp, preset)
    generate(root, preset=preset, seed=0, frames=n, sequences=["04"], workers=1)
    cases.append((name, cfg_mod.get_config(), root, "04", 3))
  if os.path.isdir(os.path.join(REAL, "sequences", "07")):
    for cfg_mod, tag in ((small, "small"), (streammos_v, "paper")):
      cases.append((f"real KITTI 07 ({tag} voting cfg)", cfg_mod.get_config(), REAL, "07", 0))
  else:
    print(f"(no real scans at {REAL}: real rows skipped)")
  rows = []
  first = None
  try:
    for name, cfg, root, seq, blobs in cases:
      frames = _frames(root, seq, n, cfg, blobs)
      if first is None:
        t0 = time.perf_counter()
        _refine(voting, voting.LongTermMemory(2), frames[0], cfg, instance=False)
        first = (time.perf_counter() - t0, first_call_s(frames, cfg))
      r = bench_case(frames, cfg, args.frames, args.repeats)
      r["net"], r["pad"] = (float("nan"), 0) if args.no_network else network_ms(root, seq, 8)
      r["name"], r["cfg"] = name, f"{cfg.eval.voxel_size[0]:.3f} m"
      rows.append(r)
      print(f"done: {name}", flush=True)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print(f"\nM = 8; ms per frame (median over {args.frames} frames of the min of {args.repeats}); "
        f"V = get + voxel_vote + push, V+I = V + instance_vote; machine: {os.cpu_count()} CPUs")
  head = (f"| {'frames':34s} | {'points':>7s} | {'memory':>7s} | {'voxel':>7s} | {'V before':>8s} | "
          f"{'V after':>7s} | {'V+I before':>10s} | {'V+I after':>9s} | {'speed-up':>8s} | "
          f"{'network':>7s} | {'V+I / net':>9s} |")
  print(head)
  print("|" + "|".join("-" * (len(c) + 2) for c in head.split("|")[1:-1]) + "|")
  for r in rows:
    before, after = r["reference_voting", True], r["voting", True]
    print(f"| {r['name']:34s} | {r['points']:7d} | {r['mem']:7d} | {r['cfg']:>7s} | "
          f"{r['reference_voting', False]:8.1f} | {r['voting', False]:7.1f} | {before:10.1f} | {after:9.1f} | "
          f"{before / after:7.1f}x | {r['net']:7.1f} | {100 * after / r['net']:8.1f}% |")
  print(f"first calls of the numba kernels in this process (not in the table): {first[0]:.2f} s (a frame, "
        f"empty memory, no instance voting) + {first[1]:.2f} s (the first frame with memory and instance "
        f"voting): compilation, or loading numba's on-disk cache")
  if not args.no_network:
    print("network: small model (configs/small.py, head 2), eval step on the padded window of the "
          "frame: " + ", ".join(f"{k} points" for k in sorted(k for k in _NET if isinstance(k, int))))


if __name__ == "__main__":
  main()
