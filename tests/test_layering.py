"""No folder of the package imports one above it, imports inside functions included; configs hold
every key the code reads (no fallback defaults in code)."""
from __future__ import annotations

import ast
import glob
import os

from conftest import REPO_ROOT

PKG = os.path.join(REPO_ROOT, "streammos_jax")
# Bottom to top; a module may import its own layer or any below it.
LAYERS = [("errors", "config", "xla_options", "compiled"), ("data",), ("synthetic",), ("model",), ("voting",),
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


CONFIG_NAMES = ("config", "cfg", "c", "aug", "aug_cfg", "data", "cfg_train", "model_cfg")


def _config_like(node: ast.AST) -> bool:
  """An expression that names a config or one of its groups (`config.data`, `cfg`, `model_cfg`, ...)."""
  text = ast.unparse(node)
  head = text.split(".")[0].split("[")[0]
  return head in CONFIG_NAMES or head.endswith(("_cfg", "_config"))


def config_fallbacks(source: str, name: str = "<source>") -> list[str]:
  """Places where code supplies a config default of its own: `config.x.get("k", d)`,
  `getattr(cfg, "k", d)`, `cfg[k] if k in cfg else d` (an `if`/`IfExp` on a key's presence in a
  config), and helpers that take a `default` and test a key's presence in their first argument."""
  found = []
  for node in ast.walk(ast.parse(source)):
    bad = False
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "get":
      bad = len(node.args) >= 1 and _config_like(node.func.value)
    elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "getattr":
      bad = len(node.args) == 3 and _config_like(node.args[0])
    elif isinstance(node, (ast.IfExp, ast.If)) and isinstance(node.test, ast.Compare):
      bad = any(isinstance(op, (ast.In, ast.NotIn)) and _config_like(right)
                for op, right in zip(node.test.ops, node.test.comparators))
    elif isinstance(node, ast.FunctionDef) and node.args.args:
      params = [a.arg for a in node.args.args + node.args.kwonlyargs]
      first = params[0]
      probes = [n for n in ast.walk(node) if isinstance(n, ast.Compare) and any(
          isinstance(op, (ast.In, ast.NotIn)) and isinstance(r, ast.Name) and r.id == first
          for op, r in zip(n.ops, n.comparators))]
      probes += [n for n in ast.walk(node) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)
                 and n.func.id == "getattr" and len(n.args) == 3 and isinstance(n.args[0], ast.Name)
                 and n.args[0].id == first]
      bad = "default" in params and bool(probes)
    if bad:
      found.append(f"{name}:{node.lineno}: {ast.unparse(node).splitlines()[0]}")
  return found


def test_no_config_fallbacks_in_code():
  """A default supplied in code would be a second truth beside the schema and the config files."""
  found = []
  for path in glob.glob(os.path.join(PKG, "**", "*.py"), recursive=True):
    if os.path.relpath(path, PKG).startswith("config" + os.sep):   # the upgrader of old saved configs
      continue
    found += config_fallbacks(open(path).read(), os.path.relpath(path, REPO_ROOT))
  assert not found, "\n".join(found)


def test_the_fallback_check_catches_each_kind():
  """Each way of supplying a default that the package once had (model/streammos.py's `_get`,
  training/losses.py's `_cfg`) or could have is caught; plain reads are not."""
  caught = [
      "x = config.train.get('lr', 0.1)",
      "x = getattr(cfg_train, 'lr', 0.1)",
      "x = config.model.fusion_layers if 'fusion_layers' in config.model else 2",
      "def _get(cfg, key, default):\n  return cfg[key] if key in cfg else default",
      "def _cfg(cfg, key, default):\n  try:\n    return cfg[key]\n  except KeyError:\n    return getattr(cfg, key, default)",
      "def pick(node, key, default=None):\n  if key in node:\n    return node[key]\n  return default",
  ]
  for snippet in caught:
    assert config_fallbacks(snippet), snippet
  fine = ["x = config.train.lr", "x = {'a': 1}.get('a', 0)", "y = 'VI' if 'VI' in variants else 'V'",
          "def _read_json(path, default=None):\n  return default"]
  for snippet in fine:
    assert not config_fallbacks(snippet), snippet


def test_config_files_are_complete():
  from streammos_jax.config import _import_config, missing_keys
  for path in sorted(glob.glob(os.path.join(REPO_ROOT, "configs", "*.py"))):
    if not path.endswith("__init__.py"):
      assert missing_keys(_import_config(path)) == [], path


def test_the_wheel_lists_every_package():
  """pyproject.toml names the packages (configs/ is mapped in): a new folder must be added."""
  import tomllib
  listed = set(tomllib.load(open(os.path.join(REPO_ROOT, "pyproject.toml"), "rb"))["tool"]["setuptools"]["packages"])
  folders = {"streammos_jax"} | {"streammos_jax." + os.path.relpath(os.path.dirname(p), PKG).replace(os.sep, ".")
                                 for p in glob.glob(os.path.join(PKG, "**", "__init__.py"), recursive=True)
                                 if os.path.dirname(p) != PKG}
  assert listed == folders | {"streammos_jax.configs"}
