"""Loading experiment configs (Python files with `get_config()`)."""
from __future__ import annotations

import importlib.util
import os
import sys

import ml_collections

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_config(path: str) -> ml_collections.ConfigDict:
  """Imports a config file by path and returns its `get_config()`."""
  if not os.path.isfile(path):
    raise FileNotFoundError(f"{path}: config file not found")
  if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)
  name = "_streammos_cfg_" + os.path.splitext(os.path.basename(path))[0]
  spec = importlib.util.spec_from_file_location(name, path)
  module = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(module)
  return module.get_config()
