"""What train.py and evaluate.py share: clean one-line errors, default data generation."""
from __future__ import annotations

import json
import os
import sys


class ConfigError(ValueError):
  """A bad config override or value."""


def user_errors() -> tuple[type, ...]:
  """Exceptions that mean bad input: printed as one line, never a traceback."""
  from streammos_jax.data.kitti_io import DataError
  from streammos_jax.training.checkpoint import CheckpointError
  from streammos_jax.training.train_loop import TrainingError
  return (DataError, CheckpointError, TrainingError, ConfigError, FileNotFoundError)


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


def enable_compilation_cache() -> None:
  """A persistent XLA cache (JAX_COMPILATION_CACHE_DIR, else ~/.cache/streammos-jax/xla): a resumed
  or repeated run skips the minute of compilation that the network costs on a CPU."""
  import jax
  from absl import logging as absl_logging
  absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every save at INFO
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
      os.path.expanduser("~"), ".cache", "streammos-jax", "xla")
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def ensure_data(config) -> None:
  """Generates the simulator's data set when the config points at the absent default root (data.root,
  and data.mix_root when a mix is configured)."""
  from streammos_jax.data.training_data import training_roots
  for root in training_roots(config):
    if os.path.isdir(os.path.join(root, "sequences")):
      continue
    if os.path.normpath(root) != os.path.normpath("data/synthetic") and not root.endswith("synthetic"):
      from streammos_jax.data.kitti_io import DataError
      raise DataError(f"{root}: no sequences/ folder (give the SemanticKITTI root: "
                      f"--config.data.root for train.py, --data-root for evaluate.py)")
    from streammos_jax.synthetic.simulate import generate
    print(f"generating the simulator's '{config.data.synthetic_preset}' data set into {root} ...", flush=True)
    generate(root, preset=config.data.synthetic_preset, seed=0)


def run_train(config, workdir: str, stage: int, progress: bool) -> int:
  from streammos_jax.training.train_loop import train
  enable_compilation_cache()
  try:
    ensure_data(config)
    summary = train(config, workdir, stage=stage, progress=progress)
  except user_errors() as e:
    return _fail(f"error: {e}")
  print(json.dumps(summary))
  return 0


def apply_overrides(config, pairs: list[str]):
  """`key.sub=value` strings applied to a ConfigDict; values parsed as Python literals when they can be."""
  import ast
  for pair in pairs:
    if "=" not in pair:
      raise ConfigError(f"--set {pair}: expected KEY=VALUE")
    key, value = pair.split("=", 1)
    node = config
    parts = key.split(".")
    for p in parts[:-1]:
      if p not in node:
        raise ConfigError(f"--set {pair}: unknown config key '{key}'")
      node = node[p]
    if parts[-1] not in node:
      raise ConfigError(f"--set {pair}: unknown config key '{key}'")
    try:
      parsed = ast.literal_eval(value)
    except (ValueError, SyntaxError):
      parsed = value
    with config.unlocked():
      node[parts[-1]] = parsed
  return config


def run_evaluate(args) -> int:
  """evaluate.py's body: load, stream, vote, score, write; one-line errors for bad input."""
  enable_compilation_cache()
  try:
    from streammos_jax.data.dataset import SemanticKittiSequences
    from streammos_jax.data.training_data import split_root
    from streammos_jax.evaluation.checkpoint_loading import load_model
    from streammos_jax.evaluation.run import evaluate, format_table, json_line
    config, variables, stage, step_dir = load_model(args.checkpoint, args.config, args.stage)
    apply_overrides(config, args.set)
    if args.sequences:
      seqs = [s.strip() for s in args.sequences.split(",") if s.strip()]
      root = args.data_root or config.data.root
    else:
      split = args.split or config.eval.split
      seqs = list(config.data[f"{split}_sequences"])
      root = args.data_root or split_root(config, split)
    if not args.data_root:
      ensure_data(config)
    dataset = SemanticKittiSequences(root, seqs, config)
    result = evaluate(config, variables, dataset, tta=args.tta, out_dir=args.out, render_dir=args.render,
                      max_frames=args.max_frames, progress=not args.no_progress)
  except user_errors() as e:
    return _fail(f"error: {e}")
  result.update({"checkpoint": step_dir, "stage": stage, "data_root": root, "sequences": seqs})
  print(f"checkpoint {step_dir} (stage {stage}); data {root}, sequences {','.join(seqs)}")
  print(format_table(result))
  print(json_line(result))
  return 0
