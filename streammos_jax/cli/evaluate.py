"""`streammos-evaluate` / `python evaluate.py`: a checkpoint scored as the SemanticKITTI-MOS benchmark does.

Scans of any size are taken: each window is padded to a bucket of points, `data.eval_points` (the
smallest bucket) or else the next 2^k or 1.5 * 2^k (a real HDL-64E scan: ~119k points in a 64 m
crop -> 131,072); the network compiles once per bucket.
"""
from __future__ import annotations

import argparse
from typing import Sequence

from streammos_jax.cli.common import fail
from streammos_jax.config import override_aliases
from streammos_jax.errors import USER_ERRORS

EPILOG = """Prints the moving-IoU table (raw, V, VI with head 2), precision, recall, timings and one JSON
line. Frames without a .label file stream through but are not scored.

examples:
  python evaluate.py --checkpoint ckpt/ --split test --out predictions/
  python evaluate.py --checkpoint ckpt/ --data-root /data/kitti --sequences 08 --render renders/"""


def parser() -> argparse.ArgumentParser:
  """The evaluate command's flags."""
  p = argparse.ArgumentParser(description="Evaluate a StreamMOS checkpoint as the SemanticKITTI-MOS "
                              "benchmark does.", epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", default="ckpt", metavar="DIR", help="workdir written by train.py (default: ckpt)")
  p.add_argument("--config", default=None, metavar="NAME|FILE",
                 help="config name or .py file instead of the checkpoint's own")
  p.add_argument("--stage", type=int, default=None, choices=(1, 2), help="default: the newest stage")
  p.add_argument("--data-root", default=None, metavar="DIR", help="folder in SemanticKITTI layout (default: the config's)")
  p.add_argument("--sequences", default=None, metavar="IDS", help="comma-separated sequence ids (default: the split's)")
  p.add_argument("--split", default=None, choices=("train", "val", "test"), help="default: config.eval.split")
  p.add_argument("--out", default=None, metavar="DIR",
                 help="write predictions as DIR/sequences/XX/predictions/NNNNNN.label")
  p.add_argument("--render", default=None, metavar="DIR",
                 help="write BEV pictures and IoU-over-time plots here")
  p.add_argument("--tta", action=argparse.BooleanOptionalAction, default=None,
                 help="4-flip test-time augmentation (default: the config's eval.tta)")
  p.add_argument("--max-frames", type=int, default=-1, metavar="N", help="stop after N frames (smoke runs)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value, e.g. --set eval.vote_frames=4 (repeatable)")
  p.add_argument("--no-progress", action="store_true", help="no progress bars")
  return p


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:]), `--config.KEY=VALUE` read as `--set KEY=VALUE`."""
  return parser().parse_args(override_aliases(argv))


def run_evaluate(args: argparse.Namespace) -> int:
  """The table and one JSON line, or a one-line error."""
  from streammos_jax.evaluation.command import run_evaluation
  from streammos_jax.evaluation.run import format_table, json_line
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()
  try:
    result = run_evaluation(args.checkpoint, config_path=args.config, stage=args.stage, sets=args.set,
                            data_root=args.data_root, sequences=args.sequences, split=args.split,
                            out_dir=args.out, render_dir=args.render, tta=args.tta,
                            max_frames=args.max_frames, progress=not args.no_progress)
  except USER_ERRORS as e:
    return fail(f"error: {e}")
  print(f"checkpoint {result['checkpoint']} (stage {result['stage']}); data {result['data_root']}, "
        f"sequences {','.join(result['sequences'])}")
  print(format_table(result))
  print(json_line(result))
  return 0


def main(argv: Sequence[str] | None = None) -> int:
  """Console entry point (`streammos-evaluate`); returns the exit status."""
  return run_evaluate(parse_args(argv))


if __name__ == "__main__":
  import sys
  sys.exit(main())
