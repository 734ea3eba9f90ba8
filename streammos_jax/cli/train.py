"""`streammos-train` / `python train.py`: one training stage into a workdir."""
from __future__ import annotations

import argparse
import json
from typing import Sequence

from streammos_jax.cli.common import fail
from streammos_jax.config import override_aliases
from streammos_jax.errors import USER_ERRORS

EPILOG = """examples:
  python train.py --stage 1                                   # config small into ckpt/
  python train.py --stage 2                                   # movable head on the frozen stage 1
  python train.py --config kitti_real --workdir ckpt_real --set train.batch_size=2"""


def parser() -> argparse.ArgumentParser:
  """The train command's flags."""
  p = argparse.ArgumentParser(description="Train StreamMOS, one stage (resumes from the workdir's "
                              "latest checkpoint).", epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--config", default="small", metavar="NAME|FILE",
                 help="config name (e.g. kitti_real) or a .py file (default: small)")
  p.add_argument("--stage", type=int, default=1, choices=(1, 2),
                 help="1: motion network (default); 2: movable head on the frozen stage 1")
  p.add_argument("--workdir", default="ckpt", metavar="DIR",
                 help="checkpoints, metrics and the config (default: ckpt)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value, e.g. --set train.epochs=4 (repeatable; the old "
                      "--config.KEY=VALUE works too)")
  p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                 help="a progress bar (default; --noprogress works too)")
  p.add_argument("--noprogress", dest="progress", action="store_false", help=argparse.SUPPRESS)
  return p


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:]), `--config.KEY=VALUE` read as `--set KEY=VALUE`."""
  return parser().parse_args(override_aliases(argv))


def build_config(args: argparse.Namespace):
  """The config `--config` names with the `--set` overrides applied (ConfigError when bad)."""
  from streammos_jax.config import apply_overrides, load_config
  return apply_overrides(load_config(args.config), list(args.set))


def run_train(config, workdir: str, stage: int, progress: bool) -> int:
  """One stage into `workdir`; prints the summary as JSON, or a one-line error."""
  from streammos_jax.training.train_loop import train
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()
  try:
    summary = train(config, workdir, stage=stage, progress=progress)
  except USER_ERRORS as e:
    return fail(f"error: {e}")
  print(json.dumps(summary))
  return 0


def main(argv: Sequence[str] | None = None) -> int:
  """Console entry point (`streammos-train`); returns the exit status."""
  args = parse_args(argv)
  try:
    config = build_config(args)
  except USER_ERRORS as e:
    return fail(f"error: {e}")
  return run_train(config, args.workdir, args.stage, args.progress)


if __name__ == "__main__":
  import sys
  sys.exit(main())
