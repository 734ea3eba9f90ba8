"""The real-data table tool: numbers on simulated sequences, the CLI on the real folders."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from conftest import SHARED, sample_root
from helpers import run_cli
from streammos_jax.checkpoint.loading import load_model
from streammos_jax.evaluation.real_table import format_markdown, real_table

MINI = os.path.join(SHARED, "data", "semantickitti-mini")


@pytest.fixture(scope="module")
def table(two_stage_workdir, tiny_root, tmp_path_factory):
  """real_table over two folders: tiny 00 (6 labelled) and tiny 02 as '05' (2 of 4 labelled)."""
  other = str(tmp_path_factory.mktemp("other"))
  shutil.copytree(os.path.join(tiny_root, "sequences", "02"), os.path.join(other, "sequences", "05"))
  config, variables, _, _ = load_model(two_stage_workdir)
  return real_table(config, variables, [(tiny_root, ["00"]), (other, ["05"])], progress=False)


@pytest.mark.slow
def test_table_numbers_are_one_confusion(table):
  assert table["frames"] == 10 and table["labelled_frames"] == 8 and table["compilations"] == 1
  assert table["variants"] == ["raw", "V", "VI"] and table["sequences"] == ["00", "05"]
  for v in table["variants"]:
    conf = np.array(table["confusion"][v])
    tp = conf[2, 2]
    assert table["fp"][v] == conf[2].sum() - tp and table["fn"][v] == conf[:, 2].sum() - tp
    rows = table["errors_by_class"][v]
    assert sum(r["fp"] for r in rows) == table["fp"][v] and sum(r["fn"] for r in rows) == table["fn"][v]
    assert {r["id"] for r in rows if r["fn"]} <= {252}   # only the moving car can be missed
    assert {r["name"] for r in rows} <= {"road", "building", "car", "moving-car"}
    moving = conf[:, 2].sum()
    assert moving == 40 * 8   # the moving car: 40 points in each labelled frame
    assert table["recall"][v] == pytest.approx(tp / moving)
    assert set(table["moving_iou"][v]) == {"00", "05", "overall"}


def test_markdown_rows(table):
  md = format_markdown(table, "heading")
  lines = md.splitlines()
  assert lines[0] == "heading" and "10 frames streamed, 8 labelled" in md
  head = next(line for line in lines if line.startswith("| moving IoU"))
  assert head.split("|")[2:5] == [" 00 ", " 05 ", " overall "]
  for name in ("| raw |", "| V (VBV) |", "| VI (VBV+IBV) |", "| moving-car (252) |", "| **total** |"):
    assert any(line.startswith(name) for line in lines), name
  stage1 = dict(table, variants=["raw", "V"])
  assert "| VI (VBV+IBV) | — |" in format_markdown(stage1)


@pytest.mark.slow
@pytest.mark.skipif(sample_root() is None or not os.path.isdir(os.path.join(MINI, "sequences", "04")),
                    reason="real SemanticKITTI folders not found under ../shared/data")
def test_cli_on_real_folders(two_stage_workdir, tmp_path):
  """The baseline (no compilation) through the CLI's default real folders, two frames each."""
  out = str(tmp_path / "real.json")
  r = run_cli(["-m", "streammos_jax.evaluation.real_table", "--baseline", "--checkpoint", two_stage_workdir,
               "--max-frames", "2", "--json", out, "--no-progress"],
              env_extra={"STREAMMOS_SHARED": SHARED})
  assert r.returncode == 0, r.stderr
  result = json.load(open(out))
  assert result["method"] == "distance_baseline" and result["labelled_frames"] == 4
  assert result["sequences"] == ["00", "04", "05", "07"] and result["variants"] == ["raw", "V"]
  assert set(result["moving_iou"]["V"]) == {"00", "04", "overall"}   # --max-frames 2 per folder
  assert np.array(result["confusion"]["raw"])[:, 2].sum() == 88 + 73 + 868 + 959  # README facts
  assert "| road (40) |" in r.stdout and "| VI (VBV+IBV) | — |" in r.stdout


def test_cli_errors(two_stage_workdir, tmp_path):
  r = run_cli(["-m", "streammos_jax.evaluation.real_table", "--baseline", "--config", "configs/tiny.py",
               "--sample-root", str(tmp_path / "nope"), "--mini-root", str(tmp_path / "nope-mini")])
  err = r.stderr.strip().splitlines()
  assert r.returncode == 1 and len(err) == 1 and "nope" in err[0] and "Traceback" not in r.stderr
  r = run_cli(["-m", "streammos_jax.evaluation.real_table"])
  assert r.returncode == 2 and "--checkpoint" in r.stderr
