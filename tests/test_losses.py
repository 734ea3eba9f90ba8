"""Losses vs brute-force NumPy references on small inputs; gradients; padding invariance."""
import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from streammos_jax.training import losses


def _softmax(x):
  e = np.exp(x - x.max(axis=-1, keepdims=True))
  return e / e.sum(axis=-1, keepdims=True)


def _ce_np(logits, labels):
  p = _softmax(logits.astype(np.float64))
  return -np.log(p[np.arange(len(labels)), labels])


def _ohem_np(logits, labels, top=0.2, weight=4.0):
  """Released CE_OHEM on the valid points only: CE(ignore 0) mean over all + top-k mean."""
  ce = np.where(labels != 0, _ce_np(logits, labels), 0.0)
  k = max(int(top * len(ce)), 1)
  return ce.mean() + weight * np.sort(ce)[::-1][:k].mean()


def _lovasz_np(probs, labels, ignore=0):
  """Berman et al. lovasz_softmax_flat, classes='present', after dropping ignored points."""
  keep = labels != ignore
  probs, labels = probs[keep].astype(np.float64), labels[keep]
  if len(labels) == 0:
    return 0.0
  out = []
  for c in range(probs.shape[1]):
    fg = (labels == c).astype(np.float64)
    if fg.sum() == 0:
      continue
    errors = np.abs(fg - probs[:, c])
    perm = np.argsort(-errors, kind="stable")
    e, g = errors[perm], fg[perm]
    gts = g.sum()
    inter = gts - np.cumsum(g)
    union = gts + np.cumsum(1 - g)
    jac = 1.0 - inter / union
    jac[1:] = jac[1:] - jac[:-1]
    out.append(np.dot(e, jac))
  return float(np.mean(out)) if out else 0.0


def _case(seed, p=57, pad=23):
  rng = np.random.default_rng(seed)
  logits = rng.normal(size=(p, 3)).astype(np.float32) * 2
  labels = rng.integers(0, 3, size=p).astype(np.int32)
  pad_logits = rng.normal(size=(pad, 3)).astype(np.float32) * 5
  pad_labels = rng.integers(0, 3, size=pad).astype(np.int32)
  # Interleave padding with the real points.
  order = rng.permutation(p + pad)
  all_logits = np.concatenate([logits, pad_logits])[order]
  all_labels = np.concatenate([labels, pad_labels])[order]
  valid = np.concatenate([np.ones(p, bool), np.zeros(pad, bool)])[order]
  return logits, labels, all_logits, all_labels, valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ohem_matches_numpy_and_is_padding_invariant(seed):
  logits, labels, pl, plab, valid = _case(seed)
  ref = _ohem_np(logits, labels)
  got = losses.ohem_ce(jnp.asarray(logits), jnp.asarray(labels), jnp.ones(len(labels), bool))
  got_pad = jax.jit(losses.ohem_ce)(jnp.asarray(pl), jnp.asarray(plab), jnp.asarray(valid))
  np.testing.assert_allclose(float(got), ref, rtol=1e-5)
  np.testing.assert_allclose(float(got_pad), ref, rtol=1e-5)


def test_ohem_top_fraction_counts_ignored_points():
  # 10 valid points, 8 of them ignored: k = 2 picks the two real CE values.
  logits = np.zeros((12, 3), np.float32)
  labels = np.array([1, 2] + [0] * 10, np.int32)
  valid = np.array([True] * 10 + [False] * 2)
  got = float(losses.ohem_ce(logits, labels, valid, top=0.2, weight=4.0))
  ce = math.log(3.0)
  np.testing.assert_allclose(got, 2 * ce / 10 + 4.0 * ce, rtol=1e-6)
  # No valid point: zero, not NaN.
  assert float(losses.ohem_ce(logits, labels, np.zeros(12, bool))) == 0.0


def test_weighted_ce_matches_numpy():
  logits, labels, pl, plab, valid = _case(3)
  freq = np.array([0.1, 0.85, 0.05])
  w = np.asarray(losses.class_weights_from_frequency(freq))
  np.testing.assert_allclose(w, [0.0, 1 / 0.851, 1 / 0.051], rtol=1e-6)
  ce = _ce_np(logits, labels)
  ref = np.sum(w[labels] * ce) / np.sum(w[labels])
  got = losses.weighted_ce(jnp.asarray(pl), jnp.asarray(plab), jnp.asarray(valid), w)
  np.testing.assert_allclose(float(got), ref, rtol=1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lovasz_matches_berman_on_valid_points(seed):
  logits, labels, pl, plab, valid = _case(seed)
  if seed == 3:  # a class absent among the kept points
    labels = np.where(labels == 2, 1, labels)
    plab = np.where(valid & (plab == 2), 1, plab)
  ref = _lovasz_np(_softmax(logits.astype(np.float64)), labels)
  probs = jax.nn.softmax(jnp.asarray(pl), axis=-1)
  got = jax.jit(losses.lovasz_softmax)(probs, jnp.asarray(plab), jnp.asarray(valid))
  np.testing.assert_allclose(float(got), ref, rtol=1e-5, atol=1e-7)


def test_lovasz_with_exact_zero_errors_and_all_ignored():
  # Perfect one-hot predictions: real errors of exactly 0 tie with the masked points.
  labels = np.array([1, 2, 1, 0, 2, 1], np.int32)
  probs = np.eye(3, dtype=np.float32)[labels]
  probs[0] = [0.1, 0.3, 0.6]
  valid = np.array([True, True, True, True, True, False])
  ref = _lovasz_np(probs[valid].astype(np.float64), labels[valid])
  got = losses.lovasz_softmax(probs, labels, valid)
  np.testing.assert_allclose(float(got), ref, rtol=1e-6)
  assert float(losses.lovasz_softmax(probs, np.zeros(6, np.int32), valid)) == 0.0


def test_bev_target_matches_loop():
  rng = np.random.default_rng(0)
  p, cells = 200, 17
  labels = rng.integers(0, 3, size=p).astype(np.int32)
  cell = rng.integers(-1, cells, size=p).astype(np.int32)
  ref = np.zeros(cells, np.int32)
  for l, c in zip(labels, cell):
    if c >= 0:
      ref[c] = max(ref[c], l)
  got = np.asarray(jax.jit(losses.bev_target, static_argnums=2)(labels, cell, cells))
  np.testing.assert_array_equal(got, ref)
  # -1 must not wrap to the last cell.
  got = np.asarray(losses.bev_target(np.array([2, 1]), np.array([-1, 0]), 3))
  np.testing.assert_array_equal(got, [1, 0, 0])


def _cfg(loss="ohem"):
  c = ml_collections.ConfigDict()
  c.loss = loss
  c.lovasz_weight = 3.0
  c.ohem_top = 0.2
  c.ohem_weight = 4.0
  c.aux_weight = 1.0 / 3.0
  return c


def _stage1_inputs(seed, b=2, p=40, h=4, w=5, pad=0):
  rng = np.random.default_rng(seed)
  outputs = {"motion_BxPx3": rng.normal(size=(b, p, 3)).astype(np.float32),
             "aux_Bx3xHxWx3": rng.normal(size=(b, 3, h, w, 3)).astype(np.float32),
             "aux_cell_BxP": rng.integers(0, h * w, size=(b, p)).astype(np.int32)}
  batch = {"mos_BxP": rng.integers(0, 3, size=(b, p)).astype(np.int32),
           "valid_BxFxP": np.ones((b, 3, p), bool)}
  return outputs, batch


@pytest.mark.parametrize("loss", ["ohem", "weighted_ce"])
def test_stage1_loss_composition_and_gradients(loss):
  cfg = _cfg(loss)
  outputs, batch = _stage1_inputs(0)
  b, p, _ = outputs["motion_BxPx3"].shape
  h, w = outputs["aux_Bx3xHxWx3"].shape[2:4]
  total, parts = jax.jit(lambda o, bt: losses.stage1_loss(o, bt, cfg))(outputs, batch)
  # Reference composition in NumPy (OHEM case) from the per-part references.
  lab = batch["mos_BxP"].reshape(-1)
  if loss == "ohem":
    ref_pt = _ohem_np(outputs["motion_BxPx3"].reshape(-1, 3), lab) + 3.0 * _lovasz_np(
        _softmax(outputs["motion_BxPx3"].reshape(-1, 3).astype(np.float64)), lab)
    np.testing.assert_allclose(float(parts["point"]), ref_pt, rtol=1e-5)
    aux_ref = 0.0
    for i in range(3):
      tgt = np.zeros((b, h * w), np.int64)
      for bi in range(b):
        for l, c in zip(batch["mos_BxP"][bi], outputs["aux_cell_BxP"][bi]):
          tgt[bi, c] = max(tgt[bi, c], l)
      lg = outputs["aux_Bx3xHxWx3"][:, i].reshape(-1, 3)
      aux_ref += _ohem_np(lg, tgt.reshape(-1)) + 3.0 * _lovasz_np(_softmax(lg.astype(np.float64)), tgt.reshape(-1))
    np.testing.assert_allclose(float(parts["aux"]), aux_ref, rtol=1e-5)
  np.testing.assert_allclose(float(total), float(parts["point"]) + float(parts["aux"]) / 3.0, rtol=1e-6)
  cell = outputs["aux_cell_BxP"]
  floats = {k: jnp.asarray(v) for k, v in outputs.items() if k != "aux_cell_BxP"}
  grads = jax.jit(jax.grad(lambda o: losses.stage1_loss({**o, "aux_cell_BxP": cell}, batch, cfg)[0]))(floats)
  for k in ("motion_BxPx3", "aux_Bx3xHxWx3"):
    g = np.asarray(grads[k])
    assert np.all(np.isfinite(g)) and np.any(g != 0), k


def test_stage1_loss_padding_invariance():
  cfg = _cfg()
  outputs, batch = _stage1_inputs(1, b=1, p=30)
  fn = jax.jit(lambda o, bt: losses.stage1_loss(o, bt, cfg)[0])
  ref = fn(outputs, batch)
  rng = np.random.default_rng(5)
  pad = 11
  o2 = dict(outputs)
  o2["motion_BxPx3"] = np.concatenate([outputs["motion_BxPx3"], rng.normal(size=(1, pad, 3)).astype(np.float32) * 9], 1)
  o2["aux_cell_BxP"] = np.concatenate([outputs["aux_cell_BxP"], rng.integers(0, 20, size=(1, pad)).astype(np.int32)], 1)
  b2 = {"mos_BxP": np.concatenate([batch["mos_BxP"], np.full((1, pad), 2, np.int32)], 1),
        "valid_BxFxP": np.concatenate([batch["valid_BxFxP"], np.zeros((1, 3, pad), bool)], 2)}
  got = fn(o2, b2)
  np.testing.assert_allclose(float(got), float(ref), rtol=1e-6)


def test_stage2_loss_and_gradient_finite_on_degenerate_input():
  cfg = _cfg()
  rng = np.random.default_rng(0)
  outputs = {"movable_BxPx3": jnp.asarray(rng.normal(size=(2, 16, 3)).astype(np.float32))}
  batch = {"movable_BxP": np.zeros((2, 16), np.int32), "valid_BxFxP": np.ones((2, 3, 16), bool)}
  loss, parts = jax.jit(lambda o, bt: losses.stage2_loss(o, bt, cfg))(outputs, batch)
  assert float(loss) == 0.0 and set(parts) == {"movable", "movable_ce", "movable_lovasz"}
  batch["movable_BxP"] = rng.integers(0, 3, size=(2, 16)).astype(np.int32)
  grad_fn = jax.jit(jax.grad(lambda o: losses.stage2_loss(o, batch, cfg)[0]))
  g = grad_fn(outputs)["movable_BxPx3"]
  assert np.all(np.isfinite(np.asarray(g))) and np.any(np.asarray(g) != 0)
  # Saturated logits stay finite.
  g = grad_fn({"movable_BxPx3": outputs["movable_BxPx3"] * 1e4})["movable_BxPx3"]
  assert np.all(np.isfinite(np.asarray(g)))
