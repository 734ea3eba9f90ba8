"""The simulator's sensors as data: one `SensorSpec` per preset in `SENSORS`.

pattern 'spinning' (small, hdl64): `beams` rows evenly spaced from fov_up to fov_down, `columns`
azimuths over 360 deg; 'rosette' (livox): `points` samples per sweep of a non-repetitive
two-prism rosette over fov_h (horizontal) x [fov_down, fov_up]. Both are cast in one piece from
the frame's pose (a "global shutter" sweep) and keep a return unless it is nearer than
min_range or lost (`dropout`); range and remission get Gaussian noise (`simulate.simulate_frame`).
pattern 'hdl64e' (kitti): KITTI's Velodyne with its measured beam table, self-occlusion,
motion-compensated `sectors`, detection (`p50`) and remission models (`hdl64e.py`); fov_up/down
there are the range image's field of view for configs, `dropout` the base rate of lost returns.
`cast` holds how `raycast.cast` casts the sensor's rays.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.raycast import CastModel

# Casting of the spinning and rosette sensors: 180 azimuth bins, bounding circles, 4 Newton
# steps on every ground ray, no drop, no normals.
SIMPLE_CAST = CastModel(n_bins=180, exact_boxes=False, adaptive_ground=False, ground_iters=4,
                        drop=False, normals=False)
# Fields of synthetic.json's "sensor" entry per pattern (json name, field).
_SIMPLE_KEYS = tuple((k, k) for k in ("name", "pattern", "beams", "columns", "points",
                                      "fov_up_deg", "fov_down_deg", "fov_h_deg", "max_range",
                                      "min_range", "range_noise", "dropout", "remission_noise"))
SUMMARY_KEYS = {
    "spinning": _SIMPLE_KEYS, "rosette": _SIMPLE_KEYS,
    "hdl64e": (("name", "name"), ("beams", "beams"), ("columns", "columns"),
               ("max_range", "max_range"), ("min_range", "min_range"),
               ("range_noise", "range_noise"), ("base_drop", "dropout"), ("p50", "p50"),
               ("rem_range", "rem_range"), ("rem_floor", "rem_floor"),
               ("zero_rate", "zero_rate"), ("sectors", "sectors"),
               ("fov_up_deg", "fov_up_deg"), ("fov_down_deg", "fov_down_deg")),
}


@dataclasses.dataclass(frozen=True)
class SensorSpec:
  """A LiDAR model (see the module docstring for what each pattern reads)."""
  name: str
  pattern: str                       # spinning | rosette | hdl64e
  beams: int = 0
  columns: int = 0                   # hdl64e: firings per turn (not the range image's width)
  points: int = 0
  fov_up_deg: float = 2.0
  fov_down_deg: float = -24.8
  fov_h_deg: float = 360.0
  max_range: float = 80.0
  min_range: float = 1.5             # hdl64e: xy distance
  range_noise: float = 0.02          # m, Gaussian (hdl64e: plus 0.0004 m per m of range)
  dropout: float = 0.03              # probability that a return is lost at random
  remission_noise: float = 0.03
  p50: float = 0.0                   # hdl64e detection: half the returns of this power are lost
  rem_range: float = 0.0             # hdl64e remission fall-off range (m) at normal incidence
  rem_floor: float = 0.0             # hdl64e: subtracted before clipping: weak returns read 0
  zero_rate: float = 0.0             # hdl64e: returns that read 0 whatever the surface
  sectors: int = 1                   # hdl64e motion compensation: cast poses per sweep
  cast: CastModel = SIMPLE_CAST

  def summary(self) -> dict:
    """The sensor as synthetic.json records it."""
    return {key: getattr(self, f) for key, f in SUMMARY_KEYS[self.pattern]}


def kitti_sensor(columns: int = 2172) -> SensorSpec:
  """KITTI's HDL-64E as calibrated on real scans (`hdl64e.py`); fewer columns for tests.
  Measured: min range 1.22 m, max 76.6-80.6 m, 3-6 % zero remissions."""
  return SensorSpec("kitti", "hdl64e", beams=64, columns=columns, max_range=80.0,
                    min_range=1.2, range_noise=0.015, dropout=0.01, p50=0.0012, rem_range=48.0,
                    rem_floor=0.02, zero_rate=0.03, sectors=8, fov_up_deg=3.0,
                    fov_down_deg=-25.0, cast=CastModel())


PRESETS = {
    # Matches configs/small.py sensor: fov_up 2.0, fov_down -24.8, 32 x 1024.
    "small": SensorSpec("small", "spinning", beams=32, columns=1024, max_range=70.0),
    # HDL-64E-like (SemanticKITTI): 64 beams, +2 .. -24.8 deg, 2048 columns.
    "hdl64": SensorSpec("hdl64", "spinning", beams=64, columns=2048, max_range=80.0),
    # Livox-like (Sipailou): 70 x 36 deg forward field of view, non-repetitive rosette.
    "livox": SensorSpec("livox", "rosette", points=24_000, fov_up_deg=12.0,
                        fov_down_deg=-24.0, fov_h_deg=70.0, max_range=80.0),
}
SENSORS = {**PRESETS, "kitti": kitti_sensor()}
SensorPreset = SensorSpec            # the old name of the spinning / rosette spec


def ray_directions(preset: SensorSpec, frame: int) -> np.ndarray:
  """Unit ray directions [R, 3] in the LiDAR frame (x forward, y left, z up) of a spinning or
  rosette sweep."""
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
