"""A non-learned moving-object baseline scored by the same evaluation as the network (issue 6).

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
from typing import Iterator, Sequence

import numpy as np
from scipy.spatial import cKDTree

from streammos_jax.data import features
from streammos_jax.evaluation import metric
from streammos_jax.evaluation.inference import FrameResult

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


def _frame_distances(config, dataset, offsets: Sequence[int], bound_m: float, max_frames: int = -1
                     ) -> Iterator[tuple]:
  """Per frame: (seq, idx, scan_Nx4, pose_4x4, truth_N|None, inside_N, {offset: dist_M}, ms).

  dist_M (float64, over the inside points) is the distance to the nearest point of scan t-offset,
  inf beyond `bound_m`; offsets whose reference is the frame itself (sequence start) are absent.
  """
  offsets = _check_offsets(offsets)
  frames = dataset.frames if max_frames <= 0 else dataset.frames[:max_frames]
  trees: dict[int, cKDTree | None] = {}   # by position in the current sequence
  poses: dict[int, np.ndarray] = {}
  prev_seq, order, position = None, [], {}
  for seq, idx in frames:
    if seq != prev_seq:
      trees.clear()
      poses.clear()
      order = dataset.sequence_frames(seq)
      position = {i: p for p, i in enumerate(order)}
      prev_seq = seq
    t0 = time.perf_counter()
    pos = position[idx]
    scan_Nx4 = dataset.scan(seq, idx)
    pose_4x4 = dataset.pose(seq, idx)
    finite_N = np.all(np.isfinite(scan_Nx4), axis=1)
    trees[pos] = cKDTree(scan_Nx4[finite_N, :3].astype(np.float64)) if finite_N.any() else None
    poses[pos] = pose_4x4
    inside_N = features.crop_mask(scan_Nx4[:, :3], config.grid)
    xyz_Mx3 = scan_Nx4[inside_N, :3].astype(np.float64)
    dists: dict[int, np.ndarray] = {}
    for o in offsets:
      ref = max(pos - o, 0)
      if ref == pos:
        continue
      if ref not in trees:   # a frame skipped by max_frames or evicted: build it now
        ref_scan = dataset.scan(seq, order[ref])
        ok = np.all(np.isfinite(ref_scan), axis=1)
        trees[ref] = cKDTree(ref_scan[ok, :3].astype(np.float64)) if ok.any() else None
        poses[ref] = dataset.pose(seq, order[ref])
      tree = trees[ref]
      if tree is None:
        continue
      m_4x4 = np.linalg.inv(poses[ref]) @ pose_4x4   # current frame -> frame of scan t-o
      q_Mx3 = xyz_Mx3 @ m_4x4[:3, :3].T + m_4x4[:3, 3]
      d_M, _ = tree.query(q_Mx3, k=1, distance_upper_bound=bound_m, workers=-1)
      dists[o] = d_M
    for old in [k for k in trees if 0 < k <= pos - offsets[-1]]:
      del trees[old], poses[old]   # position 0 stays: the fallback reference at a sequence start
    ms = (time.perf_counter() - t0) * 1e3
    truth_N = dataset.labels(seq, idx) if dataset.has_labels(seq, idx) else None
    yield seq, idx, scan_Nx4, pose_4x4, truth_N, inside_N, dists, ms


def _labels(inside_N: np.ndarray, dists: dict, offsets: Sequence[int], threshold_m: float) -> np.ndarray:
  """int32 [N]: 0 outside the crop / non-finite, 2 where min over offsets > threshold, else 1."""
  raw_N = inside_N.astype(np.int32)
  use = [dists[o] for o in offsets if o in dists]
  if use:
    dmin_M = np.min(np.stack(use), axis=0)
    raw_N[inside_N] = np.where(dmin_M > threshold_m, 2, 1)
  return raw_N


def baseline_predictions(config, dataset, threshold_m: float, past_frames: int | None = None,
                         max_frames: int = -1, offsets: Sequence[int] | None = None
                         ) -> Iterator[FrameResult]:
  """FrameResults of the distance baseline, frame by frame in dataset order (see module doc).

  offsets defaults to 1..N (N = past_frames or config.data.num_past_frames).
  """
  offsets = _check_offsets(offsets) if offsets is not None else default_offsets(config, past_frames)
  for seq, idx, scan, pose, truth, inside, dists, ms in _frame_distances(
      config, dataset, offsets, float(threshold_m), max_frames):
    t0 = time.perf_counter()
    raw_N = _labels(inside, dists, offsets, float(threshold_m))
    probs_Nx3 = np.zeros((raw_N.size, 3), np.float32)
    seen = raw_N > 0
    probs_Nx3[np.nonzero(seen)[0], raw_N[seen]] = 1.0
    ms += (time.perf_counter() - t0) * 1e3
    yield FrameResult(seq=seq, idx=idx, raw_N=raw_N, probs_Nx3=probs_Nx3, movable_N=None,
                      truth_N=truth, xyz_Nx3=scan[:, :3], pose_4x4=pose, net_ms=ms)


def select_params(config, val_dataset, candidates: Sequence[float] = THRESHOLDS,
                  offset_candidates: Sequence[Sequence[int]] = OFFSET_CANDIDATES, max_frames: int = -1
                  ) -> tuple[tuple[int, ...], float, dict]:
  """Best (offsets, threshold) by raw moving IoU on `val_dataset` (no voting).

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
  for _, _, _, _, truth, inside, dists, _ in _frame_distances(config, val_dataset, union, max(thrs),
                                                              max_frames):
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


def select_threshold(config, val_dataset, candidates: Sequence[float] = THRESHOLDS,
                     past_frames: int | None = None, offsets: Sequence[int] | None = None,
                     max_frames: int = -1) -> tuple[float, dict[float, float]]:
  """Threshold with the best raw moving IoU on `val_dataset`; returns (best, {threshold: iou})."""
  offsets = _check_offsets(offsets) if offsets is not None else default_offsets(config, past_frames)
  _, best, scores = select_params(config, val_dataset, candidates, [offsets], max_frames)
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
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.evaluation.baseline",
                               description="Non-learned distance baseline through the StreamMOS evaluation.")
  ap.add_argument("--config", default="configs/small.py")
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

  from streammos_jax import cli
  from streammos_jax.config import load_config
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.evaluation.run import evaluate, format_table, json_line
  try:
    config = load_config(args.config)
    if args.data_root:
      config.data.root = args.data_root
    config.model.head2 = False   # no movable head: raw and V only
    cli.ensure_data(config)
    root = config.data.root
    offsets, threshold, scores = args.offsets, args.threshold, None
    if offsets is None or threshold is None:
      val = SemanticKittiSequences(root, list(config.data.val_sequences), config)
      offset_sets = OFFSET_CANDIDATES if offsets is None else [offsets]
      thresholds = THRESHOLDS if threshold is None else [threshold]
      offsets, threshold, scores = select_params(config, val, thresholds, offset_sets, args.max_frames)
      print(f"validation ({','.join(val.sequences)}) raw moving IoU (%) by offsets x threshold (m):")
      print(f"{'offsets':<12}" + "".join(f"{t:>7.2f}" for t in thresholds))
      for s in offset_sets:
        s = tuple(sorted(set(s)))
        print(f"{','.join(map(str, s)):<12}" + "".join(f"{100 * scores[(s, t)]:>7.2f}" for t in thresholds))
    seqs = list(config.data[f"{args.split}_sequences"])
    dataset = SemanticKittiSequences(root, seqs, config)
    result = evaluate(config, None, dataset, max_frames=args.max_frames, progress=not args.no_progress,
                      results=baseline_predictions(config, dataset, threshold, offsets=offsets,
                                                   max_frames=args.max_frames))
  except cli.user_errors() + (ValueError,) as e:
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
