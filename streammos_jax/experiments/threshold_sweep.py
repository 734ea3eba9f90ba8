"""Moving IoU on held-out scans against `eval.moving_threshold`, to choose it on training data.

    python -m streammos_jax.experiments.threshold_sweep runs/recipe/ckpt_s0 [W ...] \\
        --data-root $STREAMMOS_SHARED/data/semantickitti-train --sequences 01,10 \\
        [--thresholds 0.3,0.4,0.5,0.6,0.7,0.8,0.9,0.95] [--tta] [--json sweep.json]

Streams each checkpoint once over the sequences (raw labels, memory carried; without TTA, as the
in-training validation does, unless `--tta` asks for the four flips), relabels every scan at each
threshold (a point is moving when p(moving) / (p(static) + p(moving)) > t; 0.5 is the argmax) and
prints moving IoU, precision and recall per checkpoint and threshold, then the mean over
checkpoints with the number of them each threshold helps and hurts against the argmax. Meant for the held-out training sequences: it
refuses the real mini folder (semantickitti-mini, the measuring set).
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

THRESHOLDS = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95)


def sweep(seg, frames, thresholds=THRESHOLDS) -> dict[float, dict[str, float]]:
  """{threshold: {iou, precision, recall}} of one Segmenter (argmax labels) streamed over `frames`."""
  from streammos_jax.evaluation.metric import confusion, moving_iou, precision_recall
  from streammos_jax.segment.network import threshold_moving
  conf = {t: np.zeros((3, 3), np.int64) for t in thresholds}
  seg.reset()
  for frame, labels in seg.stream(frames):
    if frame.labels_N is None:
      continue
    probs = seg.last.prediction.probs_Nx3
    for t in thresholds:
      pred = labels["raw"].astype(np.int32)
      if t != 0.5:
        threshold_moving(probs, pred, t)
      conf[t] += confusion(pred, frame.truth_N)
  out = {}
  for t, c in conf.items():
    precision, recall = precision_recall(c)
    out[t] = {"iou": float(moving_iou(c)), "precision": float(precision), "recall": float(recall)}
  return out


def summary(results: dict[str, dict[float, dict]]) -> dict[float, dict]:
  """Per threshold: mean and worst IoU over checkpoints, and how many it helps / hurts vs 0.5
  (every result holds 0.5, the argmax)."""
  out = {}
  base = np.array([r[0.5]["iou"] for r in results.values()])
  for t in next(iter(results.values())):
    ious = np.array([r[t]["iou"] for r in results.values()])
    out[t] = {"mean": float(ious.mean()), "worst": float(ious.min()),
              "better": int((ious > base).sum()), "worse": int((ious < base).sum())}
  return out


def markdown(results: dict, summ: dict) -> str:
  ts = list(summ)
  lines = ["| checkpoint | " + " | ".join(f"t = {t}" for t in ts) + " |", "|---" * (len(ts) + 1) + "|"]
  for name, r in results.items():
    lines.append(f"| {name} | " + " | ".join(f"{100 * r[t]['iou']:.2f}" for t in ts) + " |")
  lines.append("| **mean** | " + " | ".join(f"**{100 * summ[t]['mean']:.2f}**" for t in ts) + " |")
  lines.append("| worst | " + " | ".join(f"{100 * summ[t]['worst']:.2f}" for t in ts) + " |")
  lines.append("| better / worse than 0.5 | " + " | ".join(f"{summ[t]['better']} / {summ[t]['worse']}" for t in ts) + " |")
  return "\n".join(lines)


def is_mini(root: str) -> bool:
  """Whether `root` is the real mini folder (by name, or the shared one)."""
  if os.path.basename(os.path.normpath(root)) == "semantickitti-mini":
    return True
  shared = os.environ.get("STREAMMOS_SHARED")
  mini = os.path.join(shared, "data", "semantickitti-mini") if shared else ""
  return bool(mini) and os.path.isdir(root) and os.path.isdir(mini) and os.path.samefile(root, mini)


def _thresholds(text: str) -> tuple[float, ...]:
  try:
    ts = tuple(float(x) for x in text.split(",") if x.strip())
  except ValueError:
    raise argparse.ArgumentTypeError(f"{text!r}: expected numbers separated by commas, e.g. 0.5,0.7")
  if not ts or not all(0.0 < t < 1.0 for t in ts):
    raise argparse.ArgumentTypeError(f"{text!r}: every threshold must lie strictly between 0 and 1")
  return ts


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.threshold_sweep",
                              description=__doc__.splitlines()[0])
  p.add_argument("checkpoints", nargs="+", help="train.py workdirs (or checkpoint folders)")
  p.add_argument("--stage", type=int, default=None)
  p.add_argument("--data-root", required=True, help="a SemanticKITTI folder of held-out labelled scans")
  p.add_argument("--sequences", default="01,10")
  p.add_argument("--thresholds", type=_thresholds, default=THRESHOLDS)
  p.add_argument("--tta", action=argparse.BooleanOptionalAction, default=False,
                 help="4-flip test-time augmentation (default: off, as the in-training validation)")
  p.add_argument("--json", default=None)
  args = p.parse_args(argv)
  seqs = [s.strip() for s in args.sequences.split(",") if s.strip()]
  if is_mini(args.data_root):
    print(f"error: --data-root {args.data_root}: the real mini set is for measuring only; choose the "
          f"threshold on held-out training sequences (semantickitti-train 01,10)", file=sys.stderr)
    return 2
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.errors import CheckpointError
  from streammos_jax.segment import Segmenter
  thresholds = tuple(sorted(set(args.thresholds) | {0.5}))
  results = {}
  try:
    frames = list(kitti_frames(args.data_root, seqs))
    for ckpt in args.checkpoints:
      seg = Segmenter.from_checkpoint(ckpt, stage=args.stage, variants=("raw",), moving_threshold=0.5,
                                    tta=args.tta)
      results[ckpt] = sweep(seg, frames, thresholds)
      print(f"{ckpt}: " + ", ".join(f"{t}: {100 * r['iou']:.2f}" for t, r in results[ckpt].items()),
            file=sys.stderr, flush=True)
  except (CheckpointError, OSError, ValueError) as e:   # DataError and ConfigError are ValueErrors
    print(f"error: {e}", file=sys.stderr)
    return 1
  summ = summary(results)
  print(markdown(results, summ))
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"results": {c: {str(t): v for t, v in r.items()} for c, r in results.items()},
                 "summary": {str(t): v for t, v in summ.items()}}, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
