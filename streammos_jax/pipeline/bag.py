"""A ROS bag's LiDAR topic as a sequence: ROS 1 .bag, ROS 2 folders (.db3 or .mcap), read with rosbags.

No ROS installation: `rosbags` reads and writes both kinds in pure Python, with the message
definitions the bag carries (ROS 2 bags without them are read with Humble's). `open_bag` reads the
topic once to check every message and index its stamps and sizes (errors come before the first
scan); `BagRecording.frames` reads it again for the Segmenter. Labels are named by the clouds'
header stamps (`<sec>.<nanosec>`). `BagWriter` writes PointCloud2 clouds (the labelled output).
"""
from __future__ import annotations

import collections
import dataclasses
import os
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from streammos_jax.data.frames import Frame
from streammos_jax.data.kitti_io import DataError
from streammos_jax.pipeline import bag_poses, pointcloud2

SUFFIXES = (".bag", ".db3", ".mcap")
SEQ = "bag"   # the one sequence name of a recording


def is_bag(path: str) -> bool:
  """A ROS 1 .bag, a ROS 2 .db3 / .mcap file or a ROS 2 bag folder (metadata.yaml)."""
  return (os.path.isfile(path) and os.path.splitext(path)[1].lower() in SUFFIXES) or \
      os.path.isfile(os.path.join(path, "metadata.yaml"))


def _reader_path(path: str) -> Path:
  p = Path(path)
  if p.suffix.lower() in (".db3", ".mcap") and p.is_file():
    if not (p.parent / "metadata.yaml").is_file():
      raise DataError(f"{path}: a ROS 2 {p.suffix} file is read with its bag folder's metadata.yaml, "
                      f"and {p.parent} has none")
    return p.parent
  return p


def _one_line(e: Exception) -> str:
  text = " ".join(str(e).split())
  return f"{type(e).__name__}: {text}" if text else type(e).__name__


class _Bag:
  """An open AnyReader whose every failure is a one-line DataError naming the bag."""

  def __init__(self, path: str):
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    self.path = path
    try:
      self.reader = AnyReader([_reader_path(path)], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
      self.reader.open()
    except DataError:
      raise
    except Exception as e:  # rosbags' reader errors, sqlite3 / mcap / OS errors of a damaged file
      raise DataError(f"{path}: cannot read the bag ({_one_line(e)})") from None

  def __enter__(self) -> "_Bag":
    return self

  def __exit__(self, *exc) -> None:
    try:
      self.reader.close()
    except Exception:
      pass

  @property
  def storage(self) -> str:
    """'ros1', or the ROS 2 storage plugin ('sqlite3' or 'mcap') of metadata.yaml."""
    if not self.reader.is2:
      return "ros1"
    with open(_reader_path(self.path) / "metadata.yaml") as f:
      return "mcap" if "storage_identifier: mcap" in f.read() else "sqlite3"

  def topics(self) -> dict[str, tuple[str, int]]:
    """topic -> (message type, message count)."""
    out: dict[str, list] = {}
    for c in self.reader.connections:
      typ, n = out.get(c.topic, (c.msgtype, 0))
      out[c.topic] = (typ, n + int(c.msgcount))
    return out

  def messages(self, topics: list[str]) -> Iterator[tuple[str, int, object]]:
    """(topic, log time ns, message) of the topics, in time order."""
    conns = [c for c in self.reader.connections if c.topic in topics]
    try:
      for conn, t, raw in self.reader.messages(connections=conns):
        yield conn.topic, t, self.reader.deserialize(raw, conn.msgtype)
    except Exception as e:
      raise DataError(f"{self.path}: cannot read the bag's messages ({_one_line(e)})") from None


def _topic_list(topics: dict[str, tuple[str, int]]) -> str:
  clouds = [f"{t} ({n} messages)" for t, (m, n) in sorted(topics.items()) if m == pointcloud2.MSGTYPE]
  other = [f"{t} ({m}, {n})" for t, (m, n) in sorted(topics.items()) if m != pointcloud2.MSGTYPE]
  return (f"PointCloud2 topics: {', '.join(clouds) or 'none'}"
          + (f"; other topics: {', '.join(other)}" if other else ""))


@dataclasses.dataclass
class BagRecording:
  """What `open_bag` found: the cloud topic's messages, indexed."""
  path: str
  topic: str
  storage: str                    # 'ros1', 'sqlite3' or 'mcap'
  stamps_ns: list[int]            # header stamps, in the bag's order
  log_ns: list[int]               # the bag's own (receive) times
  frame_ids: list[str]
  names: list[str]                # output file stems, from the stamps
  sizes: list[int]                # height x width of each cloud
  num_points: list[int]           # points with a return (finite, not 0, 0, 0)
  has_intensity: bool
  poses_topic: str | None
  warn: Callable[[str], None] = print
  label_files: dict = dataclasses.field(default_factory=dict)   # bags carry no labels
  static_ext: str = ".pcd"        # format of --write-static scans
  calib_path: str | None = None   # the clouds are in the LiDAR frame: OUT/calib.txt gets Tr = I

  @property
  def scan_dir(self) -> str:
    return f"{self.path} {self.topic}"

  @property
  def format(self) -> str:
    return f"{self.storage} bag"

  @property
  def poses_origin(self) -> str | None:
    return f"{self.path} {self.poses_topic}" if self.poses_topic else None

  def missing_poses(self) -> DataError:
    return DataError(f"{self.path}: --poses file needs --poses-topic (an Odometry or tf topic of the bag)")

  def __len__(self) -> int:
    return len(self.stamps_ns)

  def _clouds(self) -> Iterator[tuple[int, object]]:
    with _Bag(self.path) as bag:
      k = -1
      for k, (_, _, msg) in enumerate(bag.messages([self.topic])):
        if k >= len(self.stamps_ns) or pointcloud2.stamp_ns(msg) != self.stamps_ns[k]:
          raise DataError(f"{self.path}: {self.topic} changed while it was read")
        yield k, msg
    if k + 1 != len(self.stamps_ns):
      raise DataError(f"{self.path}: {self.topic} ended after {k + 1} of {len(self.stamps_ns)} messages")

  def scans(self) -> Iterator[np.ndarray]:
    """float32 [M, 4] of every cloud, in order (NaN rows for no return)."""
    for k, msg in self._clouds():
      yield pointcloud2.to_points(msg, f"{self.path}: {self.topic} message {k}")[0]

  def sample(self, picks: list[int]) -> list[np.ndarray]:
    """The scans at positions `picks` (one pass over the bag)."""
    want, got = set(picks), {}
    if want:
      for k, msg in self._clouds():   # only the picked clouds are decoded; stops after the last
        if k in want:
          got[k] = pointcloud2.to_points(msg, f"{self.path}: {self.topic} message {k}")[0]
          if len(got) == len(want):
            break
    return [got[k] for k in picks]

  def frames(self, poses_Sx4x4: np.ndarray, keep_messages: dict | None = None) -> Iterator[Frame]:
    """The clouds as Frames (sequence SEQ, names from the stamps); with `keep_messages`, each
    message is also put there under its frame number (for --write-bag)."""
    poses = np.asarray(poses_Sx4x4, np.float64)
    if poses.shape != (len(self), 4, 4):
      raise DataError(f"{self.path}: {poses.shape[0]} poses for {len(self)} clouds")

    def frames() -> Iterator[Frame]:
      for k, msg in self._clouds():
        pts, _ = pointcloud2.to_points(msg, f"{self.path}: {self.topic} message {k}")
        if keep_messages is not None:
          keep_messages[k] = msg
        yield Frame(SEQ, k, pts, poses[k].copy(), None, self.names[k])
    return frames()

  def tr_4x4(self) -> np.ndarray:
    return np.eye(4)

  def given_poses(self) -> np.ndarray | None:
    """LiDAR poses [S, 4, 4] at the clouds' stamps from --poses-topic, or None without one."""
    if not self.poses_topic:
      return None
    where = f"{self.path}: {self.poses_topic}"
    tree, odom = bag_poses.TfTree(), []
    with _Bag(self.path) as bag:
      topics = bag.topics()
      typ = topics[self.poses_topic][0]
      statics = [t for t, (m, _) in topics.items() if m == bag_poses.TF and t.endswith("tf_static")]
      for topic, _, msg in bag.messages(sorted({self.poses_topic, *statics})):
        if topic in statics and topic != self.poses_topic:
          tree.add_message(msg, static=True)
        elif typ == bag_poses.TF:
          tree.add_message(msg, static=topic.endswith("tf_static"))
        else:
          odom.append(msg)
    if typ == bag_poses.TF:
      return bag_poses.tf_poses(tree, self.frame_ids, self.stamps_ns, where)
    return bag_poses.odometry_poses(odom, tree, self.frame_ids, self.stamps_ns, where, self.warn)


def open_bag(path: str, topic: str | None, poses_topic: str | None = None,
             warn: Callable[[str], None] = print) -> BagRecording:
  """Opens a bag, checks `topic` (listing the bag's topics when it is missing or wrong) and every
  one of its messages; one-line DataError on bad input."""
  if not os.path.exists(path):
    raise DataError(f"{path}: no such bag")
  with _Bag(path) as bag:
    topics = bag.topics()
    if not topics:
      raise DataError(f"{path}: the bag holds no topics (empty bag)")
    if not topic:
      raise DataError(f"{path}: give the LiDAR topic with --topic; {_topic_list(topics)}")
    if topic not in topics:
      raise DataError(f"{path}: no topic '{topic}'; {_topic_list(topics)}")
    if topics[topic][0] != pointcloud2.MSGTYPE:
      raise DataError(f"{path}: topic '{topic}' holds {topics[topic][0]}, not {pointcloud2.MSGTYPE}; "
                      f"{_topic_list(topics)}")
    if poses_topic:
      if poses_topic not in topics:
        raise DataError(f"{path}: no poses topic '{poses_topic}'; {_topic_list(topics)}")
      if topics[poses_topic][0] not in (bag_poses.ODOMETRY, bag_poses.TF):
        raise DataError(f"{path}: poses topic '{poses_topic}' holds {topics[poses_topic][0]}, not "
                        f"{bag_poses.ODOMETRY} or {bag_poses.TF}")
    stamps, logs, frames, sizes, counts, intensity = [], [], [], [], [], []
    for k, (_, t, msg) in enumerate(bag.messages([topic])):
      pts, has_i = pointcloud2.to_points(msg, f"{path}: {topic} message {k}")
      stamps.append(pointcloud2.stamp_ns(msg))
      logs.append(int(t))
      frames.append(str(msg.header.frame_id))
      sizes.append(int(pts.shape[0]))
      counts.append(int(np.isfinite(pts[:, 0]).sum()))
      intensity.append(has_i)
    storage = bag.storage
  if not stamps:
    raise DataError(f"{path}: topic '{topic}' has no messages")
  if max(counts) == 0:
    raise DataError(f"{path}: topic '{topic}' holds no points with a return")
  return BagRecording(path, topic, storage, stamps, logs, frames, _stamp_names(stamps), sizes, counts,
                      all(intensity), poses_topic, warn)


def _stamp_names(stamps_ns: list[int]) -> list[str]:
  """'<sec>.<nanosec>' per stamp; a repeated stamp gets '_<k>' (its position) appended."""
  seen = collections.Counter(stamps_ns)
  return [f"{t // 1_000_000_000}.{t % 1_000_000_000:09d}" + (f"_{k}" if seen[t] > 1 else "")
          for k, t in enumerate(stamps_ns)]


class BagWriter:
  """Writes messages to a new bag: PATH.bag is ROS 1; any other PATH is a ROS 2 bag folder
  (`storage` 'sqlite3' or 'mcap')."""

  def __init__(self, path: str, storage: str = "sqlite3"):
    from rosbags.typesys import Stores, get_typestore
    self.path, self.ros1 = path, path.lower().endswith(".bag")
    if os.path.exists(path):
      raise DataError(f"{path}: exists already; the bag writer does not overwrite")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    if self.ros1:
      from rosbags.rosbag1 import Writer
      self.typestore = get_typestore(Stores.ROS1_NOETIC)
      self.writer = Writer(path)
    else:
      from rosbags.rosbag2 import StoragePlugin, Writer
      self.typestore = get_typestore(Stores.ROS2_HUMBLE)
      plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
      self.writer = Writer(path, version=9, storage_plugin=plugin)
    self.writer.open()
    self.connections: dict[str, object] = {}

  def write(self, topic: str, t_ns: int, msg, msgtype: str | None = None) -> None:
    msgtype = msgtype or msg.__msgtype__
    if topic not in self.connections:
      self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore)
    data = (self.typestore.serialize_ros1(msg, msgtype) if self.ros1
            else self.typestore.serialize_cdr(msg, msgtype))
    self.writer.write(self.connections[topic], int(t_ns), data)

  def close(self) -> None:
    self.writer.close()

  def __enter__(self) -> "BagWriter":
    return self

  def __exit__(self, *exc) -> None:
    self.close()
