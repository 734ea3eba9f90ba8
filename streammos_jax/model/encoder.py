"""Multi-view encoder layer (SPEC 3): a BEV stage and a range-view stage joined by projections.

Views (`model.views`):
- 'series' (paper): BEV stage -> B2P at the current points -> P2R -> RV stage -> R2P -> P2B,
  concatenated with the BEV feature (2 x width channels).
- 'parallel' (ours, the paper gives no detail): the RV stage reads P2R(B2P(layer input)) instead
  of the BEV stage's output; outputs concatenated as in series.
- 'bev': BEV stage only (width channels); the "RV point feature" handed to the point head is then
  B2P of the BEV output.
- 'rv': RV stage only, fed as in 'parallel'; its P2B at the layer's BEV resolution is the output
  (width channels).
Only the current frame's points carry features between views. Point features of invalid points
are carried but never scattered (masked in every P2B / P2R).
"""
from __future__ import annotations

from typing import Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from streammos_jax.model.blocks import ConvStage
from streammos_jax.model.projections import gather_from_grid, scatter_to_grid


class MVELayer(nn.Module):
  """One multi-view encoder layer; BEV stride 2, RV stride 1."""
  width: int
  bev_blocks: int
  rv_blocks: int
  acb_kernel: Optional[Tuple[int, int]]
  views: str
  rv_hw: Tuple[int, int]
  align_corners: bool = False   # B2P / R2P convention (projections.py)
  rounding: str = "floor"       # P2B / P2R cell index (projections.py)
  acb_final_relu: bool = False  # ACB output ReLU(out + x) (authors) or out + x (ours)
  bn_unbiased: bool = True      # BN running variance: PyTorch's unbiased (authors) or flax's
  scatter_ties: str = "split"   # P2B / P2R gradient at tied maxima (projections.py)

  @nn.compact
  def __call__(self, bev_in_BxHxWxC: jax.Array, bev_in_coords_BxPx2: jax.Array,
               bev_out_coords_BxPx2: jax.Array, rv_coords_BxPx2: jax.Array,
               valid_BxP: jax.Array, train: bool) -> Tuple[jax.Array, jax.Array]:
    """-> (BEV output [B, H/2, W/2, C'], RV point feature [B, P, width])."""
    b, h, w, _ = bev_in_BxHxWxC.shape
    ho, wo = (h + 1) // 2, (w + 1) // 2
    rh, rw = self.rv_hw
    gather = lambda g, c: gather_from_grid(g, c, self.align_corners)
    scatter = lambda f, c, h_, w_: scatter_to_grid(f, c, valid_BxP, h_, w_, self.rounding,
                                                   self.scatter_ties)
    bev = None
    if self.views != "rv":
      bev = ConvStage(self.width, 2, self.bev_blocks, self.acb_kernel, self.acb_final_relu,
                      self.bn_unbiased, name="bev")(bev_in_BxHxWxC, train)
      if self.views == "bev":
        return bev, gather(bev, bev_out_coords_BxPx2)
    if self.views == "series":
      pts = gather(bev, bev_out_coords_BxPx2)
    else:
      pts = gather(bev_in_BxHxWxC, bev_in_coords_BxPx2)
    self.sow("intermediates", "bev_points_BxPxC", pts)
    rv = scatter(pts, rv_coords_BxPx2, rh, rw)
    rv = ConvStage(self.width, 1, self.rv_blocks, None, bn_unbiased=self.bn_unbiased,
                   name="rv")(rv, train)
    rv_pts = gather(rv, rv_coords_BxPx2)
    self.sow("intermediates", "rv_points_BxPxC", rv_pts)
    back = scatter(rv_pts, bev_out_coords_BxPx2, ho, wo)
    out = back if bev is None else jnp.concatenate([bev, back], axis=-1)
    return out, rv_pts
