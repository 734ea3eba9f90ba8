"""No folder of the package imports one above it, imports inside functions included; configs hold
every key the code reads (no fallback defaults in code)."""
from __future__ import annotations

import ast
import glob
import os

from conftest import REPO_ROOT

PKG = os.path.join(REPO_ROOT, "streammos_jax")
# Bottom to top; a module may import its own layer or any below it.
LAYERS = [("errors", "config", "xla_options"), ("data",), ("synthetic",), ("model",), ("voting",),
          ("checkpoint",), ("convert_torch",), ("segment",), ("evaluation",), ("training",), ("pipeline",),
          ("experiments",), ("cli",)]
LEVEL = {name: i for i, names in enumerate(LAYERS) for name in names}


def _imports():
  for path in glob.glob(os.path.join(PKG, "**", "*.py"), recursive=True):
    rel = os.path.relpath(path, PKG)
    unit = rel.split(os.sep)[0].removesuffix(".py")
    if unit == "__init__":
      continue
    for node in ast.walk(ast.parse(open(path).read())):
      mods = []
      if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("streammos_jax"):
        mods = [node.module + "." + a.name for a in node.names] if node.module == "streammos_jax" else [node.module]
      elif isinstance(node, ast.Import):
        mods = [a.name for a in node.names if a.name.startswith("streammos_jax")]
      for m in mods:
        parts = m.split(".")
        if len(parts) > 1:
          yield rel, node.lineno, unit, parts[1]


def test_every_folder_has_a_layer():
  units = {p.removesuffix(".py") for p in os.listdir(PKG) if p != "__init__.py" and not p.startswith("__")
           and (p.endswith(".py") or os.path.isdir(os.path.join(PKG, p)))}
  assert units <= set(LEVEL), units - set(LEVEL)


def test_no_import_goes_up_a_layer():
  upward = [f"{rel}:{line}: {unit} imports {target}" for rel, line, unit, target in _imports()
            if LEVEL[target] > LEVEL[unit]]
  assert not upward, "\n".join(upward)


def test_no_config_fallbacks_in_code():
  """`config.x.get("key", default)` would be a second truth beside the config files."""
  found = []
  for path in glob.glob(os.path.join(PKG, "**", "*.py"), recursive=True):
    if os.path.relpath(path, PKG) == "config.py":   # the upgrader of old saved configs reads them
      continue
    for node in ast.walk(ast.parse(open(path).read())):
      if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get"
          and len(node.args) >= 1):
        recv = ast.unparse(node.func.value)
        if recv.split(".")[0] in ("config", "cfg", "c", "e", "aug", "aug_cfg", "data") and (
            recv.startswith(("config", "cfg")) or "." not in recv):
          found.append(f"{os.path.relpath(path, REPO_ROOT)}:{node.lineno}: {ast.unparse(node)}")
  assert not found, "\n".join(found)


def test_config_files_are_complete():
  from streammos_jax.config import _import_config, missing_keys
  for path in sorted(glob.glob(os.path.join(REPO_ROOT, "configs", "*.py"))):
    if not path.endswith("__init__.py"):
      assert missing_keys(_import_config(path)) == [], path
