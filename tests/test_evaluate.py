"""Streaming evaluation end to end: tables, predictions on disk, the real sample, clear errors."""
from __future__ import annotations

import json
import os
import shutil

import jax
import numpy as np
import pytest

from conftest import sample_root
from helpers import run_cli
from streammos_jax.data import kitti_io
from streammos_jax.data.dataset import SemanticKittiSequences
from streammos_jax.evaluation.checkpoint_loading import load_model
from streammos_jax.evaluation.run import evaluate
from streammos_jax.training.train_step import example_window


@pytest.fixture(scope="module")
def trained(two_stage_workdir):
  """A tiny two-stage run: 2 steps of stage 1, then 2 of stage 2 (conftest's session fixture)."""
  return two_stage_workdir


def test_evaluate_cli_writes_one_label_per_point(trained, tiny_root, tmp_path):
  out, render = str(tmp_path / "pred"), str(tmp_path / "render")
  r = run_cli(["evaluate.py", "--checkpoint", trained, "--sequences", "00,02", "--out", out,
               "--render", render, "--no-progress"])
  assert r.returncode == 0, r.stderr
  result = json.loads(r.stdout.strip().splitlines()[-1])
  assert set(result["moving_iou"]) == {"raw", "V", "VI"} and result["stage"] == 2
  assert "StreamMOS-VI" in r.stdout and result["frames"] == 10
  for seq, n in (("00", 6), ("02", 4)):
    for idx in range(n):
      scan = kitti_io.read_scan(kitti_io.scan_path(os.path.join(tiny_root, "sequences", seq), idx))
      pred = np.fromfile(os.path.join(out, "sequences", seq, "predictions", f"{idx:06d}.label"), np.uint32)
      assert pred.size == scan.shape[0]
      assert set(np.unique(pred)) <= {0, 9, 251}
      assert (pred[~np.isfinite(scan).all(1)] == 0).all()  # non-finite points: unknown
  assert os.path.isfile(os.path.join(render, "00", "000003.png"))
  assert os.path.isfile(os.path.join(render, "iou_over_time_00.png"))


def test_stage1_checkpoint_gives_raw_and_v(trained):
  config, variables, stage, _ = load_model(trained, stage=1)
  ds = SemanticKittiSequences(config.data.root, ["00"], config)
  result = evaluate(config, variables, ds, progress=False)
  assert stage == 1 and set(result["moving_iou"]) == {"raw", "V"}
  assert result["timing_ms"]["network_median"] > 0 and result["timing_ms"]["voting_median"] >= 0


def test_unlabelled_sequence_writes_predictions_only(trained, tiny_root, tmp_path):
  root = str(tmp_path / "nolabels")
  shutil.copytree(os.path.join(tiny_root, "sequences", "01"), os.path.join(root, "sequences", "07"))
  shutil.rmtree(os.path.join(root, "sequences", "07", "labels"))
  r = run_cli(["evaluate.py", "--checkpoint", trained, "--data-root", root, "--sequences", "07",
               "--out", str(tmp_path / "p"), "--no-progress"])
  assert r.returncode == 0, r.stderr
  result = json.loads(r.stdout.strip().splitlines()[-1])
  assert not result["labelled"] and "moving_iou" not in result and result["frames"] == 5
  assert len(os.listdir(tmp_path / "p" / "sequences" / "07" / "predictions")) == 5


def _one_line_error(r, *needles):
  assert r.returncode != 0
  err = r.stderr.strip().splitlines()
  assert len(err) == 1 and "Traceback" not in r.stderr, r.stderr
  for n in needles:
    assert n in err[0], err[0]


def test_bad_inputs_give_one_line_errors(trained, tiny_root, tmp_path):
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", str(tmp_path / "nope")]), "not found")
  # A checkpoint from another config.
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", trained, "--config", "configs/small.py"]),
                  "another config")
  # An unreadable checkpoint.
  broken = str(tmp_path / "broken")
  shutil.copytree(trained, broken)
  for d, _, files in os.walk(os.path.join(broken, "stage2")):
    for f in files:
      open(os.path.join(d, f), "wb").close()
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", broken]), "unreadable")
  # A sequence without poses.
  root = str(tmp_path / "noposes")
  shutil.copytree(os.path.join(tiny_root, "sequences", "01"), os.path.join(root, "sequences", "01"))
  os.remove(os.path.join(root, "sequences", "01", "poses.txt"))
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", trained, "--data-root", root, "--sequences", "01"]),
                  "poses.txt")
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", trained, "--set", "eval.nope=3"]), "eval.nope")


@pytest.mark.skipif(sample_root() is None, reason="../shared/data/semantickitti-sample not found")
def test_real_sample_one_label_per_input_point(tmp_path):
  """Every frame of the real sample (about 124k points, padded path) gets one label per point."""
  from configs import tiny
  from streammos_jax.model import streammos as model
  config = tiny.get_config()
  config.grid.crop_min, config.grid.crop_max = (-50.0, -50.0, -4.0), (50.0, 50.0, 2.0)
  config.data.eval_points = 160_000
  config.sensor.fov_up_deg, config.sensor.fov_down_deg = 3.0, -25.0
  variables = jax.jit(lambda r: model.init_variables(config, r, example_window(config)))(jax.random.PRNGKey(0))
  ds = SemanticKittiSequences(sample_root(), ["00"], config)
  out = str(tmp_path / "pred")
  result = evaluate(config, variables, ds, out_dir=out, progress=False)
  assert result["frames"] == 10 and result["labelled"]
  for idx in range(10):
    n = kitti_io.read_scan(kitti_io.scan_path(os.path.join(sample_root(), "sequences", "00"), idx)).shape[0]
    pred = np.fromfile(os.path.join(out, "sequences", "00", "predictions", f"{idx:06d}.label"), np.uint32)
    assert pred.size == n
