"""Does a model tell pasted movers from real ones? Recall on each, on held-out real scans.

    python -m streammos_jax.experiments.paste_probe --checkpoint ckpt_real \\
        --data-root $STREAMMOS_SHARED/data/semantickitti-train --sequences 01,10 [--json probe.json]

Into every sequence, objects of the instance bank (`--bank`, default the checkpoint config's
`data.augment.instance_bank`, else $STREAMMOS_SHARED/data/kitti-instances) are pasted, placed in the newest
scan and drawn into every scan at -v * n * dt, and the model streams the pasted sequence. The
pastes are the same for every model (PROBE_STYLE: every object moving, |v| ~ U(2, 15) m/s for
vehicles, U(2, 8) for cyclists, U(1, 3) for persons; the occlusion test in a 64 x 2048 range
image, an HDL-64E's), so that models trained with other paste settings compare. Four
ways, each with the same objects and draws: same-range or anywhere placement, with or without
the shadow (the scene behind an object along the rays). For each: recall of the real moving
points, recall of the pasted moving points, precision and moving IoU over all points. A network
that finds pasted movers far more often than real ones, or far more often with a shadow, has
learned the paste. The sequences must be ones the model did not train on (the held-out split
of configs/kitti_real.py); real mini is for measuring only and is refused.

`--kinds person` pastes only that kind (e.g. walkers: `--kinds person --min-speeds 2,2,1.0
--max-speeds 15,8,1.6`); `--hold-scan` replaces every scan by the newest one, a sensor that does
not move, so that only the pastes move (the real movers then stand still: their recall means
nothing there).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

from streammos_jax.data.instance_bank import CLASSES
from streammos_jax.evaluation.real_table import MINI_SEQUENCES

WAYS = (("same_range", True), ("same_range", False), ("anywhere", True), ("anywhere", False))
KIND_OF_MOVING = {252: "vehicle", 253: "two_wheeler", 254: "person"}   # the labels pastes carry
BANK_CLASSES = {kind: tuple(name for name, (_, k) in CLASSES.items() if k == kind)
                for kind in KIND_OF_MOVING.values()}   # instance-bank classes of each pasted kind
SHADOW_RV = (64, 2048)


PROBE_MIN_SPEED, PROBE_MAX_SPEED = (2.0, 2.0, 1.0), (15.0, 8.0, 3.0)   # m/s: vehicle, two-wheeler, person


def probe_style(placement: str, min_speed: tuple = PROBE_MIN_SPEED, max_speed: tuple = PROBE_MAX_SPEED):
  """The probe's pastes: instance-bank objects, all moving, a kind then an object."""
  from streammos_jax.data import augment
  return augment.PasteStyle(max_speed=tuple(max_speed), min_speed=tuple(min_speed), moving_p=1.0,
                            external_p=1.0, placement=placement)


def parse_ways(text: str) -> tuple:
  """'all' or 'placement:shadow|none,...' -> a subset of WAYS."""
  if text == "all":
    return WAYS
  out = []
  for item in filter(None, text.split(",")):
    placement, _, shadow = item.partition(":")
    way = (placement, shadow == "shadow")
    if way not in WAYS or shadow not in ("shadow", "none"):
      raise ValueError(f"--ways: '{item}' is not one of same_range|anywhere : shadow|none")
    out.append(way)
  return tuple(out)


def parse_kinds(text: str) -> tuple[str, ...] | None:
  """'all' -> None (every kind), else a subset of vehicle, two_wheeler, person."""
  if text == "all":
    return None
  kinds = tuple(k.strip() for k in text.split(",") if k.strip())
  bad = [k for k in kinds if k not in BANK_CLASSES]
  if not kinds or bad:
    raise ValueError(f"--kinds '{text}': expected 'all' or some of {', '.join(BANK_CLASSES)}")
  return kinds


def held_sensor(frames: list) -> list:
  """Every frame replaced by the newest scan (its points, pose and labels; the frame's own index
  and name kept): a sensor that does not move over a static scene."""
  ref = frames[-1]
  return [dataclasses.replace(ref, idx=f.idx, name=f.name) for f in frames]


def parse_speeds(text: str) -> tuple[float, float, float]:
  """'2,2,1' -> three non-negative speeds in m/s (vehicle, two-wheeler, person)."""
  try:
    v = tuple(float(x) for x in text.split(","))
  except ValueError:
    v = ()
  if len(v) != 3 or not all(np.isfinite(v)) or min(v) < 0:
    raise ValueError(f"speeds '{text}': expected three non-negative m/s, vehicle,two-wheeler,person")
  return v


def pasted_sequence(frames: list, objects: list, sensor, dt: float, shadow: bool,
                    shadow_rv: tuple[int, int]) -> list:
  """The frames with `objects` (placed in the newest frame) drawn in; pasted points carry
  instance ids from 1000 (labels moving-car / person / bicyclist or their static classes)."""
  from streammos_jax.data import augment
  from streammos_jax.data.frames import Frame
  ref = frames[-1]
  out = []
  for n, fr in enumerate(frames):
    xyz, rem = fr.points_Nx4[:, :3].astype(np.float64), fr.points_Nx4[:, 3]
    mos = np.zeros(xyz.shape[0], np.int32)
    frame_from_ref = np.linalg.inv(fr.pose_4x4) @ ref.pose_4x4
    tagged = [dataclasses.replace(o, mos=1000 + k) for k, o in enumerate(objects)]   # mos slot: which object
    xyz2, rem2, tag, _, index = augment.paste_into_frame(
        xyz, rem, mos, np.zeros_like(mos), tagged, frame_from_ref, len(frames) - 1 - n, dt, sensor,
        shadow=shadow, shadow_rv=shadow_rv)
    labels = np.zeros(index.size, np.uint32)
    labels[index >= 0] = fr.labels_N[index[index >= 0]]
    for k, o in enumerate(objects):
      sel = tag == 1000 + k
      sem = {"vehicle": (10, 252), "two_wheeler": (31, 253), "person": (30, 254)}[o.kind]
      labels[sel] = (sem[1] if o.mos == 2 else sem[0] if o.mos == 1 else 0) | ((1000 + k) << 16)
    pts = np.c_[xyz2, rem2].astype(np.float32)
    out.append(Frame(fr.seq, fr.idx, pts, fr.pose_4x4, labels, fr.name))
  return out


def score(seg, frames: list) -> dict:
  """Recall of real and of pasted movers, precision and IoU over all points (raw labels)."""
  from streammos_jax.evaluation.metric import confusion, moving_iou, precision_recall
  from streammos_jax.data import label_maps
  conf = np.zeros((3, 3), np.int64)
  hit = {"real": [0, 0], "pasted": [0, 0], **{f"pasted_{k}": [0, 0] for k in KIND_OF_MOVING.values()}}
  seg.reset()
  for frame, labels in seg.stream(frames):
    pred = labels["raw"].astype(np.int32)
    truth = frame.truth_N
    conf += confusion(pred, truth)
    pasted = label_maps.instance(frame.labels_N) >= 1000
    sem = label_maps.semantic(frame.labels_N)
    kinds = [(f"pasted_{k}", pasted & (sem == i)) for i, k in KIND_OF_MOVING.items()]
    for name, sel in (("real", ~pasted), ("pasted", pasted), *kinds):
      m = sel & (truth == 2)
      hit[name][0] += int((pred[m] == 2).sum())
      hit[name][1] += int(m.sum())
  precision, recall = precision_recall(conf)
  return {"iou": float(moving_iou(conf)), "precision": precision, "recall": recall,
          **{f"{k}_recall": (h[0] / h[1] if h[1] else float("nan")) for k, h in hit.items()},
          **{f"{k}_moving_points": h[1] for k, h in hit.items()}}


def probe(config, variables, root: str, sequences: list[str], bank_dir: str, seed: int = 0,
          num_objects: int = 8, ways: tuple = WAYS, speeds: tuple = (PROBE_MIN_SPEED, PROBE_MAX_SPEED),
          kinds: tuple[str, ...] | None = None, hold_scan: bool = False) -> dict:
  """{way: {sequence: score}} for each of `ways` (same objects and draws in each); `kinds`: the
  pasted kinds (None: all); `hold_scan`: the sensor held still (`held_sensor`)."""
  from streammos_jax.data import augment
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.data.instance_bank import load_instance_bank
  from streammos_jax.segment import Segmenter
  from streammos_jax.segment.network import make_eval_step
  aug = config.data.augment
  classes = None if kinds is None else tuple(c for k in kinds for c in BANK_CLASSES[k])
  bank = augment.ObjectBank([], load_instance_bank(bank_dir, int(aug.copy_paste_min_points), classes))
  step_fn = make_eval_step(config)
  result = {}
  for seq in sequences:
    frames = list(kitti_frames(root, [seq]))
    finite = [np.all(np.isfinite(f.points_Nx4), axis=1) for f in frames]
    frames = [dataclasses.replace(f, points_Nx4=f.points_Nx4[k], labels_N=f.labels_N[k])
              for f, k in zip(frames, finite)]
    if hold_scan:
      frames = held_sensor(frames)
    ref = frames[-1]
    span = (len(frames) - 1) * float(aug.copy_paste_frame_dt)
    for placement, shadow in ways:
      style = probe_style(placement, *speeds)
      rng = np.random.default_rng([seed, int(seq)])
      objects = augment.plan_copy_paste(bank, ref.points_Nx4[:, :3].astype(np.float64),
                                        ref.semantic_N, num_objects, config.grid, span, rng, style=style)
      seg = Segmenter(config, variables, tta=False, variants=("raw",), step_fn=step_fn)
      pasted = pasted_sequence(frames, objects, config.sensor, float(aug.copy_paste_frame_dt), shadow,
                               SHADOW_RV)
      key = f"{placement}, {'shadow' if shadow else 'no shadow'}"
      result.setdefault(key, {})[seq] = score(seg, pasted)
  return result


def markdown(result: dict) -> str:
  kinds = list(KIND_OF_MOVING.values())
  lines = ["| pastes | sequence | real movers: recall | pasted movers: recall | "
           + " | ".join(f"pasted {k}: recall" for k in kinds) + " | precision | moving IoU |",
           "|---|---|---|---|" + "---|" * len(kinds) + "---|---|"]
  cell = lambda s, k: (f"{100 * s[k + '_recall']:.1f} ({s[k + '_moving_points']})"
                       if s.get(k + "_moving_points") else "-")
  for way, per_seq in result.items():
    for seq, s in per_seq.items():
      lines.append(f"| {way} | {seq} | {cell(s, 'real')} | {cell(s, 'pasted')} | "
                   + " | ".join(cell(s, f"pasted_{k}") for k in kinds)
                   + f" | {100 * s['precision']:.1f} | {100 * s['iou']:.2f} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.paste_probe",
                              description=__doc__.splitlines()[0])
  p.add_argument("--checkpoint", required=True)
  p.add_argument("--stage", type=int, default=None)
  p.add_argument("--data-root", required=True, help="a SemanticKITTI folder of held-out labelled scans")
  p.add_argument("--sequences", default="01,10")
  p.add_argument("--bank", default="", help="instance bank folder (default: the config's, else the shared one)")
  p.add_argument("--objects", type=int, default=8)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--ways", default="all", help="'all', or e.g. 'same_range:shadow,same_range:none'")
  p.add_argument("--min-speeds", default=",".join(map(str, PROBE_MIN_SPEED)),
                 help="m/s of vehicle, two-wheeler, person pastes: the lower end of |v|")
  p.add_argument("--max-speeds", default=",".join(map(str, PROBE_MAX_SPEED)), help="... and the upper end")
  p.add_argument("--kinds", default="all", help="'all', or the pasted kinds, e.g. 'person'")
  p.add_argument("--hold-scan", action="store_true",
                 help="every scan replaced by the newest: a sensor that does not move")
  p.add_argument("--json", default="")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a value of the checkpoint's config, e.g. --set data.frame_step=2")
  args = p.parse_args(argv)
  from streammos_jax.checkpoint.loading import load_model
  from streammos_jax.config import resolve_folders
  from streammos_jax.config.paths import shared_data
  from streammos_jax.errors import CheckpointError, ConfigError, DataError
  seqs = [s.strip() for s in args.sequences.split(",") if s.strip()]
  try:
    ways = parse_ways(args.ways)
    speeds = tuple(parse_speeds(t) for t in (args.min_speeds, args.max_speeds))
    kinds = parse_kinds(args.kinds)
    if any(lo > hi for lo, hi in zip(*speeds)):
      raise ValueError("a --min-speeds value is above its --max-speeds value")
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  if "mini" in os.path.normpath(args.data_root) and set(seqs) & set(MINI_SEQUENCES):
    print(f"error: {args.data_root}: real mini is for measuring only; probe held-out training scans",
          file=sys.stderr)
    return 1
  try:
    config, variables, _, _ = load_model(args.checkpoint, None, args.stage, args.set)
    bank = args.bank or resolve_folders(config).data.augment.instance_bank or shared_data(
        "kitti-instances", "--bank")
    result = probe(config, variables, args.data_root, seqs, bank, args.seed, args.objects, ways, speeds,
                   kinds, args.hold_scan)
  except (CheckpointError, ConfigError, DataError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(markdown(result))
  if args.json:
    with open(args.json, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
