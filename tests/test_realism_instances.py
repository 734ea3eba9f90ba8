"""Persons and cyclists, simulated vs real (`realism.instances`): known answers on hand-made
instances, the CLI on a hand-made scan and bank, and the real KITTI instance bank when
$STREAMMOS_SHARED holds it."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from streammos_jax.data import kitti_io
from streammos_jax.synthetic.realism import instances as I

GROUND_Z = -1.73


def _person(x: float = 10.0, y: float = 0.0, rows=(0.3, 0.6, 0.9, 1.2, 1.5), cols: int = 6,
            width: float = 0.5, rem: float = 0.4) -> np.ndarray:
  """A flat 'person': `rows` heights above the ground, `cols` points across the line of sight."""
  ux, uy = -y / np.hypot(x, y), x / np.hypot(x, y)        # across the line of sight
  pts = [(x + t * ux, y + t * uy, GROUND_Z + h, rem)
         for h in rows for t in np.linspace(-width / 2, width / 2, cols)]
  return np.array(pts, np.float32)


def _ground(x: float, y: float, n: int = 40, seed: int = 0) -> np.ndarray:
  rng = np.random.default_rng(seed)
  xy = np.array([x, y]) + rng.uniform(-1.0, 1.0, (n, 2))
  return np.c_[xy, np.full(n, GROUND_Z), np.full(n, 0.3)].astype(np.float32)


def test_instance_stats_known_answer():
  p = _person(rem=0.4)
  p[:6, 3] = 0.0                                   # one row reads 0
  s = I.instance_stats(p, GROUND_Z)
  assert s["points"] == 30 and abs(s["range"] - 10.0) < 1e-6 and abs(s["azimuth"]) < 1e-6
  assert abs(s["height"] - 1.2) < 1e-5 and abs(s["width"] - 0.5) < 1e-5
  assert abs(s["remission"] - 0.32) < 1e-6 and abs(s["zero_rem"] - 0.2) < 1e-9
  assert s["rings"] == 5 and abs(s["ring_dz"] - 0.3) < 1e-5
  # The ground cut: points within 0.1 m of the ground go; under 10 points left: None.
  low = np.r_[p, _person(rows=(0.05,), rem=0.9)]
  assert I.instance_stats(low, GROUND_Z)["points"] == 30
  assert I.instance_stats(p[:9], GROUND_Z) is None
  # Seen at an angle the width is still the extent across the line of sight.
  s2 = I.instance_stats(_person(x=14.0, y=14.0), GROUND_Z)
  assert abs(s2["width"] - 0.5) < 1e-5 and abs(s2["azimuth"] - 45.0) < 1e-6
  assert not I.in_fov(s2) and I.in_fov(s2, 50.0) and I.in_fov(s2, 0.0) and not I.in_fov(None)


def test_ring_rows_follow_the_hdl64e_blocks():
  """Two points of one laser at different ranges are one row once the laser's height above the
  origin is taken out; rows of real rings are told apart in both blocks."""
  from streammos_jax.synthetic import hdl64e
  for per_laser in (True, False):                  # the real sensor; the simulator's block means
    rows = []
    for k in (0, 10, 31, 32, 40, 63):
      block = hdl64e.BLOCKS[0] if k < 32 else hdl64e.BLOCKS[1]
      c = hdl64e.VERT_OFFSET_M[k] if per_laser else hdl64e.VERT_OFFSET_M[block].mean()
      e0 = np.deg2rad(hdl64e.ELEVATION_DEG[k])
      for r in (4.0, 5.5):                         # a near object 1.5 m deep
        rows.append((r, 0.0, c + r * np.tan(e0)))
    n, dz = I.ring_rows(np.array(rows))
    assert n == 6 and np.isfinite(dz), per_laser
  assert I.ring_rows(np.array([[10.0, 0.0, -1.0]]))[0] == 1


def test_fit_and_bins_known_answer():
  r = np.array([8.0, 12.0, 20.0, 30.0, 40.0])
  rows = [{"cls": "person", "range": x, "points": 200.0 * (x / 10.0) ** -2,
           **{k: 1.0 for k in I.STATS if k != "points"}} for x in r]
  f = I.fit_range(rows)
  assert abs(f["slope"] + 2.0) < 1e-9 and abs(f["n10"] - 200.0) < 1e-6 and f["n"] == 5
  assert np.isnan(I.fit_range(rows[:2])["slope"])
  b = I.bin_medians(rows)
  assert [x["n"] for x in b] == [1, 1, 1, 2, 0]
  assert b[3]["points"] == np.median([200 / 9, 200 / 16]) and np.isnan(b[4]["points"])
  md = I.markdown(I.compare(rows, rows))
  assert "**person**" in md and "| 30-45 | 2 / 2 |" in md and "slope -2.00" in md


def test_scan_instances_and_cli(tmp_path, capsys):
  """A labelled scan with a moving person, a static cyclist, a person behind the sensor and
  ground: classes, the ground found from the ground points, the front field of view; and the
  CLI on it with a hand-made bank (table, figure, json)."""
  person = _person(x=10.0, y=1.0)
  cyclist = _person(x=20.0, y=-3.0, rows=(0.4, 0.8, 1.2, 1.6), cols=8, width=1.6, rem=0.3)
  behind = _person(x=-10.0, y=0.0)
  ground = np.r_[_ground(10.0, 1.0), _ground(20.0, -3.0, seed=1), _ground(-10.0, 0.0, seed=2)]
  pts = np.r_[person, cyclist, behind, ground]
  lab = np.r_[np.full(len(person), 254 | (7 << 16)), np.full(len(cyclist), 31 | (8 << 16)),
              np.full(len(behind), 30 | (9 << 16)), np.full(len(ground), 40)].astype(np.uint32)
  got = {x["cls"]: x for x in I.scan_instances(pts, lab, "00/000000")}
  assert set(got) == {"person", "cyclist"} and got["person"]["source"] == "00/000000#7"
  assert got["person"]["points"] == 30 and abs(got["person"]["height"] - 1.2) < 1e-5
  assert got["cyclist"]["rings"] == 4 and abs(got["cyclist"]["width"] - 1.6) < 1e-5
  assert len(I.scan_instances(pts, lab, fov_deg=0.0)) == 3

  sd = str(tmp_path / "sim" / "sequences" / "00")
  for t in range(2):
    os.makedirs(os.path.join(sd, "velodyne"), exist_ok=True)
    os.makedirs(os.path.join(sd, "labels"), exist_ok=True)
    kitti_io.write_scan(kitti_io.scan_path(sd, t), pts)
    kitti_io.write_labels(kitti_io.label_path(sd, t), lab)
  bank = tmp_path / "bank"
  os.makedirs(bank / "Pedestrian")
  real = _person(x=12.0, rows=(0.2, 0.5, 0.8, 1.1, 1.4, 1.7))
  real.tofile(bank / "Pedestrian" / "a.bin")
  with open(bank / "index.csv", "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["class", "file", "n_points", "range_m", "box_h", "box_z", "scan_type"])
    w.writerow(["Pedestrian", "Pedestrian/a.bin", len(real), 12.0, 1.8, GROUND_Z + 0.9, "full"])
    w.writerow(["Car", "Car/none.bin", 10, 5.0, 1.5, -1.0, "full"])
  fig, js = str(tmp_path / "fig.png"), str(tmp_path / "out.json")
  assert I.main(["--sim", str(tmp_path / "sim"), "--real", str(bank), "--every", "1",
                 "--plot", fig, "--json", js]) == 0
  out = capsys.readouterr().out
  assert "| 12-20 | 1 / 0 |" in out and "| 0-12 | 0 / 2 |" in out
  assert os.path.getsize(fig) > 10_000
  doc = json.load(open(js))
  assert len(doc["real"]) == 1 and doc["real"][0]["points"] == 36 and len(doc["sim"]) == 4
  assert I.main(["--sim", str(tmp_path / "missing"), "--real", str(bank)]) == 2
  assert "no 'sequences' folder" in capsys.readouterr().err


BANK = os.path.join(os.environ.get("STREAMMOS_SHARED", "/nonexistent"), "data", "kitti-instances")


@pytest.mark.skipif(not os.path.exists(os.path.join(BANK, "index.csv")),
                    reason=f"the real KITTI instance bank is not at {BANK} (set STREAMMOS_SHARED)")
def test_the_real_bank():
  """The bank's 21 pedestrians and 12 cyclists all pass the selection with all their points
  (its crops start 0.1 m above the box bottom already); points fall with range about as the
  bank's README says (slopes -1.7 and -1.8), and persons stand 1.3-1.75 m tall at most."""
  real = I.real_instances(BANK)
  index = {r["file"]: r for r in csv.DictReader(open(os.path.join(BANK, "index.csv")))}
  assert sum(x["cls"] == "person" for x in real) == 21
  assert sum(x["cls"] == "cyclist" for x in real) == 12
  for x in real:
    row = index[x["source"]]
    assert x["points"] == int(row["n_points"]) and abs(x["range"] - float(row["range_m"])) < 1.0
    assert x["height"] <= float(row["box_h"]) and 1 <= x["rings"] <= 64
  cmp = I.compare(real, real)
  assert -2.0 < cmp["person"]["fit"]["real"]["slope"] < -1.4
  assert -2.1 < cmp["cyclist"]["fit"]["real"]["slope"] < -1.5
  tall = [x["height"] for x in real if x["cls"] == "person" and x["points"] >= 30]
  assert 1.3 < np.median(tall) < 1.75
