"""Training throughput: seconds per jitted train step, as train.py runs it, and whether loading waits.

    python benchmarks/bench_train.py                  # small config on data/synthetic (generated if absent)
    python benchmarks/bench_train.py --train-py 6     # also run the real training loop for 6 steps, same table
    python benchmarks/bench_train.py --paper          # also the paper config (batch 1 on a CPU; slow)

The small row streams real batches from the simulator's data through TrainLoader (background
prefetch) into the data-parallel train step exactly as streammos_jax/training/train_loop.py does:
same create_state, the state placed replicated on the mesh before the first call, same
jit_train_step (donated state), put_batch, no host sync inside the loop. The first call
(compilation) is timed on its own; `s/step` is the median of the following steps, each ended by
block_until_ready (mean in brackets); `data wait` is the time those steps spent blocked on the
loader. `--train-py N` runs streammos_jax.training.train_loop.train itself for N steps
(log_every = 1, one validation frame) in a temporary workdir and reports the median step time
from its metrics file (its first step, the compilation, left out): both rows must agree.

Why this benchmark used to say 7.9 s per step (train.py: ~3 s): it passed the freshly created
state, not yet placed on the mesh, to the first (excluded, "compile") call; that call's inputs
had another sharding than every later call's (the step's own replicated outputs), so jit
compiled the program a second time inside the timed loop: the first timed step took as long as
the compilation (measured here: 128 s of which 95 s CPU, against ~7 s for the next steps, with
6 other processes on the 2 cores), spread over the 10 timed steps. train_loop.py places the
state with jax.device_put(state, NamedSharding(mesh, P())) first, and so does this benchmark now.
bench_model.py's 2.3 s step is a different program (cross-entropy only, no Lovasz / OHEM, no
data-parallel jit, no donation) and is not expected to match.
The paper row uses a random batch of the paper's shapes (130k points, T = 3), the step alone.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import small, streammos_v  # noqa: E402
from streammos_jax.xla_options import compiler_options  # noqa: E402
from streammos_jax.data.dataset import SemanticKittiSequences  # noqa: E402
from streammos_jax.data.loader import TrainLoader  # noqa: E402
from streammos_jax.model.dummy import random_window  # noqa: E402
from streammos_jax.synthetic.simulate import ensure_generated  # noqa: E402
from streammos_jax.training import optim  # noqa: E402
from streammos_jax.training.train_step import (create_state, data_mesh, jit_train_step,  # noqa: E402
                                               make_train_step, put_batch)


def _step_fn(config):
  """State, jitted step and mesh exactly as train_loop.train builds them (stage 1)."""
  sched = optim.lr_schedule(config.train.lr, 1000, 100, 0.01, 10, 0.1)
  state, tx = create_state(config, 1, sched, jax.random.PRNGKey(0))
  mesh = data_mesh()
  step = jit_train_step(make_train_step(config, 1, tx, sched), mesh, compiler_options(config))
  state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
  return state, step, mesh


def _run(step, state, batches, steps: int, wait=lambda: 0.0) -> dict:
  t0 = time.perf_counter()
  state, m = step(state, next(batches))
  jax.block_until_ready(m)
  compile_s = time.perf_counter() - t0
  w0, times = wait(), []
  for _ in range(steps):
    t0 = time.perf_counter()
    state, m = step(state, next(batches))
    jax.block_until_ready(m)
    times.append(time.perf_counter() - t0)
  return {"compile_s": compile_s, "step_s": statistics.median(times), "mean_s": statistics.mean(times),
          "steps": steps, "wait_s": wait() - w0}


def bench_small(steps: int, root: str | None) -> dict:
  config = small.get_config()
  if root:
    config.data.root = root
  ensure_generated(config)
  ds = SemanticKittiSequences(config.data.root, list(config.data.train_sequences), config)
  state, step, mesh = _step_fn(config)
  loader = TrainLoader(ds, config.train.batch_size, seed=0, num_workers=config.data.num_workers,
                       prefetch=config.data.prefetch)
  it = iter(loader)
  try:
    r = _run(step, state, (put_batch(next(it), mesh) for _ in iter(int, 1)), steps, lambda: loader.wait_seconds)
  finally:
    loader.close()
  return {"config": "small (this benchmark)", "batch": config.train.batch_size, "T": config.data.run_length,
          "points": config.data.points_per_frame, **r}


def bench_train_py(steps: int, root: str | None) -> dict:
  """train_loop.train for `steps` steps; per-step times from its metrics file (log_every = 1)."""
  from streammos_jax.training.train_loop import train
  config = small.get_config()
  if root:
    config.data.root = root
  ensure_generated(config)
  config.train.max_steps = steps + 1
  config.train.log_every = 1
  config.train.val_frames = 1
  with tempfile.TemporaryDirectory(prefix="bench_train_") as workdir:
    t0 = time.time()
    train(config, workdir, stage=1, progress=False)
    with open(os.path.join(workdir, "metrics_stage1.jsonl")) as f:
      rows = [json.loads(line) for line in f]
  t = [t0] + [r["time"] for r in rows if "loss" in r]
  dts = np.diff(t)
  return {"config": "small (train_loop.train)", "batch": config.train.batch_size, "T": config.data.run_length,
          "points": config.data.points_per_frame, "compile_s": float(dts[0]), "step_s": float(np.median(dts[1:])),
          "mean_s": float(np.mean(dts[1:])), "steps": steps, "wait_s": float("nan")}


def bench_paper(steps: int) -> dict:
  config = streammos_v.get_config()
  config.train.batch_size = 1
  w = random_window(config, 1, config.data.points_per_frame, num_windows=config.data.run_length)
  p = config.data.points_per_frame
  batch = {**w, "mos_BxTxP": np.ones((1, config.data.run_length, p), np.int32),
           "movable_BxTxP": np.ones((1, config.data.run_length, p), np.int32)}
  state, step, mesh = _step_fn(config)
  r = _run(step, state, (put_batch(batch, mesh) for _ in iter(int, 1)), steps)
  return {"config": "paper (random batch)", "batch": 1, "T": config.data.run_length, "points": p, **r,
          "wait_s": float("nan")}


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--steps", type=int, default=10)
  ap.add_argument("--data-root", default=None, help="simulator data root (default: the config's)")
  ap.add_argument("--train-py", type=int, default=0, metavar="N", help="also run train_loop.train for N steps")
  ap.add_argument("--paper", action="store_true")
  args = ap.parse_args()
  rows = [bench_small(args.steps, args.data_root)]
  if args.train_py:
    rows.append(bench_train_py(args.train_py, args.data_root))
  if args.paper:
    rows.append(bench_paper(max(1, args.steps // 5)))
  print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}; load average "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
  print(f"{'config':<26}{'B':>3}{'T':>3}{'points':>8}{'steps':>7}{'compile s':>11}{'s/step':>8}"
        f"{'(mean)':>8}{'samples/s':>11}{'data wait s':>13}")
  for r in rows:
    print(f"{r['config']:<26}{r['batch']:>3}{r['T']:>3}{r['points']:>8}{r['steps']:>7}{r['compile_s']:>11.1f}"
          f"{r['step_s']:>8.2f}{r['mean_s']:>8.2f}{r['batch'] / r['step_s']:>11.2f}{r['wait_s']:>13.2f}")


if __name__ == "__main__":
  main()
