"""Metrics as JSON lines and TensorBoard event files (tensorboardX, no TensorFlow)."""
from __future__ import annotations

import json
import os
import time


class MetricWriter:
  """Appends {'step', 'time', **metrics} to <workdir>/metrics_stage{N}.jsonl and TensorBoard."""

  def __init__(self, workdir: str, stage: int, tensorboard: bool = True):
    os.makedirs(workdir, exist_ok=True)
    self.path = os.path.join(workdir, f"metrics_stage{stage}.jsonl")
    self._tb = None
    if tensorboard:
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(os.path.join(workdir, "tensorboard", f"stage{stage}"))

  def write(self, step: int, metrics: dict) -> None:
    clean = {k: float(v) for k, v in metrics.items()}
    with open(self.path, "a") as f:
      f.write(json.dumps({"step": int(step), "time": time.time(), **clean}) + "\n")
    if self._tb is not None:
      for k, v in clean.items():
        self._tb.add_scalar(k, v, int(step))

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
