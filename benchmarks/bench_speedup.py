"""Before / after: the network's streamed frame with the code of an earlier commit and of this tree.

    python benchmarks/bench_speedup.py                      # small and paper, before = 2af36df
    python benchmarks/bench_speedup.py --only small --repeats 20
    python benchmarks/bench_speedup.py --before <rev>       # any earlier commit

The earlier commit's package is unpacked with `git archive` into a temporary folder (needs the
git history, which a clone has). The frame: the small config on frame 8 of a simulated `small`
sequence (made here, 10 frames), the paper config on real KITTI 07 frame 8 of
../shared/data/semantickitti-mini (else a simulated `hdl64` frame). Each side builds the window
with its own data layer (the windows are checked identical), uses the same variables
(`init_variables` with key 0, head 2 on), its own jitted `evaluation.inference.make_eval_step`
and its own memory, carried from one call to the next as in a stream. Two parts are timed: the
network step and the host data layer (`dataset.window` as a stream meets the frame: frames 6
and 7 already read). Voting has its own before / after benchmark, benchmarks/bench_voting.py. Both versions load into one process (the earlier one renamed
`streammos_jax_before`) and their calls alternate, so that the machine's drifts hit both; a
side's figure is the minimum (and median) of its timed calls. The outputs of the two sides'
last calls are compared: largest |difference| over largest |value| of the motion and movable
probabilities and of the memory.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
REAL = os.path.join(ROOT, "..", "shared", "data", "semantickitti-mini")

def frame_source(name: str, tmp: str) -> tuple[str, str, str]:
  """(root, sequence, description) of the benchmark frame (frame 8 of the sequence)."""
  sys.path.insert(0, ROOT)
  if name == "paper" and os.path.isdir(os.path.join(REAL, "sequences", "07")):
    return REAL, "07", "real KITTI 07 frame 8"
  from streammos_jax.synthetic.simulate import generate
  preset = "small" if name == "small" else "hdl64"
  root = os.path.join(tmp, preset)
  generate(root, preset=preset, seed=0, frames=10, sequences=["04"], workers=1)
  return root, "04", f"simulator {preset} 04 frame 8"


def unpack(rev: str, dest: str) -> None:
  """Commit `rev`'s package and configs into `dest` as `streammos_jax_before` / `configs_before`.

  Read with `git archive` (a clone has the history) and renamed, with their imports, so that
  both versions load into one process.
  """
  try:
    archive = subprocess.run(["git", "-C", ROOT, "archive", rev, "streammos_jax", "configs"],
                             check=True, capture_output=True).stdout
  except subprocess.CalledProcessError as e:
    sys.exit(f"bench_speedup: cannot read commit {rev!r} ({e.stderr.decode().strip()[:200]}); "
             "needs a git clone with that commit")
  subprocess.run(["tar", "-x", "-C", dest], input=archive, check=True)
  os.rename(os.path.join(dest, "streammos_jax"), os.path.join(dest, "streammos_jax_before"))
  os.rename(os.path.join(dest, "configs"), os.path.join(dest, "configs_before"))
  pat = re.compile(r"\b(streammos_jax|configs)\b(?=[. ])")
  for d, _, files in os.walk(dest):
    for f in files:
      if f.endswith(".py"):
        path = os.path.join(d, f)
        with open(path) as fh:
          src = fh.read()
        src = "\n".join(pat.sub(lambda m: m.group(1) + "_before", line)
                        if re.match(r"\s*(from|import) ", line) else line for line in src.splitlines())
        with open(path, "w") as fh:
          fh.write(src + "\n")


def side(pkg: str, cfg_pkg: str, name: str, root: str, seq: str):
  """One version: (network call, host call, state) on its own variables, memory and dataset."""
  import importlib
  import jax
  cfg = importlib.import_module(f"{cfg_pkg}.{'small' if name == 'small' else 'streammos_v'}").get_config()
  cfg.model.head2 = True
  model = importlib.import_module(f"{pkg}.model.streammos")
  try:                                  # the step's home since the Segmenter, and before it
    inference = importlib.import_module(f"{pkg}.segment.network")
    flip = inference.flip_window
  except ModuleNotFoundError:
    inference = importlib.import_module(f"{pkg}.evaluation.inference")
    flip = inference._flip_window
  ds = importlib.import_module(f"{pkg}.data.dataset").SemanticKittiSequences(root, [seq], cfg)
  w = ds.window(seq, 8, mode="eval")
  window = flip(w, cfg, False)           # as evaluation feeds the network
  v = model.init_variables(cfg, jax.random.PRNGKey(0), window)
  variables = {"params": v["params"], "batch_stats": v.get("batch_stats", {})}
  state = {"memory": model.initial_memory(variables["params"], cfg, 1), "out": None,
           "window": window, "points": int(w["num_points"])}
  step = inference.make_eval_step(cfg)

  def network() -> float:
    t = time.perf_counter()
    motion, movable, mem = jax.block_until_ready(step(variables, state["memory"], window))
    dt = time.perf_counter() - t
    state["memory"], state["out"] = mem, (motion, movable, mem)
    return dt

  def host() -> float:                  # the data layer as a stream meets frame 8
    ds._cache.clear()
    ds.window(seq, 7, mode="eval")
    t = time.perf_counter()
    ds.window(seq, 8, mode="eval")
    return time.perf_counter() - t
  return network, host, state


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--before", default="2af36df", help="the earlier commit (default: before the CPU speed work on the model)")
  ap.add_argument("--only", choices=["small", "paper"], default=None)
  ap.add_argument("--repeats", type=int, default=10, help="timed calls per side (alternating)")
  a = ap.parse_args()
  import numpy as np
  tmp = tempfile.mkdtemp(prefix="bench_speedup_")
  try:
    unpack(a.before, tmp)
    sys.path.insert(0, tmp)
    print(f"before: commit {a.before}; after: this tree ({ROOT}); {os.cpu_count()} CPUs, load average "
          f"{os.getloadavg()[0]:.1f}")
    rows = []
    for name in ("small", "paper"):
      if a.only not in (None, name):
        continue
      root, seq, what = frame_source(name, tmp)
      sides = {"before": side("streammos_jax_before", "configs_before", name, root, seq),
               "after": side("streammos_jax", "configs", name, root, seq)}
      wb, wa = sides["before"][2]["window"], sides["after"][2]["window"]
      same_input = all(np.array_equal(np.asarray(wb[k]), np.asarray(wa[k])) for k in wb)
      for net, _, _ in sides.values():
        net()                             # compile (or load from the cache)
      times = {(k, part): [] for k in sides for part in ("net", "host")}
      for _ in range(a.repeats):          # alternate, so drifts of the machine hit both
        for k, (net, host, _) in sides.items():
          times[k, "net"].append(net())
          times[k, "host"].append(host())
      ob, oa = (sides[k][2]["out"] for k in ("before", "after"))
      diff = max(float(np.abs(np.asarray(x) - np.asarray(y)).max() / max(np.abs(np.asarray(y)).max(), 1e-12))
                 for x, y in zip(oa, ob))
      pts = sides["after"][2]["points"]
      pad = np.asarray(wa["valid_BxFxP"]).shape[-1]
      rows.append((name, f"{what} ({pts} points, padded to {pad})", times, diff, same_input))
    print("\nms per frame, min / median of the timed calls; host = dataset.window as a stream meets "
          "the frame (one scan read); output diff = largest |after - before| / largest |before| of the "
          "motion and movable probabilities and the memory")
    print("\n| config | frame | part | before | after | speed-up (min / median) | output diff | same window |")
    print("|---|---|---|---|---|---|---|---|")
    for name, what, t, diff, same in rows:
      for part, label in (("net", "network"), ("host", "host data layer")):
        b, f = t["before", part], t["after", part]
        tail = f"{diff:.1e} | {'yes' if same else 'NO'}" if part == "net" else " |"
        print(f"| {name} | {what} | {label} | {1e3 * min(b):.1f} / {1e3 * statistics.median(b):.1f} | "
              f"{1e3 * min(f):.1f} / {1e3 * statistics.median(f):.1f} | {min(b) / min(f):.2f}x / "
              f"{statistics.median(b) / statistics.median(f):.2f}x | {tail} |")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")
  finally:
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
  main()
