"""Config files: finding one by name or path, importing it, upgrading a checkpoint's saved config,
command-line overrides, and a stage's deltas.

A config file is a Python file with `get_config()`; configs/streammos_v.py (the reference) holds
every key and the others start from it. The package ships the repository's configs/ folder as
`streammos_jax.configs`, so a name (`kitti_real`) finds the same file from a checkout and from an
installed wheel. Every config is checked against the schema (config/schema.py) where it enters.
A checkpoint's saved config.json from an older version is upgraded when read (`upgrade_config`):
renamed keys (RENAMED) get their new names; a key that changed what the code does when it was
added (INTRODUCED) takes the value that means the code as it was before, because that is what the
checkpoint was trained with, whatever its config file says today; other keys added since take the
value of the config file the checkpoint was trained with (its `name` field), else of the reference
config. One line on stderr names them.
"""
from __future__ import annotations

import importlib
import importlib.util
import os
import sys

import ml_collections

from streammos_jax.config import schema
from streammos_jax.errors import ConfigError

REFERENCE = "streammos_v"
# Old key -> new key. The two memories were both called "memory" in eval.*: the long-term voting
# memory is now eval.vote_*, the network's short-term feature memory eval.feature_memory_*.
RENAMED = {
    "eval.memory_frames": "eval.vote_frames",
    "eval.memory_stores": "eval.vote_stores",
    "eval.reset_memory": "eval.feature_memory_reset",
    "eval.reset_memory_every": "eval.feature_memory_reset_every",
}
# Key -> the value that means the code before the key existed. data.frame_step came in after
# checkpoints trained with the authors' window t, t-1, t-2 (1), and configs/kitti_real.py has 3
# since: an older kitti_real checkpoint must stream with the window it learned.
INTRODUCED = {
    "data.frame_step": 1,
    "eval.moving_threshold": 0.5,   # the argmax, as before the key
    "train.select_checkpoint": "best",
}


def config_dir() -> str:
  """The folder of the shipped configs (configs/ of the checkout, or the installed copy)."""
  return os.path.dirname(importlib.import_module("streammos_jax.configs").__file__)


def config_names() -> list[str]:
  """Names of the shipped configs."""
  return sorted(f[:-3] for f in os.listdir(config_dir()) if f.endswith(".py") and not f.startswith("_"))


def config_path(name_or_path: str) -> str:
  """The file a config name (`kitti_real`) or path (`configs/kitti_real.py`) means."""
  if name_or_path.endswith(".py") or os.sep in name_or_path or "/" in name_or_path:
    if not os.path.isfile(name_or_path):
      raise ConfigError(f"{name_or_path}: config file not found")
    return name_or_path
  path = os.path.join(config_dir(), name_or_path + ".py")
  if not os.path.isfile(path) or name_or_path.startswith("_"):
    raise ConfigError(f"{name_or_path}: no config of that name (known: {', '.join(config_names())}; "
                      "or give the path of a .py file)")
  return path


def _import_config(path: str) -> ml_collections.ConfigDict:
  name = "_streammos_cfg_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  try:
    spec.loader.exec_module(module)
  except (ImportError, SyntaxError) as e:
    raise ConfigError(f"{path}: cannot be imported ({type(e).__name__}: {e})") from None
  if not callable(getattr(module, "get_config", None)):
    raise ConfigError(f"{path}: a config file must define get_config()")
  try:
    return module.get_config()
  except (AttributeError, KeyError, TypeError, ValueError) as e:
    # ConfigDict's own checks: a group that does not exist, a value of another type.
    raise ConfigError(f"{path}: get_config() failed: {str(e).splitlines()[0] if str(e) else type(e).__name__}"
                      ) from None


def reference_config() -> ml_collections.ConfigDict:
  """configs/streammos_v.py: the paper's config, which holds every key."""
  return _import_config(config_path(REFERENCE))


def missing_keys(config) -> list[str]:
  """Keys of the schema that `config` lacks."""
  return sorted(set(schema.SCHEMA) - set(schema.leaf_keys(config)))


def validate(config, source: str) -> ml_collections.ConfigDict:
  """The config, checked against the schema: one-line ConfigError naming `source` otherwise."""
  return schema.validate(config, source)


def load_config(name_or_path: str) -> ml_collections.ConfigDict:
  """A config by name or path: its file's `get_config()`, checked against the schema."""
  path = config_path(name_or_path)
  return validate(_import_config(path), path)


def _get(config, key: str):
  node = config
  for part in key.split("."):
    node = node[part]
  return node


def _set(config, key: str, value) -> None:
  parts = key.split(".")
  node = config
  with config.unlocked():
    for part in parts[:-1]:
      if part not in node:
        node[part] = ml_collections.ConfigDict()
      node = node[part]
    node[parts[-1]] = value


def upgrade_config(config, source: str) -> ml_collections.ConfigDict:
  """A saved config brought to today's keys (module docstring) and checked; `source` names it."""
  config = ml_collections.ConfigDict(config.to_dict())
  renamed, added = [], []
  for old, new in RENAMED.items():
    group, leaf = old.rsplit(".", 1)
    if group in config and leaf in config[group]:
      value = config[group][leaf]
      with config.unlocked():
        del config[group][leaf]
      if new.rsplit(".", 1)[1] not in config[group]:
        _set(config, new, value)
        renamed.append(f"{old} -> {new}")
  lost = missing_keys(config)
  for key in (k for k in lost if k in INTRODUCED):
    _set(config, key, INTRODUCED[key])
    added.append(f"{key}={INTRODUCED[key]!r} (the code before the key)")
  from_file = [k for k in lost if k not in INTRODUCED]
  if from_file:   # the config file is imported only when a key needs it
    name = str(config.get("name", ""))
    known = name in config_names()
    base = _import_config(config_path(name)) if known else reference_config()
    for key in from_file:
      _set(config, key, _get(base, key))
    added.append(f"{', '.join(from_file)} from configs/{name if known else REFERENCE}.py")
  if renamed or added:
    print(f"{source}: older config upgraded: " + "; ".join(
        (["renamed " + ", ".join(renamed)] if renamed else []) + (["added " + a for a in added])),
        file=sys.stderr)
  return validate(config, source)


def apply_overrides(config, pairs: list[str], source: str = "--set"):
  """`key.sub=value` strings applied to a ConfigDict, each value parsed as its key's kind in the
  schema (`data.val_sequences=04,05` is a tuple of strings); a bad key or value is a ConfigError."""
  for pair in pairs:
    if "=" not in pair:
      raise ConfigError(f"{source} {pair}: expected KEY=VALUE")
    key, text = pair.split("=", 1)
    try:
      value = schema.parse_value(key.strip(), text)
    except ConfigError as e:
      raise ConfigError(f"{source} {pair}: {e}") from None
    _set(config, key.strip(), value)
  return validate(config, source) if pairs else config


def override_aliases(argv) -> list[str]:
  """A command line with the old spelling `--config.KEY=VALUE` (absl's, once train.py's) as
  `--set KEY=VALUE`, the one override syntax of every command; `argv` None: sys.argv[1:]."""
  argv = sys.argv[1:] if argv is None else argv
  return [x for a in argv for x in (("--set", a[len("--config."):]) if a.startswith("--config.") else (a,))]


def stage_config(config, stage: int):
  """The config with the stage's deltas applied (stage 2: head 2 on, its epochs and batch)."""
  c = config.copy_and_resolve_references()
  if stage == 2:
    c.model.head2 = True
    # `stage2.frozen_mode`: 'train' (authors: the frozen stage-1 network runs in training mode,
    # BN on batch statistics with its running statistics updated, dropout on; only its gradients
    # are stopped) or 'inference' (ours: running BN statistics, no dropout, nothing changes).
    c.model.freeze_stage1 = c.stage2.frozen_mode == "inference"
    c.train.epochs = c.stage2.epochs
    c.train.batch_size = c.stage2.batch_size
    c.train.decay_every_epochs = c.stage2.decay_every_epochs
  return c
