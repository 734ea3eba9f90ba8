"""Mean and spread over seeds of real_table results: one recipe, several `--json` files.

    python -m streammos_jax.experiments.seeds runs/tables/real_s0.json runs/tables/real_s1.json \\
        runs/tables/real_s2.json

Real-scan IoU moves by several points between seeds of one recipe, so a recipe is reported as
mean +- sample standard deviation (and the range) of the overall moving IoU, precision and recall
of each variant. Prints markdown.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from streammos_jax.evaluation.real_table import load_results

VARIANTS = ("raw", "V", "VI")


def summarize(results: list[dict]) -> dict:
  """{variant: {"iou"|"precision"|"recall": (mean, sd, min, max)}} over results measured on the
  same sequences (`load_results`)."""
  out = {}
  for v in VARIANTS:
    if not all(v in r.get("moving_iou", {}) for r in results):
      continue
    cols = {"iou": [r["moving_iou"][v]["overall"] for r in results],
            "precision": [r["precision"][v] for r in results],
            "recall": [r["recall"][v] for r in results]}
    out[v] = {k: (float(np.mean(x)), float(np.std(x, ddof=1)) if len(x) > 1 else float("nan"),
                  float(np.min(x)), float(np.max(x))) for k, x in cols.items()}
  return out


def markdown(summary: dict, n: int) -> str:
  lines = [f"| variant ({n} seeds) | moving IoU mean +- sd | range | precision | recall |",
           "|---|---|---|---|---|"]
  for v, m in summary.items():
    iou, p, r = m["iou"], m["precision"], m["recall"]
    lines.append(f"| {v} | {100 * iou[0]:.2f} +- {100 * iou[1]:.2f} | {100 * iou[2]:.2f}-{100 * iou[3]:.2f} "
                 f"| {100 * p[0]:.1f} +- {100 * p[1]:.1f} | {100 * r[0]:.1f} +- {100 * r[1]:.1f} |")
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.seeds",
                              description=__doc__.splitlines()[0])
  p.add_argument("files", nargs="+", metavar="REAL_TABLE.json")
  args = p.parse_args(argv)
  try:
    results = load_results(args.files)
    print(markdown(summarize(results), len(results)))
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
