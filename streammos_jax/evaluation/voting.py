"""Long-term memory and voting (SPEC 7): voxel-based (VBV) and instance-based (IBV). Host code.

Labels are MOS classes: 0 unknown, 1 static, 2 moving. Only labels 1 and 2 vote; a point labelled
0 (unknown, e.g. outside the crop) casts no vote, in the current frame or in the memory.

Typical use per frame t (the caller decides whether raw or refined labels go into the memory):

    mem_xyz, mem_lab = memory.get(pose_t)        # the last M frames, in frame t
    lab = voxel_vote(xyz, raw, mem_xyz, mem_lab, voxel_size, crop_min, crop_max)
    lab = instance_vote(xyz, lab, movable, mem_xyz, mem_lab)   # needs head 2
    memory.push(xyz, raw or lab, pose_t)

Speed (docs/SPEED.md, benchmarks/bench_voting.py): the labels are bit for bit those of the first
plain-NumPy version, frozen in tests/reference_voting.py and compared against it in
tests/test_voting_speed.py. The memory transform runs on one BLAS thread (OpenBLAS's second thread
only spins while the network holds the cores) and hands back column-major arrays; voxel keys are
computed column by column for in-crop voters only; a cached key -> point table replaces np.unique;
DBSCAN is our own (evaluation/dbscan.py, scikit-learn's labels); box votes go through a coarse
grid instead of one full scan per cluster.
"""
from __future__ import annotations

import collections
import functools
import threading
from typing import Sequence

import numpy as np
from threadpoolctl import ThreadpoolController

from streammos_jax.evaluation.boxes import box_votes, box_votes_columns
from streammos_jax.evaluation.dbscan import dbscan_labels

STATIC, MOVING = 1, 2


@functools.lru_cache(maxsize=1)
def _blas() -> ThreadpoolController:
  return ThreadpoolController()


def transform_points(xyz_Nx3: np.ndarray, T_4x4: np.ndarray) -> np.ndarray:
  """Applies a 4x4 rigid transform to points: R @ p + t."""
  T_4x4 = np.asarray(T_4x4, np.float64)
  return (np.asarray(xyz_Nx3, np.float64) @ T_4x4[:3, :3].T + T_4x4[:3, 3]).astype(np.float32)


class LongTermMemory:
  """The last M label maps with their points (each in the LiDAR frame of its own scan) and poses.

  `push` stores a frame; once M frames are held, the oldest is dropped. `get(pose_t)` returns
  the stored points moved into the current frame by inv(P_t) @ P_k (oldest first), the same
  float32 values as `transform_points` gives (points kept as float64 3 x N, so the product is
  R @ X with one BLAS call, and handed back as column-major N x 3 arrays), read-only, as are
  the labels (voxel_vote leaves work behind for instance_vote on the same arrays). M = 0 stores
  nothing.
  Whether raw network labels or refined (voted) labels are pushed is the caller's choice.
  """

  def __init__(self, M: int):
    if M < 0:
      raise ValueError(f"LongTermMemory: M must be >= 0, got {M}")
    self.M = int(M)
    self._frames: collections.deque = collections.deque(maxlen=max(self.M, 1))
    self._work = np.zeros(0, np.float64)

  def reset(self) -> None:
    """Forgets everything (call at each sequence start)."""
    self._frames.clear()

  def __len__(self) -> int:
    return len(self._frames)

  def push(self, xyz_Nx3: np.ndarray, labels_N: np.ndarray, pose_4x4: np.ndarray) -> None:
    """Stores one frame: points in their scan's LiDAR frame, labels, LiDAR pose (4x4)."""
    if self.M == 0:
      return
    xyz_Nx3 = np.asarray(xyz_Nx3, np.float32)
    labels_N = np.asarray(labels_N)
    if xyz_Nx3.ndim != 2 or xyz_Nx3.shape[1] != 3 or labels_N.shape != (xyz_Nx3.shape[0],):
      raise ValueError(f"LongTermMemory.push: points {xyz_Nx3.shape} and labels {labels_N.shape} do not match")
    labels_N = labels_N.copy()
    labels_N.flags.writeable = False   # handed out by get(); see _rememberable
    self._frames.append((np.ascontiguousarray(xyz_Nx3.T, np.float64), labels_N,
                         np.asarray(pose_4x4, np.float64).copy()))

  def get(self, pose_t_4x4: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(xyz list, labels list) of the stored frames, points moved into the frame of `pose_t`."""
    inv_t = np.linalg.inv(np.asarray(pose_t_4x4, np.float64))
    xyz_list, labels_list = [], []
    if not self._frames:
      return xyz_list, labels_list
    with _blas().limit(limits=1, user_api="blas"):  # a 3 x 3 product: a second thread only waits
      for xyz_3xN, labels, pose_k in self._frames:
        T = inv_t @ pose_k
        n = xyz_3xN.shape[1]
        if self._work.size < 3 * n:
          self._work = np.empty(3 * n, np.float64)
        work = self._work[:3 * n].reshape(3, n)
        np.matmul(T[:3, :3], xyz_3xN, out=work)
        np.add(work, T[:3, 3:], out=work)
        xyz = work.astype(np.float32).T
        xyz.flags.writeable = False
        xyz_list.append(xyz)
        labels_list.append(labels)
    return xyz_list, labels_list


def _check_lists(xyz_list: Sequence, labels_list: Sequence) -> None:
  if len(xyz_list) != len(labels_list):
    raise ValueError("voting: memory point and label lists differ in length")


def _columns(xyz) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """x, y, z of float32 points as contiguous 1-D arrays (free for column-major input)."""
  a = np.asfortranarray(np.asarray(xyz, np.float32).reshape(-1, 3))
  return a[:, 0], a[:, 1], a[:, 2]


def _int_labels(labels) -> np.ndarray:
  labels = np.asarray(labels).reshape(-1)
  return labels if labels.dtype.kind in "iub" else labels.astype(np.int64)


def _memory(xyz_list: Sequence, labels_list: Sequence):
  """(columns, labels) per memory frame."""
  for x, lab in zip(xyz_list, labels_list):
    yield _columns(x), _int_labels(lab)


def _voters(labels: np.ndarray) -> np.ndarray:
  return (labels == STATIC) | (labels == MOVING)


def _grid_dims(voxel_size, crop_min, crop_max) -> np.ndarray:
  lo, hi = np.asarray(crop_min, np.float64), np.asarray(crop_max, np.float64)
  vs = np.asarray(voxel_size, np.float64)
  return np.maximum(np.ceil((hi - lo) / vs - 1e-6).astype(np.int64), 1)  # 512 x 512 x 30 (paper)


@functools.lru_cache(maxsize=16)
def _grid_cached(voxel_size: tuple, crop_min: tuple, crop_max: tuple):
  dims = _grid_dims(voxel_size, crop_min, crop_max)
  n_vox = int(np.prod(dims))
  kd = np.int32 if n_vox < 2**31 else np.int64
  return (np.asarray(crop_min, np.float32), np.asarray(crop_max, np.float32),
          np.asarray(voxel_size, np.float32), dims.astype(kd), n_vox)


def _grid(voxel_size, crop_min, crop_max):
  """(float32 crop min, max, voxel size; dims in the key dtype; number of voxels)."""
  return _grid_cached(tuple(map(float, voxel_size)), tuple(map(float, crop_min)), tuple(map(float, crop_max)))


def _inside_keys(cols, g, mask: np.ndarray | None = None, column: bool = False):
  """(indices of the points inside the crop [and `mask`], their flat voxel keys[, their voxel
  columns ix * ny + iy]).

  float32 floor((p - crop_min) / voxel_size) per axis, clipped to the grid: the same arithmetic
  for current and memory points, so they always agree.
  """
  lo, hi, vs, dims, _ = g
  m = cols[0] >= lo[0]
  for d in range(3):
    if d:
      m &= cols[d] >= lo[d]
    m &= cols[d] < hi[d]
  if mask is not None:
    m &= mask
  idx = np.flatnonzero(m)
  k = []
  for d in range(3):  # on whole columns (no gathers); fmax / fmin also tame outside points and NaN
    q = cols[d] - lo[d]
    q /= vs[d]
    np.fmax(q, 0, out=q)
    np.fmin(q, np.float32(dims[d] - 1), out=q)
    k.append(q.astype(dims.dtype))  # >= 0, so truncation is the floor
  col = k[0] * dims[1] + k[1]
  keys = col * dims[2] + k[2]
  return (idx, keys[idx], col[idx]) if column else (idx, keys[idx])


def voxel_keys(xyz_Nx3: np.ndarray, voxel_size: Sequence[float], crop_min: Sequence[float],
               crop_max: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
  """(int64 flat voxel key [N], -1 outside; inside-crop mask [N]); the crop is [min, max)."""
  cols = _columns(xyz_Nx3)
  idx, k = _inside_keys(cols, _grid(voxel_size, crop_min, crop_max))
  keys = np.full(cols[0].size, -1, np.int64)
  keys[idx] = k
  return keys, keys >= 0


_DENSE_LIMIT = 1 << 26  # voxel grids up to 64 M cells use a dense key -> point table
_local = threading.local()


def _slot_table(n_vox: int) -> np.ndarray:
  """A per-thread int32 table of n_vox cells, all -1 (callers restore every cell they set)."""
  tbl = getattr(_local, "table", None)
  if tbl is None or tbl.size != n_vox:
    tbl = _local.table = np.full(n_vox, -1, np.int32)
  return tbl


def _rememberable(xyz_list: Sequence, labels_list: Sequence) -> bool:
  """Whether voxel_vote may leave the memory's voxel columns for instance_vote: only for arrays
  that cannot change in between (read-only, as LongTermMemory.get hands them out)."""
  return all(isinstance(a, np.ndarray) and not a.flags.writeable for a in (*xyz_list, *labels_list))


def _remembered(xyz_list: Sequence, labels_list: Sequence):
  """(grid, [(idx, col)] per memory frame) left by voxel_vote for these very arrays, or None."""
  got = getattr(_local, "columns", None)
  if got is None or len(got[1]) != len(xyz_list) or len(got[2]) != len(labels_list):
    return None
  same = all(a is b for a, b in zip(got[1], xyz_list)) and all(a is b for a, b in zip(got[2], labels_list))
  return (got[0], got[3]) if same and _rememberable(xyz_list, labels_list) else None


def voxel_vote(cur_xyz_Nx3: np.ndarray, cur_labels_N: np.ndarray, mem_xyz_list: Sequence[np.ndarray],
               mem_labels_list: Sequence[np.ndarray], voxel_size: Sequence[float],
               crop_min: Sequence[float], crop_max: Sequence[float]) -> np.ndarray:
  """Voxel-based voting (VBV, SPEC 7). Returns new labels [N] (input dtype).

  Voxels of `voxel_size` tile the crop [crop_min, crop_max). Every current and memory point in the
  crop with label 1 or 2 votes once (label 0 does not vote). Each voxel that holds a current point
  and at least one vote takes the majority (moving only when moving votes > static votes, so
  ties go to static), and all current points in it take that label (label-0 points included).
  Current points in voxels with no vote and points outside the crop keep their label. Memory
  points only matter in voxels that hold a current point. Vectorised: each current voxel is
  named by one of its points through a key -> point table (a cached dense table; np.unique and
  searchsorted for grids over 64 M cells); memory votes are looked up frame by frame and counted
  with bincount.
  """
  cur_labels_N = np.asarray(cur_labels_N)
  out_N = cur_labels_N.copy()
  g = _grid(voxel_size, crop_min, crop_max)
  cur_idx, cur_keys = _inside_keys(_columns(cur_xyz_Nx3), g)
  n_in = cur_idx.size
  if n_in == 0:
    return out_N
  _check_lists(mem_xyz_list, mem_labels_list)
  lab = _int_labels(cur_labels_N[cur_idx])
  dense = g[4] <= _DENSE_LIMIT
  if dense:
    tbl = _slot_table(g[4])
    tbl[cur_keys] = np.arange(n_in, dtype=np.int32)
    rep = tbl[cur_keys]               # a point of the voxel names it (whichever: all agree)
    n_slots = n_in
  else:
    uniq, rep = np.unique(cur_keys, return_inverse=True)
    n_slots = uniq.size
  remember = _rememberable(mem_xyz_list, mem_labels_list)
  columns = []
  try:
    # One bincount: code (slot + 1) * 2 + moving; code 0 or 1: no vote.
    codes = [np.where(_voters(lab), (rep + 1) * 2 + (lab == MOVING), 0)]
    for cols, mlab in _memory(mem_xyz_list, mem_labels_list):
      idx, keys, col = _inside_keys(cols, g, _voters(mlab), column=True)
      if remember:
        columns.append((idx, col))
      if dense:
        pos = tbl[keys]
      else:
        pos = np.minimum(np.searchsorted(uniq, keys), n_slots - 1)
        pos[uniq[pos] != keys] = -1
      pos += 1
      pos *= 2
      pos += mlab[idx] == MOVING
      codes.append(pos)
  finally:
    if dense:
      tbl[cur_keys] = -1
  _local.columns = (g, list(mem_xyz_list), list(mem_labels_list), columns) if remember else None
  counts = np.bincount(np.concatenate(codes), minlength=2 * (n_slots + 1)).reshape(-1, 2)[1:]
  mov, total = counts[rep, 1], counts[rep, 0] + counts[rep, 1]
  voted = total > 0
  out_N[cur_idx[voted]] = np.where(2 * mov[voted] > total[voted], MOVING, STATIC).astype(out_N.dtype)
  return out_N


def instance_vote(cur_xyz_Nx3: np.ndarray, cur_labels_N: np.ndarray, movable_N: np.ndarray,
                  mem_xyz_list: Sequence[np.ndarray], mem_labels_list: Sequence[np.ndarray],
                  eps: float = 0.3, min_samples: int = 5, min_cluster_points: int = 30,
                  bottom_raise: float = 0.2, *, count_labels_N: np.ndarray | None = None) -> np.ndarray:
  """Instance-based voting (IBV, SPEC 7). Returns new labels [N] (`cur_labels_N`'s dtype).

  DBSCAN(eps, min_samples) over the current points predicted movable (`movable_N == 2`); clusters
  with more than `min_cluster_points` points are kept (others, and noise, are left alone). For
  each kept cluster: its axis-aligned box (bounds inclusive) with the bottom raised by
  `bottom_raise`; the votes are the labels of every current point (cluster or not) and every
  memory point inside the box; the cluster becomes moving when 2 x moving votes > static votes,
  else static, and every point of the cluster takes that label (the rest of `cur_labels_N` is
  kept). The current frame votes with `count_labels_N` when given, else with `cur_labels_N`
  (evaluation passes the voxel-voted labels; the released code counts the raw network labels of
  the current frame: docs/SPEED.md).
  Ours: a cluster whose box holds no vote at all (e.g. shorter than `bottom_raise`) is left alone.
  """
  cur_labels_N = np.asarray(cur_labels_N)
  out_N = cur_labels_N.copy()
  count_N = cur_labels_N if count_labels_N is None else np.asarray(count_labels_N)
  if count_N.shape != cur_labels_N.shape:
    raise ValueError(f"instance_vote: count_labels_N {count_N.shape} and cur_labels_N "
                     f"{cur_labels_N.shape} differ")
  cand = np.flatnonzero(np.asarray(movable_N) == 2)
  if cand.size <= min_cluster_points or cand.size < min_samples:
    return out_N
  cols = _columns(cur_xyz_Nx3)
  pts = np.stack([c[cand] for c in cols], axis=1)
  cluster = dbscan_labels(pts, eps, min_samples)
  ids, counts = np.unique(cluster[cluster >= 0], return_counts=True)
  ids = ids[counts > min_cluster_points]
  if ids.size == 0:
    return out_N
  _check_lists(mem_xyz_list, mem_labels_list)
  order = np.argsort(cluster, kind="stable")
  sorted_ = cluster[order]
  members = [order[a:b] for a, b in zip(np.searchsorted(sorted_, ids, "left"),
                                         np.searchsorted(sorted_, ids, "right"))]  # into cand
  lo = np.stack([pts[m].min(axis=0) for m in members]).astype(np.float64)
  hi = np.stack([pts[m].max(axis=0) for m in members]).astype(np.float64)
  lo[:, 2] += bottom_raise
  count_N = _int_labels(count_N)
  votes = None
  known = _remembered(mem_xyz_list, mem_labels_list)
  if known is not None:   # the memory's voxel columns from voxel_vote: no pass over its points
    g, columns = known
    cur = (cols, count_N, *_inside_keys(cols, g, _voters(count_N), column=True)[::2])
    votes = box_votes_columns(lo, hi, g, [cur] + [(c, lab, i, col) for (c, lab), (i, col) in
                                                  zip(_memory(mem_xyz_list, mem_labels_list), columns)])
  if votes is None:
    votes = box_votes(lo, hi, [(cols, count_N), *_memory(mem_xyz_list, mem_labels_list)])
  moving, static = votes
  for m, mv, st in zip(members, moving, static):
    if mv + st:
      out_N[cand[m]] = MOVING if 2 * mv > st else STATIC
  return out_N
