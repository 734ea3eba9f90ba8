"""A non-learned moving-object baseline scored by the same evaluation as the network.

A point of scan t (finite, inside the crop) is moving (2) when it lies farther than `threshold_m`
from every point of each aligned previous scan t-o, o in `offsets`, else static (1); points outside
the crop or non-finite get 0. Equivalently: moving when min_o dist(p, scan_{t-o}) > threshold_m.
The previous scans are aligned with inv(P_t) @ P_{t-o}; we instead move the query points into each
past scan's own frame (inv(P_{t-o}) @ P_t, distances are invariant) so that every scan's KD-tree is
built once per sequence and reused by the later frames that look back at it.

Offsets count frames (positions in the sequence). At a sequence start an offset reaching before
the first frame falls back to the first frame (the dataset's windows do the same); the frame itself
is never its own reference, so the first frame of a sequence is all static, and a previous scan with
no finite point gives no evidence. Past scans use all their finite points (not only the crop), so a
point near the crop border still finds its match just outside it.

Which offsets: a 1-frame gap (0.1 s) lets slow objects, and the sides of objects moving along their
length, match their own previous points; longer gaps separate them but see more newly disoccluded
background, and a single gap flags ground points that fall between the rings of the earlier scan.
Requiring the point to be far from several well-spaced scans (AND over offsets) removes most of
those. `--offsets auto` (CLI default) picks the offset set jointly with the threshold on the
validation split (`select_params`, grid OFFSET_CANDIDATES x THRESHOLDS). Measured on the simulator's
small preset (val 04, raw moving IoU): offsets 1,2 (the network's N = 2) 17.4 % at best (0.2 m),
5 alone 29.2 %, 3,5 27.6 %, 5,10 36.1 %, 5,10,15 43.5 %, 5,10,15,20 44.1 % (chosen, 0.4 m),
10,20,30 38.0 %; the function default stays 1..N to match the network's window.

    python -m streammos_jax.evaluation.baseline --config configs/small.py --threshold auto --offsets auto
"""
from __future__ import annotations

import argparse
import sys
import time
from typing import Iterable, Iterator, Sequence

import numpy as np
from scipy.spatial import cKDTree

from streammos_jax.data import features
from streammos_jax.data.frames import Frame
from streammos_jax.evaluation import metric
from streammos_jax.segment.network import Prediction

THRESHOLDS = (0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0)
# Offset sets tried by `--offsets auto` (the network's default N = 2 gives (1, 2)).
OFFSET_CANDIDATES = ((1,), (1, 2), (3,), (5,), (10,), (3, 5), (5, 10), (2, 5, 10), (5, 10, 15),
                     (5, 10, 15, 20), (10, 20, 30))


def default_offsets(config, past_frames: int | None = None) -> tuple[int, ...]:
  """Offsets 1..N with N = past_frames or config.data.num_past_frames."""
  n = int(config.data.num_past_frames if past_frames is None else past_frames)
  if n < 1:
    raise ValueError(f"baseline: need at least one previous scan, got past_frames={n}")
  return tuple(range(1, n + 1))


def _check_offsets(offsets: Sequence[int]) -> tuple[int, ...]:
  out = tuple(sorted({int(o) for o in offsets}))
  if not out or out[0] < 1:
    raise ValueError(f"baseline: offsets must be positive frame counts, got {tuple(offsets)}")
  return out


class _DistanceHistory:
  """KD-trees and poses of the current sequence's scans, by position since the sequence start."""

  def __init__(self, offsets: Sequence[int], grid, bound_m: float):
    self.offsets, self.grid, self.bound_m = _check_offsets(offsets), grid, float(bound_m)
    self.reset()

  def reset(self) -> None:
    self.trees: dict[int, cKDTree | None] = {}
    self.poses: dict[int, np.ndarray] = {}
    self.pos = -1

  def distances(self, scan_Nx4: np.ndarray, pose_4x4: np.ndarray) -> tuple[np.ndarray, dict]:
    """(inside_N, {offset: dist_M}) of the next scan: dist_M (float64, over the inside points) is
    the distance to the nearest point of scan t-offset, inf beyond `bound_m`; offsets whose
    reference is the scan itself (sequence start) are absent."""
    self.pos += 1
    pos = self.pos
    finite_N = np.all(np.isfinite(scan_Nx4), axis=1)
    self.trees[pos] = cKDTree(scan_Nx4[finite_N, :3].astype(np.float64)) if finite_N.any() else None
    self.poses[pos] = pose_4x4
    inside_N = features.crop_mask(scan_Nx4[:, :3], self.grid)
    xyz_Mx3 = scan_Nx4[inside_N, :3].astype(np.float64)
    dists: dict[int, np.ndarray] = {}
    for o in self.offsets:
      ref = max(pos - o, 0)
      tree = self.trees[ref]
      if ref == pos or tree is None:
        continue
      m_4x4 = np.linalg.inv(self.poses[ref]) @ pose_4x4   # current frame -> frame of scan t-o
      q_Mx3 = xyz_Mx3 @ m_4x4[:3, :3].T + m_4x4[:3, 3]
      d_M, _ = tree.query(q_Mx3, k=1, distance_upper_bound=self.bound_m, workers=-1)
      dists[o] = d_M
    for old in [k for k in self.trees if 0 < k <= pos - self.offsets[-1]]:
      del self.trees[old], self.poses[old]   # position 0 stays: the fallback reference at a sequence start
    return inside_N, dists


def _frame_distances(config, frames: Iterable[Frame], offsets: Sequence[int], bound_m: float
                     ) -> Iterator[tuple[Frame, np.ndarray, dict]]:
  """Per frame of a source: (frame, inside_N, {offset: dist_M}) (see `_DistanceHistory`)."""
  history = _DistanceHistory(offsets, config.grid, bound_m)
  prev_seq = None
  for frame in frames:
    if frame.seq != prev_seq:
      history.reset()
      prev_seq = frame.seq
    inside, dists = history.distances(frame.points_Nx4, frame.pose_4x4)
    yield frame, inside, dists


def _labels(inside_N: np.ndarray, dists: dict, offsets: Sequence[int], threshold_m: float) -> np.ndarray:
  """int32 [N]: 0 outside the crop / non-finite, 2 where min over offsets > threshold, else 1."""
  raw_N = inside_N.astype(np.int32)
  use = [dists[o] for o in offsets if o in dists]
  if use:
    dmin_M = np.min(np.stack(use), axis=0)
    raw_N[inside_N] = np.where(dmin_M > threshold_m, 2, 1)
  return raw_N


class BaselinePredictor:
  """The distance baseline as the Segmenter's predictor (raw labels; no movable head)."""
  head2 = False

  def __init__(self, config, threshold_m: float, offsets: Sequence[int] | None = None,
               past_frames: int | None = None):
    """offsets defaults to 1..N (N = past_frames or config.data.num_past_frames)."""
    self.offsets = _check_offsets(offsets) if offsets is not None else default_offsets(config, past_frames)
    self.threshold_m = float(threshold_m)
    self._history = _DistanceHistory(self.offsets, config.grid, self.threshold_m)

  def prepare(self, points_Nx4: np.ndarray, pose_4x4: np.ndarray, new_sequence: bool, name: str = ""):
    return points_Nx4, pose_4x4, new_sequence

  def collect(self, handle: Prediction) -> Prediction:
    return handle

  def dispatch(self, prep) -> Prediction:
    """Labels the scan right away (host code: nothing to wait for in `collect`)."""
    points_Nx4, pose_4x4, new_sequence = prep
    if new_sequence:
      self._history.reset()
    t0 = time.perf_counter()
    inside, dists = self._history.distances(points_Nx4, pose_4x4)
    raw_N = _labels(inside, dists, self.offsets, self.threshold_m)
    probs_Nx3 = np.zeros((raw_N.size, 3), np.float32)
    seen = raw_N > 0
    probs_Nx3[np.nonzero(seen)[0], raw_N[seen]] = 1.0
    return Prediction(raw_N, probs_Nx3, None, 0, (time.perf_counter() - t0) * 1e3)


def select_params(config, val_frames: Iterable[Frame], candidates: Sequence[float] = THRESHOLDS,
                  offset_candidates: Sequence[Sequence[int]] = OFFSET_CANDIDATES
                  ) -> tuple[tuple[int, ...], float, dict]:
  """Best (offsets, threshold) by raw moving IoU on the validation frames (no voting).

  One pass: each frame's nearest distances are computed once per offset and thresholded for every
  candidate. Returns (offsets, threshold, {(offsets, threshold): iou}); ties go to the earlier
  candidate. Raises ValueError when no candidate has a defined IoU (no moving points at all).
  """
  sets = [_check_offsets(s) for s in offset_candidates]
  thrs = [float(t) for t in candidates]
  if not sets or not thrs:
    raise ValueError("select_params: need at least one offset set and one threshold")
  union = sorted({o for s in sets for o in s})
  conf = {(s, t): np.zeros((3, 3), np.int64) for s in sets for t in thrs}
  for frame, inside, dists in _frame_distances(config, val_frames, union, max(thrs)):
    truth = frame.truth_N
    if truth is None:
      continue
    for s in sets:
      for t in thrs:
        conf[(s, t)] += metric.confusion(_labels(inside, dists, s, t), truth)
  scores = {k: metric.moving_iou(c) for k, c in conf.items()}
  best = None
  for k, v in scores.items():   # insertion order = candidate order, so ties keep the earlier one
    if not np.isnan(v) and (best is None or v > scores[best]):
      best = k
  if best is None:
    raise ValueError("select_params: moving IoU undefined for every candidate (no labelled moving "
                     "points and none predicted in the validation split)")
  return best[0], best[1], scores


def select_threshold(config, val_frames: Iterable[Frame], candidates: Sequence[float] = THRESHOLDS,
                     past_frames: int | None = None, offsets: Sequence[int] | None = None
                     ) -> tuple[float, dict[float, float]]:
  """Threshold with the best raw moving IoU on the validation frames; returns (best, {threshold: iou})."""
  offsets = _check_offsets(offsets) if offsets is not None else default_offsets(config, past_frames)
  _, best, scores = select_params(config, val_frames, candidates, [offsets])
  return best, {t: v for (_, t), v in scores.items()}


# ----------------------------------------------------------------------------------------- CLI

def _parse_offsets(text: str) -> tuple[int, ...] | None:
  if text == "auto":
    return None
  try:
    return _check_offsets([int(x) for x in text.split(",") if x.strip()])
  except ValueError as e:
    raise argparse.ArgumentTypeError(f"--offsets: expected 'auto' or e.g. 1,2 ({e})") from None


def _parse_threshold(text: str) -> float | None:
  if text == "auto":
    return None
  try:
    v = float(text)
  except ValueError:
    raise argparse.ArgumentTypeError(f"--threshold: expected 'auto' or metres, got {text!r}") from None
  if not v > 0:
    raise argparse.ArgumentTypeError(f"--threshold must be > 0, got {v}")
  return v


def main(argv: list[str] | None = None) -> int:
  """`python -m streammos_jax.evaluation.baseline`: the baseline's table; returns the exit status."""
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.evaluation.baseline",
                               description="Non-learned distance baseline through the StreamMOS evaluation.")
  ap.add_argument("--config", default="small", metavar="NAME|FILE",
                  help="config name or .py file (default: small)")
  ap.add_argument("--data-root", default=None, help="default: config.data.root")
  ap.add_argument("--split", default="test", choices=("train", "val", "test"))
  ap.add_argument("--threshold", type=_parse_threshold, default=None, metavar="auto|METRES",
                  help="auto (default): best raw moving IoU on the val split")
  ap.add_argument("--offsets", type=_parse_offsets, default=None, metavar="auto|O1,O2,...",
                  help="past-frame offsets; auto (default): chosen with the threshold on val; "
                       "the network's window is 1..N")
  ap.add_argument("--max-frames", type=int, default=-1)
  ap.add_argument("--no-progress", action="store_true")
  args = ap.parse_args(argv)

  from streammos_jax.config import load_config
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.errors import USER_ERRORS
  from streammos_jax.evaluation.run import evaluate, format_table, json_line
  from streammos_jax.segment import Segmenter
  from streammos_jax.synthetic.simulate import ensure_generated
  try:
    config = load_config(args.config)
    if args.data_root:
      config.data.root = args.data_root
    config.model.head2 = False   # no movable head: raw and V only
    ensure_generated(config)
    root = config.data.root
    offsets, threshold, scores = args.offsets, args.threshold, None
    if offsets is None or threshold is None:
      val_seqs = list(config.data.val_sequences)
      offset_sets = OFFSET_CANDIDATES if offsets is None else [offsets]
      thresholds = THRESHOLDS if threshold is None else [threshold]
      offsets, threshold, scores = select_params(config, kitti_frames(root, val_seqs, args.max_frames),
                                                 thresholds, offset_sets)
      print(f"validation ({','.join(val_seqs)}) raw moving IoU (%) by offsets x threshold (m):")
      print(f"{'offsets':<12}" + "".join(f"{t:>7.2f}" for t in thresholds))
      for s in offset_sets:
        s = tuple(sorted(set(s)))
        print(f"{','.join(map(str, s)):<12}" + "".join(f"{100 * scores[(s, t)]:>7.2f}" for t in thresholds))
    seqs = list(config.data[f"{args.split}_sequences"])
    seg = Segmenter(config, predictor=BaselinePredictor(config, threshold, offsets))
    result = evaluate(seg, kitti_frames(root, seqs, args.max_frames), progress=not args.no_progress)
  except USER_ERRORS + (ValueError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  result.update({"method": "distance_baseline", "threshold_m": threshold, "offsets": list(offsets),
                 "data_root": root, "split": args.split, "sequences": seqs})
  if scores is not None:
    result["val_moving_iou"] = scores[(offsets, threshold)]
  print(f"non-learned baseline: offsets {','.join(map(str, offsets))}, threshold {threshold:g} m; "
        f"data {root}, {args.split} sequences {','.join(seqs)} "
        f"(rows 'raw network' / 'StreamMOS-V' = the baseline raw / with voxel voting)")
  print(format_table(result))
  print(json_line(result))
  return 0


if __name__ == "__main__":
  sys.exit(main())
