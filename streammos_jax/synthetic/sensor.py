"""LiDAR sensor models of the small, hdl64 and livox presets: ray patterns as data.

`raycast.cast` casts their rays (180 azimuth bins, bounding circles, 4 Newton steps on the
ground, no drop). Scans are not motion de-skewed: a whole sweep is cast from the frame's pose
(a "global shutter" sweep).
"""
from __future__ import annotations

import dataclasses
from typing import ClassVar

import numpy as np

from streammos_jax.synthetic.raycast import CastModel


@dataclasses.dataclass(frozen=True)
class SensorPreset:
  """A LiDAR model. pattern 'spinning': `beams` rows evenly spaced from fov_up to fov_down,
  `columns` azimuths over 360 deg. pattern 'rosette': `points` samples per sweep of a
  non-repetitive two-prism rosette over fov_h (horizontal) x [fov_down, fov_up]."""
  name: str
  pattern: str
  beams: int = 0
  columns: int = 0
  points: int = 0
  fov_up_deg: float = 2.0
  fov_down_deg: float = -24.8
  fov_h_deg: float = 360.0
  max_range: float = 80.0
  min_range: float = 1.5
  range_noise: float = 0.02          # m, Gaussian
  dropout: float = 0.03              # probability that a return is lost
  remission_noise: float = 0.03
  cast_model: ClassVar[CastModel] = CastModel(n_bins=180, exact_boxes=False,
                                              adaptive_ground=False, ground_iters=4, drop=False,
                                              normals=False)


PRESETS = {
    # Matches configs/small.py sensor: fov_up 2.0, fov_down -24.8, 32 x 1024.
    "small": SensorPreset("small", "spinning", beams=32, columns=1024, max_range=70.0),
    # HDL-64E-like (SemanticKITTI): 64 beams, +2 .. -24.8 deg, 2048 columns.
    "hdl64": SensorPreset("hdl64", "spinning", beams=64, columns=2048, max_range=80.0),
    # Livox-like (Sipailou): 70 x 36 deg forward field of view, non-repetitive rosette.
    "livox": SensorPreset("livox", "rosette", points=24_000, fov_up_deg=12.0,
                          fov_down_deg=-24.0, fov_h_deg=70.0, max_range=80.0),
}


def ray_directions(preset: SensorPreset, frame: int) -> np.ndarray:
  """Unit ray directions [R, 3] in the LiDAR frame (x forward, y left, z up) for a sweep."""
  if preset.pattern == "spinning":
    el = np.deg2rad(np.linspace(preset.fov_up_deg, preset.fov_down_deg, preset.beams))
    az = np.pi - 2 * np.pi * (np.arange(preset.columns) + 0.5) / preset.columns
    el, az = np.meshgrid(el, az, indexing="ij")
  else:
    # Two counter-rotating prisms with incommensurate rates: z(s) = (e^{i w1 s} + e^{-i w2 s})/2
    # traces a rosette that never repeats; the sweep continues from the previous frame's time.
    s = (frame * preset.points + np.arange(preset.points)) * 1e-3
    w1, w2 = 7.0, 7.0 * (np.sqrt(5.0) - 1.0) / 2.0 * 1.2
    zr = 0.5 * (np.cos(w1 * s) + np.cos(-w2 * s))
    zi = 0.5 * (np.sin(w1 * s) + np.sin(-w2 * s))
    half_h = np.deg2rad(preset.fov_h_deg) / 2
    mid = np.deg2rad(preset.fov_up_deg + preset.fov_down_deg) / 2
    half_v = np.deg2rad(preset.fov_up_deg - preset.fov_down_deg) / 2
    az, el = half_h * zr, mid + half_v * zi
  d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
  return d.reshape(-1, 3)
