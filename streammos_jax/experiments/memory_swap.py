"""How much does the output depend on WHICH memory the network holds? Two probes.

(d) `swap_probe`: the streamed evaluation with the memory entering every frame replaced (open
    loop: the network's own new memory is thrown away each frame) by
      - 'reset':      the learned start-of-stream embedding (the reset probe at k = 1);
      - 'stale_k':    the memory the carried stream held k frames earlier (another time);
      - 'other_seq':  the memory another sequence's carried stream held at the same position
                      (the split's next sequence; a split of one sequence takes `donor_seqs`);
    against 'carried' (the normal stream). Reports moving IoU (raw, V) and how many points change
    their raw label against the carried stream (the most sensitive number: IoU can stay put while
    labels change both ways).
(e) `attention_probe`: how far the deformable layers' sampling locations (pixels of the memory
    grid) and attention weights move when the query (the memory) is replaced, layer by layer,
    next to how much the fused memory H_t and the motion output move, and the size of the
    attention's update against the query it is added to (|DeformAttn(q)| / |q|, the residual
    that post-LN mixes).
Both take any variables: a trained model's, or the authors' golden weights (tests, docs/RESULTS.md).
"""
from __future__ import annotations

import json
import math
import os
from typing import Callable, Iterable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation import metric
from streammos_jax.evaluation.run import Scorer, evaluate
from streammos_jax.model import streammos as model
from streammos_jax.segment import Segmenter
from streammos_jax.segment.network import make_eval_step



class MemoryTap:
  """An eval step that records the memory entering each call and can replace it.

  `donor(t, memory) -> memory` gives the memory to use at the t-th call (t counts calls of this
  tap, i.e. frames of the stream); None keeps the one the predictor carried."""

  def __init__(self, step_fn: Callable, donor: Callable[[int, jax.Array], jax.Array] | None = None):
    self.step_fn, self.donor = step_fn, donor
    self.entering: list[np.ndarray] = []
    self.t = 0

  def __call__(self, variables, memory, batch):
    self.entering.append(np.asarray(memory))
    if self.donor is not None:
      memory = self.donor(self.t, memory)
    self.t += 1
    return self.step_fn(variables, memory, batch)


def hide_past_step(step_fn: Callable) -> Callable:
  """The eval step with every past frame of the window marked invalid: the network sees the current
  scan only, and the memory is its one cue of motion (the evaluation side of
  `train.hide_past_frames`)."""

  def step(variables, memory, batch):
    valid = batch["valid_BxFxP"]
    return step_fn(variables, memory, {**batch, "valid_BxFxP": valid & (np.arange(valid.shape[1]) == 0)[None, :, None]})

  return step


class _Labels:
  """A sink keeping every frame's raw labels (to count flips against another run)."""

  def __init__(self):
    self.raw: dict = {}

  def add(self, frame, labels, seg=None) -> None:
    self.raw[(frame.seq, frame.idx)] = np.asarray(labels["raw"]).copy()


def _run(config, variables, root: str, seq: str, step_fn, donor, scorer: Scorer, max_frames: int,
         progress: bool) -> tuple[MemoryTap, _Labels]:
  cfg = config.copy_and_resolve_references()
  cfg.eval.feature_memory_reset_every = -1
  tap = MemoryTap(step_fn, donor)
  sink = _Labels()
  seg = Segmenter(cfg, variables, variants=("raw", "V"), step_fn=tap)
  evaluate(seg, kitti_frames(root, [seq], max_frames), progress=progress, scorer=scorer, sinks=[sink])
  return tap, sink


def swap_probe(config, variables, root: str, seqs: Sequence[str], stale_ks: Iterable[int] = (5, 20),
               donor_seqs: Sequence[str] = (), max_frames: int = -1, progress: bool = False,
               step_fn: Callable | None = None, hide_past: bool = False) -> dict:
  """{'modes': {mode: {'raw', 'V', 'flip' (share of points whose raw label differs from carried),
  'flip_moving' (share of the carried run's moving predictions that change)}}} over `seqs`.
  `step_fn`: the eval step (default `make_eval_step(config)`; tests give a fake one); `hide_past`:
  every window without its past frames (`hide_past_step`)."""
  seqs = list(seqs)
  donors = list(donor_seqs) or (seqs[1:] + seqs[:1] if len(seqs) > 1 else [])
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  step_fn = step_fn or make_eval_step(config)
  if hide_past:
    step_fn = hide_past_step(step_fn)
  init = model.initial_memory(variables["params"], config, 1)
  carried_mem, carried_raw, scorers = {}, {}, {}

  def scorer(mode: str) -> Scorer:
    return scorers.setdefault(mode, Scorer(("raw", "V")))

  for seq in dict.fromkeys(seqs + donors):
    tap, sink = _run(config, variables, root, seq, step_fn, None,
                     scorer("carried") if seq in seqs else Scorer(("raw", "V")), max_frames, progress)
    carried_mem[seq], carried_raw[seq] = tap.entering, sink.raw

  runs: dict[str, Callable[[str], Callable | None]] = {"reset": lambda seq: (lambda t, m: init)}
  for k in stale_ks:
    runs[f"stale_{k}"] = lambda seq, k=k: (
        lambda t, m: jnp.asarray(carried_mem[seq][t - k]) if t >= k else init)
  if donors:
    pair = dict(zip(seqs, donors))
    runs["other_seq"] = lambda seq: (
        lambda t, m: jnp.asarray(carried_mem[pair[seq]][t % len(carried_mem[pair[seq]])]))
  flips = {}
  for mode, donor_of in runs.items():
    changed = moved = total = moving = 0
    for seq in seqs:
      _, sink = _run(config, variables, root, seq, step_fn, donor_of(seq), scorer(mode), max_frames,
                     progress)
      for key, raw in sink.raw.items():
        ref = carried_raw[seq][key]
        changed += int(np.count_nonzero(raw != ref))
        total += raw.size
        mov = ref == metric.MOVING
        moving += int(mov.sum())
        moved += int(np.count_nonzero(raw[mov] != metric.MOVING))
    flips[mode] = (changed / max(total, 1), moved / moving if moving else float("nan"))
  out = {"seqs": seqs, "hide_past": hide_past, "donors": dict(zip(seqs, donors)) if donors else {}, "modes": {}}
  out["modes"]["carried"] = {**_ious(scorers["carried"]), "flip": 0.0, "flip_moving": 0.0}
  for mode in runs:
    out["modes"][mode] = {**_ious(scorers[mode]), "flip": flips[mode][0], "flip_moving": flips[mode][1]}
  return out


def _ious(scorer: Scorer) -> dict:
  res = scorer.result().get("moving_iou", {})
  return {k: float(v) for k, v in res.items()}


def _fusion_tensors(inter: dict, layers: int) -> dict:
  """Each deformable layer's sampling locations, attention weights, attention update and query."""
  fusion = inter["fusion"]
  out = {}
  for i in range(layers):
    lay = fusion[f"layer{i}"]
    att = lay["DeformAttn_0"]
    out[i] = {"loc": np.asarray(att["sampling_locations_BxQxLxKx2"][0]),
              "attn": np.asarray(att["attention_weights_BxQxLxK"][0]),
              "update": np.asarray(att["__call__"][0]), "out": np.asarray(lay["__call__"][0])}
  return out


def attention_probe(config, variables, windows: Sequence[dict], memories: dict[str, Sequence],
                    reference: str = "carried") -> dict:
  """Per replacement memory: mean |d sampling location| (memory-grid pixels), mean total-variation
  distance of the attention weights (0.5 sum |d a| over a head's points; 0: same, 1: disjoint),
  relative change of H_t and of the motion softmax, per layer; plus |update| / |query| per layer.

  windows: eval windows (`feats_FxPx7`, `valid_FxP`, optional `coords_FxPx4`); memories: {name:
  the memory entering each window}, one of them named `reference`.
  """
  params, bs = variables["params"], variables.get("batch_stats", {})
  layers = int(config.model.fusion_layers)
  if config.model.fusion != "deform":
    raise ValueError(f"attention_probe: model.fusion={config.model.fusion!r} has no deformable layers")

  @jax.jit
  def inspect(mem, window):
    return model.stream_step_inspect(config, params, bs, mem, window)

  def batch(w):
    out = {"feats_BxFxPx7": w["feats_FxPx7"][None], "valid_BxFxP": w["valid_FxP"][None]}
    if "coords_FxPx4" in w:
      out["coords_BxFxPx4"] = w["coords_FxPx4"][None]
    return out

  runs = {}
  for name, mems in memories.items():
    per = []
    for w, m in zip(windows, mems):
      out, new_mem, inter = inspect(jnp.asarray(m), batch(w))
      valid = np.asarray(w["valid_FxP"][0], bool)
      per.append({"fusion": _fusion_tensors(jax.tree_util.tree_map(np.asarray, inter), layers),
                  "h": np.asarray(new_mem[0]), "mem_in": np.asarray(m[0]),
                  "probs": np.asarray(jax.nn.softmax(out["motion_BxPx3"][0], -1))[valid]})
    runs[name] = per
  ref = runs[reference]
  result = {"reference": reference, "frames": len(windows), "layers": layers, "replaced": {},
            "update_over_query": {}}
  for i in range(layers):
    ratios = []
    for r in ref:
      q = r["mem_in"] if i == 0 else r["fusion"][i - 1]["out"]
      upd = np.linalg.norm(r["fusion"][i]["update"], axis=-1)
      ratios.append(float(np.mean(upd / np.maximum(np.linalg.norm(q, axis=-1), 1e-12))))
    result["update_over_query"][i] = float(np.mean(ratios))
  for name, per in runs.items():
    if name == reference:
      continue
    row = {"loc_px": {}, "attn_tv": {}}
    for i in range(layers):
      row["loc_px"][i] = float(np.mean([np.linalg.norm(a["fusion"][i]["loc"] - b["fusion"][i]["loc"], axis=-1).mean()
                                         for a, b in zip(per, ref)]))
      row["attn_tv"][i] = float(np.mean([0.5 * np.abs(a["fusion"][i]["attn"] - b["fusion"][i]["attn"]).sum(-1).mean()
                                         for a, b in zip(per, ref)]))
    row["mem_in_rel"] = _rel_mean([(a["mem_in"], b["mem_in"]) for a, b in zip(per, ref)])
    row["h_rel"] = _rel_mean([(a["h"], b["h"]) for a, b in zip(per, ref)])
    row["probs_abs"] = float(np.mean([np.abs(a["probs"] - b["probs"]).sum(-1).mean() / 2 for a, b in zip(per, ref)]))
    row["label_flip"] = float(np.mean([np.mean(a["probs"].argmax(-1) != b["probs"].argmax(-1))
                                       for a, b in zip(per, ref)]))
    result["replaced"][name] = row
  return result


def _rel_mean(pairs) -> float:
  return float(np.mean([np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30) for a, b in pairs]))


def format_markdown(swap: dict | None, attn: dict | None, header: str = "") -> str:
  lines = [header, ""] if header else []
  if swap:
    hidden = "; past frames hidden" if swap.get("hide_past") else ""
    lines += [f"Swap probe (sequences {','.join(swap['seqs'])}; memory replaced before every frame{hidden})", "",
              "| memory entering each frame | raw IoU | V IoU | labels changed | moving predictions lost |",
              "|---|---:|---:|---:|---:|"]
    for mode, r in swap["modes"].items():
      lines.append(f"| {mode} | {_pct(r.get('raw'))} | {_pct(r.get('V'))} | {100 * r['flip']:.3f} % | "
                   f"{_pct(r['flip_moving'], 2)} % |")
    lines.append("")
  if attn:
    n = attn["layers"]
    lines += [f"Attention probe ({attn['frames']} frames; against the {attn['reference']} memory)", "",
              "| memory | " + " | ".join(f"layer {i} loc moved (px) | layer {i} attn TV" for i in range(n))
              + " | memory in, rel. change | H_t rel. change | motion softmax TV | labels changed |",
              "|---|" + "---:|" * (2 * n + 4)]
    for name, r in attn["replaced"].items():
      cells = []
      for i in range(n):
        cells += [f"{r['loc_px'][i]:.3g}", f"{r['attn_tv'][i]:.3g}"]
      lines.append(f"| {name} | " + " | ".join(cells) + f" | {r['mem_in_rel']:.3g} | {r['h_rel']:.3g} | "
                   f"{r['probs_abs']:.3g} | {100 * r['label_flip']:.3f} % |")
    lines += ["", "|DeformAttn(q)| / |q| per layer (layer 0's query is the memory): "
              + ", ".join(f"{attn['update_over_query'][i]:.3g}" for i in range(n))]
  return "\n".join(lines)


def _pct(x, nd: int = 2) -> str:
  return "—" if x is None or not math.isfinite(x) else f"{100 * x:.{nd}f}"


def golden_windows(golden_dir: str, config) -> list[dict]:
  """The two streamed steps of ../shared/reference/authors-parity as eval windows (real scans of
  sequence 00; each frame's last 500 points are the authors' val padding)."""
  from streammos_jax.data.features import point_coords, point_features
  g = np.load(os.path.join(golden_dir, "golden_stage1.npz"))
  out = []
  for k in ("s0", "s1"):
    raw = g[f"{k}/in/raw_points_xyzi"]
    feats = point_features(raw[:, :3], raw[:, 3], config.grid).reshape(3, -1, 7)
    coords = point_coords(raw[:, :3], config.grid, config.sensor).reshape(3, -1, 4)
    valid = np.zeros(feats.shape[:2], bool)
    valid[:, :feats.shape[1] - 500] = True
    out.append({"feats_FxPx7": feats, "valid_FxP": valid, "coords_FxPx4": coords})
  return out


def golden_attention_probe(golden_dir: str) -> dict:
  """The attention probe on the authors' weights (the golden's non-degenerate initialisation) at
  their step 1: the memory their step 0 wrote against the learned query (reset) and against the
  same memory with its tokens shuffled (another place)."""
  from configs import streammos_v
  from streammos_jax.convert_torch import convert, load_state_dict
  config = streammos_v.get_config()
  variables, _ = convert(load_state_dict(os.path.join(golden_dir, "state_dict_stage1.npz")), config, stage=1)
  w0, w1 = golden_windows(golden_dir, config)
  init = model.initial_memory(variables["params"], config, 1)
  batch0 = {"feats_BxFxPx7": w0["feats_FxPx7"][None], "valid_BxFxP": w0["valid_FxP"][None],
            "coords_BxFxPx4": w0["coords_FxPx4"][None]}
  _, mem1, _ = jax.jit(lambda m, w: model.stream_step(config, variables["params"], variables["batch_stats"], m, w,
                                                      train=False))(init, batch0)
  perm = np.random.default_rng(0).permutation(mem1.shape[1])
  return attention_probe(config, variables, [w1], {"carried": [mem1], "reset": [init],
                                                   "shuffled": [mem1[:, perm]]})


def run(checkpoint: str, out_dir: str, overrides: Sequence[str] = (), split: str = "test",
        stale_ks: Sequence[int] = (5, 20), donor_split: str = "val", attention_frames: int = 8,
        stage: int | None = None, max_frames: int = -1, progress: bool = True, hide_past: bool = False) -> dict:
  """Both probes on a trained model folder: the swap probe over the split's sequences (the
  `donor_split` lends the other-sequence memory), the attention probe on `attention_frames` frames
  of the split's first sequence; writes memory_swap.json / .md to out_dir."""
  from streammos_jax.checkpoint.loading import load_model
  from streammos_jax.data.dataset import SemanticKittiSequences
  from streammos_jax.experiments.memory_probe import resolve_checkpoint
  from streammos_jax.synthetic.simulate import ensure_generated
  config, variables, stage, step_dir = load_model(resolve_checkpoint(checkpoint), stage=stage,
                                                  overrides=overrides)
  ensure_generated(config)
  seqs = list(config.data[f"{split}_sequences"])
  donors = list(config.data[f"{donor_split}_sequences"])
  donors = (donors * len(seqs))[:len(seqs)]
  swap = swap_probe(config, variables, config.data.root, seqs, stale_ks, donors, max_frames, progress,
                    hide_past=hide_past)
  attn = None
  if config.model.fusion == "deform" and attention_frames > 0:
    ds = SemanticKittiSequences(config.data.root, [seqs[0], donors[0]], config)
    order = ds.sequence_frames(seqs[0])
    picks = np.unique(np.linspace(max(stale_ks, default=0), len(order) - 1, attention_frames).round().astype(int))
    carried = _carried_memories(config, variables, ds, seqs[0])
    donor_mem = _carried_memories(config, variables, ds, donors[0])
    init = model.initial_memory(variables["params"], config, 1)
    mems = {"carried": [carried[p] for p in picks], "reset": [init] * len(picks),
            "other_seq": [donor_mem[p % len(donor_mem)] for p in picks]}
    for k in stale_ks:
      mems[f"stale_{k}"] = [carried[p - k] if p >= k else init for p in picks]
    attn = attention_probe(config, variables, [ds.window(seqs[0], order[p], mode="eval") for p in picks], mems)
  os.makedirs(out_dir, exist_ok=True)
  result = {"checkpoint": step_dir, "stage": stage, "split": split, "overrides": list(overrides),
            "swap_probe": swap, "attention_probe": attn}
  with open(os.path.join(out_dir, "memory_swap.json"), "w") as f:
    json.dump(result, f, indent=2, default=float)
  md = format_markdown(swap, attn, f"### memory swap and attention probes: {step_dir} (stage {stage})")
  with open(os.path.join(out_dir, "memory_swap.md"), "w") as f:
    f.write(md + "\n")
  result["markdown"] = md
  return result


def _carried_memories(config, variables, dataset, seq: str) -> list:
  """The memory entering every frame of `seq` when the stream starts at its first frame."""
  step = make_eval_step(config)
  variables = {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}
  mem = model.initial_memory(variables["params"], config, 1)
  out = []
  for idx in dataset.sequence_frames(seq):
    out.append(mem)
    w = dataset.window(seq, idx, mode="eval")
    _, _, mem = step(variables, mem, {"feats_BxFxPx7": w["feats_FxPx7"][None], "valid_BxFxP": w["valid_FxP"][None],
                                      "coords_BxFxPx4": w["coords_FxPx4"][None]})
  return out
