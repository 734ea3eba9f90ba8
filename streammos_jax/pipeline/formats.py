"""Scan files: KITTI .bin, .pcd (through pypcd4) and .ply (through plyfile) read as float32 [N, 4].

PCD: ascii, binary and binary_compressed (the form PCL and most mapping software write). PLY:
ascii, binary_little_endian and binary_big_endian, any elements before or after 'vertex'.
Column 3 is the remission in [0, 1], taken from a field by the rules of `fields_to_xyzi` (shared
with ROS PointCloud2 messages, `pipeline.pointcloud2`). Bad files raise `kitti_io.DataError`,
one line starting with the path.
"""
from __future__ import annotations

import dataclasses
import os
import struct

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.data.kitti_io import DataError

EXTENSIONS = (".bin", ".pcd", ".ply")
INTENSITY_NAMES = ("intensity", "remission", "reflectivity", "reflectance", "i")
PCD_ENCODINGS = ("ascii", "binary", "binary_compressed")
PLY_ENCODINGS = ("ascii", "binary", "binary_big_endian")   # binary = binary_little_endian


@dataclasses.dataclass
class ScanInfo:
  """What a header says: point count, encoding, and whether an intensity field exists."""
  num_points: int
  encoding: str            # 'bin', 'ascii', 'binary', 'binary_compressed', 'binary_little_endian', ...
  has_intensity: bool


def _err(path: str, msg: str) -> DataError:
  return DataError(f"{path}: {msg}")


def _one_line(e: Exception) -> str:
  text = " ".join(str(e).split())
  return f"{type(e).__name__}: {text}" if text else type(e).__name__


def read_header(path: str) -> ScanInfo:
  """Parses only the header (and checks the size of binary data): fast validation of a file."""
  ext = _ext(path)
  if ext == ".bin":
    size = os.path.getsize(path)
    if size % 16:
      raise _err(path, f"size {size} bytes is not a multiple of 16 (4 float32 per point)")
    return ScanInfo(size // 16, "bin", True)
  if ext == ".pcd":
    return _pcd_header(path)[0]
  return _ply_vertex(path, mmap=True)[1]


def read_points(path: str) -> tuple[np.ndarray, ScanInfo]:
  """(float32 [N, 4] x, y, z, remission, header info) of one scan file."""
  ext = _ext(path)
  if ext == ".bin":
    return kitti_io.read_scan(path), read_header(path)
  if ext == ".pcd":
    rec, info = _pcd_records(path)
  else:
    rec, info = _ply_vertex(path, mmap=False)
  if rec.shape[0] != info.num_points:
    raise _err(path, f"holds {rec.shape[0]} points, header promises {info.num_points}")
  points, _ = fields_to_xyzi(rec, path)
  return points, info


def _ext(path: str) -> str:
  if not os.path.isfile(path):
    raise _err(path, "missing scan file")
  ext = os.path.splitext(path)[1].lower()
  if ext not in EXTENSIONS:
    raise _err(path, f"unsupported scan format '{ext}' (expected one of {', '.join(EXTENSIONS)})")
  return ext


# ----------------------------------------------------------------------------- fields

def intensity_name(names) -> str | None:
  """The first field named as in INTENSITY_NAMES (case-insensitive), or None."""
  lower = {n.lower(): n for n in names}
  return next((lower[k] for k in INTENSITY_NAMES if k in lower), None)


def require_xyz(path: str, names) -> None:
  missing = [c for c in "xyz" if c not in names]
  if missing:
    raise _err(path, f"no field(s) {', '.join(missing)} (fields: {', '.join(names)})")


def fields_to_xyzi(rec: np.ndarray, path: str) -> tuple[np.ndarray, bool]:
  """(float32 [N, 4] x, y, z, remission, whether an intensity field was found) of a structured
  array; the remission is `scale_intensity` of the first INTENSITY_NAMES field, else 0."""
  names = rec.dtype.names or ()
  require_xyz(path, names)
  out = np.zeros((rec.shape[0], 4), np.float32)
  for k, c in enumerate("xyz"):
    out[:, k] = rec[c]
  name = intensity_name(names)
  if name is not None:
    column = np.asarray(rec[name])
    out[:, 3] = scale_intensity(column if column.ndim == 1 else column[:, 0])   # count > 1: the first
  return out, name is not None


def scale_intensity(values_N: np.ndarray) -> np.ndarray:
  """Remission in [0, 1] from an intensity column of any type: 8- and 16-bit integers are divided
  by 255 / 65535, other columns whose maximum exceeds 1.5 by 255 (a 0-255 scale); then clipped."""
  v = values_N.astype(np.float32)
  if values_N.dtype.kind in "iu" and values_N.dtype.itemsize <= 2:
    v /= 255.0 if values_N.dtype.itemsize == 1 else 65535.0
  elif v.size and np.nanmax(v) > 1.5:
    v /= 255.0
  return np.clip(v, 0.0, 1.0)


# ----------------------------------------------------------------------------- PCD (pypcd4)

def _pcd_header(path: str):
  """(ScanInfo, pypcd4 MetaData, byte offset of the data, completed header lines); checks the
  data's size."""
  from pypcd4.pypcd4 import MetaData
  lines, offset = [], 0
  with open(path, "rb") as f:
    while True:
      raw = f.readline()
      if not raw:
        raise _err(path, "no 'DATA' line in the PCD header (truncated or not a PCD file)")
      offset += len(raw)
      try:
        line = raw.decode("ascii").strip()
      except UnicodeDecodeError:
        raise _err(path, "header is not text (corrupt or not a PCD file)") from None
      if line and not line.startswith("#"):
        lines.append(line)
      if line.upper().startswith("DATA") or len(lines) > 16:
        break
    head = f.read(8)
  lines = _complete_pcd_header(lines)
  try:
    meta = MetaData.parse_header(lines)
  except Exception as e:  # pydantic's ValidationError spans lines
    first = getattr(e, "errors", lambda: [])()
    what = (f"{'.'.join(map(str, first[0]['loc']))}: {first[0]['msg']}" if first else _one_line(e))
    raise _err(path, f"bad PCD header ({what})") from None
  if not len(meta.fields) == len(meta.size) == len(meta.type) == len(meta.count):
    raise _err(path, "PCD header: FIELDS, SIZE, TYPE and COUNT differ in length")
  try:
    dtype = meta.build_dtype()
  except KeyError:
    raise _err(path, f"unsupported PCD field type/size in TYPE {list(meta.type)} SIZE {list(meta.size)}") from None
  require_xyz(path, meta.fields)
  encoding = meta.data.value
  if encoding not in PCD_ENCODINGS:
    raise _err(path, f"unknown PCD DATA encoding '{encoding}'")
  have = os.path.getsize(path)
  if encoding == "binary":
    need = offset + meta.points * dtype.itemsize
    if have < need:
      raise _err(path, f"truncated: {meta.points} points need {need} bytes, file has {have}")
  elif encoding == "binary_compressed" and meta.points:
    if len(head) < 8:
      raise _err(path, "truncated: binary_compressed data lacks its 8-byte size header")
    compressed, uncompressed = struct.unpack("<II", head)
    if uncompressed != meta.points * dtype.itemsize:
      raise _err(path, f"binary_compressed size {uncompressed} bytes does not match {meta.points} points "
                       f"of {dtype.itemsize} bytes")
    if have < offset + 8 + compressed:
      raise _err(path, f"truncated: compressed data needs {offset + 8 + compressed} bytes, file has {have}")
  info = ScanInfo(meta.points, encoding, intensity_name(meta.fields) is not None)
  return info, meta, offset, lines


def _complete_pcd_header(lines: list[str]) -> list[str]:
  """The header with the keys the PCD format lets a file leave out (COUNT: all 1; WIDTH: POINTS,
  HEIGHT: 1; POINTS: WIDTH x HEIGHT), which pypcd4 requires; in the order PCL writes them."""
  keys = {ln.split()[0].upper(): ln for ln in lines if ln.split()}
  fields = keys.get("FIELDS", "FIELDS").split()[1:]
  fill = {"COUNT": "COUNT " + " ".join("1" * len(fields))}
  if "WIDTH" not in keys and "POINTS" in keys:
    fill["WIDTH"] = "WIDTH " + keys["POINTS"].split()[1]
    fill["HEIGHT"] = "HEIGHT 1"
  if "POINTS" not in keys and "WIDTH" in keys:
    try:
      h = int(keys.get("HEIGHT", "HEIGHT 1").split()[1])
      fill["POINTS"] = f"POINTS {int(keys['WIDTH'].split()[1]) * h}"
    except (IndexError, ValueError):
      pass
  order = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
  merged = {**fill, **keys}
  return [merged[k] for k in order if k in merged]   # other keys carry nothing pypcd4 reads


def _pcd_records(path: str) -> tuple[np.ndarray, ScanInfo]:
  import io
  from pypcd4 import PointCloud
  info, _, offset, lines = _pcd_header(path)
  try:
    with open(path, "rb") as f:
      data = f.read()
    # The completed header in front of the data (pypcd4 reads at most 10 header lines).
    pc = PointCloud.from_fileobj(io.BufferedReader(io.BytesIO(
        ("\n".join(lines) + "\n").encode("ascii") + data[offset:])))
  except ValueError as e:
    if info.encoding == "ascii":
      raise _err(path, f"non-numeric or missing value in the ASCII point data ({_one_line(e)})") from None
    raise _err(path, f"unreadable PCD data ({_one_line(e)})") from None
  except Exception as e:  # lzf errors, short reads
    raise _err(path, f"unreadable PCD data ({_one_line(e)})") from None
  rec = np.atleast_1d(pc.pc_data)
  return _merge_counts(rec), info


def _merge_counts(rec: np.ndarray) -> np.ndarray:
  """pypcd4 splits a COUNT-k field f into f__0000 ... ; the first column keeps the name f."""
  names = rec.dtype.names
  if not any("__" in n for n in names):
    return rec
  keep = [(n.split("__")[0] if n.endswith("__0000") else n) for n in names]
  out = np.empty(rec.shape[0], [(k, rec.dtype[n]) for k, n in zip(keep, names)])
  for k, n in zip(keep, names):
    out[k] = rec[n]
  return out


# ----------------------------------------------------------------------------- PLY (plyfile)

def _ply_vertex(path: str, mmap: bool) -> tuple[np.ndarray, ScanInfo]:
  """(the 'vertex' element's records, ScanInfo); with mmap, binary data is mapped, not read."""
  import plyfile
  try:
    ply = plyfile.PlyData.read(path, mmap="r" if mmap else False)
  except plyfile.PlyHeaderParseError as e:
    raise _err(path, f"not a valid PLY file ({_one_line(e)})") from None
  except plyfile.PlyElementParseError as e:
    msg = str(e)
    what = "truncated" if "early end-of-file" in msg else "unreadable point data"
    raise _err(path, f"{what} ({' '.join(msg.split())})") from None
  except (ValueError, UnicodeDecodeError, OSError) as e:
    raise _err(path, f"not a valid PLY file ({_one_line(e)})") from None
  names = [el.name for el in ply.elements]
  if "vertex" not in names:
    raise _err(path, f"PLY file has no 'vertex' element (elements: {', '.join(names) or 'none'})")
  rec = ply["vertex"].data
  require_xyz(path, rec.dtype.names)
  fmt = "ascii" if ply.text else ("binary_big_endian" if ply.byte_order == ">" else "binary_little_endian")
  return rec, ScanInfo(int(ply["vertex"].count), fmt, intensity_name(rec.dtype.names) is not None)


# ----------------------------------------------------------------------------- writers

def write_points(path: str, points_Nx4: np.ndarray, encoding: str = "binary") -> None:
  """Writes float32 [N, 4] (x, y, z, intensity) as .bin, .pcd (encoding ascii | binary |
  binary_compressed) or .ply (ascii | binary | binary_big_endian)."""
  pts = np.ascontiguousarray(points_Nx4, np.float32)
  ext = os.path.splitext(path)[1].lower()
  os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
  if ext == ".bin":
    kitti_io.write_scan(path, pts)
  elif ext == ".pcd":
    from pypcd4 import Encoding, PointCloud
    if encoding not in PCD_ENCODINGS:
      raise ValueError(f"PCD encoding must be one of {PCD_ENCODINGS}, got {encoding!r}")
    pc = PointCloud.from_points(pts, ("x", "y", "z", "intensity"), (np.float32,) * 4)
    pc.save(path, encoding=Encoding(encoding))
  elif ext == ".ply":
    import plyfile
    if encoding not in PLY_ENCODINGS:
      raise ValueError(f"PLY encoding must be one of {PLY_ENCODINGS}, got {encoding!r}")
    order = ">" if encoding == "binary_big_endian" else "<"
    vert = np.empty(pts.shape[0], [(c, order + "f4") for c in ("x", "y", "z", "intensity")])
    for k, c in enumerate(("x", "y", "z", "intensity")):
      vert[c] = pts[:, k]
    el = plyfile.PlyElement.describe(vert, "vertex")
    plyfile.PlyData([el], text=encoding == "ascii", byte_order=order,
                    comments=["streammos-jax"]).write(path)
  else:
    raise _err(path, f"unsupported scan format '{ext}'")
