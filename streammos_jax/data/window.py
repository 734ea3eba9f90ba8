"""The network's input for one frame at test time: the eval window (DESIGN "Data").

A window for frame t holds frames [t, t-1, ..., t-N] (N = data.num_past_frames) moved into frame
t with inv(P_t) @ P_{t-n} and cropped; at a sequence start, missing predecessors repeat the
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
  finite = np.all(np.isfinite(pts), axis=1)
  pts_f = pts[finite]
  return ScanFrame(np.ascontiguousarray(pts_f[:, :3]), pts_f[:, 3].copy(),
                   np.nonzero(finite)[0].astype(np.int32), int(pts.shape[0]), np.asarray(pose_4x4, np.float64))


def eval_window(frames: list[ScanFrame], config, pad_to: int | None = None, name: str = "") -> dict:
  """The window of frames[0] (newest first, F = data.num_past_frames + 1 of them).

  Returns feats_FxPx7, coords_FxPx4, valid_FxP, index_P (slot -> original point, -1 padding) and
  num_points (the current scan's size). `pad_to` forces a size at least the largest frame's
  (windows that must stack); ValueError naming `name` when it is smaller.
  """
  grid, sensor = config.grid, config.sensor
  F = int(config.data.num_past_frames) + 1
  if len(frames) != F:
    raise ValueError(f"{name}: eval window needs {F} frames, got {len(frames)}")
  inv_t = np.linalg.inv(frames[0].pose_4x4)
  placed = []
  for fr in frames:
    m = inv_t @ fr.pose_4x4   # frame t-n -> frame t
    xyz = fr.xyz_Nx3 @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
    placed.append((xyz, np.nonzero(features.crop_mask(xyz, grid))[0]))
  most = max(keep.size for _, keep in placed)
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
  for n, (fr, (xyz, keep)) in enumerate(zip(frames, placed)):
    valid[n, :keep.size] = True
    pts = xyz[keep]
    feats[n, :keep.size] = features.point_features(pts, fr.remission_N[keep], grid)
    coords[n, :keep.size] = features.point_coords(pts, grid, sensor)
    if n == 0:
      index[:keep.size] = fr.orig_index_N[keep]
  return {"feats_FxPx7": feats, "coords_FxPx4": coords, "valid_FxP": valid, "index_P": index,
          "num_points": frames[0].num_points}


class ScanHistory:
  """The last F scans of the current sequence, newest first, for `eval_window`."""

  def __init__(self, num_frames: int):
    self._scans: collections.deque = collections.deque(maxlen=int(num_frames))

  def reset(self) -> None:
    self._scans.clear()

  def push(self, scan: ScanFrame) -> list[ScanFrame]:
    """Adds the newest scan; returns F scans, the earliest repeated at a sequence start."""
    self._scans.appendleft(scan)
    frames = list(self._scans)
    return frames + [frames[-1]] * (self._scans.maxlen - len(frames))
