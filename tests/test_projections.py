import pytest
"""Projections and resize against straightforward NumPy loops (SPEC 3, 5)."""
import math

import jax.numpy as jnp
import numpy as np

from configs import streammos_v
from streammos_jax.model.projections import (bev_coords, bilinear_gather, cell_index,
                                             rv_coords, scatter_max, scatter_to_grid,
                                             gather_from_grid)
from streammos_jax.model.resize import resize_align_corners


def _np_scatter_max(f, rows, cols, valid, h, w):
  out = np.full((h, w, f.shape[1]), -np.inf, np.float64)
  for p in range(f.shape[0]):
    i, j = int(math.floor(rows[p])), int(math.floor(cols[p]))
    if valid[p] and 0 <= i < h and 0 <= j < w:
      out[i, j] = np.maximum(out[i, j], f[p])
  out[np.isneginf(out)] = 0.0
  return out


def _np_bilinear(g, rows, cols):
  h, w, c = g.shape
  out = np.zeros((rows.shape[0], c), np.float64)
  for p in range(rows.shape[0]):
    u, v = rows[p] - 0.5, cols[p] - 0.5
    i0, j0 = int(math.floor(u)), int(math.floor(v))
    for i in (i0, i0 + 1):
      for j in (j0, j0 + 1):
        if 0 <= i < h and 0 <= j < w:
          out[p] += (1 - abs(u - i)) * (1 - abs(v - j)) * g[i, j]
  return out


def _points(rs, n, h, w):
  # Includes points outside the grid (negative and beyond) and duplicates in a few cells.
  rows = rs.uniform(-2.0, h + 2.0, n)
  cols = rs.uniform(-2.0, w + 2.0, n)
  rows[: n // 4] = rs.randint(0, 3, n // 4) + 0.3    # crowd a few cells
  cols[: n // 4] = rs.randint(0, 3, n // 4) + 0.6
  valid = rs.uniform(size=n) < 0.8
  return rows, cols, valid


def test_scatter_max_matches_loop():
  rs = np.random.RandomState(0)
  h, w, c, n = 7, 9, 5, 600
  rows, cols, valid = _points(rs, n, h, w)
  f = rs.normal(size=(n, c)).astype(np.float32) - 2.0     # mostly negative features
  f[~valid] = 1e6                                        # padding must not leak in
  coords = jnp.asarray(np.stack([rows, cols], -1), jnp.float32)
  cell = cell_index(coords, jnp.asarray(valid), h, w)
  got = scatter_max(jnp.asarray(f), cell, jnp.asarray(valid), h * w).reshape(h, w, c)
  want = _np_scatter_max(f, rows, cols, valid, h, w)
  np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=0)
  assert (np.asarray(got) == 0).all(axis=-1).any()        # some empty cells stay 0
  # Batched version with per-item offsets equals per-item scatters.
  f2 = np.stack([f, f[::-1]]); c2 = np.stack([np.asarray(coords), np.asarray(coords)[::-1]])
  v2 = np.stack([valid, valid[::-1]])
  got2 = scatter_to_grid(jnp.asarray(f2), jnp.asarray(c2), jnp.asarray(v2), h, w)
  np.testing.assert_array_equal(np.asarray(got2[1]),
                                _np_scatter_max(f2[1], c2[1, :, 0], c2[1, :, 1], v2[1], h, w))


def test_bilinear_gather_matches_loop():
  rs = np.random.RandomState(1)
  h, w, c, n = 6, 8, 3, 500
  rows, cols, _ = _points(rs, n, h, w)
  rows[:4] = [0.0, 0.5, h - 0.5, h + 0.7]               # borders, exact centres, outside
  cols[:4] = [0.0, 0.5, w - 0.5, 3.0]
  g = rs.normal(size=(h, w, c)).astype(np.float32)
  got = bilinear_gather(jnp.asarray(g), jnp.asarray(np.stack([rows, cols], -1), jnp.float32))
  np.testing.assert_allclose(np.asarray(got), _np_bilinear(g, rows, cols), atol=1e-5)
  np.testing.assert_allclose(np.asarray(got[1]), g[0, 0], atol=1e-6)   # centre -> cell value
  np.testing.assert_allclose(np.asarray(got[3]), 0.0)                   # far outside -> 0
  gb = gather_from_grid(jnp.asarray(g)[None], jnp.asarray(np.stack([rows, cols], -1))[None])
  np.testing.assert_allclose(np.asarray(gb[0]), np.asarray(got), atol=1e-6)


def test_coordinate_functions():
  c = streammos_v.get_config()
  rs = np.random.RandomState(2)
  xyz = rs.uniform(-60, 60, (200, 3)).astype(np.float32)
  xyz[:, 2] = rs.uniform(-5, 3, 200)
  bev = np.asarray(bev_coords(jnp.asarray(xyz), c.grid, 512))
  np.testing.assert_allclose(bev[:, 0], (xyz[:, 0] + 50) / 100 * 512, rtol=1e-5, atol=1e-3)
  np.testing.assert_allclose(bev[:, 1], (xyz[:, 1] + 50) / 100 * 512, rtol=1e-5, atol=1e-3)
  rv = np.asarray(rv_coords(jnp.asarray(xyz), c.sensor, 64, 2048))
  for p in range(20):
    x, y, z = map(float, xyz[p])
    r = math.sqrt(x * x + y * y + z * z)
    row = (math.radians(3.0) - math.asin(z / r)) / (math.radians(28.0) / 64)
    col = (math.pi - math.atan2(x, y)) / (2 * math.pi / 2048)
    np.testing.assert_allclose(rv[p], [row, col], rtol=1e-4, atol=2e-3)
  # A narrow-FOV sensor is only config.
  c.sensor.fov_up_deg, c.sensor.fov_down_deg = 12.0, -12.0
  rv2 = np.asarray(rv_coords(jnp.asarray([[10.0, 0.0, 0.0]]), c.sensor, 40, 100))
  np.testing.assert_allclose(rv2[0, 0], 20.0, atol=1e-4)


def _np_resize_ac(x, ho, wo):
  b, h, w, c = x.shape
  out = np.zeros((b, ho, wo, c))
  for i in range(ho):
    for j in range(wo):
      u = i * (h - 1) / (ho - 1)
      v = j * (w - 1) / (wo - 1)
      i0, j0 = min(int(u), h - 1), min(int(v), w - 1)
      i1, j1 = min(i0 + 1, h - 1), min(j0 + 1, w - 1)
      a, bb = u - i0, v - j0
      out[:, i, j] = ((1 - a) * (1 - bb) * x[:, i0, j0] + (1 - a) * bb * x[:, i0, j1]
                      + a * (1 - bb) * x[:, i1, j0] + a * bb * x[:, i1, j1])
  return out


def test_resize_align_corners():
  rs = np.random.RandomState(3)
  x = rs.normal(size=(2, 5, 7, 3)).astype(np.float32)
  got = np.asarray(resize_align_corners(jnp.asarray(x), 17, 25))
  np.testing.assert_allclose(got, _np_resize_ac(x, 17, 25), atol=1e-5)
  np.testing.assert_allclose(got[:, [0, -1]][:, :, [0, -1]], x[:, [0, -1]][:, :, [0, -1]],
                             atol=1e-6)   # corners aligned
  got4 = np.asarray(resize_align_corners(jnp.asarray(x[:, :4, :4]), 16, 16))
  np.testing.assert_allclose(got4, _np_resize_ac(x[:, :4, :4], 16, 16), atol=1e-5)


def test_tie_rules_known_answer():
  """'all' gives every point at its cell's maximum the whole cell gradient (the authors'
  VoxelMaxPool), 'split' shares it evenly (JAX's); points below the maximum, dropped points and
  empty cells get nothing. Both in the one-map and the per-frame scatter."""
  import jax
  from streammos_jax.model.projections import scatter_frames_to_grid
  # 1 x 1 frame x 5 points x 1 channel on a 2 x 2 grid: cell (0, 0) holds 2.0 twice and 1.0,
  # cell (1, 1) holds 3.0 alone, the last point is outside the grid.
  f = jnp.asarray([2.0, 2.0, 1.0, 3.0, 5.0]).reshape(1, 1, 5, 1)
  coords = jnp.asarray([[0.2, 0.3], [0.7, 0.1], [0.5, 0.5], [1.5, 1.2], [2.5, 0.5]]
                       ).reshape(1, 1, 5, 2)
  valid = jnp.ones((1, 1, 5), bool)
  g = jnp.asarray([[10.0, 0.0], [0.0, 7.0]]).reshape(1, 2, 2, 1)
  want = {"all": [10.0, 10.0, 0.0, 7.0, 0.0], "split": [5.0, 5.0, 0.0, 7.0, 0.0]}
  for ties, expect in want.items():
    for name, fn in [("frames", lambda x: scatter_frames_to_grid(x, coords, valid, 2, 2, "trunc", ties)),
                     ("grid", lambda x: scatter_to_grid(x[:, 0], coords[:, 0], valid[:, 0], 2, 2,
                                                        "trunc", ties))]:
      out, vjp = jax.vjp(fn, f)
      np.testing.assert_array_equal(np.asarray(out).reshape(-1), [2.0, 0.0, 0.0, 3.0])
      np.testing.assert_allclose(np.asarray(vjp(g.astype(out.dtype))[0]).reshape(-1), expect,
                                 err_msg=f"{ties} {name}")
      grad_jit = jax.jit(lambda x: vjp(g)[0])(f)
      np.testing.assert_allclose(np.asarray(grad_jit).reshape(-1), expect)


@pytest.mark.slow
def test_scatter_gradient_under_jit_behind_batch_norm():
  """The scatter's gradient inside one jitted program whose features come from BN + ReLU (the
  point encoder) equals the chain rule through the features computed apart. XLA:CPU recomputes
  that cheap producer in more than one fusion, and the copies can differ in the last bit; a tie
  rule that compares a recomputed copy with the scatter's maximum then drops points (projections.py,
  "One copy of the features": once about 80 % of the point encoder's gradient in the paper step)."""
  import jax
  from streammos_jax.model.blocks import PointEncoder
  from streammos_jax.model.projections import scatter_frames_to_grid
  rs = np.random.RandomState(0)
  n, size = 6000, 256
  xyz = rs.uniform(-50, 50, (1, 3, n, 3)).astype(np.float32)
  xyz[..., 2] = rs.uniform(-4, 2, (1, 3, n))
  feats = jnp.asarray(np.concatenate([xyz, rs.uniform(0, 1, (1, 3, n, 4))], -1).astype(np.float32))
  coords = (feats[..., :2] + 50.0) / 100.0 * size
  valid = jnp.ones((1, 3, n), bool)
  enc = PointEncoder(64)
  v = enc.init(jax.random.PRNGKey(0), feats, valid, False)
  r = jax.random.normal(jax.random.PRNGKey(1), (1, size, size, 3 * 64))

  def encode(params):
    return enc.apply({"params": params, "batch_stats": v["batch_stats"]}, feats, valid, True,
                     mutable=["batch_stats"])[0]

  for ties in ("all", "split"):
    scatter = lambda x: jnp.sum(scatter_frames_to_grid(x, coords, valid, size, size, "trunc", ties) * r)
    fused = jax.jit(jax.grad(lambda p: scatter(encode(p))))(v["params"])
    x, pull = jax.vjp(jax.jit(encode), v["params"])
    apart = pull(jax.grad(scatter)(x))[0]
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(fused), jax.tree_util.tree_leaves(apart)):
      if "BatchNorm_0" in jax.tree_util.keystr(path) and "bias" in jax.tree_util.keystr(path):
        continue   # exactly zero in exact arithmetic (the next BN removes a constant shift)
      err = float(jnp.linalg.norm(a - b) / jnp.linalg.norm(b))
      assert err < 2e-3, (ties, jax.tree_util.keystr(path), err)   # the bug: 0.2-0.6
