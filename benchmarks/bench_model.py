"""Speed, FLOPs, fraction of peak and memory of the StreamMOS network on this machine.

    python benchmarks/bench_model.py                 # paper (batch 1) + small, eval + training
    python benchmarks/bench_model.py --only small    # skip the (slow on CPU) paper config

Rows:
- `<cfg> eval`: ms per streamed frame (jitted stream_step, eval mode, padded to data.eval_points;
  median over repeats after a warm-up call), XLA cost-analysis FLOPs per frame, achieved
  fraction of peak, peak memory (XLA buffer sizes of the compiled step and process max RSS).
- `paper conv stage`: MVE-1's BEV stage alone (DownSample 192->32 + ACB + 2 BasicBlocks at
  512 -> 256), the convolution-heavy part.
- `small train`: one training step: forward + backward through T = data.run_length windows
  (stream_scan, train mode, batch train.batch_size, data.points_per_frame points) with a
  cross-entropy loss on the point and auxiliary logits and an SGD update (no Lovasz here).
Peak FLOP/s estimate: cores x FMA units (assumed 2) x fp32 lanes (16 with avx512f, 8 with
avx2) x 2 flops per FMA x the clock from /proc/cpuinfo ('cpu MHz', no turbo assumed).
"""
from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from configs import small, streammos_v  # noqa: E402
from streammos_jax.model import init_variables, initial_memory, stream_scan, stream_step  # noqa: E402
from streammos_jax.model.blocks import ConvStage  # noqa: E402
from streammos_jax.model.dummy import random_window  # noqa: E402


def peak_flops() -> tuple[float, str]:
  flags, mhz = "", 0.0
  with open("/proc/cpuinfo") as f:
    for line in f:
      if line.startswith("flags") and not flags:
        flags = line
      if line.startswith("cpu MHz") and not mhz:
        mhz = float(line.split(":")[1])
  lanes = 16 if " avx512f" in flags else (8 if " avx2" in flags else 4)
  cores = os.cpu_count() or 1
  peak = cores * 2 * lanes * 2 * mhz * 1e6
  return peak, (f"{cores} cores x 2 FMA units x {lanes} fp32 lanes x 2 flop x {mhz:.0f} MHz = "
                f"{peak / 1e9:.0f} GFLOP/s")


def _flops(compiled) -> float:
  ca = compiled.cost_analysis()
  if isinstance(ca, (list, tuple)):
    ca = ca[0]
  return float(ca.get("flops", float("nan")))


def _mem_mb(compiled) -> float:
  try:
    m = compiled.memory_analysis()
    return (m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes) / 2**20
  except Exception:  # noqa: BLE001
    return float("nan")


def _time(fn, args, repeats: int) -> float:
  jax.block_until_ready(fn(*args))            # warm-up
  ts = []
  for _ in range(repeats):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    ts.append(time.perf_counter() - t)
  return statistics.median(ts) * 1e3


def bench_eval(cfg, batch: int, points: int, repeats: int):
  w = random_window(cfg, batch, points, seed=0)
  v = init_variables(cfg, jax.random.PRNGKey(0), w)
  mem = initial_memory(v["params"], cfg, batch)
  step = jax.jit(lambda p, bs, m, ww: stream_step(cfg, p, bs, m, ww, False, None))
  args = (v["params"], v["batch_stats"], mem, w)
  comp = step.lower(*args).compile()
  ms = _time(comp, args, repeats)
  return ms / batch, _flops(comp) / batch, _mem_mb(comp)


def bench_conv_stage(repeats: int):
  x = jnp.ones((1, 512, 512, 192), jnp.float32)
  mod = ConvStage(32, 2, 1, (7, 3))
  v = jax.jit(lambda: mod.init(jax.random.key(0, impl="unsafe_rbg"), x, False))()
  f = jax.jit(lambda v, x: mod.apply(v, x, False))
  comp = f.lower(v, x).compile()
  return _time(comp, (v, x), repeats), _flops(comp), _mem_mb(comp)


def bench_train(cfg, repeats: int):
  b, t = cfg.train.batch_size, cfg.data.run_length
  ws = random_window(cfg, b, cfg.data.points_per_frame, seed=0, num_windows=t)
  first = {"feats_BxFxPx7": ws["feats_BxTxFxPx7"][:, 0], "valid_BxFxP": ws["valid_BxTxFxP"][:, 0]}
  v = init_variables(cfg, jax.random.PRNGKey(0), first)
  labels = jax.random.randint(jax.random.PRNGKey(1), (b, t, cfg.data.points_per_frame), 0, 3)
  opt = optax.sgd(0.01, momentum=0.9, nesterov=True)
  ost = opt.init(v["params"])

  def train_step(params, bs, ost, windows, rng):
    def loss_fn(p):
      mem = initial_memory(p, cfg, b)
      out, _, new_bs = stream_scan(cfg, p, bs, mem, windows, True, rng)
      ce = optax.softmax_cross_entropy_with_integer_labels(out["motion_BxTxPx3"], labels)
      aux = jnp.mean(jax.nn.logsumexp(out["aux_BxTx3xHxWx3"], -1))
      return jnp.mean(ce) + aux, new_bs
    (l, new_bs), g = jax.value_and_grad(loss_fn, has_aux=True)(params)
    upd, ost = opt.update(g, ost, params)
    return optax.apply_updates(params, upd), new_bs, ost, l

  step = jax.jit(train_step)
  args = (v["params"], v["batch_stats"], ost, ws, jax.random.PRNGKey(2))
  t0 = time.perf_counter()
  comp = step.lower(*args).compile()
  compile_s = time.perf_counter() - t0
  return _time(comp, args, repeats), _flops(comp), _mem_mb(comp), compile_s


def main():
  ap = argparse.ArgumentParser()
  ap.add_argument("--only", choices=["paper", "small"], default=None)
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--paper-repeats", type=int, default=2)
  a = ap.parse_args()
  peak, peak_note = peak_flops()
  print(f"jax {jax.__version__} on {jax.devices()[0].platform}; peak estimate: {peak_note}")
  rows = []
  if a.only in (None, "paper"):
    c = streammos_v.get_config()
    ms, fl, mb = bench_eval(c, 1, c.data.eval_points, a.paper_repeats)
    rows.append(("paper eval (B=1, 160k pts/frame)", ms, fl, mb))
    ms, fl, mb = bench_conv_stage(a.paper_repeats)
    rows.append(("paper conv stage (MVE-1 BEV, B=1)", ms, fl, mb))
  if a.only in (None, "small"):
    c = small.get_config()
    ms, fl, mb = bench_eval(c, 1, c.data.eval_points, a.repeats)
    rows.append((f"small eval (B=1, {c.data.eval_points // 1000}k pts/frame)", ms, fl, mb))
    ms, fl, mb = bench_eval(c, 4, c.data.eval_points, a.repeats)
    rows.append((f"small eval (B=4, per frame)", ms, fl, mb))
    ms, fl, mb, cs = bench_train(c, a.repeats)
    name = (f"small train step (B={c.train.batch_size}, T={c.data.run_length}, "
            f"{c.data.points_per_frame // 1000}k pts)")
    rows.append((name, ms, fl, mb))
    print(f"(small train step compile: {cs:.1f} s)")
  rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  print(f"\n| {'what':44s} | {'ms':>9s} | {'GFLOP':>8s} | {'% peak':>6s} | {'XLA MB':>7s} |")
  print(f"|{'-' * 46}|{'-' * 11}|{'-' * 10}|{'-' * 8}|{'-' * 9}|")
  for name, ms, fl, mb in rows:
    frac = fl / (ms / 1e3) / peak * 100
    print(f"| {name:44s} | {ms:9.1f} | {fl / 1e9:8.2f} | {frac:6.1f} | {mb:7.0f} |")
  print(f"process max RSS: {rss:.0f} MB")


if __name__ == "__main__":
  main()
