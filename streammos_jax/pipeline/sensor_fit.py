"""Does the data look like the sensor the network was configured (and trained) for?

The range-view branch projects points by elevation onto `sensor.rv_height` rows between
`fov_down_deg` and `fov_up_deg`, and `rv_height x rv_width` pixels. Data whose elevations reach
well outside that band, fill only a small part of it, or hold many more (or far fewer) points
than the range view has pixels, is off the configuration: the result may be poor.
"""
from __future__ import annotations

import numpy as np

ELEVATION_SLACK_DEG = 2.0      # allowed overshoot beyond the configured band
MIN_BAND_FILL = 0.5            # the data must span at least this fraction of the band
POINTS_RATIO = (0.25, 1.5)     # points per scan / range-view pixels


def elevation_range_deg(xyz_Nx3: np.ndarray) -> tuple[float, float]:
  """(0.5th, 99.5th) percentile of the points' elevation angles, degrees (robust to outliers)."""
  xyz = np.asarray(xyz_Nx3, np.float64)
  xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
  r_xy = np.hypot(xyz[:, 0], xyz[:, 1])
  keep = np.hypot(r_xy, xyz[:, 2]) > 0.5   # points on the sensor itself say nothing
  el = np.degrees(np.arctan2(xyz[keep, 2], r_xy[keep]))
  if el.size == 0:
    return float("nan"), float("nan")
  lo, hi = np.percentile(el, [0.5, 99.5])
  return float(lo), float(hi)


def check(scans_xyz: list[np.ndarray], num_points: list[int], sensor, config_name: str) -> str | None:
  """One warning line when elevation range or point count does not fit `sensor`; else None.

  `scans_xyz`: a few scans (LiDAR frame) to measure elevations on; `num_points`: every scan's size.
  """
  lo = min(elevation_range_deg(s)[0] for s in scans_xyz)
  hi = max(elevation_range_deg(s)[1] for s in scans_xyz)
  up, down = float(sensor.fov_up_deg), float(sensor.fov_down_deg)
  pixels = int(sensor.rv_height) * int(sensor.rv_width)
  median_points = int(np.median(num_points))
  problems = []
  if not (np.isfinite(lo) and np.isfinite(hi)):
    problems.append("no point farther than 0.5 m from the sensor")
  elif hi > up + ELEVATION_SLACK_DEG or lo < down - ELEVATION_SLACK_DEG:
    problems.append(f"elevations {lo:.1f}..{hi:.1f} deg reach outside the sensor's {down:.1f}..{up:.1f} deg")
  elif (hi - lo) < MIN_BAND_FILL * (up - down):
    problems.append(f"elevations {lo:.1f}..{hi:.1f} deg fill under {MIN_BAND_FILL:.0%} of the "
                    f"sensor's {down:.1f}..{up:.1f} deg")
  ratio = median_points / pixels
  if not POINTS_RATIO[0] <= ratio <= POINTS_RATIO[1]:
    problems.append(f"{median_points:,} points per scan (median) for a {sensor.rv_height} x "
                    f"{sensor.rv_width} = {pixels:,}-pixel range view")
  if not problems:
    return None
  return (f"warning: the scans do not fit the '{config_name}' config's sensor: " + "; ".join(problems)
          + " (results may be poor; use a checkpoint trained for this sensor)")
