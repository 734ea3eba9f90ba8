"""Per-frame speed of the streamed evaluation before and after the Segmenter, side by side in one run.

    python benchmarks/bench_segmenter.py --before /tmp/before --checkpoint ckpt --data data/synthetic --seq 04

`--before` is a checkout of the commit before the Segmenter (e.g. `git worktree add /tmp/before
8f65ef4`). Each side runs in its own process (PYTHONPATH = its tree), streams the sequence once to
compile and warm up, then `--repeats` more times, alternating sides; the table gives the medians
over repeats of the whole-frame median (ms), the network and voting medians, and frames/s. Labels
are compared too (they must be identical).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

DRIVER = r'''
import json, sys, time, hashlib
ckpt, root, seq, side, tree = sys.argv[1:6]
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__name__", type(f).__name__)]
sys.path.insert(0, tree)                 # this side's package, not the installed (editable) one
import numpy as np
if side == "before":
  from streammos_jax.evaluation.checkpoint_loading import load_model
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.evaluation.run import evaluate
  config, variables, _, _ = load_model(ckpt)
  ds = SemanticKittiSequences(root, [seq], config)
  h = hashlib.sha256()
  def run():
    return evaluate(config, variables, ds, progress=False, on_frame=lambda r, l: h.update(l["V"].astype("uint8").tobytes()))
else:
  from streammos_jax.checkpoint.loading import load_model
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.evaluation.run import evaluate
  from streammos_jax.segment import Segmenter
  config, variables, _, _ = load_model(ckpt)
  h = hashlib.sha256()
  class Hash:
    def add(self, frame, labels, seg): h.update(labels["V"].tobytes())
  def run():
    return evaluate(Segmenter(config, variables), kitti_frames(root, [seq]), progress=False, sinks=[Hash()])
import streammos_jax
sys.stdin.readline()
print(streammos_jax.__file__, flush=True)
for line in sys.stdin:
  h = hashlib.sha256()
  t0 = time.perf_counter()
  r = run()
  wall = time.perf_counter() - t0
  print(json.dumps({"wall_s": wall, "frames": r["frames"], "t": r["timing_ms"], "labels": h.hexdigest()}), flush=True)
'''


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--before", required=True)
  ap.add_argument("--checkpoint", default="ckpt")
  ap.add_argument("--data", default="data/synthetic")
  ap.add_argument("--seq", default="04")
  ap.add_argument("--repeats", type=int, default=3)
  args = ap.parse_args()
  procs = {}
  for side, tree in (("before", os.path.abspath(args.before)), ("after", HERE)):
    env = dict(os.environ, PYTHONPATH=tree)
    procs[side] = subprocess.Popen([sys.executable, "-c", DRIVER, args.checkpoint, args.data, args.seq, side, tree],
                                   stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=HERE)
  runs = {s: [] for s in procs}
  for side, p in procs.items():
    p.stdin.write("go\n")              # where each side's package comes from, checked
    p.stdin.flush()
    print(f"{side}: {p.stdout.readline().strip()}", flush=True)
  for k in range(args.repeats + 1):   # the first run compiles and warms up: not counted
    for side, p in procs.items():     # alternating, one side at a time
      p.stdin.write("go\n")
      p.stdin.flush()
      row = json.loads(p.stdout.readline())
      if k:
        runs[side].append(row)
  for p in procs.values():
    p.stdin.close()
    p.wait()
  med = lambda xs: sorted(xs)[len(xs) // 2]
  print(f"{'side':<8}{'frames':>7}{'frame ms':>10}{'network ms':>12}{'voting ms':>11}{'frames/s':>10}  labels")
  for side, rows in runs.items():
    print(f"{side:<8}{rows[0]['frames']:>7}{med([r['t']['frame_median'] for r in rows]):>10.1f}"
          f"{med([r['t']['network_median'] for r in rows]):>12.1f}{med([r['t']['voting_median'] for r in rows]):>11.1f}"
          f"{med([r['frames'] / r['wall_s'] for r in rows]):>10.2f}  {rows[0]['labels'][:12]}")
  same = runs["before"][0]["labels"] == runs["after"][0]["labels"]
  print(f"labels {'identical' if same else 'DIFFER'}; {args.repeats} timed runs per side, medians")


if __name__ == "__main__":
  main()
