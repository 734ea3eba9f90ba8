"""`Segmenter`: one object that owns a stream of scans and gives every point a label.

    seg = Segmenter.from_checkpoint("ckpt/")
    out = seg(points_Nx4, pose_4x4)      # {"raw", "V"[, "VI"]}: uint8 per point, 0/1/2
    seg.reset()                          # the next scan starts a new sequence

It owns the predictor (the network: its jitted step, feature memory, TTA and padding buckets, see
network.py), the long-term voting memory of the last `eval.vote_frames` predictions, the reset
rules and the timings. It is causal: the labels of a scan are computed in the call that receives it
and never wait for a later scan. "raw" is the network's label; "V" adds voxel voting over the voting
memory; "VI" (stage 2, head 2) adds instance voting, whose DBSCAN clusters the current scan inside
the same call, so VI's latency is network + voxel voting + DBSCAN + box votes of this one scan
(`last.timings`). `stream(frames)` runs the same calls over a source of `data.frames.Frame`,
resetting at every new sequence name, with the host work of the next scan (reading it, building its
window) done by a background thread while the current one runs.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Iterable, Iterator

import numpy as np

from streammos_jax.checkpoint.loading import load_model
from streammos_jax.config import apply_overrides, validate
from streammos_jax.data.frames import Frame
from streammos_jax.data.loader import DONE, EMPTY, Prefetch
from streammos_jax.errors import ConfigError
from streammos_jax.segment.network import NetworkPredictor, Prediction
from streammos_jax.voting import long_term as voting

VARIANTS = ("raw", "V", "VI")
# `from_checkpoint(..., realtime=True)`: the eval overrides of the sensor-rate preset (docs/SPEED.md,
# "Sensor rate": 124k-point KITTI scans at a median under 100 ms on 2 cores, and its IoU cost).
REALTIME = {"input_voxel": 0.2, "input_stride": 1}
EXTRA_VARIANTS = ("I",)   # instance voting on the raw labels without VBV (the ablation's row)


@dataclasses.dataclass
class FrameOutput:
  """Everything the Segmenter knows about the last scan, beyond its labels."""
  labels: dict[str, np.ndarray]  # variant -> uint8 [N]
  prediction: Prediction         # the predictor's raw_N / probs_Nx3 / movable_N / pad_points
  timings: dict[str, float]      # network_ms, voting_ms, total_ms (total: in this call)


class Segmenter:
  """Labels a stream of scans, one call per scan (module docstring)."""

  def __init__(self, config, variables=None, *, predictor=None, tta: bool | None = None,
               variants: Iterable[str] | None = None, step_fn=None):
    """`predictor` replaces the network (e.g. evaluation.baseline's non-learned one); `tta` None
    follows `eval.tta`; `variants` picks outputs among raw, V, VI (head 2) and I (default: all the
    predictor allows but I)."""
    e = validate(config, "Segmenter's config").eval
    self.config = config
    if predictor is None:
      if variables is None:
        raise ValueError("Segmenter: give the network's variables or a predictor")
      predictor = NetworkPredictor(config, variables, bool(e.tta) if tta is None else bool(tta), step_fn)
    self.predictor = predictor
    allowed = [v for v in VARIANTS + EXTRA_VARIANTS if v not in ("VI", "I") or predictor.head2]
    wanted = [v for v in allowed if v in VARIANTS] if variants is None else list(variants)
    bad = [v for v in wanted if v not in allowed]
    if bad:
      raise ConfigError(f"variant(s) {', '.join(bad)} not available (this model gives {', '.join(allowed)}; "
                        f"VI and I need a stage-2 checkpoint)")
    self.variants = tuple(v for v in allowed if v in wanted)
    self._votes = voting.LongTermMemory(e.vote_frames)
    self._votes_i = voting.LongTermMemory(e.vote_frames) if "I" in self.variants else None
    self._new_sequence = True
    self.last: FrameOutput | None = None
    self._times: dict[str, list[float]] = {"network_ms": [], "voting_ms": [], "total_ms": []}
    self.pad_sizes: set[int] = set()

  @classmethod
  def from_checkpoint(cls, path: str, *, stage: int | None = None, config_path: str | None = None,
                      variants: Iterable[str] | None = None, realtime: bool = False,
                      **eval_overrides) -> "Segmenter":
    """The best (else latest) checkpoint of the newest (or given) stage under `path`, with its own
    config (or `config_path`'s) and `eval.*` overrides, e.g. `tta=False, vote_frames=4`.
    `realtime`: the sensor-rate preset (REALTIME, under any override given here)."""
    config, variables, _, _ = load_model(path, config_path, stage)
    if realtime:
      eval_overrides = {**REALTIME, **eval_overrides}
    apply_overrides(config, [f"eval.{k}={v!r}" for k, v in eval_overrides.items()])
    return cls(config, variables, variants=variants)

  def reset(self) -> None:
    """The next scan starts a new sequence (scan history and voting memory restart; the feature
    memory follows `eval.feature_memory_reset`)."""
    self._new_sequence = True

  def __call__(self, points_Nx4: np.ndarray, pose_4x4: np.ndarray) -> dict[str, np.ndarray]:
    """Labels of one scan: float32 [N, 4] x, y, z, remission in the LiDAR frame; its LiDAR pose
    in a fixed world frame (float [4, 4])."""
    t0 = time.perf_counter()
    prep = self._prepare(points_Nx4, pose_4x4)
    return self._finish(prep, self.predictor.dispatch(prep[0]), t0)

  def stream(self, frames: Iterable[Frame], prefetch: int = 2) -> Iterator[tuple[Frame, dict[str, np.ndarray]]]:
    """(frame, labels) for every frame of a source, resetting at each new `frame.seq`.

    A background thread reads and prepares the scans ahead. When the next scan is already
    prepared, its network step is dispatched before the current scan is voted (the device works
    while the host votes); a scan's labels never wait for a scan that has not arrived.
    """
    def prepared():
      prev = None
      for frame in frames:
        if frame.seq != prev:
          self.reset()
          prev = frame.seq
        yield frame, self._prepare(frame.points_Nx4, frame.pose_4x4, frame.name or f"{frame.seq}/{frame.idx}")

    def start(item):   # (frame, prepared) -> its network step started
      if item is DONE:
        return None
      frame, prep = item
      return frame, prep, self.predictor.dispatch(prep[0]), time.perf_counter()

    ahead = Prefetch(prepared(), prefetch)
    try:
      pending = start(ahead.get(block=True))
      while pending is not None:
        item = ahead.get(block=False)
        nxt = None if item is EMPTY else start(item)   # already here: start its step now
        frame, prep, handle, t0 = pending
        yield frame, self._finish(prep, handle, t0)
        pending = start(ahead.get(block=True)) if item is EMPTY else nxt   # else wait for it
    finally:
      ahead.close()

  # ------------------------------------------------------------------------------------------ steps

  def _prepare(self, points_Nx4, pose_4x4, name: str = ""):
    new = self._new_sequence
    self._new_sequence = False
    points = np.asarray(points_Nx4, np.float32)
    pose = np.asarray(pose_4x4, np.float64)
    if points.ndim != 2 or points.shape[1] != 4 or pose.shape != (4, 4):
      raise ValueError(f"{name or 'scan'}: expected points [N, 4] and a 4x4 pose, got "
                       f"{points.shape} and {pose.shape}")
    return self.predictor.prepare(points, pose, new, name), points[:, :3], pose, new

  def _finish(self, prepared, handle, t0: float) -> dict[str, np.ndarray]:
    _, xyz_Nx3, pose_4x4, new = prepared
    if new:
      self._votes.reset()
      if self._votes_i is not None:
        self._votes_i.reset()
    pred = self.predictor.collect(handle)
    t1 = time.perf_counter()
    labels = self._vote(xyz_Nx3, pose_4x4, pred)
    t2 = time.perf_counter()
    out = {v: labels[v].astype(np.uint8) for v in self.variants}
    timings = {"network_ms": pred.net_ms, "voting_ms": (t2 - t1) * 1e3, "total_ms": (t2 - t0) * 1e3}
    for k, x in timings.items():
      self._times[k].append(x)
    if pred.pad_points:
      self.pad_sizes.add(pred.pad_points)
    self.last = FrameOutput(out, pred, timings)
    return out

  def _vote(self, xyz_Nx3: np.ndarray, pose_4x4: np.ndarray, pred: Prediction) -> dict[str, np.ndarray]:
    """raw, V (voxel voting) and VI (voxel + instance voting) labels; updates the voting memory."""
    e, grid = self.config.eval, self.config.grid
    raw = pred.raw_N
    out = {"raw": raw}
    if self.variants == ("raw",):   # nothing votes (e.g. training's validation): no voting memory
      return out
    mem_xyz, mem_labels = self._votes.get(pose_4x4)
    out["V"] = voting.voxel_vote(xyz_Nx3, raw, mem_xyz, mem_labels, tuple(e.voxel_size),
                                 tuple(grid.crop_min), tuple(grid.crop_max))
    ibv = dict(eps=e.dbscan_eps, min_samples=e.dbscan_min_samples, min_cluster_points=e.min_cluster_points,
               bottom_raise=e.box_bottom_raise)
    if "VI" in self.variants:
      # eval.ibv_counts: 'raw' [code] counts the current frame's raw labels in the boxes, 'voted'
      # (ours) its V labels; either way the clusters start from the V labels.
      out["VI"] = voting.instance_vote(xyz_Nx3, out["V"], pred.movable_N, mem_xyz, mem_labels, **ibv,
                                       count_labels_N=raw if e.ibv_counts == "raw" else None)
    seen = raw > 0   # only points the predictor labelled enter the memories
    stored = raw if e.vote_stores == "raw" else out["VI" if "VI" in out else "V"]
    self._votes.push(xyz_Nx3[seen], stored[seen], pose_4x4)
    if self._votes_i is not None:
      mi_xyz, mi_labels = self._votes_i.get(pose_4x4)
      out["I"] = voting.instance_vote(xyz_Nx3, raw, pred.movable_N, mi_xyz, mi_labels, **ibv)
      self._votes_i.push(xyz_Nx3[seen], (raw if e.vote_stores == "raw" else out["I"])[seen], pose_4x4)
    return out

  def timing_ms(self) -> dict[str, float]:
    """Median and 90th percentile of each timing over the scans so far."""
    out = {}
    for k, xs in self._times.items():
      name = k[:-3]
      out[f"{name}_median"] = float(np.percentile(xs, 50)) if xs else float("nan")
      out[f"{name}_p90"] = float(np.percentile(xs, 90)) if xs else float("nan")
    return out
