"""Trains and evaluates the variants of a table; writes results.json and results.md.

Layout under `workdir`:
  models.json                      training fingerprint -> model folder (shared trainings)
  <table>/<variant>/               the model folder of the first variant that trained it
                                   (stage1/, stage2/, train_stage{N}.json) and result.json
  <table>/results.json, results.md   (<table>-test/ for --split test: same networks, test rows)

Resumable: a variant with result.json is skipped (its row read back); a stage with
train_stage{N}.json is not retrained; an interrupted training resumes from its checkpoint.
Variants whose configs differ only in the `eval` group share one trained network (fingerprint
of the config without `eval`), across tables too: the default network is trained once.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import time
from typing import Iterator, Sequence


from streammos_jax.checkpoint.loading import load_model
from streammos_jax.config import apply_overrides, stage_config
from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation import baseline
from streammos_jax.evaluation.run import evaluate
from streammos_jax.experiments import variants as V
from streammos_jax.segment import Segmenter
from streammos_jax.synthetic.simulate import ensure_generated
from streammos_jax.training.train_loop import train


def variant_config(base, variant: V.Variant, overrides: Sequence[str] = ()):
  """The base config with the user's `--set` overrides, then the variant's (the variant wins)."""
  config = base.copy_and_resolve_references()
  apply_overrides(config, list(overrides))
  apply_overrides(config, list(variant.overrides))
  return config


def train_fingerprint(config) -> str:
  """Hash of everything that shapes training (the config without its `eval` group)."""
  d = config.to_dict()
  d.pop("eval", None)
  text = json.dumps(d, sort_keys=True, default=str)
  return hashlib.sha1(text.encode()).hexdigest()[:16]


def _read_json(path: str, default=None):
  if not os.path.isfile(path):
    return default
  with open(path) as f:
    return json.load(f)


def _write_json(path: str, obj) -> None:
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  tmp = path + ".tmp"
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=2, sort_keys=True, default=float)
  os.replace(tmp, path)


def ensure_model(config, workdir: str, table: str, variant: V.Variant, progress: bool = True) -> dict:
  """Trains (or finds) the variant's network: stage 1, and stage 2 when the variant needs it.

  Returns {'model_dir', 'fingerprint', 'stages': {N: train summary}, 'shared': bool}.
  """
  index_path = os.path.join(workdir, "models.json")
  index = _read_json(index_path, {})
  fp = train_fingerprint(config)
  own_dir = os.path.join(workdir, table, variant.name)
  if fp in index:
    model_dir = index[fp]
  else:
    model_dir = own_dir
    taken = {os.path.normpath(d) for d in index.values()}
    if os.path.normpath(own_dir) in taken:   # the folder holds a network of another config
      model_dir = f"{own_dir}-{fp[:8]}"
    index[fp] = model_dir
    _write_json(index_path, index)
  stages = {}
  for stage in ([1, 2] if variant.stage2 else [1]):
    done_path = os.path.join(model_dir, f"train_stage{stage}.json")
    summary = _read_json(done_path)
    if summary is None:
      resumed = os.path.isdir(os.path.join(model_dir, f"stage{stage}", "latest"))
      t0 = time.time()
      summary = train(config, model_dir, stage=stage, progress=progress)
      summary["resumed"] = resumed   # wall_s then covers only the part after the resume
      summary["call_wall_s"] = time.time() - t0
      _write_json(done_path, summary)
    stages[stage] = summary
  return {"model_dir": model_dir, "fingerprint": fp, "stages": stages,
          "shared": os.path.normpath(model_dir) != os.path.normpath(own_dir)}


def evaluate_network(config, model_dir: str, stage: int, split: str = "val", max_frames: int = -1,
                     with_instance_only: bool = False, progress: bool = True) -> dict:
  """Evaluates the model folder's best (else latest) checkpoint of `stage` with `config`'s eval
  settings (the checkpoint's own config is only used for the shape check); with
  `with_instance_only` also the 'I' row (instance voting on the raw labels, its own memory)."""
  _, variables, stage, step_dir = load_model(model_dir, stage=stage)
  config = stage_config(config, stage)
  seqs = list(config.data[f"{split}_sequences"])
  variants = ("raw", "V", "VI", "I") if with_instance_only else None
  seg = Segmenter(config, variables, variants=variants)
  t0 = time.time()
  out = evaluate(seg, kitti_frames(config.data.root, seqs, max_frames), progress=progress)
  out["eval_wall_s"] = time.time() - t0
  out.update({"checkpoint": step_dir, "stage": stage, "sequences": seqs})
  return out


def evaluate_baseline(config, split: str = "val", max_frames: int = -1, progress: bool = True) -> dict:
  """The non-learned distance baseline: offsets and threshold chosen on val, scored on `split`."""
  config = config.copy_and_resolve_references()
  config.model.head2 = False
  t0 = time.time()
  val_seqs = list(config.data.val_sequences)
  offsets, threshold, scores = baseline.select_params(config, kitti_frames(config.data.root, val_seqs, max_frames))
  select_s = time.time() - t0
  seqs = list(config.data[f"{split}_sequences"])
  t0 = time.time()
  seg = Segmenter(config, predictor=baseline.BaselinePredictor(config, threshold, offsets))
  out = evaluate(seg, kitti_frames(config.data.root, seqs, max_frames), progress=progress)
  out.update({"eval_wall_s": time.time() - t0, "select_wall_s": select_s, "offsets": list(offsets),
              "threshold_m": threshold, "val_moving_iou": scores[(offsets, threshold)], "sequences": seqs})
  return out


def _finite(x) -> float | None:
  return float(x) if x is not None and math.isfinite(float(x)) else None


def table_dir(table: str, split: str) -> str:
  """Results folder of a table: <table> for val, <table>-<split> otherwise (same trained networks)."""
  return table if split == "val" else f"{table}-{split}"


def run_variant(base, workdir: str, table: str, variant: V.Variant, overrides: Sequence[str] = (),
                split: str = "val", max_frames: int = -1, progress: bool = True) -> dict:
  """One row: trains what is missing, evaluates, writes <table>/<variant>/result.json."""
  path = os.path.join(workdir, table_dir(table, split), variant.name, "result.json")
  row = _read_json(path)
  if row is not None:
    made = (row.get("overrides"), row.get("user_overrides"), row.get("max_frames"))
    want = (list(variant.overrides), list(overrides), max_frames)
    if made != want:
      raise ValueError(f"{path}: made with other settings (overrides, --set, max_frames) {made}, "
                       f"now {want}; use another --workdir or delete the file")
    row["skipped"] = True
    return row
  config = variant_config(base, variant, overrides)
  ensure_generated(config)
  row = {"table": table, "variant": variant.name, "kind": variant.kind, "overrides": list(variant.overrides),
         "user_overrides": list(overrides), "report": variant.report, "paper_iou": variant.paper_iou,
         "paper_note": variant.paper_note, "split": split, "max_frames": max_frames,
         "default": variant.default}
  if variant.kind == "baseline":
    ev = evaluate_baseline(config, split, max_frames, progress)
    row.update({"train_wall_s": None, "train_steps": 0, "model_dir": None,
                "baseline": {k: ev[k] for k in ("offsets", "threshold_m", "val_moving_iou", "select_wall_s")}})
    report = "raw"   # the baseline itself; its voxel-voted labels are in iou['V']
  else:
    model = ensure_model(config, workdir, table, variant, progress)
    stage = 2 if variant.stage2 else 1
    ev = evaluate_network(config, model["model_dir"], stage, split, max_frames,
                          with_instance_only=variant.report == "I", progress=progress)
    wall = sum(float(s.get("wall_s", float("nan"))) for s in model["stages"].values())
    row.update({"train_wall_s": wall, "train_steps": {k: s.get("steps") for k, s in model["stages"].items()},
                "resumed": any(s.get("resumed") for s in model["stages"].values()),
                "model_dir": model["model_dir"], "fingerprint": model["fingerprint"],
                "shared_model": model["shared"], "checkpoint": ev["checkpoint"],
                "best_val_iou": {k: s.get("best_val_iou") for k, s in model["stages"].items()}})
    report = variant.report
  iou = ev.get("moving_iou", {})
  t = ev["timing_ms"]
  row.update({"iou": {k: _finite(v) for k, v in iou.items()}, "iou_reported": _finite(iou.get(report)),
              "ms_per_frame": _finite(t["frame_median"]), "network_ms": _finite(t["network_median"]),
              "voting_ms": _finite(t["voting_median"]), "frames": ev["frames"],
              "eval_wall_s": ev["eval_wall_s"], "sequences": ev["sequences"], "skipped": False})
  _write_json(path, row)
  return row


def machine() -> dict:
  import jax
  return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
          "jax": jax.__version__, "backend": jax.default_backend(),
          "devices": [str(d) for d in jax.devices()]}


def run_table(base, workdir: str, table: str, overrides: Sequence[str] = (), names: list[str] | None = None,
              split: str = "val", max_frames: int = -1, progress: bool = True,
              variants: Sequence[V.Variant] | None = None, config_path: str | None = None) -> dict:
  """Every (selected) variant of `table`; writes and returns <table>/results.json's content.

  `variants` replaces the table's own list (tests, custom studies).
  """
  chosen = V.select(tuple(variants) if variants is not None else V.table(table), names)
  rows = []
  out_dir = os.path.join(workdir, table_dir(table, split))
  summary = {"table": table, "config": config_path or base.get("name", ""), "split": split,
             "overrides": list(overrides), "max_frames": max_frames, "machine": machine(), "rows": rows}
  for variant in chosen:
    if progress:
      print(f"[{table}] {variant.name}: {' '.join(variant.overrides) or '(base config)'}", flush=True)
    rows.append(run_variant(base, workdir, table, variant, overrides, split, max_frames, progress))
    write_outputs(out_dir, summary)
  write_outputs(out_dir, summary)
  return summary


def write_outputs(out_dir: str, summary: dict) -> None:
  _write_json(os.path.join(out_dir, "results.json"), summary)
  with open(os.path.join(out_dir, "results.md"), "w") as f:
    f.write(format_markdown(summary) + "\n")


def _fmt(x, spec: str) -> str:
  return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _steps(row: dict) -> str:
  s = row.get("train_steps")
  if isinstance(s, dict):
    return "+".join(str(v) for _, v in sorted(s.items()))
  return str(s or 0)


def format_markdown(summary: dict) -> str:
  """The table: variant | paper SemanticKITTI val IoU | ours (simulator) IoU | train wall s | ms/frame | notes."""
  split = summary.get("split", "val")
  lines = [f"### {summary['table']} (simulator {split} split; config {summary['config']}"
           + (f"; --set {' '.join(summary['overrides'])}" if summary.get("overrides") else "") + ")", "",
           f"| variant | paper SemanticKITTI val IoU | ours (simulator, {split}) IoU | train wall s | "
           f"ms/frame | notes |", "|---|---:|---:|---:|---:|---|"]
  for r in summary["rows"]:
    iou = r.get("iou_reported")
    ours = "—" if iou is None else f"{100 * iou:.1f}"
    report = "raw" if r.get("kind") == "baseline" else r["report"]
    notes = [f"{report}", f"{_steps(r)} steps"]
    if r.get("kind") == "baseline":
      b = r["baseline"]
      notes = ["raw", f"offsets {','.join(map(str, b['offsets']))}, {b['threshold_m']:g} m "
               f"(chosen on val in {b['select_wall_s']:.0f} s)"]
      if r["iou"].get("V") is not None:
        notes.append(f"with VBV {100 * r['iou']['V']:.1f}")
    if r.get("shared_model"):
      notes.append("shares a trained network")
    if r.get("paper_note"):
      notes.append(r["paper_note"])
    lines.append(f"| {r['variant']} | {_fmt(r.get('paper_iou'), '.1f')} | {ours} | "
                 f"{_fmt(r.get('train_wall_s'), '.0f')} | {_fmt(r.get('ms_per_frame'), '.1f')} | "
                 f"{'; '.join(notes)} |")
  m = summary.get("machine", {})
  lines += ["", f"IoU: moving IoU (%) of the reported output (raw / V = voxel voting / VI = voxel + "
            f"instance voting / I = instance voting alone). ms/frame: median whole-frame time of the "
            f"streamed evaluation (network + voting). Machine: {m.get('cpus')} CPUs, {m.get('backend')}."]
  return "\n".join(lines)
