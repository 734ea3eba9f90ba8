"""The Segmenter gives, bit for bit, the labels the four frame loops gave before it existed.

tests/data/segment_golden.npz was recorded by tests/record_segment_golden.py at commit 8f65ef4
(the old `evaluation.run.evaluate` and `pipeline.runner.run_pipeline`), on the small network with
head 2 and seeded random variables: simulated sequences 04 -> 05 (feature memory carried across),
04 with 4-flip TTA, the real mini scans, and the pipeline on the real sample. Today's sources,
Segmenter and sinks must give the same raw / V / VI labels (real ones compared by SHA-256).
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from conftest import REPO_ROOT

sys.path.insert(0, os.path.join(REPO_ROOT, "tests"))
import record_segment_golden as rec  # noqa: E402

GOLDEN = os.path.join(REPO_ROOT, "tests", "data", "segment_golden.npz")


@pytest.fixture(scope="module")
def golden():
  return np.load(GOLDEN)


@pytest.fixture(scope="module")
def model():
  return rec.small_model()


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory, golden):
  root = str(tmp_path_factory.mktemp("sim"))
  rec.write_sim(root)
  if list(golden["sim/scan_sha"]) != rec.scan_digests(root, ("04", "05"), 10):
    pytest.skip("the simulator's scans differ in the last bit on this machine, so the labels cannot "
                "be compared bit for bit")
  return root


def _stream(model, root, seqs, max_frames=-1, tta=None, per_seq=None):
  from streammos_jax.data.frames import kitti_frames
  from streammos_jax.segment import Segmenter
  cfg, variables = model
  seg = Segmenter(cfg, variables, tta=tta)
  frames = (f for s in seqs for f in kitti_frames(root, [s], per_seq or -1)) if per_seq else kitti_frames(root, seqs, max_frames)
  return [labels for _, labels in seg.stream(frames)]


@pytest.mark.parametrize("case", list(rec.SIM_CASES))
def test_simulated_labels_bit_identical(golden, model, sim_root, case):
  seqs, n, tta = rec.SIM_CASES[case]
  got = _stream(model, sim_root, seqs, tta=tta, per_seq=n)
  assert len(got) == len(seqs) * n
  for k, labels in enumerate(got):
    assert sorted(labels) == ["V", "VI", "raw"]
    for v, x in labels.items():
      assert x.dtype == np.uint8
      np.testing.assert_array_equal(x, golden[f"{case}/{k}/{v}"], err_msg=f"{case} frame {k} {v}")


@pytest.mark.skipif(not os.path.isdir(rec.MINI[0]), reason="../shared real mini scans absent")
def test_real_mini_labels_bit_identical(golden, model):
  got = _stream(model, *rec.MINI)
  assert len(got) == 30
  for k, labels in enumerate(got):
    for v, x in labels.items():
      assert rec.digest(x) == golden[f"mini/{k}/{v}"][0], f"mini frame {k} {v}"


@pytest.mark.skipif(not os.path.isdir(rec.SAMPLE), reason="../shared real sample absent")
def test_pipeline_on_the_sample_bit_identical(golden, model, tmp_path):
  from streammos_jax.pipeline.runner import run_pipeline
  cfg, variables = model
  run_pipeline(rec.SAMPLE, cfg.copy_and_resolve_references(), variables, str(tmp_path), progress=False,
               warn=lambda msg: None)
  names = sorted(os.listdir(tmp_path / "predictions"))
  assert len(names) == 10
  for k, name in enumerate(names):
    want = golden[f"pipeline/{k}"]
    lab = np.fromfile(tmp_path / "predictions" / name, np.uint32)
    assert (name, rec.digest(lab)) == (want[0], want[1]), name
