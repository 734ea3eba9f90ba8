"""Golden parity of one training step: the authors' PyTorch training (run on CPU) against ours.

`tests/data/authors_train_golden_stage{1,2}.npz` (tools/authors_reference/README.md documents
every key) holds one step of their `train()` on a real SemanticKITTI sample: the three windows'
inputs, the dropout masks their step drew, every loss term, every gradient, the BN running
statistics and the parameters after one SGD step at step k of their schedule, and their learning
rate at every step of the paper run. Here our `train_step` (configs/streammos_v.py, the paper
config) runs on the same inputs from the same converted weights (stage 2: plus the golden's
`init/*` head), fed the golden's dropout masks, and every number is compared:

- loss terms (per window and head: CE/OHEM, Lovasz, head total, window total; the step total)
  within 1e-4 relative;
- gradients against the exact step (their step replayed in float64, `*_grad64.npz`): per tensor
  within FLOAT32_FACTOR of its float32 resolution on the machine that runs the test (the larger
  of their float32 error and the distance between two float32 evaluations of our step, the points
  in order and permuted; the comment above FLOAT32_FACTOR says why this holds on any CPU), and a
  sampler that drops the locations' gradient fails it; the first target, 1e-3 against their float32 gradients, is shown to be
  below float32 resolution from the golden files alone, and ours against theirs is reported;
- BN running statistics within 1e-5 (max |difference| over max(1, max |theirs|);
  num_batches_tracked has no counterpart here and is skipped), and the parameters after the step
  within the optimizer's update of the gradient difference plus 1e-5;
- the learning rate at every step of the paper run: float64 host values bit-equal to theirs,
  the jitted float32 schedule equal to their values rounded to float32.
The golden is one process of batch 1, so `train.replicas` is 1 here (their per-GPU pooling).
`test_mutation_is_caught` changes one loss weight, the ignored label or the weight-decay set
and asserts that the same comparison then fails. Skips where ../shared (the weights) is absent.
Takes about 5 minutes on 2 CPU cores (two compiled paper-size steps of 3 windows of 20,000
points each, each run twice, and one more stage-1 step with a broken sampler); more under the
instruction-set caps of tools/isa_caps.py.
"""
from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import REPO_ROOT, SHARED

REF = os.environ.get("STREAMMOS_AUTHORS_PARITY") or os.path.join(
    SHARED, "reference", "authors-parity")   # $STREAMMOS_SHARED, ../shared if unset
GOLDEN = os.path.join(REPO_ROOT, "tests", "data", "authors_train_golden_stage{}.npz")
pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    not os.path.isfile(os.path.join(REF, "state_dict_stage1.npz")),
    reason=f"authors' converted weights not found at {REF} (../shared absent)")]

LOSS_TOL, GRAD_TOL, PARAM_TOL = 1e-4, 1e-3, 1e-5
T = 3
# Their head names -> ours, per window (stage 1: the motion head and the three aux BEV heads).
HEADS = {1: {"point": "point", "aux0": "aux_x0", "aux1": "aux_x1", "aux2": "aux_mem"},
         2: {"movable": "movable"}}


def _golden(stage: int) -> dict:
  with np.load(GOLDEN.format(stage), allow_pickle=False) as z:
    return {k: z[k] for k in z.files}


def _config(stage: int):
  """The paper config at `stage`, with the golden's point count and one replica (batch 1)."""
  from configs import streammos_v
  from streammos_jax.config import stage_config
  c = stage_config(streammos_v.get_config(), stage)
  c.data.points_per_frame = 20_000
  c.train.replicas = 1
  return c


def _unpack(g: dict, key: str) -> np.ndarray:
  """A recorded dropout keep-mask (packbits, torch layout (B, C, N, 1)) as ours: (B, N, C)."""
  shape = tuple(int(s) for s in g[key + ".shape"])
  keep = np.unpackbits(g[key])[:int(np.prod(shape))].reshape(shape).astype(bool)
  return np.transpose(keep[..., 0], (0, 2, 1))


def _batch(g: dict, stage: int) -> dict:
  """Our batch (windows oldest first on axis 1) of the golden's three windows (w0 = newest)."""
  wins = []
  for t in range(T):
    feats = np.transpose(g[f"in/pcds_xyzi_{t}"][..., 0], (0, 1, 3, 2))        # B, F, N, 7
    coords = np.concatenate([g[f"in/pcds_coord_{t}"][..., :2, 0],
                             g[f"in/pcds_sphere_coord_{t}"][..., 0]], -1)      # B, F, N, 4
    mos = g[f"in/pcds_target_{t}"][..., 0].astype(np.int32)
    w = {"feats_BxTxFxPx7": feats, "coords_BxTxFxPx4": coords,
         "valid_BxTxFxP": np.ones(feats.shape[:3], bool), "mos_BxTxP": mos,
         "movable_BxTxP": (g[f"in/pcds_bf_target_{t}"][..., 0].astype(np.int32) if stage == 2
                           else np.zeros_like(mos)),
         "keep_motion_in_BxTxPxC": _unpack(g, f"dropout/w{t}/0_point_post"),
         "keep_motion_mid_BxTxPxC": _unpack(g, f"dropout/w{t}/1_pred_layer")}
    if stage == 2:
      w["keep_movable_in_BxTxPxC"] = _unpack(g, f"dropout/w{t}/2_refine.bf_point_post")
      w["keep_movable_mid_BxTxPxC"] = _unpack(g, f"dropout/w{t}/3_refine.bf_pred_layer")
    wins.append(w)
  return {k: np.stack([wins[t][k] for t in reversed(range(T))], axis=1) for k in wins[0]}


def _schedule(g: dict, stage: int):
  """Our schedule of the paper run: the paper config's, with steps per epoch from their number of
  training samples by our `epoch_steps` (as train_loop.py computes it)."""
  from configs import streammos_v
  from streammos_jax.config import stage_config
  from streammos_jax.data.loader import epoch_steps
  from streammos_jax.training import optim
  config = stage_config(streammos_v.get_config(), stage)
  samples = json.loads(str(g["meta/json"]))["schedule"]["train_samples"]
  per_epoch = epoch_steps(samples, config.train.batch_size, config.train.epoch_steps,
                          config.train.replicas)
  total = int(config.train.epochs * per_epoch)
  args = (config.train.lr, total, per_epoch, config.train.warmup_fraction,
          config.train.decay_every_epochs, config.train.decay_factor)
  return per_epoch, total, args, optim.lr_schedule(*args)


def _torch_layout(ours: np.ndarray, kind: str, shape: tuple) -> np.ndarray:
  """Our leaf in the torch layout of `shape` (the inverse of convert_torch.mapping._convert)."""
  a = np.asarray(ours, np.float64)
  if kind == "conv":
    return a.T.reshape(shape) if a.ndim == 2 else np.transpose(a, (3, 2, 0, 1))
  if kind == "dense":
    return a.T
  if kind == "offsets":
    return a.T.reshape(-1, 2, a.shape[0])[:, ::-1].reshape(shape)
  if kind == "offsets_bias":
    return a.reshape(-1, 2)[:, ::-1].reshape(-1)
  return a.reshape(shape)


def _leaf(tree, path: str):
  for part in path.split("/"):
    tree = tree[part]
  return np.asarray(tree)


def _rules(stage: int):
  from streammos_jax.convert_torch.mapping import rules
  return rules(head2=stage == 2)


def _state_dict(g: dict, stage: int) -> dict:
  from streammos_jax.convert_torch import load_state_dict
  sd = load_state_dict(os.path.join(REF, "state_dict_stage1.npz"))
  if stage == 2:
    sd.update({k[len("init/"):]: v for k, v in g.items() if k.startswith("init/")})
  return sd


def _opt_state(tx, params, k: int):
  """A fresh optimizer state (empty momentum, as their first step) at schedule step k."""
  return jax.tree_util.tree_map_with_path(
      lambda p, x: jnp.asarray(k, x.dtype) if getattr(p[-1], "name", "") == "count" else x,
      tx.init(params))


def permuted(batch: dict, seed: int = 1) -> dict:
  """The same batch with the points of every frame in another order (the same order in every
  frame, window and per-point key): in exact arithmetic the same step, in float32 every sum over
  points (BN statistics, segment-max cells, losses, weight gradients) is added up in another order."""
  perm = np.random.default_rng(seed).permutation(batch["feats_BxTxFxPx7"].shape[3])
  return {k: v[:, :, :, perm] if k.startswith(("feats_", "coords_", "valid_")) else v[:, :, perm]
          for k, v in batch.items()}


def _run(stage: int) -> dict:
  """Our train_step at the golden's step index, from the converted weights: state, metrics, extras,
  and the gradients of the same step on the point-permuted batch (one more call, same compile)."""
  from streammos_jax.convert_torch import convert
  from streammos_jax.training import optim
  from streammos_jax.training.state import TrainState
  from streammos_jax.training.train_step import make_train_step
  from streammos_jax.xla_options import compiler_options
  g, c = _golden(stage), _config(stage)
  variables, report = convert(_state_dict(g, stage), c, stage=stage)
  assert not report.unknown and report.mapped > 300
  *_, args, schedule = _schedule(g, stage)
  tx = optim.make_optimizer(c.train, schedule, variables["params"], stage)
  k = int(g["opt/step_index"])
  opt_state = _opt_state(tx, variables["params"], k)
  state = TrainState(params=variables["params"], batch_stats=variables["batch_stats"],
                     opt_state=opt_state, step=jnp.asarray(k, jnp.int32), rng=jax.random.PRNGKey(0))
  step = jax.jit(make_train_step(c, stage, tx, schedule, inspect=True),
                 compiler_options=compiler_options(c))
  batch = _batch(g, stage)
  before = jax.device_get(state)
  new, metrics, extras = jax.device_get(step(state, batch))
  _, metrics_perm, extras_perm = jax.device_get(step(state, permuted(batch)))
  return {"golden": g, "config": c, "before": before, "state": new, "metrics": metrics,
          "extras": extras, "batch": batch, "schedule": schedule, "args": args,
          "grads_permuted": extras_perm["grads"], "grad_norm_permuted": metrics_perm["grad_norm"]}


@pytest.fixture(scope="module", params=[1, 2], ids=["stage1", "stage2"])
def run(request):
  return _run(request.param) | {"stage": request.param}


def loss_errors(g: dict, window_parts: list, total, stage: int) -> dict[str, float]:
  """{term: relative error} of every loss term against the golden."""
  errs = {}
  rel = lambda o, r: abs(float(o) - float(r)) / max(abs(float(r)), 1e-12)
  for t in range(T):
    ours = window_parts[t]
    for theirs, mine in HEADS[stage].items():
      errs[f"w{t}/{theirs}"] = rel(ours[mine], g[f"loss/w{t}/{theirs}"])
      errs[f"w{t}/{theirs}_ce"] = rel(ours[f"{mine}_ce"], g[f"loss/w{t}/{theirs}_ce"])
      errs[f"w{t}/{theirs}_lovasz"] = rel(ours[f"{mine}_lovasz"], g[f"loss/w{t}/{theirs}_lovasz"])
    errs[f"w{t}/window"] = rel(ours["total"], g[f"loss/w{t}/window"])
  errs["total"] = rel(total, g["loss/total"])
  return errs


def grad_errors(g: dict, grads, stage: int) -> dict[str, float]:
  """{torch name: ||ours - theirs|| / ||theirs||} for every parameter their step gave a gradient."""
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  errs = {}
  for tkey, ours, kind in _rules(stage):
    key = f"grad/{aliases.get(tkey, tkey)}"
    if not ours.startswith("params/") or key not in g:
      continue
    mine = _torch_layout(_leaf(grads, ours[len("params/"):]), kind, g[key].shape)
    ref = g[key].astype(np.float64)
    errs[tkey] = float(np.linalg.norm(mine - ref) / max(np.linalg.norm(ref), 1e-30))
  return errs


def state_errors(g: dict, params, batch_stats, stage: int) -> dict[str, float]:
  """{name: max |ours - theirs| / max(1, max |theirs|)} of the parameters after the step (whole
  or their first 4,096 values) and of the BN running statistics."""
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  errs = {}
  for tkey, ours, kind in _rules(stage):
    canon = aliases.get(tkey, tkey)
    if ours.startswith("batch_stats/"):
      key, tree, head = f"bn_after/{canon}", batch_stats, False
    elif f"param_after/{canon}" in g:
      key, tree, head = f"param_after/{canon}", params, False
    elif f"param_after_head/{canon}" in g:
      key, tree, head = f"param_after_head/{canon}", params, True
    else:
      continue
    ref = g[key].astype(np.float64)
    leaf = _leaf(tree, ours.split("/", 1)[1])
    shape = np.shape(g[f"grad/{canon}"]) if head else ref.shape
    mine = _torch_layout(leaf, kind, shape)
    mine = mine.reshape(-1)[:ref.size] if head else mine
    errs[key] = float(np.abs(mine - ref).max() / max(1.0, np.abs(ref).max()))
  return errs


def their_grads(g: dict, params, stage: int):
  """The golden's gradients in our parameter tree (zeros where their step had none)."""
  from streammos_jax.convert_torch.mapping import _convert
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  flat = {}
  for tkey, ours, kind in _rules(stage):
    key = f"grad/{aliases.get(tkey, tkey)}"
    if ours.startswith("params/") and key in g:
      flat[ours[len("params/"):]] = _convert(g[key], kind)

  def fill(path, leaf):
    name = "/".join(getattr(k, "key", str(k)) for k in path)
    value = flat.get(name)
    return jnp.zeros_like(leaf) if value is None else jnp.asarray(value).reshape(leaf.shape)
  return jax.tree_util.tree_map_with_path(fill, params)


def _worst(errs: dict) -> tuple[str, float]:
  name = max(errs, key=errs.get)
  return name, errs[name]


def test_loss_terms(run):
  g = run["golden"]
  errs = loss_errors(g, run["extras"]["window_parts"], run["metrics"]["loss"], run["stage"])
  assert len(errs) == T * (3 * len(HEADS[run["stage"]]) + 1) + 1
  bad = {k: v for k, v in errs.items() if not v <= LOSS_TOL}
  print(f"stage {run['stage']} worst loss term: {_worst(errs)}")
  assert not bad, bad


# Float32 resolution, and why the bounds below hold on any CPU. Their own float32 step differs
# from the same step computed in float64 (the exact gradient, `authors_train_golden_stage*_grad64
# .npz`) by up to 3.6e-3 per tensor (33 of 219 tensors above 1e-3), and ours by as much, in other
# tensors on other CPUs: measured on one AMD EPYC (AVX-512) under four instruction-set profiles
# (tools/isa_caps.py: native, avx2, avx, sse4_2), ours is up to 6.8e-3 from the exact step (48-72
# tensors above 1e-3), and the same step with the points in another order (`permuted`) moves a
# tensor by as much as 3.9e-3 on one machine.
# What moves between CPUs is the order and width of the float32 sums (XLA:CPU vectorises
# reductions 4, 8 or 16 wide; the convolutions' weight gradients add over 20,000 x 3 points; BN
# statistics add over every point), fused multiply-adds (AVX2 and up) and XLA's exp / log / tanh
# approximations; which tensors they hit hardest changes from profile to profile (the worst:
# `bev_net.res2.2.layer.1.bias` native, `header_bev.3.channel_att.cnet.1` avx2,
# `res1_unbalance_conv.layer7x3.0.weight` avx, `point_pre.layer.0.layer.0.weight` sse4_2), so a
# per-tensor bound taken from one machine is no bound. So each tensor is
# held to its own float32 resolution measured on the machine that runs the test: the larger of
# their float32 error and the distance between our two float32 evaluations of the step (points
# in order and permuted), at least GRAD_TOL; both of our evaluations must lie within
# FLOAT32_FACTOR of it (measured: at most 1.39-2.14 of the 4 on the four profiles). A bug is the
# same in both orders and absent from theirs, so it stands out (test_a_wrong_gradient_is_caught: a
# sampler that drops the locations' gradient, 250x past the bound). One tensor is exactly zero in
# exact arithmetic (the point encoder's input-BN bias: a constant shift that the next BN
# removes); where the exact norm is below ZERO_REL x the global norm, every float32 gradient must
# be below ZERO_ABS x the global norm instead.
FLOAT32_FACTOR, ZERO_REL, ZERO_ABS = 4.0, 1e-12, 1e-6


def _exact(stage: int) -> dict:
  with np.load(GOLDEN.format(f"{stage}_grad64"), allow_pickle=False) as z:
    return {k: z[k] for k in z.files}


def _torch_grads(g: dict, grads, stage: int) -> dict[str, np.ndarray]:
  """{canonical torch name: our gradient in torch layout} for every tensor with a golden gradient."""
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  out = {}
  for tkey, ours, kind in _rules(stage):
    name = aliases.get(tkey, tkey)
    if ours.startswith("params/") and f"grad/{name}" in g:
      out[name] = _torch_layout(_leaf(grads, ours[len("params/"):]), kind, g[f"grad/{name}"].shape)
  return out


def float32_errors(g: dict, exact: dict, grads, grads_permuted, stage: int) -> dict[str, dict]:
  """{torch name: {"ours", "permuted", "theirs", "spread", "bound"}}: each float32 gradient's
  ||g - exact|| / ||exact||, the distance between our two evaluations on the same scale, and the
  bound FLOAT32_FACTOR x max(theirs, spread, GRAD_TOL). For a tensor whose exact gradient is zero
  (ZERO_REL) the errors are ||g|| / global norm and the bound is ZERO_ABS ("zero": True)."""
  norm = float(exact["grad_norm"])
  a, b = _torch_grads(g, grads, stage), _torch_grads(g, grads_permuted, stage)
  out = {}
  for name in a:
    ref = exact[f"grad64/{name}"].astype(np.float64)
    theirs = g[f"grad/{name}"].astype(np.float64)
    zero = np.linalg.norm(ref) < ZERO_REL * norm
    scale = norm if zero else float(np.linalg.norm(ref))
    d = lambda x: float(np.linalg.norm(x - (0.0 if zero else ref)) / scale)
    e = {"ours": d(a[name]), "permuted": d(b[name]), "theirs": d(theirs),
         "spread": float(np.linalg.norm(a[name] - b[name]) / scale), "zero": bool(zero)}
    e["bound"] = ZERO_ABS if zero else FLOAT32_FACTOR * max(e["theirs"], e["spread"], GRAD_TOL)
    out[name] = e
  return out


def _report(stage: int, errs: dict) -> str:
  rel = {k: e for k, e in errs.items() if not e["zero"]}
  ratio = {k: max(e["ours"], e["permuted"]) / (e["bound"] / FLOAT32_FACTOR) for k, e in rel.items()}
  worst = max(ratio, key=ratio.get)
  med = lambda key: np.median([e[key] for e in rel.values()])
  above = lambda key: sum(e[key] > GRAD_TOL for e in rel.values())
  return (f"stage {stage} vs the exact step ({len(rel)} tensors): above {GRAD_TOL}: ours {above('ours')}, "
          f"permuted {above('permuted')}, theirs {above('theirs')}; median ours {med('ours'):.1e}, "
          f"permuted {med('permuted'):.1e}, theirs {med('theirs'):.1e}, spread {med('spread'):.1e}; "
          f"largest ours {max(e['ours'] for e in rel.values()):.2e}; worst ratio to the float32 "
          f"resolution {ratio[worst]:.2f} (of {FLOAT32_FACTOR}) at {worst} {rel[worst]}")


def test_gradients_against_the_exact_step(run):
  """Every gradient, in both point orders, within FLOAT32_FACTOR of its float32 resolution on this
  machine (the comment above); the global gradient norm within GRAD_TOL of theirs."""
  g, stage = run["golden"], run["stage"]
  exact = _exact(stage)
  assert json.loads(str(exact["meta/json"]))["samples"] == json.loads(str(g["meta/json"]))["samples"]
  assert abs(float(exact["loss/total"]) - float(g["loss/total"])) <= LOSS_TOL * float(g["loss/total"])
  errs = float32_errors(g, exact, run["extras"]["grads"], run["grads_permuted"], stage)
  assert len(errs) == sum(k.startswith("grad/") for k in g)    # every tensor with a gradient
  for norm in (run["metrics"]["grad_norm"], run["grad_norm_permuted"]):
    assert abs(float(norm) - float(g["grad_norm"])) <= GRAD_TOL * float(g["grad_norm"])
  print(_report(stage, errs))
  bad = {k: e for k, e in errs.items()
         if not (e["ours"] <= e["bound"] and e["permuted"] <= e["bound"]
                 and (not e["zero"] or e["theirs"] <= e["bound"]))}
  assert not bad, bad


def test_a_wrong_gradient_is_caught(run, monkeypatch):
  """The comparison has teeth: the same step with a deformable sampler whose backward drops the
  gradient of the sampling locations (the forward, and so every loss, unchanged) fails it."""
  from streammos_jax.model import deform_attn
  from streammos_jax.training import optim
  from streammos_jax.training.train_step import make_train_step
  from streammos_jax.xla_options import compiler_options
  if run["stage"] != 1:
    pytest.skip("stage 2 trains the movable head only, which has no deformable attention")
  g, stage, c = run["golden"], run["stage"], run["config"]
  sample = deform_attn.deform_sample
  monkeypatch.setattr(deform_attn, "deform_sample",
                      lambda value, loc, attn: sample(value, jax.lax.stop_gradient(loc), attn))
  tx = optim.make_optimizer(c.train, run["schedule"], run["before"].params, stage)
  step = jax.jit(make_train_step(c, stage, tx, run["schedule"], inspect=True),
                 compiler_options=compiler_options(c))
  _, metrics, extras = jax.device_get(step(run["before"], run["batch"]))
  assert abs(float(metrics["loss"]) - float(run["metrics"]["loss"])) <= 1e-6 * float(run["metrics"]["loss"])
  exact = _exact(stage)
  bounds = float32_errors(g, exact, run["extras"]["grads"], run["grads_permuted"], stage)  # unbroken
  broken = float32_errors(g, exact, extras["grads"], extras["grads"], stage)
  past = {k: round(e["ours"] / bounds[k]["bound"], 1) for k, e in broken.items()
          if e["ours"] > bounds[k]["bound"]}
  worst = sorted(past, key=past.get)[-3:]
  print(f"sampler without the location gradient: {len(past)} of {len(broken)} tensors past their "
        f"bound, worst (x bound): {({k: past[k] for k in worst})}")
  assert any("sampling_offsets" in k for k in past), past


def test_the_literal_target_is_below_float32_resolution():
  """The target as first written, 1e-3 per tensor against their float32 gradients, measures two
  float32 roundings at once, and no implementation can meet it: the exact gradient itself (what a
  float32 step tends to as its rounding goes to zero) misses it on more than 10 tensors, by up to
  3.6e-3. This depends on the golden files only, so it passes or fails the same on every CPU.
  Ours against theirs is reported by test_gradients_against_theirs_are_reported."""
  for stage in (1, 2):
    g, exact = _golden(stage), _exact(stage)
    norm = float(exact["grad_norm"])
    errs = {}
    for k in g:
      if k.startswith("grad/"):
        ref = exact["grad64/" + k[len("grad/"):]].astype(np.float64)
        if np.linalg.norm(ref) >= ZERO_REL * norm:
          errs[k] = float(np.linalg.norm(g[k] - ref) / np.linalg.norm(ref))
    assert sum(v > GRAD_TOL for v in errs.values()) >= (10 if stage == 1 else 1), errs
    assert max(errs.values()) > GRAD_TOL


def test_gradients_against_theirs_are_reported(run):
  """Ours against their float32 gradients (the literal target), reported; each within the sum of
  the two distances to the exact step (two comparisons of different code paths that must agree)."""
  g, stage = run["golden"], run["stage"]
  vs_theirs = grad_errors(g, run["extras"]["grads"], stage)
  errs = float32_errors(g, _exact(stage), run["extras"]["grads"], run["grads_permuted"], stage)
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  rel = {k: v for k, v in vs_theirs.items() if not errs[aliases.get(k, k)]["zero"]}
  print(f"stage {stage} against their float32 gradients: {sum(v <= GRAD_TOL for v in rel.values())} "
        f"of {len(rel)} within {GRAD_TOL}, worst {max(rel.values()):.2e}")
  # the triangle inequality through the exact gradient (rescaled from ||exact|| to ||theirs||)
  e = {k: errs[aliases.get(k, k)] for k in rel}
  bounds = {k: (e[k]["ours"] + e[k]["theirs"]) / (1 - e[k]["theirs"]) * (1 + 1e-6) for k in rel}
  assert not {k: (v, bounds[k]) for k, v in rel.items() if not v <= bounds[k]}


def test_bn_statistics_after_the_step(run):
  g, new, stage = run["golden"], run["state"], run["stage"]
  errs = {k: v for k, v in state_errors(g, new.params, new.batch_stats, stage).items()
          if k.startswith("bn_after/")}
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  start = _state_dict(g, stage)
  skipped = [k for k in g if k.startswith("bn_after/") and k not in errs
             and not k.endswith("num_batches_tracked") and k[len("bn_after/"):] not in aliases]
  # what is not compared belongs to modules their forward never runs (up1, up2): unchanged
  assert all(np.array_equal(g[k], start[k[len("bn_after/"):]]) for k in skipped), skipped
  print(f"stage {stage} worst BN statistic: {_worst(errs)} ({len(errs)} compared)")
  bad = {k: v for k, v in errs.items() if not v <= PARAM_TOL}
  assert not bad, bad


# The parameters after the step differ from theirs by the optimizer's update of the gradient
# difference (lr (1 + momentum) x it for SGD + Nesterov from zero momentum), so their bound
# follows from the gradients: per tensor, max |ours - theirs| <= max |update(our gradients) -
# update(their gradients)| + PARAM_TOL, on the scale of state_errors. test_optimizer_step_on_
# their_gradients shows the optimizer itself is exact to PARAM_TOL on their gradients.


def update_gaps(g: dict, before, grads, stage: int, config, schedule) -> dict[str, float]:
  """{state_errors key: max |update(ours) - update(theirs)| / max(1, max |theirs after|)}."""
  from streammos_jax.training import optim
  tx = optim.make_optimizer(config.train, schedule, before.params, stage)
  opt_state = _opt_state(tx, before.params, int(g["opt/step_index"]))
  ours, _ = tx.update(grads, opt_state, before.params)
  theirs, _ = tx.update(their_grads(g, before.params, stage), opt_state, before.params)
  aliases = json.loads(str(g["meta/json"]))["aliases"]
  out = {}
  for tkey, path, kind in _rules(stage):
    canon = aliases.get(tkey, tkey)
    for prefix in ("param_after", "param_after_head"):
      key = f"{prefix}/{canon}"
      if path.startswith("params/") and key in g:
        leaf = path[len("params/"):]
        gap = np.abs(np.asarray(_leaf(ours, leaf), np.float64) - np.asarray(_leaf(theirs, leaf), np.float64))
        out[key] = float(gap.max() / max(1.0, np.abs(g[key].astype(np.float64)).max()))
  return out


def test_parameters_after_the_step_follow_from_the_gradients(run):
  g, new, stage = run["golden"], run["state"], run["stage"]
  errs = {k: v for k, v in state_errors(g, new.params, new.batch_stats, stage).items()
          if k.startswith("param_after")}
  assert len(errs) == sum(k.startswith("param_after") for k in g)
  gaps = update_gaps(g, run["before"], run["extras"]["grads"], stage, run["config"], run["schedule"])
  assert set(gaps) == set(errs)
  worst = max(errs, key=lambda k: errs[k] - gaps[k])
  print(f"stage {stage} parameters after the step: worst {max(errs.values()):.2e}; largest excess over "
        f"the update gap {errs[worst] - gaps[worst]:.1e} at {worst}")
  assert not {k: (v, gaps[k]) for k, v in errs.items() if not v <= gaps[k] + PARAM_TOL}
  assert float(run["metrics"]["lr"]) == np.float32(g["opt/lr"])


def test_optimizer_step_on_their_gradients(run):
  """Our optimizer given their gradients reproduces their parameters after the step to 1e-5."""
  bad = _mutated(run, "none_optimizer", None)
  assert not bad, bad


def test_learning_rate_at_every_step(run):
  from streammos_jax.training import optim
  g = run["golden"]
  per_epoch, total, args, schedule = _schedule(g, run["stage"])
  assert per_epoch == int(g["lr/per_epoch_num_iters"]) and total == g["lr/schedule"].size
  steps = np.arange(total)
  np.testing.assert_array_equal(optim.lr_values(*args, steps), g["lr/schedule"])
  ours = np.asarray(jax.jit(jax.vmap(schedule))(jnp.asarray(steps)))
  np.testing.assert_array_equal(ours, g["lr/schedule"].astype(np.float32))


def _mutated(run, name: str, monkeypatch) -> dict[str, float]:
  """The failures of the same comparison after one change: a loss weight or the ignored label
  (our loss code on the step's outputs, against their loss terms), or the weight-decay set (our
  optimizer on their gradients, against their parameters after the step). 'none_*': unchanged."""
  from streammos_jax.training import losses, optim
  from streammos_jax.training.train_step import network_order, window_losses
  g, c, stage = run["golden"], run["config"].copy_and_resolve_references(), run["stage"]
  if name == "loss_weight":
    if stage == 1:
      c.train.aux_weight = 0.5
    else:
      c.train.lovasz_weight = 2.0
  elif name == "ignored_label":
    monkeypatch.setattr(losses, "IGNORE_LABEL", 1)
  elif name == "weight_decay_set":      # the common "no decay on BN and biases" convention
    monkeypatch.setattr(optim, "DECAY_MASK", lambda p: jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", "") == "kernel", p))
  if name in ("weight_decay_set", "none_optimizer"):     # our optimizer on their gradients
    before = run["before"]
    tx = optim.make_optimizer(c.train, run["schedule"], before.params, stage)
    opt_state = _opt_state(tx, before.params, int(g["opt/step_index"]))
    updates, _ = tx.update(their_grads(g, before.params, stage), opt_state, before.params)
    params = jax.device_get(jax.tree_util.tree_map(lambda p, u: p + u, before.params, updates))
    errs = {k: v for k, v in state_errors(g, params, run["state"].batch_stats, stage).items()
            if k.startswith("param_after")}
    tol = PARAM_TOL
  else:
    batch = network_order(run["batch"], c)
    total, _, parts = jax.jit(lambda o, b: window_losses(o, b, c, stage))(run["extras"]["outputs"], batch)
    errs = loss_errors(g, jax.device_get(parts), total, stage)
    tol = LOSS_TOL
  return {k: v for k, v in errs.items() if not v <= tol}


@pytest.mark.parametrize("name", ["loss_weight", "ignored_label", "weight_decay_set"])
def test_mutation_is_caught(run, name, monkeypatch):
  assert _mutated(run, name, monkeypatch), f"changing the {name} went unnoticed"


def test_unmutated_recomputation_passes(run, monkeypatch):
  """The mutation test's own recomputation, unchanged, agrees with the golden (so what fails
  there is the change, not the recomputation)."""
  assert not _mutated(run, "none", monkeypatch)
  assert not _mutated(run, "none_optimizer", monkeypatch)
