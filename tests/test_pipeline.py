"""The own-data pipeline: scan formats, KISS-ICP poses, labels, static scans, Rerun, bad input.

The real-sample tests (sequence 00, 10 scans) run the tiny stage-1 checkpoint, whose IoU on real
data is near 0; so besides "moving IoU within 2 points" they compare the labels of the
estimated-pose run with the true-pose run point by point: label agreement on scans 1-9 and the
overlap (IoU) of the two moving sets. Measured with two tiny checkpoints: KISS-ICP poses 98.5-99.0 %
and 0.83-0.90; identity poses (no ego-motion compensation) 93.1-96.6 % and 0.52-0.65.
"""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from conftest import TR_4x4, sample_root
from helpers import run_cli, run_pipeline
from streammos_jax.data import kitti_io
from streammos_jax.pipeline import formats, odometry, recording, sensor_fit
from streammos_jax.pipeline.__main__ import main

ROOT = sample_root()
SEQ = os.path.join(ROOT, "sequences", "00") if ROOT else None
needs_sample = pytest.mark.skipif(ROOT is None, reason="real SemanticKITTI sample not found (../shared)")
REAL_POINTS = "data.eval_points=131072"   # one padded size for every real run, so labels compare exactly


_run = run_pipeline


def _labels(out: str, stems) -> list[np.ndarray]:
  return [np.fromfile(os.path.join(out, "predictions", f"{s}.label"), np.uint32) for s in stems]


# ----------------------------------------------------------------------------- formats (no model)

def test_formats_round_trip(tmp_path):
  rng = np.random.default_rng(0)
  pts = np.c_[rng.normal(0, 20, (500, 3)), rng.random(500)].astype(np.float32)
  cases = [(".bin", "binary")] + [(".pcd", e) for e in formats.PCD_ENCODINGS] + \
      [(".ply", e) for e in formats.PLY_ENCODINGS]
  for ext, enc in cases:
    path = str(tmp_path / f"s_{enc}{ext}")
    formats.write_points(path, pts, enc)
    got, info = formats.read_points(path)
    assert info.num_points == 500 and info.has_intensity, (ext, enc, info)
    if (ext, enc) == (".pcd", "ascii"):   # pypcd4 writes ASCII floats with 10 decimals
      np.testing.assert_allclose(got, pts, rtol=0, atol=1e-9)
    else:
      np.testing.assert_array_equal(got, pts)
    assert formats.read_header(path).num_points == 500


def test_pcd_binary_compressed_as_pcl_writes_it(tmp_path):
  """A binary_compressed PCD with padding fields '_' and a uint16 intensity, written with pypcd4."""
  from pypcd4 import Encoding, PointCloud
  rng = np.random.default_rng(3)
  xyz = rng.normal(0, 10, (300, 3)).astype(np.float32)
  inten = rng.integers(0, 65535, 300).astype(np.uint16)
  pc = PointCloud.from_points([xyz[:, 0], xyz[:, 1], xyz[:, 2], inten, np.zeros(300, np.uint8)],
                              ("x", "y", "z", "intensity", "ring"), (np.float32,) * 3 + (np.uint16, np.uint8))
  path = str(tmp_path / "c.pcd")
  pc.save(path, encoding=Encoding.BINARY_COMPRESSED)
  got, info = formats.read_points(path)
  assert info.encoding == "binary_compressed"
  np.testing.assert_array_equal(got[:, :3], xyz)
  np.testing.assert_allclose(got[:, 3], inten / 65535.0, rtol=1e-6)
  data = open(path, "rb").read()
  (tmp_path / "cut.pcd").write_bytes(data[:len(data) - 100])
  with pytest.raises(kitti_io.DataError, match="truncated"):
    formats.read_header(str(tmp_path / "cut.pcd"))


def test_formats_fields_types_and_scaling(tmp_path):
  n = 4
  xyz = np.arange(12, dtype=np.float32).reshape(n, 3)
  # PCD binary: extra fields, a COUNT-3 field, uint8 intensity (0-255 -> [0, 1]).
  rec = np.zeros(n, [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("normal", "<f4", (3,)),
                     ("intensity", "u1"), ("ring", "<u2")])
  rec["x"], rec["y"], rec["z"] = xyz.T
  rec["intensity"] = [0, 51, 255, 102]
  head = ("VERSION 0.7\nFIELDS x y z normal intensity ring\nSIZE 4 4 4 4 1 2\nTYPE F F F F U U\n"
          f"COUNT 1 1 1 3 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
  p = tmp_path / "a.pcd"
  p.write_bytes(head.encode() + rec.tobytes())
  got, _ = formats.read_points(str(p))
  np.testing.assert_array_equal(got[:, :3], xyz)
  np.testing.assert_allclose(got[:, 3], [0, 0.2, 1, 0.4], atol=1e-6)
  # PLY big-endian doubles, uint16 'reflectivity' (/65535), after a fixed-size element.
  vert = np.zeros(n, [("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("reflectivity", ">u2")])
  vert["x"], vert["y"], vert["z"] = xyz.T
  vert["reflectivity"] = 65535
  head = ("ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty float fx\n"
          f"element vertex {n}\nproperty double x\nproperty double y\nproperty double z\n"
          "property ushort reflectivity\nend_header\n")
  p = tmp_path / "b.ply"
  p.write_bytes(head.encode() + np.zeros(1, ">f4").tobytes() + vert.tobytes())
  got, _ = formats.read_points(str(p))
  np.testing.assert_array_equal(got, np.c_[xyz, np.ones(n)].astype(np.float32))
  # ASCII PLY, no intensity, faces after the vertices; float remission on a 0-255 scale.
  p = tmp_path / "c.ply"
  p.write_text(f"ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\n"
               "property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
               + "".join(f"{a} {b} {c}\n" for a, b, c in xyz) + "3 0 1 2\n")
  got, info = formats.read_points(str(p))
  assert not info.has_intensity and (got[:, 3] == 0).all()
  np.testing.assert_array_equal(got[:, :3], xyz)
  np.testing.assert_allclose(formats.scale_intensity(np.array([0.0, 127.5, 255.0], np.float32)), [0, 0.5, 1])


@pytest.mark.parametrize("name,content,needle", [
    ("t.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 10\nDATA binary\n" + b"\0" * 20,
     "truncated"),
    ("c.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA binary_compressed\n",
     "truncated"),
    ("h.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F Q\nWIDTH 1\nPOINTS 1\nDATA ascii\n1 2 3\n",
     "bad PCD header"),
    ("t.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 9\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\0" * 20, "truncated"),
    ("a.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 2\nDATA ascii\n1 2 3\n4 x 6\n",
     "non-numeric"),
    ("n.ply", b"ply\nformat ascii 1.0\nelement face 0\nend_header\n", "no 'vertex'"),
    ("g.ply", b"\x00\xff garbage", "not"),
    ("q.pcd", b"VERSION 0.7\nFIELDS a b c\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n1 2 3\n", "no field"),
])
def test_formats_bad_files_name_the_file(tmp_path, name, content, needle):
  p = tmp_path / name
  p.write_bytes(content)
  with pytest.raises(kitti_io.DataError) as e:
    formats.read_points(str(p))
  msg = str(e.value)
  assert msg.startswith(str(p)) and needle in msg and "\n" not in msg


def test_poses_round_trip(tmp_path):
  rng = np.random.default_rng(1)
  poses = np.tile(np.eye(4), (5, 1, 1))
  for k in range(1, 5):
    a = rng.normal(0, 0.1, 3)
    c, s = np.cos(a[2]), np.sin(a[2])
    poses[k, :3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    poses[k, :3, 3] = rng.normal(0, 3, 3)
  odometry.write_kitti_poses(str(tmp_path), poses, TR_4x4)
  np.testing.assert_allclose(kitti_io.read_poses(str(tmp_path)), poses, atol=1e-9)
  shifted = poses.copy()
  shifted[:, :3, 3] += [0.0, 0.0, 0.3]       # a constant offset is removed by aligning pose 0 ...
  assert odometry.ate_rmse(shifted, poses) < 1e-9
  shifted[2:, 0, 3] += 0.4                   # ... a drift is not
  assert abs(odometry.ate_rmse(shifted, poses) - 0.4 * np.sqrt(3 / 5)) < 1e-9


def test_thin_ground_keeps_structure():
  rng = np.random.default_rng(0)
  ground = np.c_[rng.uniform(-30, 30, (3000, 2)), rng.normal(-1.7, 0.02, 3000)]
  wall = np.c_[rng.uniform(-10, 10, 600), np.full(600, 8.0), rng.uniform(-1.0, 2.0, 600)]
  got = odometry.thin_ground(np.r_[ground, wall])
  assert (got[:, 2] > -1.0).sum() == 600 and 3000 // 30 <= (got[:, 2] < -1.5).sum() <= 3000 // 30 + 1


def test_sensor_fit_check():
  from configs import small
  sensor = small.get_config().sensor          # 32 x 1024, -24.8 .. 2.0 deg
  rng = np.random.default_rng(0)

  def scan(lo, hi, n):
    el, az, r = np.radians(rng.uniform(lo, hi, n)), rng.uniform(-np.pi, np.pi, n), rng.uniform(3, 50, n)
    return np.c_[r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)]

  assert sensor_fit.check([scan(-24.8, 2.0, 30_000)], [30_000], sensor, "small") is None
  msg = sensor_fit.check([scan(-24.0, 12.0, 24_000)], [24_000], sensor, "small")   # Livox-like
  assert "reach outside" in msg and "\n" not in msg
  assert "fill under" in sensor_fit.check([scan(-5.0, 2.0, 30_000)], [30_000], sensor, "small")
  assert "points per scan" in sensor_fit.check([scan(-24.8, 2.0, 1000)], [124_000], sensor, "small")


# ----------------------------------------------------------------------------- CLI, bad input

def test_help_is_useful():
  r = run_cli(["-m", "streammos_jax.pipeline", "--help"], timeout=60)
  assert r.returncode == 0 and "--write-static" in r.stdout and "--rerun" in r.stdout and "KISS-ICP" in r.stdout
  assert "--topic" in r.stdout and "--poses-topic" in r.stdout and "--write-bag" in r.stdout
  assert "--realtime" in r.stdout


def test_bad_input_one_line_naming_the_file(tmp_path, tiny_root, capsys):
  good = kitti_io.scan_path(os.path.join(tiny_root, "sequences", "00"), 0)
  cases = {}
  empty = tmp_path / "empty"
  empty.mkdir()
  cases[str(empty)] = str(empty)
  corrupt = tmp_path / "corrupt"
  corrupt.mkdir()
  shutil.copy(good, corrupt / "000000.bin")
  (corrupt / "000001.bin").write_bytes(b"\0" * 10)
  cases[str(corrupt)] = str(corrupt / "000001.bin")
  mixed = tmp_path / "mixed"
  mixed.mkdir()
  for k in range(3):
    shutil.copy(good, mixed / f"{k:06d}.bin")
  formats.write_points(str(mixed / "000003.pcd"), kitti_io.read_scan(good))
  cases[str(mixed)] = str(mixed / "000003.pcd")
  cases[str(tmp_path / "absent")] = str(tmp_path / "absent")
  for scans, named in cases.items():
    rc, _, err = _run([scans, "--checkpoint", str(tmp_path / "no_ckpt"), "--out", str(tmp_path / "o")], capsys)
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1 and lines[0].startswith(f"error: {named}:"), (scans, err)


# ----------------------------------------------------------------------------- tiny synthetic run

def test_pose_modes(tiny_root, tmp_path):
  from streammos_jax.pipeline import runner, source
  folder = source.open_folder(os.path.join(tiny_root, "sequences", "00"))
  given, info = runner.resolve_poses(folder, str(tmp_path / "a"), "auto", False, 100.0)
  assert info["source"] == folder.poses_path and not os.path.exists(tmp_path / "a" / "poses.txt")
  np.testing.assert_allclose(given, kitti_io.read_poses(os.path.join(tiny_root, "sequences", "00")))
  est, info = runner.resolve_poses(folder, str(tmp_path / "b"), "kiss-icp", False, 100.0)
  assert info["source"] == "kiss-icp" and np.isfinite(info["ate_m_vs_file"]) and est.shape == (6, 4, 4)
  np.testing.assert_allclose(kitti_io.read_poses(str(tmp_path / "b")), est, atol=1e-9)
  os.makedirs(tmp_path / "np")
  shutil.copy(kitti_io.scan_path(folder.path, 0), tmp_path / "np" / "0.bin")
  with pytest.raises(kitti_io.DataError, match="poses.txt: missing"):
    runner.resolve_poses(source.open_folder(str(tmp_path / "np")), str(tmp_path / "c"), "file", False, 100.0)


@pytest.mark.slow
def test_tiny_ply_without_poses_or_intensity(stage1_workdir, tiny_root, tmp_path, capsys):
  """PLY scans without intensity and poses: labels, poses.txt, static scans and a recording."""
  seq = os.path.join(tiny_root, "sequences", "00")
  scans = tmp_path / "ply"
  scans.mkdir()
  for k in kitti_io.list_scans(seq):
    xyz = kitti_io.read_scan(kitti_io.scan_path(seq, k))[:, :3]
    head = (f"ply\nformat binary_little_endian 1.0\nelement vertex {len(xyz)}\nproperty float x\n"
            "property float y\nproperty float z\nend_header\n")
    (scans / f"scan_{k}.ply").write_bytes(head.encode() + xyz.astype("<f4").tobytes())
  out, rrd = str(tmp_path / "out"), str(tmp_path / "run.rrd")
  rc, summary, err = _run([str(scans), "--checkpoint", stage1_workdir, "--out", out, "--write-static",
                           "--rerun", rrd], capsys)
  assert rc == 0, err
  assert "no intensity field" in err and summary["poses"]["source"] == "kiss-icp"
  assert summary["frames"] == 6 and "moving_iou" not in summary
  poses = kitti_io.read_poses(out)
  assert poses.shape == (6, 4, 4) and np.allclose(poses[0], np.eye(4))
  for k in range(6):
    n = kitti_io.read_scan(kitti_io.scan_path(seq, k)).shape[0]
    pred = np.fromfile(os.path.join(out, "predictions", f"scan_{k}.label"), np.uint32)
    assert pred.size == n and set(np.unique(pred)) <= {0, 9, 251}
    static, _ = formats.read_points(os.path.join(out, "static", f"scan_{k}.ply"))
    assert static.shape[0] == (pred != 251).sum()
  assert recording.entity_paths(rrd) >= set(recording.ENTITIES)
  assert recording.ERROR_ENTITY not in recording.entity_paths(rrd)   # no labels
  from streammos_jax.pipeline.figure import main as figure_main
  assert figure_main([str(scans), out, "--png", str(tmp_path / "map.png")]) == 0
  assert os.path.getsize(tmp_path / "map.png") > 1000


def test_corrupt_file_found_mid_run_stops_with_one_line(stage1_workdir, tiny_root, tmp_path, capsys):
  seq = os.path.join(tiny_root, "sequences", "00")
  scans = tmp_path / "pcd"
  for k in range(3):
    formats.write_points(str(scans / f"{k}.pcd"), kitti_io.read_scan(kitti_io.scan_path(seq, k)), "ascii")
  bad = scans / "1.pcd"
  lines = bad.read_text().splitlines()
  lines[-5] = "1.0 junk 2.0 0.5"
  bad.write_text("\n".join(lines) + "\n")
  rc, _, err = _run([str(scans), "--checkpoint", stage1_workdir, "--out", str(tmp_path / "o")], capsys)
  lines = [l for l in err.strip().splitlines() if not l.startswith("warning:")]
  assert rc == 1 and len(lines) == 1 and lines[0].startswith(f"error: {bad}:"), err


# ----------------------------------------------------------------------------- real sample

@pytest.fixture(scope="module")
def real_runs(stage1_workdir, tmp_path_factory):
  """The sample without poses.txt (KISS-ICP) and with it (true poses), same checkpoint."""
  base = tmp_path_factory.mktemp("pipeline_real")
  noposes = base / "noposes"
  noposes.mkdir()
  for name in ("velodyne", "labels", "calib.txt"):
    os.symlink(os.path.join(SEQ, name), noposes / name)
  runs = {}
  for key, scans, extra in (("est", str(noposes), ["--write-static", "--rerun", str(base / "est.rrd")]),
                            ("true", SEQ, [])):
    out = str(base / key)
    rc = main([scans, "--checkpoint", stage1_workdir, "--out", out, "--set", REAL_POINTS, "--no-progress", *extra])
    assert rc == 0
    runs[key] = {"out": out, "summary": json.load(open(os.path.join(out, "summary.json")))}
  runs["rrd"] = str(base / "est.rrd")
  runs["base"] = base
  return runs


@pytest.mark.slow
@needs_sample
def test_real_kiss_icp_trajectory_within_10cm(real_runs):
  est = kitti_io.read_poses(real_runs["est"]["out"])      # OUT/poses.txt + OUT/calib.txt round trip
  true = kitti_io.read_poses(SEQ)
  ate = odometry.ate_rmse(est, true)
  print(f"KISS-ICP ATE over 10 scans: {ate:.4f} m")
  assert est.shape == (10, 4, 4) and ate < 0.1
  np.testing.assert_allclose(kitti_io.read_calib(os.path.join(real_runs["est"]["out"], "calib.txt"))["Tr"],
                             kitti_io.read_calib(os.path.join(SEQ, "calib.txt"))["Tr"], atol=1e-9)


@pytest.mark.slow
@needs_sample
def test_real_estimated_poses_give_the_same_iou_and_labels(real_runs):
  s_est, s_true = real_runs["est"]["summary"], real_runs["true"]["summary"]
  assert s_est["poses"]["source"] == "kiss-icp" and s_true["poses"]["source"].endswith("poses.txt")
  stems = [f"{k:06d}" for k in range(10)]
  est, true = _labels(real_runs["est"]["out"], stems), _labels(real_runs["true"]["out"], stems)
  np.testing.assert_array_equal(est[0], true[0])          # frame 0: both windows repeat scan 0
  a, b = np.concatenate(est[1:]), np.concatenate(true[1:])
  agree = float((a == b).mean())
  overlap = float(((a == 251) & (b == 251)).sum() / max(((a == 251) | (b == 251)).sum(), 1))
  print(f"moving IoU est {s_est['moving_iou']} true {s_true['moving_iou']}; label agreement {agree:.4f}, "
        f"moving-set overlap {overlap:.3f}; ms/frame {s_est['timing_ms']}")
  for v in ("raw", "V"):
    assert abs(100 * s_est["moving_iou"][v] - 100 * s_true["moving_iou"][v]) <= 2.0
  assert agree >= 0.97 and overlap >= 0.75


@pytest.mark.slow
@needs_sample
def test_real_sensor_fit_warns_for_the_tiny_config(real_runs):
  warns = real_runs["true"]["summary"]["warnings"]
  assert len(warns) == 1 and "points per scan" in warns[0] and "16 x 256" in warns[0]


@pytest.mark.slow
@needs_sample
def test_real_static_scans_and_recording(real_runs):
  out = real_runs["est"]["out"]
  for k in (0, 9):
    scan = kitti_io.read_scan(kitti_io.scan_path(SEQ, k))
    pred = np.fromfile(os.path.join(out, "predictions", f"{k:06d}.label"), np.uint32)
    np.testing.assert_array_equal(kitti_io.read_scan(os.path.join(out, "static", f"{k:06d}.bin")),
                                  scan[(pred != 251) & np.isfinite(scan).all(1)])
  from rerun.chunk import RrdReader
  rows: dict[str, int] = {}
  for c in RrdReader(real_runs["rrd"]).stream().to_chunks():
    if not c.is_static:   # rows on the frame timeline (the annotation context is static)
      rows[c.entity_path.lstrip("/")] = rows.get(c.entity_path.lstrip("/"), 0) + c.num_rows
  assert recording.entity_paths(real_runs["rrd"]) >= set(recording.ENTITIES) | {recording.ERROR_ENTITY}
  assert rows["world/ego/points"] == 10 and rows["world/ego/error"] == 3 and rows["timing/network_ms"] == 10


@pytest.mark.slow
@needs_sample
def test_real_pcd_and_ply_copies_give_the_same_labels(real_runs, stage1_workdir, capsys):
  """Scans 0-2 as .pcd and .ply (binary, ASCII, binary) with the first 3 true poses."""
  true = _labels(real_runs["true"]["out"], [f"{k:06d}" for k in range(3)])
  cam = kitti_io.read_camera_poses(os.path.join(SEQ, "poses.txt"))[:3]
  for ext in (".pcd", ".ply"):
    scans = real_runs["base"] / f"copy{ext}"
    for k in range(3):
      formats.write_points(str(scans / f"frame{k}{ext}"), kitti_io.read_scan(kitti_io.scan_path(SEQ, k)),
                           "ascii" if k % 2 else "binary")
    kitti_io.write_poses(str(scans / "poses.txt"), cam)
    shutil.copy(os.path.join(SEQ, "calib.txt"), scans / "calib.txt")
    out = str(real_runs["base"] / f"out{ext}")
    rc, summary, err = _run([str(scans), "--checkpoint", stage1_workdir, "--out", out, "--set", REAL_POINTS], capsys)
    assert rc == 0, err
    assert summary["poses"]["source"].endswith("poses.txt") and summary["format"] == ext
    for k, want in enumerate(true):
      np.testing.assert_array_equal(_labels(out, [f"frame{k}"])[0], want)
