"""The network as a per-scan predictor: eval windows, the jitted step, the feature memory, TTA.

`NetworkPredictor` keeps the last F scans of the current sequence (the window, data/window.py)
and the short-term feature memory that the jitted step carries from frame to frame. The memory
starts from the learned embedding at the first frame and then runs on across sequences as the
released code does (`eval.feature_memory_reset = 'never'`), or restarts at every sequence
('sequence', ours), and optionally every `eval.feature_memory_reset_every` frames (memory probes).
With test-time augmentation (`eval.tta`) the four x/y flips run as a batch of four, each with its
own memory, and their softmax outputs are averaged.

Windows come padded to a bucketed point count (`window.eval_pad_size`); the jitted step compiles
once per bucket it meets (jax.jit keys its cache on the input shapes) and the memory's shape does
not depend on it, so a stream may switch buckets from one scan to the next.
"""
from __future__ import annotations

import dataclasses
import time

import jax
import numpy as np

from streammos_jax.data import window_kernels as K
from streammos_jax.data.features import point_coords, point_features
from streammos_jax.data.window import ScanHistory, eval_window, frame_step, scan_frame
from streammos_jax.config import validate
from streammos_jax.errors import ConfigError
from streammos_jax.model import streammos as model
from streammos_jax.xla_options import compiler_options

FLIPS = ((1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))


@dataclasses.dataclass
class Prediction:
  """What a predictor says about every point of one scan."""
  raw_N: np.ndarray             # int32 MOS label per point (0 where the predictor saw no point)
  probs_Nx3: np.ndarray         # float32 motion softmax per point (zeros where unseen)
  movable_N: np.ndarray | None  # int32 movable label per point (head 2), else None
  pad_points: int               # points per frame the network ran at (its bucket); 0: no network
  net_ms: float                 # dispatch to result ready (in `stream`, overlapping the voting of
                                # the scan before when the next scan was already waiting)
  movable_probs_Nx3: np.ndarray | None = None   # float32 movable softmax per point (head 2)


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


def flip_window(window: dict, config, tta: bool) -> dict:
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


def threshold_moving(probs_Nx3: np.ndarray, labels_N: np.ndarray, threshold: float) -> None:
  """`eval.moving_threshold` on labels the argmax gave, in place: a point is moving iff p(moving)
  / (p(static) + p(moving)) > threshold; one the argmax called moving that falls under it becomes
  static. Points the network did not see (probability rows of zeros) keep their label."""
  p_s, p_m = probs_Nx3[:, 1], probs_Nx3[:, 2]
  seen = probs_Nx3.any(axis=1)
  moving = p_m > threshold * (p_s + p_m)
  labels_N[seen & moving] = 2
  labels_N[seen & ~moving & (labels_N == 2)] = 1


def moving_threshold(config) -> float:
  """`eval.moving_threshold`, checked: a share in (0, 1); 0.5 is the plain argmax."""
  t = config.eval.moving_threshold
  if not 0.0 < t < 1.0:
    raise ConfigError(f"eval.moving_threshold={t!r}: expected a share of p(static) + p(moving) "
                      f"strictly between 0 and 1 (0.5: the argmax)")
  return float(t)


def point_labels(probs_PxK: np.ndarray, raw_label: str) -> np.ndarray:
  """Class per point from softmax outputs: 'argmax3' [code] over all three classes (class 0,
  unknown, can win); 'static_moving' (ours) over static and moving only."""
  if raw_label == "argmax3":
    return probs_PxK.argmax(-1).astype(np.int32)
  return (1 + probs_PxK[:, 1:].argmax(-1)).astype(np.int32)   # class 0 never predicted


@dataclasses.dataclass
class _Prepared:
  batch: dict
  index_P: np.ndarray
  num_points: int               # the points the network's labels are mapped back onto
  new_sequence: bool
  inverse_N: np.ndarray | None = None   # eval.input_voxel: each scan point's kept point (-1: none)


def voxel_thin(points_Nx4: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
  """(keep_K, inverse_N): the first finite point of every occupied voxel of edge `voxel` (rows
  of the scan, in order) and, for every row, the slot of its voxel's kept point (-1 where the
  row is not finite). `eval.input_voxel`'s thinning (window_kernels.thin_voxels)."""
  pts = np.ascontiguousarray(points_Nx4, np.float32)
  n = pts.shape[0]
  cells = 1 << max(int(2 * n - 1).bit_length(), 4)
  keep, inverse = np.empty(n, np.int32), np.empty(n, np.int32)
  k = K.thin_voxels(pts, float(voxel), keep, inverse, np.empty(cells, np.int64), np.full(cells, -1, np.int32))
  return keep[:k], inverse


def stride_thin(points_Nx4: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
  """(keep_K, inverse_N): every k-th finite point of the scan in its own order, and for every row
  the slot of the kept point at or before it among the finite rows (-1 where not finite).
  `eval.input_stride`'s thinning: for scans in sensor order (a KITTI .bin runs ring by ring, each
  an azimuth sweep), so that a point's kept neighbour is the one k - 1 or fewer steps before it."""
  finite = np.nonzero(np.isfinite(np.asarray(points_Nx4, np.float32)).all(axis=1))[0].astype(np.int32)
  inverse = np.full(np.asarray(points_Nx4).shape[0], -1, np.int32)
  inverse[finite] = np.arange(finite.size, dtype=np.int32) // int(k)
  return finite[::int(k)], inverse


class NetworkPredictor:
  """The trained network on one scan at a time (module docstring)."""

  def __init__(self, config, variables, tta: bool, step_fn=None):
    self.config = validate(config, "the network predictor's config")
    self.head2 = bool(config.model.head2)
    self.tta = bool(tta)
    self.variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
    self.step_fn = step_fn or make_eval_step(config)
    self._history = ScanHistory(int(config.data.num_past_frames) + 1, frame_step(config))
    self.input_voxel = float(config.eval.input_voxel)
    self.input_stride = int(config.eval.input_stride)
    self.moving_threshold = moving_threshold(config)
    if not self.input_voxel >= 0.0:
      raise ConfigError(f"eval.input_voxel={config.eval.input_voxel!r}: expected a voxel edge >= 0 (m; 0: off)")
    if self.input_stride < 1 or (self.input_stride > 1 and self.input_voxel > 0.0):
      raise ConfigError(f"eval.input_stride={self.input_stride}: expected 1 (off) or more, and not both it and "
                        f"eval.input_voxel")
    self._memory = None
    self._since_reset = 0

  def prepare(self, points_Nx4: np.ndarray, pose_4x4: np.ndarray, new_sequence: bool, name: str = "") -> _Prepared:
    """Host work of one scan (may run ahead in another thread, in scan order): its window."""
    if new_sequence:
      self._history.reset()
    inverse = None
    if self.input_voxel > 0.0:
      keep, inverse = voxel_thin(points_Nx4, self.input_voxel)
      points_Nx4 = points_Nx4[keep]
    elif self.input_stride > 1:
      keep, inverse = stride_thin(points_Nx4, self.input_stride)
      points_Nx4 = points_Nx4[keep]
    window = eval_window(self._history.push(scan_frame(points_Nx4, pose_4x4)), self.config, name=name)
    return _Prepared(flip_window(window, self.config, self.tta), window["index_P"], window["num_points"],
                     new_sequence, inverse)

  def dispatch(self, prep: _Prepared):
    """Starts the step (JAX runs it asynchronously); `collect` waits for it. Scans are dispatched
    in order; the next may be dispatched before the last is collected."""
    e = self.config.eval
    restart = prep.new_sequence and (self._memory is None or e.feature_memory_reset == "sequence")
    if restart or self._memory is None or (0 < e.feature_memory_reset_every <= self._since_reset):
      self._memory = model.initial_memory(self.variables["params"], self.config, 4 if self.tta else 1)
      self._since_reset = 0
    self._since_reset += 1
    t0 = time.perf_counter()
    motion, movable, self._memory = self.step_fn(self.variables, self._memory, prep.batch)
    return prep, motion, movable, t0

  def collect(self, handle) -> Prediction:
    """The dispatched step's output mapped back onto every point of the scan."""
    prep, motion, movable, t0 = handle
    e = self.config.eval
    motion = np.asarray(motion)
    movable = None if movable is None else np.asarray(movable)
    net_ms = (time.perf_counter() - t0) * 1e3
    inv = prep.inverse_N
    n = prep.num_points if inv is None else inv.shape[0]   # thinned: every point of the scan
    probs, raw = np.zeros((n, 3), np.float32), np.zeros(n, np.int32)
    mov = None if movable is None else np.zeros(n, np.int32)
    mov_probs = None if movable is None else np.zeros((n, 3), np.float32)
    outputs = (motion, _NO_ROWS if movable is None else movable, e.raw_label == "static_moving", probs, raw,
               _NO_ROWS if mov_probs is None else mov_probs, _NO_LABELS if mov is None else mov)
    if inv is None:
      K.map_back(prep.index_P, *outputs)
    else:
      K.map_back_spread(prep.index_P, inv, prep.num_points, *outputs)
    if self.moving_threshold != 0.5:
      threshold_moving(probs, raw, self.moving_threshold)
    return Prediction(raw, probs, mov, int(prep.index_P.shape[-1]), net_ms, mov_probs)


_NO_ROWS = np.zeros((0, 3), np.float32)
_NO_LABELS = np.zeros(0, np.int32)
