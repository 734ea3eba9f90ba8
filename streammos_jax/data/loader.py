"""Deterministic batched training loader with background prefetch, and an eval iterator.

Sample order in epoch e is a permutation seeded by (seed, e); the sample at position j of that
epoch gets the augmentation rng seeded by (seed, e, j). Batch `step` therefore depends only on
(seed, step): a loader started at start_step yields exactly what a continuous run yields there.
An epoch has `epoch_steps(...)` batches (`train.epoch_steps`); when they need more samples than
there are, the permutation wraps around (the last batch is filled from the epoch's start).
"""
from __future__ import annotations

import concurrent.futures as cf
import collections
import multiprocessing
import queue
import threading
import time

import numpy as np

BATCH_KEYS = {"feats_TxFxPx7": "feats_BxTxFxPx7", "valid_TxFxP": "valid_BxTxFxP",
              "mos_TxP": "mos_BxTxP", "movable_TxP": "movable_BxTxP",
              "coords_TxFxPx4": "coords_BxTxFxPx4"}


_WORKER_DATASET = None


def epoch_steps(num_samples: int, batch_size: int, rule: str = "drop_last", replicas: int = 1) -> int:
  """Steps per epoch. 'authors': ceil(ceil(N / replicas) / (batch / replicas)), their
  DistributedSampler (padded) and DataLoader(drop_last=False) on `replicas` GPUs of batch /
  replicas each (8,379 / 2 / 3 -> 1,397); 'drop_last' (ours): N // batch. At least 1."""
  if rule == "drop_last":
    return max(1, num_samples // batch_size)
  assert rule == "authors", rule   # the schema's two choices
  if batch_size % replicas:
    raise ValueError(f"batch {batch_size} does not split into train.replicas={replicas} parts")
  per_rank = -(-num_samples // replicas)
  return max(1, -(-per_rank // (batch_size // replicas)))


def _init_worker(dataset) -> None:
  global _WORKER_DATASET
  _WORKER_DATASET = dataset


def _worker_sample(i: int, seed_seq: tuple[int, ...]) -> dict:
  return _WORKER_DATASET.train_sample(i, np.random.default_rng(list(seed_seq)))


def stack_samples(samples: list[dict]) -> dict:
  """Stacks train_sample dicts into a batch with the DESIGN names (leading B axis)."""
  return {BATCH_KEYS[k]: np.stack([s[k] for s in samples]) for k in BATCH_KEYS if k in samples[0]}


class TrainLoader:
  """Infinite iterator of training batches; `wait_seconds` is the consumer's total wait."""

  def __init__(self, dataset, batch_size: int, seed: int, start_step: int = 0,
               num_workers: int | None = None, prefetch: int | None = None,
               backend: str = "thread", steps_rule: str = "drop_last", replicas: int = 1):
    if dataset.num_train_samples == 0:
      raise ValueError("TrainLoader: the dataset has no training samples")
    self.dataset = dataset
    self.batch_size = int(batch_size)
    self.seed = int(seed)
    self.step = int(start_step)
    cfg = dataset.data_cfg
    self.num_workers = max(1, int(num_workers if num_workers is not None else cfg.num_workers))
    self.prefetch = max(1, int(prefetch if prefetch is not None else cfg.prefetch))
    self.num_samples = dataset.num_train_samples
    self.steps_per_epoch = epoch_steps(self.num_samples, self.batch_size, steps_rule, replicas)
    self.wait_seconds = 0.0
    if backend == "thread":
      self._pool = cf.ThreadPoolExecutor(self.num_workers, thread_name_prefix="loader")
    elif backend == "process":
      self._pool = cf.ProcessPoolExecutor(
          self.num_workers, mp_context=multiprocessing.get_context("spawn"),
          initializer=_init_worker, initargs=(dataset,))
    else:
      raise ValueError(f"backend must be 'thread' or 'process', got {backend!r}")
    self._backend = backend
    self._pending: collections.deque = collections.deque()  # (step, [futures])
    self._next_submit = self.step
    self._perm_cache: dict[int, np.ndarray] = {}

  # --------------------------------------------------------------------------- determinism

  def _permutation(self, epoch: int) -> np.ndarray:
    if epoch not in self._perm_cache:
      perm = np.random.default_rng([self.seed, epoch]).permutation(self.num_samples)
      need = self.steps_per_epoch * self.batch_size
      if perm.size < need:  # fewer samples than one batch: cycle
        perm = np.resize(perm, need)
      self._perm_cache = {epoch: perm}
    return self._perm_cache[epoch]

  def batch_plan(self, step: int) -> list[tuple[int, tuple[int, int, int]]]:
    """[(sample index, rng seed tuple)] of batch `step`."""
    epoch, within = divmod(step, self.steps_per_epoch)
    perm = self._permutation(epoch)
    out = []
    for b in range(self.batch_size):
      pos = within * self.batch_size + b
      out.append((int(perm[pos]), (self.seed, epoch, pos)))
    return out

  def make_batch(self, step: int) -> dict:
    """Batch `step`, built synchronously (same result as the prefetched one)."""
    return stack_samples([self.dataset.train_sample(i, np.random.default_rng(list(s)))
                          for i, s in self.batch_plan(step)])

  # --------------------------------------------------------------------------- iteration

  def _submit(self, step: int) -> None:
    futs = []
    for i, s in self.batch_plan(step):
      if self._backend == "thread":
        futs.append(self._pool.submit(
            lambda i=i, s=s: self.dataset.train_sample(i, np.random.default_rng(list(s)))))
      else:
        futs.append(self._pool.submit(_worker_sample, i, s))
    self._pending.append((step, futs))

  def __iter__(self):
    return self

  def __next__(self) -> dict:
    while len(self._pending) < self.prefetch:
      self._submit(self._next_submit)
      self._next_submit += 1
    step, futs = self._pending.popleft()
    t0 = time.perf_counter()
    samples = [f.result() for f in futs]
    self.wait_seconds += time.perf_counter() - t0
    assert step == self.step
    self.step += 1
    self._submit(self._next_submit)
    self._next_submit += 1
    return stack_samples(samples)

  def close(self) -> None:
    for _, futs in self._pending:
      for f in futs:
        f.cancel()
    self._pending.clear()
    self._pool.shutdown(wait=True, cancel_futures=True)

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()


EMPTY, DONE = object(), object()


class Prefetch:
  """Runs a generator in a daemon thread, `depth` items ahead. `get(block=False)` polls: EMPTY when
  the next item is not ready yet, DONE after the last; an error of the generator reaches the
  consumer at the item where it happened. `close()` stops the thread."""

  def __init__(self, gen, depth: int = 2):
    self._q: queue.Queue = queue.Queue(maxsize=max(1, depth))
    self._stop = threading.Event()
    self._thread = threading.Thread(target=self._run, args=(gen,), daemon=True)
    self._thread.start()

  def _run(self, gen) -> None:
    try:
      for item in gen:
        if self._stop.is_set():
          return
        self._q.put(item)
      self._q.put(DONE)
    except BaseException as e:  # forwarded to the consumer
      self._q.put(e)

  def get(self, block: bool = True):
    try:
      item = self._q.get(block=block)
    except queue.Empty:
      return EMPTY
    if isinstance(item, BaseException):
      raise item
    return item

  def close(self) -> None:
    self._stop.set()
    while self._thread.is_alive():
      try:
        self._q.get_nowait()
      except queue.Empty:
        self._thread.join(0.05)
