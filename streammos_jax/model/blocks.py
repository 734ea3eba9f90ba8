"""Convolution and point-wise building blocks (SPEC 3 and 5), NHWC.

Convolutions have no bias (each is followed by BN). BN follows PyTorch defaults (momentum 0.1
-> flax momentum 0.9, eps 1e-5); `bn_unbiased` (every block's field, `model.bn_running_var`)
stores the unbiased batch variance in the running average, as PyTorch does (batch_norm.py). Padding is explicit and symmetric, as PyTorch's padding=k//2
(for stride 2 that differs from XLA 'SAME', which pads only at the high end).
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from streammos_jax.model.batch_norm import BatchNorm
from streammos_jax.model.conv_grad import conv_general_dilated


def batch_norm(train: bool, name: Optional[str] = None, unbiased: bool = True) -> BatchNorm:
  """BN with PyTorch's defaults; `unbiased`: PyTorch's running variance (batch_norm.py)."""
  return BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name,
                   unbiased_running_var=unbiased, use_fast_variance=False)


def dropout(x: jax.Array, rate: float, train: bool, keep: Optional[jax.Array] = None) -> jax.Array:
  """Dropout of `rate` in training; `keep` (bool, x's shape) replaces the random draw by a given
  keep-mask (x * keep / (1 - rate), PyTorch's arithmetic), e.g. the authors' recorded masks."""
  if not train or rate == 0.0:
    return x
  if keep is None:
    return nn.Dropout(rate, deterministic=False)(x)
  return x * (keep.astype(x.dtype) * jnp.asarray(1.0 / (1.0 - rate), x.dtype))


def conv(features: int, kernel: Tuple[int, int] = (3, 3), stride: int = 1,
         name: Optional[str] = None) -> nn.Conv:
  pad = ((kernel[0] // 2, kernel[0] // 2), (kernel[1] // 2, kernel[1] // 2))
  return nn.Conv(features, kernel, strides=(stride, stride), padding=pad, use_bias=False,
                 name=name, conv_general_dilated=conv_general_dilated)


class ConvBNReLU(nn.Module):
  """conv(k) -> BN -> ReLU."""
  features: int
  kernel: Tuple[int, int] = (3, 3)
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    return nn.relu(batch_norm(train, unbiased=self.bn_unbiased)(conv(self.features, self.kernel)(x)))


class DownSample(nn.Module):
  """ReLU(BN(conv3x3 stride s) + MaxPool3x3 stride s(BN(conv1x1)))."""
  features: int
  stride: int = 2
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    s = self.stride
    a = batch_norm(train, unbiased=self.bn_unbiased)(conv(self.features, (3, 3), s)(x))
    b = batch_norm(train, unbiased=self.bn_unbiased)(conv(self.features, (1, 1))(x))
    b = nn.max_pool(b, (3, 3), strides=(s, s), padding=((1, 1), (1, 1)))
    return nn.relu(a + b)


class ChannelAttention(nn.Module):
  """Global average pool -> 1x1 C->C/4 -> ReLU -> 1x1 C/4->C -> sigmoid, multiplied in.

  The two 1x1 layers carry biases (they have no BN after them).
  """

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    c = x.shape[-1]
    g = jnp.mean(x, axis=(1, 2), keepdims=True)
    g = nn.relu(nn.Dense(max(c // 4, 1))(g))
    return x * nn.sigmoid(nn.Dense(c)(g))


class BasicBlock(nn.Module):
  """ReLU(x + CA?(BN(conv3x3(ReLU(BN(conv3x3(x))))))).

  With channel attention, the attention multiplies the residual branch before the addition
  (SE-style placement; SPEC only says "multiplied in").
  """
  attention: bool = False
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    c = x.shape[-1]
    y = nn.relu(batch_norm(train, unbiased=self.bn_unbiased)(conv(c)(x)))
    y = batch_norm(train, unbiased=self.bn_unbiased)(conv(c)(y))
    if self.attention:
      y = ChannelAttention()(y)
    return nn.relu(x + y)


class ACB(nn.Module):
  """Asymmetric convolution block (paper eq. 2).

  f' = f + BN(conv3x3(concat(conv_h(f), conv_v(f)))), conv_h / conv_v = conv + BN + ReLU with
  kernels k x k' and k' x k. With `final_relu` (the authors' code, `model.acb_final_relu`)
  f' = ReLU(f + ...); without it the block is the paper's equation (ours).
  """
  kernel: Tuple[int, int] = (7, 3)
  final_relu: bool = False
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    c = x.shape[-1]
    k, kp = self.kernel
    ub = self.bn_unbiased
    h = ConvBNReLU(c, (k, kp), ub, name="conv_h")(x, train)
    v = ConvBNReLU(c, (kp, k), ub, name="conv_v")(x, train)
    out = x + batch_norm(train, unbiased=ub)(conv(c)(jnp.concatenate([h, v], axis=-1)))
    return nn.relu(out) if self.final_relu else out


class ConvStage(nn.Module):
  """DownSample -> [ACB] -> n BasicBlocks -> BasicBlock + CA: one view of one encoder layer."""
  features: int
  stride: int
  num_blocks: int
  acb_kernel: Optional[Tuple[int, int]] = None
  acb_final_relu: bool = False
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    ub = self.bn_unbiased
    x = DownSample(self.features, self.stride, ub)(x, train)
    if self.acb_kernel is not None:
      x = ACB(tuple(self.acb_kernel), self.acb_final_relu, ub)(x, train)
    for _ in range(self.num_blocks):
      x = BasicBlock(bn_unbiased=ub)(x, train)
    return BasicBlock(attention=True, bn_unbiased=ub)(x, train)


class PointEncoder(nn.Module):
  """BN(7) -> 1x1 7->C (no bias) -> BN -> ReLU -> 1x1 C->C (no bias) -> BN -> ReLU.

  Shared by all frames; BN statistics use only valid (non-padded) points (`mask`).
  """
  features: int
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x_NxPx7: jax.Array, valid_NxP: jax.Array, train: bool) -> jax.Array:
    m = valid_NxP[..., None]
    bn = lambda: batch_norm(train, unbiased=self.bn_unbiased)
    x = bn()(x_NxPx7, mask=m)
    x = nn.Dense(self.features, use_bias=False)(x)
    x = nn.relu(bn()(x, mask=m))
    x = nn.Dense(self.features, use_bias=False)(x)
    x = nn.relu(bn()(x, mask=m))
    return x


class PointHead(nn.Module):
  """dropout -> 1x1 ->h0 -> BN -> ReLU -> 1x1 ->h1 -> BN -> ReLU -> dropout -> 1x1 ->3 (bias).

  BN statistics over valid points only. Dropout uses the 'dropout' rng stream when training, or
  the given keep-masks `keep` = (input's [B, P, C_in], the last hidden's [B, P, h1]).
  """
  hidden: Sequence[int]
  num_classes: int = 3
  dropout: float = 0.2
  bn_unbiased: bool = True

  @nn.compact
  def __call__(self, x_BxPxC: jax.Array, valid_BxP: jax.Array, train: bool,
               keep: Optional[Tuple[jax.Array, jax.Array]] = None) -> jax.Array:
    m = valid_BxP[..., None]
    keep_in, keep_mid = (None, None) if keep is None else keep
    x = dropout(x_BxPxC, self.dropout, train, keep_in)
    for h in self.hidden:
      x = nn.Dense(h, use_bias=False)(x)
      x = batch_norm(train, unbiased=self.bn_unbiased)(x, mask=m)
      x = nn.relu(x)
    self.sow("intermediates", "fused_BxPxC", x)   # the authors' point_post output
    x = dropout(x, self.dropout, train, keep_mid)
    return nn.Dense(self.num_classes)(x)
