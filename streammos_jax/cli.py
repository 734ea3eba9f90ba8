"""What train.py and evaluate.py share: clean one-line errors, default data generation."""
from __future__ import annotations

import json
import os
import sys


def user_errors() -> tuple[type, ...]:
  """Exceptions that mean bad input: printed as one line, never a traceback."""
  from streammos_jax.data.kitti_io import DataError
  from streammos_jax.training.checkpoint import CheckpointError
  from streammos_jax.training.train_loop import TrainingError
  return (DataError, CheckpointError, TrainingError, FileNotFoundError)


def run_absl(run, main) -> int:
  """absl's app.run with flag errors and user errors reduced to one line on stderr."""
  from absl import flags
  try:
    run(main, flags_parser=_parse_flags)
  except SystemExit as e:
    return int(e.code or 0) if not isinstance(e.code, str) else _fail(e.code)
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


def _fail(msg: str) -> int:
  print(msg, file=sys.stderr)
  return 1


def ensure_data(config) -> None:
  """Generates the simulator's data set when the config points at the absent default root."""
  root = config.data.root
  if os.path.isdir(os.path.join(root, "sequences")):
    return
  if os.path.normpath(root) != os.path.normpath("data/synthetic") and not root.endswith("synthetic"):
    from streammos_jax.data.kitti_io import DataError
    raise DataError(f"{root}: no sequences/ folder (point --config.data.root at SemanticKITTI)")
  from streammos_jax.synthetic.simulate import generate
  print(f"generating the simulator's '{config.data.synthetic_preset}' data set into {root} ...", flush=True)
  generate(root, preset=config.data.synthetic_preset, seed=0)


def run_train(config, workdir: str, stage: int, progress: bool) -> int:
  from streammos_jax.training.train_loop import train
  try:
    ensure_data(config)
    summary = train(config, workdir, stage=stage, progress=progress)
  except user_errors() as e:
    return _fail(f"error: {e}")
  print(json.dumps(summary))
  return 0
