"""Votes inside axis-aligned boxes, for instance voting (voting/long_term.py, docs/SPEED.md).

`box_votes(lo, hi, sets)` counts, per box k, the points of `sets` with label 2 (moving) and with
label 1 (static) that lie inside [lo_k, hi_k] (bounds inclusive, float32 points compared as
float64 numbers). Instead of one scan of every point per box, a 2-D owner grid names per cell
the box whose footprint may touch it (or 'several'): a point is tested against its cell's box
only, the few points in cells of several boxes against every box. One compiled pass per set
(voting/kernels.py: owner_grid, box_votes).
"""
from __future__ import annotations

import threading
from typing import Iterable

import numpy as np

from streammos_jax.voting import kernels as K


def box_votes(lo_Kx3: np.ndarray, hi_Kx3: np.ndarray, sets: Iterable) -> tuple[np.ndarray, np.ndarray]:
  """(moving, static) int64 votes [K] of `sets` ((float32 N x 3 points, integer labels) pairs)
  inside each box.

  Owner grid of cells of 0.25 m or more (at most ~4 M cells) over the boxes, 2 empty cells on
  each side; a point's cell is trunc((p - origin) * (1 / c)) in float32, and each box claims its
  cell range widened by 1 % of a cell, far more than that arithmetic's rounding.
  """
  lo_Kx3 = np.ascontiguousarray(lo_Kx3, np.float64)
  hi_Kx3 = np.ascontiguousarray(hi_Kx3, np.float64)
  n_box = lo_Kx3.shape[0]
  if n_box == 0:
    return np.zeros(0, np.int64), np.zeros(0, np.int64)
  lo2, hi2 = lo_Kx3[:, :2].min(axis=0), hi_Kx3[:, :2].max(axis=0)
  c = max(0.25, float(np.max(hi2 - lo2)) / 2048)
  org = lo2 - 2 * c
  gx, gy = (np.floor((hi2 - org) / c).astype(np.int64) + 4).tolist()
  owner = K.owner_grid(lo_Kx3, hi_Kx3, org, c, gx, gy)
  x0, y0, inv = np.float32(org[0]), np.float32(org[1]), np.float32(1.0 / c)
  counts = np.zeros((4, 2 * n_box), np.int64)
  for xyz, lab in sets:
    cell = _cells(xyz.shape[0])
    K.box_cells(xyz, lab, x0, y0, inv, gx, gy, cell)
    K.box_votes(xyz, lab, cell, owner, lo_Kx3, hi_Kx3, counts)
  counts = counts.sum(axis=0)
  return counts[1::2].copy(), counts[0::2].copy()


_local = threading.local()


def _cells(n: int) -> np.ndarray:
  """A per-thread int32 work array of n cells (kept: fresh memory costs page faults)."""
  buf = getattr(_local, "cells", None)
  if buf is None or buf.size < n:
    buf = _local.cells = np.empty(n, np.int32)
  return buf[:n]
