"""Helpers shared by the training and evaluation tests (not fixtures)."""
from __future__ import annotations

import os
import subprocess
import sys

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def tiny_train_config(root: str, max_steps: int = 2):
  """configs/tiny on the conftest sequences: train 00+01, validate on 02."""
  from configs import tiny
  c = tiny.get_config()
  c.data.root = root
  c.data.train_sequences = ["00", "01"]
  c.data.val_sequences = ["02"]
  c.data.test_sequences = ["02"]
  c.data.points_per_frame = 256
  c.data.eval_points = 1024
  c.data.num_workers = 1
  c.train.max_steps = max_steps
  c.train.val_frames = -1
  return c


def run_cli(args: list[str], env_extra: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
  """Runs a repo script (train.py, evaluate.py, -m ...) with this interpreter."""
  env = dict(os.environ, PYTHONPATH=REPO_ROOT, **(env_extra or {}))
  return subprocess.run([sys.executable, *args], cwd=REPO_ROOT, env=env, capture_output=True, text=True,
                        timeout=timeout)
