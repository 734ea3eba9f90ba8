"""evaluate.py's body: a checkpoint's Segmenter over a split (or given sequences), scored and written."""
from __future__ import annotations

from typing import Sequence

from streammos_jax.checkpoint.loading import load_model
from streammos_jax.config import resolve_folders
from streammos_jax.data.frames import kitti_frames
from streammos_jax.data.training_data import split_root
from streammos_jax.evaluation.run import evaluate
from streammos_jax.segment import Segmenter
from streammos_jax.synthetic.simulate import ensure_generated


def run_evaluation(checkpoint: str, *, config_path: str | None = None, stage: int | None = None,
                   sets: Sequence[str] = (), data_root: str | None = None, sequences: str | None = None,
                   split: str | None = None, out_dir: str | None = None, render_dir: str | None = None,
                   tta: bool | None = None, max_frames: int = -1, progress: bool = True) -> dict:
  """The result of `evaluation.run.evaluate` plus where it came from (checkpoint, stage, data)."""
  config, variables, stage, step_dir = load_model(checkpoint, config_path, stage, sets)
  if not data_root:
    resolve_folders(config)
  if sequences:
    seqs = [s.strip() for s in sequences.split(",") if s.strip()]
    root = data_root or config.data.root
  else:
    split = split or config.eval.split
    seqs = list(config.data[f"{split}_sequences"])
    root = data_root or split_root(config, split)
  if not data_root:
    ensure_generated(config)
  frames = kitti_frames(root, seqs, max_frames)
  seg = Segmenter(config, variables, tta=tta)
  result = evaluate(seg, frames, out_dir=out_dir, render_dir=render_dir, progress=progress)
  result.update({"checkpoint": step_dir, "stage": stage, "data_root": root, "sequences": seqs})
  return result
