"""Evaluation as the benchmark does it: the Segmenter over a source, scored and written by sinks.

    for frame, labels in seg.stream(frames):
      for sink in sinks: sink.add(frame, labels, seg)

`Scorer` keeps the moving IoU per sequence and variant (and per-frame curves), `PredictionWriter`
the benchmark's .label files, `BevRenderer` pictures. Frames without labels stream through (they
feed the memories) and are not scored.
"""
from __future__ import annotations

import json
import os
import time
from typing import Iterable, Sequence

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.data.frames import Frame
from streammos_jax.evaluation.metric import IoUAccumulator, precision_recall
from streammos_jax.segment import Segmenter


class Scorer:
  """Moving IoU, precision and recall per variant over the labelled frames (and per-frame curves)."""

  def __init__(self, variants: Sequence[str]):
    self.variants = list(variants)
    self.acc = {v: IoUAccumulator() for v in self.variants}
    self.curves: dict[tuple[str, str], list] = {}

  def add(self, frame: Frame, labels: dict[str, np.ndarray], seg: Segmenter | None = None) -> None:
    truth = frame.truth_N
    if truth is None:
      return
    for v in self.variants:
      conf = self.acc[v].add(frame.seq, labels[v], truth)
      tp, fp, fn = conf[2, 2], conf[2].sum() - conf[2, 2], conf[:, 2].sum() - conf[2, 2]
      self.curves.setdefault((frame.seq, v), []).append((frame.idx, tp, fp, fn))

  @property
  def labelled(self) -> bool:
    return bool(self.curves)

  def result(self) -> dict:
    if not self.labelled:
      return {}
    pr = {v: precision_recall(self.acc[v].confusion()) for v in self.variants}
    return {"moving_iou": {v: self.acc[v].overall() for v in self.variants},
            "per_sequence": {v: self.acc[v].per_sequence() for v in self.variants},
            "precision": {v: p for v, (p, _) in pr.items()}, "recall": {v: r for v, (_, r) in pr.items()}}


def final_variant(variants: Sequence[str]) -> str:
  """The labels a benchmark submission holds: VI where the model has it, else V."""
  return "VI" if "VI" in variants else "V"


class PredictionWriter:
  """OUT/sequences/<seq>/predictions/<frame>.label of the final variant (SemanticKITTI ids)."""

  def __init__(self, out_dir: str, variant: str):
    self.out_dir, self.variant = out_dir, variant

  def add(self, frame: Frame, labels: dict[str, np.ndarray], seg: Segmenter | None = None) -> None:
    kitti_io.write_predictions(os.path.join(self.out_dir, "sequences", frame.seq, "predictions",
                                            f"{frame.idx:06d}.label"), labels[self.variant])


class BevRenderer:
  """A bird's-eye picture of every frame, and IoU-over-time plots at the end (`close`)."""

  def __init__(self, render_dir: str, config, variant: str, scorer: Scorer):
    self.dir, self.config, self.variant, self.scorer = render_dir, config, variant, scorer

  def add(self, frame: Frame, labels: dict[str, np.ndarray], seg: Segmenter | None = None) -> None:
    from streammos_jax.evaluation.render import save_bev
    save_bev(os.path.join(self.dir, frame.seq, f"{frame.idx:06d}.png"), frame.points_Nx4[:, :3],
             labels[self.variant], frame.truth_N, self.config.grid.crop_min, self.config.grid.crop_max,
             title=f"seq {frame.seq} scan {frame.idx:06d}: {self.variant}")

  def close(self) -> None:
    if self.scorer.labelled:
      _plot_curves(self.dir, self.scorer.curves, self.scorer.variants)


def _pct(xs: list[float], q: float) -> float:
  return float(np.percentile(xs, q)) if xs else float("nan")


def evaluate(seg: Segmenter, frames: Iterable[Frame], *, out_dir: str | None = None,
             render_dir: str | None = None, progress: bool = True, total: int | None = None,
             sinks: Sequence = (), scorer: Scorer | None = None) -> dict:
  """Streams `frames` through `seg`; returns IoUs, precision and recall per variant, and timings.

  `sinks` are more objects with `add(frame, labels, seg)` (extra statistics); `total` (the progress
  bar's) defaults to `len(frames)` where the source has one; `scorer` is one to add to (shared
  over several calls, as the real-data table over its folders), else a new one.
  """
  from tqdm import tqdm
  if total is None and hasattr(frames, "__len__"):
    total = len(frames)
  scorer = scorer if scorer is not None else Scorer(seg.variants)
  final = final_variant(seg.variants)
  all_sinks = [scorer] + ([PredictionWriter(out_dir, final)] if out_dir else [])
  renderer = BevRenderer(render_dir, seg.config, final, scorer) if render_dir else None
  all_sinks += ([renderer] if renderer else []) + list(sinks)
  frame_ms, count = [], 0
  t_prev = time.perf_counter()
  for frame, labels in tqdm(seg.stream(frames), total=total, disable=not progress, desc="evaluate",
                            dynamic_ncols=True):
    for sink in all_sinks:
      sink.add(frame, labels, seg)
    count += 1
    now = time.perf_counter()
    frame_ms.append((now - t_prev) * 1e3)
    t_prev = now
  if renderer:
    renderer.close()
  t = seg.timing_ms()
  result = {"frames": count, "labelled": scorer.labelled,
            "timing_ms": {"network_median": t["network_median"], "network_p90": t["network_p90"],
                          "voting_median": t["voting_median"], "voting_p90": t["voting_p90"],
                          "frame_median": _pct(frame_ms[1:], 50), "frame_p90": _pct(frame_ms[1:], 90)}}
  if seg.pad_sizes:
    result["pad_sizes"] = sorted(seg.pad_sizes)   # the point buckets the network was run at
  result.update(scorer.result())
  return result


def _plot_curves(render_dir: str, curves: dict, variants: list[str]) -> None:
  """Per sequence: moving IoU of each frame (over its own points) against the frame index."""
  from streammos_jax.evaluation.render import save_curve_plot
  for seq in sorted({s for s, _ in curves}):
    series = {}
    for v in variants:
      rows = np.array(curves.get((seq, v), []), np.float64)
      if len(rows):
        denom = rows[:, 1] + rows[:, 2] + rows[:, 3]
        iou = np.where(denom > 0, rows[:, 1] / np.maximum(denom, 1), np.nan)
        series[v] = (rows[:, 0], 100 * iou)
    save_curve_plot(os.path.join(render_dir, f"iou_over_time_{seq}.png"), series, "frame", "moving IoU (%)",
                    f"sequence {seq}")


def format_table(result: dict) -> str:
  """A plain-text table: moving IoU per sequence and overall for raw / V / VI, then timings."""
  lines = []
  if result.get("labelled"):
    variants = list(result["moving_iou"])
    seqs = sorted(next(iter(result["per_sequence"].values())))
    names = {"raw": "raw network", "V": "StreamMOS-V (VBV)", "VI": "StreamMOS-VI (VBV+IBV)"}
    head = (f"{'moving IoU (%)':<26}" + "".join(f"{s:>8}" for s in seqs) + f"{'overall':>9}"
            + f"{'precision':>11}{'recall':>8}")
    lines += [head, "-" * len(head)]
    nan = float("nan")
    for v in variants:
      per = result["per_sequence"][v]
      lines.append(f"{names.get(v, v):<26}" + "".join(f"{100 * per.get(s, nan):>8.2f}" for s in seqs)
                   + f"{100 * result['moving_iou'][v]:>9.2f}"
                   + f"{100 * result.get('precision', {}).get(v, nan):>11.2f}"
                   + f"{100 * result.get('recall', {}).get(v, nan):>8.2f}")
  t = result["timing_ms"]
  lines.append(f"frames {result['frames']}; ms/frame network median {t['network_median']:.1f} "
               f"(p90 {t['network_p90']:.1f}), voting median {t['voting_median']:.1f} "
               f"(p90 {t['voting_p90']:.1f}), whole frame median {t['frame_median']:.1f}"
               + (f"; points per frame padded to {', '.join(map(str, result['pad_sizes']))}"
                  if result.get("pad_sizes") else ""))
  return "\n".join(lines)


def json_line(result: dict) -> str:
  return json.dumps(result, default=float, sort_keys=True)
