"""Static furniture of the street world, one function per kind of thing along one side.

Buildings (set back 16.5-22 m) with fences in the gaps; trees (trunk and noisy crown) and bushes
on the terrain strip; street lights and signs at the sidewalk's road edge; a traffic-light pole
at each corner of an intersection. None of them stand in an intersection. Each function draws
from `rng` in its own fixed order (the presets' bytes depend on it).
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.classes import BUILDING, FENCE, POLE, SIGN, TRUNK, VEGETATION
from streammos_jax.synthetic.primitives import PrimBuilder
from streammos_jax.synthetic.world.layout import CROSS_HALF, CROSS_WALK, WALK_EDGE, StreetLayout


def buildings_and_fences(sb: PrimBuilder, rng: np.random.Generator, lay: StreetLayout,
                         side: float) -> None:
  """A row of buildings 8-26 m wide along one side; gaps over 3 m get a fence at |d| = 16."""
  road = lay.road
  x = lay.x_lo
  while x < lay.x_hi:
    w = rng.uniform(8.0, 26.0)
    gap = rng.uniform(1.0, 10.0)
    xc = x + w / 2
    if not lay.near_cross(xc, w / 2 + CROSS_WALK + 1.0):
      depth, height = rng.uniform(8.0, 16.0), rng.uniform(4.0, 18.0)
      front = rng.uniform(16.5, 22.0)
      bx, by = road.to_world(xc, side * (front + depth / 2))
      yaw = float(road.heading(xc))
      sb.add("box", (bx, by, lay.zg(bx, by) + height / 2 - 0.5, w / 2, depth / 2,
                     height / 2 + 0.5, yaw), BUILDING, 0, rng.uniform(0.15, 0.5))
      if gap > 3.0 and not lay.near_cross(x + w + gap / 2, gap / 2 + CROSS_WALK + 1.0):
        fx, fy = road.to_world(x + w + gap / 2, side * 16.0)
        fh = rng.uniform(1.0, 2.0)
        sb.add("box", (fx, fy, lay.zg(fx, fy) + fh / 2, gap / 2, 0.05, fh / 2,
                       float(road.heading(x + w + gap / 2))), FENCE, 0, rng.uniform(0.2, 0.4))
    x += w + gap


def trees_and_bushes(sb: PrimBuilder, rng: np.random.Generator, lay: StreetLayout,
                     side: float) -> None:
  """Trees every 7-18 m on the terrain strip (|d| 14.6-15.4), a bush beside 30 % of them."""
  road = lay.road
  x = lay.x_lo + rng.uniform(0, 10)
  while x < lay.x_hi:
    if not lay.near_cross(x, CROSS_WALK + 1.5):
      tx, ty = road.to_world(x, side * rng.uniform(14.6, 15.4))
      z0, th = lay.zg(tx, ty), rng.uniform(1.8, 3.5)
      sb.add("cyl", (tx, ty, z0 - 0.2, z0 + th + 0.5, rng.uniform(0.12, 0.25)), TRUNK, 0,
             rng.uniform(0.15, 0.3))
      a, c = rng.uniform(1.4, 3.0), rng.uniform(1.3, 2.5)
      sb.add("ell", (tx, ty, z0 + th + c * 0.8, a, a * rng.uniform(0.8, 1.2), c), VEGETATION,
             0, rng.uniform(0.3, 0.5), noisy=True)
    if rng.random() < 0.3:
      hx, hy = road.to_world(x + 3.0, side * rng.uniform(14.5, 16.0))
      r = rng.uniform(0.5, 1.2)
      sb.add("ell", (hx, hy, lay.zg(hx, hy) + r * 0.5, r * 1.5, r, r), VEGETATION, 0,
             rng.uniform(0.3, 0.5), noisy=True)
    x += rng.uniform(7.0, 18.0)


def poles_and_signs(sb: PrimBuilder, rng: np.random.Generator, lay: StreetLayout,
                    side: float) -> None:
  """Street lights every 22-40 m at the sidewalk's road edge (|d| 11.4), a sign after 60 % of
  them (a thin pole with a plate on top)."""
  road = lay.road
  x = lay.x_lo + rng.uniform(0, 20)
  while x < lay.x_hi:
    if not lay.near_cross(x, CROSS_HALF + 0.5):
      px, py = road.to_world(x, side * 11.4)
      z0 = lay.zg(px, py)
      sb.add("cyl", (px, py, z0 - 0.2, z0 + rng.uniform(5.0, 9.0), rng.uniform(0.09, 0.15)),
             POLE, 0, 0.35)
    xs = x + rng.uniform(8.0, 20.0)
    if rng.random() < 0.6 and not lay.near_cross(xs, CROSS_HALF + 0.5):
      px, py = road.to_world(xs, side * 11.5)
      z0, h = lay.zg(px, py), rng.uniform(2.0, 2.8)
      sb.add("cyl", (px, py, z0 - 0.2, z0 + h, 0.04), POLE, 0, 0.35)
      sb.add("box", (px, py, z0 + h + 0.3, 0.03, rng.uniform(0.3, 0.45), 0.35,
                     float(road.heading(xs))), SIGN, 0, 0.9)
    x += rng.uniform(22.0, 40.0)


def corner_poles(sb: PrimBuilder, lay: StreetLayout) -> None:
  """A 4.5 m traffic-light pole at each of an intersection's four corners (no draws)."""
  road = lay.road
  for xc in lay.crossings:
    for side in (-1.0, 1.0):
      for off in (-1.0, 1.0):
        th = road.heading(xc)
        bx, by = road.to_world(xc, side * (WALK_EDGE - 0.6))
        px = bx + off * (CROSS_HALF + 0.6) * np.cos(th)
        py = by + off * (CROSS_HALF + 0.6) * np.sin(th)
        z0 = lay.zg(px, py)
        sb.add("cyl", (px, py, z0 - 0.2, z0 + 4.5, 0.12), POLE, 0, 0.35)
