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
tests/test_voting_speed.py. All per-point work is compiled with numba (voting/kernels*.py,
cached on disk): the memory transform (BLAS's FMA chain in one pass; the BLAS product on one
thread where that chain differs), voxel keys, key -> voxel lookups and counts, DBSCAN, box tests;
work arrays are kept between frames (fresh memory costs page faults).
"""
from __future__ import annotations

import collections
import functools
import sys
import threading
from typing import Sequence

import numpy as np
from threadpoolctl import ThreadpoolController

from streammos_jax.voting import kernels as K
from streammos_jax.voting.boxes import box_votes
from streammos_jax.voting.dbscan import dbscan_labels

STATIC, MOVING = 1, 2


@functools.lru_cache(maxsize=1)
def _blas() -> ThreadpoolController:
  return ThreadpoolController()


def transform_points(xyz_Nx3: np.ndarray, T_4x4: np.ndarray) -> np.ndarray:
  """Applies a 4x4 rigid transform to points: R @ p + t."""
  T_4x4 = np.asarray(T_4x4, np.float64)
  return (np.asarray(xyz_Nx3, np.float64) @ T_4x4[:3, :3].T + T_4x4[:3, 3]).astype(np.float32)


def _refs(items: list, i: int) -> int:
  """Reference count of items[i], as seen from here (compared with _UNSHARED, measured the same
  way, so whatever the interpreter adds for the call cancels out)."""
  return sys.getrefcount(items[i])


_UNSHARED = _refs([np.empty(0)], 0)   # an array only a list holds


class LongTermMemory:
  """The last M label maps with their points (each in the LiDAR frame of its own scan) and poses.

  `push` stores a frame; once M frames are held, the oldest is dropped. `get(pose_t)` returns
  the stored points moved into the current frame by inv(P_t) @ P_k (oldest first), the same
  float32 values as `transform_points` gives (points kept as float32 3 x N; one compiled pass
  per frame computes R @ X + t as BLAS does, see _fused_transform_ok, else one BLAS call and a
  compiled shift and cast; handed back as column-major N x 3 arrays), read-only, as are the
  labels. M = 0 stores nothing.
  Whether raw network labels or refined (voted) labels are pushed is the caller's choice.
  """

  def __init__(self, M: int):
    if M < 0:
      raise ValueError(f"LongTermMemory: M must be >= 0, got {M}")
    self.M = int(M)
    self._frames: collections.deque = collections.deque(maxlen=max(self.M, 1))
    self._work = np.zeros(0, np.float64)
    self._pool: list[np.ndarray] = []   # float32 output buffers of get(), reused once released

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
    labels_N.flags.writeable = False   # handed out by get()
    self._frames.append((np.ascontiguousarray(xyz_Nx3.T), labels_N, np.asarray(pose_4x4, np.float64).copy()))

  def _buffer(self, size: int, taken: int) -> np.ndarray:
    """A float32 buffer of >= size for get(): one no array handed out earlier still uses (its
    only references are the pool's and this loop's; any view of it, however derived, holds one
    more), else a new one. Reusing them saves the page faults of fresh memory (~3 ms per 1 M
    points). `taken`: buffers this get() already used, at the front of the pool."""
    for i in range(taken, len(self._pool)):
      if self._pool[i].size >= size and _refs(self._pool, i) == _UNSHARED:
        self._pool[taken], self._pool[i] = self._pool[i], self._pool[taken]
        return self._pool[taken]
    buf = np.empty(size, np.float32)
    self._pool.insert(taken, buf)
    del self._pool[2 * max(self.M, 1):]   # a bounded pool; dropped buffers die with their views
    return buf

  def get(self, pose_t_4x4: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(xyz list, labels list) of the stored frames, points moved into the frame of `pose_t`."""
    inv_t = np.linalg.inv(np.asarray(pose_t_4x4, np.float64))
    xyz_list, labels_list = [], []
    if not self._frames:
      return xyz_list, labels_list
    fused = _fused_transform_ok()
    with _blas().limit(limits=1, user_api="blas"):  # a 3 x 3 product: a second thread only waits
      for xyz_3xN, labels, pose_k in self._frames:
        T = inv_t @ pose_k
        R, t = np.ascontiguousarray(T[:3, :3]), np.ascontiguousarray(T[:3, 3])
        n = xyz_3xN.shape[1]
        out = self._buffer(3 * n, taken=len(xyz_list))[:3 * n].reshape(3, n)
        if fused:
          K.transform(R, t, xyz_3xN, out)
        else:
          if self._work.size < 3 * n:
            self._work = np.empty(3 * n, np.float64)
          work = self._work[:3 * n].reshape(3, n)
          np.matmul(R, xyz_3xN.astype(np.float64), out=work)
          K.shift_to_f32(work, t, out)
        xyz = out.T
        xyz.flags.writeable = False
        xyz_list.append(xyz)
        labels_list.append(labels)
    return xyz_list, labels_list


@functools.lru_cache(maxsize=1)
def _fused_transform_ok() -> bool:
  """Whether kernels.transform gives BLAS's bits here: float64 R @ X (X float32) on a probe
  of 6000 points and 4 rigid transforms, compared entry by entry before the float32 rounding
  (a different FMA order, or no FMA, changes ~20-35 % of these entries), and after it with the
  translation. OpenBLAS's dgemm computes fma(r2, x2, fma(r1, x1, r0 * x0)) on FMA machines
  (checked on 900 k entries); elsewhere the memory keeps the BLAS product."""
  rng = np.random.default_rng(0)
  X = np.concatenate([rng.normal(scale=30, size=(3, 4000)), rng.uniform(-80, 80, size=(3, 2000))], axis=1)
  X = np.ascontiguousarray(X.astype(np.float32))
  with _blas().limit(limits=1, user_api="blas"):
    for yaw, pitch in ((0.3, 0.01), (2.0, -0.02), (-1.2, 0.0), (3.1, 0.05)):
      cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
      R = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
      t = rng.normal(scale=20, size=3)
      got64, got32 = np.empty(X.shape), np.empty(X.shape, np.float32)
      K.transform(R, np.zeros(3), X, got64)
      K.transform(R, t, X, got32)
      want = transform_points(X.T, np.r_[np.c_[R, t], [[0, 0, 0, 1]]]).T
      if not (np.array_equal(got64, R @ X.astype(np.float64)) and np.array_equal(got32, want)):
        return False
  return True


def _check_lists(xyz_list: Sequence, labels_list: Sequence) -> None:
  if len(xyz_list) != len(labels_list):
    raise ValueError("voting: memory point and label lists differ in length")


def _points(xyz) -> np.ndarray:
  """float32 N x 3 points, any layout (no copy for float32 input)."""
  return np.asarray(xyz, np.float32).reshape(-1, 3)


def _int_labels(labels) -> np.ndarray:
  """Labels as integers (floats truncated as astype(int64) does); booleans as uint8."""
  labels = np.asarray(labels).reshape(-1)
  if labels.dtype == np.bool_:
    return labels.view(np.uint8)
  return labels if labels.dtype.kind in "iu" else labels.astype(np.int64)


def _grid_dims(voxel_size, crop_min, crop_max) -> np.ndarray:
  lo, hi = np.asarray(crop_min, np.float64), np.asarray(crop_max, np.float64)
  vs = np.asarray(voxel_size, np.float64)
  return np.maximum(np.ceil((hi - lo) / vs - 1e-6).astype(np.int64), 1)  # 512 x 512 x 30 (paper)


@functools.lru_cache(maxsize=16)
def _grid_cached(voxel_size: tuple, crop_min: tuple, crop_max: tuple) -> tuple:
  f32 = [np.float32(v) for a in (crop_min, crop_max, voxel_size) for v in np.asarray(a, np.float32)]
  return (*f32, *map(int, _grid_dims(voxel_size, crop_min, crop_max)))


def _grid(voxel_size, crop_min, crop_max) -> tuple:
  """The voxel grid as the kernels take it: float32 crop min x 3, max x 3, voxel size x 3,
  then the dims x 3 (Python ints)."""
  return _grid_cached(tuple(map(float, voxel_size)), tuple(map(float, crop_min)), tuple(map(float, crop_max)))


def voxel_keys(xyz_Nx3: np.ndarray, voxel_size: Sequence[float], crop_min: Sequence[float],
               crop_max: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
  """(int64 flat voxel key [N], -1 outside; inside-crop mask [N]); the crop is [min, max).

  float32 floor((p - crop_min) / voxel_size) per axis, clipped to the grid: the same arithmetic
  for current and memory points, so they always agree.
  """
  xyz = _points(xyz_Nx3)
  keys = np.empty(xyz.shape[0], np.int64)
  K.voxel_keys(xyz, _grid(voxel_size, crop_min, crop_max), keys)
  return keys, keys >= 0


_DENSE_LIMIT = 1 << 26  # voxel grids up to 64 M cells use a dense key -> slot table
_TABLE_MIN = 1 << 12    # else: a hash table of at least this many cells, >= 2 cells per voxel
_local = threading.local()


def _workspace(n: int, n_vox: int) -> dict:
  """Per-thread work arrays of voxel_vote, kept between calls (fresh memory costs page faults):
  the dense key -> slot table (n_vox cells, all -1 between calls) or the hash table (its size
  `hash_size` follows the voxel counts of the last frames), and arrays for n points."""
  ws = getattr(_local, "voxel", None)
  dense = n_vox <= _DENSE_LIMIT
  size = 0 if dense else max(getattr(_local, "hash_size", 0), _TABLE_MIN)
  cap = n if dense else size // 2                        # the most slots
  if ws is None or ws["tbl"].size != (n_vox if dense else 0) or ws["hkeys"].size != max(size, 1):
    ws = _local.voxel = dict(tbl=np.full(n_vox if dense else 0, -1, np.int32),
                             hkeys=np.full(max(size, 1), -1, np.int64), hslot=np.empty(max(size, 1), np.int32),
                             slot_N=np.empty(0, np.int32), dec_N=np.empty(0, np.int8), keys_N=np.empty(0, np.int64),
                             where_S=np.empty(0, np.int64), counts=np.empty((4, 0), np.int32))
  if ws["slot_N"].size < n:
    ws.update(slot_N=np.empty(n, np.int32), dec_N=np.empty(n, np.int8), keys_N=np.empty(n, np.int64))
  if ws["where_S"].size != cap and (not dense or ws["where_S"].size < cap):
    ws.update(where_S=np.empty(cap, np.int64), counts=np.empty((4, 2 * cap), np.int32))
  return ws


def voxel_vote(cur_xyz_Nx3: np.ndarray, cur_labels_N: np.ndarray, mem_xyz_list: Sequence[np.ndarray],
               mem_labels_list: Sequence[np.ndarray], voxel_size: Sequence[float],
               crop_min: Sequence[float], crop_max: Sequence[float]) -> np.ndarray:
  """Voxel-based voting (VBV, SPEC 7). Returns new labels [N] (input dtype).

  Voxels of `voxel_size` tile the crop [crop_min, crop_max). Every current and memory point in the
  crop with label 1 or 2 votes once (label 0 does not vote). Each voxel that holds a current point
  and at least one vote takes the majority (moving only when moving votes > static votes, so
  ties go to static), and all current points in it take that label (label-0 points included).
  Current points in voxels with no vote and points outside the crop keep their label. Memory
  points only matter in voxels that hold a current point. Compiled: one pass over the current
  points gives each of their voxels a slot in a key -> slot table (a cached dense table; a
  hash table for grids over 64 M cells, doubled when full) and counts their votes, one pass
  per memory frame looks its voters up and counts them.
  """
  cur_labels_N = np.asarray(cur_labels_N)
  out_N = cur_labels_N.copy()
  g = _grid(voxel_size, crop_min, crop_max)
  n_vox = g[9] * g[10] * g[11]
  xyz = _points(cur_xyz_Nx3)
  lab = _int_labels(cur_labels_N)
  n = xyz.shape[0]
  if n == 0:
    return out_N
  n_mem = max([np.size(x) // 3 for x in mem_xyz_list] + [n])   # the longest point set
  n_slots = 0
  while True:
    ws = _workspace(n_mem, n_vox)
    tbl, hkeys, hslot, where_S, counts = ws["tbl"], ws["hkeys"], ws["hslot"], ws["where_S"], ws["counts"]
    keys_N = ws["keys_N"]
    K.voxel_keys(xyz, g, keys_N[:n])
    n_slots = K.current_slots(keys_N[:n], lab, tbl, hkeys, hslot, where_S, ws["slot_N"], counts)
    if n_slots >= 0:
      break
    hkeys.fill(-1)
    _local.hash_size = 2 * hkeys.size         # more voxels than half the hash table: a larger one
  try:
    if not tbl.size:                          # next time: 2 to 8 cells per voxel
      _local.hash_size = max(_TABLE_MIN, 1 << int(3 * n_slots).bit_length()) \
          if 16 * n_slots < hkeys.size else hkeys.size
    if n_slots == 0:
      return out_N
    _check_lists(mem_xyz_list, mem_labels_list)
    for x, mlab in zip(mem_xyz_list, mem_labels_list):
      x, mlab = _points(x), _int_labels(mlab)
      keys = keys_N[:x.shape[0]]
      K.voter_keys(x, mlab, g, keys)
      if tbl.size:
        K.count_dense(keys, mlab, tbl, counts)
      else:
        K.count_hash(keys, mlab, hkeys, hslot, counts)
    dec_N = ws["dec_N"][:n]
    K.voxel_decisions(ws["slot_N"][:n], counts, dec_N)
    np.copyto(out_N.reshape(-1), dec_N, casting="unsafe", where=dec_N > 0)
    return out_N
  finally:
    (tbl if tbl.size else hkeys)[where_S[:max(n_slots, 0)]] = -1   # the table empty again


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
  xyz = _points(cur_xyz_Nx3)
  pts = xyz[cand]
  cluster = dbscan_labels(pts, eps, min_samples)
  keep = np.bincount(cluster + 1)[1:] > min_cluster_points   # per cluster number
  if not keep.any():
    return out_N
  _check_lists(mem_xyz_list, mem_labels_list)
  kept = np.cumsum(keep) - 1                                   # cluster number -> box
  box_P = np.where(cluster >= 0, np.where(keep[cluster], kept[cluster], -1), -1)
  lo, hi = K.cluster_bounds(pts, box_P, int(kept[-1]) + 1)
  lo[:, 2] += bottom_raise
  sets = [(xyz, _int_labels(count_N))] + [(_points(x), _int_labels(lab)) for x, lab in
                                          zip(mem_xyz_list, mem_labels_list)]
  moving, static = box_votes(lo, hi, sets)
  value = np.where(moving + static > 0, np.where(2 * moving > static, MOVING, STATIC), 0)[box_P]
  value[box_P < 0] = 0
  hit = value > 0
  out_N.reshape(-1)[cand[hit]] = value[hit].astype(out_N.dtype)
  return out_N
