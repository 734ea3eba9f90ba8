"""What train.py, evaluate.py and the package's `python -m` tools share: argument handling only.

Flag errors and user errors (`errors.USER_ERRORS`) become one line on stderr, never a traceback;
the command bodies live in their folders (training.train_loop.train, evaluation.command).
"""
from __future__ import annotations

import json
import sys

from streammos_jax.errors import USER_ERRORS
from streammos_jax.xla_options import enable_compilation_cache


def run_absl(run, main) -> int:
  """absl's app.run with flag errors and user errors reduced to one line on stderr."""
  try:
    run(main, flags_parser=_parse_flags)
  except SystemExit as e:
    return int(e.code or 0) if not isinstance(e.code, str) else fail(e.code)
  return 0


def _parse_flags(argv):
  from absl import flags
  try:
    return flags.FLAGS(argv)
  except (flags.Error, KeyError, AttributeError, ValueError, TypeError, FileNotFoundError) as e:
    bad = [a for a in argv[1:] if a.startswith("--config.")]
    if isinstance(e, (KeyError, AttributeError)) and bad:
      keys = ", ".join(a.split("=")[0][len("--config."):] for a in bad)
      raise SystemExit(f"error: unknown config key in --config overrides ({keys}): "
                       f"'{str(e).strip(chr(34) + chr(39))}' is not a field of the config") from None
    msg = str(e).splitlines()[0] if str(e) else type(e).__name__
    raise SystemExit(f"error: {msg}") from None


def fail(msg: str) -> int:
  print(msg, file=sys.stderr)
  return 1


def run_train(config, workdir: str, stage: int, progress: bool) -> int:
  """train.py: one stage into `workdir`; prints the summary as JSON."""
  from streammos_jax.training.train_loop import train
  enable_compilation_cache()
  try:
    summary = train(config, workdir, stage=stage, progress=progress)
  except USER_ERRORS as e:
    return fail(f"error: {e}")
  print(json.dumps(summary))
  return 0


def run_evaluate(args) -> int:
  """evaluate.py: the table and one JSON line, or a one-line error."""
  from streammos_jax.evaluation.command import run_evaluation
  from streammos_jax.evaluation.run import format_table, json_line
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
