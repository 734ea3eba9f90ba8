"""Compiled per-point loops of the eval window (numba): a scan's finite points, a moved frame's
crop, features and grid coordinates written straight into the padded window, the network's
outputs mapped back onto the scan's points, and the voxel thinning of `eval.input_voxel`.

Used by data/window.py and segment/network.py. Every float operation is the one of the NumPy code they replace
(data/features.py: float32 arithmetic in the same order, crop bounds compared in float64, asin and
atan2 evaluated in float64 and rounded to float32); numba compiles without fastmath, so LLVM
neither reorders nor fuses them into FMAs, and the windows are bit for bit those of
`features.point_features` / `features.point_coords` (tests/test_window_kernels.py). The only
freedom is the float64 asin / atan2 (libm here, NumPy's own SIMD code there): both are within an
ulp of the true value, so their float32 roundings agree except within a float64 ulp of a float32
rounding boundary, as features.py says of the NumPy code on different CPUs.

Compiled once per machine (`compiled.njit`, cached like voting/kernels.py): 2.0 s for all of
them on an empty cache here, 0.14 s to load them from it.
"""
from __future__ import annotations

import math

import numpy as np

from streammos_jax.compiled import njit as _jit


@_jit
def finite_split(points_Nx4, xyz_Mx3, rem_M, index_M) -> int:
  """The rows of points_Nx4 (float32) whose four values are finite, in order, into xyz_Mx3,
  rem_M and their row numbers into index_M (all sized N); returns how many."""
  k = 0
  for i in range(points_Nx4.shape[0]):
    x, y, z, r = points_Nx4[i, 0], points_Nx4[i, 1], points_Nx4[i, 2], points_Nx4[i, 3]
    if math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(r):
      xyz_Mx3[k, 0] = x
      xyz_Mx3[k, 1] = y
      xyz_Mx3[k, 2] = z
      rem_M[k] = r
      index_M[k] = i
      k += 1
  return k


@_jit
def _inside(x, y, z, lo_3, hi_3) -> bool:
  """crop_min <= p < crop_max on every axis, in float64, and finite: features.crop_mask."""
  if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
    return False
  return (np.float64(x) >= lo_3[0] and np.float64(x) < hi_3[0] and np.float64(y) >= lo_3[1]
          and np.float64(y) < hi_3[1] and np.float64(z) >= lo_3[2] and np.float64(z) < hi_3[2])


@_jit
def count_inside(rot_Nx3, t_3, lo_3, hi_3) -> int:
  """How many points rot_Nx3 + t_3 (float32 adds) fall inside the crop."""
  n = 0
  for i in range(rot_Nx3.shape[0]):
    if _inside(rot_Nx3[i, 0] + t_3[0], rot_Nx3[i, 1] + t_3[1], rot_Nx3[i, 2] + t_3[2], lo_3, hi_3):
      n += 1
  return n


@_jit
def place_frame(rot_Nx3, t_3, rem_N, orig_N, lo_3, hi_3, bev_lo_2, cell_2, rv_4, with_rv,
                feats_Px7, coords_Px4, index_P) -> int:
  """One frame of the window: points rot_Nx3 + t_3 inside the crop, in order, as their 7
  features (features.point_features) and 4 grid coordinates (features.point_coords; the
  range-view pair only when `with_rv`, else left as it is), and their original row numbers into
  index_P when it is not empty. rv_4: fov_up, d_theta, d_phi, float32(pi); returns the count."""
  write_index = index_P.size > 0
  eps = np.float32(1e-12)
  fov_up, d_theta, d_phi, pi = rv_4[0], rv_4[1], rv_4[2], rv_4[3]
  k = 0
  for i in range(rot_Nx3.shape[0]):
    x = rot_Nx3[i, 0] + t_3[0]
    y = rot_Nx3[i, 1] + t_3[1]
    z = rot_Nx3[i, 2] + t_3[2]
    if not _inside(x, y, z, lo_3, hi_3):
      continue
    ss = x * x
    ss = ss + y * y
    ss = ss + z * z
    r = np.sqrt(ss)
    cx = (x - bev_lo_2[0]) / cell_2[0]
    cy = (y - bev_lo_2[1]) / cell_2[1]
    feats_Px7[k, 0] = x
    feats_Px7[k, 1] = y
    feats_Px7[k, 2] = z
    feats_Px7[k, 3] = rem_N[i]
    feats_Px7[k, 4] = r
    feats_Px7[k, 5] = cx - np.floor(cx)
    feats_Px7[k, 6] = cy - np.floor(cy)
    coords_Px4[k, 0] = cx
    coords_Px4[k, 1] = cy
    if with_rv:
      d = r + eps
      asin = np.float32(math.asin(np.float64(z / d)))
      atan2 = np.float32(math.atan2(np.float64(x), np.float64(y)))
      coords_Px4[k, 2] = (fov_up - asin) / d_theta
      coords_Px4[k, 3] = (pi - atan2) / d_phi
    if write_index:
      index_P[k] = orig_N[i]
    k += 1
  return k


@_jit
def _put(n, p, head2, motion_Px3, movable_Px3, static_moving, probs_Nx3, raw_N, mov_probs_Nx3, mov_N) -> None:
  """Slot p's softmax rows and labels onto scan point n."""
  for c in range(3):
    probs_Nx3[n, c] = motion_Px3[p, c]
  raw_N[n] = _label(motion_Px3[p, 0], motion_Px3[p, 1], motion_Px3[p, 2], static_moving)
  if head2:
    for c in range(3):
      mov_probs_Nx3[n, c] = movable_Px3[p, c]
    mov_N[n] = _label(movable_Px3[p, 0], movable_Px3[p, 1], movable_Px3[p, 2], static_moving)


@_jit
def map_back(index_P, motion_Px3, movable_Px3, static_moving, probs_Nx3, raw_N, mov_probs_Nx3, mov_N) -> None:
  """The network's slots back onto the scan's points (index_P: point row, -1 padding): softmax
  rows and labels, argmax over the three classes (first maximum, NaN wins as in np.argmax) or,
  with `static_moving`, 1 + argmax over static and moving. `movable_Px3` empty: no head 2."""
  head2 = movable_Px3.shape[0] > 0
  for p in range(index_P.shape[0]):
    n = index_P[p]
    if n < 0:
      continue
    _put(n, p, head2, motion_Px3, movable_Px3, static_moving, probs_Nx3, raw_N, mov_probs_Nx3, mov_N)


@_jit
def map_back_spread(index_P, inverse_N, num_kept, motion_Px3, movable_Px3, static_moving, probs_Nx3, raw_N,
                    mov_probs_Nx3, mov_N) -> None:
  """`map_back` onto the kept points of a thinned scan (index_P: kept point per slot), then to
  every scan point through inverse_N (its kept point, -1: none), in one pass over the scan."""
  head2 = movable_Px3.shape[0] > 0
  slot_K = np.full(num_kept, -1, np.int64)
  for p in range(index_P.shape[0]):
    if index_P[p] >= 0:
      slot_K[index_P[p]] = p
  for n in range(inverse_N.shape[0]):
    j = inverse_N[n]
    if j < 0:
      continue
    p = slot_K[j]
    if p < 0:
      continue
    _put(n, p, head2, motion_Px3, movable_Px3, static_moving, probs_Nx3, raw_N, mov_probs_Nx3, mov_N)


@_jit
def _label(a, b, c, static_moving) -> int:
  """np.argmax of (a, b, c) (the first maximum; the first NaN wins), or 1 + that of (b, c)."""
  if static_moving:
    if math.isnan(b):
      return 1
    if math.isnan(c):
      return 2
    return 1 if b >= c else 2
  if math.isnan(a):
    return 0
  best, v = 0, a
  if math.isnan(b):
    return 1
  if b > v:
    best, v = 1, b
  if math.isnan(c):
    return 2
  return 2 if c > v else best


@_jit
def _cell(u, lim) -> int:
  """floor(u) clamped to [-lim, lim - 1], shifted to [0, 2 lim) (u a float64, lim 2^20)."""
  f = np.floor(u)
  f = -lim if f < -lim else (lim - 1.0 if f > lim - 1.0 else f)
  return np.int64(f + lim)


@_jit
def thin_voxels(points_Nx4, voxel, keep_N, inverse_N, table_keys_T, table_slot_T) -> int:
  """The first point of every occupied voxel (edge `voxel`: float64 floor(p * (1 / voxel)) per axis,
  clamped to [-2^20, 2^20), so +-100 km at 0.1 m) among the finite rows of points_Nx4: their row
  numbers into keep_N, in order; inverse_N[i]: the kept slot of row i's voxel (-1 for a non-finite
  row). The open-addressing table (T = a power of two >= 2 N cells, slots -1) is the caller's;
  returns the number kept."""
  mask = table_slot_T.size - 1
  bits, t = 0, table_slot_T.size
  while t > 1:
    t >>= 1
    bits += 1
  shift = 64 - bits   # the hash's top bits index the table (T = 2^bits)
  lim = 2.0 ** 20
  inv = 1.0 / voxel
  k = 0
  for i in range(points_Nx4.shape[0]):
    x, y, z, r = points_Nx4[i, 0], points_Nx4[i, 1], points_Nx4[i, 2], points_Nx4[i, 3]
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(r)):
      inverse_N[i] = -1
      continue
    a = _cell(np.float64(x) * inv, lim)
    b = _cell(np.float64(y) * inv, lim)
    c = _cell(np.float64(z) * inv, lim)
    key = (a << np.int64(42)) | (b << np.int64(21)) | c
    h = np.int64((np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(shift))
    while True:
      s = table_slot_T[h]
      if s < 0:
        table_slot_T[h] = k
        table_keys_T[h] = key
        keep_N[k] = i
        inverse_N[i] = k
        k += 1
        break
      if table_keys_T[h] == key:
        inverse_N[i] = s
        break
      h = (h + 1) & mask
  return k
