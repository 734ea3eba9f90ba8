"""Scan files: KITTI .bin, .pcd (ascii / binary) and .ply (ascii / binary) read as float32 [N, 4].

Hand-written readers (no extra dependency). Column 3 is the remission in [0, 1]: the first field
named intensity / remission / reflectivity / reflectance / i; 8- and 16-bit integer fields are
divided by 255 / 65535 and float fields whose maximum exceeds 1.5 by 255 (a 0-255 scale), then
clipped to [0, 1]. A file without such a field gets zeros (`ScanInfo.has_intensity` False).
Bad files raise `kitti_io.DataError`, one line starting with the path.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.data.kitti_io import DataError

EXTENSIONS = (".bin", ".pcd", ".ply")
INTENSITY_NAMES = ("intensity", "remission", "reflectivity", "reflectance", "i")
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4",
              ("I", 8): "i8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@dataclasses.dataclass
class ScanInfo:
  """What a header says: point count, encoding, and whether an intensity field exists."""
  num_points: int
  encoding: str            # 'bin', 'ascii', 'binary', 'binary_little_endian', ...
  has_intensity: bool


@dataclasses.dataclass
class _Layout:
  info: ScanInfo
  dtype: np.dtype          # one record (binary) or the column order (ascii)
  data_offset: int         # byte offset of the data
  skip_records: int = 0    # ply: ascii lines of earlier elements to skip


def _err(path: str, msg: str) -> DataError:
  return DataError(f"{path}: {msg}")


def read_header(path: str) -> ScanInfo:
  """Parses only the header (and checks the size of binary data): fast validation of a file."""
  return _layout(path).info


def read_points(path: str) -> tuple[np.ndarray, ScanInfo]:
  """(float32 [N, 4] x, y, z, remission, header info) of one scan file."""
  lay = _layout(path)
  if lay.info.encoding == "bin":
    return kitti_io.read_scan(path), lay.info
  if lay.info.encoding == "ascii":
    rec = _read_ascii(path, lay)
  else:
    rec = np.fromfile(path, dtype=lay.dtype, count=lay.info.num_points, offset=lay.data_offset)
  return _to_xyzi(rec, lay.info, path), lay.info


def _layout(path: str) -> _Layout:
  if not os.path.isfile(path):
    raise _err(path, "missing scan file")
  ext = os.path.splitext(path)[1].lower()
  if ext == ".bin":
    size = os.path.getsize(path)
    if size % 16:
      raise _err(path, f"size {size} bytes is not a multiple of 16 (4 float32 per point)")
    return _Layout(ScanInfo(size // 16, "bin", True), np.dtype("f4"), 0)
  if ext == ".pcd":
    return _pcd_layout(path)
  if ext == ".ply":
    return _ply_layout(path)
  raise _err(path, f"unsupported scan format '{ext}' (expected one of {', '.join(EXTENSIONS)})")


def _header_lines(path: str, end_token: str, max_lines: int = 200):
  """Yields (decoded line, byte offset after it) of a text header, up to the end token's line."""
  with open(path, "rb") as f:
    offset = 0
    for _ in range(max_lines):
      raw = f.readline()
      if not raw:
        break
      offset += len(raw)
      try:
        line = raw.decode("ascii").strip()
      except UnicodeDecodeError:
        raise _err(path, "header is not text (corrupt file?)") from None
      yield line, offset
      if line.split(" ")[0] == end_token:
        return
  raise _err(path, f"no '{end_token}' line in the header (truncated or not this format)")


def _check_size(path: str, info: ScanInfo, dtype: np.dtype, offset: int) -> None:
  if info.encoding == "ascii":
    return
  need = offset + info.num_points * dtype.itemsize
  have = os.path.getsize(path)
  if have < need:
    raise _err(path, f"truncated: {info.num_points} points need {need} bytes, file has {have}")


def _field_dtype(names: list[str], types: list[str], counts: list[int], endian: str) -> np.dtype:
  fields = []
  for k, (name, t, c) in enumerate(zip(names, types, counts)):
    name = name if name != "_" and name not in [f[0] for f in fields] else f"_pad{k}"
    fields.append((name, endian + t) if c == 1 else (name, endian + t, (c,)))
  return np.dtype(fields)


def _pcd_layout(path: str) -> _Layout:
  head: dict[str, list[str]] = {}
  offset = 0
  for line, offset in _header_lines(path, "DATA"):
    if line and not line.startswith("#"):
      key, *vals = line.split()
      head[key.upper()] = vals
  try:
    names = head["FIELDS"]
    sizes = [int(s) for s in head["SIZE"]]
    types = [t.upper() for t in head["TYPE"]]
    counts = [int(c) for c in head.get("COUNT", ["1"] * len(names))]
    n = int(head["POINTS"][0]) if "POINTS" in head else int(head["WIDTH"][0]) * int(head["HEIGHT"][0])
    encoding = head["DATA"][0].lower()
  except (KeyError, IndexError, ValueError):
    raise _err(path, "PCD header lacks FIELDS / SIZE / TYPE / POINTS / DATA or has a bad value") from None
  if not len(names) == len(sizes) == len(types) == len(counts):
    raise _err(path, "PCD header: FIELDS, SIZE, TYPE and COUNT differ in length")
  if encoding == "binary_compressed":
    raise _err(path, "binary_compressed PCD is not supported (save as binary or ascii)")
  if encoding not in ("ascii", "binary"):
    raise _err(path, f"unknown PCD DATA encoding '{encoding}'")
  try:
    np_types = [_PCD_TYPES[(t, s)] for t, s in zip(types, sizes)]
  except KeyError:
    raise _err(path, f"unsupported PCD field type/size in TYPE {types} SIZE {sizes}") from None
  dtype = _field_dtype(names, np_types, counts, "<")
  info = ScanInfo(n, encoding, _intensity_name(dtype.names) is not None)
  _require_xyz(path, dtype)
  _check_size(path, info, dtype, offset)
  return _Layout(info, dtype, offset)


def _ply_layout(path: str) -> _Layout:
  lines = list(_header_lines(path, "end_header"))
  if not lines or lines[0][0] != "ply":
    raise _err(path, "not a PLY file (first line is not 'ply')")
  encoding, elements = None, []   # elements: [name, count, [(prop name, type)]]
  for line, _ in lines[1:]:
    tok = line.split()
    if not tok or tok[0] in ("comment", "obj_info", "end_header"):
      continue
    try:
      if tok[0] == "format":
        encoding = tok[1]
      elif tok[0] == "element":
        elements.append([tok[1], int(tok[2]), []])
      elif tok[0] == "property":
        if tok[1] == "list":
          elements[-1][2].append((tok[4], None))
        else:
          elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]]))
    except (IndexError, ValueError, KeyError):
      raise _err(path, f"bad PLY header line '{line}'") from None
  if encoding not in ("ascii", "binary_little_endian", "binary_big_endian"):
    raise _err(path, f"unknown PLY format '{encoding}'")
  endian = ">" if encoding == "binary_big_endian" else "<"
  offset, skip = lines[-1][1], 0
  for name, count, props in elements:
    if any(t is None for _, t in props):
      if name == "vertex" or encoding != "ascii":
        raise _err(path, f"PLY element '{name}' has list properties before or in 'vertex' (unsupported)")
    if name == "vertex":
      dtype = _field_dtype([p for p, _ in props], [t for _, t in props], [1] * len(props), endian)
      info = ScanInfo(count, encoding, _intensity_name(dtype.names) is not None)
      _require_xyz(path, dtype)
      _check_size(path, info, dtype, offset)
      return _Layout(info, dtype, offset, skip)
    skip += count
    if encoding != "ascii":
      offset += count * _field_dtype([p for p, _ in props], [t for _, t in props], [1] * len(props),
                                     endian).itemsize
  raise _err(path, "PLY file has no 'vertex' element")


def _require_xyz(path: str, dtype: np.dtype) -> None:
  missing = [c for c in "xyz" if c not in dtype.names]
  if missing:
    raise _err(path, f"no field(s) {', '.join(missing)} (fields: {', '.join(dtype.names)})")


def _intensity_name(names) -> str | None:
  lower = {n.lower(): n for n in names}
  return next((lower[k] for k in INTENSITY_NAMES if k in lower), None)


def _read_ascii(path: str, lay: _Layout) -> np.ndarray:
  n, width = lay.info.num_points, sum(int(np.prod(lay.dtype[k].shape or (1,))) for k in lay.dtype.names)
  with open(path, "rb") as f:
    f.seek(lay.data_offset)
    for _ in range(lay.skip_records):
      f.readline()
    text = f.read()
  lines = text.split(b"\n", n)[:n]  # elements after the vertices (PLY faces) are ignored
  try:
    values = np.array(b" ".join(lines).split(), dtype=np.float64)
  except ValueError:
    raise _err(path, "non-numeric value in the ASCII point data") from None
  if values.size != n * width:
    raise _err(path, f"ASCII data holds {values.size} values, header promises {n} points x {width}")
  flat = np.dtype([(k, "f8", lay.dtype[k].shape) for k in lay.dtype.names])
  return values.reshape(n, width).view(flat).reshape(n).astype(
      np.dtype([(k, lay.dtype[k].base, lay.dtype[k].shape) for k in lay.dtype.names]))


def _to_xyzi(rec: np.ndarray, info: ScanInfo, path: str) -> np.ndarray:
  if rec.shape[0] != info.num_points:
    raise _err(path, f"holds {rec.shape[0]} points, header promises {info.num_points}")
  out = np.zeros((rec.shape[0], 4), np.float32)
  for k, c in enumerate("xyz"):
    out[:, k] = rec[c]
  name = _intensity_name(rec.dtype.names)
  if name is not None:
    out[:, 3] = scale_intensity(rec[name].reshape(rec.shape[0], -1)[:, 0])
  return out


def scale_intensity(values_N: np.ndarray) -> np.ndarray:
  """Remission in [0, 1] from an intensity column of any type (see the module docstring)."""
  v = values_N.astype(np.float32)
  if values_N.dtype.kind in "iu" and values_N.dtype.itemsize <= 2:
    v /= 255.0 if values_N.dtype.itemsize == 1 else 65535.0
  elif v.size and np.nanmax(v) > 1.5:
    v /= 255.0
  return np.clip(v, 0.0, 1.0)


# ----------------------------------------------------------------------------- writers

def write_points(path: str, points_Nx4: np.ndarray, encoding: str = "binary") -> None:
  """Writes float32 [N, 4] as .bin, .pcd (encoding ascii|binary) or .ply (ascii|binary)."""
  pts = np.ascontiguousarray(points_Nx4, np.float32)
  ext = os.path.splitext(path)[1].lower()
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  if ext == ".bin":
    kitti_io.write_scan(path, pts)
    return
  if encoding not in ("ascii", "binary"):
    raise ValueError(f"encoding must be 'ascii' or 'binary', got {encoding!r}")
  n = pts.shape[0]
  if ext == ".pcd":
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\n"
              f"SIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\n"
              f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {encoding}\n")
  elif ext == ".ply":
    fmt = "ascii" if encoding == "ascii" else "binary_little_endian"
    header = (f"ply\nformat {fmt} 1.0\ncomment streammos-jax\nelement vertex {n}\nproperty float x\n"
              "property float y\nproperty float z\nproperty float intensity\nend_header\n")
  else:
    raise _err(path, f"unsupported scan format '{ext}'")
  with open(path, "wb") as f:
    f.write(header.encode("ascii"))
    if encoding == "binary":
      f.write(pts.astype("<f4").tobytes())
    else:
      np.savetxt(f, pts, fmt="%.9g")
