"""Convolution gradients on CPU: XLA's against model/conv_grad.py's, per convolution and per train step.

    python benchmarks/bench_conv_grad.py                        # small and kitti_cpu configs (~12 min)
    python benchmarks/bench_conv_grad.py --only kitti_cpu --steps 4
    python benchmarks/bench_conv_grad.py --no-train             # the per-convolution tables only
    python benchmarks/bench_conv_grad.py --only paper --no-train --repeats 2   # the paper's shapes, B = 1

1. Every distinct convolution of the config's network at the training batch size B (shapes read
   from the traced forward of one streamed step; a train step runs each T times): the forward,
   the weight gradient by XLA and by the kernel (model/cpu_kernels.cc), the input gradient by
   XLA and by conv_grad (the dot for 1x1, per-parity convolutions for strided ones, else XLA's
   own), ms (min of --repeats) with GFLOP/s, and the kernel's dW GFLOP/s as a share of the
   forward's (the target: >= 60 %). The largest relative difference of the two dW is
   printed too.
2. The jitted train step (`training.train_step`, built as train_loop builds it, YNNPACK off,
   on one fixed random batch of the config's shapes), traced twice in one process: with
   conv_grad's gradients (the default) and with `conv_grad.use_fast_gradients(False)` (the
   gradients before them: XLA's, 1x1 ones as dots); their calls alternate so that the machine's
   drifts hit both; min and median of --steps calls each.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402
import jax.extend  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from bench_train import _step_fn  # noqa: E402  (state, step and mesh as train_loop builds them)
from configs import kitti_cpu, small, streammos_v  # noqa: E402
from streammos_jax.model import conv_grad, cpu_kernels  # noqa: E402
from streammos_jax.model.dummy import random_window  # noqa: E402
from streammos_jax.xla_options import compiler_options  # noqa: E402

def _paper_b1():
  c = streammos_v.get_config()
  c.train.batch_size = 1          # what fits a CPU step (bench_train.py --paper)
  return c


CONFIGS = {"small": small.get_config, "kitti_cpu": kitti_cpu.get_config, "paper": _paper_b1}
DEFAULT = ("small", "kitti_cpu")    # the paper config: --only paper (its train step takes minutes here)


def _batch(config):
  b, t, p = config.train.batch_size, config.data.run_length, config.data.points_per_frame
  w = random_window(config, b, p, num_windows=t)
  rng = np.random.default_rng(0)
  return {**w, "mos_BxTxP": rng.integers(0, 3, (b, t, p)).astype(np.int32),
          "movable_BxTxP": rng.integers(0, 3, (b, t, p)).astype(np.int32)}


def conv_shapes(config) -> list[tuple]:
  """(N, H, W, C, D, kh, kw, stride, pads) of each distinct convolution of one streamed step."""
  from streammos_jax.model import streammos as model
  b, t, p = config.train.batch_size, config.data.run_length, config.data.points_per_frame
  win = random_window(config, b, p)
  v = jax.eval_shape(lambda r: model.init_variables(config, r, win), jax.random.PRNGKey(0))
  mem = model.initial_memory(jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), v["params"]),
                             config, b)
  jaxpr = jax.make_jaxpr(lambda prm, bs, m, w: model.stream_step(
      config, prm, bs, m, w, train=False, rng=jax.random.PRNGKey(0)))(v["params"], v.get("batch_stats", {}), mem, win)
  found = []

  def walk(jp):
    for eqn in jp.eqns:
      if eqn.primitive.name == "conv_general_dilated":
        x, k = eqn.invars[0].aval, eqn.invars[1].aval
        pr = eqn.params
        key = (*x.shape, k.shape[3], k.shape[0], k.shape[1], pr["window_strides"][0],
               tuple(tuple(q) for q in pr["padding"]))
        if key not in found:
          found.append(key)
      for sub in jax.extend.core.jaxprs_in_params(eqn.params):
        walk(sub)
  walk(jaxpr.jaxpr)
  return found


def _ms(fn, *args, repeats: int) -> float:
  jax.block_until_ready(fn(*args))
  best = float("inf")
  for _ in range(repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    best = min(best, time.perf_counter() - t0)
  return best * 1e3


def conv_table(name: str, repeats: int) -> None:
  config = CONFIGS[name]()
  opts = compiler_options(config)
  print(f"\n{name}: every distinct convolution of the network at the training batch (N = B); ms, min of {repeats}")
  print("| N x H x W x C -> D | kernel | stride | forward | XLA dW | kernel dW | kernel dW / forward GFLOP/s | dW rel diff | XLA dX | conv_grad dX |")
  print("|---|---|---|---|---|---|---|---|---|---|")
  rng = np.random.default_rng(0)
  for (n, h, w, c, d, kh, kw, s, pads) in conv_shapes(config):
    x = jnp.asarray(rng.standard_normal((n, h, w, c)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((kh, kw, c, d)) * 0.1, jnp.float32)
    conv = lambda x_, k_: lax.conv_general_dilated(x_, k_, (s, s), pads, dimension_numbers=("NHWC", "HWIO", "NHWC"))
    y = jax.eval_shape(conv, x, k)
    g = jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
    gflop = 2.0 * y.shape[0] * y.shape[1] * y.shape[2] * c * d * kh * kw / 1e9
    fwd = jax.jit(conv, compiler_options=opts)
    xla_dw = jax.jit(lambda x_, k_, g_: jax.vjp(lambda kk: conv(x_, kk), k_)[1](g_)[0], compiler_options=opts)
    ker_dw = jax.jit(lambda x_, g_: cpu_kernels.conv_weight_grad(x_, g_, (kh, kw), s, (pads[0][0], pads[1][0])))
    xla_dx = jax.jit(lambda x_, k_, g_: jax.vjp(lambda xx: conv(xx, k_), x_)[1](g_)[0], compiler_options=opts)
    our_dx = jax.jit(lambda x_, k_, g_: jax.vjp(lambda xx: conv_grad.conv2d(xx, k_, s, pads), x_)[1](g_)[0],
                     compiler_options=opts)
    tf, tx, tk = (_ms(fwd, x, k, repeats=repeats), _ms(xla_dw, x, k, g, repeats=repeats),
                  _ms(ker_dw, x, g, repeats=repeats))
    tdx, tdo = _ms(xla_dx, x, k, g, repeats=repeats), _ms(our_dx, x, k, g, repeats=repeats)
    a, b = np.asarray(ker_dw(x, g), np.float64), np.asarray(xla_dw(x, k, g), np.float64)
    diff = np.abs(a - b).max() / max(np.abs(b).max(), 1e-30)
    rate = lambda ms: f"{ms:.1f} ({gflop / ms * 1e3:.0f} GF/s)"
    print(f"| {n} x {h} x {w} x {c} -> {d} | {kh}x{kw} | {s} | {rate(tf)} | {rate(tx)} | {rate(tk)} | "
          f"{tf / tk * 100:.0f} % | {diff:.1e} | {rate(tdx)} | {rate(tdo)} |")


def train_ab(name: str, steps: int) -> None:
  config = CONFIGS[name]()
  from streammos_jax.training.train_step import put_batch
  sides = {}
  for on in (False, True):
    conv_grad.use_fast_gradients(on)
    state, step, mesh = _step_fn(config)
    batch = put_batch(_batch(config), mesh)
    t0 = time.perf_counter()
    state, m = step(state, batch)
    jax.block_until_ready(m)
    sides[on] = {"step": step, "state": state, "batch": batch, "times": [], "compile": time.perf_counter() - t0}
  conv_grad.use_fast_gradients(True)
  for i in range(steps):
    for on in ((False, True) if i % 2 == 0 else (True, False)):
      s = sides[on]
      t0 = time.perf_counter()
      s["state"], m = s["step"](s["state"], s["batch"])
      jax.block_until_ready(m)
      s["times"].append(time.perf_counter() - t0)
      s["loss"] = float(m["loss"])
  b, t, p = config.train.batch_size, config.data.run_length, config.data.points_per_frame
  print(f"\n{name}: train step (B = {b}, T = {t}, {p} points per frame, fixed random batch), s, {steps} alternating calls each")
  print("| convolution gradients | compile s | min s | median s | loss after the calls |")
  print("|---|---|---|---|---|")
  for on, label in ((False, "before: XLA's (1x1: dots)"), (True, "now: dW kernel, strided dX per parity")):
    s = sides[on]
    print(f"| {label} | {s['compile']:.1f} | {min(s['times']):.2f} | {statistics.median(s['times']):.2f} | {s['loss']:.6f} |")
  x, k = sides[False]["times"], sides[True]["times"]
  print(f"speed-up: {min(x) / min(k):.2f}x (min), {statistics.median(x) / statistics.median(k):.2f}x (median)")


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--only", choices=sorted(CONFIGS), default=None)
  ap.add_argument("--repeats", type=int, default=5)
  ap.add_argument("--steps", type=int, default=6, help="timed train steps per side")
  ap.add_argument("--no-train", action="store_true", help="skip the train-step comparison")
  args = ap.parse_args()
  if jax.default_backend() != "cpu" or not cpu_kernels.available():
    sys.exit("bench_conv_grad: needs the CPU backend and the CPU kernels (model/cpu_kernels.py)")
  print(f"jax {jax.__version__} on cpu, {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}")
  for name in ([args.only] if args.only else DEFAULT):
    conv_table(name, args.repeats)
    if not args.no_train:
      train_ab(name, args.steps)
  print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
  main()
