"""Where a frame's time goes: the network's parts, the data layer on the host, and voting.

    python benchmarks/bench_breakdown.py                  # small (32k points) and paper (160k) configs
    python benchmarks/bench_breakdown.py --only small     # or --only paper
    python benchmarks/bench_breakdown.py --repeats 3 --profile-runs 2
    python benchmarks/bench_breakdown.py --only small --micro   # + the micro-benchmarks of docs/SPEED.md
    python benchmarks/bench_breakdown.py --cpu-library xla_default   # XLA:CPU's own library choice
    python benchmarks/bench_breakdown.py --only kitti_real --stream [--checkpoint ckpt_real]   # real scale

Per config (B = 1, head 2 on, one streamed frame):
- network: the jitted eval step (evaluation.inference.make_eval_step, random init) on the window
  the data layer builds for a frame (simulator `small` for the small config; a real KITTI scan of
  ../shared/data/semantickitti-mini for the paper config when present, else the simulator's
  `hdl64`), min over `--repeats`. Its parts come from an XLA profile of `--profile-runs` more
  runs (jax.profiler): every executed HLO op is charged to a part by the Python call stack that
  XLA keeps for it (HLO metadata stack frames): scatter_to_grid -> scatter (P2B / P2R),
  gather_from_grid -> gather (B2P / R2P), TemporalFusion -> deformable attention, PointEncoder ->
  point MLPs, ConvStage -> convolutions (MVE 1, MVE 2, layer 3), decoder / aux heads / resize /
  PointHead -> decoder + heads, the rest (coordinates, softmax, copies) -> other. Part times are
  the profile's op times scaled to the measured step; GFLOP are the multiply-adds of the part's
  convolutions and dots (2 flops each, parsed from the optimised HLO; elementwise work not
  counted), and XLA's own cost analysis of the whole step is printed for reference. A fusion is
  charged to the part of its biggest dot / convolution (XLA:CPU fuses a point head's three Dense
  layers with the softmax after it); metadata-less batched dots are bilinear_gather's einsum.
- host: dataset.window (reading the scans, moving the past frames, cropping, point features,
  padding), frame cache cleared, min over repeats; and the same window as a stream meets it
  (frames 6 and 7 already read for the previous window: one scan read).
- voting: memory.get + voxel_vote + instance_vote with M = 8 memory frames (noisy-truth
  predictions as in bench_voting.py), min over repeats.
`kitti_real` is the small network at real scale (a real KITTI scan of mini 07, cropped to +-32 m).
`--stream` adds the Segmenter's per-scan phases on the real sample's 124k-point scans 1-9
(`stream_breakdown`): reading, the host window, dispatch, the network, the outputs back to the host,
voting, and the same scans through `seg(points, pose)` and `seg.stream(frames)`.
"""
from __future__ import annotations

import argparse
import collections
import copy
import glob
import gzip
import json
import os
import re
import shutil
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "benchmarks"))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import kitti_real, small, streammos_v  # noqa: E402

SHARED = os.environ.get("STREAMMOS_SHARED") or os.path.join(ROOT, "..", "shared")
REAL = os.path.join(SHARED, "data", "semantickitti-mini")
SAMPLE = os.path.join(SHARED, "data", "semantickitti-sample")
CONFIGS = {"small": small.get_config, "paper": streammos_v.get_config, "kitti_real": kitti_real.get_config}
PARTS = ("point MLPs (encoder)", "scatter (P2B / P2R)", "gather (B2P / R2P)", "convolutions (MVE, layer 3)",
         "deformable attention", "decoder + heads", "other (coords, softmax, copies)")


# ----------------------------------------------------------------------------- HLO parsing

_INSTR = re.compile(r"^\s*(?:ROOT )?%(\S+) = (\([^=]*?\)|\S+) ([\w-]+)\((.*)$")
_SHAPE = re.compile(r"^[a-z]+\d*\[([\d,]*)\]")


def _dims(shape: str) -> list[int]:
  m = _SHAPE.match(shape)
  return [int(d) for d in m.group(1).split(",") if d] if m else []


def _prod(xs) -> int:
  out = 1
  for x in xs:
    out *= x
  return out


def parse_hlo(txt: str):
  """({instruction: (computation, opcode, shape, rest, stack_frame_id)}, {computation: [names]},
  stack-frame id -> list of function names, innermost first)."""
  tables: dict[str, dict[int, str]] = {k: {} for k in ("FileNames", "FunctionNames", "FileLocations", "StackFrames")}
  instrs, comps, section, comp = {}, collections.defaultdict(list), None, None
  for line in txt.splitlines():
    s = line.strip()
    if s in tables:
      section = s
      continue
    if section:
      if s and s[0].isdigit():
        k, v = s.split(" ", 1)
        tables[section][int(k)] = v
        continue
      section = None
    if s.endswith("{") and "(" in s and not s.startswith("%") or (s.startswith("%") and s.endswith("{") and " = " not in s):
      comp = s.split()[1 if s.startswith("ENTRY") else 0].lstrip("%")
      continue
    m = _INSTR.match(line)
    if m and comp:
      name, shape, op, rest = m.groups()
      sf = re.search(r"stack_frame_id=(\d+)", rest)
      instrs[name] = (comp, op, shape, rest, int(sf.group(1)) if sf else 0)
      comps[comp].append(name)
  fn = {k: v.strip('"') for k, v in tables["FunctionNames"].items()}
  loc = {k: int(re.search(r"function_name_id=(\d+)", v).group(1)) for k, v in tables["FileLocations"].items()}
  frames = {k: (int(re.search(r"file_location_id=(\d+)", v).group(1)), int(re.search(r"parent_frame_id=(\d+)", v).group(1)))
            for k, v in tables["StackFrames"].items()}

  def chain(fid: int) -> list[str]:
    out, seen = [], set()
    while fid in frames and fid not in seen:   # parent ids count from 1 over 0-based frames
      seen.add(fid)
      l, parent = frames[fid]
      out.append(fn.get(loc.get(l, 0), "?"))
      fid = parent - 1
    return out
  return instrs, comps, chain


def _flops(name: str, instrs, comps) -> float:
  """2 x multiply-adds of a convolution / dot, or of those inside a fusion."""
  comp, op, shape, rest, _ = instrs[name]
  if op == "fusion":
    called = re.search(r"calls=%([\w.-]+)", rest)
    return sum(_flops(n, instrs, comps) for n in comps.get(called.group(1), [])) if called else 0.0
  operands = re.findall(r"%([\w.-]+)", rest.split(")", 1)[0])
  if op == "convolution" and len(operands) >= 2 and operands[1] in instrs:
    kernel = _dims(instrs[operands[1]][2])
    labels = re.search(r"dim_labels=\w+_(\w+)->", rest)
    o = labels.group(1).index("o") if labels else len(kernel) - 1
    return 2.0 * _prod(_dims(shape)) * _prod(k for i, k in enumerate(kernel) if i != o)
  if op == "dot" and operands and operands[0] in instrs:
    lhs = _dims(instrs[operands[0]][2])
    contract = re.search(r"lhs_contracting_dims=\{([\d,]*)\}", rest)
    k = _prod(lhs[int(i)] for i in contract.group(1).split(",") if i) if contract else 1
    return 2.0 * _prod(_dims(shape)) * k
  return 0.0


def _op_name(rest: str) -> str:
  m = re.search(r'op_name="([^"]*)"', rest)
  return m.group(1) if m else ""


def part_of(stack: list[str], op_name: str) -> str:
  s = set(stack)
  if "TemporalFusion.__call__" in s:
    return "deformable attention"
  if s & {"scatter_to_grid", "scatter_max", "scatter_frames_to_grid"}:
    return "scatter (P2B / P2R)"
  if s & {"gather_from_grid", "bilinear_gather"}:
    return "gather (B2P / R2P)"
  if "PointEncoder.__call__" in s:
    return "point MLPs (encoder)"
  if "ConvStage.__call__" in s:
    return "convolutions (MVE, layer 3)"
  if s & {"PointHead.__call__", "resize_align_corners"} or re.search(r"/(decoder|aux_)", op_name):
    return "decoder + heads"
  return "other (coords, softmax, copies)"


def profile_parts(step, args, runs: int) -> tuple[dict, dict, float]:
  """({part: op seconds}, {part: flops}, XLA cost-analysis flops) of a jitted step."""
  compiled = step.lower(*args).compile()
  instrs, comps, chain = parse_hlo(compiled.as_text())
  ca = compiled.cost_analysis()
  ca = ca[0] if isinstance(ca, (list, tuple)) else ca
  tmp = tempfile.mkdtemp(prefix="bench_breakdown_")
  try:
    with jax.profiler.trace(tmp, create_perfetto_trace=True):
      for _ in range(runs):
        jax.block_until_ready(step(*args))
    events = json.load(gzip.open(glob.glob(os.path.join(tmp, "**", "*.json.gz"), recursive=True)[0]))["traceEvents"]
  finally:
    shutil.rmtree(tmp, ignore_errors=True)

  def part(name: str) -> str:
    """A fusion goes to the part of its biggest convolution / dot (XLA:CPU fuses a point head's
    three Dense layers with the softmax after it), else to the part of its root's stack."""
    comp, op, shape, rest, sf = instrs[name]
    if op == "fusion":
      called = re.search(r"calls=%([\w.-]+)", rest)
      inner = [(_flops(n, instrs, comps), n) for n in comps.get(called.group(1), [])] if called else []
      inner = [x for x in inner if x[0] > 0]
      if inner:
        return part(max(inner)[1])
    op_name = _op_name(rest)
    if op == "dot" and not op_name and "lhs_batch_dims" in rest:
      return "gather (B2P / R2P)"   # bilinear_gather's per-point einsum reaches XLA without metadata
    return part_of(chain(sf), op_name)

  secs, flops, per_op = collections.Counter(), collections.Counter(), collections.Counter()
  for e in events:
    name = e.get("name", "")
    if e.get("ph") == "X" and name in instrs:
      secs[part(name)] += e.get("dur", 0) * 1e-6 / runs
      per_op[name] += e.get("dur", 0) * 1e-6 / runs
  for name in per_op:
    flops[part(name)] += _flops(name, instrs, comps)
  if os.environ.get("BREAKDOWN_TOP"):   # debugging aid: the slowest ops with their part and stack
    for name, t in per_op.most_common(int(os.environ["BREAKDOWN_TOP"])):
      comp, op, shape, rest, sf = instrs[name]
      op_name = _op_name(rest)
      print(f"  {1e3 * t:8.2f} ms {name} {shape[:40]} [{part(name)}] {op_name[-60:]} <- "
            f"{' < '.join(chain(sf)[:4])}")
  return dict(secs), dict(flops), float(ca.get("flops", float("nan")))


# ----------------------------------------------------------------------------- the frame

def _frames_source(cfg_name: str, tmp: str):
  """(root, seq, voting blobs) of the frames: simulator small, real KITTI 07 or simulator hdl64."""
  from streammos_jax.synthetic.simulate import generate
  if cfg_name in ("paper", "kitti_real") and os.path.isdir(os.path.join(REAL, "sequences", "07")):
    return REAL, "07", 0, "real KITTI 07 (mini), frame 8"
  preset = "small" if cfg_name == "small" else "hdl64"
  root = os.path.join(tmp, preset)
  generate(root, preset=preset, seed=0, frames=10, sequences=["04"], workers=1)
  return root, "04", 3, f"simulator {preset}, sequence 04 frame 8"


def _min_time(fn, repeats: int) -> float:
  ts = []
  for _ in range(repeats):
    t0 = time.perf_counter()
    fn()
    ts.append(time.perf_counter() - t0)
  return min(ts)


def breakdown(cfg_name: str, repeats: int, profile_runs: int, tmp: str, cpu_library: str = "eigen") -> dict:
  import bench_voting as bv
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.voting import long_term as voting
  from streammos_jax.segment.network import flip_window as _flip_window, make_eval_step
  from streammos_jax.model import streammos as model
  cfg = CONFIGS[cfg_name]()
  cfg.model.head2 = True
  cfg.cpu_library = cpu_library
  root, seq, blobs, what = _frames_source(cfg_name, tmp)
  ds = SemanticKittiSequences(root, [seq], cfg)

  def window():
    ds._cache.clear()
    return ds.window(seq, 8, mode="eval")

  def streamed_window():   # as in a stream: frames 6 and 7 are in the frame cache already
    ds._cache.clear()
    ds.window(seq, 7, mode="eval")
    t0 = time.perf_counter()
    ds.window(seq, 8, mode="eval")
    return time.perf_counter() - t0
  host_s = _min_time(window, repeats)
  host_stream_s = min(streamed_window() for _ in range(repeats))
  w = window()
  win = _flip_window(w, cfg, False)
  v = jax.jit(lambda r: model.init_variables(cfg, r, win))(jax.random.PRNGKey(0))
  variables = {"params": v["params"], "batch_stats": v.get("batch_stats", {})}
  memory = model.initial_memory(variables["params"], cfg, 1)
  step = make_eval_step(cfg)
  args = (variables, memory, win)
  t0 = time.perf_counter()
  jax.block_until_ready(step(*args))
  compile_s = time.perf_counter() - t0
  net_s = _min_time(lambda: jax.block_until_ready(step(*args)), repeats)
  secs, flops, xla_flops = profile_parts(step, args, profile_runs)
  # Voting on the same frame, M = 8 (noisy-truth predictions of frames 0-8).
  frames = bv._frames(root, seq, 9, cfg, blobs)
  mem = voting.LongTermMemory(cfg.eval.vote_frames)
  for f in frames[:8]:
    bv._refine(voting, mem, f, cfg, instance=False)
  copies = [copy.deepcopy(mem) for _ in range(repeats)]
  vote_s = _min_time(lambda: bv._refine(voting, copies.pop(), frames[8], cfg, True), repeats)
  return {"config": cfg_name, "what": what, "points": int(np.asarray(w["valid_FxP"]).shape[-1]),
          "scan_points": int(w["num_points"]), "net_s": net_s, "compile_s": compile_s, "host_s": host_s,
          "host_stream_s": host_stream_s, "cpu_library": cpu_library,
          "vote_s": vote_s, "secs": secs, "flops": flops, "xla_flops": xla_flops}


def report(r: dict) -> None:
  total_op = sum(r["secs"].values()) or float("nan")
  # Threads overlap (op time > step: scale down to the step). With XLA:CPU's Eigen kernels
  # (cpu_library 'eigen') convolutions and dots finish on Eigen's pool after their traced thunk
  # returns, so op time < step: the rest is shown as its own row, not spread over the parts.
  scale = min(1.0, r["net_s"] / total_op)
  unattributed = max(0.0, r["net_s"] - total_op)
  frame = r["net_s"] + r["host_s"] + r["vote_s"]
  print(f"\n{r['config']} config: {r['what']}, scan {r['scan_points']} points, window padded to "
        f"{r['points']} per frame; cpu_library {r['cpu_library']}; network step {1e3 * r['net_s']:.0f} ms (min; first call, compile or "
        f"cache load, {r['compile_s']:.0f} s), profiled op time {1e3 * total_op:.0f} ms; XLA cost analysis "
        f"{r['xla_flops'] / 1e9:.1f} GFLOP")
  print(f"| {'part':34s} | {'ms':>8s} | {'% frame':>7s} | {'GFLOP':>7s} | {'GFLOP/s':>7s} |")
  print(f"|{'-' * 36}|{'-' * 10}|{'-' * 9}|{'-' * 9}|{'-' * 9}|")
  for part in PARTS:
    s = r["secs"].get(part, 0.0) * scale
    fl = r["flops"].get(part, 0.0)
    rate = f"{fl / s / 1e9:7.1f}" if s > 0 and fl > 0 and not unattributed else f"{'-':>7s}"
    print(f"| {part:34s} | {1e3 * s:8.1f} | {100 * s / frame:6.1f}% | {fl / 1e9:7.2f} | {rate} |")
  if unattributed > 0:
    print(f"| {'not in the trace (Eigen conv / dot)':34s} | {1e3 * unattributed:8.1f} | "
          f"{100 * unattributed / frame:6.1f}% | {'-':>7s} | {'-':>7s} |")
  print(f"| {'network, total':34s} | {1e3 * r['net_s']:8.1f} | {100 * r['net_s'] / frame:6.1f}% | "
        f"{sum(r['flops'].values()) / 1e9:7.2f} | {sum(r['flops'].values()) / r['net_s'] / 1e9:7.1f} |")
  print(f"| {'host: data layer (dataset.window)':34s} | {1e3 * r['host_s']:8.1f} | {100 * r['host_s'] / frame:6.1f}% | "
        f"{'-':>7s} | {'-':>7s} |")
  print(f"| {'  (same, frames 6-7 cached: stream)':34s} | {1e3 * r['host_stream_s']:8.1f} | "
        f"{'':>7s} | {'-':>7s} | {'-':>7s} |")
  print(f"| {'voting (get + VBV + IBV, M = 8)':34s} | {1e3 * r['vote_s']:8.1f} | {100 * r['vote_s'] / frame:6.1f}% | "
        f"{'-':>7s} | {'-':>7s} |")
  print(f"| {'frame':34s} | {1e3 * frame:8.1f} | {100.0:6.1f}% | {'':>7s} | {'':>7s} |")


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--only", choices=sorted(CONFIGS), default=None,
                  help="one config (default: small and paper; kitti_real: the small network at real scale)")
  ap.add_argument("--stream", action="store_true",
                  help="also the Segmenter's per-scan phases on the real sample (scans 1-9, 124k points)")
  ap.add_argument("--checkpoint", default=None, help="--stream: a trained workdir (default: random init)")
  ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                  help="--stream: config overrides, e.g. eval.input_voxel=0.2 (the realtime preset)")
  ap.add_argument("--repeats", type=int, default=2)
  ap.add_argument("--profile-runs", type=int, default=1)
  ap.add_argument("--cpu-library", default="eigen", help="config.cpu_library (xla_options.py)")
  ap.add_argument("--micro", action="store_true", help="also the micro-benchmarks of docs/SPEED.md")
  a = ap.parse_args()
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()   # a rerun loads the compiled steps
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPUs, load average "
        f"{os.getloadavg()[0]:.1f}")
  tmp = tempfile.mkdtemp(prefix="bench_breakdown_data_")
  try:
    for name in ("small", "paper", "kitti_real"):
      if a.only == name or (a.only is None and name != "kitti_real"):
        report(breakdown(name, a.repeats, a.profile_runs, tmp, a.cpu_library))
    if a.stream:
      stream_report(stream_breakdown(a.only or "kitti_real", a.checkpoint, a.repeats, a.cpu_library, a.set))
    if a.micro:
      for i, n in enumerate((32768,) if a.only == "small" else (160000,) if a.only == "paper" else (32768, 160000)):
        micro(n, convs=i == 0)
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  print(f"\nload average at the end {os.getloadavg()[0]:.1f}")



# ----------------------------------------------------------------------------- the stream

STREAM_PHASES = ("read the scan (.bin)", "host: window (history, crop, features, pad)",
                 "dispatch (arguments to the device, launch)", "network (until the outputs are ready)",
                 "outputs to the host, labels per point", "voting (get + VBV + IBV + push)")


def stream_breakdown(cfg_name: str, checkpoint: str | None, repeats: int, cpu_library: str,
                     overrides: list[str] = ()) -> dict:
  """The Segmenter's work per scan over the real sample's scans 1-9 (scan 0 compiles), phase by
  phase as `Segmenter.__call__` runs them, and the same scans through `seg(points, pose)` and
  `seg.stream(frames)` (what is left over is Python overhead and, in the stream, the overlap of
  the next scan's host work and network with this scan's voting). Min over `repeats` per scan,
  then the median over the scans."""
  from streammos_jax.checkpoint.loading import load_model
  from streammos_jax.data import kitti_io
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.model import streammos as model
  from streammos_jax.segment import Segmenter
  from streammos_jax.segment.network import num_compilations
  seq = kitti_io.sequence_dir(SAMPLE, "00")
  if checkpoint:
    cfg, variables, _, _ = load_model(checkpoint)
    what = f"checkpoint {checkpoint}"
  else:
    cfg = CONFIGS[cfg_name]()
    cfg.model.head2 = True
    what = f"config {cfg_name}, random init (voting time depends on the labels: use --checkpoint)"
  cfg.cpu_library = cpu_library
  if overrides:
    from streammos_jax.config import apply_overrides
    apply_overrides(cfg, list(overrides))
    what += f"; {', '.join(overrides)}"
  poses = kitti_io.read_poses(seq)
  scans = kitti_io.list_scans(seq)
  if not checkpoint:
    v = jax.jit(lambda r: model.init_variables(cfg, r, model.example_window(cfg)))(jax.random.PRNGKey(0))
    variables = {"params": v["params"], "batch_stats": v.get("batch_stats", {})}
  phases = collections.defaultdict(lambda: collections.defaultdict(lambda: float("inf")))
  call_ms = collections.defaultdict(lambda: float("inf"))
  stream_ms = float("inf")
  compile_s, points, pads = 0.0, [], set()
  seg = None
  for rep in range(repeats):
    seg = Segmenter(cfg, variables, tta=False)
    for i in scans:
      t0 = time.perf_counter()
      pts = kitti_io.read_scan(kitti_io.scan_path(seq, i))
      t1 = time.perf_counter()
      prep = seg._prepare(pts, poses[i])
      t2 = time.perf_counter()
      handle = seg.predictor.dispatch(prep[0])
      t3 = time.perf_counter()
      jax.block_until_ready(handle[1:3])
      t4 = time.perf_counter()
      _, xyz, pose, new = prep
      if new:
        seg._votes.reset()
      pred = seg.predictor.collect(handle)
      t5 = time.perf_counter()
      pads.add(pred.pad_points)
      seg._vote(xyz, pose, pred)
      t6 = time.perf_counter()
      if i == scans[0]:
        compile_s = max(compile_s, t4 - t2) if rep == 0 else compile_s
        continue
      points.append(len(pts))
      for name, dt in zip(STREAM_PHASES, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
        phases[i][name] = min(phases[i][name], 1e3 * dt)
    compiles = num_compilations(seg.predictor.step_fn)
    online = Segmenter(cfg, variables, tta=False, step_fn=seg.predictor.step_fn)
    for i in scans:   # the online path a driver calls, one scan at a time (reads included)
      t0 = time.perf_counter()
      online(kitti_io.read_scan(kitti_io.scan_path(seq, i)), poses[i])
      if i != scans[0]:
        call_ms[i] = min(call_ms[i], 1e3 * (time.perf_counter() - t0))
    streamed = Segmenter(cfg, variables, tta=False, step_fn=seg.predictor.step_fn)
    t0 = time.perf_counter()
    n = sum(1 for _ in streamed.stream(kitti_frames(SAMPLE, ["00"])))
    stream_ms = min(stream_ms, 1e3 * (time.perf_counter() - t0) / n)
  med = {name: float(np.median([phases[i][name] for i in scans[1:]])) for name in STREAM_PHASES}
  return {"what": what, "config": cfg.name, "points": int(np.median(points)), "phases": med,
          "sum_ms": float(np.median([sum(phases[i].values()) for i in scans[1:]])),
          "call_ms": float(np.median([call_ms[i] for i in scans[1:]])), "stream_ms": stream_ms,
          "compile_s": compile_s, "compiles": compiles, "pad": sorted(pads)}


def stream_report(r: dict) -> None:
  total = r["sum_ms"]
  print(f"\nstream: the real sample 00, scans 1-9 (median {r['points']} points, padded to "
        f"{', '.join(map(str, r['pad']))}); {r['what']}; first scan {r['compile_s']:.1f} s (compile or cache "
        f"load), {r['compiles']} compilation(s) of the step")
  print(f"| {'phase (median over scans 1-9)':46s} | {'ms':>7s} | {'%':>6s} |")
  print(f"|{'-' * 48}|{'-' * 9}|{'-' * 8}|")
  for name, ms in r["phases"].items():
    print(f"| {name:46s} | {ms:7.1f} | {100 * ms / total:5.1f}% |")
  print(f"| {'sum of the phases':46s} | {total:7.1f} | {100.0:5.1f}% |")
  print(f"| {'seg(points, pose) with the read (online call)':46s} | {r['call_ms']:7.1f} | {'':>6s} |")
  print(f"| {'seg.stream(frames), per scan (with overlap)':46s} | {r['stream_ms']:7.1f} | {'':>6s} |")


# ----------------------------------------------------------------------------- micro-benchmarks

def _jit_ms(fn, *args, repeats: int = 7, library: str = "eigen") -> float:
  from streammos_jax.xla_options import compiler_options
  f = jax.jit(fn, compiler_options=compiler_options(library=library))
  jax.block_until_ready(f(*args))
  return 1e3 * _min_time(lambda: jax.block_until_ready(f(*args)), repeats)


def _conv(x, k, s: int = 1):
  ph, pw = k.shape[0] // 2, k.shape[1] // 2
  return jax.lax.conv_general_dilated(x, k, (s, s), ((ph, ph), (pw, pw)),
                                      dimension_numbers=("NHWC", "HWIO", "NHWC"))


def _dw_taps(x, k, g):
  """Weight gradient of a stride-1 convolution as one dot per kernel tap (a tried alternative)."""
  kh, kw, ci, co = k.shape
  n, h, w, _ = g.shape
  xp = jax.numpy.pad(x, ((0, 0), (kh // 2, kh // 2), (kw // 2, kw // 2), (0, 0)))
  taps = [jax.lax.dot_general(xp[:, i:i + h, j:j + w].reshape(-1, ci), g.reshape(-1, co),
                              (((0,), (0,)), ((), ()))) for i in range(kh) for j in range(kw)]
  return jax.numpy.stack(taps).reshape(kh, kw, ci, co)


def micro(points: int, convs: bool = True) -> None:
  """The measurements behind the CPU speed changes (docs/SPEED.md), before and after formulations."""
  import jax.numpy as jnp
  from streammos_jax.model import projections as pj
  rng = np.random.default_rng(0)
  print(f"\nmicro-benchmarks (ms, min of 7; 'xla_default' / 'eigen' = config.cpu_library):")
  shapes = ((4, 128, 32, 32, 3), (4, 64, 64, 64, 3), (1, 256, 320, 64, 3), (1, 512, 192, 32, 1), (4, 256, 96, 32, 1))
  for b, hw, ci, co, ks in shapes if convs else ():
    x = jnp.asarray(rng.normal(size=(b, hw, hw, ci)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(ks, ks, ci, co)) / np.sqrt(ks * ks * ci), jnp.float32)
    g = jnp.asarray(rng.normal(size=(b, hw, hw, co)), jnp.float32)
    gf = 2 * b * hw * hw * ks * ks * ci * co / 1e9
    dw = lambda x_, k_, g_: jax.vjp(lambda kk: _conv(x_, kk), k_)[1](g_)[0]
    dx = lambda x_, k_, g_: jax.vjp(lambda xx: _conv(xx, k_), x_)[1](g_)[0]
    row = []
    for lib in ("xla_default", "eigen"):
      t = [_jit_ms(_conv, x, k, library=lib), _jit_ms(dw, x, k, g, library=lib),
           _jit_ms(dx, x, k, g, library=lib)]
      row.append(f"{lib}: fwd {t[0]:.1f} ({gf / t[0] * 1e3:.0f} GF/s), dW {t[1]:.1f} "
                 f"({gf / t[1] * 1e3:.0f}), dX {t[2]:.1f} ({gf / t[2] * 1e3:.0f})")
    extra = ""
    if ks == 3 and b == 4:
      extra = f"; dW as 9 per-tap dots (eigen) {_jit_ms(_dw_taps, x, k, g):.1f}"
    # The model's gradients: model/conv_grad.py (dW kernel; 1x1 dX as a dot; docs/SPEED.md section 5)
    from streammos_jax.model.conv_grad import conv2d
    pads = ((ks // 2, ks // 2), (ks // 2, ks // 2))
    t_dw = _jit_ms(lambda x_, k_, g_: jax.vjp(lambda kk: conv2d(x_, kk, 1, pads), k_)[1](g_)[0], x, k, g)
    t_dx = _jit_ms(lambda x_, k_, g_: jax.vjp(lambda xx: conv2d(xx, k_, 1, pads), x_)[1](g_)[0], x, k, g)
    extra += f"; conv_grad (eigen): dW {t_dw:.1f} ({gf / t_dw * 1e3:.0f}), dX {t_dx:.1f} ({gf / t_dx * 1e3:.0f})"
    print(f"  conv {ks}x{ks} B{b} {hw}^2 x {ci} -> {co}: " + " | ".join(row) + extra)
  for h, w, ch in ((64, 64, 32), (128, 128, 32), (256, 256, 32), (32, 1024, 32)):
    gr = jnp.asarray(rng.normal(size=(1, h, w, ch)), jnp.float32)
    co = jnp.asarray(np.stack([rng.uniform(-1, h + 1, points), rng.uniform(-1, w + 1, points)], -1)[None],
                     jnp.float32)

    def einsum_gather(grid, coords):   # the earlier formulation: a batched dot, K = 4
      def one(g_, c_):
        idx, wts = pj.bilinear_corners(c_, h, w, True)
        return jnp.einsum("pkc,pk->pc", jnp.take(g_.reshape(h * w, ch), idx, axis=0, mode="clip"), wts)
      return jax.vmap(one)(grid, coords)
    a = _jit_ms(einsum_gather, gr, co)
    b_ = _jit_ms(lambda g_, c_: pj.gather_from_grid(g_, c_, True), gr, co)
    d = float(jnp.max(jnp.abs(pj.gather_from_grid(gr, co, True) - einsum_gather(gr, co))))
    print(f"  B2P/R2P gather of {points} points from {h}x{w}x{ch}: take + einsum (before) {a:.2f}; "
          f"take + 4-term sum (now) {b_:.2f} (max abs diff {d:.1e})")
  size, nf, c0 = (128, 3, 32) if points <= 40000 else (512, 3, 64)
  pe = jnp.asarray(np.maximum(rng.normal(size=(1, nf, points, c0)), 0), jnp.float32)
  crd = jnp.asarray(rng.uniform(0, size, (1, nf, points, 2)), jnp.float32)
  val = jnp.asarray(rng.random((1, nf, points)) < 0.9)

  def p2b_before(f, c, v):
    maps = pj.scatter_to_grid(f[0], c[0], v[0], size, size, "trunc")
    return jnp.transpose(maps.reshape(1, nf, size, size, c0), (0, 2, 3, 1, 4)).reshape(1, size, size, nf * c0)
  a = _jit_ms(p2b_before, pe, crd, val)
  b_ = _jit_ms(lambda f, c, v: pj.scatter_frames_to_grid(f, c, v, size, size, "trunc"), pe, crd, val)
  same = bool(jnp.array_equal(p2b_before(pe, crd, val), pj.scatter_frames_to_grid(pe, crd, val, size, size, "trunc")))
  print(f"  first P2B, {nf} x {points} points into {size}x{size}x{nf * c0}: per-frame maps + transpose "
        f"(before) {a:.2f}; (cell, frame) segments, zero start (now) {b_:.2f} (bit-identical: {same})")


if __name__ == "__main__":
  main()
