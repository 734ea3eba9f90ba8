"""The online call `seg(points, pose)` on real 124k-point scans: an earlier commit and this tree, side by side in one run.

    git worktree add /tmp/before 44136bf        # the code before the sensor-rate work
    python benchmarks/bench_segmenter.py --before /tmp/before --checkpoint ckpt_real   # ~3 min

Sides: `before` (the `--before` tree), `after` (this tree, the exact path) and `realtime` (this
tree, `Segmenter.from_checkpoint(..., realtime=True)`), each in its own process (PYTHONPATH = its
tree), all on the same checkpoint (VI labels: a stage-2 checkpoint). A run feeds the real
sample's scans 0-9 (sequence 00 of $STREAMMOS_SHARED/data/semantickitti-sample, ~124k points
each) one by one to a fresh Segmenter, as a driver would, reading each `.bin` first; the clock
runs around the read and the call. The first run compiles (or loads the compilation cache) and
is not counted; then `--repeats` runs per side, alternating sides so that drifts of the machine
hit all three. The table: per scan the minimum over the runs, then the median over scans 1-9
(scan 0 starts the sequence and is shown apart, from the timed runs), the Segmenter's own
network and voting medians, and the step's compilations. The VI labels of `before` and `after`
are compared (they must be identical) and those of `realtime` against `after` (share of points
that agree). Then, in the `after` process, scans no padding bucket was made for (1M points, an
empty scan, 50k NaN points) run through the same Segmenter, each twice, counting compilations.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

DRIVER = r'''
import hashlib, json, os, sys, time
ckpt, seq_dir, side, tree = sys.argv[1:5]
sys.meta_path[:] = [f for f in sys.meta_path if "editable" not in getattr(f, "__name__", type(f).__name__)]
sys.path.insert(0, tree)                 # this side's package, not the installed (editable) one
import importlib.util
import numpy as np
import streammos_jax
cfg_dir = os.path.join(tree, "configs")  # and its configs (an install maps them to streammos_jax.configs)
spec = importlib.util.spec_from_file_location("streammos_jax.configs", os.path.join(cfg_dir, "__init__.py"),
                                              submodule_search_locations=[cfg_dir])
sys.modules["streammos_jax.configs"] = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sys.modules["streammos_jax.configs"])
from streammos_jax.data import kitti_io
from streammos_jax.segment import Segmenter
from streammos_jax.segment.network import num_compilations
from streammos_jax.xla_options import enable_compilation_cache
enable_compilation_cache()
kw = ({"realtime": True} if side == "realtime" else {"input_voxel": float(side[6:])} if side.startswith("voxel=")
      else {"input_stride": int(side[7:])} if side.startswith("stride=") else {})
if side == "before":   # the checkpoint's config without the keys added since (the old schema refuses them)
  stages = sorted(d for d in os.listdir(ckpt) if d.startswith("stage") and os.path.exists(os.path.join(ckpt, d, "config.json")))
  saved = json.load(open(os.path.join(ckpt, stages[-1], "config.json")))
  for key in ("input_voxel", "input_stride"):
    saved.get("eval", {}).pop(key, None)
  kw["config_path"] = os.path.abspath("before_config.py")
  with open(kw["config_path"], "w") as f:
    f.write(f"import json, ml_collections\ndef get_config():\n  return ml_collections.ConfigDict(json.loads({json.dumps(saved)!r}))\n")
seg0 = Segmenter.from_checkpoint(ckpt, **kw)
step_fn = seg0.predictor.step_fn
poses = kitti_io.read_poses(seq_dir)
scans = kitti_io.list_scans(seq_dir)
sys.stdin.readline()
print(json.dumps({"package": streammos_jax.__file__, "variants": list(seg0.variants)}), flush=True)

def run():
  seg = Segmenter(seg0.config, seg0.predictor.variables, step_fn=step_fn)
  ms, labels = [], []
  for i in scans:
    t0 = time.perf_counter()
    pts = np.fromfile(kitti_io.scan_path(seq_dir, i), np.float32).reshape(-1, 4)
    out = seg(pts, poses[i])
    ms.append(1e3 * (time.perf_counter() - t0))
    labels.append(out["VI" if "VI" in out else "V"])
  t = seg.timing_ms()
  return ms, labels, t

for line in sys.stdin:
  if line.strip() == "bad":
    seg = Segmenter(seg0.config, seg0.predictor.variables, step_fn=step_fn)
    rows, rng = [], np.random.default_rng(0)
    big = lambda n: np.concatenate([rng.uniform(-40, 40, (n, 2)), rng.uniform(-3, 1, (n, 1)), rng.random((n, 1))], 1)
    cases = {"1M points": lambda: big(1_000_000).astype(np.float32),
             "empty": lambda: np.zeros((0, 4), np.float32), "50k NaN": lambda: np.full((50_000, 4), np.nan, np.float32)}
    for name, make in cases.items():
      seg.reset()   # each case its own sequence: its window holds no scan of the case before
      for k in range(2):
        before = num_compilations(step_fn)
        pts = make()
        t0 = time.perf_counter()
        out = seg(pts, np.eye(4))
        rows.append({"case": name, "call": k, "ms": 1e3 * (time.perf_counter() - t0),
                     "labels_per_point": all(x.shape == (len(pts),) for x in out.values()),
                     "new_compilations": num_compilations(step_fn) - before})
    print(json.dumps(rows), flush=True)
    continue
  ms, labels, t = run()
  print(json.dumps({"ms": ms, "network": t["network_median"], "voting": t["voting_median"],
                    "compiles": num_compilations(step_fn),
                    "labels": [hashlib.sha256(x.tobytes()).hexdigest()[:16] for x in labels],
                    "moving": [int((x == 2).sum()) for x in labels]}), flush=True)
  if side in ("after", "realtime"):
    np.save(os.path.join(os.environ["BENCH_TMP"], side + ".npy"), np.concatenate(labels))
'''


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--before", required=True, help="a checkout of the earlier commit (git worktree add)")
  ap.add_argument("--checkpoint", default="ckpt_real")
  ap.add_argument("--data", default=None, help="a sequence folder (default: the real sample's 00)")
  ap.add_argument("--repeats", type=int, default=3)
  ap.add_argument("--sides", default="before,after,realtime")
  ap.add_argument("--voxels", default="", help="more sides: eval.input_voxel values, e.g. 0.1,0.2")
  ap.add_argument("--strides", default="", help="more sides: eval.input_stride values, e.g. 2,3")
  args = ap.parse_args()
  shared = os.environ.get("STREAMMOS_SHARED", os.path.join(HERE, "..", "shared"))
  seq = args.data or os.path.join(shared, "data", "semantickitti-sample", "sequences", "00")
  for path, what in ((args.before, "--before"), (args.checkpoint, "--checkpoint"), (seq, "the scans")):
    if not os.path.isdir(path):
      sys.exit(f"error: {path}: {what} is not a folder")
  import tempfile
  tmp = tempfile.mkdtemp(prefix="bench_segmenter_")
  sides = (args.sides.split(",") + [f"voxel={v}" for v in args.voxels.split(",") if v]
           + [f"stride={k}" for k in args.strides.split(",") if k])
  trees = {side: os.path.abspath(args.before) if side == "before" else HERE for side in sides}
  procs = {}
  for side in sides:
    env = dict(os.environ, PYTHONPATH=trees[side], BENCH_TMP=tmp)
    procs[side] = subprocess.Popen([sys.executable, "-c", DRIVER, os.path.abspath(args.checkpoint), seq, side,
                                    trees[side]], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                   env=env, cwd=tmp)
  ask = lambda p, what: (p.stdin.write(what + "\n"), p.stdin.flush(), json.loads(p.stdout.readline()))[2]
  for side, p in procs.items():
    print(f"{side}: {ask(p, 'go')}", flush=True)
  runs = {s: [] for s in procs}
  first = {}
  for k in range(args.repeats + 1):   # run 0 compiles or loads the cache: not counted
    for side, p in procs.items():
      row = ask(p, "go")
      if k == 0:
        first[side] = row["ms"][0]
      else:
        runs[side].append(row)
  bad = ask(procs["after"], "bad") if "after" in procs else []
  for p in procs.values():
    p.stdin.close()
    p.wait()
  med = lambda xs: sorted(xs)[len(xs) // 2]
  print(f"\n{'side':<12}{'scans 1-9 median':>17}{'p90':>7}{'scan 0':>8}{'first call':>11}{'network':>9}"
        f"{'voting':>8}{'compiles':>9}{'scans/s':>8}")
  base = None
  for side, rows in runs.items():
    per_scan = [min(r["ms"][i] for r in rows) for i in range(len(rows[0]["ms"]))]
    rest = sorted(per_scan[1:])
    m = med(rest)
    base = base or m
    print(f"{side:<12}{m:>14.1f} ms{rest[int(0.9 * (len(rest) - 1) + 0.5)]:>7.1f}{per_scan[0]:>8.1f}"
          f"{first[side]:>11.0f}{med([r['network'] for r in rows]):>9.1f}{med([r['voting'] for r in rows]):>8.1f}"
          f"{rows[-1]['compiles']:>9d}{1e3 / m:>8.1f}   ({base / m:.2f}x)")
  if "before" in runs and "after" in runs:
    same = runs["before"][0]["labels"] == runs["after"][0]["labels"]
    print(f"labels (VI, else V), before against after: {'identical on every scan' if same else 'DIFFER'}")
  import numpy as np
  if os.path.exists(os.path.join(tmp, "realtime.npy")) and os.path.exists(os.path.join(tmp, "after.npy")):
    a, r = np.load(os.path.join(tmp, "after.npy")), np.load(os.path.join(tmp, "realtime.npy"))
    print(f"realtime against after: {100 * (a == r).mean():.2f} % of the points' labels agree; moving points "
          f"{int((a == 2).sum())} (after) / {int((r == 2).sum())} (realtime)")
  for row in bad:
    print(f"  {row['case']:<10} call {row['call']}: {row['ms']:8.1f} ms, one label per point: "
          f"{row['labels_per_point']}, new compilations: {row['new_compilations']}")
  print(f"{args.repeats} timed runs per side; first call: scan 0 of the untimed first run (compile or cache load); "
        f"load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
