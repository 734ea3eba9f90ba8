"""How far back does the feature memory matter? Two probes on a trained (or any) network.

(b) `gradient_probe`: ||d loss_t / d mem_{t-k}|| for k = 1..K, where mem_{t-k} is the memory the
    network holds after frame t-k (the input of frame t-k+1) and loss_t is frame t's point loss
    (losses.point_loss of the motion logits against the MOS labels on the valid current points,
    inference-mode BN, no dropout). The memory is streamed from the sequence start to t-K with the
    jitted eval step; frames t-K+1..t run inside one differentiated `lax.scan` in which a zero
    perturbation eps_j is added to the memory entering each window, so one backward pass gives
    d loss_t / d mem for every k at once (d loss / d eps_j = d loss / d mem_j). One compile for all k.
(c) `reset_probe`: moving IoU (raw, V) when the memory is reset every k frames
    (config.eval.feature_memory_reset_every = k; -1: never).
(a) is the run-length table of the runner (training with T windows per sample).
"""
from __future__ import annotations

import json
import math
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.checkpoint.loading import load_model
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation.run import evaluate
from streammos_jax.model import streammos as model
from streammos_jax.segment import Segmenter
from streammos_jax.segment.network import make_eval_step
from streammos_jax.synthetic.simulate import ensure_generated
from streammos_jax.training import losses


def make_grad_fn(config, num_windows: int, unroll: int | bool = 1, remat: bool = True):
  """Jitted `(variables, mem0, feats_KxFxPx7, valid_KxFxP, labels_P) -> (loss, norm_K)`.

  norm_K[j] = ||d loss / d memory entering window j|| (window K-1 is the target frame, so
  norm_K[K - k] belongs to k frames back). `remat` recomputes each window in the backward pass.
  """
  cfg_train = config.train

  def loss_of_eps(eps_KxBxHWxC, variables, mem0, feats_KxFxPx7, valid_KxFxP, labels_P):
    params, bs = variables["params"], variables["batch_stats"]

    def step(mem, f, v):
      out, new_mem, _ = model.stream_step(config, params, bs, mem, {"feats_BxFxPx7": f[None],
                                                                     "valid_BxFxP": v[None]}, train=False)
      return out["motion_BxPx3"][0], new_mem

    step_fn = jax.checkpoint(step) if remat else step

    def body(mem, xs):
      eps, f, v = xs
      logits_Px3, new_mem = step_fn(mem + eps, f, v)
      return new_mem, logits_Px3

    _, logits_KxPx3 = jax.lax.scan(body, mem0, (eps_KxBxHWxC, feats_KxFxPx7, valid_KxFxP), unroll=unroll)
    return losses.point_loss(logits_KxPx3[-1], labels_P, valid_KxFxP[-1, 0], cfg_train)

  def fn(variables, mem0, feats_KxFxPx7, valid_KxFxP, labels_P):
    eps = jnp.zeros((num_windows,) + mem0.shape, mem0.dtype)
    loss, g = jax.value_and_grad(loss_of_eps)(eps, variables, mem0, feats_KxFxPx7, valid_KxFxP, labels_P)
    return loss, jnp.sqrt(jnp.sum(jnp.square(g), axis=tuple(range(1, g.ndim))))

  assert num_windows >= 1
  return jax.jit(fn)


def pick_targets(dataset, seq: str, k_max: int, num_targets: int) -> list[int]:
  """Labelled frames at positions >= k_max, evenly spaced over the sequence (frame indices)."""
  order = dataset.sequence_frames(seq)
  cand = [idx for p, idx in enumerate(order) if p >= k_max and dataset.has_labels(seq, idx)]
  if not cand:
    raise ValueError(f"gradient_probe: sequence {seq} has no labelled frame at position >= {k_max} "
                     f"({len(order)} frames)")
  picks = np.unique(np.linspace(0, len(cand) - 1, min(num_targets, len(cand))).round().astype(int))
  return [cand[i] for i in picks]


def _window(dataset, seq: str, idx: int) -> dict:
  return dataset.window(seq, idx, mode="eval")


def gradient_probe(config, variables, dataset, seq: str, ks: Sequence[int] = range(1, 17), num_targets: int = 8,
                   unroll: int | bool | None = None, remat: bool = True) -> dict:
  """Mean and std over target frames of ||d loss_t / d mem_{t-k}|| for each k in `ks`.

  Returns {'ks', 'grad_norm_mean': {k: float}, 'grad_norm_std': {k: float}, 'targets' (frame
  indices), 'loss_mean', 'seq', 'per_target': {k: [norm per target]}}.
  unroll: the scan's (default config.model.scan_unroll, else 1 = rolled, one compiled window).
  """
  ks = sorted({int(k) for k in ks})
  if not ks or ks[0] < 1:
    raise ValueError(f"gradient_probe: ks must be positive, got {ks}")
  k_max = ks[-1]
  if unroll is None:
    unroll = config.model.scan_unroll or 1
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  order = dataset.sequence_frames(seq)
  position = {idx: p for p, idx in enumerate(order)}
  targets = pick_targets(dataset, seq, k_max, num_targets)
  snap_at = {position[t] - k_max: t for t in targets}   # memory after this position feeds target t

  eval_step = make_eval_step(config)
  mem = model.initial_memory(variables["params"], config, 1)
  start_mem = {}
  for p in range(max(snap_at) + 1):
    w = _window(dataset, seq, order[p])
    _, _, mem = eval_step(variables, mem, {"feats_BxFxPx7": w["feats_FxPx7"][None],
                                           "valid_BxFxP": w["valid_FxP"][None]})
    if p in snap_at:
      start_mem[snap_at[p]] = mem

  grad_fn = make_grad_fn(config, k_max, unroll=unroll, remat=remat)
  norms, loss_vals = [], []
  for t in targets:
    ws = [_window(dataset, seq, order[q]) for q in range(position[t] - k_max + 1, position[t] + 1)]
    feats = np.stack([w["feats_FxPx7"] for w in ws])
    valid = np.stack([w["valid_FxP"] for w in ws])
    loss, norm_K = grad_fn(variables, start_mem[t], feats, valid, ws[-1]["mos_P"])
    norms.append(np.asarray(norm_K, np.float64))
    loss_vals.append(float(loss))
  norms_TxK = np.stack(norms)
  per = {k: norms_TxK[:, k_max - k] for k in ks}
  return {"seq": seq, "ks": ks, "targets": targets,
          "grad_norm_mean": {k: float(v.mean()) for k, v in per.items()},
          "grad_norm_std": {k: float(v.std()) for k, v in per.items()},
          "per_target": {k: [float(x) for x in v] for k, v in per.items()},
          "loss_mean": float(np.mean(loss_vals))}


def reset_probe(config, variables, dataset, ks: Sequence[int] = (1, 2, 4, 8, 16, -1), max_frames: int = -1,
                progress: bool = False) -> dict:
  """{k: {'raw', 'V'[, 'VI']}} moving IoU with the memory reset every k frames (-1: never)."""
  out = {}
  for k in ks:
    cfg = config.copy_and_resolve_references()
    cfg.eval.feature_memory_reset_every = int(k)
    res = evaluate(Segmenter(cfg, variables), kitti_frames(dataset.root, dataset.sequences, max_frames),
                   progress=progress)
    out[int(k)] = {v: float(x) for v, x in res.get("moving_iou", {}).items()}
  return out


def save_plots(out_dir: str, grad: dict | None, reset: dict | None, title: str = "") -> list[str]:
  """gradient_probe.png (log scale) and reset_probe.png; returns the paths written."""
  from streammos_jax.evaluation.render import save_curve_plot
  paths = []
  if grad:
    ks = np.array(grad["ks"], float)
    mean = np.array([grad["grad_norm_mean"][k] for k in grad["ks"]])
    path = os.path.join(out_dir, "gradient_probe.png")
    save_curve_plot(path, {"mean over targets": (ks, np.where(mean > 0, mean, np.nan))}, "k (frames back)",
                    "||d loss_t / d memory_{t-k}||", f"gradient probe {title}".strip(), logy=True)
    paths.append(path)
  if reset:
    pos = sorted(k for k in reset if k > 0)
    never_x = 2 * (pos[-1] if pos else 1)
    xs = np.array(pos + ([never_x] if -1 in reset else []), float)
    keys = pos + ([-1] if -1 in reset else [])
    series = {v: (xs, np.array([100 * reset[k].get(v, np.nan) for k in keys]))
              for v in next(iter(reset.values()))}
    path = os.path.join(out_dir, "reset_probe.png")
    save_curve_plot(path, series, f"memory reset every k frames (never at k = {never_x})", "moving IoU (%)",
                    f"reset probe {title}".strip())
    paths.append(path)
  return paths


def format_markdown(grad: dict | None, reset: dict | None, header: str = "") -> str:
  lines = [header, ""] if header else []
  if grad:
    lines += [f"Gradient probe (sequence {grad['seq']}, {len(grad['targets'])} target frames; "
              f"mean loss {grad['loss_mean']:.4f})", "", "| k | mean ‖dL_t / dm_{t-k}‖ | std |", "|---:|---:|---:|"]
    lines += [f"| {k} | {grad['grad_norm_mean'][k]:.3e} | {grad['grad_norm_std'][k]:.3e} |" for k in grad["ks"]]
    lines.append("")
  if reset:
    outs = list(next(iter(reset.values())))
    lines += ["Reset probe (moving IoU %)", "", "| reset every k | " + " | ".join(outs) + " |",
              "|---:|" + "---:|" * len(outs)]
    for k, v in reset.items():
      lines.append(f"| {'never' if k < 0 else k} | "
                   + " | ".join("—" if not math.isfinite(v.get(o, float('nan'))) else f"{100 * v[o]:.1f}"
                                for o in outs) + " |")
  return "\n".join(lines)


def resolve_checkpoint(path: str) -> str:
  """A model folder; a runner variant folder whose network lives elsewhere (shared training)
  resolves to the model folder named in its result.json."""
  has_stage = any(os.path.isdir(os.path.join(path, f"stage{n}")) for n in (1, 2))
  result = os.path.join(path, "result.json")
  if not has_stage and os.path.isfile(result):
    with open(result) as f:
      model_dir = json.load(f).get("model_dir")
    if model_dir:
      return model_dir
  return path


def run(checkpoint: str, out_dir: str, overrides: Sequence[str] = (), split: str = "val", seq: str | None = None,
        ks: Sequence[int] = range(1, 17), reset_ks: Sequence[int] = (1, 2, 4, 8, 16, -1), num_targets: int = 8,
        stage: int | None = None, max_frames: int = -1, progress: bool = True) -> dict:
  """Both probes on a trained model folder; writes memory_probe.json / .md and the PNGs to out_dir."""
  config, variables, stage, step_dir = load_model(resolve_checkpoint(checkpoint), stage=stage,
                                                  overrides=overrides)
  ensure_generated(config)
  seqs = list(config.data[f"{split}_sequences"])
  seq = seq or seqs[0]
  grad = None
  if ks:
    if progress:
      print(f"gradient probe on sequence {seq}, k = {min(ks)}..{max(ks)}", flush=True)
    grad = gradient_probe(config, variables, SemanticKittiSequences(config.data.root, [seq], config), seq, ks,
                          num_targets)
  reset = None
  if reset_ks:
    if progress:
      print(f"reset probe on {split} ({','.join(seqs)}), k in {list(reset_ks)}", flush=True)
    reset = reset_probe(config, variables, SemanticKittiSequences(config.data.root, seqs, config), reset_ks,
                        max_frames, progress)
  os.makedirs(out_dir, exist_ok=True)
  result = {"checkpoint": step_dir, "stage": stage, "split": split, "overrides": list(overrides),
            "gradient_probe": grad, "reset_probe": reset}
  with open(os.path.join(out_dir, "memory_probe.json"), "w") as f:
    json.dump(result, f, indent=2, default=float)
  result["plots"] = save_plots(out_dir, grad, reset, os.path.basename(os.path.normpath(checkpoint)))
  md = format_markdown(grad, reset, f"### memory probes: {step_dir} (stage {stage})")
  with open(os.path.join(out_dir, "memory_probe.md"), "w") as f:
    f.write(md + "\n")
  result["markdown"] = md
  return result
