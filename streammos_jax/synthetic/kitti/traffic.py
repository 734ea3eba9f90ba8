"""Traffic of the `kitti` preset: who drives, parks and walks where (`kitti.world` animates it).

Vehicles (cars, vans, trucks, buses, motorcyclists) and cyclists are IDM agents in lanes;
pedestrians walk at their own pace with pauses; parked vehicles are static props with
instance ids from `inst0`. Densities per scene kind are in `TRAFFIC`.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic import classes, objects
from streammos_jax.synthetic.kitti.scene import Scene
from streammos_jax.synthetic.primitives import PartBuilder
from streammos_jax.synthetic.world.layout import Lane

# Per scene: vehicle spacing (m) per lane, their desired speeds (m/s), ego speeds, pedestrian
# spacing on walkways (m), cyclist spacing (m).
TRAFFIC = {
    "residential": dict(gap=(55.0, 200.0), v=(5.0, 11.0), ego=(3.0, 9.0), ped=(30.0, 100.0),
                        bike=(120.0, 350.0)),
    "city": dict(gap=(35.0, 120.0), v=(5.0, 13.0), ego=(4.0, 12.0), ped=(20.0, 80.0),
                 bike=(120.0, 350.0)),
    "highway": dict(gap=(30.0, 100.0), v=(14.0, 25.0), ego=(10.0, 15.0), ped=None, bike=None),
}


class Agents:
  """Collects agents (IDM vehicles or constant-pace pedestrians) before simulation."""

  def __init__(self, rng):
    self.rng, self.rows, self.lanes, self.b = rng, [], [], PartBuilder()
    self.inst = 0

  def lane(self, lane: Lane) -> int:
    self.lanes.append(lane)
    return len(self.lanes) - 1

  def add(self, sem, lane, u, v0, length, amax, hold, kind, parts=None, stride=1.4):
    a = len(self.rows)
    self.rows.append(dict(sem=sem, lane=lane, u=u, v0=v0, len=length, amax=amax, hold=hold,
                          kind=kind, stride=stride))
    if parts is not None:
      self.inst += 1
      objects.place(self.b, parts, sem, self.inst, 0.0, 0.0, 0.0, 0.0, agent=a)
    return a

  def hold(self, p, t_max):
    if self.rng.random() < p:
      t0 = self.rng.uniform(0.0, t_max)
      return (t0, t0 + self.rng.uniform(1.5, 6.0))
    return (np.inf, np.inf)


def vehicle_kind(rng, scene_kind):
  u = rng.random()
  if scene_kind == "residential":                  # no trucks or buses in the side streets
    return classes.CAR if u < 0.92 else (classes.OTHER_VEHICLE if u < 0.98
                                         else classes.MOTORCYCLIST)
  if u < 0.84:
    return classes.CAR
  if u < 0.91:
    return classes.OTHER_VEHICLE
  if u < 0.96:
    return classes.TRUCK
  if u < 0.99:
    return classes.BUS if scene_kind == "city" else classes.TRUCK
  return classes.MOTORCYCLIST


def thing(rng, kind):
  if kind == classes.MOTORCYCLIST:
    return objects.cyclist(rng, motor=True)
  return objects.vehicle(rng, kind)


def parked(rng, scene: Scene, inst0: int, density: float) -> None:
  """Parked vehicles (static ids, never move) on the road edge, parking lanes, driveways."""
  p_inst = inst0
  road = scene.road
  for si, side in enumerate((-1.0, 1.0)):
    for st in scene.stretches[si]:
      if not np.isfinite(st.park_d) or rng.random() < 0.25:
        continue
      x = st.x0 + rng.uniform(0.0, 4.0)
      while x < st.x1:
        kind = classes.CAR if rng.random() < 0.93 else (
            classes.OTHER_VEHICLE if rng.random() < 0.6 else classes.TRUCK)
        parts, length, _ = objects.vehicle(rng, kind)
        xc = x + length / 2
        if xc + length / 2 < st.x1 and not scene.gmap.near_crossing(xc, scene.gmap.cross_half
                                                                    + length / 2 + 2.0):
          wx, wy = road.to_world(xc, side * (st.park_d + rng.normal(0.0, 0.1)))
          yaw = float(road.heading(xc)) + (0.0 if side < 0 else np.pi) + rng.normal(0.0, 0.03)
          z = float(scene.ground.height(np.array([wx]), np.array([wy]))[0])
          p_inst += 1
          objects.place(scene.builder, parts, kind, p_inst, float(wx), float(wy), z, yaw)
        x += length + (rng.uniform(0.6, 6.0) if rng.random() < 0.5
                       else rng.uniform(6.0, 40.0)) / density
  if scene.kind == "residential":
    for si, side in enumerate((-1.0, 1.0)):
      for st in scene.stretches[si]:
        for x in np.arange(st.x0 + 5.0, st.x1, 18.0):
          if rng.random() < 0.15 and not scene.gmap.near_crossing(x, scene.gmap.cross_half + 4):
            parts, _, _ = objects.car(rng)
            lot = scene.gmap.road_half + 5.0
            wx, wy = road.to_world(x, side * (lot + rng.uniform(1.0, 3.0)))
            z = float(scene.ground.height(np.array([wx]), np.array([wy]))[0])
            p_inst += 1
            objects.place(scene.builder, parts, classes.CAR, p_inst, float(wx), float(wy), z,
                          float(road.heading(x)) + side * np.pi / 2 + rng.normal(0, 0.1))


def cross_traffic(rng, scene: Scene, ag: Agents, t_total: float, stop_u: list) -> None:
  """Inbound lanes queue at the stop line; outbound lanes leave the junction."""
  road, gmap = scene.road, scene.gmap
  length_cross = 90.0
  for xc in gmap.crossings:
    th = float(road.heading(xc))
    n_vec = np.array([-np.sin(th), np.cos(th)])
    cxy = np.array(road.to_world(xc, 0.0))
    for side in (-1.0, 1.0):
      for inbound in (True, False):
        dvec = -side * n_vec if inbound else side * n_vec
        right = np.array([dvec[1], -dvec[0]])
        start = length_cross if inbound else gmap.road_half + 2.0
        origin = cxy + side * n_vec * start + right * 1.7
        lane = ag.lane(Lane("straight", origin=tuple(origin), direction=tuple(dvec)))
        u = rng.uniform(0.0, 15.0)
        while u < length_cross - gmap.road_half - 6.0:
          parts, length, _ = objects.car(rng)
          hold = (0.0, rng.uniform(0.0, t_total)) if (not inbound and u < 8.0) else (
              np.inf, np.inf)
          ag.add(classes.CAR, lane, u, rng.uniform(4.0, 10.0), length, 1.5, hold,
                 "cross_in" if inbound else "cross_out", parts)
          u += length + rng.uniform(6.0, 30.0)
        stop_u.append(np.array([length_cross - gmap.road_half - 5.0]) if inbound
                      else np.zeros(0))


def pedestrians(rng, scene: Scene, ag: Agents, spacing, density, t_total) -> None:
  """Walkway pedestrians (some stand, some pause) and a few crossing the road."""
  road = scene.road
  for si, side in enumerate((-1.0, 1.0)):
    for st in scene.stretches[si]:
      if not np.isfinite(st.walk[0]) or st.walk[1] <= st.walk[0]:
        continue
      sign = 1.0 if rng.random() < 0.5 else -1.0
      lane = ag.lane(Lane("main", d=side * rng.uniform(*st.walk), sign=sign))
      lo, hi = (st.x0, st.x1) if sign > 0 else (-st.x1, -st.x0)
      u = lo + rng.uniform(0.0, spacing[0])
      while u < hi:
        v = 0.0 if rng.random() < 0.25 else rng.uniform(0.6, 1.7)
        parts, _, _ = objects.person(rng)
        ag.add(classes.PERSON, lane, u, v, 0.5, 0.0, ag.hold(0.3, t_total), "ped", parts)
        u += rng.uniform(*spacing) / density
  for _ in range(int(rng.integers(0, 3))):
    x = rng.uniform(-30.0, 60.0)
    th = float(road.heading(x))
    n_vec = np.array([-np.sin(th), np.cos(th)])
    s = 1.0 if rng.random() < 0.5 else -1.0
    origin = np.array(road.to_world(x, -s * (scene.gmap.road_half + 3.0)))
    lane = ag.lane(Lane("straight", origin=tuple(origin), direction=tuple(s * n_vec)))
    parts, _, _ = objects.person(rng)
    ag.add(classes.PERSON, lane, -rng.uniform(0.0, 8.0), rng.uniform(0.7, 1.5), 0.5, 0.0,
           ag.hold(0.5, t_total), "ped", parts)


