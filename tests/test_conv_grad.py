"""The CPU convolution gradients (model/conv_grad.py, model/cpu_kernels.cc) against XLA's and float64.

The forward is XLA's own, bit for bit; the weight gradient comes from the hand-written kernel and
must be as close to the float64 answer as XLA's is (both sum in float32, in different orders);
the input gradient is XLA's (or the dot g W^T for 1x1 convolutions).
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from conftest import REPO_ROOT
from streammos_jax.model import conv_grad, cpu_kernels

NHWC = ("NHWC", "HWIO", "NHWC")
needs_kernels = pytest.mark.skipif(cpu_kernels._compiler() is None, reason="no C++ compiler on this machine")


def _xla(x, k, stride, pads):
  return lax.conv_general_dilated(x, k, (stride, stride), pads, dimension_numbers=NHWC)


def _dw_float64(x, g, kh, kw, stride, pads):
  """The weight gradient summed in float64 (NumPy), zero padding."""
  x, g = np.asarray(x, np.float64), np.asarray(g, np.float64)
  (pt, pb), (pl, pr) = pads
  xp = np.pad(x, ((0, 0), (pt, pb + stride), (pl, pr + stride), (0, 0)))
  ho, wo = g.shape[1], g.shape[2]
  out = np.zeros((kh, kw, x.shape[3], g.shape[3]))
  for a in range(kh):
    for b in range(kw):
      patch = xp[:, a:a + stride * ho:stride, b:b + stride * wo:stride, :]
      out[a, b] = np.einsum("nhwc,nhwd->cd", patch, g)
  return out


def _rel(a, b) -> float:
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  assert a.shape == b.shape, (a.shape, b.shape)
  return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


CASES = [  # N, H, W, C, D, kh, kw, stride, pads: the model's kinds and every remainder path
    (2, 20, 24, 32, 32, 3, 3, 1, ((1, 1), (1, 1))),     # D % 32 == 0: 6 x 2 register blocks
    (2, 21, 17, 16, 16, 3, 3, 2, ((1, 1), (1, 1))),     # stride 2, odd sizes, D = 16
    (1, 30, 26, 13, 48, 7, 3, 1, ((3, 3), (1, 1))),     # ACB 7x3, C not a multiple of the block
    (1, 26, 30, 24, 40, 3, 7, 1, ((1, 1), (3, 3))),     # D = 40: 16-blocks + 8 left over
    (3, 9, 11, 5, 7, 3, 3, 2, ((1, 1), (1, 1))),        # tiny: everything in the plain loops
    (2, 16, 12, 24, 8, 1, 1, 1, ((0, 0), (0, 0))),      # 1x1
    (1, 12, 40, 64, 96, 3, 3, 1, ((1, 1), (1, 1))),     # a wide map, D = 96
    (1, 10, 10, 8, 16, 3, 3, 1, ((0, 2), (2, 0))),      # asymmetric padding
]


@needs_kernels
def test_kernel_builds_and_registers():
  assert cpu_kernels.available()
  lib = cpu_kernels._build()
  assert os.path.exists(lib) and lib.startswith(cpu_kernels._cache_dir())


@needs_kernels
@pytest.mark.parametrize("case", CASES, ids=[f"{c[5]}x{c[6]}s{c[7]}C{c[3]}D{c[4]}" for c in CASES])
def test_weight_gradient_as_accurate_as_xla(case):
  n, h, w, c, d, kh, kw, s, pads = case
  rng = np.random.default_rng(sum(case[:7]))
  x = jnp.asarray(rng.standard_normal((n, h, w, c)), jnp.float32)
  k = jnp.asarray(rng.standard_normal((kh, kw, c, d)) * 0.1, jnp.float32)
  g = jnp.asarray(rng.standard_normal(jax.eval_shape(lambda: _xla(x, k, s, pads)).shape), jnp.float32)
  ours = np.asarray(jax.jit(lambda x_, g_: cpu_kernels.conv_weight_grad(x_, g_, (kh, kw), s,
                                                                       (pads[0][0], pads[1][0])))(x, g))
  xla = np.asarray(jax.vjp(lambda k_: _xla(x, k_, s, pads), k)[1](g)[0])
  exact = _dw_float64(x, g, kh, kw, s, pads)
  assert _rel(xla, exact) < 1e-5                       # the reference itself is sane
  assert _rel(ours, exact) <= 2 * _rel(xla, exact) + 1e-7
  assert _rel(ours, xla) < 1e-5


@needs_kernels
@pytest.mark.parametrize("case", [CASES[0], CASES[1], CASES[2], CASES[5]], ids=["3x3", "3x3s2", "7x3", "1x1"])
def test_conv_vjp_equals_xla(case):
  """conv_general_dilated: XLA's forward bit for bit, gradients to float32 rounding, the kernel in the HLO."""
  n, h, w, c, d, kh, kw, s, pads = case
  rng = np.random.default_rng(7)
  x = jnp.asarray(rng.standard_normal((n, h, w, c)), jnp.float32)
  k = jnp.asarray(rng.standard_normal((kh, kw, c, d)) * 0.1, jnp.float32)
  ours_fn = lambda x_, k_: conv_grad.conv_general_dilated(x_, k_, (s, s), pads, dimension_numbers=NHWC)
  y = ours_fn(x, k)
  np.testing.assert_array_equal(np.asarray(y), np.asarray(_xla(x, k, s, pads)))
  g = jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
  ours = jax.vjp(ours_fn, x, k)[1](g)
  ref = jax.vjp(lambda x_, k_: _xla(x_, k_, s, pads), x, k)[1](g)
  for a, b in zip(ours, ref):
    assert _rel(a, b) < 1e-5
  hlo = jax.jit(lambda x_, k_: jax.vjp(ours_fn, x_, k_)[1](g)).lower(x, k).as_text()
  assert "streammos_conv_weight_grad" in hlo
  if (kh, kw) == (1, 1):
    assert "convolution" not in hlo     # 1x1: dX as a dot too


def test_fallback_without_kernels_is_xla():
  """With the fast gradients off: 3x3 gradients are XLA's bit for bit, 1x1 ones are dots (as before)."""
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((2, 16, 12, 24)), jnp.float32)
  k3 = jnp.asarray(rng.standard_normal((3, 3, 24, 8)) * 0.2, jnp.float32)
  k1 = jnp.asarray(rng.standard_normal((1, 1, 24, 8)) * 0.2, jnp.float32)
  g = jnp.asarray(rng.standard_normal((2, 16, 12, 8)), jnp.float32)
  pads3 = ((1, 1), (1, 1))
  conv_grad.use_fast_gradients(False)
  try:
    ours3 = jax.vjp(lambda x_, k_: conv_grad.conv_general_dilated(x_, k_, (1, 1), pads3, dimension_numbers=NHWC),
                    x, k3)[1](g)
    hlo = jax.jit(lambda x_, k_: jax.vjp(conv_grad.conv1x1, x_, k_)[1](g)).lower(x, k1).as_text()
    ours1 = jax.vjp(conv_grad.conv1x1, x, k1)[1](g)
  finally:
    conv_grad.use_fast_gradients(True)
  ref3 = jax.vjp(lambda x_, k_: _xla(x_, k_, 1, pads3), x, k3)[1](g)
  for a, b in zip(ours3, ref3):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert "streammos_conv_weight_grad" not in hlo and "convolution" not in hlo and "dot_general" in hlo
  ref1 = jax.vjp(lambda x_, k_: _xla(x_, k_, 1, ((0, 0), (0, 0))), x, k1)[1](g)
  for a, b in zip(ours1, ref1):
    assert _rel(a, b) < 1e-5


def test_other_convolutions_keep_xla():
  """Dilated, grouped, unequal-stride or non-float32 convolutions are plain lax calls."""
  x = jnp.ones((1, 8, 8, 4))
  k = jnp.ones((3, 3, 4, 4))
  assert conv_grad.plain_nhwc(x, k, (1, 1), "SAME", None, None, NHWC, 1) == (1, ((1, 1), (1, 1)))
  assert conv_grad.plain_nhwc(x, k, (1, 2), "SAME", None, None, NHWC, 1) is None
  assert conv_grad.plain_nhwc(x, k, (1, 1), "SAME", None, (2, 2), NHWC, 1) is None
  assert conv_grad.plain_nhwc(x, jnp.ones((3, 3, 2, 4)), (1, 1), "SAME", None, None, NHWC, 2) is None
  assert conv_grad.plain_nhwc(x.astype(jnp.bfloat16), k, (1, 1), "SAME", None, None, NHWC, 1) is None
  assert conv_grad.plain_nhwc(x, k, (1, 1), "SAME", None, None, ("NCHW", "OIHW", "NCHW"), 1) is None


@pytest.mark.slow
@needs_kernels
def test_downsample_block_gradients_equal_xla():
  """Through the model's block (3x3 stride 2 + 1x1 + BN + max-pool), against a plain-XLA block."""
  from streammos_jax.model.blocks import DownSample
  rng = np.random.default_rng(3)
  x = jnp.asarray(rng.standard_normal((2, 16, 12, 24)), jnp.float32)
  mod = DownSample(8, 2)
  v = mod.init(jax.random.PRNGKey(0), x, False)
  loss = lambda p, x_: jnp.sum(jnp.sin(mod.apply({**v, "params": p}, x_, False)))
  g_ours = jax.grad(loss, argnums=(0, 1))(v["params"], x)
  orig = conv_grad.conv2d
  conv_grad.conv2d = lambda x_, k_, s, pads: _xla(x_, k_, s, pads)
  try:
    g_ref = jax.grad(loss, argnums=(0, 1))(v["params"], x)
  finally:
    conv_grad.conv2d = orig
  for a, b in zip(jax.tree_util.tree_leaves(g_ours), jax.tree_util.tree_leaves(g_ref)):
    assert _rel(a, b) < 1e-5
  # vmap over the gradient (the kernel's ffi_call runs per element) gives the same per-example answers.
  xs = jnp.stack([x, -x])
  per = jax.vmap(lambda x_: jax.grad(loss)(v["params"], x_))(xs)
  one = jax.grad(loss)(v["params"], -x)
  for a, b in zip(jax.tree_util.tree_leaves(per), jax.tree_util.tree_leaves(one)):
    assert _rel(np.asarray(a)[1], b) < 1e-6


def test_no_compiler_means_xla_gradients(tmp_path):
  """A machine without a working C++ compiler: one warning, and training gradients are XLA's."""
  script = textwrap.dedent("""
      import warnings, jax, jax.numpy as jnp
      from streammos_jax.model import conv_grad, cpu_kernels
      with warnings.catch_warnings(record=True) as w:
          warnings.simplefilter("always")
          ok = cpu_kernels.available()
      x, k = jnp.ones((1, 6, 6, 3)), jnp.ones((3, 3, 3, 2))
      f = lambda k_: conv_grad.conv_general_dilated(x, k_, (1, 1), ((1, 1), (1, 1)),
                                                    dimension_numbers=("NHWC", "HWIO", "NHWC")).sum()
      hlo = jax.jit(jax.grad(f)).lower(k).as_text()
      ref = lambda k_: jax.lax.conv_general_dilated(x, k_, (1, 1), ((1, 1), (1, 1)),
                                                    dimension_numbers=("NHWC", "HWIO", "NHWC")).sum()
      print(ok, len(w), "streammos_conv_weight_grad" in hlo, bool((jax.grad(f)(k) == jax.grad(ref)(k)).all()))
      print(str(w[0].message) if w else "")
  """)
  env = {**os.environ, "CXX": "", "PATH": str(tmp_path), "STREAMMOS_KERNEL_CACHE": str(tmp_path / "c"),
         "PYTHONPATH": REPO_ROOT}
  out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=300)
  assert out.returncode == 0, out.stderr[-2000:]
  first, msg = out.stdout.strip().splitlines()[:2]
  assert first == "False 1 False True", out.stdout
  assert "CPU kernels unavailable" in msg and "no C++ compiler" in msg


@pytest.mark.slow
@pytest.mark.parametrize("case", [(2, 16, 12, 24, 8, 3, 3, 2, ((1, 1), (1, 1))),
                                  (2, 17, 23, 5, 7, 3, 3, 2, ((1, 1), (1, 1))),
                                  (1, 17, 22, 4, 6, 5, 3, 3, ((2, 2), (1, 1))),
                                  (1, 9, 10, 3, 5, 1, 1, 2, ((0, 0), (0, 0))),
                                  (1, 12, 12, 4, 4, 3, 3, 2, ((0, 1), (1, 0)))],
                         ids=["3x3s2", "odd", "5x3s3", "1x1s2", "asym"])
def test_strided_input_gradient_subpixel(case):
  """dX of strided convolutions as per-parity convolutions equals XLA's transposed convolution."""
  n, h, w, c, d, kh, kw, s, pads = case
  rng = np.random.default_rng(11)
  x = jnp.asarray(rng.standard_normal((n, h, w, c)), jnp.float32)
  k = jnp.asarray(rng.standard_normal((kh, kw, c, d)) * 0.1, jnp.float32)
  g = jnp.asarray(rng.standard_normal(jax.eval_shape(lambda: _xla(x, k, s, pads)).shape), jnp.float32)
  ours = conv_grad.input_grad_subpixel(g, k, s, pads, (h, w))
  ref = jax.vjp(lambda x_: _xla(x_, k, s, pads), x)[1](g)[0]
  assert _rel(ours, ref) < 1e-5
  via_vjp = jax.vjp(lambda x_: conv_grad.conv2d(x_, k, s, pads), x)[1](g)[0]
  np.testing.assert_array_equal(np.asarray(via_vjp), np.asarray(jax.jit(
      lambda g_, k_: conv_grad.input_grad_subpixel(g_, k_, s, pads, (h, w)))(g, k)))


@pytest.mark.slow
@needs_kernels
def test_builds_from_an_empty_cache(tmp_path):
  """A fresh machine: the library is compiled into an empty cache folder, and found there next time."""
  script = textwrap.dedent("""
      import os, sys
      from streammos_jax.model import cpu_kernels
      print(cpu_kernels.available(), sorted(os.listdir(sys.argv[1])))
  """)
  env = {**os.environ, "STREAMMOS_KERNEL_CACHE": str(tmp_path), "PYTHONPATH": REPO_ROOT}
  runs = [subprocess.run([sys.executable, "-c", script, str(tmp_path)], capture_output=True, text=True,
                         env=env, timeout=300) for _ in range(2)]
  for r in runs:
    assert r.returncode == 0, r.stderr[-2000:]
  first, second = (r.stdout.strip() for r in runs)
  assert first == second and first.startswith("True ['cpu_kernels_") and first.count(".so") == 1, (first, second)
