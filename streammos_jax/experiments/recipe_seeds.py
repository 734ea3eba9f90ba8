"""A real-scan recipe over fine-tuning seeds and simulator base models: train, measure, report.

    python -m streammos_jax.experiments.recipe_seeds --config kitti_real --bases ckpt,ckpt_s1 \\
        --seeds 0-4 --out runs/recipe_kitti_real [--jobs 2]
    python -m streammos_jax.experiments.recipe_seeds --report runs/recipe_kitti_real runs/recipe_kitti_real_v1
    python -m streammos_jax.experiments.recipe_seeds --report runs/recipe_kitti_real --table real_table_k3.json

For every (base, seed) it runs the README's commands: `train.py --stage 1 --config C --workdir W
--set train.init_from=BASE --set seed=S`, then stage 2, then `streammos-real-table --checkpoint W
--json W/real_table.json` (real mini, measured only), `--jobs` of them at once, each in its own
process; a run with its real_table.json is skipped, so the driver resumes. A base is a workdir of
`python train.py --stage 1` (seed 0 and seed 1 of it stand in for two machines, whose floating
point differs). `--report` prints, per recipe folder: mean, sd, worst and best run of the overall
moving IoU (raw / V / VI), per sequence (mean and worst), and the recall of moving cars and of
moving persons, and writes report.json beside the runs.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import subprocess
import sys

import numpy as np


VARIANTS = ("raw", "V", "VI")
MOVING_CAR, MOVING_PERSON = 252, 254


def _seeds(text: str) -> list[int]:
  if "-" in text and "," not in text:
    lo, hi = text.split("-", 1)
    return list(range(int(lo), int(hi) + 1))
  return [int(s) for s in text.split(",") if s.strip()]


def run_one(config: str, base: str, seed: int, workdir: str, sets: list[str]) -> dict:
  """Stage 1, stage 2 and the real table of one run, each a subprocess; logs in `workdir`."""
  os.makedirs(workdir, exist_ok=True)
  table = os.path.join(workdir, "real_table.json")
  if os.path.isfile(table):
    return {"workdir": workdir, "skipped": True}
  common = ["--config", config, "--workdir", workdir, "--noprogress", "--set", f"train.init_from={base}",
            "--set", f"seed={seed}"] + [a for s in sets for a in ("--set", s)]
  train = [sys.executable, "-m", "streammos_jax.cli.train"]   # train.py
  steps = [[*train, "--stage", "1", *common], [*train, "--stage", "2", *common],
           [sys.executable, "-m", "streammos_jax.evaluation.real_table", "--checkpoint", workdir,
            "--json", table]]
  for k, cmd in enumerate(steps):
    with open(os.path.join(workdir, f"log_{k}.txt"), "w") as log:
      r = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
    if r.returncode:
      return {"workdir": workdir, "failed": f"step {k} ({cmd[3:5]})", "returncode": r.returncode}
  return {"workdir": workdir}


def recall_of(result: dict, variant: str, sem_id: int) -> float:
  """Recall of one true class (e.g. 252 moving-car) from real_table's errors_by_class."""
  for row in result.get("errors_by_class", {}).get(variant, []):
    if row["id"] == sem_id:
      total = row["tp"] + row["fn"]
      return row["tp"] / total if total else float("nan")
  return float("nan")


def _stats(x: list[float]) -> dict:
  a = np.asarray(x, np.float64)
  return {"mean": float(a.mean()), "sd": float(a.std(ddof=1)) if a.size > 1 else float("nan"),
          "worst": float(a.min()), "best": float(a.max()), "n": int(a.size)}


def report(folder: str, table: str = "real_table.json") -> dict:
  """The statistics of every run under `folder` that has a `table` (real_table's --json)."""
  runs = {}
  for name in sorted(os.listdir(folder)):
    path = os.path.join(folder, name, table)
    if os.path.isfile(path):
      with open(path) as f:
        runs[name] = json.load(f)
  if not runs:
    raise ValueError(f"{folder}: no run with a {table}")
  out = {"runs": sorted(runs), "variants": {}}
  for v in VARIANTS:
    have = [r for r in runs.values() if v in r.get("moving_iou", {})]
    if len(have) != len(runs):
      continue
    seqs = sorted(k for k in have[0]["moving_iou"][v] if k != "overall")
    out["variants"][v] = {
        "overall": _stats([r["moving_iou"][v]["overall"] for r in have]),
        "per_sequence": {s: _stats([r["moving_iou"][v][s] for r in have]) for s in seqs},
        "recall_moving_car": _stats([recall_of(r, v, MOVING_CAR) for r in have]),
        "recall_moving_person": _stats([recall_of(r, v, MOVING_PERSON) for r in have]),
        "per_base": {b: _stats([runs[n]["moving_iou"][v]["overall"] for n in names])
                     for b, names in _by_base(runs).items()},
        "per_run": {n: r["moving_iou"][v]["overall"] for n, r in runs.items()}}
  out["chosen_val"] = {n: _chosen_val(os.path.join(folder, n)) for n in runs}
  return out


def _by_base(runs: dict) -> dict[str, list[str]]:
  """Run names grouped by their simulator base model (`<base>_s<seed>`, as `main` names them)."""
  groups: dict[str, list[str]] = {}
  for n in sorted(runs):
    groups.setdefault(n.rsplit("_s", 1)[0], []).append(n)
  return groups


def _chosen_val(workdir: str) -> float:
  """The best in-training validation moving IoU of stage 1 (what chose the checkpoint); NaN if none."""
  from streammos_jax.experiments.val_curve import validations
  try:
    vals = [row["val_moving_iou"] for row in validations(workdir, 1) if "val_moving_iou" in row]
  except ValueError:   # no metrics file
    return float("nan")
  return max(vals) if vals else float("nan")


def markdown(name: str, rep: dict) -> str:
  def pct(s: dict) -> str:
    if s["n"] == 1:   # no spread to give
      return f"{100 * s['mean']:.2f} (one run)"
    return f"{100 * s['mean']:.2f} +- {100 * s['sd']:.2f} (worst {100 * s['worst']:.2f})"

  lines = [f"**{name}** ({len(rep['runs'])} runs: {', '.join(rep['runs'])})", "",
           "| variant | moving IoU mean +- sd (worst) | best | per sequence: mean (worst) | recall moving car | recall moving person |",
           "|---|---|---|---|---|---|"]
  for v, s in rep["variants"].items():
    seq = ", ".join(f"{k}: {100 * x['mean']:.1f} ({100 * x['worst']:.1f})" for k, x in s["per_sequence"].items())
    car, person = s["recall_moving_car"], s["recall_moving_person"]
    lines.append(f"| {v} | {pct(s['overall'])} | {100 * s['overall']['best']:.2f} | {seq} | "
                 f"{100 * car['mean']:.1f} (worst {100 * car['worst']:.1f}) | "
                 f"{100 * person['mean']:.1f} (worst {100 * person['worst']:.1f}) |")
  raw = rep["variants"].get("raw")
  if raw:
    lines += ["", "raw by simulator base model: " + "; ".join(
        f"{b}: {pct(x)} over {x['n']}" for b, x in raw["per_base"].items())]
    lines += ["raw per run (in-training validation that chose it): " + ", ".join(
        f"{n} {100 * x:.2f} ({100 * rep['chosen_val'][n]:.2f})" for n, x in raw["per_run"].items())]
  return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
  p = argparse.ArgumentParser(prog="python -m streammos_jax.experiments.recipe_seeds",
                              description=__doc__.splitlines()[0])
  p.add_argument("--config", default="kitti_real")
  p.add_argument("--bases", default="ckpt", help="comma-separated stage-1 workdirs of the simulator model")
  p.add_argument("--seeds", default="0-4")
  p.add_argument("--out", default="")
  p.add_argument("--jobs", type=int, default=2)
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
  p.add_argument("--report", nargs="+", metavar="FOLDER")
  p.add_argument("--table", default="real_table.json", metavar="FILE",
                 help="with --report: the table file each run holds (e.g. one measured with other "
                      "--set values, `streammos-real-table --checkpoint W --set data.frame_step=3 --json "
                      "W/real_table_k3.json`)")
  args = p.parse_args(argv)
  if args.report:
    try:
      for folder in args.report:
        rep = report(folder, args.table)
        stem = "" if args.table == "real_table.json" else "_" + os.path.splitext(args.table)[0]
        with open(os.path.join(folder, f"report{stem}.json"), "w") as f:
          json.dump(rep, f, indent=1)
        print(markdown(os.path.basename(os.path.normpath(folder)), rep) + "\n")
    except (OSError, ValueError) as e:
      print(f"error: {e}", file=sys.stderr)
      return 1
    return 0
  if not args.out:
    p.error("--out is required to train (or give --report FOLDER ...)")
  bases = [b for b in args.bases.split(",") if b]
  for b in bases:
    if not os.path.isdir(os.path.join(b, "stage1")):
      print(f"error: {b}: no stage-1 checkpoint (run `python train.py --stage 1 --workdir {b}`)", file=sys.stderr)
      return 1
  jobs = [(b, s, os.path.join(args.out, f"{os.path.basename(os.path.normpath(b))}_s{s}"))
          for b in bases for s in _seeds(args.seeds)]
  failed = 0
  with concurrent.futures.ThreadPoolExecutor(max(1, args.jobs)) as pool:
    for r in pool.map(lambda j: run_one(args.config, j[0], j[1], j[2], args.set), jobs):
      print(json.dumps(r), flush=True)
      failed += "failed" in r
  return 1 if failed else 0


if __name__ == "__main__":
  sys.exit(main())
