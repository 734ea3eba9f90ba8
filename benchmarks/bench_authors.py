"""One streamed frame of the authors' PyTorch StreamMOS against the paper config, same CPU, back to back.

Setup (once; their code is never copied into this repo, it is imported from --authors-src):

    python3 -m venv /work/torchenv
    /work/torchenv/bin/pip install --index-url https://download.pytorch.org/whl/cpu torch
    /work/torchenv/bin/pip install numpy pyyaml opencv-python-headless scipy pillow pytz
    # their release commit b5c890ab, from a mirror of github MinChoi0129/StreamMOS, file by file
    # (picture/SemanticKITTI.png is missing from the mirror and not needed; tools/authors_reference/README.md)
    G=<mirror git dir>; mkdir -p /work/authors_src
    git --git-dir=$G ls-tree -r b5c890ab | while read m t sha p; do mkdir -p "/work/authors_src/$(dirname "$p")"; \
      git --git-dir=$G cat-file blob $sha > "/work/authors_src/$p" || rm -f "/work/authors_src/$p"; done

Run (with the project's .venv python):

    python benchmarks/bench_authors.py --torch-python /work/torchenv/bin/python --authors-src /work/authors_src

What is timed. Both networks carry the parity weights (../shared/reference/authors-parity/
state_dict_stage1.npz; ours through streammos_jax.convert_torch) and see the same points: the
window of frame t (frames t, t-1, t-2 of semantickitti-sample sequence 00, moved into frame t and
cropped by our `eval_window` with the paper config), either a fixed subsample of 20,000 points per
frame (seed 0, no padding) or every point of the crop padded to --large-pad points per frame
(default 160,000: their Val.frame_point_num and our data.eval_points bucket; 0: the stream's largest
frame; ours zero-padded with valid False, theirs with their val padding x = y = intensity = -1000,
z = -4000). Their point
features come from their own `DataloadVal.form_batch`. No test-time augmentation (batch 1).

- theirs: `AttNet.infer(batch, i, query_embed_store)` of models/StreamMOS.py (eval mode,
  torch.no_grad, torch.set_num_threads(2)), batch pcds_xyzi (1,1,3,7,N,1), pcds_coord
  (1,1,3,N,3,1), pcds_sphere_coord (1,1,3,N,2,1); their two CUDA extensions replaced by
  tools/authors_reference/torch_ext.py;
- ours: `segment.network.make_eval_step(paper config)(variables, memory, batch)` to
  block_until_ready (XLA's default threads), inputs already on the device.

The stream runs windows t = 2..9 in order and wraps around to t = 4 (the memory is carried across
the wrap too, as their val carries it across sequences). The first two calls (t = 2 with no memory,
t = 3, the first with memory; ours compiles there) are warm-up; each timed call is the next frame
with the memory of the call before. The two sides are two processes driven one timed frame at a
time, alternately (the first side swaps every repeat), so machine drift hits both.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHARED = os.environ.get("STREAMMOS_SHARED") or os.path.join(os.path.dirname(REPO), "shared")   # config/paths.py
SEQ_DIR = os.path.join(SHARED, "data", "semantickitti-sample", "sequences", "00")
WEIGHTS = os.path.join(SHARED, "reference", "authors-parity", "state_dict_stage1.npz")
FRAMES = list(range(2, 10))   # current frames of the stream; 2 and 3 warm up
WARMUP = 2

THEIRS = r'''
import json, os, sys, time
authors_src, weights, data, threads = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
sys.path.insert(0, sys.argv[5])                       # tools/authors_reference
import numpy as np
import make_train_golden as mtg
torch = mtg.setup_environment(authors_src, threads)   # stand-in extensions, shims, their sys.path
import importlib
os.chdir(authors_src)
pGen, pDataset, pModel, pOpt = importlib.import_module("config.StreamMOS").get_config()
ds_mod = importlib.import_module("datasets.data_StreamMOS")
net, _ = mtg.build_model(torch, 1, pModel, weights, 0)
net.eval()
ds = ds_mod.DataloadVal.__new__(ds_mod.DataloadVal)   # their form_batch without their file list
ds.config, ds.Voxel = pDataset.Val, pDataset.Val.Voxel
z = np.load(data)
batches, mem = {}, {}
for key in z.files:
  if key.startswith("raw/"):
    pts = z[key]                                      # (F, N, 4), their padding already in
    xyzi, coord, sphere = ds.form_batch(pts.reshape(-1, 4).copy())
    batches[key[4:]] = {"pcds_xyzi": xyzi[None, None], "pcds_coord": coord[None, None],
                        "pcds_sphere_coord": sphere[None, None]}
print("BENCH " + json.dumps({"torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
for line in sys.stdin:
  size, t, i = line.split()
  b = batches[f"{size}/{t}"]
  with torch.no_grad():
    t0 = time.perf_counter()
    pred, _, _, _, store = net.infer(b, int(i), mem.get(size))
    ms = 1e3 * (time.perf_counter() - t0)
  mem[size] = store
  print("BENCH " + json.dumps({"ms": ms, "shape": list(b["pcds_xyzi"].shape), "finite": bool(torch.isfinite(pred).all())}), flush=True)
'''

OURS = r'''
import json, sys, time
weights, data = sys.argv[1], sys.argv[2]
import jax, numpy as np
from streammos_jax.configs import streammos_v
from streammos_jax.convert_torch import convert, load_state_dict
from streammos_jax.model.streammos import initial_memory
from streammos_jax.segment.network import make_eval_step
config = streammos_v.get_config()
variables, _ = convert(load_state_dict(weights), config, stage=1)
step = make_eval_step(config)
z = np.load(data)
batches, mem = {}, {}
for key in z.files:
  if key.startswith("ours/") and key.endswith("/feats"):
    k = key[5:-6]
    batches[k] = jax.device_put({"feats_BxFxPx7": z[key][None], "valid_BxFxP": z[f"ours/{k}/valid"][None],
                                 "coords_BxFxPx4": z[f"ours/{k}/coords"][None]})
print("BENCH " + json.dumps({"jax": jax.__version__, "devices": str(jax.devices())}), flush=True)
for line in sys.stdin:
  size, t, i = line.split()
  b = batches[f"{size}/{t}"]
  if size not in mem:
    mem[size] = initial_memory(variables["params"], config, 1)
  t0 = time.perf_counter()
  motion, _, new_mem = step(variables, mem[size], b)
  jax.block_until_ready((motion, new_mem))
  ms = 1e3 * (time.perf_counter() - t0)
  mem[size] = new_mem
  print("BENCH " + json.dumps({"ms": ms, "shape": list(b["feats_BxFxPx7"].shape), "finite": bool(np.isfinite(np.asarray(motion)).all())}), flush=True)
'''


def their_padding(xyzi_Mx4: np.ndarray, n: int) -> np.ndarray:
  """Their val padding (DataloadVal.__getitem__): rows of -1000, z = -4000, up to n points."""
  pad = n - xyzi_Mx4.shape[0]
  if pad < 0:
    raise SystemExit(f"error: a frame holds {xyzi_Mx4.shape[0]} points, more than --large-pad {n}")
  out = np.full((n, 4), -1000.0, np.float32)
  out[:xyzi_Mx4.shape[0]] = xyzi_Mx4
  out[xyzi_Mx4.shape[0]:, 2] = -4000.0
  return out


def build_windows(small: int, large_pad: int) -> tuple[dict[str, np.ndarray], dict[str, str]]:
  """Both sides' inputs for every streamed frame and size: {npz key: array}, {size: its label}."""
  sys.path.insert(0, REPO)
  from streammos_jax.configs import streammos_v
  from streammos_jax.data import kitti_io
  from streammos_jax.data.window import eval_window, scan_frame
  config = streammos_v.get_config()
  poses = kitti_io.read_poses(SEQ_DIR)
  scans = {i: scan_frame(kitti_io.read_scan(kitti_io.scan_path(SEQ_DIR, i)), poses[i]) for i in range(10)}
  windows = {t: [scans[t], scans[t - 1], scans[t - 2]] for t in FRAMES}
  counts = {t: [int(c) for c in eval_window(w, config)["valid_FxP"].sum(1)] for t, w in windows.items()}
  real = [c for cs in counts.values() for c in cs]
  pad = large_pad or max(real)           # 0: the largest frame of the stream
  if pad < max(real):
    raise SystemExit(f"error: --large-pad {pad} is below the {max(real)} points of the largest frame")
  out: dict[str, np.ndarray] = {}
  for t, frames in windows.items():
    w = eval_window(frames, config, pad_to=pad)
    feats, coords, valid = w["feats_FxPx7"], w["coords_FxPx4"], w["valid_FxP"]
    rng = np.random.default_rng(0)
    idx = [np.sort(rng.choice(c, small, replace=False)) for c in counts[t]]   # a fixed subsample
    sub = lambda a: np.stack([a[n, i] for n, i in enumerate(idx)])
    for size, f, c, v in ((str(small), sub(feats), sub(coords), sub(valid)), ("large", feats, coords, valid)):
      out[f"ours/{size}/{t}/feats"], out[f"ours/{size}/{t}/coords"], out[f"ours/{size}/{t}/valid"] = f, c, v
      out[f"raw/{size}/{t}"] = np.stack([their_padding(f[k, v[k], :4], f.shape[1]) for k in range(len(f))])
  return out, {str(small): f"{small:,}", "large": f"{min(real):,}-{max(real):,} pad {pad:,}"}


def start(name: str, cmd: list[str], env: dict[str, str]) -> tuple[subprocess.Popen, dict]:
  """A side's process, after it has loaded its model and inputs (its first line: versions)."""
  p = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=REPO)
  line = read(p)
  if line is None:
    raise SystemExit(f"error: the {name} side exited during setup (rc {p.wait()}); its stderr is above")
  return p, json.loads(line)


def read(p: subprocess.Popen) -> str | None:
  """The side's next protocol line (their code prints too: other lines are skipped); None at EOF."""
  for line in p.stdout:
    if line.startswith("BENCH "):
      return line[len("BENCH "):]
  return None


def call(name: str, p: subprocess.Popen, size: str, t: int, i: int) -> dict:
  """One streamed frame on one side: its row {'ms', 'shape', 'finite'}."""
  p.stdin.write(f"{size} {t} {i}\n")
  p.stdin.flush()
  line = read(p)
  if line is None:
    raise SystemExit(f"error: the {name} side died during frame {t} of size {size} (rc {p.wait()})")
  return json.loads(line)


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--torch-python", default="/work/torchenv/bin/python", help="python of a venv with torch")
  ap.add_argument("--authors-src", default="/work/authors_src", help="their code at b5c890ab")
  ap.add_argument("--weights", default=WEIGHTS)
  ap.add_argument("--repeats", type=int, default=10, help="timed frames per side and size")
  ap.add_argument("--points", type=int, default=20_000, help="the small size (points per frame)")
  ap.add_argument("--large-pad", type=int, default=160_000, help="points per frame of the large size (0: its largest frame)")
  ap.add_argument("--threads", type=int, default=2, help="torch.set_num_threads on their side")
  args = ap.parse_args()
  if not os.access(args.torch_python, os.X_OK):
    raise SystemExit(f"error: --torch-python {args.torch_python} not found (set up /work/torchenv: see the docstring)")
  if subprocess.run([args.torch_python, "-c", "import torch"], capture_output=True).returncode:
    raise SystemExit(f"error: {args.torch_python} cannot import torch")
  if not os.path.isfile(os.path.join(args.authors_src, "models", "StreamMOS.py")):
    raise SystemExit(f"error: --authors-src {args.authors_src} holds no models/StreamMOS.py (their code at b5c890ab)")
  for path in (args.weights, os.path.join(SEQ_DIR, "poses.txt")):
    if not os.path.isfile(path):
      raise SystemExit(f"error: {path} not found (../shared absent)")
  arrays, info = build_windows(args.points, args.large_pad)
  with tempfile.TemporaryDirectory(prefix="bench_authors_") as tmp:
    data = os.path.join(tmp, "windows.npz")
    np.savez(data, **arrays)
    del arrays
    env = dict(os.environ, PYTHONPATH=REPO)
    env.setdefault("STREAMMOS_SHARED", SHARED)
    tools = os.path.join(REPO, "tools", "authors_reference")
    sides = {}
    sides["authors"] = start("authors", [args.torch_python, "-c", THEIRS, os.path.abspath(args.authors_src), args.weights,
                              data, str(args.threads), tools], env)
    sides["ours"] = start("ours", [sys.executable, "-c", OURS, args.weights, data], env)
    for name, (_, meta) in sides.items():
      print(f"{name}: {meta}", flush=True)
    rows = {}
    for size in (f"{args.points}", "large"):
      ms = {name: [] for name in sides}
      for k in range(WARMUP + args.repeats):
        t = FRAMES[k] if k < len(FRAMES) else FRAMES[WARMUP + (k - WARMUP) % (len(FRAMES) - WARMUP)]
        order = list(sides) if k % 2 == 0 else list(sides)[::-1]
        for name in order:
          r = call(name, sides[name][0], size, t, k)
          if not r["finite"]:
            raise SystemExit(f"error: {name}: non-finite output at frame {t}, size {size}")
          if k >= WARMUP:
            ms[name].append(r["ms"])
      rows[size] = ms
      print(f"size {info[size]}: authors {['%.0f' % x for x in ms['authors']]}, ours {['%.0f' % x for x in ms['ours']]}",
            flush=True)
    for p, _ in sides.values():
      p.stdin.close()
      p.wait()
  med = lambda xs: float(np.median(xs))
  print(f"\n{'points per frame':<36}{'authors min':>12}{'median':>9}{'ours min':>10}{'median':>9}{'authors/ours':>14}")
  for size, ms in rows.items():
    a, o = ms["authors"], ms["ours"]
    print(f"{info[size]:<36}{min(a):>12.0f}{med(a):>9.0f}{min(o):>10.0f}{med(o):>9.0f}"
          f"{med(a) / med(o):>9.2f} med {min(a) / min(o):.2f} min")
  print(f"ms per streamed frame (memory carried), {args.repeats} timed frames per side and size, alternating")


if __name__ == "__main__":
  main()
