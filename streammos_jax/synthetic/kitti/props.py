"""Static props of the `kitti` preset, placed in road coordinates (x along, lateral d).

Facades with depth (recessed window planes that lose returns behind pilasters, floor bands,
balconies, gable roofs), porous vegetation (multi-lobe tree crowns, bushes, hedges, forest
masses), thin poles, sign boards (retro-reflective faces), fences and guard rails, garden walls,
bins and bollards, curbed sidewalk slabs. Every prop lands on the ground height at its place.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.classes import (BUILDING, FENCE, OTHER_OBJECT, OTHER_STRUCTURE,
                                             POLE, SIDEWALK, SIGN, TRUNK, VEGETATION)
from streammos_jax.synthetic.primitives import PartBuilder


class Props:
  """Adds props to a PartBuilder; positions in road coordinates, heights from the ground."""

  def __init__(self, rng: np.random.Generator, road, ground, builder: PartBuilder):
    self.rng, self.road, self.ground, self.b = rng, road, ground, builder
    self.inst = 30_000            # instance ids of static things placed as props

  def new_inst(self) -> int:
    self.inst += 1
    return self.inst

  def xy(self, x, d):
    wx, wy = self.road.to_world(x, d)
    return float(wx), float(wy)

  def z(self, wx, wy) -> float:
    return float(self.ground.height(np.array([wx]), np.array([wy]))[0])

  def yaw(self, x) -> float:
    return float(self.road.heading(x))

  def box(self, x, d, z0, z1, hx, hy, sem, albedo, ground=True, yaw_off=0.0, **kw):
    """Yaw box centred at (x, d) in road coordinates, from height z0 to z1 above the ground."""
    wx, wy = self.xy(x, d)
    g = self.z(wx, wy) if ground else 0.0
    self.b.add("box", (wx, wy, g + (z0 + z1) / 2, hx, hy, (z1 - z0) / 2,
                       self.yaw(x) + yaw_off), sem, 0, albedo, **kw)

  def cyl(self, x, d, z0, z1, r, sem, albedo, **kw):
    wx, wy = self.xy(x, d)
    g = self.z(wx, wy)
    self.b.add("cyl", (wx, wy, g + z0, g + z1, r), sem, 0, albedo, **kw)

  def ell(self, x, d, zc, ax, ay, az, sem, albedo, **kw):
    wx, wy = self.xy(x, d)
    self.b.add("ell", (wx, wy, self.z(wx, wy) + zc, ax, ay, az), sem, 0, albedo, **kw)

  # ------------------------------------------------------------------ ground-level structure

  def sidewalk(self, x0, x1, d_in, d_out, side, curb):
    """Raised sidewalk slabs (their road-side face is the curb), 4 m long."""
    n = max(1, int(np.ceil((x1 - x0) / 4.0)))
    step = (x1 - x0) / n
    alb = float(self.rng.uniform(0.3, 0.4))
    for i in range(n):
      xc = x0 + (i + 0.5) * step
      self.box(xc, side * (d_in + d_out) / 2, -0.3, curb, step / 2 + 0.03, (d_out - d_in) / 2,
               SIDEWALK, alb)

  def rail(self, x0, x1, d, kind="guard"):
    """Guard rail (fence id) on posts, or a concrete barrier (other-structure)."""
    n = max(1, int(np.ceil((x1 - x0) / 8.0)))
    step = (x1 - x0) / n
    for i in range(n):
      xc = x0 + (i + 0.5) * step
      if kind == "guard":
        self.box(xc, d, 0.45, 0.78, step / 2 + 0.02, 0.05, FENCE, 0.45)
        for k in range(2):
          self.cyl(xc - step / 4 + k * step / 2, d, 0.0, 0.75, 0.06, FENCE, 0.3)
      else:
        self.box(xc, d, 0.0, 0.85, step / 2 + 0.02, 0.25, OTHER_STRUCTURE, 0.38)

  def line(self, x0, x1, d, kind):
    """A property line: hedge (porous volume), fence (see-through) or garden wall."""
    rng = self.rng
    if kind == "hedge":
      h, w = rng.uniform(0.8, 2.2), rng.uniform(0.35, 0.7)
      x = x0
      while x < x1:
        seg = min(rng.uniform(3.0, 6.0), x1 - x)
        self.box(x + seg / 2, d, 0.0, h * rng.uniform(0.85, 1.1), seg / 2, w, VEGETATION,
                 rng.uniform(0.32, 0.42), porosity=0.3, scatter=0.2)
        x += seg
    elif kind in ("fence", "wall"):
      h = rng.uniform(0.8, 1.8) if kind == "fence" else rng.uniform(0.4, 1.4)
      sem = FENCE if kind == "fence" else OTHER_STRUCTURE
      por = rng.uniform(0.2, 0.6) if kind == "fence" else 0.0
      n = max(1, int(np.ceil((x1 - x0) / 6.0)))
      step = (x1 - x0) / n
      alb = rng.uniform(0.25, 0.45)
      for i in range(n):
        self.box(x0 + (i + 0.5) * step, d, 0.0, h, step / 2 + 0.02,
                 0.04 if kind == "fence" else 0.15, sem, alb, porosity=por)

  # ------------------------------------------------------------------ vegetation

  def tree(self, x, d, big=False):
    rng = self.rng
    trunk_h = rng.uniform(1.0, 2.4) if not big else rng.uniform(1.8, 3.5)
    self.cyl(x, d, -0.2, trunk_h + 0.6, rng.uniform(0.07, 0.14) * (1.6 if big else 1.0), TRUNK,
             rng.uniform(0.3, 0.42))
    a = rng.uniform(1.3, 2.8) * (1.6 if big else 1.0)
    c = a * rng.uniform(0.8, 1.3)
    alb = rng.uniform(0.33, 0.45)
    for _ in range(int(rng.integers(2, 5))):
      ox, od = rng.normal(0.0, 0.35 * a, 2)
      s = rng.uniform(0.55, 0.85)
      self.ell(x + ox, d + od, trunk_h + c * rng.uniform(0.6, 1.0), a * s, a * s, c * s,
               VEGETATION, alb, porosity=0.35, scatter=0.25)

  def bush(self, x, d):
    rng = self.rng
    r = rng.uniform(0.4, 1.3)
    for _ in range(int(rng.integers(1, 4))):
      ox, od = rng.normal(0.0, 0.5 * r, 2)
      self.ell(x + ox, d + od, r * 0.5, r * rng.uniform(0.8, 1.5), r, r * rng.uniform(0.6, 1.0),
               VEGETATION, rng.uniform(0.33, 0.45), porosity=0.3, scatter=0.2)

  def forest(self, x0, x1, d0, d1, side):
    """A far mass of vegetation filling the horizon (upper rings hit it, as in KITTI)."""
    rng = self.rng
    x = x0
    while x < x1:
      a = rng.uniform(4.0, 8.0)
      d = side * rng.uniform(d0, d1)
      self.ell(x, d, rng.uniform(2.0, 5.0), a, a, rng.uniform(4.0, 9.0), VEGETATION,
               rng.uniform(0.33, 0.45), porosity=0.2, scatter=0.5)
      x += a * rng.uniform(1.0, 1.8)

  def horizon(self, x0, x1, d0, d1, side):
    """Tall far vegetation between |d| = d0 and d1: the tree lines and hills that KITTI's
    upward lasers hit (its upper rings return almost everywhere except along the road)."""
    rng = self.rng
    x = x0
    while x < x1:
      a = rng.uniform(6.0, 12.0)
      self.ell(x, side * rng.uniform(d0, d1), rng.uniform(4.0, 9.0), a, a,
               rng.uniform(7.0, 13.0), VEGETATION, rng.uniform(0.33, 0.45), porosity=0.05,
               scatter=0.6)
      x += a * rng.uniform(1.0, 1.6)

  # ------------------------------------------------------------------ buildings

  def house(self, x, w, d_front, side):
    """Detached house: walls with windows, gable roof steps, maybe a garage or porch."""
    rng = self.rng
    depth, wall = rng.uniform(7.0, 11.0), rng.uniform(3.0, 6.5)
    alb = rng.uniform(0.22, 0.45)
    dc = side * (d_front + depth / 2)
    self.box(x, dc, -0.3, wall, w / 2, depth / 2, BUILDING, alb, drop=0.05)
    roof = rng.uniform(0.08, 0.3)
    for k, f in enumerate((0.8, 0.55, 0.3)):
      z0 = wall + k * 0.8
      self.box(x, dc, z0, z0 + 0.8, w / 2 + 0.3, depth / 2 * f + 0.3, BUILDING, roof)
    if rng.random() < 0.5:
      gw = rng.uniform(3.0, 6.0)
      gx = x + rng.choice([-1.0, 1.0]) * (w / 2 + gw / 2)
      self.box(gx, side * (d_front + 1.0 + depth / 3), -0.3, rng.uniform(2.4, 3.0), gw / 2,
               depth / 3, BUILDING, rng.uniform(0.25, 0.5))
    if rng.random() < 0.4:
      self.box(x + rng.uniform(-w / 4, w / 4), side * (d_front - 0.8), 0.0, 2.6,
               rng.uniform(1.0, 2.0), 0.8, BUILDING, alb, porosity=0.3)

  def facade(self, x, w, d_front, side, height):
    """City building: window plane recessed behind pilasters and floor bands; balconies;
    glass shop front on the ground floor."""
    rng = self.rng
    depth = rng.uniform(10.0, 16.0)
    rec = rng.uniform(0.2, 0.45)
    alb = rng.uniform(0.22, 0.5)
    self.box(x, side * (d_front + rec + depth / 2), -0.3, height, w / 2, depth / 2, BUILDING,
             alb, drop=rng.uniform(0.03, 0.12))
    if rng.random() < 0.6:
      self.box(x, side * (d_front + rec + 0.5), 0.0, 3.5, w / 2 - 0.2, 0.4, BUILDING, 0.08,
               porosity=0.3, drop=0.5)
    n = max(2, int(w / rng.uniform(3.0, 5.0)))
    pw = rng.uniform(0.2, 0.45)
    for i in range(n + 1):
      xi = x - w / 2 + pw + i * (w - 2 * pw) / n
      self.box(xi, side * (d_front + rec / 2), -0.3, height, pw, rec / 2, BUILDING, alb)
    floor = rng.uniform(3.0, 3.6)
    for k in range(1, int(height / floor)):
      if k % 2 == 1 or height < 10:
        self.box(x, side * (d_front + rec / 2), k * floor - 0.15, k * floor + 0.2, w / 2,
                 rec / 2, BUILDING, alb)
    if rng.random() < 0.4:
      for k in range(1, min(int(height / floor), 5)):
        for i in range(n):
          if rng.random() < 0.5:
            xi = x - w / 2 + (i + 0.5) * w / n
            self.box(xi, side * (d_front - 0.5), k * floor, k * floor + 1.1, 1.1, 0.5,
                     BUILDING, alb, porosity=0.3)

  # ------------------------------------------------------------------ street furniture

  def street_light(self, x, d, side):
    rng = self.rng
    h = rng.uniform(5.5, 9.0)
    self.cyl(x, d, -0.2, h, rng.uniform(0.07, 0.13), POLE, rng.uniform(0.15, 0.35))
    arm = rng.uniform(1.0, 2.2)
    self.box(x, d - side * arm / 2, h - 0.15, h, 0.08, arm / 2, POLE, 0.25)

  def sign(self, x, d, side):
    rng = self.rng
    h = rng.uniform(2.0, 2.8)
    self.cyl(x, d, -0.2, h, 0.035, POLE, rng.uniform(0.15, 0.35))
    s = rng.uniform(0.3, 0.45)
    retro = rng.random() < 0.3
    self.box(x, d, h, h + 2 * s, 0.03, s, SIGN, rng.uniform(0.8, 0.95) if retro
             else rng.uniform(0.2, 0.4))

  def traffic_light(self, x, d):
    self.cyl(x, d, -0.2, 4.2, 0.1, POLE, 0.25)
    self.box(x, d, 3.2, 4.1, 0.15, 0.18, SIGN, 0.2)

  def small_object(self, x, d):
    """Bin, bollard, bench or cabinet (other-object)."""
    rng = self.rng
    k = rng.integers(4)
    if k == 0:
      self.box(x, d, 0.0, 1.05, 0.3, 0.3, OTHER_OBJECT, rng.uniform(0.1, 0.45))
    elif k == 1:
      self.cyl(x, d, 0.0, 0.9, 0.08, OTHER_OBJECT, rng.uniform(0.2, 0.6))
    elif k == 2:
      self.box(x, d, 0.0, 0.45, 0.9, 0.25, OTHER_OBJECT, rng.uniform(0.2, 0.4))
    else:
      self.box(x, d, 0.0, 1.3, 0.4, 0.2, OTHER_OBJECT, rng.uniform(0.2, 0.5))

  def shelter(self, x, d, side):
    """Bus shelter or kiosk (other-structure): glass walls and a roof."""
    self.box(x, d, 0.0, 2.4, 1.6, 0.7, OTHER_STRUCTURE, 0.15, porosity=0.5, drop=0.3)
    self.box(x, d, 2.4, 2.6, 1.8, 0.9, OTHER_STRUCTURE, 0.35)
