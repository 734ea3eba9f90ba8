"""Helpers shared by the training and evaluation tests (not fixtures)."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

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


def fake_predictions(xyz, truth, movable, crop, rng, blobs=0):
  """Network-like labels from the truth: 3 % flips, unknown points voted at random, 0 outside the
  crop (or 2 % dropped), and `blobs` random extra movable clusters."""
  lo, hi = np.float32(crop["crop_min"]), np.float32(crop["crop_max"])
  seen = np.all((xyz >= lo) & (xyz < hi), axis=1) & (rng.random(len(xyz)) > 0.02)
  raw, mov = truth.astype(np.int32), movable.astype(np.int32)
  raw[raw == 0] = rng.integers(1, 3, size=int((raw == 0).sum()))
  mov[mov == 0] = 1
  for lab in (raw, mov):
    flip = rng.random(len(xyz)) < 0.03
    lab[flip] = 3 - lab[flip]
  for _ in range(blobs):
    near = np.linalg.norm(xyz - xyz[rng.integers(len(xyz))], axis=1) < rng.uniform(0.5, 2.0)
    mov[near], raw[near] = 2, rng.integers(1, 3)
  raw[~seen], mov[~seen] = 0, 0
  return raw, mov


def run_pipeline(args: list[str], capsys) -> tuple[int, dict | None, str]:
  """The pipeline's main(args) in this process: (exit status, OUT/summary.json or None, stderr)."""
  import json
  from streammos_jax.pipeline.__main__ import main
  rc = main([*args, "--no-progress"])
  err = capsys.readouterr().err
  out = args[args.index("--out") + 1] if "--out" in args else None
  path = os.path.join(out, "summary.json") if out else None
  summary = json.load(open(path)) if rc == 0 and path and os.path.isfile(path) else None
  return rc, summary, err
