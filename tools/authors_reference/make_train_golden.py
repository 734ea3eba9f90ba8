"""Training golden from the authors' own, unchanged StreamMOS code (release b5c890ab), on CPU.

    /work/torchenv/bin/python tools/authors_reference/make_train_golden.py \
        --authors-src /work/authors_src --out-dir tests/data

One training step of their stage 1 (`models/StreamMOS.py` AttNet) and stage 2
(`models/StreamMOS_seg.py` AttNet, everything but `refine` frozen as `train_StreamMOS_seg.py`
does) on one real sample that their training datasets (`datasets/data_StreamMOS.py`,
`data_StreamMOS_seg.py`, `DataloadTrain`) make from ../shared/data/semantickitti-train, with
their loss, their optimizer and scheduler (`utils/builder.py`). Only the two compiled
extensions are replaced (torch_ext.py). README.md beside this file lists every array and every
setting, and why.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import math
import os
import random
import shutil
import sys
import tempfile
import warnings

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
AUTHORS_COMMIT = "b5c890ab"
# Training scans of SemanticKITTI (sequences 00-07, 09, 10): the stage-2 dataset keeps them all
# (drop_few_static_frames = False), so its epoch length needs them; stage 1's comes from their
# config/train_split_dynamic_pointnumber.txt.
KITTI_SCANS = {"00": 4541, "01": 1101, "02": 4661, "03": 801, "04": 271, "05": 2761, "06": 1101,
               "07": 1101, "09": 1591, "10": 1201}
PARAM_AFTER_WHOLE = 20000
PARAM_AFTER_HEAD = 4096
WORLD_SIZE = 2    # their README trains with torch.distributed.launch --nproc_per_node=2


# ------------------------------------------------------------------------------ environment

def setup_environment(authors_src: str, threads: int):
  """Imports torch with the stand-in extensions, shims for newer numpy / PyYAML, the authors'
  source on sys.path. Returns torch."""
  import torch
  torch.set_num_threads(threads)
  sys.path.insert(0, HERE)
  import torch_ext
  torch_ext.install()
  # Their code calls yaml.load(f) without a Loader (PyYAML 5.4.1 of their requirements.txt, where
  # that means FullLoader); PyYAML >= 6 requires the argument.
  import yaml
  if not getattr(yaml.load, "_streammos_shim", False):
    _load = yaml.load
    def load(stream, Loader=None):
      return _load(stream, Loader=Loader or yaml.FullLoader)
    load._streammos_shim = True
    yaml.load = load
  # np.long (their `astype(np.long)`) was removed in numpy 1.24; in numpy 1.22 (their
  # requirements.txt) it is Python int, i.e. int64 here.
  if not hasattr(np, "long"):
    np.long = np.int64
  sys.path.insert(0, os.path.abspath(authors_src))
  return torch


class DropoutRecorder:
  """Replaces torch.nn.functional.dropout while active: the same math as ATen's dropout
  (noise = bernoulli(1 - p) / (1 - p); out = x * noise), its masks drawn from a seeded
  generator and recorded in call order with the name of the calling module."""

  def __init__(self, torch, seed: int):
    self.torch = torch
    self.gen = torch.Generator().manual_seed(seed)
    self.masks: list[tuple[str, np.ndarray]] = []
    self.current = "?"
    self._orig = None

  def __enter__(self):
    F = self.torch.nn.functional
    self._orig = F.dropout
    orig = self._orig

    def dropout(input, p=0.5, training=True, inplace=False):
      if not training or p == 0.0:
        return orig(input, p, training, inplace)
      noise = self.keep_mask(input, p)
      noise.div_(1.0 - p)
      return input * noise
    F.dropout = dropout
    return self

  def keep_mask(self, input, p: float):
    """A fresh keep-mask (float, input's shape and dtype), recorded."""
    noise = self.torch.empty_like(input).bernoulli_(1.0 - p, generator=self.gen)
    self.masks.append((self.current, noise.to(self.torch.bool).numpy().copy()))
    return noise

  def __exit__(self, *exc):
    self.torch.nn.functional.dropout = self._orig

  def watch(self, model, classes):
    """Names the recorded masks after the modules (of `classes`) that draw them."""
    for name, mod in model.named_modules():
      if isinstance(mod, classes):
        def pre(m, inp, name=name):
          self.current = name
        mod.register_forward_pre_hook(pre)


class DropoutReplayer(DropoutRecorder):
  """DropoutRecorder that feeds back recorded keep-masks in call order instead of drawing them,
  with the same arithmetic, in the input's dtype."""

  def __init__(self, torch, masks: list[tuple[str, np.ndarray]]):
    super().__init__(torch, seed=0)
    self.recorded, self.i = masks, 0

  def keep_mask(self, input, p: float):
    _, mask = self.recorded[self.i]
    self.i += 1
    return self.torch.from_numpy(mask).to(input.dtype)


class Float64:
  """While active, `Tensor.float()` returns float64. Their code casts to float32 in three places
  (the VoxelMaxPool wrapper, `pred_layer(...).float()`, Lovasz's `(labels == c).float()`), so with
  a float64 model and batch this runs their whole step in float64. Nothing else changes: the
  extensions compute cells from float32 coordinates (torch_ext.py), as before."""

  def __init__(self, torch):
    self.torch, self._orig = torch, None

  def __enter__(self):
    T = self.torch.Tensor
    self._orig = T.float
    T.float = lambda t, *a, **k: t.to(self.torch.float64)
    return self

  def __exit__(self, *exc):
    self.torch.Tensor.float = self._orig


# ------------------------------------------------------------------------------------ data

def make_config(authors_src: str, stage: int, data_root: str, points: int, batch: int,
                noise: bool = True):
  """Their config/StreamMOS.py (stage 1) or StreamMOS_seg.py (stage 2), with the changes the
  README lists: data root, points per frame, batch size, copy-paste off, shift / scale / yaw
  ranges 0. The per-point jitter keeps their noise_std (1e-4) unless noise is False: it makes
  the points that the resampling with replacement duplicates distinct, so no gradient depends
  on how the max scatter splits ties (torch_ext.py)."""
  mod = importlib.import_module("config.StreamMOS" if stage == 1 else "config.StreamMOS_seg")
  pGen, pDataset, pModel, pOpt = mod.get_config()
  paper = {"batch_size_per_gpu": pGen.batch_size_per_gpu,
           "frame_point_num": pDataset.Train.frame_point_num,
           "copy_paste": pDataset.Train.CopyPasteAug.is_use,
           "drop_few_static_frames": pDataset.Train.drop_few_static_frames,
           "aug": {k: getattr(pDataset.Train.AugParam, k) for k in
                   ("noise_mean", "noise_std", "theta_range", "shift_range", "size_range")}}
  T = pDataset.Train
  T.SeqDir = os.path.join(os.path.abspath(data_root), "sequences")
  T.frame_point_num = points
  T.num_workers = 0
  T.CopyPasteAug.is_use = False           # needs their object bank (not available)
  A = T.AugParam                          # geometric augmentation off; flips stay random (seeded, recorded)
  if not noise:
    A.noise_mean, A.noise_std = 0, 0
  A.theta_range = (0.0, 0.0)
  A.shift_range = ((0, 0), (0, 0), (0, 0))
  A.size_range = (1, 1)
  pGen.batch_size_per_gpu = batch
  return pGen, pDataset, pModel, pOpt, paper


def make_workdir(authors_src: str, sequences: list[str]) -> str:
  """A temporary cwd holding datasets/semantic-kitti.yaml (their code opens that relative
  path): their yaml with split.train restricted to the sequences we have."""
  import yaml
  with open(os.path.join(authors_src, "datasets", "semantic-kitti.yaml")) as f:
    cfg = yaml.safe_load(f)
  cfg["split"]["train"] = [int(s) for s in sequences]
  wd = tempfile.mkdtemp(prefix="streammos_authors_")
  os.makedirs(os.path.join(wd, "datasets"))
  with open(os.path.join(wd, "datasets", "semantic-kitti.yaml"), "w") as f:
    yaml.safe_dump(cfg, f)
  return wd


def load_batch(torch, stage: int, pDataset, pGen, samples: list[tuple[str, str]], seed: int):
  """Their DataloadTrain + collate_batch + load_data_to_gpu (on CPU) for the given
  (sequence, scan) samples; returns (batch dict of float tensors, info)."""
  ds_mod = importlib.import_module("datasets.data_StreamMOS" if stage == 1 else "datasets.data_StreamMOS_seg")
  ds = ds_mod.DataloadTrain(pDataset.Train)
  index = {}
  for i, (meta_list, meta_list_raw) in enumerate(ds.flist):
    index[(meta_list_raw[0][3], meta_list_raw[0][4])] = i
  items, info = [], []
  for seq, scan in samples:
    i = index[(seq, scan)]
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    aug_para = {}
    orig_call = ds.aug.__class__.__call__

    def recording_call(self, pcds, aug, _orig=orig_call, _store=aug_para):
      out = _orig(self, pcds, aug)
      _store.update(aug)
      return out
    ds.aug.__class__.__call__ = recording_call
    try:
      item = ds[i]
    finally:
      ds.aug.__class__.__call__ = orig_call
    items.append(item)
    info.append({"sequence": seq, "scan": scan, "dataset_index": i,
                 "meta_list_raw": [m[4] for m in item[0]["meta_list_raw"]],
                 # window t uses frames meta_list_raw[t:t+3] (current first), in its current frame
                 "windows": [[m[4] for m in item[0]["meta_list_raw"][t:t + 3]] for t in range(len(item))],
                 "aug_para": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in aug_para.items()}})
  batch = ds.collate_batch(items)
  for key, val in batch.items():       # their load_data_to_gpu: every ndarray -> float tensor
    if isinstance(val, np.ndarray):
      batch[key] = torch.from_numpy(val).float()
  return batch, info


# ------------------------------------------------------------------------------- the model

def perturb_bn(torch, module, gen):
  """Non-degenerate BN (as the authors-parity state dict): weight U(0.5,1.5), bias N(0,0.1^2),
  running_mean N(0,0.1^2), running_var U(0.5,1.5)."""
  with torch.no_grad():
    for m in module.modules():
      if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
        m.weight.copy_(torch.rand(m.weight.shape, generator=gen) + 0.5)
        m.bias.copy_(torch.randn(m.bias.shape, generator=gen) * 0.1)
        m.running_mean.copy_(torch.randn(m.running_mean.shape, generator=gen) * 0.1)
        m.running_var.copy_(torch.rand(m.running_var.shape, generator=gen) + 0.5)


def build_model(torch, stage: int, pModel, weights: str, seed: int):
  torch.manual_seed(seed)
  models = importlib.import_module("models")
  net = (models.StreamMOS.AttNet if stage == 1 else models.StreamMOS_seg.AttNet)(pModel)
  with np.load(weights) as z:
    sd = {k: torch.from_numpy(np.array(z[k])) for k in z.files}
  own = net.state_dict()
  for k, v in sd.items():
    if k.endswith("num_batches_tracked"):
      sd[k] = v.to(torch.int64).reshape(own[k].shape)
  if stage == 1:
    net.load_state_dict(sd, strict=True)
    new_keys = []
  else:
    # train_StreamMOS_seg.py: load_state_dict(stage-1 checkpoint, strict=False); refine.* keeps
    # its (seeded) init, BN made non-degenerate like the stage-1 reference weights.
    res = net.load_state_dict(sd, strict=False)
    assert not res.unexpected_keys, res.unexpected_keys
    new_keys = list(res.missing_keys)
    assert all(k.startswith("refine.") for k in new_keys), new_keys
    perturb_bn(torch, net.refine, torch.Generator().manual_seed(seed + 1))
    # freeze = True in train_StreamMOS_seg.py
    for p in net.parameters():
      p.requires_grad = False
    for p in net.refine.parameters():
      p.requires_grad = True
  return net, new_keys


def alias_map(net) -> dict[str, str]:
  """state_dict key -> canonical key (named_parameters / named_buffers name) for shared modules."""
  canon = {}
  for name, t in list(net.named_parameters()) + list(net.named_buffers()):
    canon[id(t)] = name
  out = {}
  for name, t in net.state_dict(keep_vars=True).items():
    c = canon.get(id(t), name)
    if c != name:
      out[name] = c
  return out


class LossRecorder:
  """Records, in call order, every value of their criterion (CE_OHEM module) and of
  lovasz_softmax as called from their models module."""

  def __init__(self, torch, net, model_module):
    self.calls: list[tuple[str, float]] = []
    self.mod = model_module
    self._orig = model_module.lovasz_softmax
    orig = self._orig

    def lovasz(*a, **k):
      v = orig(*a, **k)
      self.calls.append(("lovasz", float(v.detach() if hasattr(v, "detach") else v)))
      return v
    self.lovasz = lovasz
    net.criterion_seg_cate.register_forward_hook(
        lambda m, i, o: self.calls.append(("ce", float(o.detach()))))

  def __enter__(self):
    self.mod.lovasz_softmax = self.lovasz
    return self

  def __exit__(self, *exc):
    self.mod.lovasz_softmax = self._orig


def lr_schedule(torch, builder, pOpt, per_epoch_num_iters: int) -> np.ndarray:
  """lr used by optimizer step k, k = 0 .. epochs*per_epoch-1, from their LambdaLR."""
  p = torch.nn.Parameter(torch.zeros(1))
  opt = builder.get_optimizer(pOpt, torch.nn.ParameterList([p]))
  sch = builder.get_scheduler(opt, pOpt, per_epoch_num_iters)
  n = (pOpt.schedule.end_epoch - pOpt.schedule.begin_epoch) * per_epoch_num_iters
  out = np.empty(n, np.float64)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for k in range(n):
      out[k] = opt.param_groups[0]["lr"]
      sch.step()
  return out


def per_epoch_iters(authors_src: str, stage: int, pGen_paper_bs: int) -> tuple[int, int]:
  """(samples, iterations per epoch) of their paper run: DistributedSampler over WORLD_SIZE
  ranks (ceil), DataLoader batches of batch_size_per_gpu (drop_last False, ceil)."""
  import yaml
  with open(os.path.join(authors_src, "datasets", "semantic-kitti.yaml")) as f:
    train = ["%02d" % i for i in yaml.safe_load(f)["split"]["train"]]
  if stage == 1:   # drop_few_static_frames = True: the frames listed in their split file
    with open(os.path.join(authors_src, "config", "train_split_dynamic_pointnumber.txt")) as f:
      n = sum(1 for line in f if line.strip() and line.split()[0] in train)
  else:
    n = sum(KITTI_SCANS[s] for s in train)
  return n, math.ceil(math.ceil(n / WORLD_SIZE) / pGen_paper_bs)


# ------------------------------------------------------------------------------- one stage

def run_stage(torch, args, stage: int) -> dict[str, np.ndarray]:
  authors_src = os.path.abspath(args.authors_src)
  seqs = sorted({s for s, _ in args.samples})
  cwd = os.getcwd()
  wd = make_workdir(authors_src, seqs)
  os.chdir(wd)
  try:
    pGen, pDataset, pModel, pOpt, paper = make_config(authors_src, stage, args.data, args.points,
                                                     len(args.samples), noise=not args.no_noise)
    batch, info = load_batch(torch, stage, pDataset, pGen, args.samples, args.seed)
    builder = importlib.import_module("utils.builder")
    model_module = importlib.import_module("models.StreamMOS" if stage == 1 else "models.StreamMOS_seg")
    backbone = importlib.import_module("networks.backbone")
    net, new_keys = build_model(torch, stage, pModel, args.weights, args.seed)
    net64 = build_model(torch, stage, pModel, args.weights, args.seed)[0] if args.float64 else None
  finally:
    os.chdir(cwd)
    shutil.rmtree(wd, ignore_errors=True)
  out: dict[str, np.ndarray] = {}

  def put(k, v):
    out[k] = np.asarray(v)

  init_sd = {k: v.detach().clone() for k, v in net.state_dict().items()}
  for k in new_keys:
    put(f"init/{k}", init_sd[k].numpy().astype(np.float32 if init_sd[k].is_floating_point() else np.int64))

  # inputs exactly as fed (batch dict after their load_data_to_gpu)
  for k, v in sorted(batch.items()):
    if isinstance(v, torch.Tensor):
      put(f"in/{k}", v.numpy().astype(np.float32))

  # optimizer + scheduler (their builder), lr at step k of the paper schedule
  n_samples, iters = per_epoch_iters(authors_src, stage, paper["batch_size_per_gpu"])
  sched = lr_schedule(torch, builder, pOpt, iters)
  warm = int((pOpt.schedule.end_epoch - pOpt.schedule.begin_epoch) * iters * pOpt.schedule.pct_start)
  k_step = warm if args.lr_step < 0 else args.lr_step
  optimizer = builder.get_optimizer(pOpt, net)
  scheduler = builder.get_scheduler(optimizer, pOpt, iters)
  with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    for _ in range(k_step):
      scheduler.step()
  lr = optimizer.param_groups[0]["lr"]
  assert abs(lr - sched[k_step]) <= 1e-15 * max(lr, 1.0)

  # one training step: their train(): model.train(); loss = model(batch); zero_grad; backward; step
  net.train()
  torch.manual_seed(args.seed)
  fusion_classes = (backbone.CatFusion, backbone.PredBranch)
  with DropoutRecorder(torch, args.seed + 7) as drop, LossRecorder(torch, net, model_module) as losses:
    drop.watch(net, fusion_classes)
    mems = []
    orig_fwd = net.bev_net.forward

    def bev_forward(*a, **k):
      r = orig_fwd(*a, **k)
      mems.append(r[-1].detach().clone())
      return r
    net.bev_net.forward = bev_forward
    preds = []
    h = net.pred_layer.register_forward_hook(lambda m, i, o: preds.append(o.detach().clone()))
    h2 = (net.refine.register_forward_hook(lambda m, i, o: preds.append(o.detach().clone()))
          if stage == 2 else None)
    loss = net(batch)
    h.remove()
    if h2 is not None:
      h2.remove()
    del net.bev_net.forward
    optimizer.zero_grad()
    loss.backward()
  params_before = {n: p.detach().clone() for n, p in net.named_parameters()}
  grads = {n: p.grad.detach().clone() for n, p in net.named_parameters() if p.grad is not None}
  optimizer.step()
  scheduler.step()

  # ---- record
  put("loss/total", np.float32(loss.item()))
  calls = losses.calls
  per_win = 8 if stage == 1 else 2
  assert len(calls) == 3 * per_win, calls
  heads = ["point", "aux0", "aux1", "aux2"] if stage == 1 else ["movable"]
  lov_w, aux_w = 3.0, 1.0 / 3.0
  win_losses = []
  for t in range(3):
    c = calls[t * per_win:(t + 1) * per_win]
    parts = {}
    for j, hname in enumerate(heads):
      assert c[2 * j][0] == "ce" and c[2 * j + 1][0] == "lovasz"
      parts[f"{hname}_ce"] = c[2 * j][1]
      parts[f"{hname}_lovasz"] = c[2 * j + 1][1]
      parts[hname] = c[2 * j][1] + lov_w * c[2 * j + 1][1]
    wl = parts[heads[0]] + (aux_w * (parts["aux0"] + parts["aux1"] + parts["aux2"]) if stage == 1 else 0.0)
    parts["window"] = wl
    win_losses.append(wl)
    for k, v in parts.items():
      put(f"loss/w{t}/{k}", np.float64(v))
  recon = sum(win_losses) / 3.0
  assert abs(recon - loss.item()) <= 1e-5 * abs(loss.item()), (recon, loss.item())
  put("loss/weight/lovasz", np.float64(lov_w))
  put("loss/weight/aux_each", np.float64(aux_w if stage == 1 else 0.0))
  put("loss/weight/window", np.float64(1.0 / 3.0))
  put("loss/ohem/top_ratio", np.float64(net.criterion_seg_cate.top_ratio))
  put("loss/ohem/top_weight", np.float64(net.criterion_seg_cate.top_weight))
  put("loss/ohem/ignore_index", np.int64(net.criterion_seg_cate.ignore_index))

  for t, m in enumerate(mems):   # (B, 128, 64, 64); rows 24-39 unless --full
    m = m.numpy().astype(np.float32)
    put(f"out/w{t}/memory" if args.full else f"out/w{t}/memory_rows24_40", m if args.full else m[:, :, 24:40])
  if stage == 1:
    for t, p in enumerate(preds):
      put(f"out/w{t}/pred_cls", p.numpy().astype(np.float32))
  else:
    for t in range(3):
      put(f"out/w{t}/pred_cls", preds[2 * t].numpy().astype(np.float32))
      put(f"out/w{t}/bf_pred_cls", preds[2 * t + 1].numpy().astype(np.float32))

  names = [n for n, _ in drop.masks]
  per = len(names) // 3
  for i, (name, mask) in enumerate(drop.masks):
    t, j = divmod(i, per)
    put(f"dropout/w{t}/{j}_{name}", np.packbits(mask.reshape(-1)))
    put(f"dropout/w{t}/{j}_{name}.shape", np.asarray(mask.shape, np.int64))

  gsq = 0.0
  for n, g in grads.items():
    put(f"grad/{n}", g.numpy().astype(np.float32))
    gsq += float((g.double() ** 2).sum())
  put("grad_norm", np.float64(math.sqrt(gsq)))
  # parameters after the step: whole for tensors of <= PARAM_AFTER_WHOLE values (every BN,
  # LayerNorm, bias, head and small conv), the first PARAM_AFTER_HEAD flattened values of the
  # larger ones (so every trained tensor is covered); --full: all whole.
  for n, p in net.named_parameters():
    if n in grads or args.all_params_after:
      v = p.detach().numpy().astype(np.float32)
      if args.full or v.size <= PARAM_AFTER_WHOLE:
        put(f"param_after/{n}", v)
      else:
        put(f"param_after_head/{n}", v.reshape(-1)[:PARAM_AFTER_HEAD])
  for n, b in net.named_buffers():
    if n.endswith(("running_mean", "running_var", "num_batches_tracked")):
      put(f"bn_after/{n}", b.numpy().astype(np.float32 if b.is_floating_point() else np.int64))

  put("opt/lr", np.float64(lr))
  put("opt/step_index", np.int64(k_step))
  put("opt/momentum", np.float64(pOpt.optimizer.momentum))
  put("opt/nesterov", np.bool_(pOpt.optimizer.nesterov))
  put("opt/weight_decay", np.float64(pOpt.optimizer.wd))
  put("opt/decayed_params", np.asarray(sorted(grads), dtype=np.str_))
  put("lr/schedule", sched.astype(np.float64))
  put("lr/per_epoch_num_iters", np.int64(iters))
  put("lr/warmup_iters", np.int64(warm))

  meta = {
      "stage": stage, "authors_commit": AUTHORS_COMMIT, "torch": torch.__version__,
      "threads": torch.get_num_threads(), "numpy": np.__version__, "seed": args.seed,
      "samples": info, "points_per_frame": args.points, "noise_std": 0.0 if args.no_noise else 1e-4, "batch_size": len(args.samples),
      "paper_config": paper, "schedule": {
          "type": pOpt.schedule.type, "base_lr": pOpt.optimizer.base_lr,
          "begin_epoch": pOpt.schedule.begin_epoch, "end_epoch": pOpt.schedule.end_epoch,
          "pct_start": pOpt.schedule.pct_start, "step": pOpt.schedule.step,
          "decay_factor": pOpt.schedule.decay_factor, "world_size": WORLD_SIZE,
          "train_samples": n_samples, "per_epoch_num_iters": iters, "warmup_iters": warm},
      "aliases": alias_map(net), "new_keys": new_keys,
      "weights": os.path.basename(args.weights), "weights_sha256": sha256(args.weights),
      "dropout_masks": [f"{t}:{n}" for t, n in enumerate(names)],
  }
  put("meta/json", np.asarray(json.dumps(meta, sort_keys=True)))
  if net64 is not None:
    out64 = float64_gradients(torch, net64, batch, drop.masks, set(grads))
    out64["meta/json"] = np.asarray(json.dumps(
        {"stage": stage, "authors_commit": AUTHORS_COMMIT, "torch": torch.__version__,
         "threads": torch.get_num_threads(), "samples": info, "stored_as": "float32",
         "computed_in": "float64", "loss_float32_step": float(loss.item())}, sort_keys=True))
    return out, out64
  return out, None


def float64_gradients(torch, net, batch, masks, names: set[str]) -> dict[str, np.ndarray]:
  """The same step (same weights, batch and dropout masks) in float64: the exact gradient that
  float32 implementations (theirs and ours) approximate. Stored as float32 (rounding 6e-8)."""
  net = net.to(torch.float64)
  batch64 = {k: (v.to(torch.float64) if isinstance(v, torch.Tensor) and v.is_floating_point() else v)
             for k, v in batch.items()}
  net.train()
  with Float64(torch), DropoutReplayer(torch, masks) as replay:
    loss = net(batch64)
    loss.backward()
  assert replay.i == len(masks), (replay.i, len(masks))
  out = {"loss/total": np.float64(loss.item())}
  gsq = 0.0
  for n, p in net.named_parameters():
    if p.grad is not None:
      assert n in names, n
      out[f"grad64/{n}"] = p.grad.numpy().astype(np.float32)
      gsq += float((p.grad ** 2).sum())
  assert set(k[len("grad64/"):] for k in out if k.startswith("grad64/")) == names
  out["grad_norm"] = np.float64(math.sqrt(gsq))
  return out


def sha256(path: str) -> str:
  h = hashlib.sha256()
  with open(path, "rb") as f:
    for chunk in iter(lambda: f.read(1 << 20), b""):
      h.update(chunk)
  return h.hexdigest()


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--authors-src", required=True, help="checkout of MinChoi0129/StreamMOS at b5c890ab")
  ap.add_argument("--data", default=os.path.join(REPO, "..", "shared", "data", "semantickitti-train"))
  ap.add_argument("--weights", default=os.path.join(REPO, "..", "shared", "reference", "authors-parity",
                                                    "state_dict_stage1.npz"))
  ap.add_argument("--out-dir", default=os.path.join(REPO, "tests", "data"))
  ap.add_argument("--stage", type=int, choices=(1, 2), action="append",
                  help="stage(s) to make (default both)")
  ap.add_argument("--sample1", action="append", default=None,
                  help="stage 1: SEQ/SCAN of a batch element (current frame of the newest window); "
                       "repeat for a larger batch (default 02/000009: 425 moving points)")
  ap.add_argument("--sample2", action="append", default=None,
                  help="stage 2: as --sample1 (default 00/000009: parked and moving cars)")
  ap.add_argument("--points", type=int, default=20000, help="frame_point_num (theirs: 130000)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--lr-step", type=int, default=-1,
                  help="schedule step whose lr the optimizer step uses (-1: first after warm-up)")
  ap.add_argument("--all-params-after", action="store_true",
                  help="also record frozen / unused parameters after the step")
  ap.add_argument("--no-noise", action="store_true",
                  help="per-point jitter off too (then duplicated points tie in the max scatter)")
  ap.add_argument("--full", action="store_true",
                  help="whole memories and whole parameters after the step (larger file)")
  ap.add_argument("--threads", type=int, default=1)
  ap.add_argument("--no-float64", dest="float64", action="store_false",
                  help="skip the float64 replay of the step (authors_train_golden_stage*_grad64.npz)")
  ap.add_argument("--suffix", default="", help="appended to the output file names")
  args = ap.parse_args(argv)
  samples = {1: args.sample1 or ["02/000009"], 2: args.sample2 or ["00/000009"]}
  torch = setup_environment(args.authors_src, args.threads)
  os.makedirs(args.out_dir, exist_ok=True)
  for stage in (args.stage or [1, 2]):
    args.samples = [tuple(s.split("/")) for s in samples[stage]]
    out, out64 = run_stage(torch, args, stage)
    path = os.path.join(args.out_dir, f"authors_train_golden_stage{stage}{args.suffix}.npz")
    np.savez_compressed(path, **out)
    print(f"stage {stage}: loss {float(out['loss/total']):.6f}, grad norm {float(out['grad_norm']):.6f}, "
          f"{len(out)} arrays -> {path} ({os.path.getsize(path) / 2**20:.1f} MiB)")
    if out64 is not None:
      path64 = path[:-len(".npz")] + "_grad64.npz"
      np.savez_compressed(path64, **out64)
      print(f"stage {stage} float64: loss {float(out64['loss/total']):.9f}, grad norm "
            f"{float(out64['grad_norm']):.6f} -> {path64} ({os.path.getsize(path64) / 2**20:.1f} MiB)")


if __name__ == "__main__":
  main()
