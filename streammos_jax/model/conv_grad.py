"""1x1 convolutions whose gradients are dots on CPU (issue 13).

XLA:CPU computes the weight gradient of a 1x1 convolution as a convolution over the whole map,
at 6-12 GFLOP/s against 113 for the forward (512 x 512 x 192 -> 32, docs/SPEED.md); as one dot
x^T g over the pixels it is 2.7-4x faster. `conv_general_dilated` is a drop-in for
`lax.conv_general_dilated` (flax's `nn.Conv(conv_general_dilated=...)`): a 1x1, stride-1,
unpadded NHWC convolution on the CPU backend gets a custom VJP (forward unchanged, bit for bit;
dW = x^T g and dX = g W^T as dots); every other case, and every other backend, is XLA's own.
"""
from __future__ import annotations

import jax
from jax import lax

_NHWC = ("NHWC", "HWIO", "NHWC")


@jax.custom_vjp
def conv1x1(x_NxHxWxC: jax.Array, kernel_1x1xCxD: jax.Array) -> jax.Array:
  """The 1x1 NHWC convolution, as XLA computes it."""
  return lax.conv_general_dilated(x_NxHxWxC, kernel_1x1xCxD, (1, 1), ((0, 0), (0, 0)),
                                  dimension_numbers=_NHWC)


def _fwd(x, k):
  return conv1x1(x, k), (x, k)


def _bwd(res, g_NxHxWxD):
  x, k = res
  c, d = k.shape[2], k.shape[3]
  dk = lax.dot_general(x.reshape(-1, c), g_NxHxWxD.reshape(-1, d), (((0,), (0,)), ((), ())))
  dx = lax.dot_general(g_NxHxWxD, k[0, 0], (((3,), (1,)), ((), ())))
  return dx.astype(x.dtype), dk.reshape(k.shape).astype(k.dtype)


conv1x1.defvjp(_fwd, _bwd)


def _is_1x1(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
            feature_group_count) -> bool:
  if lhs.ndim != 4 or tuple(rhs.shape[:2]) != (1, 1) or feature_group_count != 1:
    return False
  if tuple(window_strides) != (1, 1) or isinstance(padding, str) or any(tuple(p) != (0, 0) for p in padding):
    return False
  if any(d is not None and tuple(d) != (1, 1) for d in (lhs_dilation, rhs_dilation)):
    return False
  want = lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
  got = lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers) if dimension_numbers else None
  return got == want


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
  """`lax.conv_general_dilated`, with `conv1x1` for 1x1 NHWC convolutions on CPU."""
  if (jax.default_backend() == "cpu" and precision is None and not kwargs
      and _is_1x1(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
                  feature_group_count)):
    return conv1x1(lhs, rhs)
  return lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                  rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                  feature_group_count=feature_group_count, precision=precision, **kwargs)
