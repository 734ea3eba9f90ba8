"""Where data outside the package lives: one environment variable, STREAMMOS_SHARED.

STREAMMOS_SHARED names the folder that holds the real labelled scans (data/semantickitti-train,
-mini, -sample, data/kitti-instances) and reference/ (the authors' stage-1 frame list); in the
development checkout it is ../shared. A config value may start with `$STREAMMOS_SHARED/`
(configs/kitti_real.py's training folder does); a command's flag or a config key given
explicitly always wins. When it is needed and unset, the error says which to set.
"""
from __future__ import annotations

import os

from streammos_jax.errors import ConfigError

ENV = "STREAMMOS_SHARED"
PREFIX = "$" + ENV


def shared_root(what: str, instead: str) -> str:
  """$STREAMMOS_SHARED, or a ConfigError saying that `what` needs it or `instead`."""
  root = os.environ.get(ENV, "")
  if not root:
    raise ConfigError(f"{what}: {ENV} is not set; set it to the folder that holds data/ and "
                      f"reference/ (../shared beside a checkout), or {instead}")
  if not os.path.isdir(root):
    raise ConfigError(f"{ENV}={root}: folder not found (needed for {what}; or {instead})")
  return root


def shared_data(name: str, flag: str) -> str:
  """$STREAMMOS_SHARED/data/<name> for a command whose `flag` was not given."""
  path = os.path.join(shared_root(f"data/{name}", f"pass {flag} DIR"), "data", name)
  if not os.path.isdir(path):
    raise ConfigError(f"{path}: folder not found (from {ENV}; or pass {flag} DIR)")
  return path


def resolve(value: str, key: str) -> str:
  """A config path value with a leading `$STREAMMOS_SHARED/` expanded (`key` names it in errors)."""
  if not value.startswith(PREFIX):
    return value
  rest = value[len(PREFIX):].lstrip("/")
  return os.path.join(shared_root(f"{key}={value}", f"override {key}"), rest)


FOLDER_KEYS = ("data.root", "data.val_root", "data.mix_root", "data.watch_root", "data.augment.instance_bank")


def resolve_folders(config):
  """The config with `$STREAMMOS_SHARED/` expanded in its data folders (a ConfigError when one
  needs it and it is unset); for a job about to read them (training, evaluation)."""
  with config.unlocked():
    for key in FOLDER_KEYS:
      group, leaf = key.rsplit(".", 1)
      node = config
      for part in group.split("."):
        node = node[part]
      node[leaf] = resolve(str(node[leaf]), key)
  return config
