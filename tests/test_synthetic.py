"""The LiDAR simulator: SemanticKITTI layout, pose consistency, labels, splits, determinism."""
from __future__ import annotations

import filecmp
import json
import os
import warnings

import numpy as np
import pytest
from scipy.spatial import cKDTree

from streammos_jax.data import kitti_io
from streammos_jax.synthetic import __main__ as cli
from streammos_jax.synthetic import classes, simulate, source, world

FRAMES = 12
SPLITS = {"train": ["00", "01", "02", "03"], "val": ["04"], "test": ["05"]}
VERTICAL_STATIC = [10, 18, 50, 51, 71, 80, 81]      # surfaces sampled densely by scan lines
GROUND = [40, 44, 48, 72]
ALLOWED = {10, 18, 30, 31, 40, 44, 48, 50, 51, 70, 71, 72, 80, 81, 252, 253, 254, 258}
THINGS = {10: 10, 18: 18, 30: 30, 31: 31, 252: 10, 258: 18, 254: 30, 253: 31}


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> str:
  root = str(tmp_path_factory.mktemp("synthetic"))
  simulate.generate(root, "small", seed=0, frames=FRAMES, workers=2)
  return root


def _frame(root, seq, t):
  d = os.path.join(root, "sequences", seq)
  pts = kitti_io.read_scan(kitti_io.scan_path(d, t))
  lab = kitti_io.read_labels(kitti_io.label_path(d, t), n_points=pts.shape[0])
  return pts, lab & 0xFFFF, lab >> 16


def test_layout_is_readable_by_kitti_io(small_root):
  seqs = sorted(os.listdir(os.path.join(small_root, "sequences")))
  assert seqs == ["00", "01", "02", "03", "04", "05"]
  for seq in seqs:
    d = os.path.join(small_root, "sequences", seq)
    assert kitti_io.list_scans(d) == list(range(FRAMES))
    for t in range(FRAMES):
      pts, sem, _ = _frame(small_root, seq, t)
      assert pts.dtype == np.float32 and 20_000 < pts.shape[0] <= 32 * 1024
      assert np.isfinite(pts).all() and (pts[:, 3] >= 0).all() and (pts[:, 3] <= 1).all()
      assert set(np.unique(sem).tolist()) <= ALLOWED
    poses = kitti_io.read_poses(d)
    assert poses.shape == (FRAMES, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    np.testing.assert_allclose(kitti_io.read_times(os.path.join(d, "times.txt")),
                               np.arange(FRAMES) * 0.1, atol=1e-6)
    calib = kitti_io.read_calib(os.path.join(d, "calib.txt"))
    tr = calib["Tr"]
    assert not np.allclose(tr, np.eye(4), atol=0.1)
    np.testing.assert_allclose(tr[:3, :3] @ tr[:3, :3].T, np.eye(3), atol=1e-9)
    assert {"P0", "P1", "P2", "P3"} <= set(calib)
    # The camera-frame file differs from the LiDAR-frame poses (the Tr path is exercised).
    cam = kitti_io.read_camera_poses(os.path.join(d, "poses.txt"))
    assert np.abs(cam[-1] - poses[-1]).max() > 0.1 or np.abs(poses[-1][:3, 3]).max() < 0.1


def test_static_points_align_after_poses_moving_points_do_not(small_root):
  """Frame t vs t-5 moved into frame t, points within 20 m (x, y): static surfaces coincide
  (median nearest-neighbour distance below 3 noise sigmas plus half the 0.87 deg beam spacing
  at ~6 m, i.e. 0.15 m, and sensitive to a 2 deg / 0.3 m pose error; ground
  heights within a few cm) while moving objects lie away from every past point."""
  moved = 0
  for seq in ["00", "01", "02", "03", "04", "05"]:
    poses = kitti_io.read_poses(os.path.join(small_root, "sequences", seq))
    t, s = FRAMES - 1, FRAMES - 6
    a, sa, ia = _frame(small_root, seq, t)
    b, sb, _ = _frame(small_root, seq, s)
    rel = np.linalg.inv(poses[t]) @ poses[s]
    bb = b[:, :3] @ rel[:3, :3].T + rel[:3, 3]
    near = np.linalg.norm(a[:, :2], axis=1) < 20.0
    va, vb = near & np.isin(sa, VERTICAL_STATIC), np.isin(sb, VERTICAL_STATIC)
    d_aligned = np.median(cKDTree(bb[vb]).query(a[va, :3])[0])
    assert d_aligned < 0.15, (seq, d_aligned)
    ga, gb = near & np.isin(sa, GROUND), np.isin(sb, GROUND)
    _, j = cKDTree(bb[gb, :2]).query(a[ga, :2])
    assert np.median(np.abs(a[ga, 2] - bb[gb][j, 2])) < 0.03, seq
    moved += np.linalg.norm(rel[:3, 3]) > 1.0   # the ego drove, so the poses carry motion
    # The measure is sensitive: a 2 deg / 0.3 m pose error breaks the fit.
    c, sn = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    err = np.array([[c, -sn, 0, 0], [sn, c, 0, 0.3], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    wrong = err @ rel
    bw = b[:, :3] @ wrong[:3, :3].T + wrong[:3, 3]
    d_wrong = np.median(cKDTree(bw[vb]).query(a[va, :3])[0])
    assert d_wrong > 2 * d_aligned, (seq, d_wrong, d_aligned)
    # Moving objects, per object (a long truck moving along its length overlaps itself, so
    # weigh objects, not points): the median object lies away from every past point.
    dist = cKDTree(bb).query(a[:, :3])[0]
    sel = near & (sa >= 251)
    per_obj = [np.median(dist[sel & (ia == i)]) for i in np.unique(ia[sel])
               if (sel & (ia == i)).sum() >= 10]
    assert len(per_obj) >= 2, seq
    assert np.median(per_obj) > max(0.3, 3 * d_aligned), (seq, per_obj, d_aligned)
  assert moved >= 3


def test_every_split_has_moving_parked_and_background(small_root):
  for split, seqs in SPLITS.items():
    sem = np.concatenate([_frame(small_root, q, t)[1] for q in seqs for t in range(FRAMES)])
    assert (sem >= 251).sum() > 1000, split                         # moving
    assert np.isin(sem, (10, 18)).sum() > 1000, split               # parked / stopped vehicles
    assert np.isin(sem, (40, 48, 50, 72)).sum() > 10_000, split     # background
    assert (sem == 254).any() and (sem == 252).any(), split


def test_instances_unique_per_object(small_root):
  for seq in ["00", "05"]:
    owner = {}
    for t in range(FRAMES):
      _, sem, inst = _frame(small_root, seq, t)
      thing = np.isin(sem, list(THINGS))
      assert (inst[thing] > 0).all() and (inst[~thing] == 0).all()
      for i, s in set(zip(inst[thing].tolist(), sem[thing].tolist())):
        assert owner.setdefault(i, THINGS[s]) == THINGS[s], (seq, i)
    assert len(owner) > 10


def test_deterministic_and_prefix_stable(small_root, tmp_path):
  a, b, c = (str(tmp_path / n) for n in "abc")
  simulate.generate(a, "small", seed=0, frames=3, sequences=["04"], workers=1)
  simulate.generate(b, "small", seed=0, frames=3, sequences=["04"], workers=1)
  simulate.generate(c, "small", seed=1, frames=3, sequences=["04"], workers=1)
  for t in range(3):
    for sub, ext in (("velodyne", "bin"), ("labels", "label")):
      name = os.path.join("sequences", "04", sub, f"{t:06d}.{ext}")
      assert filecmp.cmp(os.path.join(a, name), os.path.join(b, name), shallow=False)
      # A 3-frame run is the prefix of the 12-frame one (generated with 2 workers).
      assert filecmp.cmp(os.path.join(a, name), os.path.join(small_root, name), shallow=False)
  name = os.path.join("sequences", "04", "velodyne", "000000.bin")
  assert not filecmp.cmp(os.path.join(a, name), os.path.join(c, name), shallow=False)


def _files(root: str) -> list[str]:
  """Every file under root/sequences, as paths relative to root."""
  return sorted(os.path.relpath(os.path.join(d, f), root)
                for d, _, fs in os.walk(os.path.join(root, "sequences")) for f in fs)


def test_parallel_generate_after_jax_matches_serial(tmp_path):
  """Workers start safely once JAX has run in this process (no fork of the multithreaded
  parent: JAX warns at every os.fork) and write the same bytes as a single process."""
  import jax.numpy as jnp
  assert float(jnp.arange(4.0).sum()) == 6.0               # JAX's runtime and threads are up
  assert simulate.START_METHOD != "fork"
  a, b = str(tmp_path / "a"), str(tmp_path / "b")
  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    simulate.generate(a, "small", seed=0, frames=3, sequences=["00", "01"], workers=2)
  assert not [w for w in caught if "fork" in str(w.message)], [str(w.message) for w in caught]
  simulate.generate(b, "small", seed=0, frames=3, sequences=["00", "01"], workers=1)
  names = _files(a)
  assert names == _files(b) and len(names) == 2 * (2 * 3 + 3)
  for name in names:
    assert filecmp.cmp(os.path.join(a, name), os.path.join(b, name), shallow=False), name
  ja, jb = (json.load(open(os.path.join(r, "synthetic.json"))) for r in (a, b))
  ja.pop("seconds"), jb.pop("seconds")
  assert ja == jb


def test_simulated_frames_match_generate(tmp_path):
  """The in-memory source yields exactly what generate writes: scans and labels byte for byte,
  LiDAR poses as read back from poses.txt + calib.txt (pose drift included)."""
  for seq, noise in (("04", 0.0), ("05", 0.05)):
    root = str(tmp_path / seq)
    simulate.generate(root, "small", seed=0, frames=3, sequences=[seq], pose_noise=noise,
                      workers=1)
    d = os.path.join(root, "sequences", seq)
    poses = kitti_io.read_poses(d)
    got = list(source.simulated_frames("small", [seq], seed=0, frames=3, pose_noise=noise))
    assert [(f.seq, f.idx, f.name) for f in got] == [(seq, t, f"{t:06d}") for t in range(3)]
    for f in got:
      assert f.points_Nx4.dtype == np.float32 and f.labels_N.dtype == np.uint32
      with open(kitti_io.scan_path(d, f.idx), "rb") as fh:
        assert f.points_Nx4.tobytes() == fh.read()
      with open(kitti_io.label_path(d, f.idx), "rb") as fh:
        assert f.labels_N.tobytes() == fh.read()
      assert f.pose_4x4.dtype == np.float64
      np.testing.assert_allclose(f.pose_4x4, poses[f.idx], atol=1e-6)
    if noise:                                              # the drift is in the poses
      exact = [f.pose_4x4 for f in source.simulated_frames("small", [seq], frames=3)]
      assert np.abs(got[2].pose_4x4[:3, 3] - exact[2][:3, 3]).max() > 1e-3
  with pytest.raises(ValueError, match="no sequences"):
    source.simulated_frames("small", ["99"])               # checked before the first frame


def test_cli_and_pose_noise(small_root, tmp_path):
  out = str(tmp_path / "noisy")
  assert cli.main(["--out", out, "--preset", "small", "--frames", "4", "--sequences", "05",
                   "--pose-noise", "0.05", "--workers", "1"]) == 0
  d, ref = os.path.join(out, "sequences", "05"), os.path.join(small_root, "sequences", "05")
  name = os.path.join("velodyne", "000003.bin")
  assert filecmp.cmp(os.path.join(d, name), os.path.join(ref, name), shallow=False)
  noisy, exact = kitti_io.read_poses(d), kitti_io.read_poses(ref)[:4]
  np.testing.assert_allclose(noisy[0], exact[0], atol=1e-9)
  assert np.abs(noisy[1:, :3, 3] - exact[1:, :3, 3]).max() > 1e-3
  assert cli.main(["--out", out, "--preset", "small", "--sequences", "99"]) == 2


def test_hdl64_and_livox_presets(tmp_path):
  for preset, seq in (("hdl64", "08"), ("livox", "05")):
    root = str(tmp_path / preset)
    summary = simulate.generate(root, preset, seed=0, frames=2, sequences=[seq], workers=1)
    assert summary["splits"]["val"] == [seq]
    a, _, _ = _frame(root, seq, 0)
    b, _, _ = _frame(root, seq, 1)
    r = np.linalg.norm(a[:, :3], axis=1)
    el = np.degrees(np.arcsin(a[:, 2] / r))
    az = np.degrees(np.arctan2(a[:, 1], a[:, 0]))
    if preset == "hdl64":
      assert 80_000 < a.shape[0] <= 64 * 2048
      assert el.min() > -25.5 and el.max() < 2.5 and np.ptp(az) > 350
    else:
      assert 10_000 < a.shape[0] <= 24_000
      assert np.abs(az).max() < 36.0 and el.min() > -24.5 and el.max() < 12.5
      # Non-repetitive: the next sweep samples other directions.
      assert np.abs(np.sort(az)[:1000] - np.sort(np.degrees(np.arctan2(b[:, 1], b[:, 0])))[:1000]).max() > 0
  assert set(simulate.DATASETS["hdl64"].sequences) == {f"{i:02d}" for i in range(22)}


def test_moving_rule_and_stop_and_go():
  w = world.build_world(np.random.default_rng(3), 100)
  ag = w.agents
  for t in (0, 50, 99):
    assert (ag.moving(t) == (ag.speed[t] >= world.MOVING_SPEED)).all()
    sem = w.dynamic_prims(t)["box"].sem
    assert set(np.unique(sem).tolist()) <= {10, 18, 31, 252, 253, 258}
  vehicles = np.isin(ag.sem, (classes.CAR, classes.TRUCK))
  stop_and_go = vehicles & (ag.speed.min(0) < 0.1) & (ag.speed.max(0) > 2.0)
  assert stop_and_go.sum() >= 3
  assert w.ego_speed.max() <= 15.5 and w.ego_speed.min() >= 0.0


# ----------------------------------------------------------------------------- kitti preset

KITTI_ALLOWED = {0, 10, 11, 13, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 70, 71, 72, 80,
                 81, 99, 252, 253, 254, 255, 257, 258, 259}
KITTI_COLUMNS = 543                  # a quarter of the HDL-64E's 2172 firings: fast tests


@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> str:
  from streammos_jax.synthetic.kitti import sim as kitti_sim
  root = str(tmp_path_factory.mktemp("kitti"))
  for seq in ("12", "13"):
    kitti_sim.write_sequence(root, seq, 3, seed=0, columns=KITTI_COLUMNS,
                             drift=simulate._drift, calib=simulate.kitti_calib)
  return root


def test_kitti_sensor_geometry():
  """64 lasers in two blocks (~1/3 and ~1/2 deg apart) over about +2 .. -24.5 deg, 2172 firings
  per turn in KITTI order (ring-major, azimuth from just left of ahead, counter-clockwise)."""
  from streammos_jax.synthetic import hdl64e
  el = hdl64e.ELEVATION_DEG
  assert el.shape == (64,) and (np.diff(el) < 0).all()
  assert 1.5 < el[0] < 2.5 and -25.0 < el[-1] < -24.0
  assert 0.3 < -np.diff(el[:32]).mean() < 0.37 and 0.45 < -np.diff(el[32:]).mean() < 0.55
  assert hdl64e.KittiSensor().columns == 2172
  e, az, blocked = hdl64e.ray_table(2172)
  assert az[0] > 0 and az[-1] < 0 and (np.diff(np.unwrap(az)) > 0).all()
  steps = np.degrees(np.diff(np.unwrap(az)))
  assert abs(np.median(steps) - 0.181) < 0.002 and abs(steps.min() - 0.0905) < 0.002
  assert not blocked[:48].any() and blocked[63].mean() > 0.3


def test_kitti_world_mount_speeds_and_stop_and_go():
  from streammos_jax.synthetic.kitti import world as kitti_world
  kinds = {}
  for i, kind in enumerate(("residential", "city", "highway")):
    w = kitti_world.build_kitti_world(np.random.default_rng([5, i]), 40, scene_kind=kind)
    kinds[kind] = w
    poses = w.ego_poses()
    h = poses[:, 2, 3] - w.ground.height(poses[:, 0, 3], poses[:, 1, 3])
    assert np.all((h > 1.68) & (h < 1.78)), h
    assert 0.0 <= w.ego_speed.min() and w.ego_speed.max() <= 15.5
    tr = w.track
    assert set(np.unique(tr.sem).tolist()) <= {10, 13, 15, 18, 20, 30, 31, 32}
    assert (tr.speed >= world.MOVING_SPEED).any()
    if kind != "highway":
      assert (tr.speed < world.MOVING_SPEED).any()          # standing or pausing things
    dyn = w.dynamic_parts(10)
    sem = np.concatenate([p.sem for p in dyn])
    assert set(np.unique(sem).tolist()) <= KITTI_ALLOWED
  tr = kinds["city"].track
  peds = tr.sem == 30
  assert peds.any() and ((tr.speed[:, peds] > 0.5) & (tr.speed[:, peds] < 2.0)).any()
  vehicles = np.isin(tr.sem, (10, 13, 18, 20))
  stop_and_go = vehicles & (tr.speed.min(0) < 0.5) & (tr.speed.max(0) > 2.0)
  slow = vehicles & (tr.speed.max(0) > 0.5) & (tr.speed.max(0) < 3.5)
  assert (stop_and_go | slow).sum() >= 1


def test_kitti_pedestrians_stand_on_slabs_and_read_zero_with_range():
  """Pedestrians on a raised sidewalk stand on its slab, not in it; persons and cyclists read
  remission 0 on a share of returns that grows with range, other things do not."""
  from streammos_jax.synthetic.kitti import world as kitti_world
  from streammos_jax.synthetic.primitives import PartBuilder
  b = PartBuilder()
  b.add("box", (10.0, 5.0, -0.1, 2.0, 1.0, 0.25, np.pi / 2), classes.SIDEWALK)   # top 0.15
  b.add("box", (0.0, 0.0, 0.5, 1.0, 1.0, 0.5, 0.0), classes.CAR)
  boxes = b.build()["box"]
  xy = np.array([[[10.5, 6.5], [11.5, 5.0], [0.0, 0.0]]])           # in (rotated), out, car
  z = kitti_world.stand_on_slabs(boxes, xy, np.zeros((1, 3)))
  np.testing.assert_allclose(z, [[0.15, 0.0, 0.0]])
  w = kitti_world.build_kitti_world(np.random.default_rng([5, 0]), 10, scene_kind="residential")
  peds = w.track.sem == classes.PERSON
  ground = w.ground.height(w.track.xy[..., 0], w.track.xy[..., 1])
  lift = (w.track.z - ground)[:, peds]
  assert (lift >= -1e-9).all() and (lift > 0.09).any() and lift.max() < 0.17
  sem = np.array([classes.PERSON, 254, classes.BICYCLIST, 253, classes.CAR, classes.ROAD])
  near, far = w.part_zero_rate(sem, np.full(6, 8.0)), w.part_zero_rate(sem, np.full(6, 35.0))
  assert (near == 0).all() and (far[:4] > 0.2).all() and (far[4:] == 0).all()
  assert w.part_zero_rate(sem[:1], np.array([300.0]))[0] == kitti_world.ZERO_MAX


def test_kitti_layout_labels_and_order(kitti_root):
  from streammos_jax.synthetic.realism import stats as realism_stats
  for seq in ("12", "13"):
    d = os.path.join(kitti_root, "sequences", seq)
    assert kitti_io.list_scans(d) == [0, 1, 2]
    poses = kitti_io.read_poses(d)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    moving = 0
    for t in range(3):
      pts, sem, inst = _frame(kitti_root, seq, t)
      assert 0.7 * 64 * KITTI_COLUMNS < pts.shape[0] <= 64 * KITTI_COLUMNS
      assert np.isfinite(pts).all()
      rem = pts[:, 3]
      assert (rem >= 0).all() and (rem <= 1).all()
      np.testing.assert_allclose(rem, np.round(rem, 2), atol=1e-6)      # quantised like KITTI
      assert 0.01 < (rem == 0).mean() < 0.2
      r = np.linalg.norm(pts[:, :3], axis=1)
      assert r.max() <= 80.5 and np.hypot(pts[:, 0], pts[:, 1]).min() >= 1.2
      assert set(np.unique(sem).tolist()) <= KITTI_ALLOWED
      things = np.isin(sem, [10, 11, 13, 18, 20, 30, 31, 32] + list(range(252, 260)))
      assert (inst[things] > 0).all() and (inst[~things] == 0).all()
      for c in ((40, 48, 50, 70, 80) if seq == "12" else (40, 49, 72, 70, 51)):
        assert (sem == c).any(), (seq, c)
      moving += (sem >= 251).sum()
      # KITTI point order: 64 rings from the scan order, top ring first.
      ring = realism_stats.rings_from_order(pts[:, :3])
      el = np.degrees(np.arcsin(pts[:, 2] / r))
      med = np.array([np.median(el[ring == k]) for k in range(64)])
      assert (np.diff(med) < 0).mean() > 0.95 and med[0] > 1.0 and med[-1] < -22.0
    frac = moving / (3 * pts.shape[0])
    assert 0.001 < frac < 0.15, (seq, frac)


def test_kitti_preset_generate_is_deterministic(tmp_path):
  ds = simulate.DATASETS["kitti"]
  splits = {s: sorted(q for q, (x, _) in ds.sequences.items() if x == s) for s in
            ("train", "val", "test")}
  assert splits == {"train": [f"{i}" for i in range(11, 20)], "val": ["20"], "test": ["21"]}
  assert all(n == 50 for _, n in ds.sequences.values())
  a, b = str(tmp_path / "a"), str(tmp_path / "b")
  s1 = simulate.generate(a, "kitti", seed=0, frames=1, sequences=["21"], workers=1)
  simulate.generate(b, "kitti", seed=0, frames=1, sequences=["21"], workers=1)
  assert s1["sequences"]["21"]["scene"] == "residential"
  assert s1["sensor"]["columns"] == 2172
  for sub, ext in (("velodyne", "bin"), ("labels", "label")):
    name = os.path.join("sequences", "21", sub, f"000000.{ext}")
    assert filecmp.cmp(os.path.join(a, name), os.path.join(b, name), shallow=False)
  pts, _, _ = _frame(a, "21", 0)
  assert 100_000 < pts.shape[0] <= 64 * 2172


def test_kitti_static_points_align_after_poses(kitti_root):
  """Motion-compensated sweeps and the written poses agree: static vertical structure of frame
  2 lies on that of frame 0 once moved by the poses, and a 2 deg / 0.3 m error breaks that."""
  vertical = [50, 51, 52, 71, 80, 81]
  for seq in ("12", "13"):
    poses = kitti_io.read_poses(os.path.join(kitti_root, "sequences", seq))
    a, sa, _ = _frame(kitti_root, seq, 2)
    b, sb, _ = _frame(kitti_root, seq, 0)
    rel = np.linalg.inv(poses[2]) @ poses[0]
    va = (np.linalg.norm(a[:, :2], axis=1) < 25.0) & np.isin(sa, vertical)
    vb = np.isin(sb, vertical)
    assert va.sum() > 300, seq
    bb = b[vb, :3] @ rel[:3, :3].T + rel[:3, 3]
    d_ok = np.median(cKDTree(bb).query(a[va, :3])[0])
    c, sn = np.cos(np.radians(2.0)), np.sin(np.radians(2.0))
    wrong = np.array([[c, -sn, 0, 0], [sn, c, 0, 0.3], [0, 0, 1, 0], [0, 0, 0, 1.0]]) @ rel
    bw = b[vb, :3] @ wrong[:3, :3].T + wrong[:3, 3]
    d_bad = np.median(cKDTree(bw).query(a[va, :3])[0])
    assert d_ok < 0.15 and d_bad > 2 * d_ok, (seq, d_ok, d_bad)
