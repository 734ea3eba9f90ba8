"""Moving IoU on real scans against the number of real training scans: a table and a PNG.

    python -m streammos_jax.experiments.learning_curve --png docs/figures/learning_curve_real.png \\
        0=runs/tables/sim_small_s1.json 10=runs/tables/curve10.json \\
        30=runs/tables/curve30.json 60=runs/tables/real_s0_st1.json

Each point is `SCANS=FILE`, FILE a `real_table --json` result (the same scans measured for every
point). Prints a markdown table of the overall moving IoU (raw, V), precision and recall.
"""
from __future__ import annotations

import argparse
import sys

from streammos_jax.evaluation.real_table import load_results

VARIANTS = ("raw", "V")


def read_points(specs: list[str]) -> list[tuple[int, dict]]:
  """[(scans, real_table result)] sorted by scans, from `SCANS=FILE` strings."""
  scans, paths = [], []
  for spec in specs:
    if "=" not in spec:
      raise ValueError(f"{spec}: expected SCANS=FILE")
    n, path = spec.split("=", 1)
    if not n.strip().isdigit():
      raise ValueError(f"{spec}: SCANS must be a whole number")
    scans.append(int(n))
    paths.append(path)
  return sorted(zip(scans, load_results(paths)), key=lambda p: p[0])


def markdown(points: list[tuple[int, dict]]) -> str:
  lines = ["| real training scans | raw | V | precision raw | recall raw |", "|---|---|---|---|---|"]
  for n, r in points:
    cells = [f"{100 * r['moving_iou'][v]['overall']:.2f}" if v in r["moving_iou"] else "—" for v in VARIANTS]
    lines.append(f"| {n} | " + " | ".join(cells)
                 + f" | {100 * r['precision']['raw']:.1f} | {100 * r['recall']['raw']:.1f} |")
  return "\n".join(lines)


def plot(points: list[tuple[int, dict]], path: str, title: str) -> None:
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, ax = plt.subplots(figsize=(5.5, 3.6), dpi=120)
  xs = [n for n, _ in points]
  for v, style in zip(VARIANTS, ("o-", "s--")):
    ys = [100 * r["moving_iou"][v]["overall"] for _, r in points if v in r["moving_iou"]]
    if len(ys) == len(xs):
      ax.plot(xs, ys, style, label=v)
  ax.set_xlabel("real training scans (whole sequences)")
  ax.set_ylabel("moving IoU on real mini (%)")
  ax.set_xticks(xs)
  ax.set_title(title, fontsize=9)
  ax.grid(alpha=0.3)
  ax.legend()
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.learning_curve",
                              description=__doc__.splitlines()[0])
  p.add_argument("points", nargs="+", metavar="SCANS=FILE")
  p.add_argument("--png", default=None, help="write the plot here")
  p.add_argument("--title", default="StreamMOS small, simulator then real scans (one seed a point)")
  args = p.parse_args(argv)
  try:
    points = read_points(args.points)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  print(markdown(points))
  if args.png:
    plot(points, args.png, args.title)
  return 0


if __name__ == "__main__":
  sys.exit(main())
