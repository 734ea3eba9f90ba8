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
from streammos_jax.checkpoint.loading import load_model
from streammos_jax.data.frames import kitti_frames
from streammos_jax.evaluation.run import evaluate
from streammos_jax.model.streammos import example_window
from streammos_jax.segment import Segmenter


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
  result = evaluate(Segmenter(config, variables), kitti_frames(config.data.root, ["00"]), progress=False)
  assert stage == 1 and set(result["moving_iou"]) == {"raw", "V"}
  assert result["timing_ms"]["network_median"] > 0 and result["timing_ms"]["voting_median"] >= 0


@pytest.mark.slow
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


@pytest.mark.slow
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
  # A --set that changes the network's shapes (the grid sizes the memory embedding).
  _one_line_error(run_cli(["evaluate.py", "--checkpoint", trained, "--set", "grid.bev_size=128"]),
                  "with --set grid.bev_size=128 at ['params']['memory_embedding']")


@pytest.mark.slow
@pytest.mark.skipif(sample_root() is None, reason="../shared/data/semantickitti-sample not found")
def test_real_sample_one_label_per_input_point(tmp_path):
  """Every frame of the real sample (about 124k points, more than data.eval_points = 4096: the
  bucketed padding, no extra setting) gets one label per point; unlabelled frames are not scored."""
  from configs import tiny
  from streammos_jax.model import streammos as model
  config = tiny.get_config()
  config.grid.crop_min, config.grid.crop_max = (-50.0, -50.0, -4.0), (50.0, 50.0, 2.0)
  config.sensor.fov_up_deg, config.sensor.fov_down_deg = 3.0, -25.0
  variables = jax.jit(lambda r: model.init_variables(config, r, example_window(config)))(jax.random.PRNGKey(0))
  out = str(tmp_path / "pred")
  result = evaluate(Segmenter(config, variables), kitti_frames(sample_root(), ["00"]), out_dir=out,
                    progress=False)
  assert result["frames"] == 10 and result["labelled"] and result["pad_sizes"] == [131_072]
  for idx in range(10):
    n = kitti_io.read_scan(kitti_io.scan_path(os.path.join(sample_root(), "sequences", "00"), idx)).shape[0]
    pred = np.fromfile(os.path.join(out, "sequences", "00", "predictions", f"{idx:06d}.label"), np.uint32)
    assert pred.size == n


def _shrunk_root(tiny_root: str, tmp_path) -> str:
  """Sequence 00 with scans 3-5 cut to 200 of their 380 points (static and car points kept)."""
  root = str(tmp_path / "shrunk")
  seq = os.path.join(root, "sequences", "00")
  shutil.copytree(os.path.join(tiny_root, "sequences", "00"), seq)
  keep = np.r_[0:120, 300:380]
  for idx in (3, 4, 5):
    scan = kitti_io.read_scan(kitti_io.scan_path(seq, idx))
    labels = kitti_io.read_labels(kitti_io.label_path(seq, idx), scan.shape[0])
    kitti_io.write_scan(kitti_io.scan_path(seq, idx), scan[keep])
    kitti_io.write_labels(kitti_io.label_path(seq, idx), labels[keep])
  return root


@pytest.mark.slow
def test_scans_larger_than_eval_points_use_buckets(trained, tiny_root, tmp_path):
  """Scans above data.eval_points are padded to buckets (here 384 and 256 for eval_points 100):
  no error, one compilation per bucket, and the same per-point labels as one large pad size."""
  from streammos_jax.segment.network import make_eval_step, num_compilations

  class Keep:   # a sink that keeps every frame's prediction and labels
    def __init__(self):
      self.frames = []

    def add(self, frame, labels, seg):
      self.frames.append((seg.last.prediction, labels, frame))

  root = _shrunk_root(tiny_root, tmp_path)
  config, variables, _, _ = load_model(trained)
  runs = {}
  for eval_points in (100, 1024):
    config.data.eval_points = eval_points
    step_fn, keep = make_eval_step(config), Keep()
    result = evaluate(Segmenter(config, variables, step_fn=step_fn), kitti_frames(root, ["00"]),
                      progress=False, sinks=[keep])
    runs[eval_points] = (result, keep.frames, num_compilations(step_fn))
  (res_b, frames_b, comp_b), (res_l, frames_l, comp_l) = runs[100], runs[1024]
  assert res_b["pad_sizes"] == [256, 384] and res_l["pad_sizes"] == [1024]
  assert [f.pad_points for f, _, _ in frames_b] == [384] * 5 + [256]   # frame 4 still holds scan 2
  assert comp_b == 2 and comp_l == 1
  for (fb, lb, frame), (fl, ll, _) in zip(frames_b, frames_l):
    np.testing.assert_allclose(fb.probs_Nx3, fl.probs_Nx3, atol=1e-5)
    np.testing.assert_array_equal(fb.movable_N, fl.movable_N)
    for v in ("raw", "V", "VI"):
      np.testing.assert_array_equal(lb[v], ll[v])
    assert frame.semantic_N is not None and frame.semantic_N.shape == frame.truth_N.shape
  assert res_b["moving_iou"] == res_l["moving_iou"]


def test_bev_legend_is_drawn_on_the_picture():
  from streammos_jax.evaluation.render import COLOURS, bev_image
  rng = np.random.default_rng(0)
  xyz = rng.uniform(-30, 30, (3000, 3))
  pred, truth = rng.integers(0, 3, 3000), rng.integers(0, 3, 3000)
  args = (xyz, pred, truth, (-32, -32, -4), (32, 32, 2))
  plain, keyed = bev_image(*args, legend=False), bev_image(*args, title="seq 00 scan 000001")
  assert keyed.shape == plain.shape == (512, 512, 3)
  differ = np.nonzero((plain != keyed).any(-1))
  assert differ[0].max() < 200 and differ[1].max() < 300   # the key box sits in the top-left corner
  box = keyed[:200, :300].reshape(-1, 3)
  for kind in ("tp", "fp", "fn", "static", "unknown"):   # a swatch of every colour, black text
    assert (box == COLOURS[kind]).all(-1).any(), kind
  assert (box == 0).all(-1).any()
  np.testing.assert_array_equal(keyed[300:], plain[300:])
