"""Ground of the `kitti` preset: height field with embankments, and per-band ground classes.

The road centre line is `world.layout.Road` (x along, lateral d left of +x positive). Each
side of the road is a list of stretches along x; a stretch holds bands outward from the centre line
(road, parking, other-ground, sidewalk, terrain, ...); beyond the last band comes the side's
far class. Cross streets at `crossings` turn the ground beside the main road into road.
The height field adds, beyond each side's `edge`, a smooth embankment or ditch
(slope * w * softplus((|d| - edge) / w)) to gentle sinusoidal grades.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.world.layout import Ground, Road
from streammos_jax.synthetic.classes import OTHER_GROUND, PARKING, ROAD, SIDEWALK, TERRAIN


# Albedo (median of the remission model's input) and range-noise roughness (m) per ground class.
GROUND_ALBEDO = {ROAD: 0.31, PARKING: 0.29, SIDEWALK: 0.35, OTHER_GROUND: 0.36, TERRAIN: 0.40}
GROUND_ROUGH = {ROAD: 0.004, PARKING: 0.006, SIDEWALK: 0.006, OTHER_GROUND: 0.015,
                TERRAIN: 0.035}
MARKING_ALBEDO = 0.55
_ALBEDO_LUT = np.zeros(100)
_ROUGH_LUT = np.zeros(100)
for _c, _a in GROUND_ALBEDO.items():
  _ALBEDO_LUT[_c], _ROUGH_LUT[_c] = _a, GROUND_ROUGH[_c]
MAX_BANDS = 8


@dataclasses.dataclass
class KittiGround:
  """h(x, y) = base grades + per-side embankment beyond |d| = edge[side] (side 0: d < 0)."""
  base: Ground
  road: Road
  edge: np.ndarray          # [2]
  slope: np.ndarray         # [2]
  width: float = 2.5

  def _lateral(self, x, y):
    th = self.road.heading(x)
    d = (y - self.road.center(x)) * np.cos(th)
    return d, th

  def _profile(self, d):
    side = (d > 0).astype(np.int64)
    u = (np.abs(d) - self.edge[side]) / self.width
    s = self.slope[side]
    return s * self.width * np.logaddexp(0.0, u), s / (1.0 + np.exp(-u)) * np.sign(d)

  def height(self, x, y):
    d, _ = self._lateral(x, y)
    return self.base.height(x, y) + self._profile(d)[0]

  def height_grad(self, x, y):
    h, gx, gy = self.base.height_grad(x, y)
    d, th = self._lateral(x, y)
    p, dp = self._profile(d)
    return h + p, gx - dp * np.sin(th), gy + dp * np.cos(th)

  def grad(self, x, y):
    _, gx, gy = self.height_grad(x, y)
    return gx, gy


@dataclasses.dataclass
class Bands:
  """Ground classes of one side: stretch starts xs [S] (sorted), band outer edges [S, B]
  (|d|, inf-padded) and classes [S, B + 1] (the last one is the class beyond)."""
  xs: np.ndarray
  edges: np.ndarray
  cls: np.ndarray

  @staticmethod
  def from_list(stretches: list[tuple[float, list[tuple[int, float]], int]]) -> "Bands":
    """stretches: (x start, [(class, width), ...] from the centre line, class beyond)."""
    S = len(stretches)
    xs = np.array([s[0] for s in stretches])
    edges = np.full((S, MAX_BANDS), np.inf)
    cls = np.zeros((S, MAX_BANDS + 1), np.int64)
    for i, (_, bands, beyond) in enumerate(stretches):
      assert len(bands) <= MAX_BANDS
      e = np.cumsum([w for _, w in bands])
      edges[i, :len(bands)] = e
      cls[i, :len(bands)] = [c for c, _ in bands]
      cls[i, len(bands):] = beyond
    return Bands(xs, edges, cls)

  def classify(self, x, ad):
    s = np.clip(np.searchsorted(self.xs, x, side="right") - 1, 0, len(self.xs) - 1)
    b = (ad[:, None] >= self.edges[s]).sum(1)
    return self.cls[s, b]


@dataclasses.dataclass
class GroundMap:
  """Ground classes, albedo and roughness over the whole scene."""
  road: Road
  sides: tuple                # (Bands for d < 0, Bands for d > 0)
  road_half: float            # outer edge of the main road's driving surface (|d|)
  median: float               # inner edge (highway median half width, else 0)
  lane_width: float
  marking_d: np.ndarray       # |d| of painted lines
  marking_solid: np.ndarray   # bool per line: solid (else dashed 3 m in 12 m)
  crossings: np.ndarray       # [K] x of cross streets
  cross_half: float

  def near_crossing(self, x, margin: float) -> bool:
    return bool(len(self.crossings)) and float(np.min(np.abs(self.crossings - x))) < margin

  def material(self, x, y):
    """Semantic id, albedo and roughness of ground points at world (x, y)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    th = self.road.heading(x)
    d = (y - self.road.center(x)) * np.cos(th)
    ad = np.abs(d)
    sem = np.where(d < 0, self.sides[0].classify(x, ad), self.sides[1].classify(x, ad))
    if len(self.crossings):
      along = np.min(np.abs(np.subtract.outer(x, self.crossings)), axis=-1)
      cross = (along < self.cross_half) & (ad >= self.road_half)
      sem = np.where(cross, ROAD, sem)
    alb = _ALBEDO_LUT[sem]
    rough = _ROUGH_LUT[sem]
    on_road = (sem == ROAD) & (ad < self.road_half + 0.1) & (ad > self.median - 0.1)
    if self.marking_d.size:
      dist = np.abs(ad[:, None] - self.marking_d[None, :])
      dashed = np.mod(x, 12.0)[:, None] < 3.0
      mark = ((dist < 0.07) & (self.marking_solid[None, :] | dashed)).any(1) & on_road
      alb = np.where(mark, MARKING_ALBEDO, alb)
    return sem, alb, rough


class TabulatedGround:
  """A height field sampled on a regular grid, bilinear in between (the ray caster's fast
  stand-in for an analytic field; 0.5 m cells keep it within about a millimetre here)."""

  def __init__(self, field, x0: float, x1: float, y0: float, y1: float, res: float = 0.5):
    self.x0, self.y0, self.res = x0, y0, res
    self.nx = int(np.ceil((x1 - x0) / res)) + 2
    self.ny = int(np.ceil((y1 - y0) / res)) + 2
    gx = x0 + res * np.arange(self.nx)
    gy = y0 + res * np.arange(self.ny)
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    self.h = field.height(X.ravel(), Y.ravel()).reshape(self.nx, self.ny)

  def _cell(self, x, y):
    u = np.clip((np.asarray(x) - self.x0) / self.res, 0.0, self.nx - 1.001)
    v = np.clip((np.asarray(y) - self.y0) / self.res, 0.0, self.ny - 1.001)
    i, j = u.astype(np.int64), v.astype(np.int64)
    fu, fv = u - i, v - j
    h = self.h
    return (h[i, j], h[i + 1, j], h[i, j + 1], h[i + 1, j + 1]), fu, fv

  def height(self, x, y):
    (a, b, c, d), fu, fv = self._cell(x, y)
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv

  def height_grad(self, x, y):
    (a, b, c, d), fu, fv = self._cell(x, y)
    lo, hi = a * (1 - fu) + b * fu, c * (1 - fu) + d * fu
    h = lo * (1 - fv) + hi * fv
    gx = ((b - a) * (1 - fv) + (d - c) * fv) / self.res
    gy = (hi - lo) / self.res
    return h, gx, gy

  def grad(self, x, y):
    _, gx, gy = self.height_grad(x, y)
    return gx, gy
