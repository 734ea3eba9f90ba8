"""Streaming inference: frames in order, the feature memory carried by a jitted step.

The memory is reset at the start of every sequence (ours; the released code never resets it) and,
optionally, every `reset_every` frames (memory-length probes). With test-time augmentation the four
x/y flips run as a batch of four, each with its own memory, and their softmax outputs are averaged.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.data.features import point_features
from streammos_jax.data.loader import background
from streammos_jax.model import streammos as model

FLIPS = ((1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))


@dataclasses.dataclass
class FrameResult:
  """Network output of one frame, mapped back onto every point of the original scan."""
  seq: str
  idx: int
  raw_N: np.ndarray            # MOS label per original point (0 where the network saw no point)
  probs_Nx3: np.ndarray        # motion softmax per original point (zeros where unseen)
  movable_N: np.ndarray | None  # movable label per original point (head 2), else None
  truth_N: np.ndarray | None   # MOS ground truth per original point, None without labels
  xyz_Nx3: np.ndarray          # the original scan, LiDAR frame of this scan
  pose_4x4: np.ndarray         # LiDAR-frame pose of this scan
  net_ms: float                # dispatch to result ready (overlaps the host work of the last frame)


def make_eval_step(config):
  """Jitted `(variables, memory, window) -> (motion_probs, movable_probs, new_memory)`."""
  head2 = bool(config.model.head2)

  def step(variables, memory, window):
    outputs, new_memory, _ = model.stream_step(config, variables["params"], variables["batch_stats"], memory,
                                               window, train=False, rng=jax.random.PRNGKey(0))
    motion = jax.nn.softmax(outputs["motion_BxPx3"], axis=-1).mean(axis=0)
    movable = jax.nn.softmax(outputs["movable_BxPx3"], axis=-1).mean(axis=0) if head2 else None
    return motion, movable, new_memory

  return jax.jit(step)


def _flip_window(window: dict, config, tta: bool) -> dict:
  """Adds the batch axis; with TTA, four flipped copies (features recomputed after the flip)."""
  feats, valid = window["feats_FxPx7"], window["valid_FxP"]
  if not tta:
    return {"feats_BxFxPx7": feats[None], "valid_BxFxP": valid[None]}
  out = []
  for sx, sy in FLIPS:
    xyz = feats[..., :3] * np.array([sx, sy, 1.0], np.float32)
    f = point_features(xyz.reshape(-1, 3), feats[..., 3].reshape(-1), config.grid).reshape(feats.shape)
    out.append(np.where(valid[..., None], f, 0.0).astype(np.float32))
  return {"feats_BxFxPx7": np.stack(out), "valid_BxFxP": np.stack([valid] * 4)}


def stream_predictions(config, variables, dataset, sequences=None, max_frames: int = -1, tta: bool = False,
                       reset_every: int = -1, step_fn=None) -> Iterator[FrameResult]:
  """Yields one FrameResult per frame of `dataset`, sequence by sequence, in order."""
  step_fn = step_fn or make_eval_step(config)
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  batch = 4 if tta else 1
  frames = [f for f in dataset.frames if sequences is None or f[0] in sequences]
  if max_frames > 0:
    frames = frames[:max_frames]

  def load():
    for seq, idx in frames:
      truth = dataset.labels(seq, idx) if dataset.has_labels(seq, idx) else None
      yield seq, idx, dataset.window(seq, idx, mode="eval"), dataset.scan(seq, idx), dataset.pose(seq, idx), truth

  pending = None
  prev_seq, since_reset = None, 0
  memory = None
  for seq, idx, window, scan, pose, truth in background(load()):
    if seq != prev_seq or (reset_every > 0 and since_reset >= reset_every):
      memory = model.initial_memory(variables["params"], config, batch)
      since_reset = 0
    prev_seq = seq
    since_reset += 1
    t0 = time.perf_counter()
    motion, movable, memory = step_fn(variables, memory, _flip_window(window, config, tta))
    if pending is not None:
      yield _finish(*pending)
    pending = (seq, idx, window, scan, pose, truth, motion, movable, t0)
  if pending is not None:
    yield _finish(*pending)


def _finish(seq, idx, window, scan, pose, truth, motion, movable, t0) -> FrameResult:
  motion = np.asarray(motion)
  net_ms = (time.perf_counter() - t0) * 1e3
  n = int(window["num_points"])
  index = window["index_P"]
  keep = index >= 0
  probs = np.zeros((n, 3), np.float32)
  probs[index[keep]] = motion[keep]
  raw = np.zeros(n, np.int32)
  raw[index[keep]] = 1 + motion[keep, 1:].argmax(-1)  # class 0 is "ignore", never a prediction
  mov = None
  if movable is not None:
    mov = np.zeros(n, np.int32)
    mov[index[keep]] = 1 + np.asarray(movable)[keep, 1:].argmax(-1)
  return FrameResult(seq=seq, idx=idx, raw_N=raw, probs_Nx3=probs, movable_N=mov, truth_N=truth,
                     xyz_Nx3=scan[:, :3], pose_4x4=pose, net_ms=net_ms)
