"""The Segmenter's contract: one scan per call, causal, its reset rules, its inputs checked."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from streammos_jax.data.frames import kitti_frames
from streammos_jax.errors import ConfigError
from streammos_jax.segment import Segmenter


@pytest.fixture(scope="module")
def seg_parts(two_stage_workdir):
  from streammos_jax.checkpoint.loading import load_model
  config, variables, stage, _ = load_model(two_stage_workdir)
  assert stage == 2
  return config, variables


def _frames(root, seqs):
  return list(kitti_frames(root, seqs))


def test_calls_one_by_one_equal_the_stream(seg_parts, tiny_root):
  """`seg(points, pose)` per scan with `reset()` at each sequence gives the labels of `stream()`."""
  config, variables = seg_parts
  frames = _frames(tiny_root, ["00", "01"])
  streamed = [labels for _, labels in Segmenter(config, variables).stream(frames)]
  seg = Segmenter(config, variables)
  prev = None
  for frame, want in zip(frames, streamed):
    if frame.seq != prev:
      seg.reset()
      prev = frame.seq
    got = seg(frame.points_Nx4, frame.pose_4x4)
    assert sorted(got) == ["V", "VI", "raw"]
    for v in got:
      assert got[v].dtype == np.uint8 and got[v].shape == (frame.points_Nx4.shape[0],)
      np.testing.assert_array_equal(got[v], want[v])
    t = seg.last.timings
    assert t["total_ms"] >= t["network_ms"] > 0 and t["voting_ms"] >= 0
  assert set(seg.timing_ms()) >= {"network_median", "voting_median", "total_median"}


def test_causal_a_later_scan_changes_no_earlier_label(seg_parts, tiny_root):
  config, variables = seg_parts
  frames = _frames(tiny_root, ["00"])
  seg = Segmenter(config, variables)
  first = [seg(f.points_Nx4, f.pose_4x4) for f in frames[:3]]
  seg2 = Segmenter(config, variables)
  for f, want in zip(frames, first + [None] * 3):
    got = seg2(f.points_Nx4, f.pose_4x4)
    if want is not None:
      for v in want:
        np.testing.assert_array_equal(got[v], want[v])


def test_reset_rules(seg_parts, tiny_root):
  """reset(): scan history and voting memory restart; the feature memory follows
  eval.feature_memory_reset ('never' [code] keeps it, 'sequence' restarts it)."""
  config, variables = seg_parts
  a, b = _frames(tiny_root, ["00"]), _frames(tiny_root, ["01"])
  fresh = Segmenter(config, variables)
  want_fresh = fresh(b[0].points_Nx4, b[0].pose_4x4)
  probs_fresh = fresh.last.prediction.probs_Nx3
  results = {}
  for mode in ("never", "sequence"):
    cfg = config.copy_and_resolve_references()
    cfg.eval.feature_memory_reset = mode
    seg = Segmenter(cfg, variables)
    for f in a:
      seg(f.points_Nx4, f.pose_4x4)
    seg.reset()
    results[mode] = (seg(b[0].points_Nx4, b[0].pose_4x4), seg.last.prediction.probs_Nx3)
  labels_seq, probs_seq = results["sequence"]
  np.testing.assert_array_equal(probs_seq, probs_fresh)        # as if the stream began here
  for v in want_fresh:
    np.testing.assert_array_equal(labels_seq[v], want_fresh[v])
  assert not np.array_equal(results["never"][1], probs_fresh)  # the memory ran on


@pytest.mark.slow
def test_variants_and_bad_input(seg_parts, stage1_workdir):
  config, variables = seg_parts
  seg = Segmenter(config, variables, variants=("raw", "V", "VI", "I"))
  out = seg(np.zeros((10, 4), np.float32) + [5.0, 0.0, 0.0, 0.1], np.eye(4))
  assert sorted(out) == ["I", "V", "VI", "raw"]
  with pytest.raises(ValueError, match=r"expected points \[N, 4\]"):
    seg(np.zeros((10, 3), np.float32), np.eye(4))
  stage1 = Segmenter.from_checkpoint(stage1_workdir)
  assert stage1.variants == ("raw", "V")
  with pytest.raises(ConfigError, match="stage-2"):
    Segmenter.from_checkpoint(stage1_workdir, variants=("VI",))
  with pytest.raises(ConfigError, match="eval.nope"):
    Segmenter.from_checkpoint(stage1_workdir, nope=3)
  assert Segmenter.from_checkpoint(stage1_workdir, vote_frames=3).config.eval.vote_frames == 3


def test_old_checkpoint_config_is_upgraded(stage1_workdir, tmp_path, capsys):
  """A config.json written before the rename (eval.memory_frames ...) loads with the new names."""
  import shutil
  old = str(tmp_path / "old")
  shutil.copytree(stage1_workdir, old)
  for path in (os.path.join(old, "config.json"), os.path.join(old, "stage1", "config.json")):
    with open(path) as f:
      c = json.load(f)
    c["eval"]["memory_frames"] = c["eval"].pop("vote_frames")
    c["eval"]["reset_memory"] = c["eval"].pop("feature_memory_reset")
    del c["eval"]["ibv_counts"]
    with open(path, "w") as f:
      json.dump(c, f)
  seg = Segmenter.from_checkpoint(old)
  err = capsys.readouterr().err
  assert "older config upgraded" in err and "eval.memory_frames -> eval.vote_frames" in err
  assert "eval.ibv_counts from configs/tiny.py" in err
  assert seg.config.eval.vote_frames == c["eval"]["memory_frames"] and seg.config.eval.ibv_counts == "raw"


def test_top_level_import():
  import streammos_jax
  assert streammos_jax.Segmenter is Segmenter


@pytest.mark.slow
def test_online_example_is_the_readme_script_and_runs(stage1_workdir, tiny_root):
  import subprocess
  import sys
  from conftest import REPO_ROOT
  script = open(os.path.join(REPO_ROOT, "examples", "online.py")).read()
  readme = open(os.path.join(REPO_ROOT, "README.md")).read()
  assert "```python\n" + script.rstrip("\n") + "\n```" in readme
  r = subprocess.run([sys.executable, os.path.join(REPO_ROOT, "examples", "online.py"), stage1_workdir,
                      os.path.join(tiny_root, "sequences", "01")], capture_output=True, text=True, cwd=REPO_ROOT,
                     timeout=600)
  assert r.returncode == 0, r.stderr
  lines = r.stdout.strip().splitlines()
  assert len(lines) == 5 and all("network" in x and "total" in x for x in lines)


@pytest.mark.slow
def test_empty_nan_and_huge_scans_get_one_label_per_point_without_recompiling(seg_parts):
  """A driver's empty scan, a scan of no returns (NaN) and a scan far past every bucket (1M points)
  each get one label per input point; the step compiles once per bucket, not once per scan."""
  from streammos_jax.segment.network import num_compilations
  config, variables = seg_parts
  seg = Segmenter(config, variables)
  rng = np.random.default_rng(0)

  def scan(n):
    pts = np.zeros((n, 4), np.float32)
    pts[:, :2], pts[:, 2], pts[:, 3] = rng.uniform(-20, 20, (n, 2)), rng.uniform(-2, 1, n), 0.5
    return pts

  big = 1_000_000
  stream = [scan(3000), scan(0), np.full((500, 4), np.nan, np.float32), scan(big), scan(big), scan(0),
            scan(3000)]
  compiles, outs = [], []
  for k, pts in enumerate(stream):
    pose = np.eye(4)
    pose[0, 3] = 0.1 * k
    out = seg(pts, pose)
    assert {v: o.shape for v, o in out.items()} == {v: (len(pts),) for v in ("raw", "V", "VI")}
    assert all(o.dtype == np.uint8 for o in out.values())
    compiles.append(num_compilations(seg.predictor.step_fn))
    outs.append(out)
  assert all((o == 0).all() for o in outs[2].values())   # no return: unknown
  assert (outs[3]["raw"] > 0).mean() > 0.5                 # the huge scan is labelled, not dropped
  assert compiles == [1, 1, 1, 2, 2, 2, 2], compiles       # one more bucket, once


def test_input_voxel_gives_every_point_its_voxels_network_labels(seg_parts, two_stage_workdir, tiny_root):
  """eval.input_voxel (the sensor-rate approximation): the network sees one point per voxel, each
  point gets the network labels of its voxel's kept point, and voting runs on every point."""
  from streammos_jax.segment.network import voxel_thin
  from streammos_jax.segment.segmenter import REALTIME
  config, variables = seg_parts
  frames = _frames(tiny_root, ["00"])[:3]
  thin = config.copy_and_resolve_references()
  thin.eval.input_voxel = 2.0
  seg = Segmenter(thin, variables)
  for f in frames:
    pts = f.points_Nx4.copy()
    pts[:3] = np.nan
    out = seg(pts, f.pose_4x4)
    keep, inverse = voxel_thin(pts, 2.0)
    assert keep.size < 0.9 * (len(pts) - 3)           # the voxels do thin this scan
    pred = seg.last.prediction
    for x in (out["raw"], pred.raw_N, pred.movable_N):
      assert x.shape == (len(pts),)
      np.testing.assert_array_equal(x[3:], x[keep][inverse[3:]])
    assert (out["raw"][:3] == 0).all() and (pred.probs_Nx3[:3] == 0).all()
    assert sorted(out) == ["V", "VI", "raw"] and all(v.shape == (len(pts),) for v in out.values())
  assert pred.pad_points == config.data.eval_points
  off = config.copy_and_resolve_references()
  off.eval.input_voxel = 0.0   # 0: the exact path
  seg_off = Segmenter(off, variables)
  exact = Segmenter(config, variables)
  for f in frames:
    want, got = exact(f.points_Nx4, f.pose_4x4), seg_off(f.points_Nx4, f.pose_4x4)
    for v in want:
      np.testing.assert_array_equal(got[v], want[v])
  rt = Segmenter.from_checkpoint(two_stage_workdir, realtime=True)
  assert rt.config.eval.input_voxel == REALTIME["input_voxel"] > 0 and rt.config.eval.input_stride == 1
  assert Segmenter.from_checkpoint(two_stage_workdir, realtime=True, input_voxel=0.3).config.eval.input_voxel == 0.3
  bad = config.copy_and_resolve_references()
  bad.eval.input_voxel = -0.1
  with pytest.raises(ConfigError, match=r"eval.input_voxel=-0.1: expected a voxel edge >= 0"):
    Segmenter(bad, variables)


def test_input_stride_gives_every_point_the_labels_of_the_kept_point_before_it(seg_parts, tiny_root):
  from streammos_jax.segment.network import stride_thin
  config, variables = seg_parts
  cfg = config.copy_and_resolve_references()
  cfg.eval.input_stride = 3
  seg = Segmenter(cfg, variables)
  for f in _frames(tiny_root, ["00"])[:3]:
    pts = f.points_Nx4.copy()
    pts[4] = np.nan
    out = seg(pts, f.pose_4x4)
    keep, inverse = stride_thin(pts, 3)
    finite = np.delete(np.arange(len(pts)), 4)
    np.testing.assert_array_equal(keep, finite[::3])
    assert inverse[4] == -1 and out["raw"][4] == 0
    raw = seg.last.prediction.raw_N
    np.testing.assert_array_equal(raw[finite], raw[keep][np.arange(finite.size) // 3])
    assert all(v.shape == (len(pts),) for v in out.values())
  both = config.copy_and_resolve_references()
  both.eval.input_stride, both.eval.input_voxel = 2, 0.2
  with pytest.raises(ConfigError, match="not both"):
    Segmenter(both, variables)


def test_moving_threshold_known_answer():
  """eval.moving_threshold relabels by p(moving) / (p(static) + p(moving)); unseen rows keep theirs."""
  from streammos_jax.segment.network import threshold_moving
  probs = np.array([[0.1, 0.2, 0.7],     # share 0.78: moving at 0.7, static at 0.8
                    [0.0, 0.4, 0.6],     # share 0.6: static at 0.7 (was moving)
                    [0.6, 0.1, 0.3],     # unknown by the argmax; share 0.75 > 0.7: moving
                    [0.6, 0.3, 0.1],     # unknown, share 0.25: stays unknown
                    [0.0, 0.0, 0.0]],    # not seen by the network: keeps its label
                   np.float32)
  argmax = np.array([2, 2, 0, 0, 0], np.int32)
  got = argmax.copy()
  threshold_moving(probs, got, 0.7)
  np.testing.assert_array_equal(got, [2, 1, 2, 0, 0])
  got = argmax.copy()
  threshold_moving(probs, got, 0.8)
  np.testing.assert_array_equal(got, [1, 1, 0, 0, 0])
  got = argmax.copy()
  threshold_moving(probs, got, 0.2)
  np.testing.assert_array_equal(got, [2, 2, 2, 2, 0])


def test_moving_threshold_in_the_segmenter_and_not_in_validation(seg_parts, tiny_root):
  """The Segmenter labels by the threshold (raw and what votes on it); the in-training validation
  keeps the argmax, so the checkpoint it chooses does not depend on the test-time setting."""
  from streammos_jax.segment.network import threshold_moving
  from streammos_jax.training.validation import stream_metrics
  config, variables = seg_parts
  frames = _frames(tiny_root, ["00"])
  plain = Segmenter(config, variables, variants=("raw", "V"))
  loose = config.copy_and_resolve_references()
  with loose.unlocked():
    loose.eval.moving_threshold = 0.1
  low = Segmenter(loose, variables, variants=("raw", "V"))
  changed = 0
  for f in frames:
    a = plain(f.points_Nx4, f.pose_4x4)
    want = plain.last.prediction.raw_N.copy()
    threshold_moving(plain.last.prediction.probs_Nx3, want, 0.1)
    b = low(f.points_Nx4, f.pose_4x4)
    np.testing.assert_array_equal(b["raw"], want)
    changed += int((a["raw"] != b["raw"]).sum())
    assert ((a["raw"] == 2) <= (b["raw"] == 2)).all()   # a lower bar: never fewer moving points
  assert changed > 0, "the tiny model gave no point a share of p(moving) between 0.1 and 0.5"
  assert stream_metrics(loose, variables, frames, "val") == stream_metrics(config, variables, frames, "val")
  bad = config.copy_and_resolve_references()
  with bad.unlocked():
    bad.eval.moving_threshold = 1.0
  with pytest.raises(ConfigError, match=r"eval.moving_threshold=1.0: expected a share .* strictly between 0 and 1"):
    Segmenter(bad, variables)
