"""CPU kernels (cpu_kernels.cc): built on first use, registered with XLA, called by model/conv_grad.py.

One kernel so far: the weight gradient of NHWC convolutions (`conv_weight_grad`), which
model/conv_grad.py uses on the CPU backend. The shared library is compiled once per machine
with the system's C++ compiler (`$CXX`, else g++, c++ or clang++; 5-15 s) against jaxlib's XLA
FFI headers, with `-march=native` (`$STREAMMOS_KERNEL_MARCH` names another target, e.g.
`x86-64-v2`, to reproduce another machine's instruction set: tools/isa_caps.py), and kept in a
cache folder (`$STREAMMOS_KERNEL_CACHE`, else
`$XDG_CACHE_HOME/streammos_jax`, else ~/.cache/streammos_jax) under a name hashed from the
source, the jaxlib version, the compiler, its flags and the CPU's feature flags, so a change of
any of them builds anew. Where no compiler works, `available()` is False (one warning says
why), as with `STREAMMOS_CPU_KERNELS=0` (silently), and conv_grad.py keeps XLA's gradients.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "cpu_kernels.cc")
_TARGETS = {"conv_weight_grad": "StreamMOSConvWeightGrad"}
_lock = threading.Lock()
_state: dict = {}


def _flags() -> tuple[str, ...]:
  march = os.environ.get("STREAMMOS_KERNEL_MARCH") or "native"
  return ("-O3", "-std=gnu++17", "-shared", "-fPIC", f"-march={march}", "-fno-fast-math")


def _cpu_flags() -> str:
  """The CPU's feature flags (-march=native code runs only where they are the same)."""
  try:
    with open("/proc/cpuinfo") as f:
      return next((l for l in f if l.startswith("flags")), "")
  except OSError:
    return ""


def _cache_dir() -> str:
  if os.environ.get("STREAMMOS_KERNEL_CACHE"):
    return os.environ["STREAMMOS_KERNEL_CACHE"]
  base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
  return os.path.join(base, "streammos_jax")


def _compiler() -> Optional[str]:
  for name in (os.environ.get("CXX"), "g++", "c++", "clang++"):
    if name and shutil.which(name):
      return shutil.which(name)
  return None


def _build() -> str:
  """Path of the compiled library, building it if the cache does not hold this version."""
  cxx = _compiler()
  if cxx is None:
    raise RuntimeError("no C++ compiler found ($CXX, g++, c++, clang++)")
  with open(_SOURCE, "rb") as f:
    src = f.read()
  flags = _flags()
  key = hashlib.sha256(src + " ".join([jax.lib.__version__, cxx, *flags, _cpu_flags()]).encode()
                       ).hexdigest()[:16]
  folder = _cache_dir()
  lib = os.path.join(folder, f"cpu_kernels_{key}.so")
  if os.path.exists(lib):
    return lib
  os.makedirs(folder, exist_ok=True)
  fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
  os.close(fd)
  cmd = [cxx, *flags, "-I", jax.ffi.include_dir(), _SOURCE, "-o", tmp]
  try:
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
      errors = [l for l in done.stderr.splitlines() if "error" in l] or [f"exit status {done.returncode}"]
      raise RuntimeError(f"{os.path.basename(cxx)} failed on {_SOURCE}: {errors[0].strip()}")
    os.replace(tmp, lib)   # atomic: a concurrent build of the same key leaves one good file
  finally:
    if os.path.exists(tmp):
      os.remove(tmp)
  return lib


def available() -> bool:
  """Whether the kernels are built and registered (built on the first call of a process)."""
  with _lock:
    if "ok" not in _state:
      _state["ok"] = False
      if os.environ.get("STREAMMOS_CPU_KERNELS", "1") == "0":
        return False
      try:
        handle = ctypes.cdll.LoadLibrary(_build())
        for name, symbol in _TARGETS.items():
          jax.ffi.register_ffi_target(f"streammos_{name}", jax.ffi.pycapsule(getattr(handle, symbol)),
                                      platform="cpu")
        _state["handle"] = handle
        _state["ok"] = True
      except Exception as e:  # noqa: BLE001 - any failure means: use the pure-JAX path
        warnings.warn(f"streammos_jax CPU kernels unavailable ({e}); using XLA's convolution gradients")
    return _state["ok"]


def _ffi_call(name: str, result: jax.ShapeDtypeStruct):
  if not available():
    raise RuntimeError("streammos_jax CPU kernels are not available (see the warning above)")
  return jax.ffi.ffi_call(f"streammos_{name}", result, vmap_method="sequential")


# ----------------------------------------------------------------------------- conv weight gradient

def conv_weight_grad(x_NxHxWxC: jax.Array, g_NxHoxWoxD: jax.Array, kernel: tuple[int, int],
                     stride: int, padding: tuple[int, int]) -> jax.Array:
  """dW [kh, kw, C, D] of an NHWC / HWIO convolution (no dilation); `padding`: the (top, left)
  pads, the bottom / right ones follow from g's shape."""
  kh, kw = kernel
  call = _ffi_call("conv_weight_grad", jax.ShapeDtypeStruct(
      (kh, kw, x_NxHxWxC.shape[-1], g_NxHoxWoxD.shape[-1]), jnp.float32))
  return call(x_NxHxWxC.astype(jnp.float32), g_NxHoxWoxD.astype(jnp.float32),
              stride=np.int64(stride), ph=np.int64(padding[0]), pw=np.int64(padding[1]))
