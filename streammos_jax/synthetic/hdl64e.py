"""The Velodyne HDL-64E of KITTI as the `kitti` preset sees it, calibrated on real scans.

Geometry (measured on the 40 real scans of ../shared/data, see docs/RESULTS.md):

- 64 lasers in two blocks. The elevation of a real point seen from the LiDAR origin follows
  el = e0 + c / r: each laser sits c metres above the origin (HDL-64E vertical offset
  correction). `ELEVATION_DEG` holds e0 (median of el - c/r over all points of a ring, c fixed
  as in `VERT_OFFSET_M`): upper block +1.93 .. -8.70 deg (~0.34 deg apart, c ~0.21 m), lower block
  -9.00 .. -24.43 deg (~0.50 deg apart, c ~0.12 .. 0.06 m). Apparent point elevations then span
  about +2.5 .. -23.7 deg per ring median, as in the real scans.
- Rings come one after the other, top ring first; within a ring the azimuth grows
  counter-clockwise from about 0 deg (straight ahead) through +-180 back to 0, as in KITTI's .bin
  files, so the ring of a point can be derived from the scan order (`realism.rings_from_order`).
- 2172 firings per ring and turn, as in KITTI: steps of 0.181 deg with a half step after every
  fifth (real rings: a median step of 0.179 deg, every sixth step about 0.09 deg, up to 2171
  points in a full ring); a random azimuth phase per sweep, 10 Hz, max range 80 m (the real
  scans' maximum is 76.6-80.6 m).
- The ego car hides the lowest rings behind, at the front and at two roof-rack posts
  (`SELF_OCCLUSION`, read off the real scans' per-ring azimuth coverage).
- Motion compensated like KITTI's scans: the sensor spins clockwise (the column just right of
  ahead fires first), each 45 deg sector is cast from the pose at its firing time and every
  point is expressed in the frame's (mid-sweep) pose. This reproduces the real rings' elevation
  seam straight ahead that grows with ego speed (0.6 deg on ring 33 at 5.6 m/s in sequence 05).

Returns: range noise (Gaussian plus per-material roughness); a return is lost with a base rate
plus a detection model (dark, far and grazing surfaces return too little light, `p50`);
remission = albedo x texture x range/incidence fall-off minus a floor, quantised to 0.01, and
3 % of returns read 0 whatever they hit, so that far and dark returns read 0 as in KITTI (8 %
zeros overall: 4-6 % within 30 m, 18 % at 30-40 m, 45 % at 40-50 m); persons and cyclists read 0
on a further share that grows with range (`KittiWorld.part_zero_rate`). SemanticKITTI leaves most
sparse far points unlabelled; so does the simulator (label 0 with probability (r - 45) / 30,
at most 0.7).
"""
from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation

from streammos_jax.synthetic import primitives, raycast
from streammos_jax.synthetic import sensor as sensor_lib
from streammos_jax.synthetic.sensor import SensorSpec

ELEVATION_DEG = np.array([
    1.93, 1.57, 1.30, 0.87, 0.58, 0.18, -0.09, -0.45, -0.80, -1.20, -1.49, -1.83, -2.21, -2.55,
    -2.87, -3.23, -3.54, -3.93, -4.21, -4.58, -4.91, -5.25, -5.60, -5.95, -6.32, -6.67, -6.99,
    -7.28, -7.67, -8.05, -8.30, -8.70, -9.00, -9.54, -10.02, -10.42, -10.89, -11.52, -12.02,
    -12.46, -12.92, -13.35, -13.90, -14.43, -15.01, -15.46, -15.96, -16.32, -16.94, -17.47,
    -18.04, -18.50, -19.00, -19.40, -19.86, -20.41, -20.91, -21.52, -21.99, -22.39, -22.83,
    -23.46, -23.95, -24.43])
VERT_OFFSET_M = np.r_[np.linspace(0.21, 0.193, 32), np.linspace(0.12, 0.06, 32)]
BLOCKS = (slice(0, 32), slice(32, 64))

# (first ring, azimuth from, azimuth to) in degrees: rays the ego vehicle and its rack block.
SELF_OCCLUSION = ((52, 155.0, 180.0), (52, -180.0, -155.0), (55, 146.0, 155.0),
                  (55, -155.0, -149.0), (49, -80.0, -66.0), (57, -11.0, 11.0),
                  (60, -19.0, 19.0), (57, 130.0, 139.0), (61, 39.0, 47.0), (63, -34.0, -19.0),
                  (63, 19.0, 30.0))


KittiSensor = sensor_lib.kitti_sensor       # the HDL-64E's SensorSpec (old name)


@functools.lru_cache(maxsize=4)
def ray_table(columns: int = 2172) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
  """Ring-major rays in KITTI order: elevation [64], azimuth [C] (rad, counter-clockwise from
  +x starting just after 0; unit steps with a half step after every fifth) and the
  self-occlusion mask [64, C] (True: blocked)."""
  el = np.deg2rad(ELEVATION_DEG)
  k = np.arange(columns)
  pos = 5.5 * (k // 6) + k % 6
  az = 2 * np.pi * (pos + 0.25) / (5.5 * columns / 6)
  az = np.where(az > np.pi, az - 2 * np.pi, az)
  azd = np.degrees(az)
  ring = np.arange(64)[:, None]
  blocked = np.zeros((64, columns), bool)
  for r0, a0, a1 in SELF_OCCLUSION:
    blocked |= (ring >= r0) & (azd[None, :] >= a0) & (azd[None, :] <= a1)
  return el, az, blocked


def directions(columns: int, phase: float) -> tuple[np.ndarray, np.ndarray]:
  """Unit directions [64 * C, 3] (LiDAR frame, ring-major) with the azimuth advanced by `phase`
  rad, and the self-occlusion mask [64 * C]."""
  el, az, blocked = ray_table(columns)
  az = az[None, :] + phase
  ce = np.cos(el)[:, None]
  d = np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)[:, None] + 0 * az], -1)
  return d.reshape(-1, 3), blocked.reshape(-1)


def remission(albedo: np.ndarray, cos_inc: np.ndarray, r: np.ndarray, sp: SensorSpec,
              rng: np.random.Generator, zero_p: np.ndarray | float | None = None) -> np.ndarray:
  """Measured remission: falls off with range, faster at grazing incidence; floor and 0.01
  quantisation make far, dark and grazing returns read 0, and so does a share zero_p of the
  returns (default: the sensor's zero_rate)."""
  r_eff = r / (0.35 + 0.65 * np.sqrt(np.clip(cos_inc, 0.0, 1.0)))
  fall = 1.0 / (1.0 + (r_eff / sp.rem_range) ** 6)
  rem = albedo * fall - sp.rem_floor + rng.normal(0.0, 0.01, albedo.size)
  zero_p = sp.zero_rate if zero_p is None else zero_p
  rem = np.where(rng.random(albedo.size) < zero_p, 0.0, rem)
  return np.round(np.clip(rem, 0.0, 1.0), 2)


def detected(albedo: np.ndarray, cos_inc: np.ndarray, r: np.ndarray, sp: SensorSpec,
             rng: np.random.Generator, base_drop: float) -> np.ndarray:
  """Whether each return is detected: received power ~ albedo cos / r^2."""
  power = albedo * np.maximum(cos_inc, 0.03) / np.maximum(r / 10.0, 0.1) ** 2
  p_lost = base_drop + (1.0 - base_drop) / (1.0 + (power / sp.p50) ** 2)
  return rng.random(albedo.size) >= p_lost


@functools.lru_cache(maxsize=4)
def sector_rays(columns: int, sectors: int) -> tuple[np.ndarray, list]:
  """Sweep-time offset of each column (frames, -0.5 .. 0.5: the HDL-64E spins clockwise, so the
  column just right of ahead fires first) and, per (sector, block), the unblocked ray indices."""
  _, az, blocked = ray_table(columns)
  frac = np.mod(-np.degrees(az), 360.0) / 360.0 - 0.5
  sec = np.minimum(((frac + 0.5) * sectors).astype(np.int64), sectors - 1)
  idx = np.arange(64 * columns).reshape(64, columns)
  out = []
  for k in range(sectors):
    for block in BLOCKS:
      cols = sec == k
      rows = idx[block][:, cols].reshape(-1)
      out.append((k, block, rows[~blocked.reshape(-1)[rows]]))
  return frac, out


def sweep_pose(poses: np.ndarray, t: int, f: float) -> np.ndarray:
  """LiDAR pose at frame t + f (f in frames), interpolated (or extrapolated at the ends)
  between neighbouring frame poses: position linearly, rotation along the geodesic."""
  T = len(poses)
  if T == 1 or f == 0.0:
    return poses[t]
  a, b = (t, t + 1) if (f > 0 and t + 1 < T) or t == 0 else (t - 1, t)
  s = (t + f - a) / (b - a)
  pa, pb = poses[a], poses[b]
  rel = Rotation.from_matrix(pa[:3, :3].T @ pb[:3, :3]).as_rotvec()
  out = np.eye(4)
  out[:3, :3] = pa[:3, :3] @ Rotation.from_rotvec(s * rel).as_matrix()
  out[:3, 3] = pa[:3, 3] + s * (pb[:3, 3] - pa[:3, 3])
  return out


def simulate_frame(world, poses: np.ndarray, t: int, sp: SensorSpec,
                   rng: np.random.Generator, base_drop: float | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
  """One sweep of frame t (poses [T, 4, 4]: LiDAR -> world at the frames' mid-sweep times):
  points [N, 4] float32 and SemanticKITTI labels [N] uint32, ring by ring in KITTI order.

  Motion compensated like KITTI's scans: each azimuth sector is cast from the pose at its firing
  time and its points are expressed in the frame's pose (things stand still within a sweep)."""
  base_drop = sp.dropout if base_drop is None else base_drop
  phase = rng.uniform(-0.25, 0.25) * 2 * np.pi / (5.5 * sp.columns / 6)
  dirs_l, _ = directions(sp.columns, phase)
  _, groups = sector_rays(sp.columns, sp.sectors)
  parts = world.tables(t)
  attrs = primitives.concat(parts)
  R = dirs_l.shape[0]
  t_hit = np.full(R, np.inf)
  prim = np.full(R, -1, np.int64)
  normal = np.zeros((R, 3))
  xyz = np.zeros((R, 3))
  dirs_w = np.zeros((R, 3))
  pose_of = {}
  for k, block, rows in groups:
    if k not in pose_of:
      pose_of[k] = sweep_pose(poses, t, (k + 0.5) / sp.sectors - 0.5)
    ps = pose_of[k]
    rot = ps[:3, :3]
    dl = dirs_l[rows]
    # (a BLAS matmul of this thin shape is slow on a busy 2-core machine; broadcast instead)
    dw = dl[:, :1] * rot[:, 0] + dl[:, 1:2] * rot[:, 1] + dl[:, 2:] * rot[:, 2]
    origin = ps[:3, 3] + rot[:, 2] * float(VERT_OFFSET_M[block].mean())
    h = raycast.cast(origin, dw, parts, world.cast_ground, sp.max_range, rng, sp.cast)
    t_hit[rows], prim[rows], normal[rows], xyz[rows], dirs_w[rows] = (h.t, h.prim, h.normal,
                                                                      h.xyz, dw)
  ref = poses[t]
  idx = np.where(np.isfinite(t_hit))[0]
  b = prim[idx]
  obj = b >= 0
  gi = np.where(~obj)[0]
  g_sem, g_alb, g_rough = world.ground_material(xyz[idx[gi], 0], xyz[idx[gi], 1])
  sem = np.zeros(idx.size, np.int64)
  inst = np.zeros(idx.size, np.int64)
  alb = np.zeros(idx.size)
  rough = np.zeros(idx.size)
  sem[gi], alb[gi], rough[gi] = g_sem, g_alb, g_rough
  oi = np.where(obj)[0]
  if oi.size:
    sem[oi], inst[oi], alb[oi] = attrs["sem"][b[oi]], attrs["inst"][b[oi]], attrs["albedo"][b[oi]]
    rough[oi] = world.part_roughness(sem[oi])
  alb = alb * np.exp(rng.normal(0.0, 0.22, idx.size))
  dw = dirs_w[idx]
  cos_inc = np.abs(np.einsum("ij,ij->i", dw, normal[idx]))
  r = t_hit[idx]
  det = detected(alb, cos_inc, r, sp, rng, base_drop)
  rem = remission(alb, cos_inc, r, sp, rng, sp.zero_rate + world.part_zero_rate(sem, r))
  noise = rng.normal(0.0, 1.0, idx.size) * np.hypot(sp.range_noise + 0.0004 * r, rough)
  pw = xyz[idx] + dw * noise[:, None] - ref[:3, 3]
  rr = ref[:3, :3]
  p = pw[:, :1] * rr[0] + pw[:, 1:2] * rr[1] + pw[:, 2:] * rr[2]          # rr.T @ pw
  det &= np.hypot(p[:, 0], p[:, 1]) >= sp.min_range
  # SemanticKITTI leaves most sparse far points unlabelled (0): median range 58 m.
  unl = rng.random(idx.size) < np.clip((r - 45.0) / 30.0, 0.0, 0.7)
  sem = np.where(unl, 0, sem)
  inst = np.where(unl, 0, inst)
  sel = det
  points = np.concatenate([p[sel], rem[sel, None]], axis=1).astype(np.float32)
  labels = (sem[sel].astype(np.uint32) & 0xFFFF) | (inst[sel].astype(np.uint32) << 16)
  return points, labels
