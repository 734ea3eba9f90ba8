"""In-training validation against steps, from workdirs' metrics (real val IoU vs steps).

    python -m streammos_jax.experiments.val_curve runs/steps_4x [runs/other ...] [--stage 1] \\
        [--metric val_moving_iou] [--png docs/figures/real_val_curve.png]

Reads `<workdir>/metrics_stage{N}.jsonl` (train.py writes a row per validation, step 0 being the
starting model of a fine-tune) and prints a markdown table of every validation metric by step;
`--png` draws `--metric` against steps, one line per workdir.
"""
from __future__ import annotations

import argparse
import json
import os
import sys


def validations(workdir: str, stage: int) -> list[dict]:
  """The validation rows of a stage (rows holding a val_* or watch_* key), by step."""
  path = os.path.join(workdir, f"metrics_stage{stage}.jsonl")
  if not os.path.isfile(path):
    raise ValueError(f"{path}: not found (is {workdir} a train.py workdir?)")
  rows = {}
  with open(path) as f:
    for line in f:
      r = json.loads(line)
      keys = {k: v for k, v in r.items() if k.startswith(("val_", "watch_"))}
      if keys:
        rows.setdefault(int(r["step"]), {}).update(keys)
  return [{"step": s, **rows[s]} for s in sorted(rows)]


def markdown(workdir: str, rows: list[dict]) -> str:
  keys = sorted({k for r in rows for k in r if k != "step"})
  lines = [f"**{workdir}**", "", "| step | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
  for r in rows:
    lines.append(f"| {r['step']} | " + " | ".join(f"{100 * r[k]:.2f}" if k in r else "" for k in keys) + " |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.val_curve",
                              description=__doc__.splitlines()[0])
  p.add_argument("workdirs", nargs="+")
  p.add_argument("--stage", type=int, default=1)
  p.add_argument("--metric", default="val_moving_iou")
  p.add_argument("--png", default="")
  args = p.parse_args(argv)
  try:
    curves = {w: validations(w, args.stage) for w in args.workdirs}
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  for w, rows in curves.items():
    print(markdown(w, rows) + "\n")
  if args.png:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for w, rows in curves.items():
      pts = [(r["step"], 100 * r[args.metric]) for r in rows if args.metric in r]
      ax.plot([s for s, _ in pts], [v for _, v in pts], marker="o", label=os.path.basename(os.path.normpath(w)))
    ax.set_xlabel("training step")
    ax.set_ylabel(f"{args.metric} (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.png, dpi=120)
  return 0


if __name__ == "__main__":
  sys.exit(main())
