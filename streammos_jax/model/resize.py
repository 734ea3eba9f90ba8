"""Bilinear resize with align_corners=True semantics (SPEC 5).

Output pixel i samples input coordinate i * (in - 1) / (out - 1) (corner pixels aligned), as
PyTorch `F.interpolate(..., mode='bilinear', align_corners=True)`. `jax.image.resize` uses
half-pixel centres instead, hence this hand-written version. Separable: two 2-tap gathers.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _taps(n_in: int, n_out: int):
  """Static (i0, i1, frac) for one axis."""
  if n_out == 1 or n_in == 1:
    src = np.zeros((n_out,), np.float64)
  else:
    src = np.arange(n_out, dtype=np.float64) * (n_in - 1) / (n_out - 1)
  i0 = np.clip(np.floor(src).astype(np.int32), 0, n_in - 1)
  i1 = np.minimum(i0 + 1, n_in - 1)
  return i0, i1, (src - i0).astype(np.float32)


def _resize_axis(x: jax.Array, axis: int, n_out: int) -> jax.Array:
  n_in = x.shape[axis]
  if n_in == n_out:
    return x
  i0, i1, fr = _taps(n_in, n_out)
  shape = [1] * x.ndim
  shape[axis] = n_out
  fr = jnp.asarray(fr, x.dtype).reshape(shape)
  a = jnp.take(x, jnp.asarray(i0), axis=axis)
  b = jnp.take(x, jnp.asarray(i1), axis=axis)
  return a + (b - a) * fr


def resize_align_corners(x_BxHxWxC: jax.Array, out_h: int, out_w: int) -> jax.Array:
  """Bilinear NHWC resize to (out_h, out_w), align_corners=True."""
  return _resize_axis(_resize_axis(x_BxHxWxC, 1, out_h), 2, out_w)
