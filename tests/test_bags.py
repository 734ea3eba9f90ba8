"""ROS bags in: PointCloud2 decoding, poses from Odometry / tf, the pipeline on bags, bad bags.

The bags are written here with rosbags' own writers (not the package's), ROS 1 and ROS 2 (sqlite3
and MCAP), from the scans of the real sample (the tiny synthetic sequence where the sample is
absent), in two drivers' field layouts:
- Velodyne (velodyne_pointcloud): x y z, 4 bytes of padding, intensity, ring, time; 32-byte points.
- Ouster (ouster-ros): x y z, padding, intensity, t, reflectivity, ring, ambient, padding, range,
  padding; 48-byte points, an organised cloud (4 rows) whose rows end in 16 bytes of padding and
  whose last points are the driver's "no return" (zeros and NaNs).
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from conftest import sample_root
from helpers import run_pipeline
from streammos_jax.data import kitti_io
from streammos_jax.pipeline import bag, bag_poses, formats, pointcloud2
from streammos_jax.pipeline.__main__ import main

ROOT = sample_root()
REAL_SEQ = os.path.join(ROOT, "sequences", "00") if ROOT else None
REAL_POINTS = "data.eval_points=131072"   # one padded size for every real run, so labels compare exactly
T0_NS = 1_600_000_000_000_000_000
DT_NS = 100_000_000
ROWS = 4   # the Ouster-style cloud's height


def _typestore(ros1: bool):
  from rosbags.typesys import Stores, get_typestore
  return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def _fields(ts, layout: str):
  """(PointField list, point_step) of a driver's layout."""
  F = ts.types["sensor_msgs/msg/PointField"]
  if layout == "velodyne":
    spec = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("ring", 20, 4), ("time", 24, 7)]
    step = 32
  else:
    spec = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 16, 7), ("t", 20, 6),
            ("reflectivity", 24, 4), ("ring", 26, 4), ("ambient", 28, 4), ("range", 32, 6)]
    step = 48
  return [F(name=n, offset=o, datatype=d, count=1) for n, o, d in spec], step


def make_cloud(ts, points_Nx4: np.ndarray, k: int, layout: str, frame_id: str):
  """A PointCloud2 of the scan in `layout` (see the module docstring)."""
  fields, step = _fields(ts, layout)
  n = points_Nx4.shape[0]
  if layout == "velodyne":
    height, width, row_pad = 1, n, 0
  else:
    height, width, row_pad = ROWS, -(-(n + 9) // ROWS), 16
  m = height * width
  types = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
  rec = np.zeros(m, np.dtype({"names": [f.name for f in fields], "itemsize": step,
                              "formats": ["<" + types[f.datatype] for f in fields],
                              "offsets": [f.offset for f in fields]}))
  for j, c in enumerate(("x", "y", "z", "intensity")):
    rec[c][:n] = points_Nx4[:, j]
  for f in fields[4:]:                       # ring, time, t, ...: any values
    rec[f.name][:n] = np.arange(n) % 64 if f.name == "ring" else np.arange(n) * 7
  if m > n:                                  # no-return points: zeros, then NaNs
    rec["x"][n + (m - n) // 2:] = np.nan
  rows = rec.view(np.uint8).reshape(height, width * step)
  data = np.concatenate([rows, np.full((height, row_pad), 0xAB, np.uint8)], axis=1).reshape(-1)
  H = ts.types["std_msgs/msg/Header"]
  stamp = ts.types["builtin_interfaces/msg/Time"](sec=(T0_NS + k * DT_NS) // 10**9,
                                                  nanosec=(T0_NS + k * DT_NS) % 10**9)
  header = H(seq=k, stamp=stamp, frame_id=frame_id) if "seq" in H.__dataclass_fields__ else \
      H(stamp=stamp, frame_id=frame_id)
  return ts.types["sensor_msgs/msg/PointCloud2"](
      header=header, height=height, width=width, fields=fields, is_bigendian=False, point_step=step,
      row_step=width * step + row_pad, data=data, is_dense=False)


def odometry_msg(ts, pose_4x4: np.ndarray, k: int, child: str, parent: str = "odom"):
  from scipy.spatial.transform import Rotation
  T = ts.types
  x, y, z, w = Rotation.from_matrix(pose_4x4[:3, :3]).as_quat()
  stamp = T["builtin_interfaces/msg/Time"](sec=(T0_NS + k * DT_NS) // 10**9, nanosec=(T0_NS + k * DT_NS) % 10**9)
  H = T["std_msgs/msg/Header"]
  header = H(seq=k, stamp=stamp, frame_id=parent) if "seq" in H.__dataclass_fields__ else \
      H(stamp=stamp, frame_id=parent)
  pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](*pose_4x4[:3, 3]),
                                     orientation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
  cov = np.zeros(36)
  twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](0, 0, 0),
                                       angular=T["geometry_msgs/msg/Vector3"](0, 0, 0))
  return T["nav_msgs/msg/Odometry"](header=header, child_frame_id=child,
                                    pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                                    twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=cov))


def tf_msg(ts, transforms: list[tuple[str, str, int, np.ndarray]]):
  """A TFMessage of (parent, child, frame number k, 4x4)."""
  from scipy.spatial.transform import Rotation
  T = ts.types
  H = T["std_msgs/msg/Header"]
  out = []
  for parent, child, k, m in transforms:
    stamp = T["builtin_interfaces/msg/Time"](sec=(T0_NS + k * DT_NS) // 10**9, nanosec=(T0_NS + k * DT_NS) % 10**9)
    header = H(seq=0, stamp=stamp, frame_id=parent) if "seq" in H.__dataclass_fields__ else \
        H(stamp=stamp, frame_id=parent)
    x, y, z, w = Rotation.from_matrix(m[:3, :3]).as_quat()
    tr = T["geometry_msgs/msg/Transform"](translation=T["geometry_msgs/msg/Vector3"](*m[:3, 3]),
                                          rotation=T["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    out.append(T["geometry_msgs/msg/TransformStamped"](header=header, child_frame_id=child, transform=tr))
  return T["tf2_msgs/msg/TFMessage"](transforms=out)


def write_bag(path: str, messages: list[tuple[str, int, object]], storage: str = "sqlite3") -> str:
  """Writes (topic, log time ns, message) with rosbags: PATH.bag ROS 1, else a ROS 2 folder."""
  ros1 = path.endswith(".bag")
  ts = _typestore(ros1)
  if ros1:
    from rosbags.rosbag1 import Writer
    writer = Writer(path)
  else:
    from rosbags.rosbag2 import StoragePlugin, Writer
    writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3)
  writer.open()
  conns = {}
  for topic, t, msg in messages:
    if topic not in conns:
      conns[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
    writer.write(conns[topic], t, ts.serialize_ros1(msg, msg.__msgtype__) if ros1
                 else ts.serialize_cdr(msg, msg.__msgtype__))
  writer.close()
  return path


def recording_bag(path: str, scans: list[np.ndarray], poses: np.ndarray | None, layout: str,
                  storage: str = "sqlite3", frame_id: str = "lidar") -> str:
  ts = _typestore(path.endswith(".bag"))
  msgs = []
  for k, pts in enumerate(scans):
    t = T0_NS + k * DT_NS + 3_000_000        # received 3 ms after the stamp
    msgs.append(("/points", t, make_cloud(ts, pts, k, layout, frame_id)))
    if poses is not None:
      msgs.append(("/odom", t, odometry_msg(ts, poses[k], k, child=frame_id)))
  return write_bag(path, msgs, storage)


# ----------------------------------------------------------------------------- data

def _scans_and_poses(tiny_root: str, kind: str, num: int = 4):
  if kind == "real":
    if REAL_SEQ is None:
      pytest.skip("real SemanticKITTI sample not found (../shared)")
    seq = REAL_SEQ
  else:
    seq = os.path.join(tiny_root, "sequences", "00")
  scans = [kitti_io.read_scan(kitti_io.scan_path(seq, k)) for k in range(num)]
  return scans, kitti_io.read_poses(seq)[:num], seq


_run = run_pipeline


# ----------------------------------------------------------------------------- decoding (no model)

@pytest.mark.parametrize("layout", ["velodyne", "ouster"])
@pytest.mark.parametrize("kind", ["ros1", "sqlite3", "mcap"])
def test_clouds_decode_to_the_scans_bit_for_bit(tiny_root, tmp_path, layout, kind):
  scans, poses, _ = _scans_and_poses(tiny_root, "real" if REAL_SEQ else "tiny", 3)
  path = recording_bag(str(tmp_path / ("r.bag" if kind == "ros1" else "r")), scans, poses, layout, kind)
  if kind != "ros1":   # a .db3 / .mcap file of a ROS 2 folder opens that folder
    inner = [n for n in os.listdir(path) if n.endswith((".db3", ".mcap"))]
    assert len(inner) == 1 and bag.is_bag(os.path.join(path, inner[0]))
    path = os.path.join(path, inner[0])
  rec = bag.open_bag(path, "/points", "/odom")
  assert rec.storage == kind and len(rec) == 3 and rec.has_intensity
  assert rec.names == [f"1600000000.{k * 100000000:09d}" for k in range(3)]
  assert rec.num_points == [s.shape[0] for s in scans]   # points with a return
  for k, pts in enumerate(rec.scans()):
    n = scans[k].shape[0]
    np.testing.assert_array_equal(pts[:n], scans[k])
    assert pts.shape[0] == rec.sizes[k] and np.isnan(pts[n:]).all()
    assert rec.sizes[k] == (n if layout == "velodyne" else ROWS * -(-(n + 9) // ROWS))
  # KITTI's rotations are orthonormal to ~1e-6 only; a quaternion makes them exactly so.
  np.testing.assert_allclose(rec.given_poses(), poses, atol=2e-6)


def test_decoder_reads_offsets_types_and_byte_order():
  """Out-of-order fields, uint16 intensity, a count-2 field, big-endian doubles."""
  ts = _typestore(False)
  rng = np.random.default_rng(0)
  xyz = rng.normal(0, 10, (50, 3))
  for big in (False, True):
    o = ">" if big else "<"
    rec = np.zeros(50, np.dtype({"names": ["z", "x", "y", "i", "n"], "itemsize": 40,
                                 "formats": [o + "f8", o + "f8", o + "f8", o + "u2", (o + "f4", (2,))],
                                 "offsets": [0, 8, 16, 24, 28]}))
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["i"] = np.arange(50) * 1000
    F = ts.types["sensor_msgs/msg/PointField"]
    fields = [F(name="z", offset=0, datatype=8, count=1), F(name="x", offset=8, datatype=8, count=1),
              F(name="y", offset=16, datatype=8, count=1), F(name="i", offset=24, datatype=4, count=1),
              F(name="n", offset=28, datatype=7, count=2)]
    msg = pointcloud2.make_cloud(ts, 1, 2, "l", 1, 50, fields, big, 40, rec.view(np.uint8), True)
    pts, has_i = pointcloud2.to_points(msg, "m")
    np.testing.assert_array_equal(pts[:, :3], xyz.astype(np.float32))
    assert has_i
    np.testing.assert_allclose(pts[:, 3], np.arange(50) * 1000 / 65535.0, rtol=1e-6)


def test_tf_tree_and_odometry_extrinsic_give_the_lidar_pose(tiny_root, tmp_path):
  """odom -> base_link (dynamic, at 5 Hz: clouds between are interpolated) and base_link -> lidar
  (static) from /tf + /tf_static; and Odometry of base_link plus the same static transform."""
  scans, poses, _ = _scans_and_poses(tiny_root, "tiny", 5)
  ts = _typestore(False)
  ext = np.eye(4)
  c, s = np.cos(0.3), np.sin(0.3)
  ext[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
  ext[:3, 3] = [0.5, -0.2, 1.8]
  base = poses @ np.linalg.inv(ext)   # T_odom_base such that T_odom_base @ ext = LiDAR pose
  msgs = [("/tf_static", T0_NS, tf_msg(ts, [("base_link", "lidar", 0, ext)]))]
  for k, pts in enumerate(scans):
    msgs.append(("/points", T0_NS + k * DT_NS, make_cloud(ts, pts, k, "velodyne", "lidar")))
    if k % 2 == 0:
      msgs.append(("/tf", T0_NS + k * DT_NS, tf_msg(ts, [("odom", "base_link", k, base[k])])))
    msgs.append(("/odom", T0_NS + k * DT_NS, odometry_msg(ts, base[k], k, child="base_link")))
  path = write_bag(str(tmp_path / "tf"), msgs)
  from_tf = bag.open_bag(path, "/points", "/tf").given_poses()
  from_odom = bag.open_bag(path, "/points", "/odom").given_poses()
  np.testing.assert_allclose(from_odom, poses, atol=1e-9)
  np.testing.assert_allclose(from_tf[0::2], poses[0::2], atol=1e-9)
  # Clouds 1 and 3 fall between two tf messages: interpolated, close to the truth (smooth motion).
  assert np.abs(from_tf[1::2, :3, 3] - poses[1::2, :3, 3]).max() < 0.05
  # Interpolation halfway between two known poses.
  track = bag_poses.Track.from_samples([(0, poses[0]), (2, poses[2])])
  mid = track.at(1, "x")
  np.testing.assert_allclose(mid[:3, 3], (poses[0, :3, 3] + poses[2, :3, 3]) / 2, atol=1e-12)
  np.testing.assert_allclose(mid[:3, :3] @ mid[:3, :3].T, np.eye(3), atol=1e-12)


# ----------------------------------------------------------------------------- the pipeline on bags

@pytest.fixture(scope="module")
def bag_runs(stage1_workdir, tiny_root, tmp_path_factory):
  """The same scans as a .bin folder and as three bags (ROS 1 Velodyne, ROS 2 sqlite3 Ouster,
  ROS 2 MCAP Velodyne with --write-bag), all with the poses the bags' Odometry gives: 4 scans of
  the real sample, or the 6 of the tiny synthetic sequence where the sample is absent (CI)."""
  kind = "real" if REAL_SEQ else "tiny"
  scans, poses, seq = _scans_and_poses(tiny_root, kind, 4 if kind == "real" else 6)
  base = tmp_path_factory.mktemp(f"bags_{kind}")
  extra = ["--set", REAL_POINTS] if kind == "real" else []
  bags = {"ros1": recording_bag(str(base / "velodyne.bag"), scans, poses, "velodyne"),
          "sqlite3": recording_bag(str(base / "ouster"), scans, poses, "ouster"),
          "mcap": recording_bag(str(base / "velodyne_mcap"), scans, poses, "velodyne", "mcap")}
  bag_poses_Sx4x4 = bag.open_bag(bags["ros1"], "/points", "/odom").given_poses()
  folder = base / "bin"
  folder.mkdir()
  for k in range(len(scans)):
    os.symlink(kitti_io.scan_path(seq, k), folder / f"{k:06d}.bin")
  # The bags' poses, written exactly (17 digits; no calib.txt, so Tr is the identity).
  np.savetxt(folder / "poses.txt", bag_poses_Sx4x4[:, :3, :4].reshape(-1, 12), fmt="%.17g")
  runs = {"scans": scans, "bags": bags, "base": base}
  rc = main([str(folder), "--checkpoint", stage1_workdir, "--out", str(base / "out_bin"), "--no-progress", *extra])
  assert rc == 0
  runs["bin"] = [np.fromfile(base / "out_bin" / "predictions" / f"{k:06d}.label", np.uint32)
                 for k in range(len(scans))]
  for kind, path in bags.items():
    out = base / f"out_{kind}"
    args = [path, "--topic", "/points", "--poses-topic", "/odom", "--checkpoint", stage1_workdir,
            "--out", str(out), "--no-progress", "--write-static", *extra]
    if kind == "mcap":
      args += ["--write-bag", str(base / "labelled")]
    assert main(args) == 0
    runs[kind] = json.load(open(out / "summary.json"))
  return runs


@pytest.mark.slow
def test_bag_labels_equal_the_bin_labels_bit_for_bit(bag_runs):
  for kind in ("ros1", "sqlite3", "mcap"):
    s = bag_runs[kind]
    assert s["frames"] == len(bag_runs["scans"]) and s["poses"]["source"].endswith("/odom")
    assert s["format"] == f"{kind} bag" and s["topic"] == "/points"
    names = [f"1600000000.{k * 100000000:09d}" for k in range(len(bag_runs["scans"]))]
    stamps = np.loadtxt(s["stamps"])
    np.testing.assert_allclose(stamps, 1.6e9 + 0.1 * np.arange(len(names)), rtol=0, atol=1e-6)
    for k, (name, want) in enumerate(zip(names, bag_runs["bin"])):
      got = np.fromfile(os.path.join(s["predictions"], name + ".label"), np.uint32)
      n = want.size
      np.testing.assert_array_equal(got[:n], want)
      assert (got[n:] == 0).all()   # padding and no-return points: unknown
      st, _ = formats.read_points(os.path.join(s["static"], name + ".pcd"))
      assert st.shape[0] == int(((want != 251)).sum())


@pytest.mark.slow
def test_write_bag_holds_the_clouds_with_their_labels(bag_runs):
  from rosbags.highlevel import AnyReader
  from pathlib import Path
  s = bag_runs["mcap"]
  with AnyReader([Path(s["bag"])]) as reader:
    assert [c.topic for c in reader.connections] == ["/points"]
    msgs = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages()]
  assert len(msgs) == len(bag_runs["scans"])
  for k, msg in enumerate(msgs):
    assert [f.name for f in msg.fields] == ["x", "y", "z", "intensity", "ring", "time", "label"]
    rec = pointcloud2.records(msg, "out")
    n = bag_runs["scans"][k].shape[0]
    np.testing.assert_array_equal(np.c_[rec["x"], rec["y"], rec["z"], rec["intensity"]], bag_runs["scans"][k])
    np.testing.assert_array_equal(rec["ring"], np.arange(n) % 64)
    np.testing.assert_array_equal(rec["label"], bag_runs["bin"][k])
    assert pointcloud2.stamp_ns(msg) == T0_NS + k * DT_NS


@pytest.mark.slow
def test_bag_without_poses_uses_kiss_icp(stage1_workdir, tiny_root, tmp_path, capsys):
  scans, _, _ = _scans_and_poses(tiny_root, "tiny", 6)
  path = recording_bag(str(tmp_path / "r.bag"), scans, None, "ouster")
  out = tmp_path / "out"
  rc, summary, err = _run([path, "--topic", "/points", "--checkpoint", stage1_workdir, "--out", str(out),
                           "--odometry-thin-ground"], capsys)
  assert rc == 0, err
  assert summary["poses"]["source"] == "kiss-icp" and summary["frames"] == 6
  assert kitti_io.read_poses(str(out)).shape == (6, 4, 4) and np.loadtxt(out / "stamps.txt").shape == (6,)
  assert len(os.listdir(out / "predictions")) == 6


# ----------------------------------------------------------------------------- bad bags

def _bad_bags(tmp_path, tiny_root) -> dict[str, tuple[list[str], str, str]]:
  """name -> (pipeline arguments, the path the error names, a phrase it holds)."""
  scans, poses, _ = _scans_and_poses(tiny_root, "tiny", 3)
  ts1, ts2 = _typestore(True), _typestore(False)
  cases = {}
  good = recording_bag(str(tmp_path / "good.bag"), scans, poses, "velodyne")
  cases["no topic given"] = ([good], good, "PointCloud2 topics: /points (3 messages)")
  cases["wrong topic"] = ([good, "--topic", "/velodyne_points"], good, "no topic '/velodyne_points'")
  cases["not PointCloud2"] = ([good, "--topic", "/odom"], good, "holds nav_msgs/msg/Odometry, not")
  cases["poses topic not odometry"] = ([good, "--topic", "/points", "--poses-topic", "/points"], good,
                                       "not nav_msgs/msg/Odometry")
  empty = write_bag(str(tmp_path / "empty.bag"), [])
  cases["empty ROS 1 bag"] = ([empty, "--topic", "/points"], empty, "holds no topics")
  from rosbags.rosbag2 import Writer
  empty2 = str(tmp_path / "empty2")
  with Writer(empty2, version=9) as w:
    w.add_connection("/points", pointcloud2.MSGTYPE, typestore=ts2)
  cases["topic without messages"] = ([empty2, "--topic", "/points"], empty2, "has no messages")
  data = open(good, "rb").read()
  cut = tmp_path / "cut.bag"
  cut.write_bytes(data[:len(data) // 2])
  cases["truncated ROS 1 bag"] = ([str(cut), "--topic", "/points"], str(cut), "cannot read the bag")
  mcap = recording_bag(str(tmp_path / "m"), scans, poses, "velodyne", "mcap")
  mfile = os.path.join(mcap, "m.mcap") if os.path.isfile(os.path.join(mcap, "m.mcap")) else \
      os.path.join(mcap, [n for n in os.listdir(mcap) if n.endswith(".mcap")][0])
  mdata = open(mfile, "rb").read()
  open(mfile, "wb").write(mdata[:len(mdata) * 2 // 3])
  cases["truncated MCAP"] = ([mfile, "--topic", "/points"], mfile, "cannot read the bag")
  sq = recording_bag(str(tmp_path / "sq"), scans, poses, "velodyne")
  db3 = os.path.join(sq, "sq.db3")
  os.truncate(db3, os.path.getsize(db3) // 2)
  cases["truncated sqlite3"] = ([sq, "--topic", "/points"], sq, "cannot read the bag")
  F = ts1.types["sensor_msgs/msg/PointField"]
  msg = make_cloud(ts1, scans[0], 0, "velodyne", "lidar")
  msg.fields = [F(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate("abc")]
  noxyz = write_bag(str(tmp_path / "noxyz.bag"), [("/points", T0_NS, msg)])
  cases["no x/y/z"] = ([noxyz, "--topic", "/points"], noxyz, "no field(s) x, y, z")
  short = make_cloud(ts1, scans[0], 0, "velodyne", "lidar")
  short.data = short.data[:100]
  shortb = write_bag(str(tmp_path / "short.bag"), [("/points", T0_NS, short)])
  cases["data shorter than the cloud"] = ([shortb, "--topic", "/points"], shortb, "bytes of data")
  zero = make_cloud(ts1, scans[0], 0, "velodyne", "lidar")
  zero.fields = [F(name=f.name, offset=f.offset, datatype=f.datatype, count=0 if f.name == "intensity" else 1)
                 for f in zero.fields]
  zerob = write_bag(str(tmp_path / "zero.bag"), [("/points", T0_NS, zero)])
  cases["PointField count 0"] = ([zerob, "--topic", "/points"], zerob,
                                 "field 'intensity' has PointField count 0")
  db3 = tmp_path / "lone.db3"
  db3.write_bytes(b"")
  cases["db3 without metadata"] = ([str(db3), "--topic", "/points"], str(db3), "metadata.yaml")
  cases["write-bag onto a folder input"] = ([os.path.join(tiny_root, "sequences", "00"), "--write-bag",
                                             str(tmp_path / "x.bag")], str(tmp_path / "x.bag"), "needs a bag")
  cases["write-bag onto an existing file"] = ([good, "--topic", "/points", "--write-bag", good], good,
                                              "exists already")
  return cases


def test_bad_bags_one_line_naming_the_file(tmp_path, tiny_root, capsys):
  for name, (args, named, phrase) in _bad_bags(tmp_path, tiny_root).items():
    rc, _, err = _run([*args, "--checkpoint", str(tmp_path / "no_ckpt"), "--out", str(tmp_path / "o")], capsys)
    lines = err.strip().splitlines()
    assert rc == 1 and len(lines) == 1, (name, err)
    assert lines[0].startswith(f"error: {named}:") and phrase in lines[0], (name, lines[0])


def test_an_empty_cloud_mid_recording_gives_an_empty_label_file(stage1_workdir, tiny_root, tmp_path, capsys):
  """Drivers publish empty clouds (at start-up, on a dropout): each gets an empty .label, the
  scans around it their labels, and the run goes on."""
  scans, poses, _ = _scans_and_poses(tiny_root, "tiny", 3)
  scans[1] = scans[1][:0]
  path = recording_bag(str(tmp_path / "gap.bag"), scans, poses, "velodyne")
  rc, _, err = _run([path, "--topic", "/points", "--poses-topic", "/odom", "--checkpoint", stage1_workdir,
                     "--out", str(tmp_path / "o")], capsys)
  assert rc == 0, err
  names = [f"1600000000.{k * 100000000:09d}.label" for k in range(3)]
  sizes = [np.fromfile(tmp_path / "o" / "predictions" / n, np.uint32).size for n in names]
  assert sizes == [len(p) for p in scans] and sizes[1] == 0
