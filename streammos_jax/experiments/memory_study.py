"""Controlled trainings for "Does the memory work?" (docs/RESULTS.md): one change of the training
recipe per row, each scored with the memory carried and with it reset before every frame.

    python -m streammos_jax.experiments --table memory --config configs/ablation_memory.py \
        --workdir runs/memory [--variants base,oldest_first] [--set seed=1]

Each row trains stage 1 into WORKDIR/<variant>[-s<seed>] (resumable; a finished training is not
redone) and evaluates it on simulated val 04 and test 05 of the config's data, and on test 05 of
the simulator's memory preset (`data/synthetic_memory`: slow, stop-and-go and re-appearing movers)
when that folder exists. The reset cost is carried minus reset IoU (points).
"""
from __future__ import annotations

import json
import math
import os
import time
from typing import Sequence

from streammos_jax.checkpoint.loading import load_model
from streammos_jax.config import stage_config
from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation.run import evaluate
from streammos_jax.experiments import runner
from streammos_jax.experiments import variants as V
from streammos_jax.segment import Segmenter
from streammos_jax.segment.network import make_eval_step
from streammos_jax.synthetic.simulate import ensure_generated
from streammos_jax.training.train_loop import train

MEMORY_ROOT = "data/synthetic_memory"

MEMORY = (
    V.Variant("base", (), report="raw", default=True,
              paper_note="the authors' recipe: windows newest first, T = 3, aux head on H_t"),
    V.Variant("oldest_first", ("data.window_order=oldest_first",), report="raw",
              paper_note="windows oldest first: the memory flows forward in time, as at inference"),
    V.Variant("t6", ("data.run_length=6",), report="raw", paper_note="T = 6 windows per sample"),
    V.Variant("mem_next", ("model.aux_mem_next=True",), report="raw",
              paper_note="4th aux head: frame t's BEV labels from the memory H_{t-1} alone"),
    V.Variant("hide_past", ("train.hide_past_frames=0.5",), report="raw",
              paper_note="half the runs without their past frames: motion only through the memory"),
    V.Variant("memory_sim", (f"data.root={MEMORY_ROOT}", "data.synthetic_preset=small_memory"),
              report="raw", paper_note="trained on the simulator's memory preset"),
)


def _seed_suffix(config) -> str:
  return "" if int(config.seed) == 0 else f"-s{int(config.seed)}"


def evaluations(config, memory_root: str | None = MEMORY_ROOT, std_root: str = "data/synthetic"
                ) -> list[tuple[str, str, str]]:
  """(label, data root, split) of every scoring: val and test of the config's data, then the
  memory preset's test when it is generated (or, for a model trained on it, the standard test)."""
  root = config.data.root
  out = [("val", root, "val"), ("test", root, "test")]
  if not memory_root:
    return out
  if os.path.normpath(root) == os.path.normpath(memory_root):
    if os.path.isdir(os.path.join(std_root, "sequences")):
      out.append(("std_test", std_root, "test"))
  elif os.path.isdir(os.path.join(memory_root, "sequences")):
    out.append(("memsim_test", memory_root, "test"))
  return out


def run_row(base, workdir: str, variant: V.Variant, overrides: Sequence[str] = (), max_frames: int = -1,
            progress: bool = True, memory_root: str | None = MEMORY_ROOT) -> dict:
  """Trains (or finds) one row's network and scores it carried and reset; writes its result.json."""
  config = runner.variant_config(base, variant, overrides)
  ensure_generated(config)
  name = variant.name + _seed_suffix(config)
  model_dir = os.path.join(workdir, name)
  path = os.path.join(model_dir, "result.json")
  if os.path.isfile(path):
    with open(path) as f:
      return json.load(f)
  done = os.path.join(model_dir, "train_stage1.json")
  if os.path.isfile(done):
    with open(done) as f:
      summary = json.load(f)
  else:
    resumed = os.path.isdir(os.path.join(model_dir, "stage1", "latest"))
    t0 = time.time()
    summary = train(config, model_dir, stage=1, progress=progress)
    summary["call_wall_s"] = time.time() - t0
    summary["resumed"] = resumed   # wall_s then covers only the part after the resume
    runner._write_json(done, summary)
  row = {"variant": variant.name, "name": name, "seed": int(config.seed), "overrides": list(variant.overrides),
         "user_overrides": list(overrides), "note": variant.paper_note, "model_dir": model_dir,
         "train_wall_s": None if summary.get("resumed") else summary.get("wall_s"), "train_steps": summary.get("steps"), "scores": {}}
  _, variables, _, step_dir = load_model(model_dir, stage=1)
  row["checkpoint"] = step_dir
  config = stage_config(config, 1)
  step_fn = make_eval_step(config)    # one compiled step for every scoring (the reset is host-side)
  for label, root, split in evaluations(config, memory_root):
    for reset in (-1, 1):
      cfg = config.copy_and_resolve_references()
      cfg.data.root = root
      cfg.eval.feature_memory_reset_every = reset
      t0 = time.time()
      seg = Segmenter(cfg, variables, variants=("raw", "V"), step_fn=step_fn)
      ev = evaluate(seg, kitti_frames(root, list(cfg.data[f"{split}_sequences"]), max_frames), progress=progress)
      key = f"{label}_{'carried' if reset < 0 else 'reset'}"
      row["scores"][key] = {k: runner._finite(v) for k, v in ev.get("moving_iou", {}).items()}
      row["scores"][key]["eval_wall_s"] = time.time() - t0
  runner._write_json(path, row)
  return row


def run_study(base, workdir: str, overrides: Sequence[str] = (), names: list[str] | None = None,
              max_frames: int = -1, progress: bool = True, config_path: str | None = None,
              memory_root: str | None = MEMORY_ROOT, variants: Sequence[V.Variant] = MEMORY) -> dict:
  """Every (selected) row; writes WORKDIR/memory[-s<seed>].json and .md."""
  rows = []
  for variant in V.select(tuple(variants), names):
    if progress:
      print(f"[memory] {variant.name}: {' '.join(variant.overrides) or '(base config)'}", flush=True)
    rows.append(run_row(base, workdir, variant, overrides, max_frames, progress, memory_root))
  summary = {"config": config_path or base.get("name", ""), "overrides": list(overrides), "rows": rows,
             "machine": runner.machine()}
  stem = os.path.join(workdir, "memory" + "".join(f"_{o}" for o in overrides).replace("/", "_"))
  runner._write_json(stem + ".json", summary)
  with open(stem + ".md", "w") as f:
    f.write(format_markdown(summary) + "\n")
  return summary


def _cell(scores: dict, label: str, out: str = "raw") -> str:
  c, r = scores.get(f"{label}_carried", {}).get(out), scores.get(f"{label}_reset", {}).get(out)
  if c is None or r is None or not (math.isfinite(c) and math.isfinite(r)):
    return "—"
  return f"{100 * c:.1f} ({100 * (c - r):+.2f})"


def format_markdown(summary: dict) -> str:
  """variant | val 04 | test 05 | memory-sim test 05 (raw and V): carried IoU (reset cost)."""
  labels = sorted({k.rsplit("_", 1)[0] for r in summary["rows"] for k in r["scores"]},
                  key=lambda x: ("val", "test", "memsim_test", "std_test").index(x))
  head = " | ".join(f"{lab} raw | {lab} V" for lab in labels)
  lines = [f"### memory study (config {summary['config']}"
           + (f"; --set {' '.join(summary['overrides'])}" if summary["overrides"] else "") + ")", "",
           f"| variant | {head} | train s | change |", "|---|" + "---:|" * (2 * len(labels) + 1) + "---|"]
  for r in summary["rows"]:
    cells = " | ".join(f"{_cell(r['scores'], lab)} | {_cell(r['scores'], lab, 'V')}" for lab in labels)
    wall = r.get("train_wall_s")
    lines.append(f"| {r['name']} | {cells} | {'—' if wall is None else f'{wall:.0f}'} | {r['note']} |")
  lines += ["", "Moving IoU (%) with the memory carried; in brackets the reset cost, carried minus reset "
            "before every frame (points)."]
  return "\n".join(lines)
