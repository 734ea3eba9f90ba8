"""BatchNorm with PyTorch's running-variance rule as an option (`model.bn_running_var`).

flax's `nn.BatchNorm` stores the biased batch variance (divided by n) in its running average;
PyTorch's (and SyncBatchNorm's) stores the unbiased one (divided by n - 1, n = the number of
values per channel, masked ones excluded). Both normalise with the biased variance, so training
outputs are the same; only the running statistics (what inference uses) differ. This class is
flax's BatchNorm with that one choice added; its variables and auto-name (`BatchNorm_<i>`) are
flax's, so checkpoints and the torch converter see no difference.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import linen as nn
from flax.linen import module
from flax.linen.normalization import _canonicalize_axes, _compute_stats, _normalize


class BatchNorm(nn.BatchNorm):
  """flax's BatchNorm; `unbiased_running_var` stores var * n / (n - 1) in the running average."""
  unbiased_running_var: bool = False

  @nn.compact
  def __call__(self, x, use_running_average: bool | None = None, *,
               mask: jax.Array | None = None):
    use_running_average = module.merge_param(
        "use_running_average", self.use_running_average, use_running_average)
    feature_axes = _canonicalize_axes(x.ndim, self.axis)
    reduction_axes = tuple(i for i in range(x.ndim) if i not in feature_axes)
    feature_shape = [x.shape[ax] for ax in feature_axes]
    ra_mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), feature_shape)
    ra_var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), feature_shape)
    if use_running_average:
      mean, var = ra_mean.value, ra_var.value
    else:
      mean, var = _compute_stats(x, reduction_axes, dtype=self.dtype, axis_name=None,
                                 use_fast_variance=self.use_fast_variance, mask=mask,
                                 force_float32_reductions=True)
      if not self.is_initializing():
        stored = var
        if self.unbiased_running_var:
          n = (jnp.sum(jnp.broadcast_to(mask, x.shape), axis=reduction_axes, dtype=jnp.float32)
               if mask is not None else jnp.float32(x.size // var.size))
          stored = var * (n / jnp.maximum(n - 1.0, 1.0))
        ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
        ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * stored
    return _normalize(self, x, mean, var, reduction_axes, feature_axes, self.dtype,
                      self.param_dtype, self.epsilon, self.use_bias, self.use_scale,
                      self.bias_init, self.scale_init, True)


def unbiased(running_var: str) -> bool:
  """`model.bn_running_var` ('unbiased': PyTorch's, the authors'; 'biased': flax's) as a flag."""
  return {"unbiased": True, "biased": False}[running_var]
