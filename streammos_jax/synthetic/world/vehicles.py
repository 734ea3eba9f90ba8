"""Vehicles of the street world: their box shapes, instance ids, and the parked rows.

Parked and driving vehicles share one shape generator (`vehicle_shape`), so shape alone cannot
tell them apart. Parked vehicles stand in the parking lane (|d| 9.6-9.9 m), yawed with the
traffic direction of their side, and never move.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.classes import CAR, TRUCK
from streammos_jax.synthetic.primitives import PrimBuilder
from streammos_jax.synthetic.world.layout import CROSS_HALF, StreetLayout


class InstanceIds:
  """Hands out instance ids 1, 2, ... to parked vehicles and agents alike."""

  def __init__(self) -> None:
    self.last = 0

  def new(self) -> int:
    """The next unused instance id."""
    self.last += 1
    return self.last


def vehicle_shape(rng: np.random.Generator, kind: int) -> tuple[list[tuple], float]:
  """Local boxes (dx, dz, hx, hy, hz) of a car or truck, and its length."""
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


def add_vehicle(builder: PrimBuilder, rng: np.random.Generator, kind: int, iid: int,
                agent: int = -1, lay: StreetLayout | None = None,
                at: tuple[float, float, float] | None = None) -> None:
  """Draws a vehicle's shape and remission and adds its boxes: in the local frame of agent
  `agent`, or (agent < 0) standing on the ground of `lay` at world (x, y, yaw) `at`."""
  parts, _ = vehicle_shape(rng, kind)
  refl = rng.uniform(0.05, 0.6)
  for dx, dz, hx, hy, hz in parts:
    if agent < 0:
      px, py, yaw = at
      cx, cy = px + dx * np.cos(yaw), py + dx * np.sin(yaw)
      builder.add("box", (cx, cy, lay.zg(px, py) + dz, hx, hy, hz, yaw), kind, iid, refl)
    else:
      builder.add("box", (dx, 0.0, dz, hx, hy, hz, 0.0), kind, iid, refl, agent)


def parked_row(sb: PrimBuilder, rng: np.random.Generator, lay: StreetLayout, ids: InstanceIds,
               side: float, density: float) -> None:
  """One side's parking lane: cars (6 % trucks) with gaps and empty stretches, none at the
  intersections."""
  road = lay.road
  x = lay.x_lo
  while x < lay.x_hi:
    if rng.random() < 0.12:
      x += rng.uniform(10.0, 30.0)        # an empty stretch
      continue
    kind = TRUCK if rng.random() < 0.06 else CAR
    length = 5.0 if kind == CAR else 9.0
    xc = x + length / 2
    if not lay.near_cross(xc, CROSS_HALF + length / 2 + 1.0):
      px, py = road.to_world(xc, side * rng.uniform(9.6, 9.9))
      yaw = float(road.heading(xc)) + (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
      add_vehicle(sb, rng, kind, ids.new(), lay=lay, at=(px, py, yaw))
    x += length + rng.uniform(0.8, 7.0) / density
