"""World of the `kitti` preset: a `kitti.scene` plus traffic, animated per frame.

Traffic (all vehicles follow the Intelligent Driver Model of `world.motion.idm`, so they queue,
stop at lights and never overlap): cars, vans, trucks, buses and motorcyclists in the main
road's lanes (some slow movers, stop-and-go holds), cyclists at the road edge, cross traffic at
intersections, pedestrians on the walkways (standing, pausing, walking with a leg and arm gait;
on a raised sidewalk they stand on its slab), a few crossing the road; parked vehicles on the
road edge, in parking lanes and in driveways. The ego drives one lane at 0-15 m/s (it may stand,
or stop and go), the LiDAR is mounted 1.73 +- 0.04 m above the ground with a small tilt, and
the body pitches when it brakes.

Moving rule as in `world`: a thing moves in frame t when its speed is at least 0.5 m/s.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic import classes, objects
from streammos_jax.synthetic.classes import SIDEWALK, TERRAIN, VEGETATION
from streammos_jax.synthetic.kitti import traffic as kitti_traffic
from streammos_jax.synthetic.kitti.ground import TabulatedGround
from streammos_jax.synthetic.kitti.scene import Scene, build_scene
from streammos_jax.synthetic.primitives import Parts
from streammos_jax.synthetic.scene import DT
from streammos_jax.synthetic.world.layout import MOVING_SPEED, Lane, path_frame, without_ego
from streammos_jax.synthetic.world.motion import idm, lane_leaders
_MOVING = classes.moving_lut()
_ROUGH = np.zeros(260)
_ROUGH[[VEGETATION, TERRAIN]] = 0.03
# Persons and cyclists (textile, hair, skin, bicycle frames) read remission 0 on a share of their
# returns that grows with range: +1.1 % per m beyond 11 m, at most +50 % (on top of the sensor's
# zero_rate). Fitted to the real KITTI pedestrians and cyclists of kitti-instances (1 % zeros at
# 9 m, 16 % at 20-30 m, 28 % at 34 m, 54 % at 55 m; `realism.instances`).
_ZERO_SLOPE = np.zeros(260)
_ZERO_SLOPE[[classes.PERSON, classes.BICYCLIST, classes.MOVING_ID[classes.PERSON],
             classes.MOVING_ID[classes.BICYCLIST]]] = 0.011
ZERO_START, ZERO_MAX = 11.0, 0.5

@dataclasses.dataclass
class Track:
  """Trajectories [T, A] of the agents: xy [T, A, 2], z, yaw, speed, gait phase and scale."""
  sem: np.ndarray
  xy: np.ndarray
  z: np.ndarray
  yaw: np.ndarray
  speed: np.ndarray
  phase: np.ndarray
  gait: np.ndarray


@dataclasses.dataclass
class KittiWorld:
  scene: Scene
  static_parts: list
  agent_parts: list           # Parts tables in the agents' local frames
  track: Track
  ego_xy: np.ndarray
  ego_yaw: np.ndarray
  ego_speed: np.ndarray
  mount: np.ndarray           # height (m), pitch, roll (rad)
  cast_ground: object = None  # tabulated copy of the ground for the ray caster

  @property
  def ground(self):
    return self.scene.ground

  def ground_material(self, x, y):
    return self.scene.gmap.material(x, y)

  def part_roughness(self, sem):
    """Range-noise roughness (m) of things' returns by semantic id."""
    return _ROUGH[np.clip(sem, 0, 259)]

  def part_zero_rate(self, sem, r):
    """Extra share of returns at range r (m) that read remission 0, by semantic id."""
    return np.clip(_ZERO_SLOPE[np.clip(sem, 0, 259)] * (r - ZERO_START), 0.0, ZERO_MAX)

  def tables(self, t: int) -> list:
    """Static then frame-t agent tables (`scene.SceneModel`)."""
    return self.static_parts + self.dynamic_parts(t)

  def summary_fields(self) -> tuple[dict, dict]:
    return {"scene": self.scene.kind}, {"mount_height": float(self.mount[0])}

  def dynamic_parts(self, t: int) -> list:
    """Agent parts placed at frame t (gait applied), moving ids where the agent moves."""
    tr = self.track
    out = []
    for pr in self.agent_parts:
      if not len(pr):
        continue
      a = pr.agent
      sw = np.sin(tr.phase[t, a] + pr.swing[:, 2]) * tr.gait[t, a]
      lx = pr.p[:, 0] + pr.swing[:, 0] * sw
      dz = pr.swing[:, 1] * sw + tr.z[t, a]
      c, s = np.cos(tr.yaw[t, a]), np.sin(tr.yaw[t, a])
      p = pr.p.copy()
      p[:, 0] = tr.xy[t, a, 0] + c * lx - s * pr.p[:, 1]
      p[:, 1] = tr.xy[t, a, 1] + s * lx + c * pr.p[:, 1]
      if pr.kind == "box":
        p[:, 2] += dz
        p[:, 6] += tr.yaw[t, a]
      elif pr.kind == "cyl":
        p[:, 2] += dz
        p[:, 3] += dz
      else:
        p[:, 2] += dz
      moving = tr.speed[t, a] >= MOVING_SPEED
      out.append(pr.replace(p=p, sem=np.where(moving, _MOVING[pr.sem], pr.sem)))
    return out

  def ego_poses(self) -> np.ndarray:
    """[T, 4, 4] LiDAR-to-world poses: path heading, ground slope, mount tilt, braking pitch."""
    xy, yaw = self.ego_xy, self.ego_yaw
    T = xy.shape[0]
    gx, gy = self.ground.grad(xy[:, 0], xy[:, 1])
    acc = np.gradient(self.ego_speed) / DT if T > 1 else np.zeros(T)
    h, pitch0, roll = self.mount
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
      pitch = pitch0 + np.deg2rad(0.3) * np.clip(acc[t], -4.0, 4.0)
      cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
      ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
      rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
      poses[t, :3, :3] = path_frame(yaw[t], gx[t], gy[t]) @ ry @ rx
      z = self.ground.height(np.array([xy[t, 0]]), np.array([xy[t, 1]]))[0]
      poses[t, :3, 3] = (xy[t, 0], xy[t, 1], z + h)
    return poses


EGO_MODES = ("cruise", "stop_and_go", "standing")


def stand_on_slabs(boxes: Parts, xy: np.ndarray, z: np.ndarray) -> np.ndarray:
  """Heights [...] that pedestrians at xy [..., 2] stand at: the top of the raised sidewalk slab
  (a `SIDEWALK` box of `kitti.props.Props.sidewalk`) under them, else the ground height z."""
  slab = boxes.p[boxes.sem == SIDEWALK]
  if not len(slab) or not xy.size:
    return z
  flat, zf = xy.reshape(-1, 2), z.reshape(-1).copy()
  c, s = np.cos(slab[:, 6]), np.sin(slab[:, 6])
  for k in range(0, len(flat), 4096):
    dx = flat[k:k + 4096, None, 0] - slab[None, :, 0]
    dy = flat[k:k + 4096, None, 1] - slab[None, :, 1]
    inside = ((np.abs(c * dx + s * dy) <= slab[:, 3]) & (np.abs(-s * dx + c * dy) <= slab[:, 4]))
    top = np.where(inside, slab[:, 2] + slab[:, 5], -np.inf).max(axis=1)
    zf[k:k + 4096] = np.maximum(zf[k:k + 4096], top)
  return zf.reshape(z.shape)


def build_kitti_world(rng: np.random.Generator, frames: int, warmup: int = 30,
                      density: float = 1.0, scene_kind: str | None = None,
                      ego_mode: str | None = None) -> KittiWorld:
  """One sequence's scene, parked things, traffic simulated over `frames` frames. ego_mode:
  cruise (stops only at red lights), stop_and_go (also stands 1.5-6 s within the sequence),
  standing (waits the whole sequence); None draws one (0.55 / 0.35 / 0.1)."""
  horizon = max(frames, 100) + warmup
  x_lo, x_hi = -150.0, 15.0 * horizon * DT + 150.0
  scene = build_scene(rng, x_lo, x_hi, scene_kind)
  cfg = kitti_traffic.TRAFFIC[scene.kind]
  road, gmap = scene.road, scene.gmap
  ag = kitti_traffic.Agents(rng)
  inst0 = 10_000                                   # static things: instance ids from here
  t_total = horizon * DT
  kitti_traffic.parked(rng, scene, inst0, density)
  plus = [i for i, (_, s) in enumerate(scene.lanes) if s > 0]
  ego_lane = int(rng.integers(0, len(plus)))
  ego_v0 = 0.0
  stop_u = []
  ego = -1
  d_ego = scene.lanes[plus[ego_lane]][0]
  for li, (d, sign) in enumerate(scene.lanes):
    lane = ag.lane(Lane("main", d=d, sign=sign))
    lo, hi = (x_lo, x_hi) if sign > 0 else (-x_hi, -x_lo)
    is_ego = li == plus[ego_lane]
    # Lanes right beside the ego's carry half the traffic: a passing car 3-4 m away returns as
    # many points as 20 cars at 15 m, and such passes dominated the moving points otherwise.
    thin = 2.0 if (not is_ego and abs(d - d_ego) < 4.6) else 1.0
    if is_ego:
      mode = ego_mode or str(rng.choice(EGO_MODES, p=[0.55, 0.35, 0.1]))
      ego_v0 = 0.3 if mode == "standing" else rng.uniform(*cfg["ego"])
      if mode == "standing":
        hold = (0.0, np.inf)
      elif mode == "stop_and_go":
        t0 = rng.uniform(warmup * DT, warmup * DT + max(frames * DT - 2.0, 0.5))
        hold = (t0, t0 + rng.uniform(1.5, 6.0))
      else:
        hold = (np.inf, np.inf)
      ego = ag.add(0, lane, 0.0, ego_v0, 4.5, 1.8, hold, "ego")
    u = lo + rng.uniform(0.0, 30.0)
    same_dir = sign > 0
    while u < hi:
      # Nothing starts beside the ego; in its lane, followers are slower and leaders faster,
      # so that (as in KITTI) things rarely stay within a few metres of the sensor.
      if not (same_dir and -35.0 < u < 30.0):
        kind = kitti_traffic.vehicle_kind(rng, scene.kind)
        parts, length, _ = kitti_traffic.thing(rng, kind)
        v0 = rng.uniform(*cfg["v"])
        if scene.kind != "highway" and rng.random() < 0.06:
          v0 = rng.uniform(1.0, 3.0)                 # slow movers: creeping, searching
        if is_ego:
          v0 = max(min(v0, 0.8 * ego_v0), 1.0) if u < 0 else max(v0, ego_v0 + 1.5)
        ag.add(kind, lane, u, v0, length, 1.0 if kind in (classes.TRUCK, classes.BUS) else 1.6,
               ag.hold(0.15, t_total), "veh", parts)
      u += rng.uniform(*cfg["gap"]) * thin / density
    stop_u.append(sign * gmap.crossings - (gmap.cross_half + 4.0) if len(gmap.crossings)
                  else np.zeros(0))
  if cfg["bike"] is not None:
    for si, sign in ((0, 1.0), (1, -1.0)):
      ds = [s.bike_d for s in scene.stretches[si] if np.isfinite(s.bike_d)]
      if not ds:
        continue
      lane = ag.lane(Lane("main", d=-sign * float(np.median(ds)), sign=sign))
      lo, hi = (x_lo, x_hi) if sign > 0 else (-x_hi, -x_lo)
      u = lo + rng.uniform(0.0, 60.0)
      while u < hi:
        if sign > 0 and -35.0 < u < 30.0:
          u += 10.0
          continue
        parts, length, _ = objects.cyclist(rng)
        ag.add(classes.BICYCLIST, lane, u, rng.uniform(2.5, 7.0), length, 1.0,
               ag.hold(0.1, t_total), "veh", parts, stride=2.0)
        u += rng.uniform(*cfg["bike"]) / density
      stop_u.append(sign * gmap.crossings - (gmap.cross_half + 4.0) if len(gmap.crossings)
                    else np.zeros(0))
  kitti_traffic.cross_traffic(rng, scene, ag, t_total, stop_u)
  n_veh = len(ag.rows)
  if cfg["ped"] is not None:
    kitti_traffic.pedestrians(rng, scene, ag, cfg["ped"], density, t_total)
  return _simulate(rng, scene, ag, n_veh, ego, stop_u, frames, warmup)


def _simulate(rng, scene, ag: kitti_traffic.Agents, n_veh, ego, stop_u, frames,
              warmup) -> KittiWorld:
  rows = ag.rows
  A = len(rows)
  col = lambda k, dt=np.float64: np.array([r[k] for r in rows], dt)
  sem, lane_of, u0, v0 = col("sem", np.int64), col("lane", np.int64), col("u"), col("v0")
  length, amax, stride = col("len"), col("amax"), col("stride")
  hold = np.array([r["hold"] for r in rows], np.float64).reshape(A, 2)
  steps_per_frame = 2
  dt = DT / steps_per_frame
  n_steps = (frames + warmup) * steps_per_frame
  veh = np.arange(A) < n_veh
  leader = lane_leaders(lane_of, u0, veh)
  K = max(max((len(s) for s in stop_u), default=0), 1)
  stops = np.full((A, K), np.inf)
  always = np.zeros((A, K), bool)
  for i in range(n_veh):
    su = stop_u[lane_of[i]] if lane_of[i] < len(stop_u) else np.zeros(0)
    stops[i, :len(su)] = su
    if rows[i]["kind"] == "cross_in":
      always[i, :len(su)] = True
  light = np.stack([rng.uniform(18.0, 35.0, K), rng.uniform(4.0, 10.0, K),
                    rng.uniform(0.0, 40.0, K)], 1)

  def red(k):
    r = np.mod(k * dt + light[:, 2], light[:, 0]) < light[:, 1]
    return (always | r[None, :])[veh]

  vu, _ = idm(u0[veh], v0[veh] * rng.uniform(0.3, 1.0, n_veh), v0[veh], length[veh],
              leader[veh], np.maximum(amax[veh], 0.1), stops[veh], red, hold[veh], n_steps, dt)
  U = np.zeros((n_steps + 1, A))
  U[:, veh] = vu
  tt = np.arange(n_steps + 1) * dt
  ped = ~veh
  pv = np.where((tt[:, None] >= hold[None, ped, 0]) & (tt[:, None] < hold[None, ped, 1]), 0.0,
                v0[None, ped])
  U[:, ped] = u0[ped] + np.concatenate([np.zeros((1, ped.sum())), np.cumsum(pv[1:] * dt, 0)])
  U = U[warmup * steps_per_frame::steps_per_frame][:frames]
  xy = np.zeros((frames, A, 2))
  yaw = np.zeros((frames, A))
  for li in np.unique(lane_of):
    ids = lane_of == li
    x, y, w = ag.lanes[li].pose(scene.road, U[:, ids])
    xy[:, ids, 0], xy[:, ids, 1], yaw[:, ids] = x, y, w
  z = scene.ground.height(xy[..., 0], xy[..., 1])
  static = scene.builder.build()
  walkers = np.array([r["kind"] == "ped" for r in rows], bool)
  z[:, walkers] = stand_on_slabs(static["box"], xy[:, walkers], z[:, walkers])
  disp = np.linalg.norm(np.diff(xy, axis=0), axis=-1) / DT
  speed = np.concatenate([disp[:1], disp], axis=0) if frames > 1 else np.zeros((1, A))
  dist = U - U[:1]
  phase = 2 * np.pi * dist / stride[None, :] + rng.uniform(0, 2 * np.pi, A)[None, :]
  gait = np.clip(speed / 1.2, 0.0, 1.0)
  others, remap = without_ego(A, ego)
  parts = ag.b.build()
  for pr in parts.values():
    pr.agent[:] = remap[pr.agent]
  track = Track(sem[others], xy[:, others], z[:, others], yaw[:, others], speed[:, others],
                phase[:, others], gait[:, others])
  mount = np.array([1.73 + rng.uniform(-0.04, 0.04), np.deg2rad(rng.normal(0.0, 0.2)),
                    np.deg2rad(rng.normal(0.0, 0.2))])
  ex, ey = xy[:, ego, 0], xy[:, ego, 1]
  reach = 82.0
  cast_ground = TabulatedGround(scene.ground, ex.min() - reach, ex.max() + reach,
                                ey.min() - reach, ey.max() + reach)
  return KittiWorld(scene, [static[k] for k in ("box", "cyl", "ell")],
                    [parts[k] for k in ("box", "cyl", "ell")], track, xy[:, ego], yaw[:, ego],
                    speed[:, ego], mount, cast_ground)
