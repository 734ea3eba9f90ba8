"""Who moves in the street world, and where: the agents before their motion is simulated.

Main road: per direction two car lanes (3.5 m apart, right-hand traffic; the ego drives the
outer +x lane) and a bike lane with cyclists. Cross streets: inbound lanes whose cars queue at the
stop line, outbound lanes whose first car waits a while before it leaves. Pedestrians walk the
main sidewalks in both directions and the cross streets' sidewalks; some stand still, many pause
once. Each agent is a row of an `AgentTable` (its lane, start position u, desired speed, ...)
and its primitives, in the agent's local frame, go to the table's `prims`.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from streammos_jax.synthetic.classes import BICYCLIST, CAR, PERSON, TRUCK
from streammos_jax.synthetic.primitives import PrimBuilder
from streammos_jax.synthetic.world.layout import (CROSS_LEN, STOP_LINE_CROSS, WALK_EDGE, Lane,
                                                  StreetLayout)
from streammos_jax.synthetic.world.vehicles import InstanceIds, add_vehicle

NO_HOLD = (np.inf, np.inf)


class AgentTable:
  """Agents collected row by row (one list per column) with the lanes they follow.

  kind: "ego", "veh" (main road vehicles and cyclists), "cross_in", "cross_out" or "ped". hold:
  a time window (s) in which the agent wants to stand (or, in the memory profile, a list of
  them). inst holds the instance id of every agent but the ego, in row order."""

  def __init__(self) -> None:
    self.sem: list[int] = []
    self.lane: list[int] = []
    self.u: list[float] = []
    self.length: list[float] = []
    self.v0: list[float] = []
    self.amax: list[float] = []
    self.hold: list = []
    self.kind: list[str] = []
    self.inst: list[int] = []
    self.lanes: list[Lane] = []
    self.prims = PrimBuilder()

  def __len__(self) -> int:
    return len(self.sem)

  def add_lane(self, lane: Lane) -> int:
    """Registers a lane; returns its index."""
    self.lanes.append(lane)
    return len(self.lanes) - 1

  def add(self, sem: int, lane: int, u: float, v0: float, length: float, amax: float,
          hold=NO_HOLD, kind: str = "veh") -> int:
    """Adds one agent's row; returns its index."""
    self.sem.append(sem), self.lane.append(lane), self.u.append(u), self.v0.append(v0)
    self.length.append(length), self.amax.append(amax), self.hold.append(hold)
    self.kind.append(kind)
    return len(self.sem) - 1

  def main_lanes(self) -> set[int]:
    """Indices of the lanes that follow the main road."""
    return {i for i, ln in enumerate(self.lanes) if ln.kind == "main"}


def rand_hold(rng: np.random.Generator, p: float, t_max: float) -> tuple[float, float]:
  """With probability p a 1.5-5 s stop starting in [0, t_max] s, else no stop."""
  if rng.random() < p:
    t0 = rng.uniform(0.0, t_max)
    return (t0, t0 + rng.uniform(1.5, 5.0))
  return NO_HOLD


def person_prims(ab: PrimBuilder, rng: np.random.Generator, iid: int, idx: int) -> None:
  """A pedestrian 1.5-1.9 m tall: body cylinder and head ellipsoid, agent idx's local frame."""
  h = rng.uniform(1.5, 1.9)
  r = rng.uniform(0.17, 0.25)
  refl = rng.uniform(0.2, 0.45)
  ab.add("cyl", (0.0, 0.0, 0.0, 0.82 * h, r), PERSON, iid, refl, idx)
  ab.add("ell", (0.0, 0.0, 0.9 * h, 0.1, 0.1, 0.12), PERSON, iid, refl, idx)


def cyclist_prims(ab: PrimBuilder, rng: np.random.Generator, iid: int, idx: int) -> None:
  """A cyclist: bicycle box, rider cylinder and head, agent idx's local frame."""
  ab.add("box", (0.0, 0.0, 0.5, 0.85, 0.06, 0.42, 0.0), BICYCLIST, iid, 0.3, idx)
  ab.add("cyl", (-0.15, 0.0, 0.8, 1.55, rng.uniform(0.17, 0.22)), BICYCLIST, iid, 0.3, idx)
  ab.add("ell", (-0.1, 0.0, 1.65, 0.11, 0.11, 0.13), BICYCLIST, iid, 0.3, idx)


def main_road(rng: np.random.Generator, lay: StreetLayout, table: AgentTable,
              ids: InstanceIds, t_total: float, density: float) -> int:
  """Both directions of the main road: two vehicle lanes each (the ego in the outer +x lane,
  with room kept around its start) and a bike lane. Returns the ego's agent index."""
  ego = -1
  for sign in (1.0, -1.0):
    for d_abs, is_ego_lane in ((1.75, False), (5.25, sign > 0)):
      lane = table.add_lane(Lane("main", d=-sign * d_abs, sign=sign))
      u_lo, u_hi = lay.main_span(sign)
      u = u_lo + rng.uniform(0, 20)
      if is_ego_lane:
        ego = table.add(0, lane, 0.0, rng.uniform(7.0, 15.0), 4.5, 1.8,
                        rand_hold(rng, 0.4, t_total - 4), kind="ego")
      while u < u_hi:
        if not (is_ego_lane and -30.0 < u < 12.0):      # keep room around the ego's start
          kind = TRUCK if rng.random() < 0.08 else CAR
          length = 4.6 if kind == CAR else 9.0
          v0 = rng.uniform(6.0, 15.0) if kind == CAR else rng.uniform(5.0, 11.0)
          idx = table.add(kind, lane, u, v0, length, 1.6 if kind == CAR else 1.0,
                          rand_hold(rng, 0.15, t_total))
          iid = ids.new()
          add_vehicle(table.prims, rng, kind, iid, idx)
          table.inst.append(iid)
        u += rng.uniform(12.0, 45.0) / density
    bike_lane(rng, lay, table, ids, sign, t_total, density)
  return ego


def bike_lane(rng: np.random.Generator, lay: StreetLayout, table: AgentTable,
              ids: InstanceIds, sign: float, t_total: float, density: float) -> None:
  """Cyclists (3-7 m/s, 25-80 m apart) in the bike lane of direction `sign` (|d| 7.75)."""
  lane = table.add_lane(Lane("main", d=-sign * 7.75, sign=sign))
  u_lo, u_hi = lay.main_span(sign)
  u = u_lo + rng.uniform(0, 30)
  while u < u_hi:
    idx = table.add(BICYCLIST, lane, u, rng.uniform(3.0, 7.0), 1.8, 1.0,
                    rand_hold(rng, 0.1, t_total))
    iid = ids.new()
    cyclist_prims(table.prims, rng, iid, idx)
    table.inst.append(iid)
    u += rng.uniform(25.0, 80.0) / density


def cross_streets(rng: np.random.Generator, lay: StreetLayout, table: AgentTable,
                  ids: InstanceIds, t_total: float, warm_s: float, density: float) -> None:
  """Per intersection and side an inbound lane (cars queue at the stop line) and an outbound
  one (its first car waits from 0 s to a time after the warm-up, then leaves)."""
  for xc in lay.crossings:
    _, _, n_vec, cxy = lay.crossing_frame(xc)
    for side in (-1.0, 1.0):
      for inbound in (True, False):
        dvec = -side * n_vec if inbound else side * n_vec
        right = np.array([dvec[1], -dvec[0]])
        if inbound:
          origin = cxy + side * n_vec * CROSS_LEN + right * 1.75
        else:
          origin = cxy + side * n_vec * STOP_LINE_CROSS + right * 1.75
        lane = table.add_lane(Lane("straight", origin=tuple(origin), direction=tuple(dvec)))
        u = rng.uniform(0, 10) if inbound else rng.uniform(1.0, 6.0)
        first = True
        while u < CROSS_LEN - STOP_LINE_CROSS:
          hold = (0.0, rng.uniform(warm_s, t_total)) if (not inbound and first) else NO_HOLD
          kind = TRUCK if rng.random() < 0.05 else CAR
          length = 4.6 if kind == CAR else 9.0
          idx = table.add(kind, lane, u, rng.uniform(5.0, 12.0), length, 1.5, hold,
                          kind="cross_in" if inbound else "cross_out")
          iid = ids.new()
          add_vehicle(table.prims, rng, kind, iid, idx)
          table.inst.append(iid)
          first = False
          u += length + rng.uniform(5.0, 30.0) / density


def pedestrian_lanes(rng: np.random.Generator, lay: StreetLayout
                     ) -> list[tuple[Lane, tuple[float, float], float]]:
  """Walking lines as (lane, (u_lo, u_hi), mean spacing m): the main sidewalks per side and
  direction (|d| 11.6-13.6), then both sidewalks of each cross street, per direction."""
  out = []
  for side in (-1.0, 1.0):
    for sign in (1.0, -1.0):
      out.append((Lane("main", d=side * rng.uniform(11.6, 13.6), sign=sign),
                  lay.main_span(sign), 16.0))
  for xc in lay.crossings:
    _, t_vec, n_vec, cxy = lay.crossing_frame(xc)
    for off in (-1.0, 1.0):
      for side in (-1.0, 1.0):
        for sign in (1.0, -1.0):
          origin = cxy + t_vec * off * rng.uniform(6.2, 7.5) + side * n_vec * (
              WALK_EDGE if sign > 0 else CROSS_LEN)
          out.append((Lane("straight", origin=tuple(origin),
                           direction=tuple(side * sign * n_vec)),
                      (0.0, CROSS_LEN - WALK_EDGE), 25.0))
  return out


def pedestrians(rng: np.random.Generator, lay: StreetLayout, table: AgentTable,
                ids: InstanceIds, t_total: float, density: float,
                walk_line: Callable[[Lane], None]) -> None:
  """Pedestrians along every walking line: 15 % stand, the others walk at 0.8-1.8 m/s, 30 %
  pause once. walk_line(lane) may move a line before it is used (the memory profile)."""
  for lane, (u_lo, u_hi), spacing in pedestrian_lanes(rng, lay):
    walk_line(lane)
    li = table.add_lane(lane)
    u = u_lo + rng.uniform(0, spacing)
    while u < u_hi:
      standing = rng.random() < 0.15
      v = 0.0 if standing else rng.uniform(0.8, 1.8)
      idx = table.add(PERSON, li, u, v, 0.5, 0.0, rand_hold(rng, 0.3, t_total), kind="ped")
      iid = ids.new()
      person_prims(table.prims, rng, iid, idx)
      table.inst.append(iid)
      u += rng.uniform(0.3, 1.7) * spacing / density
