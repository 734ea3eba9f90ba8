"""Convolution and point-wise building blocks (SPEC 3 and 5), NHWC.

Convolutions have no bias (each is followed by BN). BN follows PyTorch defaults (momentum 0.1
-> flax momentum 0.9, eps 1e-5). Padding is explicit and symmetric, as PyTorch's padding=k//2
(for stride 2 that differs from XLA 'SAME', which pads only at the high end).
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from streammos_jax.model.conv_grad import conv_general_dilated


def batch_norm(train: bool, name: Optional[str] = None) -> nn.BatchNorm:
  return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, name=name)


def conv(features: int, kernel: Tuple[int, int] = (3, 3), stride: int = 1,
         name: Optional[str] = None) -> nn.Conv:
  pad = ((kernel[0] // 2, kernel[0] // 2), (kernel[1] // 2, kernel[1] // 2))
  return nn.Conv(features, kernel, strides=(stride, stride), padding=pad, use_bias=False,
                 name=name, conv_general_dilated=conv_general_dilated)


class ConvBNReLU(nn.Module):
  """conv(k) -> BN -> ReLU."""
  features: int
  kernel: Tuple[int, int] = (3, 3)

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    return nn.relu(batch_norm(train)(conv(self.features, self.kernel)(x)))


class DownSample(nn.Module):
  """ReLU(BN(conv3x3 stride s) + MaxPool3x3 stride s(BN(conv1x1)))."""
  features: int
  stride: int = 2

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    s = self.stride
    a = batch_norm(train)(conv(self.features, (3, 3), s)(x))
    b = batch_norm(train)(conv(self.features, (1, 1))(x))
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

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    c = x.shape[-1]
    y = nn.relu(batch_norm(train)(conv(c)(x)))
    y = batch_norm(train)(conv(c)(y))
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

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    c = x.shape[-1]
    k, kp = self.kernel
    h = ConvBNReLU(c, (k, kp), name="conv_h")(x, train)
    v = ConvBNReLU(c, (kp, k), name="conv_v")(x, train)
    out = x + batch_norm(train)(conv(c)(jnp.concatenate([h, v], axis=-1)))
    return nn.relu(out) if self.final_relu else out


class ConvStage(nn.Module):
  """DownSample -> [ACB] -> n BasicBlocks -> BasicBlock + CA: one view of one encoder layer."""
  features: int
  stride: int
  num_blocks: int
  acb_kernel: Optional[Tuple[int, int]] = None
  acb_final_relu: bool = False

  @nn.compact
  def __call__(self, x: jax.Array, train: bool) -> jax.Array:
    x = DownSample(self.features, self.stride)(x, train)
    if self.acb_kernel is not None:
      x = ACB(tuple(self.acb_kernel), self.acb_final_relu)(x, train)
    for _ in range(self.num_blocks):
      x = BasicBlock()(x, train)
    return BasicBlock(attention=True)(x, train)


class PointEncoder(nn.Module):
  """BN(7) -> 1x1 7->C (no bias) -> BN -> ReLU -> 1x1 C->C (no bias) -> BN -> ReLU.

  Shared by all frames; BN statistics use only valid (non-padded) points (`mask`).
  """
  features: int

  @nn.compact
  def __call__(self, x_NxPx7: jax.Array, valid_NxP: jax.Array, train: bool) -> jax.Array:
    m = valid_NxP[..., None]
    x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)(x_NxPx7, mask=m)
    x = nn.Dense(self.features, use_bias=False)(x)
    x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)(x, mask=m))
    x = nn.Dense(self.features, use_bias=False)(x)
    x = nn.relu(nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)(x, mask=m))
    return x


class PointHead(nn.Module):
  """dropout -> 1x1 ->h0 -> BN -> ReLU -> 1x1 ->h1 -> BN -> ReLU -> dropout -> 1x1 ->3 (bias).

  BN statistics over valid points only. Dropout uses the 'dropout' rng stream when training.
  """
  hidden: Sequence[int]
  num_classes: int = 3
  dropout: float = 0.2

  @nn.compact
  def __call__(self, x_BxPxC: jax.Array, valid_BxP: jax.Array, train: bool) -> jax.Array:
    m = valid_BxP[..., None]
    x = nn.Dropout(self.dropout, deterministic=not train)(x_BxPxC)
    for h in self.hidden:
      x = nn.Dense(h, use_bias=False)(x)
      x = nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5)(x, mask=m)
      x = nn.relu(x)
    self.sow("intermediates", "fused_BxPxC", x)   # the authors' point_post output
    x = nn.Dropout(self.dropout, deterministic=not train)(x)
    return nn.Dense(self.num_classes)(x)
