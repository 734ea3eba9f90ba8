"""Compiled per-point loops of long-term voting (numba): memory transform, voxel votes, box votes
(DBSCAN: kernels_dbscan.py).

Used by voting/long_term.py and boxes.py. Every float operation is the one the NumPy
code before it did (float32 voxel keys: (p - crop_min) / voxel_size, truncated; float64 squared
distances summed x, then y, then z; float64 box comparisons of float32 points). numba compiles
without fastmath, so LLVM neither reorders nor fuses them into FMAs, and the labels stay bit for
bit those of tests/reference_voting.py.

Compiled once per machine: `cache=True` writes the machine code next to this file (__pycache__),
or under NUMBA_CACHE_DIR when set; where no cache directory is usable each process compiles on
its first call instead (~13 s for a frame's kernels on the 2-core development machine; ~0.3 s to
load them from the cache). Point arrays are N x 3 float32 of any layout (one compiled version
per layout and label dtype, each cached).
"""
from __future__ import annotations

import numba
import numpy as np
from llvmlite import ir
from numba.core import cgutils, types
from numba.extending import intrinsic

from streammos_jax.compiled import njit as _jit


# ------------------------------------------------------------------------------------------------
# Memory transform.

@intrinsic
def _fma(typingctx, a, b, c):
  """fma(a, b, c) = a * b + c with one rounding (llvm.fma.f64: the FMA instruction, or libm)."""
  sig = types.float64(types.float64, types.float64, types.float64)

  def codegen(context, builder, signature, args):
    d = ir.DoubleType()
    fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(d, [d, d, d]), "llvm.fma.f64")
    return builder.call(fn, args)
  return sig, codegen


@_jit
def transform(R_3x3, t_3, X_3xN, out_3xN) -> None:
  """out = R @ X + t (X float32 or float64, taken as float64), each entry computed as OpenBLAS's
  dgemm kernel does it on this machine, fma(r2, x2, fma(r1, x1, r0 * x0)), then + t, then
  stored (rounded once more when `out` is float32). voting/long_term.py checks the match before use."""
  for i in range(X_3xN.shape[1]):
    x0, x1, x2 = np.float64(X_3xN[0, i]), np.float64(X_3xN[1, i]), np.float64(X_3xN[2, i])
    for d in range(3):
      out_3xN[d, i] = _fma(R_3x3[d, 2], x2, _fma(R_3x3[d, 1], x1, R_3x3[d, 0] * x0)) + t_3[d]


@_jit
def shift_to_f32(work_3xN, t_3, out_3xN) -> None:
  """out = float32(work + t[:, None]): the translation and the cast in one pass (after BLAS)."""
  for d in range(3):
    td = t_3[d]
    for i in range(work_3xN.shape[1]):
      out_3xN[d, i] = np.float32(work_3xN[d, i] + td)


# ------------------------------------------------------------------------------------------------
# Voxel voting.

@_jit
def _voxel_key(p0, p1, p2, g) -> int:
  """Flat voxel key of one float32 point, -1 outside the crop [lo, hi) (NaN: outside); g: the
  grid as scalars (lo x 3, hi x 3, voxel size x 3 float32, dims x 3 int). Helpers of the hot
  loops take scalars only: with array arguments each call pays reference counting (~10x
  slower loops, measured)."""
  l0, l1, l2, h0, h1, h2, v0, v1, v2, d0, d1, d2 = g
  if not (p0 >= l0 and p0 < h0 and p1 >= l1 and p1 < h1 and p2 >= l2 and p2 < h2):
    return -1
  i0 = min(np.int64((p0 - l0) / v0), d0 - 1)   # float32 ops, >= 0: truncation is the floor
  i1 = min(np.int64((p1 - l1) / v1), d1 - 1)
  i2 = min(np.int64((p2 - l2) / v2), d2 - 1)
  return (i0 * d1 + i1) * d2 + i2


@_jit
def _hash(key, mask) -> int:
  """Start cell of `key` in an open-addressing table of mask + 1 cells."""
  u = np.uint64(key) * np.uint64(0x9E3779B97F4A7C15)
  u ^= u >> np.uint64(29)
  return np.int64(u & np.uint64(mask))


@_jit
def voxel_keys(xyz_Nx3, g, keys_N) -> None:
  """keys_N[i] = flat voxel key of point i, -1 outside the crop."""
  for i in range(xyz_Nx3.shape[0]):
    keys_N[i] = _voxel_key(xyz_Nx3[i, 0], xyz_Nx3[i, 1], xyz_Nx3[i, 2], g)


@_jit
def voter_keys(xyz_Nx3, lab_N, g, keys_N) -> None:
  """keys_N[i] = flat voxel key of point i when it votes (label 1 or 2) inside the crop, else -1
  (a loop LLVM vectorises for column-major points: keep it apart from the table look-ups)."""
  for i in range(xyz_Nx3.shape[0]):
    lab = lab_N[i]
    k = _voxel_key(xyz_Nx3[i, 0], xyz_Nx3[i, 1], xyz_Nx3[i, 2], g)
    keys_N[i] = k if (lab == 1 or lab == 2) else -1


@_jit
def current_slots(keys_N, lab_N, tbl, hkeys, hslot, where_S, slot_N, counts_4x2S) -> int:
  """Gives each voxel holding a current point (keys_N >= 0: inside the crop) a slot: slot_N
  (-1 outside), the key -> slot table either dense (`tbl`, n_vox cells) or, when `tbl` is
  empty, a hash table (hkeys / hslot); where_S: the key (dense) or table cell (hash) of each
  slot, to empty the table afterwards. Counts the current voters into
  counts_4x2S[0, 2 * slot + moving]. Returns the number of slots, or -1 when the hash table
  would be more than half full (the cells filled so far are in where_S)."""
  dense = tbl.size > 0
  n_slots = 0
  mask = hkeys.size - 1
  for i in range(keys_N.size):
    k = keys_N[i]
    if k < 0:
      slot_N[i] = -1
      continue
    if dense:
      s = tbl[k]
    else:
      h = _hash(k, mask)
      while hkeys[h] != k and hkeys[h] != -1:   # linear probing
        h = (h + 1) & mask
      s = hslot[h] if hkeys[h] >= 0 else -1
    if s < 0:
      if n_slots == where_S.size:
        return -1
      s = n_slots
      n_slots += 1
      if dense:
        tbl[k] = s
        where_S[s] = k
      else:
        hkeys[h] = k
        hslot[h] = s
        where_S[s] = h
      for r in range(4):
        counts_4x2S[r, 2 * s] = 0
        counts_4x2S[r, 2 * s + 1] = 0
    slot_N[i] = s
    lab = lab_N[i]
    if lab == 1:
      counts_4x2S[0, 2 * s] += 1
    elif lab == 2:
      counts_4x2S[0, 2 * s + 1] += 1
  return n_slots


@_jit
def count_dense(keys_N, lab_N, tbl, counts_4x2S) -> None:
  """Adds the votes of one memory frame's voters (voter_keys) in voxels that have a slot in the
  dense table; 4 interleaved count rows (no chain of increments of one counter)."""
  for i in range(keys_N.size):
    k = keys_N[i]
    if k >= 0:
      s = tbl[k]
      if s >= 0:
        counts_4x2S[i & 3, 2 * s + (1 if lab_N[i] == 2 else 0)] += 1


@_jit
def count_hash(keys_N, lab_N, hkeys, hslot, counts_4x2S) -> None:
  """count_dense with the hash table."""
  mask = hkeys.size - 1
  for i in range(keys_N.size):
    k = keys_N[i]
    if k >= 0:
      h = _hash(k, mask)
      while hkeys[h] != k and hkeys[h] != -1:
        h = (h + 1) & mask
      if hkeys[h] >= 0:
        counts_4x2S[i & 3, 2 * hslot[h] + (1 if lab_N[i] == 2 else 0)] += 1


@_jit
def voxel_decisions(slot_N, counts_4x2S, dec_N) -> None:
  """dec_N[i] = the majority of point i's voxel (2 when moving > static, else 1), 0: no vote."""
  for i in range(slot_N.size):
    s = slot_N[i]
    dec_N[i] = 0
    if s >= 0:
      st = counts_4x2S[0, 2 * s] + counts_4x2S[1, 2 * s] + counts_4x2S[2, 2 * s] + counts_4x2S[3, 2 * s]
      mv = (counts_4x2S[0, 2 * s + 1] + counts_4x2S[1, 2 * s + 1] + counts_4x2S[2, 2 * s + 1]
            + counts_4x2S[3, 2 * s + 1])
      if st + mv > 0:
        dec_N[i] = 2 if mv > st else 1


# ------------------------------------------------------------------------------------------------
# Cluster boxes and the votes inside them.

@_jit
def cluster_bounds(xyz_Px3, cluster_P, n_clusters):
  """(lo, hi) [n_clusters, 3] float64: per-cluster min / max of the float32 points."""
  lo = np.full((n_clusters, 3), np.inf)
  hi = np.full((n_clusters, 3), -np.inf)
  for i in range(cluster_P.size):
    k = cluster_P[i]
    if k < 0:
      continue
    for d in range(3):
      v = np.float64(xyz_Px3[i, d])
      if v < lo[k, d]:
        lo[k, d] = v
      if v > hi[k, d]:
        hi[k, d] = v
  return lo, hi


@_jit
def owner_grid(lo_Kx3, hi_Kx3, org, c, gx, gy):
  """[gx * gy] int32 grid (row-major) of 2-D cells of side c from `org`: the box whose footprint
  may touch the cell, -1 none, -2 several (cell ranges widened by 1 % of a cell). Empty boxes
  (bottom raised above the top) are left out."""
  owner = np.full(gx * gy, -1, np.int32)
  for k in range(lo_Kx3.shape[0]):
    if not lo_Kx3[k, 2] <= hi_Kx3[k, 2]:
      continue
    x0 = np.int64(np.floor((lo_Kx3[k, 0] - org[0]) / c - 0.01))
    x1 = np.int64(np.floor((hi_Kx3[k, 0] - org[0]) / c + 0.01))
    y0 = np.int64(np.floor((lo_Kx3[k, 1] - org[1]) / c - 0.01))
    y1 = np.int64(np.floor((hi_Kx3[k, 1] - org[1]) / c + 0.01))
    for ix in range(x0, x1 + 1):
      for iy in range(y0, y1 + 1):
        owner[ix * gy + iy] = k if owner[ix * gy + iy] == -1 else -2
  return owner


@_jit
def box_cells(xyz_Nx3, lab_N, x0, y0, inv, gx, gy, cell_N) -> None:
  """cell_N[i] = owner-grid cell of voter i (labels 1, 2), -1 for others and points off the
  grid: trunc((p - origin) * inv) in float32, off the exact cell only within ~1e-3 of a cell
  border (grids of <= ~2052 cells a side), inside the 1 % margin of owner_grid."""
  fgx, fgy = np.float32(gx), np.float32(gy)
  zero = np.float32(0)
  for i in range(xyz_Nx3.shape[0]):
    lab = lab_N[i]
    fx = (xyz_Nx3[i, 0] - x0) * inv
    fy = (xyz_Nx3[i, 1] - y0) * inv
    ok = (lab == 1 or lab == 2) and fx >= zero and fx < fgx and fy >= zero and fy < fgy
    fx = min(max(fx, zero), fgx - 1)            # NaN and far points: clamped, then dropped
    fy = min(max(fy, zero), fgy - 1)
    cell_N[i] = np.int32(fx) * np.int32(gy) + np.int32(fy) if ok else -1


@_jit
def box_votes(xyz_Nx3, lab_N, cell_N, owner_G, lo_Kx3, hi_Kx3, counts_4x2K) -> None:
  """Adds the voters of one set (their owner-grid cells from box_cells) inside each box
  [lo, hi] (inclusive, float64 comparisons) to counts_4x2K[:, 2 * box + moving] (4 interleaved
  rows); a point is tested against its cell's box only, or every box in cells of several."""
  K = lo_Kx3.shape[0]
  for i in range(xyz_Nx3.shape[0]):
    cell = cell_N[i]
    if cell < 0:
      continue
    o = owner_G[cell]
    if o == -1:
      continue
    x, y, z = np.float64(xyz_Nx3[i, 0]), np.float64(xyz_Nx3[i, 1]), np.float64(xyz_Nx3[i, 2])
    mv = 1 if lab_N[i] == 2 else 0
    if o >= 0:                          # branch-free test of the one box
      counts_4x2K[i & 3, 2 * o + mv] += ((x >= lo_Kx3[o, 0]) & (x <= hi_Kx3[o, 0]) & (y >= lo_Kx3[o, 1])
                                         & (y <= hi_Kx3[o, 1]) & (z >= lo_Kx3[o, 2]) & (z <= hi_Kx3[o, 2]))
    else:
      for k in range(K):
        if (x >= lo_Kx3[k, 0] and x <= hi_Kx3[k, 0] and y >= lo_Kx3[k, 1] and y <= hi_Kx3[k, 1]
            and z >= lo_Kx3[k, 2] and z <= hi_Kx3[k, 2]):
          counts_4x2K[i & 3, 2 * k + mv] += 1
