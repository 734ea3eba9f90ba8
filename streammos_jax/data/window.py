"""The network's input for one frame at test time: the eval window (DESIGN "Data").

A window for frame t holds frames [t, t-k, ..., t-Nk] (N = data.num_past_frames, k = data.frame_step,
1 by default) moved into frame t with inv(P_t) @ P_{t-nk} and cropped; at a sequence start, missing predecessors repeat the
earliest frame. Every frame is padded to one point count, `eval_pad_size` of its largest frame:
`data.eval_points` is the smallest bucket, larger scans (a real HDL-64E scan holds ~120k points in
the crop) go to the next power of two times 1 or 1.5, so the jitted step compiles once per bucket
and no scan is refused. `index_P` maps the current frame's slots back to the original scan.
"""
from __future__ import annotations

import collections
import dataclasses

import numpy as np

from streammos_jax.data import features
from streammos_jax.data import window_kernels as K
from streammos_jax.errors import ConfigError


def eval_pad_size(num_points: int, min_points: int) -> int:
  """Pad size of an eval window holding `num_points` points in a frame (its largest frame).

  `min_points` (data.eval_points) when they fit, else the smallest 2^k or 1.5 * 2^k at least
  `num_points`: few distinct shapes (one compilation each), at most 1.5x padding.
  """
  min_points, num_points = max(int(min_points), 1), int(num_points)
  if num_points <= min_points:
    return min_points
  k = max(int(num_points - 1).bit_length() - 1, 0)   # 2^k < num_points <= 2^(k+1)
  return 3 << (k - 1) if k >= 1 and (3 << (k - 1)) >= num_points else 1 << (k + 1)


@dataclasses.dataclass
class ScanFrame:
  """A scan in its own sensor frame, non-finite points removed, with its pose."""
  xyz_Nx3: np.ndarray           # float32
  remission_N: np.ndarray       # float32
  orig_index_N: np.ndarray      # int32 index into the original scan
  num_points: int               # original scan size
  pose_4x4: np.ndarray          # float64 LiDAR pose


def scan_frame(points_Nx4: np.ndarray, pose_4x4: np.ndarray) -> ScanFrame:
  """The finite points of a float32 [N, 4] scan, as the window builder takes them."""
  pts = np.asarray(points_Nx4, np.float32)
  n = pts.shape[0]
  xyz, rem, index = np.empty((n, 3), np.float32), np.empty(n, np.float32), np.empty(n, np.int32)
  k = K.finite_split(pts, xyz, rem, index)
  return ScanFrame(xyz[:k], rem[:k], index[:k], int(n), np.asarray(pose_4x4, np.float64))


def eval_window(frames: list[ScanFrame], config, pad_to: int | None = None, name: str = "") -> dict:
  """The window of frames[0] (newest first, F = data.num_past_frames + 1 of them).

  Returns feats_FxPx7, coords_FxPx4, valid_FxP, index_P (slot -> original point, -1 padding) and
  num_points (the current scan's size). The range-view pair of coords_FxPx4 is filled for the
  current frame only (the network projects only its points into the range view; the past
  frames' pair is 0). `pad_to` forces a size at least the largest frame's (windows that must
  stack); ValueError naming `name` when it is smaller.

  Each frame is moved with one BLAS product (float32, as before) and then cropped, featured and
  written into the padded arrays by one compiled loop (window_kernels.py, bit for bit
  `features.point_features` / `features.point_coords`).
  """
  grid, sensor = config.grid, config.sensor
  F = int(config.data.num_past_frames) + 1
  if len(frames) != F:
    raise ValueError(f"{name}: eval window needs {F} frames, got {len(frames)}")
  lo, hi = np.asarray(grid.crop_min, np.float64), np.asarray(grid.crop_max, np.float64)
  inv_t = np.linalg.inv(frames[0].pose_4x4)
  moved = []
  for fr in frames:
    m = inv_t @ fr.pose_4x4   # frame t-n -> frame t
    rot, t = fr.xyz_Nx3 @ m[:3, :3].T.astype(np.float32), m[:3, 3].astype(np.float32)
    moved.append((rot, t, K.count_inside(rot, t, lo, hi)))
  most = max(count for _, _, count in moved)
  P = eval_pad_size(most, config.data.eval_points)
  if pad_to is not None:
    if int(pad_to) < most:
      raise ValueError(f"{name}: pad_to={pad_to} is smaller than the {most} points of the window's "
                       f"largest frame")
    P = int(pad_to)
  feats = np.zeros((F, P, features.NUM_FEATURES), np.float32)
  coords = np.zeros((F, P, 4), np.float32)     # host-computed grid coordinates (features.py)
  valid = np.zeros((F, P), bool)
  index = np.full(P, -1, np.int32)
  bev_lo, cell, rv = _grid_constants(grid, sensor)
  for n, (fr, (rot, t, count)) in enumerate(zip(frames, moved)):
    k = K.place_frame(rot, t, fr.remission_N, fr.orig_index_N, lo, hi, bev_lo, cell, rv, n == 0,
                      feats[n], coords[n], index if n == 0 else _NO_INDEX)
    assert k == count, (k, count)
    valid[n, :k] = True
  return {"feats_FxPx7": feats, "coords_FxPx4": coords, "valid_FxP": valid, "index_P": index,
          "num_points": frames[0].num_points}


_NO_INDEX = np.zeros(0, np.int32)


def _grid_constants(grid, sensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """float32 BEV origin and cell (x, y), and fov_up, d_theta, d_phi, pi of the range view, as
  features.point_features / point_coords compute them."""
  bev_lo = np.asarray(grid.crop_min[:2], np.float32)
  cell = features.bev_cell_size(grid).astype(np.float32)
  rv = np.array([np.deg2rad(sensor.fov_up_deg),
                 np.deg2rad(sensor.fov_up_deg - sensor.fov_down_deg) / sensor.rv_height,
                 2.0 * np.pi / sensor.rv_width, np.pi]).astype(np.float32)
  return bev_lo, cell, rv


def frame_step(config) -> int:
  """`data.frame_step`, the scans between two frames of a window (t, t-k, ..., t-Nk); >= 1."""
  step = config.data.frame_step
  if not isinstance(step, int) or isinstance(step, bool) or step < 1:
    raise ConfigError(f"data.frame_step={step!r}: expected a whole number of scans >= 1 (1: t, t-1, t-2)")
  return step


class ScanHistory:
  """The scans of the current sequence that the next windows need, newest first, for `eval_window`:
  F frames `step` scans apart (t, t-step, ..., t-(F-1)*step)."""

  def __init__(self, num_frames: int, step: int = 1):
    self.num_frames, self.step = int(num_frames), int(step)
    self._scans: collections.deque = collections.deque(maxlen=(self.num_frames - 1) * self.step + 1)

  def reset(self) -> None:
    self._scans.clear()

  def push(self, scan: ScanFrame) -> list[ScanFrame]:
    """Adds the newest scan; returns F scans, the earliest repeated at a sequence start."""
    self._scans.appendleft(scan)
    last = len(self._scans) - 1
    return [self._scans[min(n * self.step, last)] for n in range(self.num_frames)]
