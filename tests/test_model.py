"""The StreamMOS network: size, streaming equivalence, compile-once, gradients, switches."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import streammos_v, tiny
from streammos_jax.model import (abstract_variables, count_params, init_variables,
                                 initial_memory, stream_scan, stream_step)
from streammos_jax.model.dummy import random_window
from streammos_jax.model.streammos import scan_key

B, T = 2, 2
TRACES = {"eval_step": 0}


def _tiny(**model):
  c = tiny.get_config()
  c.model.head2 = True
  for k, v in model.items():
    c.model[k] = v
  return c


CFG = _tiny()


@jax.jit
def _eval_step(params, bs, mem, window):
  TRACES["eval_step"] += 1
  return stream_step(CFG, params, bs, mem, window, False, None)


@jax.jit
def _train_step(params, bs, mem, window, rng):
  return stream_step(CFG, params, bs, mem, window, True, rng)


@functools.partial(jax.jit, static_argnums=(4,))
def _scan(params, bs, mem, windows, train, rng):
  return stream_scan(CFG, params, bs, mem, windows, train, rng)


@jax.jit
def _loss_and_grad(params, bs, window, rng, wts):
  def loss(p):
    mem = initial_memory(p, CFG, B)
    out, mem, _ = stream_step(CFG, p, bs, mem, window, True, rng)
    l = sum(jnp.sum(out[k] * wts[k]) for k in ("motion_BxPx3", "movable_BxPx3", "aux_Bx3xHxWx3"))
    return l + jnp.sum(mem * wts["mem"])
  return jax.value_and_grad(loss)(params)


@pytest.fixture(scope="module")
def setup():
  windows = random_window(CFG, B, CFG.data.points_per_frame, seed=0, num_windows=T)
  first = {"feats_BxFxPx7": windows["feats_BxTxFxPx7"][:, 0],
           "valid_BxFxP": windows["valid_BxTxFxP"][:, 0]}
  v = init_variables(CFG, jax.random.PRNGKey(0), first)
  return v, windows


def _window(windows, t):
  return {"feats_BxFxPx7": windows["feats_BxTxFxPx7"][:, t],
          "valid_BxFxP": windows["valid_BxTxFxP"][:, t]}


def _close(a, b, tol=2e-4):
  jax.tree_util.tree_map(lambda x, y: np.testing.assert_allclose(
      np.asarray(x), np.asarray(y), rtol=tol, atol=tol), a, b)


def test_param_count_paper():
  c = streammos_v.get_config()
  n1 = count_params(abstract_variables(c)["params"])
  c.model.head2 = True
  n2 = count_params(abstract_variables(c)["params"])
  print(f"\nparams stage 1: {n1:,}  with head 2: {n2:,}  (head 2: {n2 - n1:,})")
  assert abs(n1 - 3.9e6) / 3.9e6 < 0.03
  assert 20_000 < n2 - n1 < 30_000


def test_outputs_contract(setup):
  v, windows = setup
  mem = initial_memory(v["params"], CFG, B)
  s2 = CFG.grid.bev_size // 2
  assert mem.shape == (B, (CFG.grid.bev_size // 8) ** 2, CFG.model.widths[2])
  out, new_mem, bs = _eval_step(v["params"], v["batch_stats"], mem, _window(windows, 0))
  p = CFG.data.points_per_frame
  assert out["motion_BxPx3"].shape == (B, p, 3) and out["movable_BxPx3"].shape == (B, p, 3)
  assert out["aux_Bx3xHxWx3"].shape == (B, 3, s2, s2, 3)
  cell = np.asarray(out["aux_cell_BxP"])
  assert cell.dtype == np.int32 and new_mem.shape == mem.shape
  valid0 = windows["valid_BxTxFxP"][:, 0, 0]
  assert (cell[~valid0] == -1).all() and (cell[valid0] >= 0).all() and cell.max() < s2 * s2
  assert np.isfinite(np.asarray(out["motion_BxPx3"])).all()


@pytest.mark.slow
def test_scan_equals_steps(setup):
  v, windows = setup
  params, bs0 = v["params"], v["batch_stats"]
  mem0 = initial_memory(params, CFG, B)
  rng = jax.random.PRNGKey(7)
  # Eval mode.
  outs, mem = [], mem0
  for t in range(T):
    o, mem, _ = _eval_step(params, bs0, mem, _window(windows, t))
    outs.append(o)
  so, smem, sbs = _scan(params, bs0, mem0, windows, False, rng)
  _close({scan_key(k): np.stack([o[k] for o in outs], 1) for k in outs[0]}, so)
  _close(mem, smem)
  # Train mode, batch statistics threaded through the windows.
  outs, mem, bs = [], mem0, bs0
  for t in range(T):
    o, mem, bs = _train_step(params, bs, mem, _window(windows, t), jax.random.fold_in(rng, t))
    outs.append(o)
  so, smem, sbs = _scan(params, bs0, mem0, windows, True, rng)
  _close({scan_key(k): np.stack([o[k] for o in outs], 1) for k in outs[0]}, so)
  _close(mem, smem)
  _close(bs, sbs)
  assert not np.allclose(np.asarray(jax.tree_util.tree_leaves(bs)[0]),
                         np.asarray(jax.tree_util.tree_leaves(bs0)[0]))


@pytest.mark.slow
def test_training_scan_is_unrolled_for_every_run_length(setup):
  """Training lowers to straight-line code for T = 1 too (a length-1 lax.scan with unroll=True is
  a rolled while loop, whose backward is ~10x slower on XLA:CPU), and T = 1 equals one step."""
  v, windows = setup
  params, bs0 = v["params"], v["batch_stats"]
  mem0 = initial_memory(params, CFG, B)
  rng = jax.random.PRNGKey(3)
  w1 = {k: x[:, :1] for k, x in windows.items()}

  def loops(fn) -> int:   # while loops in the lowered program (the RNG has some of its own)
    return jax.jit(fn).lower(params).as_text().count("stablehlo.while")

  step_loops = loops(lambda p: stream_step(CFG, p, bs0, mem0, _window(windows, 0), True,
                                           jax.random.fold_in(rng, 0)))
  assert loops(lambda p: stream_scan(CFG, p, bs0, mem0, w1, True, rng)) == step_loops
  so, smem, sbs = _scan(params, bs0, mem0, w1, True, rng)
  o, mem, bs = _train_step(params, bs0, mem0, _window(windows, 0), jax.random.fold_in(rng, 0))
  _close({scan_key(k): np.asarray(x)[:, None] for k, x in o.items()}, so)
  _close(mem, smem)
  _close(bs, sbs)


def test_compiles_once_and_eval_160k(setup):
  v, windows = setup
  mem = initial_memory(v["params"], CFG, B)
  _eval_step(v["params"], v["batch_stats"], mem, _window(windows, 0))
  n = TRACES["eval_step"]
  _eval_step(v["params"], v["batch_stats"], mem * 0.5, _window(windows, 1))
  assert TRACES["eval_step"] == n                      # same shapes: no retrace
  big = random_window(CFG, 1, 160_000, seed=3, valid_fraction=0.7)
  out, m1, _ = _eval_step(v["params"], v["batch_stats"], mem[:1], big)
  assert TRACES["eval_step"] == n + 1
  assert out["motion_BxPx3"].shape == (1, 160_000, 3)
  assert np.isfinite(np.asarray(out["motion_BxPx3"])).all()


@pytest.mark.slow
def test_gradients_finite_and_nonzero(setup):
  v, windows = setup
  rs = np.random.RandomState(1)
  p, s2, sm = CFG.data.points_per_frame, CFG.grid.bev_size // 2, CFG.grid.bev_size // 8
  wts = {"motion_BxPx3": rs.normal(size=(B, p, 3)),
         "movable_BxPx3": rs.normal(size=(B, p, 3)),
         "aux_Bx3xHxWx3": rs.normal(size=(B, 3, s2, s2, 3)),
         "mem": rs.normal(size=(B, sm * sm, CFG.model.widths[2]))}
  wts = {k: jnp.asarray(x, jnp.float32) for k, x in wts.items()}
  l, g = _loss_and_grad(v["params"], v["batch_stats"], _window(windows, 0),
                        jax.random.PRNGKey(3), wts)
  assert np.isfinite(float(l))
  flat = jax.tree_util.tree_flatten_with_path(g)[0]
  bad = [jax.tree_util.keystr(k) for k, x in flat
         if not np.isfinite(np.asarray(x)).all() or not np.any(np.asarray(x) != 0)]
  assert not bad, f"zero or non-finite gradients: {bad}"
  assert "movable_head" in g


@pytest.mark.slow
def test_none_fusion_memory_gradient_is_zero():
  c = _tiny(fusion="none", head2=False)
  w = random_window(c, 1, 256, seed=5)
  v = init_variables(c, jax.random.PRNGKey(0), w)
  mem = initial_memory(v["params"], c, 1)

  def f(m):
    out, new_mem, _ = stream_step(c, v["params"], v["batch_stats"], m, w, False, None)
    return jnp.sum(out["motion_BxPx3"]) + jnp.sum(new_mem ** 2)

  g = jax.jit(jax.grad(f))(mem)
  assert g.shape == mem.shape
  np.testing.assert_array_equal(np.asarray(g), 0.0)


@pytest.mark.parametrize("change", [
    dict(fusion="add", views="rv", acb=False, frames=1),
    dict(fusion="concat", views="bev", head2=False, frames=5),
    dict(fusion="cross_attn", views="parallel", bev=32, rv=(8, 128)),
    dict(fusion="none", views="series")])
def test_ablation_switches_trace(change):
  """Every switch traces with the right output shapes (jax.eval_shape: no compile)."""
  change = dict(change)
  frames = change.pop("frames", None)
  bev, rv = change.pop("bev", None), change.pop("rv", None)
  c = _tiny(**change)
  if frames:
    c.data.num_past_frames = frames - 1
  if bev:
    c.grid.bev_size = bev
  if rv:
    c.sensor.rv_height, c.sensor.rv_width = rv
  w = random_window(c, B, 128, num_windows=T)
  var = abstract_variables(c)
  mem = jax.eval_shape(lambda p: initial_memory(p, c, B), var["params"])
  out, m, bs = jax.eval_shape(
      lambda p, b, mm, ww: stream_scan(c, p, b, mm, ww, True, jax.random.PRNGKey(0)),
      var["params"], var["batch_stats"], mem, w)
  s = c.grid.bev_size
  assert out["motion_BxTxPx3"].shape == (B, T, 128, 3)
  assert out["aux_BxTx3xHxWx3"].shape == (B, T, 3, s // 2, s // 2, 3)
  assert out["aux_cell_BxTxP"].shape == (B, T, 128)
  assert ("movable_BxTxPx3" in out) == c.model.head2
  assert m.shape == mem.shape == (B, (s // 8) ** 2, c.model.widths[2])
