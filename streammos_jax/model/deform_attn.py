"""Single-level deformable attention written by hand (SPEC 4, Deformable DETR).

Coordinates are in pixel units of the value map, (row, col) order, with the convention of
`projections.py`: pixel (i, j) has its centre at (i + 0.5, j + 0.5); a query's reference point
is its own pixel centre; sampling is bilinear with zeros outside. This equals Deformable DETR's
normalised `ref + offset / (W, H)` followed by `grid_sample(align_corners=False,
padding_mode='zeros')`, with offsets here expressed directly in pixels.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.model.projections import bilinear_corners


def deform_sample(value_BxHxWxLxD: jax.Array, loc_BxQxLxKx2: jax.Array,
                  attn_BxQxLxK: jax.Array) -> jax.Array:
  """sum_k attn[b,q,l,k] * bilinear(value[b,:,:,l,:], loc[b,q,l,k]) -> [B, Q, L, D]."""
  b, h, w, nl, d = value_BxHxWxLxD.shape
  _, q, _, nk, _ = loc_BxQxLxKx2.shape
  idx, wts = bilinear_corners(loc_BxQxLxKx2, h, w)             # [B,Q,L,K,4]
  wts = wts * attn_BxQxLxK[..., None]
  idx_BxLxN = jnp.transpose(idx, (0, 2, 1, 3, 4)).reshape(b, nl, q * nk * 4)
  wts_BxLxQxN = jnp.transpose(wts, (0, 2, 1, 3, 4)).reshape(b, nl, q, nk * 4)
  val_BxLxHWxD = jnp.transpose(value_BxHxWxLxD.reshape(b, h * w, nl, d), (0, 2, 1, 3))
  taps = jnp.take_along_axis(val_BxLxHWxD, idx_BxLxN[..., None], axis=2, mode="clip")
  taps = taps.reshape(b, nl, q, nk * 4, d)
  out = jnp.einsum("blqnd,blqn->blqd", taps, wts_BxLxQxN.astype(taps.dtype))
  return jnp.transpose(out, (0, 2, 1, 3))


def radial_offset_bias(heads: int, points: int) -> np.ndarray:
  """Deformable DETR's offset bias: head l points along angle 2 pi l / L, point k at (k+1) x.

  Returned flat in the layout [L, K, 2] with (row, col) = (sin, cos) / max(|sin|, |cos|).
  """
  th = np.arange(heads, dtype=np.float64) * (2.0 * math.pi / heads)
  g = np.stack([np.sin(th), np.cos(th)], -1)
  g = g / np.abs(g).max(-1, keepdims=True)
  g = np.tile(g[:, None, :], (1, points, 1)) * np.arange(1, points + 1)[None, :, None]
  return g.reshape(-1).astype(np.float32)


class DeformAttn(nn.Module):
  """Queries [B,Q,C] with reference points [B,Q,2] attend to a value map [B,H,W,C]."""
  heads: int = 4
  points: int = 4

  @nn.compact
  def __call__(self, query_BxQxC: jax.Array, ref_BxQx2: jax.Array,
               value_BxHxWxC: jax.Array) -> jax.Array:
    b, q, c = query_BxQxC.shape
    nl, nk = self.heads, self.points
    _, h, w, _ = value_BxHxWxC.shape
    xavier = nn.initializers.xavier_uniform()
    bias = radial_offset_bias(nl, nk)
    value = nn.Dense(c, kernel_init=xavier, name="value_proj")(value_BxHxWxC)
    value = value.reshape(b, h, w, nl, c // nl)
    off = nn.Dense(nl * nk * 2, kernel_init=nn.initializers.zeros,
                   bias_init=lambda *_: jnp.asarray(bias), name="sampling_offsets")(query_BxQxC)
    logits = nn.Dense(nl * nk, kernel_init=nn.initializers.zeros,
                      name="attention_weights")(query_BxQxC)
    attn = jax.nn.softmax(logits.reshape(b, q, nl, nk), axis=-1)
    loc = ref_BxQx2[:, :, None, None, :] + off.reshape(b, q, nl, nk, 2)
    out = deform_sample(value, loc, attn).reshape(b, q, c)
    # Inspection only (parity tests, memory research): recorded when 'intermediates' is mutable.
    self.sow("intermediates", "value_BxHWxLxD", value.reshape(b, h * w, nl, c // nl))
    self.sow("intermediates", "sampling_locations_BxQxLxKx2", loc)
    self.sow("intermediates", "attention_weights_BxQxLxK", attn)
    self.sow("intermediates", "core_out_BxQxC", out)
    return nn.Dense(c, kernel_init=xavier, name="output_proj")(out)


def pixel_centres(h: int, w: int) -> jax.Array:
  """[H*W, 2] (row, col) pixel centres in row-major token order."""
  r, c = jnp.meshgrid(jnp.arange(h) + 0.5, jnp.arange(w) + 0.5, indexing="ij")
  return jnp.stack([r.reshape(-1), c.reshape(-1)], -1).astype(jnp.float32)


class FFN(nn.Module):
  hidden: int

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    return nn.Dense(x.shape[-1])(nn.relu(nn.Dense(self.hidden)(x)))


class DeformLayer(nn.Module):
  """Post-LN layer: q <- LN(q + DeformAttn(q, ref, F_t)); q <- LN(q + FFN(q))."""
  heads: int
  points: int
  ffn: int

  @nn.compact
  def __call__(self, q_BxQxC, ref_BxQx2, value_BxHxWxC):
    q = nn.LayerNorm(epsilon=1e-5)(
        q_BxQxC + DeformAttn(self.heads, self.points)(q_BxQxC, ref_BxQx2, value_BxHxWxC))
    return nn.LayerNorm(epsilon=1e-5)(q + FFN(self.ffn)(q))
