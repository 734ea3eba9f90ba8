"""CLI: `python -m streammos_jax.experiments --table TABLE ...` (see docs/PROTOCOL.md)."""
from __future__ import annotations

import argparse
import os
import sys

from streammos_jax.config import override_aliases
from streammos_jax.experiments import variants as V

TABLE_CHOICES = tuple(V.TABLES) + ("all", "memory_probe", "memory_swap", "memory")


def _int_list(text: str) -> list[int]:
  """'1-16' or '1,2,4,-1'."""
  try:
    if "-" in text.strip()[1:] and "," not in text:
      lo, hi = text.split("-", 1)
      return list(range(int(lo), int(hi) + 1))
    return [int(x) for x in text.split(",") if x.strip()]
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected e.g. 1-16 or 1,2,4,-1, got {text!r}") from None


def parse_args(argv: list[str] | None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:]); `--config.KEY=VALUE` is read as `--set KEY=VALUE`."""
  ap = argparse.ArgumentParser(prog="python -m streammos_jax.experiments",
                               description="Train and evaluate the paper's ablation variants; memory probes.")
  ap.add_argument("--table", required=True, choices=TABLE_CHOICES)
  ap.add_argument("--config", default="small", metavar="NAME|FILE",
                  help="config name or .py file (default: small)")
  ap.add_argument("--workdir", default="runs/experiments")
  ap.add_argument("--set", action="append", nargs="+", default=[], metavar="KEY=VALUE",
                  help="config overrides for every variant (the variant's own overrides win; "
                       "--config.KEY=VALUE works too)")
  ap.add_argument("--variants", default=None, help="comma-separated variant names (default: all)")
  ap.add_argument("--split", default=None, choices=("val", "test"),
                  help="default: val (test for memory_swap)")
  ap.add_argument("--max-frames", type=int, default=-1, help="evaluate only the first frames (smoke runs)")
  ap.add_argument("--no-progress", action="store_true")
  probe = ap.add_argument_group("memory_probe")
  probe.add_argument("--checkpoint", default=None, help="a trained model folder (memory_probe)")
  probe.add_argument("--stage", type=int, default=None, choices=(1, 2))
  probe.add_argument("--seq", default=None, help="sequence of the gradient probe (default: first of --split)")
  probe.add_argument("--ks", type=_int_list, default=list(range(1, 17)), help="gradient probe k (default 1-16)")
  probe.add_argument("--reset-ks", type=_int_list, default=[1, 2, 4, 8, 16, -1],
                     help="reset probe k (-1: never; default 1,2,4,8,16,-1)")
  probe.add_argument("--num-targets", type=int, default=8)
  probe.add_argument("--out", default=None, help="default: WORKDIR/memory_probe/<checkpoint name>")
  swap = ap.add_argument_group("memory_swap (the split's sequences; --checkpoint or --authors-golden)")
  swap.add_argument("--stale-ks", type=_int_list, default=[5, 20], help="stale memory, k frames old (default 5,20)")
  swap.add_argument("--donor-split", default="val", choices=("val", "test"),
                    help="split that lends the other-sequence memory (default val)")
  swap.add_argument("--attention-frames", type=int, default=8)
  swap.add_argument("--hide-past", action="store_true",
                    help="the swap probe with every window's past frames hidden (the memory as the only motion cue)")
  swap.add_argument("--authors-golden", default=None,
                    help="the attention probe on the authors' weights and real input of this folder "
                         "($STREAMMOS_SHARED/reference/authors-parity) instead of a checkpoint")
  argv = sys.argv[1:] if argv is None else list(argv)
  return ap.parse_args(override_aliases(argv))


def main(argv: list[str] | None = None) -> int:
  """`python -m streammos_jax.experiments`; returns the exit status."""
  args = parse_args(argv)
  overrides = [s for group in args.set for s in group]
  from streammos_jax import config as config_lib, errors
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()
  progress = not args.no_progress
  split = args.split or "val"
  try:
    if args.table == "memory_probe":
      if not args.checkpoint:
        raise errors.ConfigError("--table memory_probe needs --checkpoint (a trained model folder)")
      from streammos_jax.experiments import memory_probe
      out = args.out or os.path.join(args.workdir, "memory_probe",
                                     os.path.basename(os.path.normpath(args.checkpoint)))
      result = memory_probe.run(args.checkpoint, out, overrides, split, args.seq, args.ks, args.reset_ks,
                                args.num_targets, args.stage, args.max_frames, progress)
      print(result["markdown"])
      print(f"wrote {out}/memory_probe.json, memory_probe.md, " + ", ".join(os.path.basename(p) for p in result["plots"]))
      return 0
    if args.table == "memory_swap":
      from streammos_jax.experiments import memory_swap
      if args.authors_golden:
        attn = memory_swap.golden_attention_probe(args.authors_golden)
        print(memory_swap.format_markdown(None, attn, f"### attention probe: authors' weights, {args.authors_golden}"))
        return 0
      if not args.checkpoint:
        raise errors.ConfigError("--table memory_swap needs --checkpoint (a trained model folder) or --authors-golden")
      out = args.out or os.path.join(args.workdir, "memory_swap",
                                     os.path.basename(os.path.normpath(args.checkpoint)))
      result = memory_swap.run(args.checkpoint, out, overrides, args.split or "test", args.stale_ks, args.donor_split,
                               args.attention_frames, args.stage, args.max_frames, progress, args.hide_past)
      print(result["markdown"])
      print(f"wrote {out}/memory_swap.json, memory_swap.md")
      return 0
    from streammos_jax.config import load_config
    from streammos_jax.experiments import runner
    base = load_config(args.config)
    names = [n.strip() for n in args.variants.split(",") if n.strip()] if args.variants else None
    if args.table == "memory":
      from streammos_jax.experiments import memory_study
      summary = memory_study.run_study(base, args.workdir, overrides, names, args.max_frames, progress,
                                       config_path=args.config)
      print(memory_study.format_markdown(summary))
      return 0
    tables = list(V.TABLES) if args.table == "all" else [args.table]
    if names and len(tables) > 1:
      raise errors.ConfigError("--variants needs a single --table")
    for table in tables:
      summary = runner.run_table(base, args.workdir, table, overrides, names, split, args.max_frames,
                                 progress, config_path=args.config)
      print(runner.format_markdown(summary))
      print(f"wrote {os.path.join(args.workdir, runner.table_dir(table, split))}/results.json, results.md")
  except errors.USER_ERRORS + (ValueError,) as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
