"""Reads PyTorch `.pth` files (torch.save's zip format) into NumPy arrays, without torch.

A `.pth` written by torch >= 1.6 is a zip archive: `<name>/data.pkl` pickles the object, with
each tensor's storage kept as a separate file `<name>/data/<key>` and referred to by a
persistent id ('storage', StorageType, key, location, numel). Tensors are rebuilt by
`torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`. This module unpickles
that with a restricted Unpickler: only the classes a state dict needs are allowed, anything
else is refused (a `.pth` can otherwise run arbitrary code when unpickled).
"""
from __future__ import annotations

import collections
import pickle
import zipfile
from typing import Any

import numpy as np

_STORAGE_DTYPES = {
    "FloatStorage": np.float32, "DoubleStorage": np.float64, "HalfStorage": np.float16,
    "BFloat16Storage": None, "LongStorage": np.int64, "IntStorage": np.int32,
    "ShortStorage": np.int16, "CharStorage": np.int8, "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
}


class PthError(ValueError):
  """A file that is not a readable torch.save checkpoint."""


class _StorageType:
  def __init__(self, name: str):
    if name not in _STORAGE_DTYPES:
      raise PthError(f"unsupported tensor storage {name}")
    self.name = name


def _rebuild_tensor(storage: np.ndarray, offset: int, size, stride, *_args) -> np.ndarray:
  size, stride = tuple(int(s) for s in size), tuple(int(s) for s in stride)
  if not size:
    return np.array(storage[offset])
  item = storage.itemsize
  view = np.lib.stride_tricks.as_strided(storage[offset:], shape=size,
                                         strides=tuple(s * item for s in stride))
  return np.array(view)  # a contiguous copy, independent of the storage buffer


def _rebuild_parameter(data, *_args):
  return data


class _Unpickler(pickle.Unpickler):
  def __init__(self, fh, archive: zipfile.ZipFile, prefix: str, path: str):
    super().__init__(fh)
    self._zip, self._prefix, self._path = archive, prefix, path
    self._cache: dict[str, np.ndarray] = {}

  def find_class(self, module: str, name: str):
    if module == "collections" and name == "OrderedDict":
      return collections.OrderedDict
    if module == "torch._utils" and name == "_rebuild_tensor_v2":
      return _rebuild_tensor
    if module == "torch._utils" and name == "_rebuild_parameter":
      return _rebuild_parameter
    if module == "torch" and name in _STORAGE_DTYPES:
      return _StorageType(name)
    if module == "torch" and name == "Size":
      return tuple
    raise PthError(f"{self._path}: refuses to unpickle {module}.{name} (not part of a state dict)")

  def persistent_load(self, pid):
    if not (isinstance(pid, tuple) and pid and pid[0] == "storage"):
      raise PthError(f"{self._path}: unknown persistent id {pid!r}")
    storage_type, key = pid[1], str(pid[2])
    if key not in self._cache:
      dtype = _STORAGE_DTYPES[storage_type.name]
      if dtype is None:
        raise PthError(f"{self._path}: bfloat16 tensors are not supported; save as float32")
      try:
        raw = self._zip.read(f"{self._prefix}/data/{key}")
      except KeyError:
        raise PthError(f"{self._path}: storage {key} missing from the archive") from None
      self._cache[key] = np.frombuffer(raw, dtype=dtype)
    return self._cache[key]


def read_pth(path: str) -> Any:
  """The unpickled object of a torch.save zip file, every tensor as a NumPy array."""
  if not zipfile.is_zipfile(path):
    raise PthError(f"{path}: not a zip-format torch checkpoint (saved by torch < 1.6? re-save it "
                   "with torch.save(..., _use_new_zipfile_serialization=True))")
  with zipfile.ZipFile(path) as archive:
    pkl = [n for n in archive.namelist() if n.endswith("data.pkl")]
    if not pkl:
      raise PthError(f"{path}: no data.pkl inside (not a torch checkpoint)")
    prefix = pkl[0][: -len("/data.pkl")]
    with archive.open(pkl[0]) as fh:
      try:
        return _Unpickler(fh, archive, prefix, path).load()
      except PthError:
        raise
      except Exception as e:  # a damaged pickle
        raise PthError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from None


def write_pth(path: str, state_dict: dict[str, np.ndarray]) -> None:
  """Writes a state dict of NumPy arrays in torch.save's zip layout (for tests and tools).

  As torch writes it: pickle protocol 2 in `archive/data.pkl` with GLOBAL references to
  `torch._utils._rebuild_tensor_v2` and `torch.FloatStorage` (etc.), one raw storage file per
  tensor under `archive/data/`, and `archive/version`. torch itself is not needed: stand-in
  modules named `torch` / `torch._utils` exist only while pickling.
  """
  import io
  import sys
  import types

  names = {np.dtype(v): k for k, v in _STORAGE_DTYPES.items() if v is not None}
  fake_torch, fake_utils = types.ModuleType("torch"), types.ModuleType("torch._utils")

  def _rebuild_tensor_v2(*args):  # stand-in: pickled by reference only
    raise NotImplementedError

  _rebuild_tensor_v2.__module__, _rebuild_tensor_v2.__qualname__ = "torch._utils", "_rebuild_tensor_v2"
  fake_utils._rebuild_tensor_v2 = _rebuild_tensor_v2
  storage_types = {}
  for name in set(names.values()):
    cls = type(name, (), {"__module__": "torch"})
    setattr(fake_torch, name, cls)
    storage_types[name] = cls
  fake_torch._utils = fake_utils

  class _Tensor:
    def __init__(self, key: int, arr: np.ndarray):
      self.key, self.arr = key, arr

    def __reduce__(self):
      st, acc = [], 1
      for d in reversed(self.arr.shape):
        st.append(acc)
        acc *= d
      return (_rebuild_tensor_v2, (_StorageRef(self.key, self.arr), 0, tuple(self.arr.shape),
                                   tuple(reversed(st)), False, collections.OrderedDict()))

  class _StorageRef:
    def __init__(self, key: int, arr: np.ndarray):
      self.key, self.arr = key, arr

  class _Pickler(pickle.Pickler):
    def persistent_id(self, obj):
      if isinstance(obj, _StorageRef):
        return ("storage", storage_types[names[obj.arr.dtype]], str(obj.key), "cpu", obj.arr.size)
      return None

  arrays = [np.array(v, order="C") for v in state_dict.values()]
  obj = collections.OrderedDict((k, _Tensor(i, a)) for i, (k, a) in enumerate(zip(state_dict, arrays)))
  saved = {m: sys.modules.get(m) for m in ("torch", "torch._utils")}
  sys.modules["torch"], sys.modules["torch._utils"] = fake_torch, fake_utils
  try:
    buf = io.BytesIO()
    _Pickler(buf, protocol=2).dump(obj)
  finally:
    for m, mod in saved.items():
      if mod is None:
        sys.modules.pop(m, None)
      else:
        sys.modules[m] = mod
  with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
    z.writestr("archive/data.pkl", buf.getvalue())
    for i, arr in enumerate(arrays):
      z.writestr(f"archive/data/{i}", arr.tobytes())
    z.writestr("archive/version", "3\n")
