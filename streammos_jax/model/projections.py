"""Point <-> grid projections (SPEC 3), written once and used by every view.

Continuous grid coordinates. A grid of H x W cells is addressed by continuous (row, col)
coordinates in cell units: cell (i, j) covers [i, i+1) x [j, j+1). Two switches (config
`model.cell_rounding`, `model.grid_align_corners`; docs/DEVIATIONS.md) choose between the
authors' conventions and ours:
- the discrete cell of a point (P2B / P2R scatters): 'trunc' (authors: int(coord), truncation
  toward zero, so coordinates in (-1, 0) land in cell 0) or 'floor' (ours: they are dropped);
- bilinear interpolation (B2P / R2P): align_corners=True (authors: `grid_sample(align_corners=
  True)` at coord, so pixel i's value sits at coordinate i) or False (ours: at the cell centre
  i + 0.5, `grid_sample(align_corners=False)`).
A third (`model.scatter_ties`) sets the scatters' gradient where several points of a cell hold
its maximum: 'all' (authors: their VoxelMaxPool kernel gives each of them the whole cell
gradient) or 'split' (JAX's `segment_max` / `.at[].max`: shared evenly among them).
One copy of the features. The gradient of a max finds the points that hold a cell's maximum by
comparing each point's feature with the cell's value for equality. Under `jit`, XLA:CPU may
recompute the cheap elementwise producer of the features (the point encoder's BN and ReLU) in
the scatter's fusion and again in the comparison's, and the two copies can round differently in
the last bit; the comparison then fails and the point gets no gradient. A first 'all' rule that
compared in the backward pass lost about 80 % of the point encoder's gradient through the
scatter that way in the paper-size training step (`lax.optimization_barrier` does not help: XLA:CPU
removes barriers before fusion). The 'all' rule now takes the comparison from the scatter itself
(`_max_and_hits`); tests/test_projections.py has the case. JAX's own rule ('split') compares in
its forward pass and was measured right in the same step.
Neighbours outside the grid contribute zero (`padding_mode='zeros'`). Deformable attention
always samples with centres at i + 0.5 (Deformable DETR's convention, the same in both).

Coordinates scale with resolution: the coordinate on a grid downsampled by s is coord / s,
because both the cell edges and the centres scale (cell i at /s covers cells [s*i, s*(i+1)) of
the full grid).
"""
from __future__ import annotations

import functools
import math
from typing import Tuple

import jax
import jax.numpy as jnp


def bev_coords(xyz_Px3: jax.Array, grid, size: int) -> jax.Array:
  """Continuous BEV (row, col) of points on a size x size grid over the crop.

  Rows follow x and columns follow y [code]; `grid` holds `crop_min`, `crop_max` (x, y, z).
  Returns [..., 2] float32 in cell units (see module docstring).
  """
  lo = jnp.asarray(grid.crop_min[:2], jnp.float32)
  hi = jnp.asarray(grid.crop_max[:2], jnp.float32)
  return (xyz_Px3[..., :2] - lo) / (hi - lo) * size


def rv_coords(xyz_Px3: jax.Array, sensor, h: int, w: int) -> jax.Array:
  """Continuous range-view (row, col) on an h x w range image (SPEC 3).

  row = (fov_up - asin(z / r)) / (fov / h), col = (pi - atan2(x, y)) / (2 pi / w), with
  atan2(x, y) exactly as the released code writes it; fov = fov_up - fov_down from `sensor`
  (degrees), so a narrow-FOV sensor (Livox) is only a config change. Points above/below the FOV
  get rows outside [0, h) and are dropped by the scatters.
  """
  x, y, z = xyz_Px3[..., 0], xyz_Px3[..., 1], xyz_Px3[..., 2]
  r = jnp.maximum(jnp.sqrt(x * x + y * y + z * z), 1e-6)
  fov_up = math.radians(sensor.fov_up_deg)
  fov = fov_up - math.radians(sensor.fov_down_deg)
  row = (fov_up - jnp.arcsin(jnp.clip(z / r, -1.0, 1.0))) / (fov / h)
  col = (jnp.pi - jnp.arctan2(x, y)) / (2.0 * jnp.pi / w)
  return jnp.stack([row, col], axis=-1)


def _max_and_hits(feats_PxC: jax.Array, seg_P: jax.Array, num_segments: int
                  ) -> tuple[jax.Array, jax.Array]:
  """Segment maxima [S, C] and the mask [P, C] of the points that hold them, from one scatter.

  The scatter also writes every point's own value to a row of its own (module docstring, "One
  copy of the features"), so the mask compares the values the scatter itself saw.
  """
  p = feats_PxC.shape[0]
  both = jax.ops.segment_max(
      jnp.concatenate([feats_PxC, feats_PxC], axis=0),
      jnp.concatenate([seg_P, num_segments + jnp.arange(p, dtype=seg_P.dtype)]),
      num_segments=num_segments + p)
  out_SxC, own_PxC = both[:num_segments], both[num_segments:]
  return out_SxC, own_PxC == jnp.take(out_SxC, seg_P, axis=0, mode="clip")


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _segment_max_all_ties(feats_PxC: jax.Array, seg_P: jax.Array, num_segments: int) -> jax.Array:
  """`segment_max` whose gradient goes whole to every point equal to its segment's maximum."""
  return jax.ops.segment_max(feats_PxC, seg_P, num_segments=num_segments)


def _all_ties_fwd(feats_PxC, seg_P, num_segments):
  out, hit_PxC = _max_and_hits(feats_PxC, seg_P, num_segments)
  return out, (hit_PxC, seg_P)


def _all_ties_bwd(num_segments, res, g_SxC):
  hit_PxC, seg_P = res
  g_PxC = jnp.take(g_SxC, seg_P, axis=0, mode="clip")
  return jnp.where(hit_PxC, g_PxC, jnp.zeros((), g_PxC.dtype)), None


_segment_max_all_ties.defvjp(_all_ties_fwd, _all_ties_bwd)


def segment_max(feats_PxC: jax.Array, seg_P: jax.Array, num_segments: int,
                ties: str = "split") -> jax.Array:
  """jax.ops.segment_max with the tie gradient `ties` (module docstring); empty segments -inf."""
  scatter = {"split": jax.ops.segment_max, "all": _segment_max_all_ties}[ties]
  return scatter(feats_PxC, seg_P, num_segments=num_segments)


def cell_index(coords_Px2: jax.Array, valid_P: jax.Array, h: int, w: int,
               rounding: str = "floor") -> jax.Array:
  """Flat cell index row * w + col of the point's cell; -1 where invalid or outside the grid.

  rounding 'floor' (ours) or 'trunc' (authors: truncation toward zero, as int64(coord)).
  """
  ij = {"floor": jnp.floor, "trunc": jnp.trunc}[rounding](coords_Px2).astype(jnp.int32)
  inside = (ij[..., 0] >= 0) & (ij[..., 0] < h) & (ij[..., 1] >= 0) & (ij[..., 1] < w)
  ok = inside & valid_P
  return jnp.where(ok, ij[..., 0] * w + ij[..., 1], -1)


def scatter_max(feats_PxC: jax.Array, cell_P: jax.Array, valid_P: jax.Array,
                num_cells: int, ties: str = "split") -> jax.Array:
  """P2B / P2R: per-cell max over the points in it -> [num_cells, C]; empty cells are 0.

  Points with valid_P False or cell_P outside [0, num_cells) are dropped (routed to a spare
  segment that is discarded), so padding never touches the grid even when features are negative.
  """
  ok = valid_P & (cell_P >= 0) & (cell_P < num_cells)
  seg = jnp.where(ok, cell_P, num_cells)
  out = segment_max(feats_PxC, seg, num_cells + 1, ties)[:num_cells]
  return jnp.where(jnp.isneginf(out), jnp.zeros((), out.dtype), out)


def bilinear_corners(coords_Px2: jax.Array, h: int, w: int, align_corners: bool = False
                     ) -> Tuple[jax.Array, jax.Array]:
  """The four bilinear taps of continuous coords on an h x w grid.

  Returns (flat_idx [..., 4] int32 clamped into range, weight [..., 4]) where the weight of a tap
  outside the grid is 0 (zero padding). Pixel i sits at i + 0.5, or at i with align_corners.
  """
  u = coords_Px2 if align_corners else coords_Px2 - 0.5
  i0f = jnp.floor(u)
  fr = u - i0f
  i0 = i0f.astype(jnp.int32)
  rows = jnp.stack([i0[..., 0], i0[..., 0], i0[..., 0] + 1, i0[..., 0] + 1], axis=-1)
  cols = jnp.stack([i0[..., 1], i0[..., 1] + 1, i0[..., 1], i0[..., 1] + 1], axis=-1)
  wr0, wc0 = 1.0 - fr[..., 0], 1.0 - fr[..., 1]
  wr1, wc1 = fr[..., 0], fr[..., 1]
  wts = jnp.stack([wr0 * wc0, wr0 * wc1, wr1 * wc0, wr1 * wc1], axis=-1)
  inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
  wts = jnp.where(inside, wts, 0.0)
  idx = jnp.clip(rows, 0, h - 1) * w + jnp.clip(cols, 0, w - 1)
  return idx, wts


def bilinear_gather(grid_HxWxC: jax.Array, coords_Px2: jax.Array,
                    align_corners: bool = False) -> jax.Array:
  """B2P / R2P: bilinear interpolation of a grid at continuous coords -> [P, C].

  Zero outside the grid (see module docstring). Callers zero invalid points themselves if needed
  (they are excluded from every scatter anyway).
  """
  h, w, c = grid_HxWxC.shape
  idx_Px4, wts_Px4 = bilinear_corners(coords_Px2, h, w, align_corners)
  flat_HWxC = grid_HxWxC.reshape(h * w, c)
  taps_Px4xC = jnp.take(flat_HWxC, idx_Px4, axis=0, mode="clip")
  wts_Px4 = wts_Px4.astype(grid_HxWxC.dtype)
  # The four taps summed explicitly (one elementwise fusion with the gather): 3-10x faster on
  # XLA:CPU than the equivalent einsum, a batched dot of K = 4 (docs/SPEED.md).
  out = taps_Px4xC[:, 0] * wts_Px4[:, 0:1]
  for k in range(1, 4):
    out = out + taps_Px4xC[:, k] * wts_Px4[:, k:k + 1]
  return out


def scatter_to_grid(feats_BxPxC: jax.Array, coords_BxPx2: jax.Array, valid_BxP: jax.Array,
                    h: int, w: int, rounding: str = "floor", ties: str = "split") -> jax.Array:
  """Batched P2B / P2R: -> [B, h, w, C] (one segment_max over the batch with cell offsets)."""
  b, p, c = feats_BxPxC.shape
  cell_BxP = cell_index(coords_BxPx2, valid_BxP, h, w, rounding)
  offs = (jnp.arange(b, dtype=jnp.int32) * (h * w))[:, None]
  flat_cell = jnp.where(cell_BxP >= 0, cell_BxP + offs, -1).reshape(b * p)
  out = scatter_max(feats_BxPxC.reshape(b * p, c), flat_cell, flat_cell >= 0, b * h * w, ties)
  return out.reshape(b, h, w, c)


def scatter_frames_to_grid(feats_BxFxPxC: jax.Array, coords_BxFxPx2: jax.Array,
                           valid_BxFxP: jax.Array, h: int, w: int,
                           rounding: str = "floor", ties: str = "split") -> jax.Array:
  """P2B of F frames into one map [B, h, w, F*C] (frame f in channels f*C:(f+1)*C).

  One scatter-max into (cell, frame) segments, written in the map's own layout (no per-frame
  maps and no transpose), into a zero start: equal to per-frame `scatter_to_grid` followed by
  the channel concatenation **for features >= 0** (the point encoder ends with a ReLU), which
  callers must ensure.
  """
  b, nf, p, c = feats_BxFxPxC.shape
  cell_BxFxP = cell_index(coords_BxFxPx2, valid_BxFxP, h, w, rounding)
  seg = (jnp.arange(b, dtype=jnp.int32)[:, None, None] * (h * w) + cell_BxFxP) * nf + \
      jnp.arange(nf, dtype=jnp.int32)[None, :, None]
  seg = jnp.where(cell_BxFxP >= 0, seg, b * h * w * nf).reshape(-1)
  if ties == "split":
    start = jnp.zeros((b * h * w * nf + 1, c), feats_BxFxPxC.dtype)
    out = start.at[seg].max(feats_BxFxPxC.reshape(-1, c), mode="drop")[:-1]
  else:   # the same values (features >= 0, empty cells 0); zeros carry no gradient
    out = segment_max(feats_BxFxPxC.reshape(-1, c), seg, b * h * w * nf + 1, ties)[:-1]
    out = jnp.where(out > 0, out, jnp.zeros((), out.dtype))
  return out.reshape(b, h, w, nf * c)


def gather_from_grid(grid_BxHxWxC: jax.Array, coords_BxPx2: jax.Array,
                     align_corners: bool = False) -> jax.Array:
  """Batched B2P / R2P: -> [B, P, C]."""
  return jax.vmap(lambda g, c: bilinear_gather(g, c, align_corners))(grid_BxHxWxC, coords_BxPx2)
