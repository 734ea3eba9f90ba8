"""How often a data set holds what a feature memory is for, per split:

- slow movers: share of moving points (and moving instance-frames, t >= 2) whose object moved
  less than one 0.5 m BEV cell between frame t-2 and t (the 3 stacked input frames);
- stop-and-go: moving -> static -> moving transitions per moving instance;
- reappearing movers: share of moving instance-frames with >= 10 points at t (t >= 3) that have
  no point at t-1 and t-2 but >= 10 points in one of t-3..t-10.

Point counts, instance ids and moving labels come from the written labels (what a network sees).
Object motion comes from the simulator's ground truth where it can be rebuilt ("truth": the street
world of the small / hdl64 / livox presets, rebuilt from synthetic.json's preset and seed; exact,
over all frames, visible or not); elsewhere (kitti preset, real data) from the instance's point
centroid in the world frame ("points": an estimate, only over frames where the object is seen).

    python -m streammos_jax.synthetic.memory.stats --root data/synthetic \
        --root data/synthetic_memory
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.synthetic.classes import FIRST_MOVING

CELL = 0.5                  # m, a BEV cell: "slow" = moved less than this over t-2..t
VERY_SLOW = 0.2             # m over t-2..t, i.e. under 1 m/s
MIN_POINTS = 10
LOOKBACK = 10


def instance_counts(seq_dir: str, frames: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                               np.ndarray]:
  """Per frame and instance: (instance ids [I], points [T, I], moving points [T, I], all points
  of each frame [T])."""
  per = []
  for t in frames:
    lab = kitti_io.read_labels(kitti_io.label_path(seq_dir, t))
    inst, sem = lab >> 16, lab & 0xFFFF
    per.append((inst[inst > 0], sem[inst > 0] >= FIRST_MOVING, lab.size))
  ids = np.unique(np.concatenate([p[0] for p in per])) if per else np.zeros(0, np.uint32)
  cnt = np.zeros((len(frames), len(ids)), np.int64)
  mov = np.zeros_like(cnt)
  for k, (inst, m, _) in enumerate(per):
    j = np.searchsorted(ids, inst)
    cnt[k] = np.bincount(j, minlength=len(ids))
    mov[k] = np.bincount(j, weights=m, minlength=len(ids)).astype(np.int64)
  return ids, cnt, mov, np.array([p[2] for p in per], np.int64)


def truth_motion(summary: dict, seq: str, n: int, ids: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray] | None:
  """Ground truth (positions [T, I, 2], moving [T, I]) of the instances `ids` from the rebuilt
  street world, or None when the root's world cannot be rebuilt (kitti preset, real data)."""
  from streammos_jax.synthetic import simulate, world
  preset = summary.get("preset")
  ds = simulate.DATASETS.get(preset)
  if ds is None or ds.sensor == "kitti":
    return None
  rng = np.random.default_rng([summary.get("seed", 0), int(seq), 0])
  ag = world.build_world(rng, n, movers=ds.movers).agents
  col = {int(i): k for k, i in enumerate(ag.inst)}
  xy = np.zeros((n, len(ids), 2))
  moving = np.zeros((n, len(ids)), bool)
  for j, i in enumerate(ids):
    k = col.get(int(i))
    if k is not None:             # parked vehicles are no agents: they stay put
      xy[:, j] = ag.xy[:, k]
      moving[:, j] = ag.speed[:, k] >= world.MOVING_SPEED
  return xy, moving


def centroid_motion(seq_dir: str, frames: list[int], ids: np.ndarray, mov: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
  """Estimated (centroids [T, I, 2] in the world frame, nan where unseen; moving [T, I] from the
  labels) of the instances `ids`."""
  poses = kitti_io.read_poses(seq_dir)
  xy = np.full((len(frames), len(ids), 2), np.nan)
  for k, t in enumerate(frames):
    pts = kitti_io.read_scan(kitti_io.scan_path(seq_dir, t))
    inst = kitti_io.read_labels(kitti_io.label_path(seq_dir, t), n_points=pts.shape[0]) >> 16
    sel = inst > 0
    w = pts[sel, :3] @ poses[t][:3, :3].T + poses[t][:3, 3]
    j = np.searchsorted(ids, inst[sel])
    n = np.bincount(j, minlength=len(ids))
    for c in range(2):
      s = np.bincount(j, weights=w[:, c], minlength=len(ids))
      xy[k, :, c] = np.where(n > 0, s / np.maximum(n, 1), np.nan)
  return xy, mov > 0


def stop_and_go(moving: np.ndarray, seen: np.ndarray | None = None) -> np.ndarray:
  """Moving -> static -> moving transitions per instance of moving [T, I], over the frames
  where seen [T, I] (all frames when None)."""
  m = moving.astype(bool)
  if seen is None:
    rise = ~m[:-1] & m[1:]                             # static at t-1, moving at t
    before = np.cumsum(m, axis=0)[:-1] > 0             # a moving frame before t
    return (rise & before).sum(axis=0)
  return np.array([stop_and_go(m[seen[:, i], i][:, None])[0] if seen[:, i].sum() > 1 else 0
                   for i in range(m.shape[1])], np.int64)


def sequence_stats(seq_dir: str, summary: dict | None, seq: str) -> dict:
  """Counts of one sequence (sums, so that splits add up), and the method used."""
  frames = kitti_io.list_scans(seq_dir)
  ids, cnt, mov, total = instance_counts(seq_dir, frames)
  truth = truth_motion(summary, seq, len(frames), ids) if summary else None
  method = "truth" if truth is not None else "points"
  xy, moving = truth if truth is not None else centroid_motion(seq_dir, frames, ids, mov)
  T = len(frames)
  is_mov = mov > 0
  out = {"frames": T, "points": int(total.sum()), "moving": int(mov.sum()), "method": method}
  disp = np.full(cnt.shape, np.nan)
  if T > 2:
    disp[2:] = np.linalg.norm(xy[2:] - xy[:-2], axis=-1)
  ok = is_mov & np.isfinite(disp)
  ok[:2] = False
  out["mov_pts_t2"] = int(mov[ok].sum())
  out["slow_pts"] = int(mov[ok & (disp < CELL)].sum())
  out["very_slow_pts"] = int(mov[ok & (disp < VERY_SLOW)].sum())
  out["mov_if"] = int(ok.sum())
  out["slow_if"] = int((ok & (disp < CELL)).sum())
  movers = is_mov.any(axis=0)
  seen = (cnt > 0)[:, movers] if method == "points" else None   # points: only where seen
  out["movers"] = int(movers.sum())
  out["transitions"] = int(stop_and_go(moving[:, movers], seen).sum()) if T > 1 else 0
  big = is_mov & (cnt >= MIN_POINTS)
  re_den = re_num = 0
  for t in range(3, T):
    cand = big[t] & (cnt[t - 1] == 0) & (cnt[t - 2] == 0)
    before = cnt[max(0, t - LOOKBACK):t - 2].max(axis=0) >= MIN_POINTS
    re_den += int(big[t].sum())
    re_num += int((cand & before).sum())
  out["reappear_if"], out["reappear"] = re_den, re_num
  return out


def root_stats(root: str) -> tuple[dict[str, dict], float]:
  """Per split (train / val / test from synthetic.json; "all" without it) the summed counts;
  and the seconds it took. FileNotFoundError names a missing root."""
  t0 = time.perf_counter()
  seq_root = os.path.join(root, "sequences")
  if not os.path.isdir(seq_root):
    raise FileNotFoundError(f"{root}: no such data set root (no sequences/ folder)")
  meta = os.path.join(root, "synthetic.json")
  summary = json.load(open(meta)) if os.path.isfile(meta) else None
  present = sorted(s for s in os.listdir(seq_root) if os.path.isdir(os.path.join(seq_root, s)))
  splits = ({k: [s for s in v if s in present] for k, v in summary["splits"].items()}
            if summary else {"all": present})
  out = {}
  for split, seqs in splits.items():
    if not seqs:
      continue
    acc: dict = {}
    for s in seqs:
      st = sequence_stats(os.path.join(seq_root, s), summary, s)
      for k, v in st.items():
        acc[k] = acc.get(k, 0) + v if k != "method" else v
    acc["sequences"] = seqs
    out[split] = acc
  return out, time.perf_counter() - t0


def _ratio(a: float, b: float) -> float:
  return a / b if b else float("nan")


def table(results: dict[str, dict[str, dict]]) -> str:
  """Markdown table of {root: {split: counts}}."""
  head = ("| root | split | seqs | frames | moving points | moving % | slow % pts (<0.5 m) "
          "| slow % inst-frames | very slow % pts (<0.2 m) | stop-go / mover | reappearing % "
          "| motion |")
  lines = [head, "|" + "---|" * (head.count("|") - 1)]
  for root, splits in results.items():
    for split, a in splits.items():
      lines.append(
          f"| {root} | {split} | {','.join(a['sequences'])} | {a['frames']} | {a['moving']} "
          f"| {100 * _ratio(a['moving'], a['points']):.2f} "
          f"| {100 * _ratio(a['slow_pts'], a['mov_pts_t2']):.1f} "
          f"| {100 * _ratio(a['slow_if'], a['mov_if']):.1f} "
          f"| {100 * _ratio(a['very_slow_pts'], a['mov_pts_t2']):.1f} "
          f"| {_ratio(a['transitions'], a['movers']):.2f} ({a['transitions']}/{a['movers']}) "
          f"| {100 * _ratio(a['reappear'], a['reappear_if']):.2f} "
          f"({a['reappear']}/{a['reappear_if']}) | {a['method']} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.synthetic.memory.stats",
                               description="Slow, stop-and-go and reappearing movers per split.")
  ap.add_argument("--root", action="append", required=True, help="data set root (repeatable)")
  args = ap.parse_args(argv)
  t0 = time.perf_counter()
  results = {}
  for root in args.root:
    try:
      results[root], _ = root_stats(root)
    except FileNotFoundError as e:
      print(f"error: {e}", file=sys.stderr)
      return 2
  print(table(results))
  print(f"\nwall time {time.perf_counter() - t0:.1f} s")
  return 0


if __name__ == "__main__":
  sys.exit(main())
