"""The real-data table: a checkpoint (or the non-learned baseline) on the real SemanticKITTI scans.

    streammos-real-table --checkpoint ckpt/ [--json real.json] [--render DIR]
    streammos-real-table --baseline [--checkpoint ckpt/ | --config small]
    streammos-real-table --checkpoint ckpt_real/ [--sources auto|mini|sample,mini]

Streams the real sample (`--sample-root`, default $STREAMMOS_SHARED/data/semantickitti-sample:
sequence 00, 10 scans, 3 labelled; the unlabelled ones still pass through both memories but are
not scored) and the real mini set (`--mini-root`, default $STREAMMOS_SHARED/data/semantickitti-mini:
sequences 04, 05, 07, 10 labelled scans each) through the same evaluation as evaluate.py, with the
checkpoint's own configuration (only the data root changes; real scans use the bucketed padding of
`dataset.eval_pad_size`). A model whose training folder holds the sample's scans (configs/kitti_real.py:
data/semantickitti-train) is measured on mini only. Prints markdown: moving IoU of raw / V / VI per
sequence and overall (one
confusion matrix over all 33 labelled scans), precision and recall, and the false positives and
false negatives by TRUE SemanticKITTI class. `--json FILE` writes the numbers.

Measuring only: real scans never train, tune or select anything (the baseline's offsets and
threshold default to the ones chosen on the simulator's val split). Renders of real frames
(`--render`) fall under the KITTI licence: never commit them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from streammos_jax.config import override_aliases
from streammos_jax.evaluation import metric

VARIANTS = ("raw", "V", "VI")   # as evaluation.run (not imported here: --help stays light)

SAMPLE_SEQUENCES = ("00",)
MINI_SEQUENCES = ("04", "05", "07")
# The baseline's parameters as chosen on the simulator's val split (baseline.py docstring).
BASELINE_OFFSETS = (5, 10, 15, 20)
BASELINE_THRESHOLD_M = 0.4

# SemanticKITTI semantic ids (semantic-kitti.yaml `labels`).
SEMANTIC_NAMES = {
    0: "unlabeled", 1: "outlier", 10: "car", 11: "bicycle", 13: "bus", 15: "motorcycle",
    16: "on-rails", 18: "truck", 20: "other-vehicle", 30: "person", 31: "bicyclist",
    32: "motorcyclist", 40: "road", 44: "parking", 48: "sidewalk", 49: "other-ground",
    50: "building", 51: "fence", 52: "other-structure", 60: "lane-marking", 70: "vegetation",
    71: "trunk", 72: "terrain", 80: "pole", 81: "traffic-sign", 99: "other-object",
    252: "moving-car", 253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
    256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck", 259: "moving-other-vehicle",
}


def semantic_name(sem_id: int) -> str:
  return SEMANTIC_NAMES.get(int(sem_id), f"id-{int(sem_id)}")


class _ClassErrors:
  """Sink: false positives and negatives by true SemanticKITTI class, per variant."""

  def __init__(self, variants):
    self.errors = {v: metric.SemanticErrorAccumulator() for v in variants}
    self.frames = self.labelled = 0

  def add(self, frame, labels, seg=None) -> None:
    self.frames += 1
    if frame.labels_N is None:
      return
    self.labelled += 1
    truth, sem = frame.truth_N, frame.semantic_N
    for v, acc in self.errors.items():
      acc.add(labels[v], truth, sem)


def real_table(config, variables, sources: list[tuple[str, list[str]]], *, predictor=None,
               tta: bool | None = None, render_dir: str | None = None, max_frames: int = -1,
               progress: bool = True) -> dict:
  """Evaluates every (root, sequences) source in turn; returns the numbers of the real-data table.

  `predictor()` makes a predictor that replaces the network (the baseline), one per source;
  otherwise one jitted step (one compilation per point bucket) serves every source.
  """
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.evaluation.run import Scorer, evaluate
  from streammos_jax.segment import Segmenter
  from streammos_jax.segment.network import make_eval_step, num_compilations
  head2 = bool(config.model.head2)
  variants = [v for v in VARIANTS if v != "VI" or head2]
  scorer, errors = Scorer(variants), _ClassErrors(variants)
  step_fn = make_eval_step(config) if predictor is None else None
  per_source, seen_seqs = [], set()
  for root, seqs in sources:
    dup = seen_seqs.intersection(seqs)
    if dup:
      raise ValueError(f"{root}: sequence {sorted(dup)[0]} already read from another folder")
    seen_seqs.update(seqs)
    seg = (Segmenter(config, variables, tta=tta, step_fn=step_fn) if predictor is None
           else Segmenter(config, predictor=predictor()))
    out = evaluate(seg, kitti_frames(root, list(seqs), max_frames), render_dir=render_dir, progress=progress,
                   sinks=[errors], scorer=scorer)
    per_source.append({"root": os.path.normpath(root), "sequences": list(seqs), "frames": out["frames"],
                       "timing_ms": out["timing_ms"], "pad_sizes": out.get("pad_sizes", [])})
  result = {"variants": variants, "sources": per_source, "frames": errors.frames,
            "labelled_frames": errors.labelled,
            "sequences": sorted({s for _, seqs in sources for s in seqs})}
  if step_fn is not None:
    result["compilations"] = num_compilations(step_fn)
  if errors.labelled:
    iou = scorer.acc
    result["moving_iou"] = {v: {**{str(s): x for s, x in iou[v].per_sequence().items()},
                                "overall": iou[v].overall()} for v in variants}
    result["confusion"] = {v: iou[v].confusion().tolist() for v in variants}
    pr = {v: metric.precision_recall(iou[v].confusion()) for v in variants}
    result["precision"] = {v: p for v, (p, _) in pr.items()}
    result["recall"] = {v: r for v, (_, r) in pr.items()}
    err = errors.errors
    result["errors_by_class"] = {v: [{"name": semantic_name(r["id"]), **r} for r in err[v].table()]
                                 for v in variants}
    result["fp"] = {v: err[v].fp for v in variants}
    result["fn"] = {v: err[v].fn for v in variants}
    result["ignored_moving"] = {v: err[v].ignored_moving for v in variants}
  return result


def trained_on_sample(config, sample_root: str) -> bool:
  """True when a training folder of the config (data.root, data.mix_root) holds the sample's
  scans: its sequence 00 starts with the same scan file."""
  import filecmp
  from streammos_jax.config import resolve_folders
  from streammos_jax.data.training_data import training_roots
  from streammos_jax.errors import ConfigError
  scan = os.path.join("sequences", SAMPLE_SEQUENCES[0], "velodyne", "000000.bin")
  sample = os.path.join(sample_root, scan)
  try:
    roots = training_roots(resolve_folders(config.copy_and_resolve_references()))
  except ConfigError:   # a folder of $STREAMMOS_SHARED, which is unset: not the sample's
    roots = []
  return os.path.isfile(sample) and any(
      os.path.isfile(os.path.join(r, scan)) and filecmp.cmp(os.path.join(r, scan), sample, shallow=False)
      for r in roots)


def load_results(paths: list[str]) -> list[dict]:
  """`--json` results of real_table, all measured on the same sequences; ValueError (one line
  naming the file) otherwise."""
  results = []
  for path in paths:
    try:
      with open(path) as f:
        result = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
      raise ValueError(f"{path}: cannot read a real_table JSON ({e})") from None
    if "moving_iou" not in result:
      raise ValueError(f"{path}: no moving_iou (a real_table --json file with labelled scans?)")
    results.append(result)
  seqs = {tuple(r["sequences"]) for r in results}
  if len(seqs) > 1:
    raise ValueError(f"the results were measured on different sequences: {sorted(seqs)}")
  return results


def _pct(x: float) -> str:
  return "—" if x is None or not np.isfinite(x) else f"{100 * x:.2f}"


def format_markdown(result: dict, heading: str = "") -> str:
  """The markdown tables of `real_table`'s result."""
  lines = [heading] if heading else []
  lines.append(f"{result['frames']} frames streamed, {result['labelled_frames']} labelled and scored "
               f"(sequences {', '.join(result['sequences'])}).")
  if not result.get("moving_iou"):
    return "\n".join(lines + ["No labelled frame: nothing to score."])
  seqs = result["sequences"]
  names = {"raw": "raw", "V": "V (VBV)", "VI": "VI (VBV+IBV)"}
  lines += ["", "| moving IoU (%) | " + " | ".join(seqs) + " | overall | precision (%) | recall (%) |",
            "|---" * (len(seqs) + 4) + "|"]
  for v in VARIANTS:
    if v not in result["variants"]:
      lines.append(f"| {names[v]} | " + " | ".join("—" for _ in range(len(seqs) + 3)) + " |")
      continue
    m = result["moving_iou"][v]
    lines.append(f"| {names[v]} | " + " | ".join(_pct(m.get(s, float("nan"))) for s in seqs)
                 + f" | {_pct(m['overall'])} | {_pct(result['precision'][v])} | {_pct(result['recall'][v])} |")
  variants = result["variants"]
  rows: dict[int, dict] = {}
  for v in variants:
    for r in result["errors_by_class"][v]:
      rows.setdefault(r["id"], {})[v] = r
  order = sorted(rows, key=lambda i: (-rows[i].get(variants[-1], {}).get("fp", 0), i))
  lines += ["", "False positives (static points called moving) and false negatives (moving points "
            "missed) by true SemanticKITTI class, over the labelled frames:", "",
            "| true class (id) | " + " | ".join(f"FP {v} | % of FP {v}" for v in variants) + " | "
            + " | ".join(f"FN {v}" for v in variants) + " |",
            "|---" * (1 + 3 * len(variants)) + "|"]
  for i in order:
    cells = []
    for v in variants:
      r = rows[i].get(v, {"fp": 0, "fp_share": float("nan")})
      cells += [f"{r['fp']:,}", _pct(r["fp_share"]) if r["fp"] else "0.00"]
    cells += [f"{rows[i].get(v, {'fn': 0})['fn']:,}" for v in variants]
    lines.append(f"| {semantic_name(i)} ({i}) | " + " | ".join(cells) + " |")
  lines.append("| **total** | " + " | ".join(f"{result['fp'][v]:,} | 100.00" for v in variants) + " | "
               + " | ".join(f"{result['fn'][v]:,}" for v in variants) + " |")
  lines += ["", "Predicted moving on points the benchmark ignores (unlabeled / outlier, not errors): "
            + ", ".join(f"{v} {result['ignored_moving'][v]:,}" for v in variants) + "."]
  def timing_of(s: dict) -> str:
    what = "network" if s["pad_sizes"] else "prediction"
    pad = f", points padded to {', '.join(map(str, s['pad_sizes']))}" if s["pad_sizes"] else ""
    return (f"{os.path.basename(s['root'])}: {what} median {s['timing_ms']['network_median']:.1f} ms, "
            f"voting median {s['timing_ms']['voting_median']:.1f} ms{pad}")
  timing = "; ".join(timing_of(s) for s in result["sources"])
  lines += ["", f"Per frame: {timing}."]
  return "\n".join(lines)


def _parse_args(argv: list[str] | None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:]); `--config.KEY=VALUE` is read as `--set KEY=VALUE`."""
  prog = "streammos-real-table" if os.path.basename(sys.argv[0]).startswith("streammos-real-table") \
      else "python -m streammos_jax.evaluation.real_table"
  p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="Measuring only: real scans never train, tune or select anything.")
  p.add_argument("--checkpoint", default=None, metavar="DIR", help="workdir written by train.py")
  p.add_argument("--stage", type=int, default=None, choices=(1, 2), help="default: the newest stage")
  p.add_argument("--baseline", action="store_true",
                 help="the non-learned distance baseline instead of the network (its config: the "
                      "checkpoint's when given, else --config)")
  p.add_argument("--config", default=None, metavar="NAME|FILE",
                 help="config name or .py file (baseline without a checkpoint: default small)")
  p.add_argument("--offsets", default=",".join(map(str, BASELINE_OFFSETS)), metavar="O1,O2,...",
                 help="baseline past-frame offsets (default: the simulator-val choice)")
  p.add_argument("--threshold", type=float, default=BASELINE_THRESHOLD_M, metavar="M",
                 help="baseline threshold in m")
  p.add_argument("--sample-root", default=None, metavar="DIR",
                 help="real sample with sequence 00 (default: $STREAMMOS_SHARED/data/semantickitti-sample)")
  p.add_argument("--mini-root", default=None, metavar="DIR",
                 help="real mini set, sequences 04, 05, 07 (default: $STREAMMOS_SHARED/data/semantickitti-mini)")
  p.add_argument("--sources", default="auto", choices=("auto", "mini", "sample,mini"),
                 help="auto (default): mini only for a model whose training folder holds the sample's "
                      "scans, else sample and mini")
  p.add_argument("--json", default=None, metavar="FILE", help="write the numbers here as JSON")
  p.add_argument("--render", default=None, metavar="DIR",
                 help="BEV PNGs and IoU plots (KITTI licence: never commit them)")
  p.add_argument("--tta", action=argparse.BooleanOptionalAction, default=None,
                 help="4-flip test-time augmentation (default: the config's eval.tta)")
  p.add_argument("--max-frames", type=int, default=-1, metavar="N", help="per folder (smoke runs)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value (repeatable)")
  p.add_argument("--no-progress", action="store_true", help="no progress bars")
  argv = sys.argv[1:] if argv is None else list(argv)
  args = p.parse_args(override_aliases(argv))
  if args.checkpoint is None and not args.baseline:
    p.error("give --checkpoint WORKDIR (or --baseline)")
  try:
    args.offsets = tuple(int(o) for o in args.offsets.split(",") if o.strip())
  except ValueError:
    p.error(f"--offsets: expected e.g. 5,10,15,20, got {args.offsets!r}")
  return args


def main(argv: list[str] | None = None) -> int:
  """Console entry point (`streammos-real-table`); returns the exit status."""
  args = _parse_args(argv)
  from streammos_jax.config import apply_overrides
  from streammos_jax.errors import USER_ERRORS
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()
  try:
    if args.sample_root is None or args.mini_root is None:   # before the checkpoint loads
      from streammos_jax.config import shared_data
      if args.mini_root is None:
        args.mini_root = shared_data("semantickitti-mini", "--mini-root")
      if args.sample_root is None and args.sources != "mini":
        args.sample_root = shared_data("semantickitti-sample", "--sample-root")
    variables, predictor, stage, step_dir = None, None, None, None
    if args.checkpoint is not None and not (args.baseline and args.config):
      from streammos_jax.checkpoint.loading import load_model
      config, variables, stage, step_dir = load_model(args.checkpoint, args.config, args.stage, args.set)
    else:
      from streammos_jax.config import load_config
      config = apply_overrides(load_config(args.config or "small"), args.set)
    if args.baseline:
      from streammos_jax.evaluation.baseline import BaselinePredictor
      config.model.head2 = False   # no movable head: raw and V only
      variables = None
      predictor = lambda: BaselinePredictor(config, args.threshold, offsets=args.offsets)
    sources = [(args.mini_root, list(MINI_SEQUENCES))]
    if args.sources == "sample,mini" or (args.sources == "auto" and not trained_on_sample(config, args.sample_root)):
      sources.insert(0, (args.sample_root, list(SAMPLE_SEQUENCES)))
    elif args.sources == "auto":
      print(f"{config.data.root}: the model trained on the sample's scans, so the sample is left out: "
            "mini 04, 05, 07 only", file=sys.stderr)
    result = real_table(config, variables, sources, predictor=predictor, tta=args.tta,
                        render_dir=args.render, max_frames=args.max_frames, progress=not args.no_progress)
  except USER_ERRORS + (ValueError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if args.baseline:
    what = (f"non-learned baseline (offsets {','.join(map(str, args.offsets))}, threshold "
            f"{args.threshold:g} m; rows raw / V = the baseline without / with voxel voting)")
    result.update({"method": "distance_baseline", "offsets": list(args.offsets), "threshold_m": args.threshold})
  else:
    what = f"checkpoint {step_dir} (stage {stage})"
    result.update({"method": "network", "checkpoint": step_dir, "stage": stage})
  result["config"] = config.name
  print(format_markdown(result, f"Real SemanticKITTI scans, {what}, config {result['config']}:\n"))
  if args.json:
    os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1, default=float, sort_keys=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
