"""XLA compiler options chosen by backend: which CPU library runs convolutions and dots.

jax 0.10's XLA:CPU hands convolutions and dots to YNNPACK by default (`__ynn_fusion` in the
compiled HLO). On this project's shapes (NHWC, 16-192 channels, 64-512 pixel maps, one to four
images) XLA:CPU's own Eigen-based kernels are faster, forward and gradients: a 1x1 convolution
512 x 512 x 192 -> 32 takes 215 ms with YNNPACK and 37 ms without, a 3x3 one at 128 x 128 x 32
4.6 ms against 2.3 ms, its weight gradient (batch 4) 37 ms against 23 ms (docs/SPEED.md). Asking
for XNNPACK instead (`xla_cpu_experimental_xnn_fusion_type`) timed the same as plain Eigen, so
it is not used. The outputs differ from the defaults by float32 rounding only
(tests/test_speed_paths.py). GPUs and TPUs keep XLA's own choices: the options are returned for
the CPU backend only.

    config.cpu_library = "eigen"         # default: YNNPACK off; "xla_default": XLA:CPU's defaults

Every `jax.jit` of the network (eval step, train step, benchmarks) passes
`compiler_options(config)`.
"""
from __future__ import annotations

import functools
import warnings

import jax

CPU_LIBRARIES: dict[str, dict[str, str] | None] = {   # keys: config.schema's cpu_library
    "xla_default": None,
    "eigen": {"xla_cpu_experimental_ynn_fusion_type": ""},   # no op is handed to YNNPACK
}
DEFAULT = "eigen"


def compiler_options(config=None, library: str | None = None,
                     backend: str | None = None) -> dict[str, str] | None:
  """`jax.jit(..., compiler_options=...)` for the config's library on the current backend."""
  lib = library if library is not None else (config.cpu_library if config is not None else DEFAULT)
  if (backend or jax.default_backend()) != "cpu" or CPU_LIBRARIES[lib] is None:
    return None
  opts = CPU_LIBRARIES[lib]
  if not _supported(tuple(sorted(opts.items()))):
    return None
  return dict(opts)


@functools.lru_cache(maxsize=None)
def _supported(items: tuple) -> bool:
  """Whether this jaxlib knows the options (they are experimental flags); warns once if not."""
  try:
    jax.jit(lambda x: x + 1, compiler_options=dict(items)).lower(1.0).compile()
    return True
  except Exception as e:  # noqa: BLE001 - any refusal means: fall back to XLA's defaults
    warnings.warn(f"XLA:CPU options {dict(items)} not accepted by jaxlib {jax.__version__} "
                  f"({str(e).splitlines()[0][:120]}); using XLA's defaults", stacklevel=2)
    return False


def enable_compilation_cache() -> None:
  """A persistent XLA cache (JAX_COMPILATION_CACHE_DIR, else ~/.cache/streammos-jax/xla): a resumed
  or repeated run skips the minute of compilation that the network costs on a CPU."""
  import os
  from absl import logging as absl_logging
  absl_logging.set_verbosity(absl_logging.WARNING)  # orbax logs every save at INFO
  cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
      os.path.expanduser("~"), ".cache", "streammos-jax", "xla")
  jax.config.update("jax_compilation_cache_dir", cache)
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
