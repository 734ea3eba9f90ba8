"""Deformable attention sampler against a loop-by-loop reference (SPEC 4)."""
import math

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.model.deform_attn import (DeformAttn, deform_sample, pixel_centres,
                                             radial_offset_bias)


def _np_deform(value, loc, attn):
  b, h, w, nl, d = value.shape
  _, q, _, nk, _ = loc.shape
  out = np.zeros((b, q, nl, d))
  for bi in range(b):
    for qi in range(q):
      for l in range(nl):
        for k in range(nk):
          u, v = loc[bi, qi, l, k] - 0.5
          i0, j0 = math.floor(u), math.floor(v)
          s = np.zeros(d)
          for i in (i0, i0 + 1):
            for j in (j0, j0 + 1):
              if 0 <= i < h and 0 <= j < w:
                s += (1 - abs(u - i)) * (1 - abs(v - j)) * value[bi, i, j, l]
          out[bi, qi, l] += attn[bi, qi, l, k] * s
  return out


def test_deform_sample_matches_loop():
  rs = np.random.RandomState(0)
  b, h, w, nl, d, q, nk = 2, 5, 6, 3, 4, 7, 4
  value = rs.normal(size=(b, h, w, nl, d)).astype(np.float32)
  loc = rs.uniform(-1.5, 7.5, (b, q, nl, nk, 2)).astype(np.float32)   # some outside
  attn = rs.uniform(size=(b, q, nl, nk)).astype(np.float32)
  got = deform_sample(jnp.asarray(value), jnp.asarray(loc), jnp.asarray(attn))
  np.testing.assert_allclose(np.asarray(got), _np_deform(value, loc, attn), atol=1e-5)


def test_radial_bias_and_init():
  bias = radial_offset_bias(4, 4).reshape(4, 4, 2)
  np.testing.assert_allclose(bias[0, :, :], [[0, 1], [0, 2], [0, 3], [0, 4]], atol=1e-6)
  np.testing.assert_allclose(bias[1, 0], [1, 0], atol=1e-6)
  assert np.allclose(np.abs(bias[:, 0]).max(-1), 1.0)
  mod = DeformAttn(4, 4)
  b, h, w, c = 1, 4, 4, 8
  ref = pixel_centres(h, w)[None]
  qry = jax.random.normal(jax.random.PRNGKey(0), (b, h * w, c))
  val = jax.random.normal(jax.random.PRNGKey(1), (b, h, w, c))
  params = mod.init(jax.random.key(2, impl="unsafe_rbg"), qry, ref, val)["params"]
  np.testing.assert_array_equal(params["sampling_offsets"]["kernel"], 0.0)
  np.testing.assert_array_equal(params["attention_weights"]["kernel"], 0.0)
  np.testing.assert_array_equal(params["attention_weights"]["bias"], 0.0)
  out = mod.apply({"params": params}, qry, ref, val)
  assert out.shape == (b, h * w, c) and np.isfinite(np.asarray(out)).all()
  # At init the sampling does not depend on the query (zero offset / weight kernels).
  out2 = mod.apply({"params": params}, qry * 3.0, ref, val)
  np.testing.assert_allclose(np.asarray(out), np.asarray(out2), atol=1e-5)
