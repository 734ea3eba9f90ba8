"""Golden parity: the authors' released network (PyTorch, run on CPU) against ours, to 1e-4.

`../shared/reference/authors-parity/` holds their state dict (non-degenerate weights), two
streamed steps of real input (step 1 carries step 0's memory) and 23 intermediate activations
of each step. Here: their weights go through our converter into configs/streammos_v.py (the
paper config, authors' conventions), our data layer computes the point features and grid
coordinates from the raw points, and every stage is compared on the 19,500 real points (the
golden README gives crops and layouts). Skips where ../shared is absent.

What moves between CPUs here is XLA:CPU's float32 (vector width and order of the convolutions'
and BN's sums, fused multiply-adds, its exp / tanh / rsqrt approximations), measured under the
instruction-set profiles of tools/isa_caps.py: at most 6.3e-5 of a tensor's largest magnitude
against their network (mve1.R2P under the avx and sse4_2 profiles, code without fused
multiply-adds), within TOL = 1e-4 on every profile. The host's range-view angles are the same bits on every CPU
(data/features.py: asin / atan2 in float64, rounded), so no point changes cell between them.
"""
from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SHARED


REF = os.environ.get("STREAMMOS_AUTHORS_PARITY") or os.path.join(
    SHARED, "reference", "authors-parity")   # $STREAMMOS_SHARED, ../shared if unset
pytestmark = pytest.mark.skipif(
    not os.path.isfile(os.path.join(REF, "golden_stage1.npz")),
    reason=f"authors' golden reference not found at {REF} (../shared absent)")

N_REAL, N_PTS, TOL = 19_500, 2048, 1e-4


def _rel(ours, ref) -> float:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  assert ours.shape == ref.shape, (ours.shape, ref.shape)
  return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-12))


def _nchw(x_BxHxWxC) -> np.ndarray:
  return np.transpose(np.asarray(x_BxHxWxC), (0, 3, 1, 2))


def _pts(x_BxPxC) -> np.ndarray:
  """Our [1, P, C] point tensor as the golden (1, C, 2048, 1) crop."""
  return np.transpose(np.asarray(x_BxPxC)[:, :N_PTS], (0, 2, 1))[..., None]


@pytest.fixture(scope="module")
def golden():
  return np.load(os.path.join(REF, "golden_stage1.npz"))


@pytest.fixture(scope="module")
def paper_config():
  from configs import streammos_v
  return streammos_v.get_config()


def _window(golden, step: str, config) -> dict:
  """Our window of one golden step, computed from `raw_points_xyzi` by our data layer."""
  from streammos_jax.data.features import point_coords, point_features
  raw = golden[f"{step}/in/raw_points_xyzi"]
  feats = point_features(raw[:, :3], raw[:, 3], config.grid).reshape(3, -1, 7)
  coords = point_coords(raw[:, :3], config.grid, config.sensor).reshape(3, -1, 4)
  valid = np.zeros(feats.shape[:2], bool)
  valid[:, :N_REAL] = True            # the last 500 points of each frame are the val padding
  return {"feats_BxFxPx7": feats[None], "valid_BxFxP": valid[None], "coords_BxFxPx4": coords[None]}


@pytest.fixture(scope="module")
def streamed(golden, paper_config):
  """Both golden steps through the converted weights, memory carried: [(outputs, memory, its)]."""
  from streammos_jax.convert_torch import convert, load_state_dict
  from streammos_jax.model import streammos as model
  variables, report = convert(load_state_dict(os.path.join(REF, "state_dict_stage1.npz")),
                              paper_config, stage=1)
  assert not report.unknown and report.mapped > 300
  step = jax.jit(lambda v, mem, w: model.stream_step_inspect(paper_config, v["params"],
                                                             v["batch_stats"], mem, w))
  memory = model.initial_memory(variables["params"], paper_config, 1)
  results = []
  for k in ("s0", "s1"):
    out, memory, its = step(variables, memory, _window(golden, k, paper_config))
    results.append(jax.tree_util.tree_map(np.asarray, (out, memory, its)))
  return dict(zip(("s0", "s1"), results))


@pytest.mark.parametrize("step", ["s0", "s1"])
def test_point_features_from_raw_points(golden, paper_config, step):
  w = _window(golden, step, paper_config)
  ref = np.transpose(golden[f"{step}/in/pcds_xyzi"][0, 0, :, :, :, 0], (0, 2, 1))
  assert _rel(w["feats_BxFxPx7"][0], ref) <= TOL
  bev = golden[f"{step}/in/pcds_coord"][0, 0, :, :, :2, 0]
  rv = golden[f"{step}/in/pcds_sphere_coord"][0, 0, :, :, :, 0]
  assert _rel(w["coords_BxFxPx4"][0, ..., :2], bev) <= TOL
  assert _rel(w["coords_BxFxPx4"][0, ..., 2:], rv) <= TOL


def _stage_pairs(golden, k: str, out, mem, its) -> dict:
  """{name: (ours, golden)} for every compared tensor of step k (crops as golden_keys.txt)."""
  h = lambda name: golden[f"{k}/hook/{name}/out"]
  mve1, mve2, fus = its["mve1"], its["mve2"], its["fusion"]
  c96, c32 = slice(96, 160), slice(32, 96)
  tok = slice(1536, 2560)
  pairs = {
      "point_encoder": (np.transpose(its["point_encoder"]["__call__"][0][0, :, :N_PTS], (0, 2, 1))[..., None],
                        h("point_pre")),
      "mve1.bev": (_nchw(mve1["bev"]["__call__"][0])[..., c96, c96], h("bev_net.header_bev")),
      "mve1.B2P": (_pts(mve1["bev_points_BxPxC"][0]), h("bev_net.bev_grid2point_x0")),
      "mve1.rv": (_nchw(mve1["rv"]["__call__"][0])[..., 448:576], h("bev_net.header_rv")),
      "mve1.R2P": (_pts(mve1["rv_points_BxPxC"][0]), golden[f"{k}/hook/bev_net.bev_grid2point_x0/out_call1"]),
      "mve2.bev": (_nchw(mve2["bev"]["__call__"][0])[..., c32, c32], h("bev_net.res1_bev")),
      "mve2.B2P": (_pts(mve2["bev_points_BxPxC"][0]), h("bev_net.bev_grid2point_x1")),
      "mve2.rv": (_nchw(mve2["rv"]["__call__"][0])[..., 192:320], h("bev_net.res1_rv")),
      "mve2.R2P": (_pts(mve2["rv_points_BxPxC"][0]), golden[f"{k}/hook/bev_net.bev_grid2point_x1/out_call1"]),
      "layer3.in": (_nchw(mve2["__call__"][0][0])[..., c32, c32], golden[f"{k}/hook/bev_net.res2/in"]),
      "layer3": (_nchw(its["layer3"]["__call__"][0]), h("bev_net.res2")),
      "fusion": (np.asarray(fus["__call__"][0]).reshape(1, -1, 128)[:, tok], h("bev_net.deformattn_module")),
      "memory": (mem, golden[f"{k}/mem_out"].reshape(1, 128, -1).transpose(0, 2, 1)),
      "decoder": (_nchw(its["decoder_out_BxHxWxC"][0])[..., c96, c96], h("bev_net.conv_2")),
      "decoder.B2P": (_pts(its["decoder_points_BxPxC"][0]), h("bev_grid2point")),
      "fused_point_feature": (_pts(its["motion_head"]["fused_BxPxC"][0]), h("point_post")),
      "logits_2048": (_pts(out["motion_BxPx3"]), h("pred_layer")),
      "logits": (out["motion_BxPx3"][0, :N_REAL].T, golden[f"{k}/out/pred_cls"][0, :, :N_REAL, 0]),
  }
  for i, name in enumerate(("aux_head1", "aux_head2", "aux_head3")):
    ours = _nchw(out["aux_Bx3xHxWx3"][:, i])[..., c96, c96]
    pairs[f"aux{i}"] = (ours, h(f"bev_net.{name}"))
    pairs[f"aux{i}.out"] = (ours, golden[f"{k}/out/pred_res_cls_{i}"])
  for i in range(2):
    layer = fus[f"layer{i}"]
    da = layer["DeformAttn_0"]
    loc = da["sampling_locations_BxQxLxKx2"][0][:, tok]          # pixels, (row, col)
    loc_xy = np.stack([loc[..., 1] / 64.0, loc[..., 0] / 64.0], -1)[:, :, :, None]
    pairs.update({
        f"deform{i}.value": (da["value_BxHWxLxD"][0][:, tok], golden[f"{k}/msda/layer{i}/value"]),
        f"deform{i}.sampling_locations": (loc_xy, golden[f"{k}/msda/layer{i}/sampling_locations"]),
        f"deform{i}.attention_weights": (da["attention_weights_BxQxLxK"][0][:, tok][:, :, :, None],
                                         golden[f"{k}/msda/layer{i}/attention_weights"]),
        f"deform{i}.core_out": (da["core_out_BxQxC"][0][:, tok], golden[f"{k}/msda/layer{i}/core_out"]),
        f"deform{i}.cross_attn": (np.asarray(da["__call__"][0])[:, tok],
                                  h(f"bev_net.deformattn_module.deformattn_layers.{i}.cross_attn")),
        f"deform{i}": (np.asarray(layer["__call__"][0])[:, tok],
                       h(f"bev_net.deformattn_module.deformattn_layers.{i}")),
    })
  return pairs


@pytest.mark.parametrize("step", ["s0", "s1"])
def test_every_stage_matches_the_authors(golden, streamed, step):
  out, mem, its = streamed[step]
  pairs = _stage_pairs(golden, step, out, mem, its)
  errors = {name: _rel(o, r) for name, (o, r) in pairs.items()}
  worst = max(errors, key=errors.get)
  print(f"{step}: worst relative error {errors[worst]:.1e} ({worst}) of {len(errors)} tensors")
  bad = {n: e for n, e in errors.items() if not e <= TOL}
  assert not bad, f"{step}: relative error above {TOL}: {bad}"
  assert len(errors) == 36


def test_step1_is_fed_step0_memory(golden, streamed):
  """The golden's step-1 input memory is its step-0 output, and so is ours."""
  np.testing.assert_array_equal(golden["s0/mem_out"], golden["s1/mem_in"])
  ref = golden["s1/mem_in"].reshape(1, 128, -1).transpose(0, 2, 1)
  assert _rel(streamed["s0"][1], ref) <= TOL


def test_our_conventions_are_not_the_authors(golden, paper_config):
  """The switches matter: the project's own conventions give a different function."""
  from streammos_jax.convert_torch import convert, load_state_dict
  from streammos_jax.model import streammos as model
  c = paper_config.copy_and_resolve_references()
  c.model.grid_align_corners, c.model.cell_rounding, c.model.acb_final_relu = False, "floor", False
  variables, _ = convert(load_state_dict(os.path.join(REF, "state_dict_stage1.npz")), c, stage=1)
  w = _window(golden, "s0", c)
  out, _, _ = jax.jit(lambda v, m, x: model.stream_step(c, v["params"], v["batch_stats"], m, x, False))(
      variables, model.initial_memory(variables["params"], c, 1), w)
  assert _rel(np.asarray(out["motion_BxPx3"])[0, :N_REAL].T,
              golden["s0/out/pred_cls"][0, :, :N_REAL, 0]) > 1e-2
