"""Converts an authors' StreamMOS checkpoint into a workdir that evaluate.py reads.

    streammos-convert --state-dict StreamMOS.pth --stage 1 --out ckpt_authors
    streammos-evaluate --checkpoint ckpt_authors --data-root /data/SemanticKITTI --sequences 08
"""
from __future__ import annotations

import argparse
import os
import sys


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:])."""
  prog = "streammos-convert" if os.path.basename(sys.argv[0]).startswith("streammos-convert") \
      else "python -m streammos_jax.convert_torch"
  p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0],
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="example:\n" + "\n".join(__doc__.splitlines()[2:4]))
  p.add_argument("--state-dict", required=True, help=".pth saved by the authors' training scripts, or a .npz of torch names")
  p.add_argument("--stage", type=int, choices=(1, 2), required=True,
                 help="1: StreamMOS (motion head); 2: StreamMOS_seg (adds the movable head 'refine.*')")
  p.add_argument("--out", required=True, help="workdir to write (must not hold a checkpoint of that stage yet)")
  p.add_argument("--config", default="streammos_v", metavar="NAME|FILE",
                 help="config name or .py file (default: streammos_v, the paper's)")
  return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
  """Console entry point (`streammos-convert`); returns the exit status."""
  args = parse_args(argv)
  from streammos_jax.config import load_config
  from streammos_jax.convert_torch import (ConversionError, PthError, convert, load_state_dict,
                                           write_workdir)
  from streammos_jax.errors import USER_ERRORS
  try:
    config = load_config(args.config)
    sd = load_state_dict(args.state_dict)
    variables, report = convert(sd, config, args.stage)
    if report.unknown:
      print(f"{args.state_dict}: {len(report.unknown)} entries not in the authors' network, skipped: "
            + ", ".join(report.unknown[:8]) + (" ..." if len(report.unknown) > 8 else ""), file=sys.stderr)
    meta = {"source": os.path.abspath(args.state_dict), "stage": args.stage, "config": args.config,
            "conversion": report.summary(), "skipped_unused": report.skipped_unused,
            "skipped_unknown": report.unknown}
    where = write_workdir(args.out, config, variables, args.stage, meta)
  except (ConversionError, PthError) + USER_ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(f"{args.state_dict}: {report.summary()}")
  print(f"wrote {where}; evaluate with: python evaluate.py --checkpoint {args.out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
