"""Procedural street world: ground, road layout, static furniture and traffic agents.

The main road follows x with a gentle sinusoidal curve; its lateral coordinate d (left of +x is
positive) decides the ground class:

  |d| <  8.5   road (40): 4 lanes of 3.5 m (right-hand traffic) + 1.5 m bike lanes
  |d| < 11.0   parking (44), where parked vehicles stand
  |d| < 14.0   sidewalk (48), pedestrians, poles and signs at its road edge
  beyond       terrain (72) with trees, fences and buildings (set back 16-22 m)

Perpendicular cross streets at intersections carry cross traffic (inbound cars queue at a stop
line, outbound cars leave); traffic lights stop the main road now and then, so vehicles (and the
ego) do stop-and-go. Vehicles follow each other with the Intelligent Driver Model, so they never
overlap. Everything is a primitive the sensor can ray cast: yaw-oriented boxes, vertical
cylinders, axis-aligned ellipsoids and the ground height field.

Moving rule: an object is *moving* in frame t when its speed, |p_t - p_{t-1}| / dt (forward
difference at t = 0), is at least `MOVING_SPEED` = 0.5 m/s; it then carries the moving id
(252 car, 253 bicyclist, 254 person, 258 truck), otherwise its static id (10, 31, 30, 18).
Parked vehicles never move; a stopped vehicle is static.

`build_world(..., movers="memory")` (memory_movers.py) adds slow, stop-and-go and briefly
occluded movers, drawn from a generator of its own; "default" builds what it always built.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.classes import (BICYCLIST, BUILDING, CAR, FENCE, PARKING, PERSON,
                                             POLE, ROAD, SIDEWALK, SIGN, TERRAIN, TRUCK, TRUNK,
                                             VEGETATION, moving_id)
from streammos_jax.synthetic import memory_movers
from streammos_jax.synthetic.primitives import PrimBuilder, Prims
from streammos_jax.synthetic.scene import DT

MOVING_SPEED = 0.5            # m/s, the moving-label threshold
SENSOR_HEIGHT = 1.73          # m above ground (KITTI)


LANE = 3.5
BIKE_EDGE, PARK_EDGE, WALK_EDGE = 8.5, 11.0, 14.0
CROSS_HALF, CROSS_WALK = 5.5, 8.0        # cross street half width, its sidewalk edge
STOP_LINE_MAIN = 9.5                     # main-road stop line, distance before the crossing
STOP_LINE_CROSS = 15.5                   # cross-street stop line, |d| from the main road axis
CROSS_LEN = 110.0                        # cross streets extend this far from the main road


# ----------------------------------------------------------------------------- geometry

@dataclasses.dataclass
class Ground:
  """Smooth height field h(x, y) = sum of gentle sinusoids (grades of a few per cent)."""
  amp: np.ndarray      # [K]
  kx: np.ndarray       # [K] rad/m
  ky: np.ndarray
  phase: np.ndarray

  @staticmethod
  def random(rng: np.random.Generator) -> "Ground":
    k = 3
    wl = rng.uniform(150.0, 400.0, k)
    ang = rng.uniform(-0.6, 0.6, k) + np.array([0.0, 0.0, np.pi / 2])
    return Ground(amp=rng.uniform(0.3, 1.5, k) * np.array([1.0, 0.7, 0.4]),
                  kx=2 * np.pi / wl * np.cos(ang), ky=2 * np.pi / wl * np.sin(ang),
                  phase=rng.uniform(0, 2 * np.pi, k))

  def height(self, x, y):
    arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
    return np.sin(arg) @ self.amp

  def height_grad(self, x, y):
    """h, dh/dx, dh/dy in one pass."""
    arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
    c = np.cos(arg) * self.amp
    return np.sin(arg) @ self.amp, c @ self.kx, c @ self.ky

  def grad(self, x, y):
    arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
    c = np.cos(arg) * self.amp
    return c @ self.kx, c @ self.ky


@dataclasses.dataclass
class Road:
  """Main road centre line y = amp * sin(2 pi x / wavelength + phase), parametrised by x."""
  amp: float
  wavelength: float
  phase: float

  def center(self, x):
    return self.amp * np.sin(2 * np.pi * x / self.wavelength + self.phase)

  def heading(self, x):
    k = 2 * np.pi / self.wavelength
    return np.arctan(self.amp * k * np.cos(k * x + self.phase))

  def to_world(self, x, d):
    """(x along, lateral d) -> world (X, Y)."""
    th = self.heading(x)
    return x - d * np.sin(th), self.center(x) + d * np.cos(th)

  def lateral(self, x, y):
    """Approximate signed lateral offset of world points from the centre line."""
    return (y - self.center(x)) * np.cos(self.heading(x))


def vehicle_shape(rng: np.random.Generator, kind: int) -> list[tuple]:
  """Local boxes (dx, dz, hx, hy, hz) of a car or truck; the same generator serves parked
  and driving vehicles, so shape alone cannot tell them apart. Returns (parts, length)."""
  if kind == CAR:
    length, width = rng.uniform(3.8, 5.0), rng.uniform(1.65, 1.95)
    hb, hc = rng.uniform(0.6, 0.9), rng.uniform(0.45, 0.65)
    clear = 0.2
    parts = [(0.0, clear + hb / 2, length / 2, width / 2, hb / 2),
             (-0.08 * length, clear + hb + hc / 2, 0.28 * length, 0.45 * width, hc / 2)]
  else:
    cab, cargo, width = rng.uniform(1.8, 2.4), rng.uniform(5.0, 8.0), rng.uniform(2.3, 2.55)
    length = cab + cargo + 0.3
    hcab, hcargo = rng.uniform(2.4, 3.0), rng.uniform(3.0, 3.8)
    parts = [(length / 2 - cab / 2, 0.4 + hcab / 2, cab / 2, width / 2, hcab / 2),
             (-length / 2 + cargo / 2, 0.5 + hcargo / 2, cargo / 2, width / 2, hcargo / 2)]
  return parts, length


# ----------------------------------------------------------------------------- agents

@dataclasses.dataclass
class Agents:
  """Trajectories of the dynamic objects: xy [T, A, 2], z [T, A], yaw [T, A], speed [T, A]."""
  sem: np.ndarray
  inst: np.ndarray
  xy: np.ndarray
  z: np.ndarray
  yaw: np.ndarray
  speed: np.ndarray

  def moving(self, t: int) -> np.ndarray:
    return self.speed[t] >= MOVING_SPEED


@dataclasses.dataclass
class World:
  """One sequence's world: ground, road, intersections, static primitives, agents, ego path."""
  ground: Ground
  road: Road
  crossings: np.ndarray                 # [K] x of the intersections
  static: dict[str, Prims]
  agent_prims: dict[str, Prims]         # geometry in the agent's local frame (cx, cy = offsets)
  agents: Agents
  ego_xy: np.ndarray                    # [T, 2]
  ego_yaw: np.ndarray                   # [T]
  ego_speed: np.ndarray                 # [T]

  # -- ground classes and remission
  def ground_class(self, x, y):
    """Semantic id and remission of ground points."""
    d = self.road.lateral(x, y)
    ad = np.abs(d)
    sem = np.where(ad < BIKE_EDGE, ROAD,
                   np.where(ad < PARK_EDGE, PARKING, np.where(ad < WALK_EDGE, SIDEWALK, TERRAIN)))
    refl = np.select([sem == ROAD, sem == PARKING, sem == SIDEWALK], [0.12, 0.16, 0.26], 0.33)
    if len(self.crossings):
      xc = self.crossings
      th = self.road.heading(xc)
      along = (np.subtract.outer(x, xc) * np.cos(th)
               + np.subtract.outer(y, self.road.center(xc)) * np.sin(th))
      near = np.min(np.abs(along), axis=-1)
      beside = ad >= BIKE_EDGE
      cross_road = beside & (near < CROSS_HALF)
      cross_walk = (ad >= WALK_EDGE) & (near >= CROSS_HALF) & (near < CROSS_WALK)
      sem = np.where(cross_road, ROAD, np.where(cross_walk, SIDEWALK, sem))
      refl = np.where(cross_road, 0.12, np.where(cross_walk, 0.26, refl))
    else:
      cross_road = np.zeros_like(ad, bool)
    # Lane markings: centre line, lane dividers (dashed) and the bike-lane edges.
    mark = (ad < 0.15) | ((np.abs(ad - LANE) < 0.08) & (np.mod(x, 9.0) < 3.0))
    mark |= np.abs(ad - BIKE_EDGE) < 0.08
    refl = np.where(mark & (ad < BIKE_EDGE + 0.2) & ~cross_road, 0.6, refl)
    return sem, refl

  def tables(self, t: int) -> list[Prims]:
    """Static then frame-t agent tables, box, cyl, ell each (`scene.SceneModel`)."""
    dyn = self.dynamic_prims(t)
    kinds = ("box", "cyl", "ell")
    return [self.static[k] for k in kinds] + [dyn[k] for k in kinds]

  @property
  def cast_ground(self) -> Ground:
    return self.ground

  def summary_fields(self) -> tuple[dict, dict]:
    return {}, {}

  def dynamic_prims(self, t: int) -> dict[str, Prims]:
    """Agent primitives placed at frame t, with moving ids where the agent moves."""
    ag = self.agents
    mov = ag.moving(t)
    out = {}
    for kind, pr in self.agent_prims.items():
      a = pr.agent
      x0, y0 = ag.xy[t, a, 0], ag.xy[t, a, 1]
      c, s = np.cos(ag.yaw[t, a]), np.sin(ag.yaw[t, a])
      p = pr.p.copy()
      p[:, 0] = x0 + c * pr.p[:, 0] - s * pr.p[:, 1]
      p[:, 1] = y0 + s * pr.p[:, 0] + c * pr.p[:, 1]
      if kind == "box":
        p[:, 2] += ag.z[t, a]
        p[:, 6] += ag.yaw[t, a]
      elif kind == "cyl":
        p[:, 2:4] += ag.z[t, a][:, None]
      else:
        p[:, 2] += ag.z[t, a]
      sem = np.where(mov[a], moving_id(pr.sem), pr.sem)
      out[kind] = dataclasses.replace(pr, p=p, sem=sem)
    return out

  def ego_poses(self) -> np.ndarray:
    """[T, 4, 4] LiDAR-to-world poses (heading from the path, pitch/roll from the ground)."""
    xy = self.ego_xy
    T = xy.shape[0]
    yaw = self.ego_yaw
    gx, gy = self.ground.grad(xy[:, 0], xy[:, 1])
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
      f = np.array([np.cos(yaw[t]), np.sin(yaw[t]), 0.0])
      f[2] = gx[t] * f[0] + gy[t] * f[1]
      f /= np.linalg.norm(f)
      n = np.array([-gx[t], -gy[t], 1.0])
      n /= np.linalg.norm(n)
      left = np.cross(n, f)
      left /= np.linalg.norm(left)
      up = np.cross(f, left)
      poses[t, :3, :3] = np.stack([f, left, up], axis=1)
      poses[t, :3, 3] = (xy[t, 0], xy[t, 1],
                         self.ground.height(xy[t, 0], xy[t, 1]) + SENSOR_HEIGHT)
    return poses


# ----------------------------------------------------------------------------- lanes

@dataclasses.dataclass
class Lane:
  """A 1-D path; u grows in the direction of travel.

  main: along the main road at lateral d, direction sign (+1: +x); straight: from `origin`
  along the unit vector `direction`.
  """
  kind: str
  d: float = 0.0
  sign: float = 1.0
  origin: tuple = (0.0, 0.0)
  direction: tuple = (1.0, 0.0)

  def pose(self, road: Road, u):
    """u -> world x, y, yaw."""
    u = np.asarray(u, np.float64)
    if self.kind == "main":
      x = self.sign * u
      wx, wy = road.to_world(x, self.d)
      yaw = road.heading(x) + (0.0 if self.sign > 0 else np.pi)
      return wx, wy, yaw
    ox, oy = self.origin
    dx, dy = self.direction
    return ox + u * dx, oy + u * dy, np.full_like(u, np.arctan2(dy, dx))


def _idm(u, v, v0, length, leader, amax, stops_u, red, hold, steps, dt):
  """Intelligent Driver Model for all vehicles at once; returns u, v histories [steps+1, A].

  leader[i]: index of the vehicle ahead in the same lane (-1 none; order never changes).
  stops_u [A, K]: stop-line positions of the front bumper (inf: none); red(step) -> [A, K] bool.
  hold [A, 2] or [A, H, 2]: time windows (s) in which the vehicle wants to stand still.
  """
  b, s0, th, bmax = 2.0, 2.0, 1.2, 5.0
  us, vs = [u.copy()], [v.copy()]
  has = leader >= 0
  li = np.where(has, leader, 0)
  hold = hold if hold.ndim == 3 else hold[:, None]
  for k in range(steps):
    t = k * dt
    holding = ((t >= hold[..., 0]) & (t < hold[..., 1])).any(axis=-1)
    want = np.where(holding, 1.0, v0)
    free = 1.0 - (v / want) ** 4
    gap = np.where(has, u[li] - length[li] / 2 - (u + length / 2), np.inf)
    dv = np.where(has, v - v[li], 0.0)
    dist = stops_u - (u + length / 2)[:, None]
    active = red(k) & (dist > -0.5) & (dist >= (v ** 2 / (2 * bmax))[:, None] - 0.5)
    dist = np.where(active, np.maximum(dist, 0.05), np.inf).min(axis=1)
    acc = free
    for g, rel in ((gap, dv), (dist, v)):
      sstar = s0 + np.maximum(0.0, v * th + v * rel / (2 * np.sqrt(amax * b)))
      acc = np.minimum(acc, free - (sstar / np.maximum(g, 0.05)) ** 2)
    acc = np.clip(amax * acc, -8.0, amax)
    v = np.maximum(v + acc * dt, 0.0)
    v = np.where(holding, np.maximum(np.minimum(v, v - 3.0 * dt), 0.0), v)   # brake to a stop
    u = u + v * dt
    us.append(u.copy())
    vs.append(v.copy())
  return np.stack(us), np.stack(vs)


# ----------------------------------------------------------------------------- world builder

def build_world(rng: np.random.Generator, frames: int, warmup: int = 30,
                density: float = 1.0, movers: str = "default") -> World:
  """Builds one sequence's world and simulates `frames` frames of traffic (after `warmup`).

  movers "memory" adds slow, stop-and-go and occluded movers (`memory_movers`) from a generator
  of its own, so "default" draws, and builds, exactly what it always did."""
  memory_movers.check_profile(movers)
  mem = movers == "memory"
  mrng = memory_movers.aux_rng(rng) if mem else None
  ground = Ground.random(rng)
  road = Road(amp=rng.uniform(0.0, 10.0), wavelength=rng.uniform(350.0, 700.0),
              phase=rng.uniform(0, 2 * np.pi))
  # Extent and event horizon do not depend on `frames` (up to 100), so a shorter sequence is
  # a prefix of a longer one with the same seed (traffic is causal).
  travel = 15.0 * (max(frames, 200) + warmup) * DT
  x_lo, x_hi = -200.0, travel + 300.0
  crossings = []
  x = rng.uniform(-40.0, 60.0)
  while x < x_hi - 40:
    crossings.append(x)
    x += rng.uniform(70.0, 140.0)
  crossings = np.array(crossings)
  near_cross = lambda xx, m: len(crossings) and np.min(np.abs(crossings - xx)) < m

  sb = PrimBuilder()
  inst = [0]

  def new_inst():
    inst[0] += 1
    return inst[0]

  def zg(px, py):
    return float(ground.height(px, py))

  def place_vehicle(builder, kind, px, py, yaw, agent=-1, z=None, refl=None):
    parts, _ = vehicle_shape(rng, kind)
    iid = new_inst()
    refl = rng.uniform(0.05, 0.6) if refl is None else refl
    for dx, dz, hx, hy, hz in parts:
      if agent < 0:
        cx, cy = px + dx * np.cos(yaw), py + dx * np.sin(yaw)
        builder.add("box", (cx, cy, zg(px, py) + dz, hx, hy, hz, yaw), kind, iid, refl)
      else:
        builder.add("box", (dx, 0.0, dz, hx, hy, hz, 0.0), kind, iid, refl, agent)
    return iid

  for side in (-1.0, 1.0):
    # Buildings with fences in the gaps.
    x = x_lo
    while x < x_hi:
      w = rng.uniform(8.0, 26.0)
      gap = rng.uniform(1.0, 10.0)
      xc = x + w / 2
      if not near_cross(xc, w / 2 + CROSS_WALK + 1.0):
        depth, height = rng.uniform(8.0, 16.0), rng.uniform(4.0, 18.0)
        front = rng.uniform(16.5, 22.0)
        bx, by = road.to_world(xc, side * (front + depth / 2))
        yaw = float(road.heading(xc))
        sb.add("box", (bx, by, zg(bx, by) + height / 2 - 0.5, w / 2, depth / 2,
                       height / 2 + 0.5, yaw), BUILDING, 0, rng.uniform(0.15, 0.5))
        if gap > 3.0 and not near_cross(x + w + gap / 2, gap / 2 + CROSS_WALK + 1.0):
          fx, fy = road.to_world(x + w + gap / 2, side * 16.0)
          fh = rng.uniform(1.0, 2.0)
          sb.add("box", (fx, fy, zg(fx, fy) + fh / 2, gap / 2, 0.05, fh / 2,
                         float(road.heading(x + w + gap / 2))), FENCE, 0, rng.uniform(0.2, 0.4))
      x += w + gap
    # Trees (trunk + noisy crown) and bushes on the terrain strip.
    x = x_lo + rng.uniform(0, 10)
    while x < x_hi:
      if not near_cross(x, CROSS_WALK + 1.5):
        tx, ty = road.to_world(x, side * rng.uniform(14.6, 15.4))
        z0, th = zg(tx, ty), rng.uniform(1.8, 3.5)
        sb.add("cyl", (tx, ty, z0 - 0.2, z0 + th + 0.5, rng.uniform(0.12, 0.25)), TRUNK, 0,
               rng.uniform(0.15, 0.3))
        a, c = rng.uniform(1.4, 3.0), rng.uniform(1.3, 2.5)
        sb.add("ell", (tx, ty, z0 + th + c * 0.8, a, a * rng.uniform(0.8, 1.2), c), VEGETATION,
               0, rng.uniform(0.3, 0.5), noisy=True)
      if rng.random() < 0.3:
        hx, hy = road.to_world(x + 3.0, side * rng.uniform(14.5, 16.0))
        r = rng.uniform(0.5, 1.2)
        sb.add("ell", (hx, hy, zg(hx, hy) + r * 0.5, r * 1.5, r, r), VEGETATION, 0,
               rng.uniform(0.3, 0.5), noisy=True)
      x += rng.uniform(7.0, 18.0)
    # Poles (street lights) and signs at the sidewalk's road edge.
    x = x_lo + rng.uniform(0, 20)
    while x < x_hi:
      if not near_cross(x, CROSS_HALF + 0.5):
        px, py = road.to_world(x, side * 11.4)
        z0 = zg(px, py)
        sb.add("cyl", (px, py, z0 - 0.2, z0 + rng.uniform(5.0, 9.0), rng.uniform(0.09, 0.15)),
               POLE, 0, 0.35)
      xs = x + rng.uniform(8.0, 20.0)
      if rng.random() < 0.6 and not near_cross(xs, CROSS_HALF + 0.5):
        px, py = road.to_world(xs, side * 11.5)
        z0, h = zg(px, py), rng.uniform(2.0, 2.8)
        sb.add("cyl", (px, py, z0 - 0.2, z0 + h, 0.04), POLE, 0, 0.35)
        sb.add("box", (px, py, z0 + h + 0.3, 0.03, rng.uniform(0.3, 0.45), 0.35,
                       float(road.heading(xs))), SIGN, 0, 0.9)
      x += rng.uniform(22.0, 40.0)
    # Parked vehicles (never move): parking lane, yaw with the traffic direction of that side.
    x = x_lo
    while x < x_hi:
      if rng.random() < 0.12:
        x += rng.uniform(10.0, 30.0)        # an empty stretch
        continue
      kind = TRUCK if rng.random() < 0.06 else CAR
      length = 5.0 if kind == CAR else 9.0
      xc = x + length / 2
      if not near_cross(xc, CROSS_HALF + length / 2 + 1.0):
        px, py = road.to_world(xc, side * rng.uniform(9.6, 9.9))
        yaw = float(road.heading(xc)) + (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
        place_vehicle(sb, kind, px, py, yaw)
      x += length + rng.uniform(0.8, 7.0) / density
  # Cross-street furniture: a traffic-light pole at each corner.
  for xc in crossings:
    for side in (-1.0, 1.0):
      for off in (-1.0, 1.0):
        th = road.heading(xc)
        bx, by = road.to_world(xc, side * (WALK_EDGE - 0.6))
        px, py = bx + off * (CROSS_HALF + 0.6) * np.cos(th), by + off * (CROSS_HALF + 0.6) * np.sin(th)
        z0 = zg(px, py)
        sb.add("cyl", (px, py, z0 - 0.2, z0 + 4.5, 0.12), POLE, 0, 0.35)
  if mem:
    occ_rows = memory_movers.add_occluders(sb, mrng, road, x_lo, x_hi, near_cross, zg,
                                           vehicle_shape, new_inst)
  static = sb.build()

  # ---- traffic
  ab = PrimBuilder()
  a_sem, a_lane, a_u, a_len, a_v0, a_amax, a_hold, a_inst, a_kind = [], [], [], [], [], [], [], [], []
  lanes: list[Lane] = []

  def lane_id(lane):
    lanes.append(lane)
    return len(lanes) - 1

  def add_agent(sem, lane, u, v0, length, amax, hold=(np.inf, np.inf), kind="veh"):
    a_sem.append(sem), a_lane.append(lane), a_u.append(u), a_v0.append(v0)
    a_len.append(length), a_amax.append(amax), a_hold.append(hold), a_kind.append(kind)
    return len(a_sem) - 1

  def rand_hold(p, t_max):
    if rng.random() < p:
      t0 = rng.uniform(0.0, t_max)
      return (t0, t0 + rng.uniform(1.5, 5.0))
    return (np.inf, np.inf)

  t_total = (max(frames, 100) + warmup) * DT       # horizon for stop events (prefix-stable)
  ego = None
  for sign in (1.0, -1.0):
    for d_abs, is_ego_lane in ((1.75, False), (5.25, sign > 0)):
      lane = lane_id(Lane("main", d=-sign * d_abs, sign=sign))
      u_lo, u_hi = (x_lo, x_hi) if sign > 0 else (-x_hi, -x_lo)
      u = u_lo + rng.uniform(0, 20)
      if is_ego_lane:
        ego = add_agent(0, lane, 0.0, rng.uniform(7.0, 15.0), 4.5, 1.8,
                        rand_hold(0.4, t_total - 4), kind="ego")
      while u < u_hi:
        if not (is_ego_lane and -30.0 < u < 12.0):      # keep room around the ego's start
          kind = TRUCK if rng.random() < 0.08 else CAR
          length = 4.6 if kind == CAR else 9.0
          v0 = rng.uniform(6.0, 15.0) if kind == CAR else rng.uniform(5.0, 11.0)
          idx = add_agent(kind, lane, u, v0, length, 1.6 if kind == CAR else 1.0,
                          rand_hold(0.15, t_total))
          parts, _ = vehicle_shape(rng, kind)
          iid = new_inst()
          refl = rng.uniform(0.05, 0.6)
          for dx, dz, hx, hy, hz in parts:
            ab.add("box", (dx, 0.0, dz, hx, hy, hz, 0.0), kind, iid, refl, idx)
          a_inst.append(iid)
        u += rng.uniform(12.0, 45.0) / density
    # Bike lane: cyclists.
    lane = lane_id(Lane("main", d=-sign * 7.75, sign=sign))
    u_lo, u_hi = (x_lo, x_hi) if sign > 0 else (-x_hi, -x_lo)
    u = u_lo + rng.uniform(0, 30)
    while u < u_hi:
      idx = add_agent(BICYCLIST, lane, u, rng.uniform(3.0, 7.0), 1.8, 1.0, rand_hold(0.1, t_total))
      iid = new_inst()
      ab.add("box", (0.0, 0.0, 0.5, 0.85, 0.06, 0.42, 0.0), BICYCLIST, iid, 0.3, idx)
      ab.add("cyl", (-0.15, 0.0, 0.8, 1.55, rng.uniform(0.17, 0.22)), BICYCLIST, iid, 0.3, idx)
      ab.add("ell", (-0.1, 0.0, 1.65, 0.11, 0.11, 0.13), BICYCLIST, iid, 0.3, idx)
      a_inst.append(iid)
      u += rng.uniform(25.0, 80.0) / density

  # Cross streets: inbound lanes queue at the stop line; outbound lanes leave the junction.
  for xc in crossings:
    th = float(road.heading(xc))
    n_vec = np.array([-np.sin(th), np.cos(th)])
    cxy = np.array(road.to_world(xc, 0.0))
    for side in (-1.0, 1.0):
      for inbound in (True, False):
        dvec = -side * n_vec if inbound else side * n_vec
        right = np.array([dvec[1], -dvec[0]])
        if inbound:
          origin = cxy + side * n_vec * CROSS_LEN + right * 1.75
        else:
          origin = cxy + side * n_vec * STOP_LINE_CROSS + right * 1.75
        lane = lane_id(Lane("straight", origin=tuple(origin), direction=tuple(dvec)))
        u = rng.uniform(0, 10) if inbound else rng.uniform(1.0, 6.0)
        first = True
        while u < CROSS_LEN - STOP_LINE_CROSS:
          hold = (0.0, rng.uniform(warmup * DT, t_total)) if (not inbound and first) else (
              np.inf, np.inf)
          kind = TRUCK if rng.random() < 0.05 else CAR
          length = 4.6 if kind == CAR else 9.0
          idx = add_agent(kind, lane, u, rng.uniform(5.0, 12.0), length, 1.5, hold,
                          kind="cross_in" if inbound else "cross_out")
          iid = new_inst()
          parts, _ = vehicle_shape(rng, kind)
          refl = rng.uniform(0.05, 0.6)
          for dx, dz, hx, hy, hz in parts:
            ab.add("box", (dx, 0.0, dz, hx, hy, hz, 0.0), kind, iid, refl, idx)
          a_inst.append(iid)
          first = False
          u += length + rng.uniform(5.0, 30.0) / density
  n_veh = len(a_sem)
  main_lanes = {i for i, ln in enumerate(lanes) if ln.kind == "main"}

  # Pedestrians: main sidewalks (both directions) and cross-street sidewalks; some stand still.
  ped_lanes = []
  for side in (-1.0, 1.0):
    for sign in (1.0, -1.0):
      ped_lanes.append((Lane("main", d=side * rng.uniform(11.6, 13.6), sign=sign),
                        (x_lo, x_hi) if sign > 0 else (-x_hi, -x_lo), 16.0))
  for xc in crossings:
    th = float(road.heading(xc))
    t_vec = np.array([np.cos(th), np.sin(th)])
    n_vec = np.array([-np.sin(th), np.cos(th)])
    cxy = np.array(road.to_world(xc, 0.0))
    for off in (-1.0, 1.0):
      for side in (-1.0, 1.0):
        for sign in (1.0, -1.0):
          origin = cxy + t_vec * off * rng.uniform(6.2, 7.5) + side * n_vec * (
              WALK_EDGE if sign > 0 else CROSS_LEN)
          ped_lanes.append((Lane("straight", origin=tuple(origin),
                                 direction=tuple(side * sign * n_vec)),
                            (0.0, CROSS_LEN - WALK_EDGE), 25.0))
  for lane, (u_lo, u_hi), spacing in ped_lanes:
    if mem and lane.kind == "main":
      lane.d = memory_movers.walk_d(lane.d)
    li = lane_id(lane)
    u = u_lo + rng.uniform(0, spacing)
    while u < u_hi:
      standing = rng.random() < 0.15
      v = 0.0 if standing else rng.uniform(0.8, 1.8)
      idx = add_agent(PERSON, li, u, v, 0.5, 0.0, rand_hold(0.3, t_total), kind="ped")
      iid = new_inst()
      h = rng.uniform(1.5, 1.9)
      r = rng.uniform(0.17, 0.25)
      refl = rng.uniform(0.2, 0.45)
      ab.add("cyl", (0.0, 0.0, 0.0, 0.82 * h, r), PERSON, iid, refl, idx)
      ab.add("ell", (0.0, 0.0, 0.9 * h, 0.1, 0.1, 0.12), PERSON, iid, refl, idx)
      a_inst.append(iid)
      u += rng.uniform(0.3, 1.7) * spacing / density
  if mem:
    ramps = memory_movers.restyle_agents(mrng, a_kind, a_sem, a_lane, main_lanes, a_lane[ego],
                                         a_v0, a_amax, a_hold, t_total, warmup * DT)

    def add_ped(side, sign, d, x, v, holds, ramp):
      idx = add_agent(PERSON, lane_id(Lane("main", d=d, sign=sign)), sign * x, v, 0.5, 0.0,
                      holds, kind="ped")
      iid = new_inst()
      memory_movers.ped_shape(ab, mrng, iid, idx)
      a_inst.append(iid)
      ramps.append(ramp)

    memory_movers.add_pedestrians(mrng, occ_rows, x_lo, x_hi, warmup * DT, add_ped)

  # ---- simulate
  sem = np.array(a_sem)
  lane_of = np.array(a_lane)
  u0 = np.array(a_u, np.float64)
  v0 = np.array(a_v0, np.float64)
  length = np.array(a_len, np.float64)
  amax = np.array(a_amax, np.float64)
  hold = memory_movers.hold_array(a_hold) if mem else np.array(a_hold, np.float64)
  kinds = np.array(a_kind)
  A = len(sem)
  steps_per_frame = 2
  dt = DT / steps_per_frame
  n_steps = (frames + warmup) * steps_per_frame
  veh = np.arange(A) < n_veh
  # Leaders: the next vehicle ahead in the same lane.
  leader = np.full(A, -1)
  for li in np.unique(lane_of[veh]):
    ids = np.where(veh & (lane_of == li))[0]
    ids = ids[np.argsort(u0[ids])]
    leader[ids[:-1]] = ids[1:]
  # Stop lines: main-road traffic lights (cycle per crossing), cross-street inbound stop line.
  K = max(len(crossings), 1)
  stops = np.full((A, K), np.inf)
  light = np.zeros((K, 3))                 # period, red duration, offset
  light[:, 0] = rng.uniform(18.0, 35.0, K)
  light[:, 1] = rng.uniform(4.0, 10.0, K)
  light[:, 2] = rng.uniform(0.0, 40.0, K)
  always = np.zeros((A, K), bool)
  for i in range(n_veh):
    lane = lanes[lane_of[i]]
    if lane.kind == "main":
      stops[i, :len(crossings)] = lane.sign * crossings - STOP_LINE_MAIN
    elif kinds[i] == "cross_in":
      stops[i, 0] = CROSS_LEN - STOP_LINE_CROSS
      always[i, 0] = True

  def red(k):
    t = k * dt
    r = np.mod(t + light[:, 2], light[:, 0]) < light[:, 1]
    return always | r[None, :]

  vu, vv = _idm(u0[veh], v0[veh] * rng.uniform(0.3, 1.0, n_veh), v0[veh], length[veh], leader[veh], np.maximum(amax[veh], 0.1),
                stops[veh], lambda k: red(k)[veh], hold[veh], n_steps, dt)
  U = np.zeros((n_steps + 1, A))
  U[:, veh] = vu
  # Pedestrians walk at their pace except in their pause window.
  tt = np.arange(n_steps + 1) * dt
  ped = ~veh
  if mem:
    pv = memory_movers.ped_speed(tt, v0[ped], hold[ped], np.array(ramps, np.float64)[ped])
  else:
    pv = np.where((tt[:, None] >= hold[None, ped, 0]) & (tt[:, None] < hold[None, ped, 1]),
                  0.0, v0[None, ped])
  U[:, ped] = u0[ped] + np.concatenate([np.zeros((1, ped.sum())), np.cumsum(pv[1:] * dt, 0)])
  U = U[warmup * steps_per_frame::steps_per_frame][:frames]          # [T, A]

  xy = np.zeros((frames, A, 2))
  yaw = np.zeros((frames, A))
  for li in np.unique(lane_of):
    ids = lane_of == li
    x, y, w = lanes[li].pose(road, U[:, ids])
    xy[:, ids, 0], xy[:, ids, 1], yaw[:, ids] = x, y, w
  z = ground.height(xy[..., 0], xy[..., 1])
  disp = np.linalg.norm(np.diff(xy, axis=0), axis=-1) / DT
  speed = np.concatenate([disp[:1], disp], axis=0) if frames > 1 else np.zeros((1, A))

  others = np.arange(A) != ego
  remap = -np.ones(A, np.int64)
  remap[others] = np.arange(A - 1)
  agent_prims = ab.build()
  for pr in agent_prims.values():
    pr.agent[:] = remap[pr.agent]
  agents = Agents(sem=sem[others], inst=np.array(a_inst), xy=xy[:, others], z=z[:, others],
                  yaw=yaw[:, others], speed=speed[:, others])
  return World(ground=ground, road=road, crossings=crossings, static=static,
               agent_prims=agent_prims, agents=agents, ego_xy=xy[:, ego], ego_yaw=yaw[:, ego],
               ego_speed=speed[:, ego])
