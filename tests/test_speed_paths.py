"""The CPU speed work changes no output by more than float32 rounding (1e-5).

`tests/data/speed_golden.npz` holds what the network computed before the change (commit
2af36df, recorded by tests/record_speed_golden.py): the paper config with the authors' parity
weights on two real golden windows, and the small config (head 2, seeded non-degenerate
random variables) on two random windows, memory carried. Today's network must give the same
logits and memory to 1e-5 of each tensor's largest magnitude, with YNNPACK off (the CPU default)
and with XLA:CPU's defaults. The rewritten pieces are also checked on their own, gradients
included. Between CPUs only XLA:CPU's float32 moves these numbers (sums' order and width, fused
multiply-adds): the tests pass under every instruction-set profile of tools/isa_caps.py, whose
differences stay below TOL.
"""
from __future__ import annotations

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import REPO_ROOT, SHARED

GOLDEN = os.path.join(REPO_ROOT, "tests", "data", "speed_golden.npz")
REF = os.path.join(SHARED, "reference", "authors-parity")
TOL = 1e-5
sys.path.insert(0, os.path.join(REPO_ROOT, "tests"))


def _rel(ours, ref) -> float:
  ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
  assert ours.shape == ref.shape, (ours.shape, ref.shape)
  return float(np.abs(ours - ref).max() / max(np.abs(ref).max(), 1e-12))


@pytest.fixture(scope="module")
def golden():
  return np.load(GOLDEN)


def _stream(cfg, variables, windows, library: str):
  from streammos_jax.model import streammos as model
  from streammos_jax.xla_options import compiler_options
  step = jax.jit(lambda v, m, w: model.stream_step(cfg, v["params"], v["batch_stats"], m, w, False),
                 compiler_options=compiler_options(library=library))
  memory = model.initial_memory(variables["params"], cfg, 1)
  outs = []
  for w in windows:
    o, memory, _ = step(variables, memory, w)
    outs.append((jax.tree_util.tree_map(np.asarray, o), np.asarray(memory)))
  return outs


@pytest.mark.slow
@pytest.mark.skipif(not os.path.isfile(os.path.join(REF, "state_dict_stage1.npz")),
                    reason="authors' parity reference not found (../shared absent)")
@pytest.mark.parametrize("library", ["eigen", "xla_default"])
def test_paper_network_unchanged_on_the_authors_weights(golden, library):
  from configs import streammos_v
  from streammos_jax.convert_torch import convert, load_state_dict
  from record_speed_golden import paper_window
  cfg = streammos_v.get_config()
  ref = np.load(os.path.join(REF, "golden_stage1.npz"))
  variables, _ = convert(load_state_dict(os.path.join(REF, "state_dict_stage1.npz")), cfg, stage=1)
  windows = [paper_window(cfg, ref, k) for k in ("s0", "s1")]
  for k, (o, mem) in zip(("s0", "s1"), _stream(cfg, variables, windows, library)):
    motion = o["motion_BxPx3"][0, :19_500]
    assert _rel(motion, golden[f"paper/{k}/motion"]) < TOL, k
    assert _rel(mem[0, 1536:1792], golden[f"paper/{k}/memory"]) < TOL, k
    assert np.std(motion) > 0.01          # not vacuous: the logits vary over the points
  assert _rel(golden["paper/s0/motion"], golden["paper/s1/motion"]) > 1e-2


@pytest.mark.slow
@pytest.mark.parametrize("library", ["eigen", "xla_default"])
def test_small_network_unchanged(golden, library):
  from configs import small
  from record_speed_golden import _flat, small_variables
  from streammos_jax.model.dummy import random_window
  cfg = small.get_config()
  cfg.model.head2 = True
  windows = [random_window(cfg, 1, 8192, seed=k) for k in range(2)]
  variables = small_variables(cfg, windows[0])
  for key, v in _flat(variables, "small/fingerprint/").items():
    np.testing.assert_allclose([np.abs(v).sum(), v.ravel()[0]], golden[key], rtol=1e-6,
                               err_msg=f"{key}: the initialiser changed; re-record the golden")
  for k, (o, mem) in enumerate(_stream(cfg, variables, windows, library)):
    assert _rel(o["motion_BxPx3"][0], golden[f"small/s{k}/motion"]) < TOL, k
    assert _rel(o["movable_BxPx3"][0], golden[f"small/s{k}/movable"]) < TOL, k
    assert _rel(mem[0], golden[f"small/s{k}/memory"]) < TOL, k


def _einsum_gather(grid_HxWxC, coords_Px2, align_corners):
  """The formulation before the change (one batched dot over the four taps)."""
  from streammos_jax.model.projections import bilinear_corners
  h, w, c = grid_HxWxC.shape
  idx, wts = bilinear_corners(coords_Px2, h, w, align_corners)
  taps = jnp.take(grid_HxWxC.reshape(h * w, c), idx, axis=0, mode="clip")
  return jnp.einsum("pkc,pk->pc", taps, wts)


@pytest.mark.parametrize("align", [True, False])
def test_bilinear_gather_equals_the_einsum(align):
  from streammos_jax.model.projections import bilinear_gather
  rng = np.random.default_rng(0)
  grid = jnp.asarray(rng.standard_normal((16, 24, 5), np.float32))
  coords = jnp.asarray(rng.uniform(-2, 26, (500, 2)).astype(np.float32))
  a = bilinear_gather(grid, coords, align)
  b = _einsum_gather(grid, coords, align)
  assert _rel(a, b) < 1e-6
  ga = jax.grad(lambda g, c: jnp.sum(jnp.sin(bilinear_gather(g, c, align))), (0, 1))(grid, coords)
  gb = jax.grad(lambda g, c: jnp.sum(jnp.sin(_einsum_gather(g, c, align))), (0, 1))(grid, coords)
  for x, y in zip(ga, gb):
    assert _rel(x, y) < 1e-5


def test_frame_scatter_equals_per_frame_maps():
  from streammos_jax.model.projections import scatter_frames_to_grid, scatter_to_grid
  rng = np.random.default_rng(1)
  b, nf, p, c, h, w = 2, 3, 400, 4, 8, 10
  feats = jnp.asarray(np.maximum(rng.standard_normal((b, nf, p, c)), 0).astype(np.float32))
  coords = jnp.asarray(rng.uniform(-1.5, 11, (b, nf, p, 2)).astype(np.float32))
  valid = jnp.asarray(rng.uniform(size=(b, nf, p)) < 0.8)
  for rounding in ("trunc", "floor"):
    fused = scatter_frames_to_grid(feats, coords, valid, h, w, rounding)
    maps = scatter_to_grid(feats.reshape(b * nf, p, c), coords.reshape(b * nf, p, 2),
                           valid.reshape(b * nf, p), h, w, rounding)
    per_frame = jnp.transpose(maps.reshape(b, nf, h, w, c), (0, 2, 3, 1, 4)).reshape(b, h, w, nf * c)
    np.testing.assert_array_equal(np.asarray(fused), np.asarray(per_frame))
    assert float(jnp.abs(fused).sum()) > 0


def test_compiler_options_by_backend():
  from streammos_jax import xla_options
  assert xla_options.compiler_options(library="xla_default", backend="cpu") is None
  assert xla_options.compiler_options(library="eigen", backend="gpu") is None
  opts = xla_options.compiler_options(library="eigen", backend="cpu")
  assert opts == {"xla_cpu_experimental_ynn_fusion_type": ""}
  from configs import tiny
  from streammos_jax.config import validate
  c = tiny.get_config()
  c.cpu_library = "mkl"
  with pytest.raises(ValueError, match="cpu_library='mkl': expected one of 'eigen', 'xla_default'"):
    validate(c, "config")
  # The option reaches the compiled program: no op is handed to YNNPACK.
  f = lambda x, k: jax.lax.conv_general_dilated(x, k, (1, 1), "SAME",
                                                dimension_numbers=("NHWC", "HWIO", "NHWC"))
  x, k = jnp.ones((1, 8, 8, 4)), jnp.ones((3, 3, 4, 4))
  hlo = jax.jit(f, compiler_options=opts).lower(x, k).compile().as_text()
  assert "convolution(" in hlo and "__ynn_fusion" not in hlo
