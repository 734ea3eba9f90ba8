"""Experiment configs: Python files with `get_config()`, the one place every default lives.

Code reads config keys directly and never supplies a default of its own. A config file must hold
every key of the reference config (configs/streammos_v.py, which all configs start from); a file
that lacks one is a one-line ConfigError. A checkpoint's saved config.json from an older version is
upgraded when read (`upgrade_config`): renamed keys (RENAMED) get their new names, and keys added
since take the value of the config file the checkpoint was trained with (configs/<name>.py, its
`name` field), else of the reference config; one line on stderr names them.
"""
from __future__ import annotations

import ast
import importlib.util
import os
import sys

import ml_collections

from streammos_jax.errors import ConfigError

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CONFIG_DIR = os.path.join(REPO_ROOT, "configs")
REFERENCE = "streammos_v"
# Old key -> new key. The two memories were both called "memory" in eval.*: the long-term voting
# memory is now eval.vote_*, the network's short-term feature memory eval.feature_memory_*.
RENAMED = {
    "eval.memory_frames": "eval.vote_frames",
    "eval.memory_stores": "eval.vote_stores",
    "eval.reset_memory": "eval.feature_memory_reset",
    "eval.reset_memory_every": "eval.feature_memory_reset_every",
}
STAGE2_MODES = ("train", "inference")


def _import_config(path: str) -> ml_collections.ConfigDict:
  if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)
  name = "_streammos_cfg_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()


def _keys(config, prefix: str = "", leaves: bool = False) -> set[str]:
  """Dotted keys of a ConfigDict: every key, or (`leaves`) only those that hold values."""
  out = set()
  for k, v in config.items():
    group = isinstance(v, ml_collections.ConfigDict)
    if not (leaves and group):
      out.add(prefix + k)
    if group:
      out |= _keys(v, prefix + k + ".", leaves)
  return out


def reference_config() -> ml_collections.ConfigDict:
  """configs/streammos_v.py: the paper's config, which holds every key."""
  return _import_config(os.path.join(CONFIG_DIR, REFERENCE + ".py"))


def missing_keys(config) -> list[str]:
  """Keys of the reference config that `config` lacks."""
  return sorted(_keys(reference_config(), leaves=True) - _keys(config))


def check_complete(config, source: str) -> None:
  """One-line ConfigError naming `source` when the config lacks keys of the reference config."""
  lost = missing_keys(config)
  if lost:
    raise ConfigError(f"{source}: lacks config key(s) {', '.join(lost)} (start from "
                      f"configs/{REFERENCE}.py's get_config())")


def load_config(path: str) -> ml_collections.ConfigDict:
  """Imports a config file by path and returns its `get_config()`, checked to be complete."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: config file not found")
  config = _import_config(path)
  check_complete(config, path)
  return config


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
  """A saved config brought to today's keys (module docstring); `source` names it in the line."""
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
  if lost:
    name = str(config.get("name", ""))
    path = os.path.join(CONFIG_DIR, f"{name}.py")
    base = _import_config(path) if name and os.path.isfile(path) else reference_config()
    base_name = name if name and os.path.isfile(path) else REFERENCE
    for key in lost:
      _set(config, key, _get(base, key))
    added.append(f"{', '.join(lost)} from configs/{base_name}.py")
  if renamed or added:
    print(f"{source}: older config upgraded: " + "; ".join(
        (["renamed " + ", ".join(renamed)] if renamed else []) + (["added " + a for a in added])),
        file=sys.stderr)
  return config


def apply_overrides(config, pairs: list[str]):
  """`key.sub=value` strings applied to a ConfigDict; values parsed as Python literals when they
  can be; an unknown key is a ConfigError."""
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


def stage_config(config, stage: int):
  """The config with the stage's deltas applied (stage 2: head 2 on, its epochs and batch)."""
  c = config.copy_and_resolve_references()
  if stage == 2:
    c.model.head2 = True
    # `stage2.frozen_mode`: 'train' (authors: the frozen stage-1 network runs in training mode,
    # BN on batch statistics with its running statistics updated, dropout on; only its gradients
    # are stopped) or 'inference' (ours: running BN statistics, no dropout, nothing changes).
    mode = c.stage2.frozen_mode
    if mode not in STAGE2_MODES:
      raise ConfigError(f"stage2.frozen_mode={mode!r}; expected one of {STAGE2_MODES}")
    c.model.freeze_stage1 = mode == "inference"
    c.train.epochs = c.stage2.epochs
    c.train.batch_size = c.stage2.batch_size
    c.train.decay_every_epochs = c.stage2.decay_every_epochs
  return c
