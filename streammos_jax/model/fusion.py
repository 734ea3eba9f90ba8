"""Short-term temporal fusion of the memory H_{t-1} with the current feature F_t (SPEC 4).

All modes map (F_t [B,h,w,C], memory [B,h*w,C], row-major tokens) -> H_t [B,h,w,C]; H_t is
both the new memory and the decoder input.
- 'deform' (paper): `fusion_layers` post-LN deformable-attention layers, queries = memory tokens,
  reference = each token's pixel centre, values = F_t (both layers sample the same F_t).
- 'cross_attn': the same layers with global multi-head dot-product attention over the F_t
  tokens instead (no positional encoding, as the deformable version).
- 'add' (ours, the paper gives no formula): H_t = F_t + Dense(H_{t-1}) (1x1 conv with bias).
- 'concat' (ours): H_t = Dense(concat(F_t, H_{t-1})) (1x1 conv 2C -> C with bias).
- 'none': H_t = F_t; the input memory is not used (its gradient is exactly zero).
No dropout inside the fusion layers (SPEC gives none; Deformable DETR uses 0.1).
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from streammos_jax.model.deform_attn import DeformLayer, FFN, pixel_centres


class CrossAttnLayer(nn.Module):
  """Post-LN layer with global cross-attention from memory queries to F_t tokens."""
  heads: int
  ffn: int

  @nn.compact
  def __call__(self, q_BxQxC, kv_BxNxC):
    a = nn.MultiHeadDotProductAttention(num_heads=self.heads)(q_BxQxC, kv_BxNxC)
    q = nn.LayerNorm(epsilon=1e-5)(q_BxQxC + a)
    return nn.LayerNorm(epsilon=1e-5)(q + FFN(self.ffn)(q))


class TemporalFusion(nn.Module):
  mode: str = "deform"
  layers: int = 2
  heads: int = 4
  points: int = 4
  ffn: int = 512

  @nn.compact
  def __call__(self, feat_BxHxWxC: jax.Array, mem_BxHWxC: jax.Array) -> jax.Array:
    b, h, w, c = feat_BxHxWxC.shape
    if self.mode == "none":
      return feat_BxHxWxC
    if self.mode == "add":
      return feat_BxHxWxC + nn.Dense(c, name="mem_proj")(mem_BxHWxC).reshape(b, h, w, c)
    if self.mode == "concat":
      x = jnp.concatenate([feat_BxHxWxC, mem_BxHWxC.reshape(b, h, w, c)], axis=-1)
      return nn.Dense(c, name="fuse_proj")(x)
    q = mem_BxHWxC
    if self.mode == "deform":
      ref = jnp.broadcast_to(pixel_centres(h, w)[None], (b, h * w, 2))
      for i in range(self.layers):
        q = DeformLayer(self.heads, self.points, self.ffn, name=f"layer{i}")(
            q, ref, feat_BxHxWxC)
    elif self.mode == "cross_attn":
      kv = feat_BxHxWxC.reshape(b, h * w, c)
      for i in range(self.layers):
        q = CrossAttnLayer(self.heads, self.ffn, name=f"layer{i}")(q, kv)
    return q.reshape(b, h, w, c)
