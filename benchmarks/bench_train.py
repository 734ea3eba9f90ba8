"""Training throughput: steps/s and samples/s of the jitted train step, and whether loading waits.

    python benchmarks/bench_train.py                  # small config on data/synthetic (generated if absent)
    python benchmarks/bench_train.py --paper          # also the paper config (batch 1 on a CPU; slow)

The small row streams real batches from the simulator's data through TrainLoader (background
prefetch) into the data-parallel train step, as train.py does; `data wait` is the time the step
loop spent blocked on the loader. The paper row uses a random batch of the paper's shapes
(130k points, T = 3) and reports the step alone.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from configs import small, streammos_v  # noqa: E402
from streammos_jax import cli  # noqa: E402
from streammos_jax.data.dataset import SemanticKittiSequences  # noqa: E402
from streammos_jax.data.loader import TrainLoader  # noqa: E402
from streammos_jax.model.dummy import random_window  # noqa: E402
from streammos_jax.training import optim  # noqa: E402
from streammos_jax.training.train_step import (create_state, data_mesh, jit_train_step,  # noqa: E402
                                               make_train_step, put_batch)


def _step_fn(config):
  sched = optim.lr_schedule(config.train.lr, 1000, 100, 0.01, 10, 0.1)
  state, tx = create_state(config, 1, sched, jax.random.PRNGKey(0))
  mesh = data_mesh()
  return state, jit_train_step(make_train_step(config, 1, tx, sched), mesh), mesh


def bench_small(steps: int) -> dict:
  config = small.get_config()
  cli.ensure_data(config)
  ds = SemanticKittiSequences(config.data.root, list(config.data.train_sequences), config)
  state, step, mesh = _step_fn(config)
  loader = TrainLoader(ds, config.train.batch_size, seed=0, num_workers=config.data.num_workers,
                       prefetch=config.data.prefetch)
  it = iter(loader)
  state, m = step(state, put_batch(next(it), mesh))  # compile
  jax.block_until_ready(m)
  wait0 = loader.wait_seconds
  t0 = time.perf_counter()
  for _ in range(steps):
    state, m = step(state, put_batch(next(it), mesh))
  jax.block_until_ready(m)
  dt = time.perf_counter() - t0
  loader.close()
  return {"config": "small", "batch": config.train.batch_size, "T": config.data.run_length,
          "points": config.data.points_per_frame, "steps": steps, "step_s": dt / steps,
          "samples_s": steps * config.train.batch_size / dt, "wait_s": loader.wait_seconds - wait0}


def bench_paper(steps: int) -> dict:
  config = streammos_v.get_config()
  config.train.batch_size = 1
  w = random_window(config, 1, config.data.points_per_frame, num_windows=config.data.run_length)
  p = config.data.points_per_frame
  batch = {**w, "mos_BxTxP": np.ones((1, config.data.run_length, p), np.int32),
           "movable_BxTxP": np.ones((1, config.data.run_length, p), np.int32)}
  state, step, mesh = _step_fn(config)
  state, m = step(state, put_batch(batch, mesh))
  jax.block_until_ready(m)
  t0 = time.perf_counter()
  for _ in range(steps):
    state, m = step(state, put_batch(batch, mesh))
  jax.block_until_ready(m)
  dt = time.perf_counter() - t0
  return {"config": "paper (random batch)", "batch": 1, "T": config.data.run_length, "points": p,
          "steps": steps, "step_s": dt / steps, "samples_s": steps / dt, "wait_s": float("nan")}


def main() -> None:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--steps", type=int, default=10)
  ap.add_argument("--paper", action="store_true")
  args = ap.parse_args()
  rows = [bench_small(args.steps)]
  if args.paper:
    rows.append(bench_paper(max(1, args.steps // 5)))
  print(f"device: {jax.devices()[0].device_kind} x{jax.device_count()}")
  print(f"{'config':<22}{'B':>3}{'T':>3}{'points':>8}{'steps':>7}{'s/step':>8}{'steps/s':>9}"
        f"{'samples/s':>11}{'data wait s':>13}")
  for r in rows:
    print(f"{r['config']:<22}{r['batch']:>3}{r['T']:>3}{r['points']:>8}{r['steps']:>7}{r['step_s']:>8.2f}"
          f"{1 / r['step_s']:>9.3f}{r['samples_s']:>11.2f}{r['wait_s']:>13.2f}")


if __name__ == "__main__":
  main()
