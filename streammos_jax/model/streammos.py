"""StreamMOS network (SPEC 3-5) and its functional streaming API (docs/DESIGN.md).

Resolutions for a BEV size S and range image h x w (config.grid.bev_size, config.sensor):
point grids S x S (one per frame, concatenated [t, t-1, ...]); MVE 1 at S/2 (RV h/2 x w/2);
MVE 2 at S/4 (RV h/4 x w/4); layer 3, memory and fusion at S/8 (memory tokens (S/8)^2 x
widths[2], row-major); decoder, auxiliary heads and `aux_cell_BxP` at S/2.

Functional API (pure; BN statistics are explicit state, never hidden mutation):
  init_variables(config, rng, window) -> {'params', 'batch_stats'}
  initial_memory(params, config, batch_size) -> mem_BxHWxC
  stream_step(config, params, batch_stats, memory, window, train, rng)
      -> (outputs, new_memory, new_batch_stats)
  stream_scan(config, params, batch_stats, memory, windows, train, rng)
      -> (outputs with a T axis after B, keys renamed motion_BxTxPx3 etc., final memory,
      batch_stats); window t uses
      rng fold_in(rng, t), so it equals T stream_step calls made with those rngs.
Parameter subtrees: 'point_encoder', 'mve1', 'mve2', 'layer3', 'fusion', 'decoder0/1',
'aux_x0', 'aux_x1', 'aux_mem', 'motion_head', 'movable_head' (head 2; stage 2 trains only this),
'memory_embedding' (the learned initial memory, N(0, 1)).

Dropout keep-masks (optional, for parity with recorded masks): a window may carry
`keep_{motion,movable}_{in,mid}_BxPxC` (bool; see DROPOUT_KEYS), a batch of windows the same with
`_BxTxPxC`; a head given its masks uses them in training instead of drawing from the rng.

Extra model key (ours): `model.freeze_stage1` (default False). When True and train=True, all
modules but 'movable_head' run in inference mode (running BN statistics, no dropout): the stage-2
setting where the stage-1 network is frozen. Only head 2's batch statistics then change.
"""
from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from streammos_jax.model.batch_norm import unbiased
from streammos_jax.model.blocks import ConvStage, PointEncoder, PointHead, batch_norm, conv
from streammos_jax.model.encoder import MVELayer
from streammos_jax.model.fusion import TemporalFusion
from streammos_jax.model.projections import (bev_coords, cell_index, gather_from_grid,
                                             rv_coords, scatter_frames_to_grid)
from streammos_jax.model.resize import resize_align_corners

Array = jax.Array
# Window keys of given dropout keep-masks: (input of the head [B, P, C_in], last hidden [B, P, h1]).
DROPOUT_KEYS = {"motion_head": ("keep_motion_in_BxPxC", "keep_motion_mid_BxPxC"),
                "movable_head": ("keep_movable_in_BxPxC", "keep_movable_mid_BxPxC")}


class StreamMOS(nn.Module):
  """StreamMOS-V(I) network; one call = one streamed window."""
  model: Any   # config.model
  grid: Any    # config.grid
  sensor: Any  # config.sensor

  @nn.compact
  def __call__(self, feats_BxFxPx7: Array, valid_BxFxP: Array, memory_BxHWxC: Optional[Array],
               train: bool, coords_BxFxPx4: Optional[Array] = None,
               dropout_keep: Optional[Dict[str, Tuple[Array, Array]]] = None
               ) -> Tuple[Dict[str, Array], Array]:
    """One window. `coords_BxFxPx4` (optional): the continuous full-resolution BEV (row, col)
    and range-view (row, col) of every point, as the data layer computes them on the host
    (`data.features.point_coords`, the authors' float32 formulas); without it they are computed
    here from x, y, z (XLA's arcsin / arctan2 differ from NumPy's by a few ulps, which can move
    a point on a cell border into the next cell). `dropout_keep` (optional): {head name: its two
    keep-masks} (DROPOUT_KEYS), used instead of random dropout."""
    m, s = self.model, int(self.grid.bev_size)
    b, nf, p, _ = feats_BxFxPx7.shape
    w1, w2, w3 = m.widths
    sm = s // 8
    tr = train and not m.freeze_stage1   # train flag of the stage-1 modules

    emb = self.param("memory_embedding", nn.initializers.normal(1.0), (sm * sm, w3))
    if memory_BxHWxC is None:
      memory_BxHWxC = jnp.broadcast_to(emb[None], (b, sm * sm, w3))

    conv_kw = conventions(m)
    align, rounding, ties = conv_kw["align_corners"], conv_kw["rounding"], conv_kw["scatter_ties"]
    ub = conv_kw["bn_unbiased"]
    keep = dropout_keep or {}

    # Point-wise encoder, shared by all frames, then one S x S map per frame.
    pe = PointEncoder(m.point_channels, ub, name="point_encoder")(feats_BxFxPx7, valid_BxFxP, tr)
    c0 = pe.shape[-1]
    xyz_all = feats_BxFxPx7[..., :3]
    rh, rw = int(self.sensor.rv_height), int(self.sensor.rv_width)
    if coords_BxFxPx4 is None:
      bev_all = bev_coords(xyz_all, self.grid, s)                     # B,F,P,2 at S
      rv0 = rv_coords(xyz_all[:, 0], self.sensor, rh, rw)             # B,P,2 at rh x rw
    else:
      bev_all = coords_BxFxPx4[..., :2]
      rv0 = coords_BxFxPx4[:, 0, :, 2:]
    # Zero-start scatter of all frames at once: exact because `pe` >= 0 (it ends with a ReLU).
    bev_BxSxSxFC = scatter_frames_to_grid(pe, bev_all, valid_BxFxP, s, s, rounding, ties)

    # Current frame's points carry features between views. Coordinates at lower resolutions are
    # the full-resolution ones times 1/2 and 1/4 (exact in floating point), as the authors do.
    valid = valid_BxFxP[:, 0]
    bev0 = bev_all[:, 0]
    rv1, rv2 = rv0 * 0.5, rv0 * 0.25
    acb = tuple(tuple(k) for k in m.acb_kernels) if m.acb else (None, None)

    x0, _ = MVELayer(w1, 1, 1, acb[0], m.views, (rh // 2, rw // 2), **conv_kw, name="mve1")(
        bev_BxSxSxFC, bev0, bev0 * 0.5, rv1, valid, tr)
    x1, rv_pts = MVELayer(w2, 2, 2, acb[1], m.views, (rh // 4, rw // 4), **conv_kw,
                          name="mve2")(x0, bev0 * 0.5, bev0 * 0.25, rv2, valid, tr)
    f_t = ConvStage(w3, 2, 4, None, bn_unbiased=ub, name="layer3")(x1, tr)

    h_t = TemporalFusion(m.fusion, m.fusion_layers, m.heads, m.sample_points,
                         m.ffn, name="fusion")(f_t, memory_BxHWxC)
    new_memory = h_t.reshape(b, -1, h_t.shape[-1])

    # Decoder at S/2 with align_corners=True upsampling.
    hh, ww = x0.shape[1], x0.shape[2]
    x1_up = resize_align_corners(x1, hh, ww)
    h_up = resize_align_corners(h_t, hh, ww)
    d = jnp.concatenate([x0, x1_up, h_up], axis=-1)
    for i, ch in enumerate(m.decoder):
      d = conv(ch, name=f"decoder{i}")(d)
      d = nn.leaky_relu(batch_norm(tr, name=f"decoder{i}_bn", unbiased=ub)(d), 0.01)
    aux_heads = [nn.Dense(3, name="aux_x0")(x0), nn.Dense(3, name="aux_x1")(x1_up),
                 nn.Dense(3, name="aux_mem")(h_up)]
    if m.aux_mem_next:
      # Ours (memory research): frame t's BEV labels from the memory H_{t-1} alone, so that the
      # fused memory must carry where the movers are into the next frame.
      mem_in = memory_BxHWxC.reshape(b, sm, sm, w3)
      aux_heads.append(nn.Dense(3, name="aux_mem_next")(resize_align_corners(mem_in, hh, ww)))
    aux = jnp.stack(aux_heads, axis=1)

    # Point heads on [encoder feature, B2P(decoder), RV point feature of MVE 2].
    self.sow("intermediates", "decoder_out_BxHxWxC", d)
    d_pts = gather_from_grid(d, bev0 * 0.5, align)
    self.sow("intermediates", "decoder_points_BxPxC", d_pts)
    pts = jnp.concatenate([pe[:, 0], d_pts, rv_pts], axis=-1)
    pts = pts * valid[..., None].astype(pts.dtype)
    out = {
        "motion_BxPx3": PointHead(tuple(m.head_hidden), 3, m.dropout, ub, name="motion_head")(
            pts, valid, tr, keep.get("motion_head")),
        "aux_Bx3xHxWx3": aux,
        "aux_cell_BxP": cell_index(bev0 * 0.5, valid, hh, ww, rounding),
    }
    if m.head2:
      out["movable_BxPx3"] = PointHead(tuple(m.head_hidden), 3, m.dropout, ub,
                                       name="movable_head")(pts, valid, train,
                                                            keep.get("movable_head"))
    return out, new_memory


def conventions(model_cfg) -> Dict[str, Any]:
  """The network's convention switches (docs/DEVIATIONS.md); the paper config's are the authors'.

  `model.grid_align_corners` (B2P / R2P sampling), `model.cell_rounding` ('trunc' | 'floor',
  P2B / P2R cell index), `model.acb_final_relu` (ACB ends with ReLU(out + x)),
  `model.bn_running_var` ('unbiased' | 'biased'), `model.scatter_ties` ('all' | 'split').
  """
  return {"align_corners": bool(model_cfg.grid_align_corners),
          "rounding": str(model_cfg.cell_rounding),
          "acb_final_relu": bool(model_cfg.acb_final_relu),
          "bn_unbiased": unbiased(str(model_cfg.bn_running_var)),
          "scatter_ties": str(model_cfg.scatter_ties)}


def build_model(config) -> StreamMOS:
  return StreamMOS(config.model, config.grid, config.sensor)


def _split_window(window) -> Tuple[Array, Array, Optional[Array]]:
  coords = window.get("coords_BxFxPx4")
  return (jnp.asarray(window["feats_BxFxPx7"], jnp.float32), jnp.asarray(window["valid_BxFxP"]),
          None if coords is None else jnp.asarray(coords, jnp.float32))


def _dropout_keep(window) -> Optional[Dict[str, Tuple[Array, Array]]]:
  """The window's given dropout keep-masks per head (DROPOUT_KEYS), or None."""
  keep = {head: (window[a], window[b]) for head, (a, b) in DROPOUT_KEYS.items()
          if a in window and b in window}
  return keep or None


def example_window(config, batch_size: int = 1) -> dict:
  """A zero window of the training shape, for initialisation and shape checks."""
  f = config.data.num_past_frames + 1
  p = config.data.points_per_frame
  return {"feats_BxFxPx7": jnp.zeros((batch_size, f, p, 7), jnp.float32),
          "valid_BxFxP": jnp.ones((batch_size, f, p), bool)}


def init_variables(config, rng: Array, window) -> Dict[str, Any]:
  """Initialises {'params', 'batch_stats'} for windows shaped like `window`.

  Uses `lazy_init` (no forward pass is run or compiled) and draws the initial values with an
  'unsafe_rbg' key made from `rng`'s bits: XLA:CPU compiles threefry-based initialisers of ~150
  parameters very slowly (~25 s for the tiny config against ~8 s). Deterministic given rng.
  """
  feats, valid, _ = _split_window(window)
  model = build_model(config)
  if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
    rng = jax.random.key_data(rng)
  bits = jnp.asarray(rng, jnp.uint32).reshape(-1)
  key = jax.random.wrap_key_data(jnp.concatenate([bits, bits ^ jnp.uint32(0x9E3779B9)])[:4],
                                 impl="unsafe_rbg")
  f = jax.ShapeDtypeStruct(feats.shape, feats.dtype)
  v = jax.ShapeDtypeStruct(valid.shape, valid.dtype)
  k1, k2 = jax.random.split(key)
  init = jax.jit(lambda k1, k2: model.lazy_init({"params": k1, "dropout": k2}, f, v, None, False))
  out = init(k1, k2)
  return {"params": out["params"], "batch_stats": out["batch_stats"]}


def abstract_variables(config, window_shapes=None) -> Dict[str, Any]:
  """Shapes of the variables via jax.eval_shape (no computation)."""
  s = int(config.grid.bev_size)
  nf = int(config.data.num_past_frames) + 1
  feats = jax.ShapeDtypeStruct((1, nf, 64, 7), jnp.float32)
  valid = jax.ShapeDtypeStruct((1, nf, 64), jnp.bool_)
  model = build_model(config)
  return jax.eval_shape(
      lambda a, b: model.init({"params": jax.random.PRNGKey(0),
                               "dropout": jax.random.PRNGKey(1)}, a, b, None, False),
      feats, valid)


def count_params(params) -> int:
  """Number of scalars in a parameter tree (works on arrays and ShapeDtypeStructs)."""
  n = 0
  for x in jax.tree_util.tree_leaves(params):
    k = 1
    for d in x.shape:
      k *= int(d)
    n += k
  return n


def initial_memory(params, config, batch_size: int) -> Array:
  """The learned start-of-stream memory broadcast to a batch: [B, (S/8)^2, widths[2]]."""
  emb = params["memory_embedding"]
  return jnp.broadcast_to(emb[None], (batch_size,) + emb.shape)


def stream_step(config, params, batch_stats, memory: Array, window, train: bool,
                rng: Optional[Array] = None):
  """One streamed window -> (outputs, new_memory, new_batch_stats). rng feeds dropout."""
  feats, valid, coords = _split_window(window)
  model = build_model(config)
  variables = {"params": params, "batch_stats": batch_stats}
  if train:
    if rng is None:
      rng = jax.random.PRNGKey(0)
    (out, mem), upd = model.apply(variables, feats, valid, memory, True, coords,
                                  _dropout_keep(window), rngs={"dropout": rng},
                                  mutable=["batch_stats"])
    return out, mem, upd["batch_stats"]
  out, mem = model.apply(variables, feats, valid, memory, False, coords)
  return out, mem, batch_stats


def stream_scan(config, params, batch_stats, memory: Array, windows, train: bool,
                rng: Optional[Array] = None, unroll=None):
  """Streams T windows (`feats_BxTxFxPx7`, `valid_BxTxFxP`) with jax.lax.scan.

  Carries (memory, batch_stats); window t uses dropout rng fold_in(rng, t). Returns outputs with
  a T axis after B, named accordingly (motion_BxTxPx3, movable_BxTxPx3, aux_BxTx3xHxWx3,
  aux_cell_BxTxP; see `scan_key`), the final memory and the final batch_stats.

  unroll (lax.scan's): default full unroll when train, 1 (rolled) otherwise. On XLA:CPU the
  backward pass of a rolled scan over this network is ~18x slower (47.6 s against 2.7 s for
  the small config, B=4, T=3: convolution gradients inside the while loop lose the fast path),
  and training runs are short (T = data.run_length); long eval streams stay rolled.
  """
  xs = {"feats_BxFxPx7": jnp.asarray(windows["feats_BxTxFxPx7"], jnp.float32),
        "valid_BxFxP": jnp.asarray(windows["valid_BxTxFxP"])}
  if windows.get("coords_BxTxFxPx4") is not None:   # host-computed coordinates (optional)
    xs["coords_BxFxPx4"] = jnp.asarray(windows["coords_BxTxFxPx4"], jnp.float32)
  for key in (k for pair in DROPOUT_KEYS.values() for k in pair):   # given dropout masks
    if windows.get(key.replace("_BxP", "_BxTxP")) is not None:
      xs[key] = jnp.asarray(windows[key.replace("_BxP", "_BxTxP")])
  xs = {k: jnp.moveaxis(v, 1, 0) for k, v in xs.items()}
  if rng is None:
    rng = jax.random.PRNGKey(0)
  t_idx = jnp.arange(xs["feats_BxFxPx7"].shape[0])

  def body(carry, x):
    mem, bs = carry
    window, t = x
    out, mem, bs = stream_step(config, params, bs, mem, window, train, jax.random.fold_in(rng, t))
    return (mem, bs), out

  if unroll is None:
    unroll = config.model.scan_unroll
  if unroll is None:
    unroll = True if train else 1
  if t_idx.shape[0] == 1:
    # T = 1: no loop at all. lax.scan(unroll=True) of length 1 lowers to a rolled while loop
    # (unroll becomes 1), whose backward on XLA:CPU is the slow path above.
    (mem, bs), out = body((memory, batch_stats), ({k: v[0] for k, v in xs.items()}, t_idx[0]))
    outs = jax.tree_util.tree_map(lambda x: x[None], out)
  else:
    (mem, bs), outs = jax.lax.scan(body, (memory, batch_stats), (xs, t_idx), unroll=unroll)
  return {scan_key(k): jnp.moveaxis(x, 0, 1) for k, x in outs.items()}, mem, bs


def scan_key(step_key: str) -> str:
  """Output name with the T axis after B: 'motion_BxPx3' -> 'motion_BxTxPx3'."""
  name, shape = step_key.rsplit("_", 1)
  return f"{name}_{shape.replace('B', 'BxT', 1)}"


def stream_step_inspect(config, params, batch_stats, memory: Array, window):
  """Inference step that also returns every recorded intermediate (for parity and probes).

  -> (outputs, new_memory, intermediates): intermediates has each module's output under
  '<path>/__call__' and the values the model `sow`s (B2P / R2P samples of each encoder layer,
  deformable attention's value, sampling locations (pixels, (row, col)), attention weights and
  core output, the decoder output and its samples, the point head's fused feature).
  """
  feats, valid, coords = _split_window(window)
  (out, mem), state = build_model(config).apply(
      {"params": params, "batch_stats": batch_stats}, feats, valid, memory, False, coords,
      capture_intermediates=True, mutable=["intermediates"])
  return out, mem, state["intermediates"]
