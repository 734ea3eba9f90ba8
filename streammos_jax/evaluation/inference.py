"""Streaming inference: frames in order, the feature memory carried by a jitted step.

The memory starts from the learned embedding at the first frame and then runs on across sequences
as the released code does (`eval.reset_memory='never'`), or restarts at every sequence
(`'sequence'`, ours), and optionally every `reset_every` frames (memory-length probes). With test-time augmentation the four
x/y flips run as a batch of four, each with its own memory, and their softmax outputs are averaged.

Windows come padded to a bucketed point count (`dataset.eval_pad_size`: data.eval_points, then
powers of two times 1 or 1.5); the jitted step compiles once per bucket it meets (jax.jit keys its
cache on the input shapes) and the memory's shape does not depend on it, so a stream may switch
buckets from one frame to the next. `num_compilations(step_fn)` counts the compiled shapes.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterator

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.data import label_maps
from streammos_jax.data.features import point_coords, point_features
from streammos_jax.data.loader import background
from streammos_jax.model import streammos as model
from streammos_jax.xla_options import compiler_options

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
  sem_N: np.ndarray | None = None  # SemanticKITTI semantic id (label & 0xFFFF) per point, None without labels
  pad_points: int = 0          # points per frame the network saw, padding included (the bucket)


def make_eval_step(config):
  """Jitted `(variables, memory, window) -> (motion_probs, movable_probs, new_memory)`."""
  head2 = bool(config.model.head2)

  def step(variables, memory, window):
    outputs, new_memory, _ = model.stream_step(config, variables["params"], variables["batch_stats"], memory,
                                               window, train=False, rng=jax.random.PRNGKey(0))
    motion = jax.nn.softmax(outputs["motion_BxPx3"], axis=-1).mean(axis=0)
    movable = jax.nn.softmax(outputs["movable_BxPx3"], axis=-1).mean(axis=0) if head2 else None
    return motion, movable, new_memory

  return jax.jit(step, compiler_options=compiler_options(config))


def num_compilations(step_fn) -> int:
  """How many input shapes a step from `make_eval_step` has been compiled for (-1: unknown)."""
  size = getattr(step_fn, "_cache_size", None)
  return int(size()) if callable(size) else -1


def _truth(dataset, seq: str, idx: int) -> tuple[np.ndarray | None, np.ndarray | None]:
  """(MOS labels, semantic ids) of the original scan, (None, None) without a .label file."""
  if not dataset.has_labels(seq, idx):
    return None, None
  raw_labels = getattr(dataset, "raw_labels", None)
  if raw_labels is None:
    return dataset.labels(seq, idx), None
  raw = raw_labels(seq, idx)
  return label_maps.mos_lut(raw), label_maps.semantic(raw)


RESETS = ("never", "sequence")
RAW_LABELS = ("argmax3", "static_moving")


def _flip_window(window: dict, config, tta: bool) -> dict:
  """Adds the batch axis; with TTA, four flipped copies (features and grid coordinates
  recomputed after the flip, as the authors' `form_batch_tta`)."""
  feats, valid = window["feats_FxPx7"], window["valid_FxP"]
  coords = window.get("coords_FxPx4")
  if not tta:
    out = {"feats_BxFxPx7": feats[None], "valid_BxFxP": valid[None]}
    if coords is not None:
      out["coords_BxFxPx4"] = coords[None]
    return out
  fs, cs = [], []
  for sx, sy in FLIPS:
    xyz = (feats[..., :3] * np.array([sx, sy, 1.0], np.float32)).reshape(-1, 3)
    f = point_features(xyz, feats[..., 3].reshape(-1), config.grid).reshape(feats.shape)
    fs.append(np.where(valid[..., None], f, 0.0).astype(np.float32))
    if coords is not None:
      c = point_coords(xyz, config.grid, config.sensor).reshape(coords.shape)
      cs.append(np.where(valid[..., None], c, 0.0).astype(np.float32))
  out = {"feats_BxFxPx7": np.stack(fs), "valid_BxFxP": np.stack([valid] * 4)}
  if cs:
    out["coords_BxFxPx4"] = np.stack(cs)
  return out


def eval_switches(config) -> tuple[str, str]:
  """(`eval.reset_memory`, `eval.raw_label`), checked; the defaults are the authors'.

  reset_memory 'never' [code]: the feature memory runs on across sequences; 'sequence' (ours)
  starts it from the learned embedding at every sequence. raw_label 'argmax3' [code]: argmax
  over all three classes (class 0, unknown, can win); 'static_moving' (ours): argmax over
  static and moving only.
  """
  reset = str(config.eval.get("reset_memory", "never"))
  raw = str(config.eval.get("raw_label", "argmax3"))
  if reset not in RESETS:
    raise ValueError(f"eval.reset_memory={reset!r}; expected one of {RESETS}")
  if raw not in RAW_LABELS:
    raise ValueError(f"eval.raw_label={raw!r}; expected one of {RAW_LABELS}")
  return reset, raw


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
      truth, sem = _truth(dataset, seq, idx)
      yield (seq, idx, dataset.window(seq, idx, mode="eval"), dataset.scan(seq, idx), dataset.pose(seq, idx),
             (truth, sem))

  reset_mode, raw_label = eval_switches(config)
  pending = None
  prev_seq, since_reset = None, 0
  memory = None
  for seq, idx, window, scan, pose, truth in background(load()):
    new_seq = seq != prev_seq and (memory is None or reset_mode == "sequence")
    if new_seq or (reset_every > 0 and since_reset >= reset_every):
      memory = model.initial_memory(variables["params"], config, batch)
      since_reset = 0
    prev_seq = seq
    since_reset += 1
    t0 = time.perf_counter()
    motion, movable, memory = step_fn(variables, memory, _flip_window(window, config, tta))
    if pending is not None:
      yield _finish(*pending)
    pending = (seq, idx, window, scan, pose, truth, motion, movable, t0, raw_label)
  if pending is not None:
    yield _finish(*pending)


def _labels(probs_PxK: np.ndarray, raw_label: str) -> np.ndarray:
  """Class per point from softmax outputs (see `eval_switches`)."""
  if raw_label == "argmax3":
    return probs_PxK.argmax(-1).astype(np.int32)
  return (1 + probs_PxK[:, 1:].argmax(-1)).astype(np.int32)   # class 0 never predicted


def _finish(seq, idx, window, scan, pose, truth_sem, motion, movable, t0,
            raw_label: str = "argmax3") -> FrameResult:
  motion = np.asarray(motion)
  truth, sem = truth_sem
  net_ms = (time.perf_counter() - t0) * 1e3
  n = int(window["num_points"])
  index = window["index_P"]
  keep = index >= 0
  probs = np.zeros((n, 3), np.float32)
  probs[index[keep]] = motion[keep]
  raw = np.zeros(n, np.int32)
  raw[index[keep]] = _labels(motion[keep], raw_label)
  mov = None
  if movable is not None:
    mov = np.zeros(n, np.int32)
    mov[index[keep]] = _labels(np.asarray(movable)[keep], raw_label)
  return FrameResult(seq=seq, idx=idx, raw_N=raw, probs_Nx3=probs, movable_N=mov, truth_N=truth,
                     xyz_Nx3=scan[:, :3], pose_4x4=pose, net_ms=net_ms, sem_N=sem,
                     pad_points=int(index.shape[-1]))
