

def __getattr__(name: str):
  """`from streammos_jax import Segmenter` without importing JAX for every submodule import."""
  if name == "Segmenter":
    from streammos_jax.segment import Segmenter
    return Segmenter
  raise AttributeError(f"module 'streammos_jax' has no attribute {name!r}")
