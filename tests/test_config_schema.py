"""The typed config schema: every key declared once, checked where a config enters, one line per error."""
from __future__ import annotations

import glob
import json
import os

import pytest

from conftest import REPO_ROOT
from streammos_jax import config as config_lib
from streammos_jax.config import schema
from streammos_jax.errors import ConfigError


def _leaves(config) -> set[str]:
  return set(schema.leaf_keys(config))


def test_the_schema_declares_exactly_the_reference_keys():
  assert _leaves(config_lib.reference_config()) == set(schema.SCHEMA)


@pytest.mark.parametrize("name", config_lib.config_names())
def test_every_shipped_config_passes(name):
  assert schema.problems(config_lib.load_config(name)) == []


def test_names_and_paths_find_the_same_file():
  assert config_lib.config_names() == sorted(
      os.path.basename(p)[:-3] for p in glob.glob(os.path.join(REPO_ROOT, "configs", "[!_]*.py")))
  by_name = config_lib.load_config("kitti_real").to_dict()
  assert by_name == config_lib.load_config(os.path.join(REPO_ROOT, "configs", "kitti_real.py")).to_dict()


def test_choices_match_the_code_that_branches_on_them():
  from streammos_jax import synthetic, xla_options
  assert set(schema.choices("data.synthetic_preset")) == set(synthetic.PRESETS)
  assert set(schema.choices("cpu_library")) == set(xla_options.CPU_LIBRARIES)


def _config_file(tmp_path, body: str) -> str:
  path = tmp_path / "mine.py"
  path.write_text("from streammos_jax.configs import tiny\n\n\ndef get_config():\n  c = tiny.get_config()\n"
                  + "".join(f"  {line}\n" for line in body.splitlines()) + "  return c\n")
  return str(path)


@pytest.mark.parametrize("body, says", [
    ("c.model.views = 'diagonal'", "model.views='diagonal': expected one of 'series', 'parallel', 'bev', 'rv'"),
    ("c.train.lr = 'fast'", "field 'lr' (reference). fast is of original type <class 'str'>"),
    ("c.train.epochs = None", "train.epochs=None: expected a number"),
    ("c.grid.crop_min = (1.0, 2.0)", "grid.crop_min=(1.0, 2.0): expected a tuple of 3 numbers (got 2)"),
    ("with c.unlocked():\n  c.train.learning_rate = 0.1", "unknown key train.learning_rate"),
    ("c.trian.lr = 0.1", "get_config() failed"),
    ("del c.eval['tta']", "lacks config key(s) eval.tta"),
])
def test_a_bad_config_file_is_one_line_naming_key_value_and_choices(tmp_path, body, says):
  path = _config_file(tmp_path, body)
  with pytest.raises(ConfigError) as e:
    config_lib.load_config(path)
  msg = str(e.value)
  assert msg.startswith(path) and says in msg and "\n" not in msg


def test_an_unknown_config_name_lists_the_known_ones():
  with pytest.raises(ConfigError, match="kitti_rael: no config of that name .*kitti_real"):
    config_lib.load_config("kitti_rael")


def test_overrides_are_parsed_as_their_key_kind():
  c = config_lib.load_config("tiny")
  config_lib.apply_overrides(c, ["train.epochs=0.5", "data.val_sequences=04,05", "eval.tta=false",
                                 "model.scan_unroll=None", "grid.crop_min=(-1, -2, -3)", "train.init_from=ckpt"])
  assert (c.train.epochs, c.data.val_sequences, c.eval.tta) == (0.5, ("04", "05"), False)
  assert (c.model.scan_unroll, tuple(c.grid.crop_min), c.train.init_from) == (None, (-1, -2, -3), "ckpt")
  for bad, says in [("model.fusion=sum", "expected one of 'none'"), ("seed=1.5", "expected an integer"),
                    ("train.lrr=1", "unknown config key 'train.lrr'"), ("eval.tta", "expected KEY=VALUE")]:
    with pytest.raises(ConfigError, match=says):
      config_lib.apply_overrides(c, [bad])


def test_a_checkpoint_config_that_fails_the_schema_is_one_line(tmp_path):
  from streammos_jax.checkpoint import store
  saved = config_lib.load_config("tiny").to_dict()
  saved["eval"]["raw_label"] = "argmax2"
  (tmp_path / "config.json").write_text(json.dumps(saved))
  with pytest.raises(ConfigError) as e:
    store.read_config(str(tmp_path))
  assert str(e.value) == (f"{tmp_path / 'config.json'}: eval.raw_label='argmax2': expected one of "
                          "'argmax3', 'static_moving'")


def test_an_old_checkpoint_config_is_upgraded_then_checked(tmp_path, capsys):
  from streammos_jax.checkpoint import store
  saved = config_lib.load_config("tiny").to_dict()
  del saved["data"]["frame_list_file"]
  saved["eval"]["memory_frames"] = saved["eval"].pop("vote_frames")
  (tmp_path / "config.json").write_text(json.dumps(saved))
  c = store.read_config(str(tmp_path))
  assert c.eval.vote_frames == saved["eval"]["memory_frames"]
  assert c.data.frame_list_file == config_lib.load_config("tiny").data.frame_list_file
  err = capsys.readouterr().err
  assert "eval.memory_frames -> eval.vote_frames" in err and "added data.frame_list_file from configs/tiny.py" in err


def test_a_checkpoint_from_before_frame_step_keeps_the_authors_window(tmp_path, capsys):
  """configs/kitti_real.py has data.frame_step = 3 now; a kitti_real checkpoint saved before the
  key existed was trained on t, t-1, t-2 and must stream with it, not with today's file."""
  from streammos_jax.checkpoint import store
  assert config_lib.load_config("kitti_real").data.frame_step == 3
  saved = config_lib.load_config("kitti_real").to_dict()
  del saved["data"]["frame_step"]
  del saved["data"]["frame_list_file"]
  (tmp_path / "config.json").write_text(json.dumps(saved))
  c = store.read_config(str(tmp_path))
  assert c.data.frame_step == 1
  assert c.data.frame_list_file == config_lib.load_config("kitti_real").data.frame_list_file
  err = capsys.readouterr().err
  assert "added data.frame_step=1 (the code before the key)" in err
  assert "added data.frame_list_file from configs/kitti_real.py" in err
  saved["data"]["frame_step"] = 3                       # saved with the key: kept as saved
  (tmp_path / "config.json").write_text(json.dumps(saved))
  assert store.read_config(str(tmp_path)).data.frame_step == 3


def test_a_checkpoint_from_before_moving_threshold_keeps_the_argmax(tmp_path, capsys):
  """configs/kitti_real.py labels with eval.moving_threshold = 0.7 now; a checkpoint saved before
  the key keeps the argmax (0.5) it was measured with."""
  from streammos_jax.checkpoint import store
  assert config_lib.load_config("kitti_real").eval.moving_threshold == 0.7
  assert config_lib.load_config("tiny").eval.moving_threshold == 0.5
  saved = config_lib.load_config("kitti_real").to_dict()
  del saved["eval"]["moving_threshold"]
  (tmp_path / "config.json").write_text(json.dumps(saved))
  assert store.read_config(str(tmp_path)).eval.moving_threshold == 0.5
  assert "added eval.moving_threshold=0.5 (the code before the key)" in capsys.readouterr().err


def test_select_checkpoint_upgrades_to_best_and_refuses_other_words(tmp_path, capsys):
  """A checkpoint saved before train.select_checkpoint chose on its val set ('best'); any word
  but best / last stops in one line."""
  from streammos_jax.checkpoint import store
  assert config_lib.load_config("kitti_real_all6").train.select_checkpoint == "last"
  assert config_lib.load_config("kitti_real").train.select_checkpoint == "best"
  saved = config_lib.load_config("kitti_real_all6").to_dict()
  del saved["train"]["select_checkpoint"]
  (tmp_path / "config.json").write_text(json.dumps(saved))
  assert store.read_config(str(tmp_path)).train.select_checkpoint == "best"
  assert "added train.select_checkpoint='best' (the code before the key)" in capsys.readouterr().err
  with pytest.raises(ConfigError, match="train.select_checkpoint"):
    config_lib.apply_overrides(config_lib.load_config("tiny"), ["train.select_checkpoint=first"])


def test_shared_data_paths_come_from_one_variable(monkeypatch, tmp_path):
  c = config_lib.load_config("kitti_real")
  assert c.data.root == "$STREAMMOS_SHARED/data/semantickitti-train"
  monkeypatch.delenv("STREAMMOS_SHARED", raising=False)
  with pytest.raises(ConfigError) as e:
    config_lib.resolve_folders(c)
  assert "STREAMMOS_SHARED is not set" in str(e.value) and "override data.root" in str(e.value)
  with pytest.raises(ConfigError, match="pass --mini-root DIR"):
    config_lib.shared_data("semantickitti-mini", "--mini-root")
  (tmp_path / "data" / "semantickitti-train").mkdir(parents=True)
  monkeypatch.setenv("STREAMMOS_SHARED", str(tmp_path))
  assert config_lib.resolve_folders(c).data.root == str(tmp_path / "data" / "semantickitti-train")


def test_training_with_a_bad_config_writes_nothing(tmp_path, monkeypatch):
  from streammos_jax.training.train_loop import train
  c = config_lib.load_config("kitti_real")
  monkeypatch.delenv("STREAMMOS_SHARED", raising=False)
  with pytest.raises(ConfigError, match="STREAMMOS_SHARED is not set"):
    train(c, str(tmp_path / "w"))
  c = config_lib.load_config("tiny")
  with c.unlocked():
    c.model.fusion = "sum"
  with pytest.raises(ConfigError, match="the training config: model.fusion='sum'"):
    train(c, str(tmp_path / "w"))
  assert not (tmp_path / "w").exists()


def test_no_library_module_names_a_checkout_path():
  """Data outside the package is found through STREAMMOS_SHARED or a flag, never ../shared or the
  checkout's folders (docstrings may say where the development data lies)."""
  import ast
  found = []
  for path in glob.glob(os.path.join(REPO_ROOT, "streammos_jax", "**", "*.py"), recursive=True):
    if path.endswith(os.path.join("config", "paths.py")):   # the one place that explains the variable
      continue
    tree = ast.parse(open(path).read())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    for n in ast.walk(tree):
      text = n.value if isinstance(n, ast.Constant) and isinstance(n.value, str) and id(n) not in docs else ""
      joined = (isinstance(n, ast.Call) and ast.unparse(n.func).endswith("path.join")
                and any(isinstance(a, ast.Constant) and a.value == "shared" for a in n.args))
      if "../shared" in text or joined or (isinstance(n, ast.Name) and n.id == "REPO_ROOT"):
        found.append(f"{os.path.relpath(path, REPO_ROOT)}:{n.lineno}: {ast.unparse(n)[:80]}")
  assert not found, "\n".join(found)
