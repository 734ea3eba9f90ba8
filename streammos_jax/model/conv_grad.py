"""NHWC convolutions with fast gradients on CPU; XLA's own everywhere else.

XLA:CPU computes a convolution's weight gradient at 10-107 % (median 32 %) of the forward's
GFLOP/s on this project's shapes, so it dominates a CPU training step (docs/SPEED.md section 5).
`conv_general_dilated` is a drop-in for `lax.conv_general_dilated` (flax's
`nn.Conv(conv_general_dilated=...)`): on the CPU backend an undilated, ungrouped NHWC / HWIO
float32 convolution with equal strides gets a custom VJP:
- forward: `lax.conv_general_dilated`, unchanged, bit for bit;
- dW: the hand-written kernel `cpu_kernels.conv_weight_grad` (cpu_kernels.cc), at 67-300 % of
  the forward's GFLOP/s; where the kernels cannot be built, a 1x1 convolution's dW is the dot
  x^T g and the others' is XLA's;
- dX: the dot g W^T for 1x1 stride-1 convolutions; for strided ones s^2 small stride-1
  convolutions, one per input parity (`input_grad_subpixel`, 1.2-5x faster than XLA's
  convolution over the zero-dilated gradient); otherwise XLA's (the transposed convolution).
The gradients equal XLA's up to float32 summation order (tests/test_conv_grad.py checks both
against float64). Every other case, and every other backend, is XLA's own.
"""
from __future__ import annotations

import functools
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
from jax import lax

from streammos_jax.model import cpu_kernels

_NHWC = ("NHWC", "HWIO", "NHWC")
Pads = Tuple[Tuple[int, int], Tuple[int, int]]


def _conv(x, k, stride: int, pads: Pads):
  return lax.conv_general_dilated(x, k, (stride, stride), pads, dimension_numbers=_NHWC)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv2d(x_NxHxWxC: jax.Array, kernel_KhxKwxCxD: jax.Array, stride: int, pads: Pads) -> jax.Array:
  """The NHWC convolution as XLA computes it, with the CPU gradients of the module docstring."""
  return _conv(x_NxHxWxC, kernel_KhxKwxCxD, stride, pads)


def _fwd(x, k, stride, pads):
  return _conv(x, k, stride, pads), (x, k)


def _is_pointwise(k, stride: int, pads: Pads) -> bool:
  return tuple(k.shape[:2]) == (1, 1) and stride == 1 and pads == ((0, 0), (0, 0))


_fast = {"on": True}


def use_fast_gradients(on: bool) -> None:
  """On (default): the module docstring's gradients. Off: as before them (1x1: both as dots;
  others: XLA's), for before / after benchmarks and tests. Applies to later traces."""
  _fast["on"] = bool(on)


def _bwd(stride, pads, res, g_NxHoxWoxD):
  x, k = res
  c, d = k.shape[2], k.shape[3]
  pointwise = _is_pointwise(k, stride, pads)
  fast = _fast["on"]
  if pointwise:
    dx = lax.dot_general(g_NxHoxWoxD, k[0, 0], (((3,), (1,)), ((), ())))
  elif stride > 1 and fast:
    dx = input_grad_subpixel(g_NxHoxWoxD, k, stride, pads, x.shape[1:3])
  else:
    dx = jax.vjp(lambda x_: _conv(x_, k, stride, pads), x)[1](g_NxHoxWoxD)[0]
  if fast and cpu_kernels.available():
    dk = cpu_kernels.conv_weight_grad(x, g_NxHoxWoxD, tuple(k.shape[:2]), stride,
                                      (pads[0][0], pads[1][0]))
  elif pointwise:
    dk = lax.dot_general(x.reshape(-1, c), g_NxHoxWoxD.reshape(-1, d),
                         (((0,), (0,)), ((), ()))).reshape(k.shape)
  else:
    dk = jax.vjp(lambda k_: _conv(x, k_, stride, pads), k)[1](g_NxHoxWoxD)[0]
  return dx.astype(x.dtype), dk.astype(k.dtype)


conv2d.defvjp(_fwd, _bwd)


def _parity_taps(parity: int, stride: int, pad_lo: int, size: int) -> list[tuple[int, int]]:
  """(tap a, shift d) of one axis: input s m + parity receives g[m + d] W[a], d = (parity + lo - a) / s."""
  return [(a, (parity + pad_lo - a) // stride) for a in range(size) if (parity + pad_lo - a) % stride == 0]


def input_grad_subpixel(g_NxHoxWoxD: jax.Array, kernel_KhxKwxCxD: jax.Array, stride: int, pads: Pads,
                        in_hw: Tuple[int, int]) -> jax.Array:
  """dX of a strided convolution as s^2 stride-1 convolutions of g, one per input parity.

  XLA:CPU computes it as one convolution over the zero-dilated g (s^2 times the work, at 8-27
  GFLOP/s here); input pixels (s m + py, s m + px) only ever meet the kernel taps a with
  (py + pad - a) % s == 0, so each parity class is a small dense convolution of g with those
  taps (transposed), put in place by interior padding. Same sums, other order.
  """
  n, ho, wo, d = g_NxHoxWoxD.shape
  kh, kw, c, _ = kernel_KhxKwxCxD.shape
  h, w = in_hw
  out = jnp.zeros((n, h, w, c), g_NxHoxWoxD.dtype)
  for py in range(stride):
    rows, my = _parity_taps(py, stride, pads[0][0], kh), -(-(h - py) // stride)
    for px in range(stride):
      cols, mx = _parity_taps(px, stride, pads[1][0], kw), -(-(w - px) // stride)
      if not rows or not cols or my <= 0 or mx <= 0:
        continue                                   # no tap reaches this parity: its gradient is 0
      d0y, d0x = rows[-1][1], cols[-1][1]          # smallest shifts (taps in ascending a)
      ky, kx = rows[0][1] - d0y + 1, cols[0][1] - d0x + 1
      sub = jnp.zeros((ky, kx, d, c), kernel_KhxKwxCxD.dtype)
      for a, dy in rows:
        for b, dx in cols:
          sub = sub.at[dy - d0y, dx - d0x].set(kernel_KhxKwxCxD[a, b].T)
      part = lax.conv_general_dilated(
          g_NxHoxWoxD, sub, (1, 1), ((-d0y, my - ho + d0y + ky - 1), (-d0x, mx - wo + d0x + kx - 1)),
          dimension_numbers=_NHWC)
      out = out + lax.pad(part, jnp.zeros((), part.dtype),
                          ((0, 0, 0), (py, h - py - (my - 1) * stride - 1, stride - 1),
                           (px, w - px - (mx - 1) * stride - 1, stride - 1), (0, 0, 0)))
  return out


def conv1x1(x_NxHxWxC: jax.Array, kernel_1x1xCxD: jax.Array) -> jax.Array:
  """The 1x1 stride-1 NHWC convolution (`conv2d` without padding)."""
  return conv2d(x_NxHxWxC, kernel_1x1xCxD, 1, ((0, 0), (0, 0)))


def plain_nhwc(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
               feature_group_count) -> Optional[Tuple[int, Pads]]:
  """(stride, pads) when the convolution is one `conv2d` takes, else None."""
  if lhs.ndim != 4 or rhs.ndim != 4 or feature_group_count != 1:
    return None
  if lhs.dtype != jnp.float32 or rhs.dtype != jnp.float32:
    return None
  strides = tuple(window_strides)
  if len(strides) != 2 or strides[0] != strides[1] or strides[0] < 1:
    return None
  if any(dil is not None and tuple(dil) != (1, 1) for dil in (lhs_dilation, rhs_dilation)):
    return None
  want = lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
  got = lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) if dimension_numbers else None
  if got != want:
    return None
  if isinstance(padding, str):
    padding = lax.padtype_to_pads(lhs.shape[1:3], rhs.shape[:2], strides, padding)
  pads = tuple((int(lo), int(hi)) for lo, hi in padding)
  if len(pads) != 2 or any(p < 0 for pair in pads for p in pair):
    return None
  return int(strides[0]), pads


def conv_general_dilated(lhs, rhs, window_strides: Sequence[int], padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         precision=None, **kwargs):
  """`lax.conv_general_dilated`, with `conv2d` (CPU gradients) for plain NHWC convolutions on CPU."""
  if jax.default_backend() == "cpu" and precision is None and not kwargs:
    plain = plain_nhwc(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                       dimension_numbers, feature_group_count)
    if plain is not None:
      return conv2d(lhs, rhs, *plain)
  return lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                  rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                  feature_group_count=feature_group_count, precision=precision, **kwargs)
