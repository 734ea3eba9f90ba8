"""Random model inputs of the contract's shapes, for tests and benchmarks (not data)."""
from __future__ import annotations

import math
from typing import Dict, Optional

import numpy as np


def random_window(config, batch_size: int, num_points: int, seed: int = 0,
                  num_windows: Optional[int] = None, valid_fraction: float = 0.9
                  ) -> Dict[str, np.ndarray]:
  """Points roughly like a scan inside the crop, 7 features as the data layer, some padding.

  Returns {'feats_BxFxPx7', 'valid_BxFxP'} or, with num_windows=T, the BxT stacked keys
  {'feats_BxTxFxPx7', 'valid_BxTxFxP'}. Padded points hold garbage (large values) on purpose.
  """
  rs = np.random.RandomState(seed)
  nf = int(config.data.num_past_frames) + 1
  lead = (batch_size,) if num_windows is None else (batch_size, num_windows)
  shape = lead + (nf, num_points)
  lo = np.asarray(config.grid.crop_min, np.float32)
  hi = np.asarray(config.grid.crop_max, np.float32)
  rmax = float(min(hi[0], -lo[0]))
  r = rs.uniform(2.0, rmax * 1.3, shape)
  th = rs.uniform(-math.pi, math.pi, shape)
  el = np.radians(rs.uniform(config.sensor.fov_down_deg - 2, config.sensor.fov_up_deg + 2, shape))
  x, y, z = r * np.cos(el) * np.cos(th), r * np.cos(el) * np.sin(th), r * np.sin(el)
  inside = (x >= lo[0]) & (x < hi[0]) & (y >= lo[1]) & (y < hi[1]) & (z >= lo[2]) & (z < hi[2])
  valid = inside & (rs.uniform(size=shape) < valid_fraction)
  s = int(config.grid.bev_size)
  u = (x - lo[0]) / (hi[0] - lo[0]) * s
  v = (y - lo[1]) / (hi[1] - lo[1]) * s
  feats = np.stack([x, y, z, rs.uniform(0, 1, shape), np.sqrt(x * x + y * y + z * z),
                    u - np.floor(u), v - np.floor(v)], -1).astype(np.float32)
  feats = np.where(valid[..., None], feats, np.float32(1e3))
  if num_windows is None:
    return {"feats_BxFxPx7": feats, "valid_BxFxP": valid}
  return {"feats_BxTxFxPx7": feats, "valid_BxTxFxP": valid}
