# FROZEN reference: streammos_jax/voting/long_term.py as it was before the speed work,
# verbatim below (only these comment lines were added). Do not edit or "improve" it:
# tests/test_voting_speed.py checks that the current voting module gives exactly these labels,
# and benchmarks/bench_voting.py times it as the "before" column.
"""Long-term memory and voting (SPEC 7): voxel-based (VBV) and instance-based (IBV). Host code.

Labels are MOS classes: 0 unknown, 1 static, 2 moving. Only labels 1 and 2 vote; a point labelled
0 (unknown, e.g. outside the crop) casts no vote, in the current frame or in the memory.

Typical use per frame t (the caller decides whether raw or refined labels go into the memory):

    mem_xyz, mem_lab = memory.get(pose_t)        # the last M frames, in frame t
    lab = voxel_vote(xyz, raw, mem_xyz, mem_lab, voxel_size, crop_min, crop_max)
    lab = instance_vote(xyz, lab, movable, mem_xyz, mem_lab)   # needs head 2
    memory.push(xyz, raw or lab, pose_t)
"""
from __future__ import annotations

import collections
from typing import Sequence

import numpy as np
from sklearn.cluster import DBSCAN

STATIC, MOVING = 1, 2


def transform_points(xyz_Nx3: np.ndarray, T_4x4: np.ndarray) -> np.ndarray:
  """Applies a 4x4 rigid transform to points: R @ p + t."""
  T_4x4 = np.asarray(T_4x4, np.float64)
  return (np.asarray(xyz_Nx3, np.float64) @ T_4x4[:3, :3].T + T_4x4[:3, 3]).astype(np.float32)


class LongTermMemory:
  """The last M label maps with their points (each in the LiDAR frame of its own scan) and poses.

  `push` stores a frame; once M frames are held, the oldest is dropped. `get(pose_t)` returns
  the stored points moved into the current frame by inv(P_t) @ P_k (oldest first). M = 0 stores
  nothing. Whether raw network labels or refined (voted) labels are pushed is the caller's choice.
  """

  def __init__(self, M: int):
    if M < 0:
      raise ValueError(f"LongTermMemory: M must be >= 0, got {M}")
    self.M = int(M)
    self._frames: collections.deque = collections.deque(maxlen=max(self.M, 1))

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
    self._frames.append((xyz_Nx3.copy(), labels_N.copy(), np.asarray(pose_4x4, np.float64).copy()))

  def get(self, pose_t_4x4: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(xyz list, labels list) of the stored frames, points moved into the frame of `pose_t`."""
    inv_t = np.linalg.inv(np.asarray(pose_t_4x4, np.float64))
    xyz_list, labels_list = [], []
    for xyz, labels, pose_k in self._frames:
      xyz_list.append(transform_points(xyz, inv_t @ pose_k))
      labels_list.append(labels)
    return xyz_list, labels_list


def _concat(xyz_list: Sequence[np.ndarray], labels_list: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
  if len(xyz_list) != len(labels_list):
    raise ValueError("voting: memory point and label lists differ in length")
  if not xyz_list:
    return np.zeros((0, 3), np.float32), np.zeros((0,), np.int64)
  return (np.concatenate([np.asarray(x, np.float32).reshape(-1, 3) for x in xyz_list]),
          np.concatenate([np.asarray(l).reshape(-1) for l in labels_list]).astype(np.int64))


def _grid_dims(voxel_size, crop_min, crop_max) -> np.ndarray:
  lo, hi = np.asarray(crop_min, np.float64), np.asarray(crop_max, np.float64)
  vs = np.asarray(voxel_size, np.float64)
  return np.maximum(np.ceil((hi - lo) / vs - 1e-6).astype(np.int64), 1)  # 512 x 512 x 30 (paper)


def voxel_keys(xyz_Nx3: np.ndarray, voxel_size: Sequence[float], crop_min: Sequence[float],
               crop_max: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
  """(int64 flat voxel key [N], -1 outside; inside-crop mask [N]); the crop is [min, max).

  float32 arithmetic (the same for current and memory points, so they always agree).
  """
  xyz = np.asarray(xyz_Nx3, np.float32).reshape(-1, 3)
  lo = np.asarray(crop_min, np.float32)
  hi = np.asarray(crop_max, np.float32)
  dims = _grid_dims(voxel_size, crop_min, crop_max)
  inside = np.all((xyz >= lo) & (xyz < hi), axis=1)
  xyz = np.where(inside[:, None], xyz, lo)  # non-finite or outside points: a harmless stand-in
  idx = np.floor((xyz - lo) / np.asarray(voxel_size, np.float32)).astype(np.int64)
  np.clip(idx, 0, dims - 1, out=idx)
  keys = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
  keys[~inside] = -1
  return keys, inside


_DENSE_LIMIT = 1 << 26  # voxel grids up to 64 M cells use a dense key -> slot table


def voxel_vote(cur_xyz_Nx3: np.ndarray, cur_labels_N: np.ndarray, mem_xyz_list: Sequence[np.ndarray],
               mem_labels_list: Sequence[np.ndarray], voxel_size: Sequence[float],
               crop_min: Sequence[float], crop_max: Sequence[float]) -> np.ndarray:
  """Voxel-based voting (VBV, SPEC 7). Returns new labels [N] (input dtype).

  Voxels of `voxel_size` tile the crop [crop_min, crop_max). Every current and memory point in the
  crop with label 1 or 2 votes once (label 0 does not vote). Each voxel that holds a current point
  and at least one vote takes the majority (moving only when moving votes > static votes, so
  ties go to static), and all current points in it take that label (label-0 points included).
  Current points in voxels with no vote and points outside the crop keep their label. Memory
  points only matter in voxels that hold a current point. Vectorised (no loop over points):
  np.unique over the current voxel keys, a dense key -> slot table (or searchsorted for grids
  over 64 M cells) for the memory points, bincount for the votes.
  """
  cur_labels_N = np.asarray(cur_labels_N)
  out_N = cur_labels_N.copy()
  cur_keys, cur_in = voxel_keys(cur_xyz_Nx3, voxel_size, crop_min, crop_max)
  if not np.any(cur_in):
    return out_N
  uniq_V, inv = np.unique(cur_keys[cur_in], return_inverse=True)
  v = uniq_V.size
  lab_cur = cur_labels_N[cur_in].astype(np.int64)
  static_V = np.bincount(inv, weights=(lab_cur == STATIC), minlength=v)
  moving_V = np.bincount(inv, weights=(lab_cur == MOVING), minlength=v)
  mem_xyz, mem_lab = _concat(mem_xyz_list, mem_labels_list)
  if mem_xyz.shape[0]:
    mem_keys, mem_in = voxel_keys(mem_xyz, voxel_size, crop_min, crop_max)
    voter = mem_in & ((mem_lab == STATIC) | (mem_lab == MOVING))
    mk, ml = mem_keys[voter], mem_lab[voter]
    n_vox = int(np.prod(_grid_dims(voxel_size, crop_min, crop_max)))
    if n_vox <= _DENSE_LIMIT:
      slot = np.full(n_vox, -1, np.int32)
      slot[uniq_V] = np.arange(v, dtype=np.int32)
      pos = slot[mk]
      hit = pos >= 0
    else:
      pos = np.minimum(np.searchsorted(uniq_V, mk), v - 1)
      hit = uniq_V[pos] == mk
    static_V += np.bincount(pos[hit], weights=(ml[hit] == STATIC), minlength=v)
    moving_V += np.bincount(pos[hit], weights=(ml[hit] == MOVING), minlength=v)
  voted_V = (static_V + moving_V) > 0
  new_V = np.where(moving_V > static_V, MOVING, STATIC)
  sel = np.flatnonzero(cur_in)
  changed = voted_V[inv]
  out_N[sel[changed]] = new_V[inv[changed]].astype(out_N.dtype)
  return out_N


def instance_vote(cur_xyz_Nx3: np.ndarray, cur_labels_N: np.ndarray, movable_N: np.ndarray,
                  mem_xyz_list: Sequence[np.ndarray], mem_labels_list: Sequence[np.ndarray],
                  eps: float = 0.3, min_samples: int = 5, min_cluster_points: int = 30,
                  bottom_raise: float = 0.2) -> np.ndarray:
  """Instance-based voting (IBV, SPEC 7). Returns new labels [N] (input dtype).

  DBSCAN(eps, min_samples) over the current points predicted movable (`movable_N == 2`); clusters
  with more than `min_cluster_points` points are kept (others, and noise, are left alone). For
  each kept cluster: its axis-aligned box (bounds inclusive) with the bottom raised by
  `bottom_raise`; the votes are the labels of every current point (`cur_labels_N`, cluster or
  not) and every memory point inside the box; the cluster becomes moving when
  2 x moving votes > static votes, else static, and every point of the cluster takes that label.
  Ours: a cluster whose box holds no vote at all (e.g. shorter than `bottom_raise`) is left alone.
  """
  cur_xyz = np.asarray(cur_xyz_Nx3, np.float32).reshape(-1, 3)
  cur_labels_N = np.asarray(cur_labels_N)
  out_N = cur_labels_N.copy()
  cand = np.flatnonzero(np.asarray(movable_N) == 2)
  if cand.size <= min_cluster_points or cand.size < min_samples:
    return out_N
  cluster = DBSCAN(eps=eps, min_samples=min_samples).fit_predict(cur_xyz[cand])
  ids, counts = np.unique(cluster[cluster >= 0], return_counts=True)
  ids = ids[counts > min_cluster_points]
  if ids.size == 0:
    return out_N
  mem_xyz, mem_lab = _concat(mem_xyz_list, mem_labels_list)
  vote_xyz = np.concatenate([cur_xyz, mem_xyz])
  vote_lab = np.concatenate([cur_labels_N.astype(np.int64), mem_lab])
  voter = (vote_lab == STATIC) | (vote_lab == MOVING)
  # Boxes of all kept clusters, then one pre-filter of the voters to their union's bounds.
  boxes = []
  for cid in ids:
    pts = cur_xyz[cand[cluster == cid]]
    lo, hi = pts.min(axis=0).astype(np.float64), pts.max(axis=0).astype(np.float64)
    lo[2] += bottom_raise
    boxes.append((cid, lo, hi))
  all_lo = np.min([b[1] for b in boxes], axis=0)
  all_hi = np.max([b[2] for b in boxes], axis=0)
  near = voter & np.all((vote_xyz >= all_lo) & (vote_xyz <= all_hi), axis=1)
  v_xyz, v_lab = vote_xyz[near], vote_lab[near]
  for cid, lo, hi in boxes:
    inside = np.all((v_xyz >= lo) & (v_xyz <= hi), axis=1)
    moving = int(np.sum(v_lab[inside] == MOVING))
    static = int(np.sum(v_lab[inside] == STATIC))
    if moving + static == 0:
      continue
    out_N[cand[cluster == cid]] = MOVING if 2 * moving > static else STATIC
  return out_N
