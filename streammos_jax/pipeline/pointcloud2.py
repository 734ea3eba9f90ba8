"""sensor_msgs/PointCloud2 <-> numpy, as the LiDAR drivers lay the points out.

`records` reads every field at its offset, datatype, count and byte order, whatever the point
step's padding and the row step's (organised clouds, height > 1, are read row-major). `to_points`
gives the float32 [M, 4] scan of a message (M = height x width, by `formats.fields_to_xyzi`'s
field-name rules); points that are NaN or exactly (0, 0, 0), the drivers' "no return", become NaN
rows, which the Segmenter labels unknown. `with_labels` appends a uint32 `label` field
(SemanticKITTI ids) to a message's own points, for RViz and Foxglove.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.data.kitti_io import DataError
from streammos_jax.pipeline import formats

MSGTYPE = "sensor_msgs/msg/PointCloud2"
DATATYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
UINT32 = 6
LABEL_FIELD = "label"


def _dtype(msg, where: str) -> np.dtype:
  """One point as a structured dtype of itemsize point_step (the first of same-named fields)."""
  names, formats_, offsets = [], [], []
  order = ">" if msg.is_bigendian else "<"
  for f in msg.fields:
    if f.name in names:
      continue
    if f.datatype not in DATATYPES:
      raise DataError(f"{where}: field '{f.name}' has unknown PointField datatype {f.datatype}")
    base = np.dtype(order + DATATYPES[f.datatype])
    count = int(f.count)
    if count < 1:
      raise DataError(f"{where}: field '{f.name}' has PointField count {count} (a field holds at "
                      "least one value)")
    if f.offset + base.itemsize * count > msg.point_step:
      raise DataError(f"{where}: field '{f.name}' (offset {f.offset}) ends past the point step "
                      f"{msg.point_step}")
    names.append(f.name)
    formats_.append(base if count == 1 else (base, (count,)))
    offsets.append(int(f.offset))
  return np.dtype({"names": names, "formats": formats_, "offsets": offsets, "itemsize": int(msg.point_step)})


def records(msg, where: str) -> np.ndarray:
  """The message's points as a structured array [height x width] (row-major)."""
  h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
  if h * w == 0:
    return np.zeros(0, _dtype(msg, where)) if step else np.zeros(0, [("x", "f4"), ("y", "f4"), ("z", "f4")])
  if step <= 0 or row < w * step:
    raise DataError(f"{where}: point_step {step} / row_step {row} cannot hold {w} points a row")
  data = np.frombuffer(msg.data, np.uint8) if not isinstance(msg.data, np.ndarray) else msg.data
  need = (h - 1) * row + w * step
  if data.size < need:
    raise DataError(f"{where}: {h} x {w} points need {need} bytes of data, message has {data.size}")
  dtype = _dtype(msg, where)
  buf = np.ascontiguousarray(data[:need]).data
  if row == w * step:
    return np.frombuffer(buf, dtype, count=h * w)
  return np.concatenate([np.frombuffer(buf, dtype, count=w, offset=r * row) for r in range(h)])


def to_points(msg, where: str) -> tuple[np.ndarray, bool]:
  """(float32 [height x width, 4] x, y, z, remission with NaN rows for no return, whether the
  cloud has an intensity field)."""
  rec = records(msg, where)
  pts, has_intensity = formats.fields_to_xyzi(rec, where)
  xyz = pts[:, :3]
  no_return = ~np.all(np.isfinite(xyz), axis=1) | np.all(xyz == 0.0, axis=1)
  pts[no_return] = np.nan
  return pts, has_intensity


def stamp_ns(msg) -> int:
  """The header stamp in nanoseconds."""
  return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def with_labels(msg, labels_M: np.ndarray, typestore):
  """A PointCloud2 of `typestore` holding the message's points, each with its own bytes (all of its
  driver's fields) followed by a uint32 label; dense rows (row_step = width x new point_step)."""
  h, w, step, row = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
  labels = np.asarray(labels_M, np.uint32)
  if labels.shape != (h * w,):
    raise ValueError(f"{labels.shape[0]} labels for a {h} x {w} cloud")
  data = msg.data if isinstance(msg.data, np.ndarray) else np.frombuffer(msg.data, np.uint8)
  rows = np.stack([data[r * row:r * row + w * step] for r in range(h)]) if h * w else np.zeros((0, 0), np.uint8)
  points = rows.reshape(h * w, step)
  order = ">" if msg.is_bigendian else "<"
  lab_bytes = labels.astype(order + "u4").view(np.uint8).reshape(-1, 4)
  out = np.concatenate([points, lab_bytes], axis=1).reshape(-1)
  name = LABEL_FIELD if all(f.name != LABEL_FIELD for f in msg.fields) else "mos_" + LABEL_FIELD
  field_t = typestore.types["sensor_msgs/msg/PointField"]
  fields = [field_t(name=f.name, offset=int(f.offset), datatype=int(f.datatype), count=int(f.count))
            for f in msg.fields] + [field_t(name=name, offset=step, datatype=UINT32, count=1)]
  return make_cloud(typestore, msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id,
                    h, w, fields, bool(msg.is_bigendian), step + 4, out, bool(msg.is_dense))


def make_cloud(typestore, sec: int, nanosec: int, frame_id: str, height: int, width: int, fields,
               is_bigendian: bool, point_step: int, data_u8: np.ndarray, is_dense: bool,
               row_step: int | None = None, seq: int = 0):
  """A PointCloud2 of `typestore` (ROS 1 or ROS 2 kinds) from its parts."""
  types = typestore.types
  header_t = types["std_msgs/msg/Header"]
  extra = {"seq": seq} if "seq" in header_t.__dataclass_fields__ else {}
  header = header_t(stamp=types["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(nanosec)),
                    frame_id=frame_id, **extra)
  return types[MSGTYPE](header=header, height=int(height), width=int(width), fields=list(fields),
                        is_bigendian=is_bigendian, point_step=int(point_step),
                        row_step=int(row_step if row_step is not None else width * point_step),
                        data=np.ascontiguousarray(data_u8, np.uint8).reshape(-1), is_dense=is_dense)


def field(typestore, name: str, offset: int, dtype: str, count: int = 1):
  """A PointField of `typestore` for a numpy type name ('f4', 'u2', ...)."""
  code = {v: k for k, v in DATATYPES.items()}[np.dtype(dtype).str[1:]]
  return typestore.types["sensor_msgs/msg/PointField"](name=name, offset=int(offset), datatype=code,
                                                       count=int(count))

