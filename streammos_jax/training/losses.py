"""Training losses (SPEC 6): OHEM cross-entropy, weighted CE, Lovasz-softmax, auxiliary BEV losses.

Everything here is pure JAX with fixed shapes, so it can live inside `jax.jit` / `jax.lax.scan`.
Selections are masks (`valid_P`), never boolean indexing. Conventions shared by all functions:

- `labels` are MOS (or movable) classes 0/1/2; class 0 is "ignored": such a point is still a
  valid point (it counts in the CE mean with a CE of 0, as the released code's
  `CrossEntropyLoss(ignore_index=0, reduce=False)` followed by `.mean()` does) but it never
  contributes a loss value, and Lovasz drops it.
- `valid` is False for padding. An invalid point is excluded from everything: the result equals
  the result on the valid points alone (padding invariance; tested).
- Losses are computed in float32 whatever the logits' dtype.
- Batched inputs (`stage1_loss`, `stage2_loss`) pool all points of the batch into one set
  before OHEM and Lovasz, as the released code does (`loss.view(1, -1)`, Lovasz `per_image=False`).
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

NUM_CLASSES = 3
IGNORE_LABEL = 0   # the class every loss ignores (the authors' ignore_index=0 and Lovasz ignore=0)
_EPS_K = 1e-4  # guards floor(top * n) against float rounding (n is an integer count)


def cross_entropy(logits_PxC: Array, labels_P: Array) -> Array:
  """Per-point CE = -log softmax(logits)[label], float32 [P] (no masking)."""
  logp_PxC = jax.nn.log_softmax(logits_PxC.astype(jnp.float32), axis=-1)
  labels_P = jnp.clip(labels_P.astype(jnp.int32), 0, logits_PxC.shape[-1] - 1)
  return -jnp.take_along_axis(logp_PxC, labels_P[:, None], axis=-1)[:, 0]


def ohem_ce(logits_PxC: Array, labels_P: Array, valid_P: Array, top: float = 0.2,
            weight: float = 4.0, ignore: int | None = 0) -> Array:
  """OHEM cross-entropy: mean CE + `weight` x mean of the top `top` fraction of CE values.

  With n = number of valid points (`valid_P`, label-0 points included):
  - mean part: sum of CE over valid points with label != `ignore`, divided by n (ignored points
    count as 0 in the mean, SPEC 6 / released `CE_OHEM`);
  - top part: k = max(floor(top * n), 1) (the code's `max(int(top_ratio * N), 1)`), the mean of
    the k largest CE values among the n valid points (ignored points have CE 0 and may fill the
    top-k when fewer than k points carry a loss).
  k is dynamic (it depends on n), shapes are not: `lax.top_k` runs with the static
  k_max = max(ceil(top * P), 1) >= k and the ranks >= k are masked out, so padding does not
  change the result. Invalid and ignored points enter top_k with CE 0, which is <= every real
  CE, so they can only be picked as zeros. n = 0 gives 0.
  """
  p = logits_PxC.shape[0]
  ce_P = cross_entropy(logits_PxC, labels_P)
  valid_P = valid_P.astype(bool)
  counted_P = valid_P if ignore is None else valid_P & (labels_P != ignore)
  ce_P = jnp.where(counted_P, ce_P, 0.0)
  n = jnp.sum(valid_P.astype(jnp.float32))
  mean = jnp.sum(ce_P) / jnp.maximum(n, 1.0)
  if top <= 0.0 or weight == 0.0:
    return mean
  k_max = min(max(int(math.ceil(top * p)), 1), p)
  top_K, _ = jax.lax.top_k(ce_P, k_max)
  k = jnp.maximum(jnp.floor(top * n + _EPS_K), 1.0)
  rank_K = jnp.arange(k_max, dtype=jnp.float32)
  top_mean = jnp.sum(jnp.where(rank_K < k, top_K, 0.0)) / k
  return mean + weight * top_mean


def class_weights_from_frequency(freq_C: Sequence[float] | np.ndarray | Array, eps: float = 0.001) -> Array:
  """Weighted-CE class weights w = 1 / (freq + eps), w[0] = 0 (SPEC 6, released `wce`)."""
  freq_C = jnp.asarray(freq_C, jnp.float32)
  w_C = 1.0 / (freq_C + eps)
  return w_C.at[0].set(0.0)


def label_frequency(labels_P: Array, valid_P: Array, num_classes: int = NUM_CLASSES) -> Array:
  """Fraction of valid points in each class, float32 [C] (sums to 1 when any point is valid)."""
  onehot_PxC = jax.nn.one_hot(labels_P, num_classes, dtype=jnp.float32) * valid_P[:, None]
  counts_C = jnp.sum(onehot_PxC, axis=0)
  return counts_C / jnp.maximum(jnp.sum(counts_C), 1.0)


def weighted_ce(logits_PxC: Array, labels_P: Array, valid_P: Array, class_weights_C: Array) -> Array:
  """Class-weighted CE, as torch `CrossEntropyLoss(weight=w)`: sum w[y] CE / sum w[y] over valid.

  With w[0] = 0 the ignored points drop out of both sums. No weight mass gives 0.
  """
  ce_P = cross_entropy(logits_PxC, labels_P)
  w_C = jnp.asarray(class_weights_C, jnp.float32)
  w_P = jnp.where(valid_P.astype(bool), w_C[jnp.clip(labels_P, 0, w_C.shape[0] - 1)], 0.0)
  return jnp.sum(w_P * ce_P) / jnp.maximum(jnp.sum(w_P), 1e-12)


def _lovasz_grad(fg_sorted_PxC: Array) -> Array:
  """Gradient of the Lovasz extension of the Jaccard loss w.r.t. sorted errors (Berman alg. 1)."""
  gts_C = jnp.sum(fg_sorted_PxC, axis=0)
  intersection_PxC = gts_C - jnp.cumsum(fg_sorted_PxC, axis=0)
  union_PxC = gts_C + jnp.cumsum(1.0 - fg_sorted_PxC, axis=0)  # >= 1 everywhere
  jaccard_PxC = 1.0 - intersection_PxC / union_PxC
  return jnp.concatenate([jaccard_PxC[:1], jaccard_PxC[1:] - jaccard_PxC[:-1]], axis=0)


def lovasz_softmax(probs_PxC: Array, labels_P: Array, valid_P: Array, ignore: int | None = 0,
                   classes: str | Sequence[int] = "present") -> Array:
  """Lovasz-softmax loss (Berman et al. 2018, `lovasz_softmax_flat`), fixed-shape version.

  Points that are invalid or labelled `ignore` get error 0 and are never foreground. Sorted in
  decreasing error they sit after every real point with a positive error, the prefix sums that
  make the Lovasz gradient at the real points are unchanged, and their own terms are 0 x grad, so
  the result equals Berman's on the kept points only (tested). `classes`: 'present' (mean over
  classes with at least one kept foreground point; 0 when none), 'all' (every class, as Berman's
  'all'), or a list of class ids.
  """
  probs_PxC = probs_PxC.astype(jnp.float32)
  num_c = probs_PxC.shape[-1]
  keep_P = valid_P.astype(bool)
  if ignore is not None:
    keep_P = keep_P & (labels_P != ignore)
  fg_PxC = jax.nn.one_hot(labels_P, num_c, dtype=jnp.float32) * keep_P[:, None]
  errors_PxC = jnp.where(keep_P[:, None], jnp.abs(fg_PxC - probs_PxC), 0.0)
  # Sort every class column by decreasing error, carrying the foreground indicator along.
  neg_sorted_PxC, fg_sorted_PxC = jax.lax.sort((-errors_PxC, fg_PxC), dimension=0, num_keys=1)
  grad_PxC = jax.lax.stop_gradient(_lovasz_grad(fg_sorted_PxC))
  loss_C = jnp.sum(-neg_sorted_PxC * grad_PxC, axis=0)
  if classes == "present":
    use_C = (jnp.sum(fg_PxC, axis=0) > 0).astype(jnp.float32)
  elif classes == "all":
    use_C = jnp.ones((num_c,), jnp.float32)
  else:
    use_C = jnp.zeros((num_c,), jnp.float32).at[jnp.asarray(list(classes), jnp.int32)].set(1.0)
  return jnp.sum(loss_C * use_C) / jnp.maximum(jnp.sum(use_C), 1.0)


def bev_target(labels_P: Array, cell_P: Array, num_cells: int) -> Array:
  """Per-cell target: the largest label of the points in each cell (moving 2 > static 1 > 0).

  `cell_P` is a flat cell index; -1 (or any index outside [0, num_cells)) excludes the point.
  Empty cells get 0 (ignored by the loss). Returns int32 [num_cells].
  """
  cell_P = cell_P.astype(jnp.int32)
  inside_P = (cell_P >= 0) & (cell_P < num_cells)
  cell_P = jnp.where(inside_P, cell_P, num_cells)  # out of bounds -> dropped (not wrapped)
  target = jnp.zeros((num_cells,), jnp.int32)
  return target.at[cell_P].max(labels_P.astype(jnp.int32), mode="drop")


def point_loss_parts(logits_PxC: Array, labels_P: Array, valid_P: Array, cfg_train: Any,
                     class_weights_C: Array | None = None) -> dict[str, Array]:
  """{'ce', 'lovasz', 'total'} with total = ce + cfg.lovasz_weight x lovasz (see `point_loss`)."""
  kind = cfg_train.loss
  if kind == "ohem":
    ce = ohem_ce(logits_PxC, labels_P, valid_P, top=cfg_train.ohem_top,
                 weight=cfg_train.ohem_weight, ignore=IGNORE_LABEL)
  else:   # "weighted_ce", the schema's other choice
    if class_weights_C is None:
      freq_C = label_frequency(labels_P, valid_P, logits_PxC.shape[-1])
      class_weights_C = jax.lax.stop_gradient(class_weights_from_frequency(freq_C))
    ce = weighted_ce(logits_PxC, labels_P, valid_P, class_weights_C)
  lw = cfg_train.lovasz_weight
  if lw:
    probs_PxC = jax.nn.softmax(logits_PxC.astype(jnp.float32), axis=-1)
    lov = lovasz_softmax(probs_PxC, labels_P, valid_P, ignore=IGNORE_LABEL, classes="present")
  else:
    lov = jnp.zeros((), jnp.float32)
  return {"ce": ce, "lovasz": lov, "total": ce + lw * lov}


def point_loss(logits_PxC: Array, labels_P: Array, valid_P: Array, cfg_train: Any,
               class_weights_C: Array | None = None) -> Array:
  """CE part (cfg.loss: 'ohem' or 'weighted_ce') + cfg.lovasz_weight x Lovasz-softmax.

  For 'weighted_ce' the weights come from `class_weights_C`, else `cfg.class_weights`, else
  (ours) from the label frequencies of these very points (1 / (freq + 0.001), w[0] = 0); the
  released code uses the dataset-wide frequencies of its yaml file instead.
  """
  return point_loss_parts(logits_PxC, labels_P, valid_P, cfg_train, class_weights_C)["total"]


def _flat(x_BxPx: Array) -> Array:
  return x_BxPx.reshape((-1,) + x_BxPx.shape[2:])


AUX_NAMES = ("x0", "x1", "mem", "mem_next")   # mem_next: model.aux_mem_next (ours)


def stage1_loss(outputs: Mapping[str, Array], batch: Mapping[str, Array],
                cfg_train: Any) -> tuple[Array, dict[str, Array]]:
  """Stage-1 loss of ONE window: point loss + cfg.aux_weight x sum of the 3 aux BEV losses.

  outputs: `motion_BxPx3` logits, `aux_Bx3xHxWx3` (heads [x0, x1, memory]), `aux_cell_BxP`.
  batch: `mos_BxP`, `valid_BxFxP` (frame 0 = current frame gives the point validity).
  Each aux loss has the point-loss form over the B*H*W cells, target = `bev_target` of the
  current frame's valid points. All cells are valid; empty cells have target 0, so (as in the
  released code, where the BEV label is a dense map with ignore_index 0) they count as 0 in the
  OHEM mean and in its top-k count, and Lovasz ignores them.
  Returns (loss, parts) with parts: point, point_ce, point_lovasz, aux_x0, aux_x1, aux_mem (each
  also with _ce and _lovasz), aux.
  """
  logits_BxPx3 = outputs["motion_BxPx3"]
  labels_BxP = batch["mos_BxP"].astype(jnp.int32)
  valid_BxP = batch["valid_BxFxP"][:, 0].astype(bool)
  pt = point_loss_parts(_flat(logits_BxPx3), _flat(labels_BxP), _flat(valid_BxP), cfg_train)
  parts = {"point": pt["total"], "point_ce": pt["ce"], "point_lovasz": pt["lovasz"]}
  aux_Bx3xHxWx3 = outputs["aux_Bx3xHxWx3"]
  b, n_aux, h, w, c = aux_Bx3xHxWx3.shape
  cell_BxP = jnp.where(valid_BxP, outputs["aux_cell_BxP"].astype(jnp.int32), -1)
  target_BxHW = jax.vmap(lambda l, cl: bev_target(l, cl, h * w))(labels_BxP, cell_BxP)
  target_N = target_BxHW.reshape(-1)
  cells_valid_N = jnp.ones_like(target_N, dtype=bool)
  aux_total = jnp.zeros((), jnp.float32)
  for i in range(n_aux):
    name = AUX_NAMES[i] if i < len(AUX_NAMES) else str(i)
    logits_NxC = aux_Bx3xHxWx3[:, i].reshape(b * h * w, c)
    aux_i = point_loss_parts(logits_NxC, target_N, cells_valid_N, cfg_train)
    li = aux_i["total"]
    parts[f"aux_{name}"] = li
    parts[f"aux_{name}_ce"], parts[f"aux_{name}_lovasz"] = aux_i["ce"], aux_i["lovasz"]
    aux_total = aux_total + li
  parts["aux"] = aux_total
  loss = pt["total"] + cfg_train.aux_weight * aux_total
  return loss, parts


def stage2_loss(outputs: Mapping[str, Array], batch: Mapping[str, Array],
                cfg_train: Any) -> tuple[Array, dict[str, Array]]:
  """Stage-2 loss of ONE window: point loss of `movable_BxPx3` vs `movable_BxP` (SPEC 6).

  batch: `movable_BxP`, `valid_BxFxP` (frame 0). Returns (loss, parts: movable, movable_ce,
  movable_lovasz).
  """
  logits_BxPx3 = outputs["movable_BxPx3"]
  labels_BxP = batch["movable_BxP"].astype(jnp.int32)
  valid_BxP = batch["valid_BxFxP"][:, 0].astype(bool)
  pt = point_loss_parts(_flat(logits_BxPx3), _flat(labels_BxP), _flat(valid_BxP), cfg_train)
  return pt["total"], {"movable": pt["total"], "movable_ce": pt["ce"], "movable_lovasz": pt["lovasz"]}
