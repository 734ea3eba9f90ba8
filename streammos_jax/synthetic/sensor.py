"""LiDAR sensor models (presets) and vectorised NumPy ray casting against the world's primitives.

Every point is one ray from the sensor origin; the nearest hit among the ground height field,
boxes, vertical cylinders and ellipsoids wins, so objects occlude each other. For speed, rays
are binned by world azimuth and each primitive is tested only against the rays of the azimuth
bins its bounding circle covers (and only when it is within range). Scans are not motion
de-skewed: a whole sweep is cast from the frame's pose (a "global shutter" sweep).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic import world as world_lib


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


# ----------------------------------------------------------------------------- intersections

def _pairs(origin, dirs, centers_xy, radii, z_lo, z_hi, max_range, n_bins=180):
  """Candidate (ray, primitive) pairs: the rays of the azimuth bins a primitive's bounding
  circle covers, restricted to the elevations of its bounding cylinder. Pairs come out grouped
  by primitive, in increasing primitive order. Returns ray_idx, prim_idx."""
  az = np.arctan2(dirs[:, 1], dirs[:, 0])
  el = np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0))
  width = 2 * np.pi / n_bins
  rbin = np.minimum(((az + np.pi) / width).astype(np.int64), n_bins - 1)
  key = rbin + (el + np.pi / 2) / np.pi * 0.999
  order = np.argsort(key)
  key = key[order]
  rel = centers_xy - origin[None, :2]
  dist = np.hypot(rel[:, 0], rel[:, 1])
  keep = np.where(dist - radii < max_range)[0]
  if keep.size == 0:
    return np.zeros(0, np.int64), np.zeros(0, np.int64)
  dist, radii, rel = dist[keep], radii[keep], rel[keep]
  inside = dist <= radii + 0.3
  half = np.where(inside, np.pi, np.arcsin(np.minimum(radii / np.maximum(dist, 1e-9), 1.0)))
  caz = np.arctan2(rel[:, 1], rel[:, 0])
  lo = np.floor((caz - half + np.pi) / width).astype(np.int64)
  hi = np.floor((caz + half + np.pi) / width).astype(np.int64)
  nb = np.where(inside, n_bins, np.minimum(hi - lo + 1, n_bins))
  lo = np.where(inside, 0, lo)
  # Elevation interval of the bounding cylinder seen from the origin.
  near, far = np.maximum(dist - radii, 1e-3), dist + radii
  zl, zh = z_lo[keep] - origin[2], z_hi[keep] - origin[2]
  el_lo = np.where(inside, -np.pi / 2, np.arctan2(zl, np.where(zl < 0, near, far)))
  el_hi = np.where(inside, np.pi / 2, np.arctan2(zh, np.where(zh > 0, near, far)))
  el_lo, el_hi = (el_lo + np.pi / 2) / np.pi * 0.999, (el_hi + np.pi / 2) / np.pi * 0.999
  prim_rep = np.repeat(np.arange(keep.size), nb)
  offs = np.arange(nb.sum()) - np.repeat(np.cumsum(nb) - nb, nb)
  bins = np.mod(np.repeat(lo, nb) + offs, n_bins)
  first = np.searchsorted(key, bins + el_lo[prim_rep] - 1e-6)
  cnt = np.searchsorted(key, bins + el_hi[prim_rep] + 1e-6) - first
  prim2 = np.repeat(prim_rep, cnt)
  offs2 = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
  ray = order[np.repeat(first, cnt) + offs2]
  return ray, keep[prim2]


def _hit_box(o, d, p):
  """Ray/yaw-box distances for pairs; o [3], d [n,3], p [n,7] -> t (inf = miss)."""
  c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
  rx, ry, rz = o[0] - p[:, 0], o[1] - p[:, 1], o[2] - p[:, 2]
  ox, oy = c * rx + s * ry, -s * rx + c * ry
  dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
  tn = np.full(len(p), -np.inf)
  tf = np.full(len(p), np.inf)
  for oo, dd, h in ((ox, dx, p[:, 3]), (oy, dy, p[:, 4]), (rz, d[:, 2], p[:, 5])):
    inv = 1.0 / np.where(np.abs(dd) < 1e-12, 1e-12, dd)
    t1, t2 = (-h - oo) * inv, (h - oo) * inv
    tn = np.maximum(tn, np.minimum(t1, t2))
    tf = np.minimum(tf, np.maximum(t1, t2))
  return np.where((tf >= tn) & (tn > 0), tn, np.inf)


def _hit_cyl(o, d, p):
  """Ray/vertical-cylinder (side surface) distances; p [n,5] = cx, cy, z0, z1, r."""
  ox, oy = o[0] - p[:, 0], o[1] - p[:, 1]
  a = d[:, 0] ** 2 + d[:, 1] ** 2
  b = 2 * (ox * d[:, 0] + oy * d[:, 1])
  c = ox ** 2 + oy ** 2 - p[:, 4] ** 2
  disc = b * b - 4 * a * c
  t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * np.maximum(a, 1e-12))
  z = o[2] + t * d[:, 2]
  ok = (disc > 0) & (c > 0) & (t > 0) & (z >= p[:, 2]) & (z <= p[:, 3])
  return np.where(ok, t, np.inf)


def _hit_ell(o, d, p):
  """Ray/axis-aligned-ellipsoid distances; p [n,6] = cx, cy, cz, ax, ay, az."""
  oo = (o[None, :] - p[:, :3]) / p[:, 3:6]
  dd = d / p[:, 3:6]
  a = (dd * dd).sum(1)
  b = 2 * (oo * dd).sum(1)
  c = (oo * oo).sum(1) - 1.0
  disc = b * b - 4 * a * c
  t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
  return np.where((disc > 0) & (c > 0) & (t > 0), t, np.inf)


_HIT = {"box": _hit_box, "cyl": _hit_cyl, "ell": _hit_ell}


def _bound(kind, p):
  """Bounding vertical cylinder: centre xy, radius, z range."""
  if kind == "box":
    return p[:, :2], np.hypot(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]
  if kind == "cyl":
    return p[:, :2], p[:, 4], p[:, 2], p[:, 3]
  return p[:, :2], np.maximum(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]


def _hit_ground(o, d, ground, max_range, iters=4):
  """Ray/height-field distances by Newton's method from the flat-ground guess."""
  h0 = ground.height(o[0], o[1])
  dz = d[:, 2]
  t = np.where(dz < -1e-3, (o[2] - h0) / np.maximum(-dz, 1e-3), max_range)
  t = np.minimum(t, 2 * max_range)
  for _ in range(iters):
    x, y = o[0] + t * d[:, 0], o[1] + t * d[:, 1]
    h, gx, gy = ground.height_grad(x, y)
    f = o[2] + t * dz - h
    fp = dz - gx * d[:, 0] - gy * d[:, 1]
    t = t - f / np.where(np.abs(fp) < 1e-4, -1e-4, fp)
    t = np.clip(t, 0.0, 2 * max_range)
  x, y = o[0] + t * d[:, 0], o[1] + t * d[:, 1]
  f = o[2] + t * dz - ground.height(x, y)
  return np.where((np.abs(f) < 1e-3) & (t > 0), t, np.inf)


def cast(origin: np.ndarray, dirs: np.ndarray, prims: list[world_lib.Prims], ground,
         max_range: float, rng: np.random.Generator):
  """Nearest hit per ray. Returns t [R] (inf: no return), prim [R] (index into the concatenated
  primitive list, -1 ground/none), and hit points [R, 3] in world coordinates."""
  R = dirs.shape[0]
  t_best = _hit_ground(origin, dirs, ground, max_range)
  best = np.full(R, -1, np.int64)
  base = 0
  rays, ts, ids = [], [], []
  bounds = [_bound(pr.kind, pr.p) for pr in prims]
  cxy, rad, zlo, zhi = (np.concatenate([b[i] for b in bounds]) for i in range(4))
  ray_all, k_all = _pairs(origin, dirs, cxy, rad, zlo, zhi, max_range)
  sizes = np.array([len(pr) for pr in prims])
  ends = np.cumsum(sizes)
  cuts = np.searchsorted(k_all, np.concatenate([[0], ends]))
  for i, pr in enumerate(prims):
    ray, k = ray_all[cuts[i]:cuts[i + 1]], k_all[cuts[i]:cuts[i + 1]] - base
    if ray.size:
      t = _HIT[pr.kind](origin, dirs[ray], pr.p[k])
      if pr.kind == "ell" and pr.noisy.any():
        # Noisy crowns: leaves let some rays through and scatter the rest inside the volume.
        noisy = pr.noisy[k]
        through = noisy & (rng.random(t.size) < 0.3)
        t = np.where(through, np.inf, t + noisy * np.abs(rng.normal(0.0, 0.3, t.size)))
      hit = np.isfinite(t)
      rays.append(ray[hit]), ts.append(t[hit]), ids.append(k[hit] + base)
    base += len(pr)
  if rays:
    ray, t, k = np.concatenate(rays), np.concatenate(ts), np.concatenate(ids)
    t_obj = np.full(R, np.inf)
    np.minimum.at(t_obj, ray, t)
    win = t <= t_obj[ray]
    obj_best = np.full(R, -1, np.int64)
    obj_best[ray[win]] = k[win]
    closer = t_obj < t_best
    t_best = np.where(closer, t_obj, t_best)
    best = np.where(closer, obj_best, best)
  t_best = np.where(t_best <= max_range, t_best, np.inf)
  best = np.where(np.isfinite(t_best), best, -1)
  pts = origin[None, :] + dirs * np.where(np.isfinite(t_best), t_best, 0.0)[:, None]
  return t_best, best, pts
