"""The realism report: ring derivation, distances, and the CLI on a tiny sim folder + real scans."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from streammos_jax.data import kitti_io
from streammos_jax.synthetic import simulate
from streammos_jax.synthetic.kitti import sim as kitti_sim
from streammos_jax.synthetic.realism import report as realism
from streammos_jax.synthetic.realism import stats as rs

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SAMPLE = os.path.join(os.environ["STREAMMOS_SHARED"], "data", "semantickitti-sample")   # conftest: ../shared if unset
needs_real = pytest.mark.skipif(not os.path.isdir(SAMPLE),
                                reason=f"real SemanticKITTI sample not found at {SAMPLE}")


@pytest.fixture(scope="module")
def tiny_sim(tmp_path_factory) -> str:
  root = str(tmp_path_factory.mktemp("kitti_tiny"))
  kitti_sim.write_sequence(root, "21", 2, seed=0, columns=543, drift=simulate._drift,
                           calib=simulate.kitti_calib)
  return root


def test_distances():
  bins = np.linspace(0.0, 10.0, 11)
  a = np.zeros(10)
  b = np.zeros(10)
  a[2], b[3] = 5, 7
  assert rs.wasserstein_hist(a, a, bins) == 0.0
  assert abs(rs.wasserstein_hist(a, b, bins) - 1.0) < 1e-9
  assert rs.total_variation(np.array([1.0, 0.0]), np.array([0.0, 3.0])) == 1.0
  assert abs(rs.wasserstein_samples(np.array([0.0, 1.0]), np.array([2.0, 3.0])) - 2.0) < 1e-9


def test_rings_from_order_on_sim(tiny_sim):
  d = os.path.join(tiny_sim, "sequences", "21")
  pts = kitti_io.read_scan(kitti_io.scan_path(d, 0))
  ring = rs.rings_from_order(pts[:, :3])
  assert ring.min() == 0 and ring.max() == 63 and (np.diff(ring) >= 0).all()


@needs_real
def test_rings_from_order_on_real_scan():
  """64 rings from the scan order, top first, each a full turn; elevation alone would not do:
  near points of a ring rise by the laser's offset / range."""
  d = os.path.join(SAMPLE, "sequences", "00")
  pts = kitti_io.read_scan(kitti_io.scan_path(d, 0)).astype(np.float64)
  ring = rs.rings_from_order(pts[:, :3])
  r = np.linalg.norm(pts[:, :3], axis=1)
  el = np.degrees(np.arcsin(pts[:, 2] / r))
  med = np.array([np.median(el[ring == k]) for k in range(64)])
  assert (np.diff(med) < 0).all() and med[0] > 2.0 and med[-1] < -23.0
  counts = np.bincount(ring, minlength=64)
  assert counts.min() > 1000 and counts.max() < 2300
  spread = np.array([np.ptp(el[ring == k]) for k in range(64)])
  assert np.median(spread) > 2 * 0.33           # within-ring elevation spread > ring spacing


@needs_real
def test_realism_report_writes_json_png(tiny_sim, tmp_path):
  out = str(tmp_path / "report")
  assert realism.main(["--real", SAMPLE, "--sim", tiny_sim, "--out", out,
                       "--max-scans", "2"]) == 0
  doc = json.load(open(os.path.join(out, "realism.json")))
  names = [r["statistic"].split(",")[0] for r in doc["rows"]]
  for want in ("points per scan", "points per ring", "range", "remission", "elevation",
               "class fractions (SemanticKITTI ids)", "moving points per scan",
               "range of moving points", "BEV occupancy %", "planarity of static points"):
    assert want in names, want
  for r in doc["rows"]:
    if r["statistic"].startswith("range of moving") and not doc["sim"].get("moving_range"):
      continue
    assert np.isfinite(r["distance"]) and r["distance"] >= 0, r
  assert doc["real"]["labelled_scans"] == 2 and doc["sim"]["scans"] == 2
  assert os.path.getsize(os.path.join(out, "realism.png")) > 10_000
  assert "| statistic |" in open(os.path.join(out, "realism.md")).read()


def test_realism_bad_folder(tmp_path, capsys):
  assert realism.main(["--real", str(tmp_path / "nope"), "--sim", str(tmp_path),
                       "--out", str(tmp_path / "o")]) == 2
  err = capsys.readouterr().err
  assert "error:" in err and "nope" in err and len(err.strip().splitlines()) == 1
