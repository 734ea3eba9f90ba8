"""SemanticKITTI sequences as network windows and training runs (DESIGN "Data").

A window for frame t holds frames [t, t-k, ..., t-Nk] (N = data.num_past_frames, k = data.frame_step,
1 by default) moved into frame t with inv(P_t) @ P_{t-nk}; at a sequence start, missing predecessors repeat the earliest frame.
A training sample is a run of T = data.run_length consecutive windows, oldest first, sharing one
augmentation draw. At a sequence start, `data.sequence_start` chooses between two rules for
training runs (docs/DEVIATIONS.md): 'repeat' (ours) starts runs at frame T - 1 and repeats the
first frame for missing predecessors; 'future' (the authors', data_StreamMOS.py) also trains on
frames 0 .. T-2+N, whose runs mirror time: windows at t, t+1, ..., each with the frames after it
as its "past" ([t, t+1, ..., t+N]), stacked so that a newest-first run starts at frame t.
Frames without a .label file are allowed (labels 0, has_labels False).

Eval windows are the Segmenter's (`data.window.eval_window`, padded to a bucketed point count),
built here from the sequence's files, with the current frame's labels added.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import threading

import numpy as np

from streammos_jax.data import augment, features, kitti_io, label_maps
from streammos_jax.data.frames import SequenceInfo, open_sequence
from streammos_jax.data.window import ScanFrame, eval_pad_size, eval_window, frame_step  # noqa: F401 (eval_pad_size: API)


@dataclasses.dataclass
class _Frame:
  """A loaded scan in its own sensor frame, non-finite points removed."""
  xyz_Nx3: np.ndarray           # float32
  remission_N: np.ndarray       # float32
  mos_N: np.ndarray             # int32
  movable_N: np.ndarray         # int32
  sem_N: np.ndarray | None      # semantic ids or None without labels
  orig_index_N: np.ndarray      # int32 index into the original scan
  num_points: int               # original scan size


class SemanticKittiSequences:
  """Frames of `root/sequences/<seq>` for the given sequence names."""

  def __init__(self, root: str, sequences, config, cache_frames: int = 16,
               run_frames: dict[str, set[int]] | None = None):
    """`run_frames` ({seq: frame indices}, optional) keeps only training runs whose newest
    frame is listed (the authors' stage-1 frame list, data/frame_list.py)."""
    self.root = root
    self.config = config
    self.grid = config.grid
    self.sensor = config.sensor
    self.data_cfg = config.data
    self.num_past = int(config.data.num_past_frames)
    self.frame_step = frame_step(config)
    self.run_length = int(config.data.run_length)
    self.sequence_start = str(config.data.sequence_start)
    self._seqs: dict[str, SequenceInfo] = {}
    for seq in sequences:
      seq = str(seq)
      self._seqs[seq] = self._open_sequence(seq)
    self.sequences = list(self._seqs)
    self.frames = [(s, i) for s in self.sequences for i in self._seqs[s].indices]
    self._runs = []   # (seq, position of the newest window's frame)
    for s in self.sequences:
      n = len(self._seqs[s].indices)
      first = 0 if self._mirrors_start(s) else min(self.run_length - 1, n - 1)
      keep = None if run_frames is None else run_frames.get(s, set())
      self._runs.extend((s, p) for p in range(first, n)
                        if keep is None or self._seqs[s].indices[p] in keep)
    self._cache: collections.OrderedDict = collections.OrderedDict()
    self._cache_size = cache_frames
    self._lock = threading.Lock()
    self._bank = augment.LazyBank(self)

  def __getstate__(self):
    state = dict(self.__dict__)
    state["_cache"] = collections.OrderedDict()
    del state["_lock"], state["_bank"]
    return state

  def __setstate__(self, state):
    self.__dict__.update(state)
    self._lock = threading.Lock()
    self._bank = augment.LazyBank(self)

  # --------------------------------------------------------------------------- opening

  def _open_sequence(self, seq: str) -> SequenceInfo:
    return open_sequence(self.root, seq)

  # --------------------------------------------------------------------------- raw access

  def __len__(self) -> int:
    return len(self.frames)

  @property
  def num_train_samples(self) -> int:
    return len(self._runs)

  def sequence_frames(self, seq: str) -> list[int]:
    return list(self._seqs[seq].indices)

  def has_labels(self, seq: str, idx: int) -> bool:
    return idx in self._seqs[seq].labelled

  def scan(self, seq: str, idx: int) -> np.ndarray:
    """Original scan float32 [N, 4]."""
    return kitti_io.read_scan(kitti_io.scan_path(self._seqs[seq].path, idx))

  def raw_labels(self, seq: str, idx: int, n_points: int | None = None) -> np.ndarray | None:
    """Raw uint32 labels [N], or None when the frame has no .label file."""
    s = self._seqs[seq]
    if idx not in s.labelled:
      return None
    if n_points is None:
      n_points = os.path.getsize(kitti_io.scan_path(s.path, idx)) // 16
    return kitti_io.read_labels(kitti_io.label_path(s.path, idx), n_points)

  def labels(self, seq: str, idx: int) -> np.ndarray:
    """MOS labels int32 [N] of the original scan (zeros when unlabelled)."""
    raw = self.raw_labels(seq, idx)
    if raw is None:
      return np.zeros(os.path.getsize(kitti_io.scan_path(self._seqs[seq].path, idx)) // 16,
                      np.int32)
    return label_maps.mos_lut(raw)

  def pose(self, seq: str, idx: int) -> np.ndarray:
    """LiDAR-frame pose float64 [4, 4]."""
    return self._seqs[seq].poses_Sx4x4[idx].copy()

  def _frame(self, seq: str, idx: int) -> _Frame:
    key = (seq, idx)
    with self._lock:
      if key in self._cache:
        self._cache.move_to_end(key)
        return self._cache[key]
    pts = self.scan(seq, idx)
    raw = self.raw_labels(seq, idx, pts.shape[0])
    finite = np.all(np.isfinite(pts), axis=1)
    orig = np.nonzero(finite)[0].astype(np.int32)
    pts_f = pts[finite]
    if raw is None:
      mos = np.zeros(orig.size, np.int32)
      mov = np.zeros(orig.size, np.int32)
      sem = None
    else:
      raw = raw[finite]
      mos, mov, sem = label_maps.mos_lut(raw), label_maps.movable_lut(raw), label_maps.semantic(raw)
    fr = _Frame(np.ascontiguousarray(pts_f[:, :3]), pts_f[:, 3].copy(), mos, mov, sem, orig,
                pts.shape[0])
    with self._lock:
      self._cache[key] = fr
      while len(self._cache) > self._cache_size:
        self._cache.popitem(last=False)
    return fr

  @property
  def object_bank(self) -> augment.ObjectBank:
    """Copy-paste bank from this dataset's labelled frames (built once, cached)."""
    return self._bank.get()

  # --------------------------------------------------------------------------- windows

  def _position(self, seq: str, idx: int) -> int:
    s = self._seqs[seq]
    pos = int(np.searchsorted(s.indices, idx))
    if pos >= len(s.indices) or s.indices[pos] != idx:
      raise KeyError(f"sequence {seq} has no frame {idx}")
    return pos

  def window(self, seq: str, idx: int, mode: str = "eval", rng: np.random.Generator | None = None,
             aug: augment.GeomDraw | None = None, pad_to: int | None = None) -> dict:
    """One window for frame idx: see DESIGN (train: resampled; eval: `window.eval_window`, with the
    frame's mos_P / movable_P labels and has_labels added).

    `pad_to` (eval) forces a size at least the largest frame's (windows that must stack).
    """
    if mode == "train":
      out = self._build_run(seq, [self._position(seq, idx)], rng, aug, [])
      return {k: v[0] for k, v in out.items()}
    if mode != "eval":
      raise ValueError(f"mode must be 'train' or 'eval', got {mode!r}")
    s = self._seqs[seq]
    pos = self._position(seq, idx)
    at = [self._history(seq, pos, n, False) for n in range(self.num_past + 1)]
    loaded = [self._frame(seq, s.indices[q]) for q in at]
    scans = [ScanFrame(fr.xyz_Nx3, fr.remission_N, fr.orig_index_N, fr.num_points,
                       s.poses_Sx4x4[s.indices[q]]) for q, fr in zip(at, loaded)]
    out = eval_window(scans, self.config, pad_to, name=kitti_io.scan_path(s.path, idx))
    keep = out["index_P"] >= 0
    cur = loaded[0]
    rows = np.searchsorted(cur.orig_index_N, out["index_P"][keep])   # slots -> the frame's finite points
    out["mos_P"] = np.zeros(keep.size, np.int32)
    out["movable_P"] = np.zeros(keep.size, np.int32)
    out["mos_P"][:rows.size] = cur.mos_N[rows]
    out["movable_P"][:rows.size] = cur.movable_N[rows]
    out["has_labels"] = cur.sem_N is not None
    return out

  def run_positions(self, seq: str, last: int) -> tuple[list[int], bool]:
    """The windows' frame positions of the run ending at `last` (stacked oldest first) and
    whether the run mirrors time (`data.sequence_start` 'future' at a sequence start)."""
    if self._mirrors_start(seq) and last < self.run_length - 1 + self.num_past * self.frame_step:
      return [last + k for k in range(self.run_length - 1, -1, -1)], True
    return [max(last - k, 0) for k in range(self.run_length - 1, -1, -1)], False

  def _mirrors_start(self, seq: str) -> bool:
    """Whether runs at `seq`'s start mirror time: 'future', and the frames after them exist."""
    return (self.sequence_start == "future"
            and len(self._seqs[seq].indices) > self.run_length - 1 + self.num_past * self.frame_step)

  def _history(self, seq: str, p: int, n: int, forward: bool) -> int:
    """Position of window p's n-th frame: p - nk (k = data.frame_step; the first frame repeated
    before the start), or p + nk in a mirrored run."""
    d = n * self.frame_step
    return min(p + d, len(self._seqs[seq].indices) - 1) if forward else max(p - d, 0)

  def train_sample(self, i: int, rng: np.random.Generator) -> dict:
    """Run i: T consecutive training windows (oldest first) with one augmentation draw."""
    seq, last = self._runs[i]
    positions, forward = self.run_positions(seq, last)
    aug_cfg = self.data_cfg.augment
    geom, objects = None, []
    if aug_cfg.enabled:
      geom = augment.draw_geometric(rng, aug_cfg)
      if aug_cfg.copy_paste_max > 0:
        n_obj = int(rng.integers(0, aug_cfg.copy_paste_max + 1))
        if n_obj:
          s = self._seqs[seq]
          ref = self._frame(seq, s.indices[positions[-1]])
          span = max(abs(positions[-1] - self._history(seq, p, k, forward))
                     for p in positions for k in range(self.num_past + 1))
          objects = augment.plan_copy_paste(
              self.object_bank, ref.xyz_Nx3, ref.sem_N, n_obj, self.grid,
              span * aug_cfg.copy_paste_frame_dt, rng, style=augment.PasteStyle.from_config(aug_cfg))
    out = self._build_run(seq, positions, rng, geom, objects, forward)
    return {"feats_TxFxPx7": out["feats_FxPx7"], "valid_TxFxP": out["valid_FxP"],
            "mos_TxP": out["mos_P"], "movable_TxP": out["movable_P"],
            "coords_TxFxPx4": out["coords_FxPx4"]}

  def _build_run(self, seq: str, positions: list[int], rng, geom, objects,
                 forward: bool = False) -> dict:
    """Training windows for the frames at `positions` (oldest first), stacked on a leading axis;
    `forward`: a mirrored run (`run_positions`)."""
    if rng is None:
      rng = np.random.default_rng()
    s = self._seqs[seq]
    ref_pos = positions[-1]
    needed = sorted({self._history(seq, p, n, forward) for p in positions
                     for n in range(self.num_past + 1)})
    frames = {}
    for q in needed:
      fr = self._frame(seq, s.indices[q])
      xyz, rem, mos, mov, ind = (fr.xyz_Nx3, fr.remission_N, fr.mos_N, fr.movable_N,
                                 fr.orig_index_N)
      if objects:
        q_from_ref = np.linalg.inv(s.poses_Sx4x4[s.indices[q]]) @ s.poses_Sx4x4[s.indices[ref_pos]]
        aug = self.data_cfg.augment
        xyz, rem, mos, mov, ind = augment.paste_into_frame(
            xyz, rem, mos, mov, objects, q_from_ref, ref_pos - q, aug.copy_paste_frame_dt, self.sensor,
            index_N=ind, shadow=bool(aug.paste_shadow), shadow_rv=tuple(aug.paste_shadow_rv))
      frames[q] = (fr, xyz, rem, mos, mov, ind)

    F = self.num_past + 1
    W = len(positions)
    # Every frame of every window moved into its window's frame and cropped (deterministic, so
    # doing it before any random draw leaves the train-mode draws as they were).
    placed = {}
    for w, p in enumerate(positions):
      inv_t = np.linalg.inv(s.poses_Sx4x4[s.indices[p]])
      for n in range(F):
        q = self._history(seq, p, n, forward)
        xyz = frames[q][1]
        m = inv_t @ s.poses_Sx4x4[s.indices[q]]   # frame q -> window frame p
        if geom is not None and geom.order == "ours":
          m = geom.matrix_4x4 @ m                    # then the sample's augmentation, then the crop
        xyz = xyz @ m[:3, :3].T.astype(np.float32) + m[:3, 3].astype(np.float32)
        placed[w, n] = (xyz, np.nonzero(features.crop_mask(xyz, self.grid))[0])
    P = int(self.data_cfg.points_per_frame)
    feats = np.zeros((W, F, P, features.NUM_FEATURES), np.float32)
    coords = np.zeros((W, F, P, 4), np.float32)     # host-computed grid coordinates (features.py)
    valid = np.zeros((W, F, P), bool)
    mos_out = np.zeros((W, P), np.int32)
    mov_out = np.zeros((W, P), np.int32)
    crop_lo = np.asarray(self.grid.crop_min, np.float32)
    crop_hi = np.nextafter(np.asarray(self.grid.crop_max, np.float32), np.float32(-np.inf))
    for w, p in enumerate(positions):
      for n in range(F):
        q = self._history(seq, p, n, forward)
        fr, _, rem, mos, mov, ind = frames[q]
        xyz, keep = placed[w, n]
        if keep.size == 0:
          continue
        sel = keep[rng.integers(0, keep.size, P)]
        valid[w, n] = True
        pts = xyz[sel]
        if geom is not None and geom.order == "authors":
          # The authors' order: crop (above), jitter, then shift, scale, flips, yaw (augment.py);
          # points may leave the crop and are then dropped by the network's projections.
          if geom.jitter_std > 0:
            pts = pts + rng.standard_normal(pts.shape, dtype=np.float32) * np.float32(geom.jitter_std)
          mg = geom.matrix_4x4
          pts = pts @ mg[:3, :3].T.astype(np.float32) + mg[:3, 3].astype(np.float32)
        elif geom is not None and geom.jitter_std > 0 and rng is not None:
          # Per-point jitter after the (scale ~1) transform; clipped so the crop still holds.
          pts += rng.standard_normal(pts.shape, dtype=np.float32) * np.float32(geom.jitter_std)
          np.clip(pts, crop_lo, crop_hi, out=pts)
        feats[w, n, :sel.size] = features.point_features(pts, rem[sel], self.grid)
        coords[w, n, :sel.size] = features.point_coords(pts, self.grid, self.sensor)
        if n == 0:
          mos_out[w, :sel.size] = mos[sel]
          mov_out[w, :sel.size] = mov[sel]
    out = {"feats_FxPx7": feats, "valid_FxP": valid, "mos_P": mos_out, "movable_P": mov_out,
           "coords_FxPx4": coords}
    return out
