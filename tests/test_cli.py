"""The console scripts: short --help, one override syntax, one-line errors (no training here)."""
from __future__ import annotations

import importlib
import os
import sys
import tomllib

import pytest

from conftest import REPO_ROOT

with open(os.path.join(REPO_ROOT, "pyproject.toml"), "rb") as _f:
  SCRIPTS = tomllib.load(_f)["project"]["scripts"]


def _entry(name: str):
  """The `main` a console script of pyproject.toml points at."""
  module, func = SCRIPTS[name].split(":")
  return getattr(importlib.import_module(module), func)


def _one_line_error(rc: int, err: str, *needles: str) -> None:
  lines = err.strip().splitlines()
  assert rc != 0 and len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
  for n in needles:
    assert n in lines[0], lines[0]


def test_every_job_has_a_console_script():
  assert {"streammos-train", "streammos-evaluate", "streammos-pipeline", "streammos-convert",
          "streammos-simulate", "streammos-real-table"} <= set(SCRIPTS)


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_help_fits_one_screen(name, monkeypatch, capsys):
  monkeypatch.setenv("COLUMNS", "100")
  monkeypatch.setattr(sys, "argv", [name])
  with pytest.raises(SystemExit) as e:
    _entry(name)(["--help"])
  assert e.value.code == 0
  lines = capsys.readouterr().out.splitlines()
  assert lines[0].startswith(f"usage: {name} ") and len(lines) <= 40, "\n".join(lines)
  assert max(map(len, lines)) <= 100, max(lines, key=len)


def test_train_old_and_new_override_spellings_give_the_same_config():
  from streammos_jax.cli.train import build_config, parse_args
  old = parse_args(["--config", "tiny", "--config.train.epochs=4", "--config.data.root=/data/kitti"])
  new = parse_args(["--config", "tiny", "--set", "train.epochs=4", "--set", "data.root=/data/kitti"])
  assert old == new and new.set == ["train.epochs=4", "data.root=/data/kitti"]
  config = build_config(new)
  assert config.to_dict() == build_config(old).to_dict()
  assert config.train.epochs == 4 and config.data.root == "/data/kitti"


def test_train_flags():
  from streammos_jax.cli.train import parse_args
  args = parse_args([])
  assert (args.config, args.stage, args.workdir, args.progress, args.set) == ("small", 1, "ckpt", True, [])
  assert not parse_args(["--noprogress"]).progress and not parse_args(["--no-progress"]).progress
  args = parse_args(["--stage", "2", "--config", "configs/kitti_real.py", "--workdir", "w"])
  assert (args.stage, args.config, args.workdir) == (2, "configs/kitti_real.py", "w")


def test_every_override_taking_command_reads_the_old_spelling():
  from streammos_jax.cli.evaluate import parse_args as evaluate_args
  from streammos_jax.evaluation.real_table import _parse_args as real_table_args
  from streammos_jax.experiments.__main__ import parse_args as experiments_args
  from streammos_jax.pipeline.__main__ import parse_args as pipeline_args
  pair = "eval.vote_frames=4"
  assert evaluate_args([f"--config.{pair}"]).set == [pair]
  assert pipeline_args(["scans", "--out", "o", f"--config.{pair}"]).set == [pair]
  assert real_table_args(["--baseline", f"--config.{pair}", "--set", "eval.tta=False"]).set == [
      pair, "eval.tta=False"]
  assert experiments_args(["--table", "all", f"--config.{pair}"]).set == [[pair]]


@pytest.mark.parametrize("argv, needle", [
    (["--config", "tiny", "--set", "train.nope=1"], "train.nope"),
    (["--config", "tiny", "--config.train.nope=1"], "train.nope"),
    (["--config", "tiny", "--set", "train.epochs"], "KEY=VALUE"),
    (["--config", "no_such_config"], "no_such_config"),
])
def test_train_bad_config_is_one_line_error(argv, needle, capsys):
  from streammos_jax.cli.train import main
  rc = main(argv)
  _one_line_error(rc, capsys.readouterr().err, needle)


def test_real_table_bad_config_and_missing_shared_folder_are_one_line_errors(tmp_path, monkeypatch, capsys):
  from streammos_jax.evaluation.real_table import main
  folders = ["--sample-root", str(tmp_path), "--mini-root", str(tmp_path)]
  _one_line_error(main(["--baseline", "--config", "no_such_config", *folders]), capsys.readouterr().err,
                  "no_such_config")
  monkeypatch.delenv("STREAMMOS_SHARED", raising=False)
  _one_line_error(main(["--baseline", "--config", "tiny", "--sample-root", str(tmp_path)]),
                  capsys.readouterr().err, "--mini-root", "STREAMMOS_SHARED")


def test_bad_flag_is_an_argparse_error(capsys):
  from streammos_jax.cli.train import main
  with pytest.raises(SystemExit) as e:
    main(["--stage", "3"])
  err = capsys.readouterr().err
  assert e.value.code == 2 and "--stage" in err and "Traceback" not in err
