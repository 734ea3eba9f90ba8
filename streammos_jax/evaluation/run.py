"""Evaluation as the benchmark does it: streamed network, long-term voting, moving IoU, predictions.

Host work (voting, writing, rendering) of frame t runs while the device computes frame t+1
(`inference.stream_predictions` dispatches the next step before handing back the last result).
"""
from __future__ import annotations

import json
import os
import time

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.evaluation import voting
from streammos_jax.evaluation.inference import stream_predictions
from streammos_jax.evaluation.metric import IoUAccumulator, precision_recall

VARIANTS = ("raw", "V", "VI")


IBV_COUNTS = ("raw", "voted")


def refine(config, res, memory: voting.LongTermMemory, head2: bool) -> dict[str, np.ndarray]:
  """Raw, voxel-voted (V) and voxel+instance-voted (VI) labels of one frame; updates the memory."""
  e = config.eval
  mem_xyz, mem_labels = memory.get(res.pose_4x4)
  out = {"raw": res.raw_N}
  out["V"] = voting.voxel_vote(res.xyz_Nx3, res.raw_N, mem_xyz, mem_labels, tuple(e.voxel_size),
                               tuple(config.grid.crop_min), tuple(config.grid.crop_max))
  if head2 and res.movable_N is not None:
    # eval.ibv_counts: 'raw' [code] counts the current frame's raw labels in the boxes, 'voted'
    # (ours) its V labels; either way the clusters start from the V labels.
    counts = e.get("ibv_counts", "raw")
    if counts not in IBV_COUNTS:
      raise ValueError(f"eval.ibv_counts={counts!r}; expected one of {IBV_COUNTS}")
    out["VI"] = voting.instance_vote(res.xyz_Nx3, out["V"], res.movable_N, mem_xyz, mem_labels,
                                     eps=e.dbscan_eps, min_samples=e.dbscan_min_samples,
                                     min_cluster_points=e.min_cluster_points, bottom_raise=e.box_bottom_raise,
                                     count_labels_N=res.raw_N if counts == "raw" else None)
  stored = res.raw_N if e.memory_stores == "raw" else out["VI" if "VI" in out else "V"]
  seen = res.raw_N > 0  # only points the network labelled enter the memory
  memory.push(res.xyz_Nx3[seen], stored[seen], res.pose_4x4)
  return out


def _pct(xs: list[float], q: float) -> float:
  return float(np.percentile(xs, q)) if xs else float("nan")


def evaluate(config, variables, dataset, *, tta: bool | None = None, out_dir: str | None = None,
             render_dir: str | None = None, max_frames: int = -1, progress: bool = True,
             results=None, step_fn=None, on_frame=None) -> dict:
  """Streams every frame of `dataset`; returns IoUs, precision and recall per variant, and timings.

  `tta` None follows `eval.tta` (the authors' 4-flip test-time augmentation; on in the paper
  config). `results` replaces the network with any iterator of FrameResult (the non-learned baseline).
  `step_fn` reuses a jitted step from `inference.make_eval_step` (its compilations) across calls.
  `on_frame(res, labels)` is called for every frame with its {variant: labels} (extra statistics).
  """
  from tqdm import tqdm
  head2 = bool(config.model.head2)
  variants = [v for v in VARIANTS if v != "VI" or head2]
  acc = {v: IoUAccumulator() for v in variants}
  memory = voting.LongTermMemory(config.eval.memory_frames)
  net_ms, vote_ms, frame_ms = [], [], []
  curves: dict[str, list] = {}
  prev_seq, labelled = None, False
  n_frames = len(dataset.frames) if max_frames <= 0 else min(max_frames, len(dataset.frames))
  t_prev = time.perf_counter()
  if tta is None:
    tta = bool(config.eval.get("tta", False))
  if results is None:
    results = stream_predictions(config, variables, dataset, max_frames=max_frames, tta=tta,
                                 reset_every=config.eval.reset_memory_every, step_fn=step_fn)
  pad_sizes: set[int] = set()
  for res in tqdm(results,
                  total=n_frames, disable=not progress, desc="evaluate", dynamic_ncols=True):
    if res.seq != prev_seq:
      memory.reset()
      prev_seq = res.seq
    t0 = time.perf_counter()
    labels = refine(config, res, memory, head2)
    vote_ms.append((time.perf_counter() - t0) * 1e3)
    net_ms.append(res.net_ms)
    if res.pad_points:
      pad_sizes.add(int(res.pad_points))
    if on_frame is not None:
      on_frame(res, labels)
    final = labels["VI" if head2 else "V"]
    if res.truth_N is not None:
      labelled = True
      for v in variants:
        conf = acc[v].add(res.seq, labels[v], res.truth_N)
        tp, fp, fn = conf[2, 2], conf[2].sum() - conf[2, 2], conf[:, 2].sum() - conf[2, 2]
        curves.setdefault((res.seq, v), []).append((res.idx, tp, fp, fn))
    if out_dir:
      kitti_io.write_predictions(os.path.join(out_dir, "sequences", res.seq, "predictions",
                                              f"{res.idx:06d}.label"), final)
    if render_dir:
      from streammos_jax.evaluation.render import save_bev
      save_bev(os.path.join(render_dir, res.seq, f"{res.idx:06d}.png"), res.xyz_Nx3, final, res.truth_N,
               config.grid.crop_min, config.grid.crop_max,
               title=f"seq {res.seq} scan {res.idx:06d}: {'VI' if head2 else 'V'}")
    now = time.perf_counter()
    frame_ms.append((now - t_prev) * 1e3)
    t_prev = now
  if render_dir and labelled:
    _plot_curves(render_dir, curves, variants)
  result = {"frames": len(net_ms), "labelled": labelled,
            "timing_ms": {"network_median": _pct(net_ms, 50), "network_p90": _pct(net_ms, 90),
                          "voting_median": _pct(vote_ms, 50), "voting_p90": _pct(vote_ms, 90),
                          "frame_median": _pct(frame_ms[1:], 50), "frame_p90": _pct(frame_ms[1:], 90)}}
  if pad_sizes:
    result["pad_sizes"] = sorted(pad_sizes)   # the point buckets the network was run at
  if labelled:
    result["moving_iou"] = {v: acc[v].overall() for v in variants}
    result["per_sequence"] = {v: acc[v].per_sequence() for v in variants}
    pr = {v: precision_recall(acc[v].confusion()) for v in variants}
    result["precision"] = {v: p for v, (p, _) in pr.items()}
    result["recall"] = {v: r for v, (_, r) in pr.items()}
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
