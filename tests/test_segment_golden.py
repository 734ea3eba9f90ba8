"""The Segmenter gives the recorded labels, up to float32 ties, on every machine.

tests/data/segment_golden.npz (tests/record_segment_golden.py documents how and what) holds four
streams of the small network with head 2 and seeded random variables: simulated sequences
04 -> 05 (feature memory carried across), 04 with 4-flip TTA, the real mini scans, and the
pipeline on the real sample. Machines compute the network's float32 softmax differently in the
last bits (XLA:CPU's vector width and fused multiply-adds, its exp / log / tanh approximations per
instruction set, the reduction order of the convolution library, NumPy's SIMD transcendental
functions on the host; tools/isa_caps.py emulates them on one CPU), so a point whose two best
classes are tied to within float32 may take either label. The golden keeps, per frame, the points
whose winning class leads by at most `MARGIN` (record_segment_golden.py: 40x the largest
difference measured between instruction sets) and their recorded labels. The test puts those
labels on those points and then asks for every raw / V / VI label (and every written `.label`)
bit for bit: a machine may break a tie, nothing else may move, and a code change that moves one
label outside the margin, or any voting result, fails. The tie points are counted and bounded
(`MAX_TIE_SHARE` of the points), and the number this machine broke is printed.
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


def _run(golden, model, case: str, sim_root=None, out_dir=None):
  """This machine's stream of `case` with the golden tie labels put on the tie points; prints
  how many ties it broke the other way and bounds the golden's share of tie points."""
  frames, ties_raw, ties_mov = rec.tie_summary(golden, case)
  labels, taps = rec.run_case(case, model, sim_root, rec.golden_ties(golden, case), out_dir)
  assert len(labels) == len(taps) == frames, (len(labels), frames)
  points = sum(t["raw"].size for t in taps)
  flips_raw = sum(t["flips_raw"] for t in taps)
  flips_mov = sum(t["flips_movable"] for t in taps)
  print(f"{case}: {frames} frames, {points} points; tie points (lead <= {rec.MARGIN}) raw {ties_raw}, "
        f"movable {ties_mov}; broken the other way here: raw {flips_raw}, movable {flips_mov}")
  assert ties_raw <= rec.MAX_TIE_SHARE * points and ties_mov <= rec.MAX_TIE_SHARE * points
  return labels


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c == "sim_tta" else c
                                  for c in rec.SIM_CASES])   # TTA: 4x the work, full suite only
def test_simulated_labels(golden, model, sim_root, case):
  got = _run(golden, model, case, sim_root)
  for k, labels in enumerate(got):
    assert sorted(labels) == ["V", "VI", "raw"]
    for v, x in labels.items():
      assert x.dtype == np.uint8
      np.testing.assert_array_equal(x, golden[f"{case}/{k}/{v}"], err_msg=f"{case} frame {k} {v}")


@pytest.mark.skipif(not os.path.isdir(rec.MINI[0]), reason="../shared real mini scans absent")
def test_real_mini_labels(golden, model):
  got = _run(golden, model, "mini")
  assert len(got) == 30
  for k, labels in enumerate(got):
    for v, x in labels.items():
      want = golden[f"mini/{k}/{v}"]
      counts = [str(int((x == c).sum())) for c in range(3)]
      assert rec.digest(x) == want[0], f"mini frame {k} {v}: class counts {counts}, recorded {list(want[1:])}"


@pytest.mark.skipif(not os.path.isdir(rec.SAMPLE), reason="../shared real sample absent")
def test_pipeline_on_the_sample(golden, model, tmp_path):
  got = _run(golden, model, "pipeline", out_dir=str(tmp_path))
  assert len(got) == 10
  for k, (name, lab) in enumerate(got):
    want = golden[f"pipeline/{k}"]
    assert (name, rec.digest(lab)) == (want[0], want[1]), name


def test_a_tie_is_what_the_margin_says():
  """`lead` on known softmax rows: the gap between the two best classes of the label's classes."""
  p = np.array([[0.2, 0.5, 0.3], [0.0, 0.0, 0.0], [0.6, 0.2, 0.2], [0.1, 0.45, 0.45]], np.float32)
  np.testing.assert_allclose(rec.lead(p, "argmax3"), [0.2, np.inf, 0.4, 0.0], atol=1e-7)
  np.testing.assert_allclose(rec.lead(p, "static_moving"), [0.2, np.inf, 0.0, 0.0], atol=1e-7)


def test_a_label_moved_outside_the_margin_is_caught(golden, model, sim_root, monkeypatch):
  """One point whose recorded label leads by far more than the margin, given another label by the
  network: the comparison fails (the forcing covers tie points only)."""
  from streammos_jax.segment import network
  seen = {"n": 0}
  collect = network.NetworkPredictor.collect

  def moved(self, handle):
    pred = collect(self, handle)
    if seen["n"] == 3:                    # frame 3 of sim 04: its most confident moving point
      i = int(np.argmax(np.where(pred.raw_N == 2, pred.probs_Nx3[:, 2], -1)))
      assert rec.lead(pred.probs_Nx3[i:i + 1], "argmax3")[0] > 100 * rec.MARGIN
      pred.raw_N[i] = 1
    seen["n"] += 1
    return pred

  monkeypatch.setattr(network.NetworkPredictor, "collect", moved)
  got = _run(golden, model, "sim_tta", sim_root)
  assert not np.array_equal(got[3]["raw"], golden["sim_tta/3/raw"])
