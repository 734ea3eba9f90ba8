"""The simulator's ray caster: nearest hits of rays from one origin on primitive tables and a
ground height field, for every preset (`cast`).

Primitives (`primitives.py`): yaw-oriented boxes, vertical cylinders, axis-aligned ellipsoids;
the ground is any object with height(x, y) and height_grad(x, y). Every ray's nearest hit wins,
so objects occlude each other. For speed, rays are binned by azimuth and each primitive is
tested only against the rays of the azimuth bins and elevations its angular extent covers (and
only when it is within range). A `CastModel` holds the choices a sensor fixes: the presets
differ in them, and each preset's output bits depend on its choice.
"""
from __future__ import annotations

import dataclasses

import numpy as np


# ----------------------------------------------------------------------------- intersections

def hit_box(o, d, p):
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


def hit_cyl(o, d, p):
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


def hit_ell(o, d, p):
  """Ray/axis-aligned-ellipsoid distances; p [n,6] = cx, cy, cz, ax, ay, az."""
  oo = (o[None, :] - p[:, :3]) / p[:, 3:6]
  dd = d / p[:, 3:6]
  a = (dd * dd).sum(1)
  b = 2 * (oo * dd).sum(1)
  c = (oo * oo).sum(1) - 1.0
  disc = b * b - 4 * a * c
  t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
  return np.where((disc > 0) & (c > 0) & (t > 0), t, np.inf)


HIT = {"box": hit_box, "cyl": hit_cyl, "ell": hit_ell}


def bound(kind: str, p: np.ndarray):
  """Bounding vertical cylinder: centre xy, radius, z range."""
  if kind == "box":
    return p[:, :2], np.hypot(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]
  if kind == "cyl":
    return p[:, :2], p[:, 4], p[:, 2], p[:, 3]
  return p[:, :2], np.maximum(p[:, 3], p[:, 4]), p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]


# ----------------------------------------------------------------------------- normals

def _normal_box(x, p):
  """Outward normal of the face of yaw box p [n, 7] nearest to points x [n, 3]."""
  c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
  rx, ry, rz = x[:, 0] - p[:, 0], x[:, 1] - p[:, 1], x[:, 2] - p[:, 2]
  lx, ly = c * rx + s * ry, -s * rx + c * ry
  q = np.stack([np.abs(lx) / p[:, 3], np.abs(ly) / p[:, 4], np.abs(rz) / p[:, 5]], 1)
  face = np.argmax(q, 1)
  sx = np.where(face == 0, np.sign(lx), 0.0)
  sy = np.where(face == 1, np.sign(ly), 0.0)
  sz = np.where(face == 2, np.sign(rz), 0.0)
  return np.stack([c * sx - s * sy, s * sx + c * sy, sz], 1)


def _normal_cyl(x, p):
  n = np.stack([x[:, 0] - p[:, 0], x[:, 1] - p[:, 1], np.zeros(len(x))], 1)
  return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)


def _normal_ell(x, p):
  n = (x - p[:, :3]) / p[:, 3:6] ** 2
  return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)


_NORMAL = {"box": _normal_box, "cyl": _normal_cyl, "ell": _normal_ell}


# ----------------------------------------------------------------------------- candidates

def _extent(origin: np.ndarray, part, exact_boxes: bool):
  """Azimuth interval (centre, half width; half >= pi: all) and elevation interval of each
  primitive of a table seen from `origin`, and its nearest xy distance (for the range cut).
  Boxes by their footprint's corners when exact_boxes, else (like cylinders and ellipsoids) by
  their bounding vertical cylinder."""
  o = origin
  p = part.p
  if part.kind == "box" and exact_boxes:
    c, s = np.cos(p[:, 6]), np.sin(p[:, 6])
    sx = np.array([1.0, 1.0, -1.0, -1.0])[None, :] * p[:, 3:4]
    sy = np.array([1.0, -1.0, -1.0, 1.0])[None, :] * p[:, 4:5]
    cx = p[:, :1] + c[:, None] * sx - s[:, None] * sy - o[0]
    cy = p[:, 1:2] + s[:, None] * sx + c[:, None] * sy - o[1]
    # xy distance from the origin to the footprint (0 inside), in the box frame
    rx, ry = o[0] - p[:, 0], o[1] - p[:, 1]
    lx, ly = c * rx + s * ry, -s * rx + c * ry
    near = np.hypot(np.maximum(np.abs(lx) - p[:, 3], 0), np.maximum(np.abs(ly) - p[:, 4], 0))
    far = np.hypot(cx, cy).max(1)
    caz = np.arctan2(p[:, 1] - o[1], p[:, 0] - o[0])
    rel = np.mod(np.arctan2(cy, cx) - caz[:, None] + np.pi, 2 * np.pi) - np.pi
    lo, hi = rel.min(1), rel.max(1)
    center, half = caz + (lo + hi) / 2, (hi - lo) / 2
    inside = near < 0.3
    z_lo, z_hi = p[:, 2] - p[:, 5], p[:, 2] + p[:, 5]
  else:
    cxy, rad, z_lo, z_hi = bound(part.kind, p)
    dist = np.hypot(cxy[:, 0] - o[0], cxy[:, 1] - o[1])
    near, far = np.maximum(dist - rad, 0.0), dist + rad
    inside = dist <= rad + 0.3
    center = np.arctan2(cxy[:, 1] - o[1], cxy[:, 0] - o[0])
    half = np.arcsin(np.minimum(rad / np.maximum(dist, 1e-9), 1.0))
  half = np.where(inside, np.pi, half)
  zl, zh = z_lo - o[2], z_hi - o[2]
  nn = np.maximum(near, 1e-3)
  el_lo = np.where(inside, -np.pi / 2, np.arctan2(zl, np.where(zl < 0, nn, far)))
  el_hi = np.where(inside, np.pi / 2, np.arctan2(zh, np.where(zh > 0, nn, far)))
  return center, half, el_lo, el_hi, near


def candidate_pairs(origin: np.ndarray, dirs: np.ndarray, parts: list, max_range: float,
                    n_bins: int = 360, exact_boxes: bool = True
                    ) -> tuple[np.ndarray, np.ndarray]:
  """(ray, primitive) pairs to test: rays whose azimuth bin (of n_bins) and elevation fall in a
  primitive's angular extent. Primitives are numbered over the concatenated tables; pairs come
  out grouped by primitive in increasing order."""
  ext = [_extent(origin, pr, exact_boxes) for pr in parts]
  center, half, el_lo, el_hi, near = (np.concatenate([e[i] for e in ext]) for i in range(5))
  az = np.arctan2(dirs[:, 1], dirs[:, 0])
  el = np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0))
  width = 2 * np.pi / n_bins
  rbin = np.minimum(((az + np.pi) / width).astype(np.int64), n_bins - 1)
  key = rbin + (el + np.pi / 2) / np.pi * 0.999
  order = np.argsort(key)
  key = key[order]
  keep = np.where(near < max_range)[0]
  if keep.size == 0:
    return np.zeros(0, np.int64), np.zeros(0, np.int64)
  center, half = center[keep], half[keep]
  full = half >= np.pi - 1e-9
  lo = np.floor((center - half + np.pi) / width).astype(np.int64)
  hi = np.floor((center + half + np.pi) / width).astype(np.int64)
  nb = np.where(full, n_bins, np.minimum(hi - lo + 1, n_bins))
  lo = np.where(full, 0, lo)
  e_lo = (el_lo[keep] + np.pi / 2) / np.pi * 0.999
  e_hi = (el_hi[keep] + np.pi / 2) / np.pi * 0.999
  prim_rep = np.repeat(np.arange(keep.size), nb)
  offs = np.arange(nb.sum()) - np.repeat(np.cumsum(nb) - nb, nb)
  bins = np.mod(np.repeat(lo, nb) + offs, n_bins)
  first = np.searchsorted(key, bins + e_lo[prim_rep] - 1e-6)
  cnt = np.searchsorted(key, bins + e_hi[prim_rep] + 1e-6) - first
  prim2 = np.repeat(prim_rep, cnt)
  offs2 = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
  ray = order[np.repeat(first, cnt) + offs2]
  return ray, keep[prim2]


# ----------------------------------------------------------------------------- ground

def hit_ground_fixed(o: np.ndarray, d: np.ndarray, ground, max_range: float,
                     iters: int = 4) -> np.ndarray:
  """Ray/height-field distances by `iters` Newton steps on every ray from the flat-ground
  guess; a ray hits where the last step lands within 1 mm of the surface."""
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


def hit_ground(o: np.ndarray, d: np.ndarray, ground, max_range: float, iters: int = 8,
               tol: float = 1e-3) -> np.ndarray:
  """Ray/height-field distances by Newton's method from the flat-ground guess, iterating only
  the rays that have not converged (a ray hits at its first iterate within tol); rays that
  climb faster than the terrain within range can rise are skipped."""
  R = d.shape[0]
  t_out = np.full(R, np.inf)
  ring = np.linspace(-np.pi, np.pi, 48, endpoint=False)
  rad = np.linspace(2.0, max_range, 12)
  gx = o[0] + np.multiply.outer(rad, np.cos(ring)).ravel()
  gy = o[1] + np.multiply.outer(rad, np.sin(ring)).ravel()
  h_max = float(ground.height(gx, gy).max()) + 0.5
  h0 = float(ground.height(o[:1], o[1:2])[0])
  dz = d[:, 2]
  can = dz * max_range < h_max - o[2]
  idx = np.where(can)[0]
  t = np.where(dz[idx] < -1e-3, (o[2] - h0) / np.maximum(-dz[idx], 1e-3), max_range)
  t = np.minimum(t, 2 * max_range)
  for _ in range(iters):
    dd = d[idx]
    x, y = o[0] + t * dd[:, 0], o[1] + t * dd[:, 1]
    h, hx, hy = ground.height_grad(x, y)
    f = o[2] + t * dd[:, 2] - h
    done = (np.abs(f) < tol) & (t > 0)
    t_out[idx[done]] = t[done]
    keep = ~done & (t < 2 * max_range)
    if not keep.any():
      break
    fp = dd[:, 2] - hx * dd[:, 0] - hy * dd[:, 1]
    t_new = t - f / np.where(np.abs(fp) < 1e-4, -1e-4, fp)
    idx, t = idx[keep], np.clip(t_new[keep], 0.0, 2 * max_range)
  return np.where(t_out <= max_range * 1.01, t_out, np.inf)


# ----------------------------------------------------------------------------- casting

@dataclasses.dataclass
class Hits:
  """Per-ray result: t [R] (inf: no return), prim [R] (index into the concatenated parts,
  -1 ground or none), ground [R] bool, normal [R, 3] (unit, world frame), xyz [R, 3] world."""
  t: np.ndarray
  prim: np.ndarray
  ground: np.ndarray
  normal: np.ndarray
  xyz: np.ndarray


@dataclasses.dataclass(frozen=True)
class CastModel:
  """The caster's choices that a sensor fixes (each preset's output bits depend on them):
  candidate search (azimuth bins, exact box footprints or bounding circles), ground solver
  (adaptive Newton or a fixed number of steps on every ray), whether tables' `drop` loses
  returns, whether hits get surface normals."""
  n_bins: int = 360
  exact_boxes: bool = True
  adaptive_ground: bool = True
  ground_iters: int = 8
  drop: bool = True
  normals: bool = True


def cast(origin: np.ndarray, dirs: np.ndarray, parts: list, ground, max_range: float,
         rng: np.random.Generator, model: CastModel = CastModel()) -> Hits:
  """Nearest hit per ray from one origin among the ground height field and the primitive
  tables (`primitives.Prims` or `Parts`); each table's `perturb` lets rays through or scatters
  them in depth, `drop` (model.drop) loses the return of the nearest hit."""
  R = dirs.shape[0]
  if model.adaptive_ground:
    t_ground = hit_ground(origin, dirs, ground, max_range, model.ground_iters)
  else:
    t_ground = hit_ground_fixed(origin, dirs, ground, max_range, model.ground_iters)
  parts = [p for p in parts if len(p)]
  t_obj = np.full(R, np.inf)
  obj_best = np.full(R, -1, np.int64)
  if parts:
    ray_all, k_all = candidate_pairs(origin, dirs, parts, max_range, model.n_bins,
                                     model.exact_boxes)
    sizes = np.array([len(pr) for pr in parts])
    starts = np.concatenate([[0], np.cumsum(sizes)])
    cuts = np.searchsorted(k_all, starts)
    rays, ts, ids = [], [], []
    for i, pr in enumerate(parts):
      ray, k = ray_all[cuts[i]:cuts[i + 1]], k_all[cuts[i]:cuts[i + 1]] - starts[i]
      if not ray.size:
        continue
      t = pr.perturb(k, HIT[pr.kind](origin, dirs[ray], pr.p[k]), rng)
      hit = np.isfinite(t)
      rays.append(ray[hit]), ts.append(t[hit]), ids.append(k[hit] + starts[i])
    if rays:
      ray, t, k = np.concatenate(rays), np.concatenate(ts), np.concatenate(ids)
      np.minimum.at(t_obj, ray, t)
      win = t <= t_obj[ray]
      obj_best[ray[win]] = k[win]
  closer = t_obj < t_ground
  t_best = np.where(closer, t_obj, t_ground)
  prim = np.where(closer, obj_best, -1)
  if parts and model.drop:
    drop = np.concatenate([pr.drop for pr in parts])
    lost = (prim >= 0) & (rng.random(R) < drop[np.maximum(prim, 0)])
    t_best = np.where(lost, np.inf, t_best)
  t_best = np.where(t_best <= max_range, t_best, np.inf)
  ok = np.isfinite(t_best)
  prim = np.where(ok, prim, -1)
  xyz = origin[None, :] + dirs * np.where(ok, t_best, 0.0)[:, None]
  normal = np.zeros((R, 3))
  is_ground = ok & (prim < 0)
  if model.normals and is_ground.any():
    _, gx, gy = ground.height_grad(xyz[is_ground, 0], xyz[is_ground, 1])
    n = np.stack([-gx, -gy, np.ones_like(gx)], 1)
    normal[is_ground] = n / np.linalg.norm(n, axis=1, keepdims=True)
  if model.normals and parts:
    for i, pr in enumerate(parts):
      sel = np.where((prim >= starts[i]) & (prim < starts[i + 1]))[0]
      if sel.size:
        normal[sel] = _NORMAL[pr.kind](xyz[sel], pr.p[prim[sel] - starts[i]])
  return Hits(t=t_best, prim=prim, ground=is_ground, normal=normal, xyz=xyz)
