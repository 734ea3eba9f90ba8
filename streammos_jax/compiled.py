"""The one way this package compiles a per-point loop with numba (voting/kernels*.py,
data/window_kernels.py)."""
from __future__ import annotations

import numba


def njit(fn):
  """numba.njit with the on-disk cache (`cache=True`: the machine code next to the module, or under
  NUMBA_CACHE_DIR) and without the GIL, or without the cache where numba finds no usable cache
  directory (each process then compiles on its first call)."""
  try:
    return numba.njit(cache=True, nogil=True)(fn)
  except RuntimeError:   # "cannot cache function ...: no locator available"
    return numba.njit(nogil=True)(fn)
