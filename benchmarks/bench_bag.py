"""Reading a ROS bag against reading the same scans as .bin files, and the pipeline's frames/s on each.

    python benchmarks/bench_bag.py                                   # the sample, reading only
    python benchmarks/bench_bag.py --checkpoint ckpt/ --repeats 2    # and the whole pipeline

The sequence (default: the real sample 00) is written as a ROS 1 bag, a ROS 2 sqlite3 bag and a
ROS 2 MCAP bag (examples/kitti_to_bag.py: /points + /odom). Reading: `open_bag` (the index pass
that checks every message) and one pass of decoded scans, against `formats.read_points` of the
.bin files. Pipeline: `python -m streammos_jax.pipeline` in this process, poses from poses.txt or
the bag's /odom; the runs alternate, `--repeats` times each, and the table gives the median.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "examples"))
SAMPLE = os.path.join(HERE, "..", "..", "shared", "data", "semantickitti-sample", "sequences", "00")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--sequence", default=SAMPLE)
  p.add_argument("--checkpoint", default=None, help="also time the pipeline with this checkpoint")
  p.add_argument("--repeats", type=int, default=1)
  args = p.parse_args(argv)
  import kitti_to_bag
  from streammos_jax.pipeline import bag, formats
  from streammos_jax.pipeline.__main__ import main as pipeline
  from streammos_jax.pipeline.source import open_folder
  tmp = tempfile.mkdtemp(prefix="bench_bag_")
  inputs = {"bin folder": args.sequence}
  with contextlib.redirect_stdout(io.StringIO()):
    for name, path, extra in (("ROS 1 .bag", os.path.join(tmp, "s.bag"), []),
                              ("ROS 2 sqlite3", os.path.join(tmp, "sqlite"), []),
                              ("ROS 2 MCAP", os.path.join(tmp, "mcap"), ["--mcap"])):
      assert kitti_to_bag.main([args.sequence, path, *extra]) == 0
      inputs[name] = path
  rows = []
  for name, path in inputs.items():
    t0 = time.perf_counter()
    rec = open_folder(path) if name == "bin folder" else bag.open_bag(path, "/points", "/odom")
    t1 = time.perf_counter()
    n = sum(s.shape[0] for s in rec.scans())
    t2 = time.perf_counter()
    rows.append({"input": name, "scans": len(rec), "points": n, "open_ms": 1e3 * (t1 - t0),
                 "read_ms_per_scan": 1e3 * (t2 - t1) / len(rec)})
  if args.checkpoint:
    runs: dict[str, list[dict]] = {k: [] for k in inputs}
    for r in range(args.repeats):
      for name, path in inputs.items():
        out = os.path.join(tmp, f"out_{len(runs[name])}_{name.replace(' ', '_')}")
        extra = [] if name == "bin folder" else ["--topic", "/points", "--poses-topic", "/odom"]
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
          assert pipeline([path, *extra, "--checkpoint", args.checkpoint, "--out", out, "--no-progress"]) == 0
        runs[name].append(json.load(open(os.path.join(out, "summary.json"))))
    for row in rows:
      got = runs[row["input"]]
      row["frames_per_s"] = float(np.median([s["frames_per_s"] for s in got]))
      row["frame_ms_median"] = float(np.median([s["timing_ms"]["frame_median"] for s in got]))
  cols = ["input", "scans", "points", "open_ms", "read_ms_per_scan"] + \
      (["frames_per_s", "frame_ms_median"] if args.checkpoint else [])
  print("| " + " | ".join(cols) + " |")
  print("|" + "---|" * len(cols))
  for row in rows:
    print("| " + " | ".join(f"{row[c]:.1f}" if isinstance(row[c], float) else str(row[c]) for c in cols) + " |")
  print(f"(bags in {tmp}; {os.cpu_count()} CPUs)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
