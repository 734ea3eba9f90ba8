"""LiDAR poses from a bag's own odometry: nav_msgs/Odometry or tf2_msgs/TFMessage, at the clouds' stamps.

An Odometry topic gives the pose of its child frame in its header frame; when the clouds are in
another frame, the static transform from the child frame to the cloud frame (a tf_static topic of
the bag) is appended. A tf topic gives a tree: the cloud frame's pose in the tree's root is the
chain of transforms from the root down, each taken at the cloud's stamp (static ones as they are).
Between two stamps a transform is interpolated (translation linearly, rotation by slerp); at a
stamp it is that message's own; clouds up to `TOLERANCE_NS` outside a track take its end.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.data.kitti_io import DataError

ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
TOLERANCE_NS = 50_000_000   # 50 ms


def quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
  """3x3 rotation of a (normalised) quaternion."""
  q = np.array([w, x, y, z], np.float64)
  q /= np.linalg.norm(q)
  w, x, y, z = q
  return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quat(r_3x3: np.ndarray) -> tuple[float, float, float, float]:
  """(x, y, z, w) of a rotation matrix (Shepperd's method)."""
  m = np.asarray(r_3x3, np.float64)
  t = np.trace(m)
  if t > 0:
    s = 2.0 * np.sqrt(t + 1.0)
    q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
  else:
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
    q = [0.0] * 4
    q[i] = 0.25 * s
    q[j] = (m[j, i] + m[i, j]) / s
    q[k] = (m[k, i] + m[i, k]) / s
    q[3] = (m[k, j] - m[j, k]) / s
  return tuple(float(v) for v in q)


def transform_matrix(translation, rotation) -> np.ndarray:
  """4x4 of a geometry_msgs translation (x, y, z) and quaternion rotation (x, y, z, w)."""
  m = np.eye(4)
  m[:3, :3] = quat_to_matrix(rotation.x, rotation.y, rotation.z, rotation.w)
  m[:3, 3] = [translation.x, translation.y, translation.z]
  return m


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
  q0, q1 = q0 / np.linalg.norm(q0), q1 / np.linalg.norm(q1)
  d = float(np.dot(q0, q1))
  if d < 0:
    q1, d = -q1, -d
  if d > 0.9995:
    q = q0 + a * (q1 - q0)
    return q / np.linalg.norm(q)
  th = np.arccos(d)
  return (np.sin((1 - a) * th) * q0 + np.sin(a * th) * q1) / np.sin(th)


@dataclasses.dataclass
class Track:
  """One transform over time: stamps (ns, increasing) and 4x4 matrices."""
  stamps_ns: np.ndarray
  matrices_Kx4x4: np.ndarray

  @classmethod
  def from_samples(cls, samples: list[tuple[int, np.ndarray]]) -> "Track":
    samples = sorted(samples, key=lambda s: s[0])
    return cls(np.array([s for s, _ in samples], np.int64), np.stack([m for _, m in samples]))

  def at(self, t_ns: int, where: str) -> np.ndarray:
    """The transform at t (the sample itself at a sample's stamp)."""
    s = self.stamps_ns
    if t_ns < s[0] - TOLERANCE_NS or t_ns > s[-1] + TOLERANCE_NS:
      raise DataError(f"{where}: no pose at {t_ns * 1e-9:.3f} s (poses span {s[0] * 1e-9:.3f} - "
                      f"{s[-1] * 1e-9:.3f} s); use --poses kiss-icp")
    i = int(np.searchsorted(s, t_ns, side="left"))
    if i < len(s) and s[i] == t_ns:
      return self.matrices_Kx4x4[i].copy()
    if i == 0 or i == len(s):
      return self.matrices_Kx4x4[min(i, len(s) - 1)].copy()
    a = (t_ns - s[i - 1]) / float(s[i] - s[i - 1])
    m0, m1 = self.matrices_Kx4x4[i - 1], self.matrices_Kx4x4[i]
    out = np.eye(4)
    out[:3, 3] = (1 - a) * m0[:3, 3] + a * m1[:3, 3]
    q0, q1 = np.array(matrix_to_quat(m0[:3, :3])), np.array(matrix_to_quat(m1[:3, :3]))
    out[:3, :3] = quat_to_matrix(*_slerp(q0, q1, a))
    return out


class TfTree:
  """Transforms parent -> child, dynamic (a Track per edge) and static; one parent per frame."""

  def __init__(self):
    self.dynamic: dict[str, list[tuple[int, np.ndarray]]] = {}
    self.static: dict[str, np.ndarray] = {}
    self.parent: dict[str, str] = {}

  def add(self, parent: str, child: str, t_ns: int, m_4x4: np.ndarray, static: bool) -> None:
    parent, child = parent.lstrip("/"), child.lstrip("/")
    self.parent.setdefault(child, parent)
    if static:
      self.static[child] = m_4x4
    else:
      self.dynamic.setdefault(child, []).append((t_ns, m_4x4))

  def add_message(self, msg, static: bool) -> None:
    for tr in msg.transforms:
      t = int(tr.header.stamp.sec) * 1_000_000_000 + int(tr.header.stamp.nanosec)
      self.add(tr.header.frame_id, tr.child_frame_id, t,
               transform_matrix(tr.transform.translation, tr.transform.rotation), static)

  def frames(self) -> list[str]:
    return sorted(set(self.parent) | set(self.parent.values()))

  def chain(self, frame: str, stop: str | None = None) -> list[str]:
    """Frames from `frame` up to the root (or to `stop`), `frame` first."""
    out, f = [frame.lstrip("/")], frame.lstrip("/")
    while f in self.parent and f != stop:
      f = self.parent[f]
      if f in out:
        break
      out.append(f)
    return out

  def pose(self, frame: str, t_ns: int, where: str, base: str | None = None) -> np.ndarray:
    """T_base_frame at t (base: the root of the frame's tree)."""
    chain = self.chain(frame, stop=base)
    if base is not None and chain[-1] != base.lstrip("/"):
      raise DataError(f"{where}: no transform from '{base}' to '{frame}' in the bag's tf "
                      f"(frames: {', '.join(self.frames()) or 'none'})")
    m = np.eye(4)
    tracks = {}
    for child in chain[:-1]:
      if child in self.static:
        edge = self.static[child]
      else:
        if child not in tracks:
          tracks[child] = Track.from_samples(self.dynamic[child])
        edge = tracks[child].at(t_ns, where)
      m = edge @ m
    return m


def odometry_poses(odom_msgs, tree: TfTree, cloud_frames: list[str], stamps_ns: list[int],
                   where: str, warn) -> np.ndarray:
  """LiDAR poses [S, 4, 4] of the clouds from Odometry messages (+ the static extrinsic)."""
  samples, child = [], None
  for msg in odom_msgs:
    t = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
    p = msg.pose.pose
    samples.append((t, transform_matrix(p.position, p.orientation)))
    child = child or msg.child_frame_id.lstrip("/")
  if not samples:
    raise DataError(f"{where}: the poses topic has no messages")
  track = Track.from_samples(samples)
  out, warned = [], set()
  for frame, t in zip(cloud_frames, stamps_ns):
    pose = track.at(t, where)
    frame = frame.lstrip("/")
    if child and frame and frame != child:
      try:
        pose = pose @ tree.pose(frame, t, where, base=child)
      except DataError:
        if frame not in warned:
          warned.add(frame)
          warn(f"warning: {where}: odometry is of frame '{child}', the clouds are in '{frame}', and the bag "
               f"has no static transform between them; using the odometry pose as the LiDAR pose")
    out.append(pose)
  return np.stack(out)


def tf_poses(tree: TfTree, cloud_frames: list[str], stamps_ns: list[int], where: str) -> np.ndarray:
  """LiDAR poses [S, 4, 4] of the clouds in the root of their tf tree."""
  out = []
  for frame, t in zip(cloud_frames, stamps_ns):
    if frame.lstrip("/") not in tree.parent:
      raise DataError(f"{where}: the clouds' frame '{frame}' is not in the bag's tf "
                      f"(frames: {', '.join(tree.frames()) or 'none'})")
    out.append(tree.pose(frame, t, where))
  return np.stack(out)
