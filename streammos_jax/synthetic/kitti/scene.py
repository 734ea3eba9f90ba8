"""Static scenes of the `kitti` preset, like KITTI's residential, city and highway drives.

A scene is a main road along x (gentle curve) whose two sides are cut into stretches of
15-60 m; each stretch draws its own cross-section (bands of road, parking, sidewalk, lawn,
other-ground, yard) and the props that go with it. Residential: narrow road with cars parked
on it, curbed sidewalks, lawn strips with trees, hedges, fences and walls at the property
line, houses set back behind yards, trees behind. City: two lanes per direction, parking lanes,
wide sidewalks with tree pits, bins, bollards, bikes and shelters, continuous facades.
Highway: two carriageways with a median barrier, gravel shoulders (other-ground), guard rails,
embankments (terrain) and tree lines. Forest masses fill the far field so that the upper rings
return, as they do in KITTI.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic import objects
from streammos_jax.synthetic.classes import (BICYCLE, OTHER_GROUND, PARKING, ROAD, SIDEWALK,
                                             TERRAIN)
from streammos_jax.synthetic.kitti.ground import Bands, GroundMap, KittiGround
from streammos_jax.synthetic.kitti.props import Props
from streammos_jax.synthetic.primitives import PartBuilder
from streammos_jax.synthetic.world.layout import Ground, Road

SCENES = ("residential", "city", "highway")
SCENE_P = (0.45, 0.35, 0.20)


@dataclasses.dataclass
class Stretch:
  """Where traffic goes on one stretch of one side (nan: nowhere)."""
  x0: float
  x1: float
  park_d: float               # |d| of parked cars' centres
  walk: tuple                 # (|d| in, |d| out) of the pedestrians' walkway
  bike_d: float               # |d| of cyclists


@dataclasses.dataclass
class Scene:
  kind: str
  road: Road
  ground: KittiGround
  gmap: GroundMap
  builder: PartBuilder
  stretches: tuple            # (list[Stretch] for d < 0, list[Stretch] for d > 0)
  lanes: list                 # [(d, sign)] lane centres of the main road; sign +1 drives +x
  lane_width: float


def _section(rng, kind: str, rh: float, median: float) -> tuple[list, int, dict]:
  """One stretch's bands from the centre line, the class beyond, and slot positions."""
  info = {"raised": [], "walk": (np.nan, np.nan), "tree_d": np.nan, "lot": np.nan,
          "park": np.nan, "bike": np.nan}
  if kind == "highway":
    shoulder = rng.uniform(1.0, 3.5)
    bands = [(OTHER_GROUND if rng.random() < 0.6 else TERRAIN, median), (ROAD, rh - median),
             (OTHER_GROUND, shoulder)]
    info["lot"] = rh + shoulder
    return bands, TERRAIN, info
  if kind == "residential":
    bands = [(ROAD, rh)]
    d = rh
    info["park"] = rh - 1.2 if rng.random() < 0.5 else np.nan
    info["bike"] = rh - (2.4 if np.isfinite(info["park"]) else 0.8)
    style = rng.choice(3, p=[0.38, 0.42, 0.2])
    walk_w, lawn = rng.uniform(1.8, 3.5), rng.uniform(0.6, 3.0)
    if style == 0:
      bands += [(SIDEWALK, walk_w), (TERRAIN, lawn)]
      info["raised"] = [(d, d + walk_w)]
      info["walk"] = (d + 0.3, d + walk_w - 0.3)
      info["tree_d"] = d + walk_w + lawn / 2 if lawn > 1.3 else np.nan
      d += walk_w + lawn
    elif style == 1:
      bands += [(TERRAIN, lawn), (SIDEWALK, walk_w)]
      info["raised"] = [(d + lawn, d + lawn + walk_w)]
      info["walk"] = (d + lawn + 0.3, d + lawn + walk_w - 0.3)
      info["tree_d"] = d + lawn / 2 if lawn > 1.3 else np.nan
      d += walk_w + lawn
    else:
      sh = rng.uniform(0.6, 1.8)
      bands += [(OTHER_GROUND, sh)]
      info["walk"] = (d + 0.2, d + sh - 0.2)
      d += sh
    info["lot"] = d
    yard = rng.choice([TERRAIN, OTHER_GROUND, PARKING, SIDEWALK], p=[0.5, 0.32, 0.06, 0.12])
    bands.append((int(yard), rng.uniform(2.0, 9.0)))
    return bands, TERRAIN, info
  # city
  if rng.random() < 0.25:
    bands = [(ROAD, rh - 2.3), (PARKING, 2.3)]
    info["park"] = rh - 1.15
  else:
    bands = [(ROAD, rh)]
    info["park"] = rh - 1.05 if rng.random() < 0.4 else np.nan
  info["bike"] = rh - (2.6 if np.isfinite(info["park"]) else 0.8)
  walk_w = rng.uniform(3.0, 7.0)
  bands.append((SIDEWALK, walk_w))
  info["raised"] = [(rh, rh + walk_w)]
  info["walk"] = (rh + 0.6, rh + walk_w - 0.3)
  info["tree_d"] = rh + 1.0 if rng.random() < 0.75 else np.nan
  info["lot"] = rh + walk_w
  return bands, OTHER_GROUND if rng.random() < 0.7 else TERRAIN, info


def build_scene(rng: np.random.Generator, x_lo: float, x_hi: float,
                kind: str | None = None) -> Scene:
  """Draws a scene over road x in [x_lo, x_hi]: ground, ground classes and static props."""
  kind = kind or str(rng.choice(SCENES, p=SCENE_P))
  base = Ground.random(rng)
  base.amp *= 0.4
  road = Road(amp=rng.uniform(0.0, 8.0), wavelength=rng.uniform(350.0, 700.0),
                        phase=rng.uniform(0, 2 * np.pi))
  if kind == "highway":
    n = 2 if rng.random() < 0.8 else 3
    lw, median = rng.uniform(3.5, 3.8), rng.uniform(0.6, 3.0)
    rh = median + n * lw + rng.uniform(1.5, 3.0)          # hard shoulder (road)
    marks = ([median + 0.15] + [median + k * lw for k in range(1, n)] + [median + n * lw],
             [True] + [False] * (n - 1) + [True])
  elif kind == "city":
    n = 1 if rng.random() < 0.6 else 2
    lw, median = rng.uniform(3.0, 3.4), 0.0
    rh = n * lw + rng.uniform(1.8, 2.5)
    marks = ([0.1] + [k * lw for k in range(1, n)], [True] + [False] * (n - 1))
  else:
    n = 1
    lw, median = rng.uniform(2.9, 3.4), 0.0
    rh = lw + rng.uniform(2.3, 3.0)
    marks = ([0.0], [False]) if rng.random() < 0.6 else ([], [])
  keep = 0.5 if kind == "residential" else 0.0     # drive right of the lane centre
  lanes = [(-(median + lw * (i + 0.5) + keep), 1.0) for i in range(n)]
  lanes += [(median + lw * (i + 0.5) + keep, -1.0) for i in range(n)]
  crossings = []
  if kind != "highway":
    x = rng.uniform(-60.0, 40.0)
    while x < x_hi:
      crossings.append(x)
      x += rng.uniform(80.0, 200.0)
  crossings = np.array(crossings)
  cross_half = rng.uniform(4.0, 6.0)
  sides, stretches, edges, slopes = [], ([], []), [], []
  b = PartBuilder()
  prop_jobs = []
  for si, side in enumerate((-1.0, 1.0)):
    rows = []
    x = x_lo
    while x < x_hi:
      seg = rng.uniform(15.0, 60.0)
      bands, beyond, info = _section(rng, kind, rh, median)
      rows.append((x, bands, beyond))
      stretches[si].append(Stretch(x, x + seg, info["park"], info["walk"], info["bike"]))
      prop_jobs.append((si, side, x, x + seg, info))
      x += seg
    sides.append(Bands.from_list(rows))
    if kind == "highway":
      edges.append(rh + rng.uniform(4.0, 10.0))
      slopes.append(rng.uniform(-0.2, 0.3))
    elif kind == "residential":
      edges.append(rh + rng.uniform(15.0, 30.0))
      slopes.append(rng.uniform(-0.05, 0.15))
    else:
      edges.append(500.0)
      slopes.append(0.0)
  ground = KittiGround(base, road, np.array(edges), np.array(slopes))
  gmap = GroundMap(road, tuple(sides), rh, median, lw, np.array(marks[0], float),
                   np.array(marks[1], bool), crossings, cross_half)
  props = Props(rng, road, ground, b)
  for si, side, x0, x1, info in prop_jobs:
    _stretch_props(props, kind, gmap, side, x0, x1, rh, info)
  if kind == "highway":
    kind_m = "barrier" if median < 1.3 else "guard"
    if kind_m == "barrier":
      props.rail(x_lo, x_hi, 0.0, "barrier")
    else:
      for s in (-1.0, 1.0):
        props.rail(x_lo, x_hi, s * (median - 0.35), "guard")
  for s in (-1.0, 1.0):
    props.horizon(x_lo, x_hi, rh + 45.0, rh + 75.0, s)
  for xc in crossings:
    for s in (-1.0, 1.0):
      for off in (-1.0, 1.0):
        props.traffic_light(xc + off * (cross_half + 0.8), s * (rh + 0.8))
  return Scene(kind, road, ground, gmap, b, stretches, lanes, lw)


def _spots(rng, x0, x1, lo, hi):
  """Positions from x0 + U(0, lo) at spacings U(lo, hi) below x1."""
  out, x = [], x0 + rng.uniform(0.0, lo)
  while x < x1:
    out.append(x)
    x += rng.uniform(lo, hi)
  return out


def _stretch_props(p: Props, kind, gmap, side, x0, x1, rh, info):
  """Props of one stretch of one side."""
  rng = p.rng
  near = gmap.near_crossing
  ch = gmap.cross_half
  free = lambda x, m=1.0: not near(x, ch + m)
  for d_in, d_out in info["raised"]:
    for a, c in _free_runs(gmap, x0, x1, ch + 0.5):
      p.sidewalk(a, c, d_in, d_out, side, rng.uniform(0.1, 0.16))
  lot = info["lot"]
  if kind == "highway":
    if rng.random() < 0.7:
      p.rail(x0, x1, side * (rh + 0.5), "guard")
    for x in _spots(rng, x0, x1, 3.0, 8.0):
      p.tree(x, side * rng.uniform(lot + 2.0, lot + 18.0), big=rng.random() < 0.3)
      if rng.random() < 0.7:
        p.bush(x + 2.0, side * rng.uniform(lot + 0.8, lot + 8.0))
    if rng.random() < 0.3:
      p.sign(rng.uniform(x0, x1), side * (lot + 0.5), side)
    if rng.random() < 0.35:
      p.street_light(rng.uniform(x0, x1), side * (rh + 1.0), side)
    if rng.random() < 0.12:
      p.line(x0, x1, side * (lot + rng.uniform(1.0, 4.0)), "wall")
    p.forest(x0, x1, lot + 25.0, lot + 55.0, side)
    return
  if np.isfinite(info["tree_d"]):
    for x in _spots(rng, x0, x1, 8.0, 16.0):
      if free(x):
        p.tree(x, side * info["tree_d"])
  for x in _spots(rng, x0, x1, 25.0, 45.0):
    if free(x):
      p.street_light(x, side * (rh + 0.45), side)
  for x in _spots(rng, x0, x1, 30.0, 80.0):
    if free(x):
      p.sign(x, side * (rh + 0.35), side)
  if kind == "residential":
    kind_line = rng.choice(["hedge", "fence", "wall", "none"], p=[0.25, 0.55, 0.1, 0.1])
    if kind_line != "none":
      for a, c in _free_runs(gmap, x0, x1, ch + 1.5):
        p.line(a, c, side * (lot + 0.4), str(kind_line))
        if kind_line != "hedge":
          for x in _spots(rng, a, c, 3.0, 10.0):
            p.bush(x, side * (lot + rng.uniform(1.0, 2.0)))
    x = x0 + rng.uniform(0.0, 6.0)
    while x < x1:
      w = rng.uniform(8.0, 14.0)
      if free(x, w / 2 + 2.0):
        front = lot + rng.uniform(3.0, 10.0)
        p.house(x + w / 2, w, front, side)
        for _ in range(int(rng.integers(1, 5))):
          (p.tree if rng.random() < 0.5 else p.bush)(x + rng.uniform(0, w),
                                                     side * rng.uniform(lot + 1.0, front - 0.5))
        for _ in range(int(rng.integers(0, 3))):
          p.small_object(x + rng.uniform(0, w), side * (lot + rng.uniform(0.8, 2.5)))
        for _ in range(int(rng.integers(0, 3))):
          p.tree(x + rng.uniform(0, w), side * (front + rng.uniform(12.0, 25.0)),
                 big=rng.random() < 0.5)
      x += w + rng.uniform(3.0, 12.0)
    p.forest(x0, x1, lot + 18.0, lot + 45.0, side)
    return
  # city
  for x in _spots(rng, x0, x1, 3.0, 9.0):
    if free(x):
      p.small_object(x, side * rng.uniform(rh + 0.5, lot - 0.4))
  if rng.random() < 0.35:
    for a, c in _free_runs(gmap, x0, x1, ch + 1.5):
      p.line(a, c, side * (lot - 0.6), "hedge" if rng.random() < 0.6 else "fence")
  if rng.random() < 0.3:
    x = rng.uniform(x0, x1)
    if free(x, 3.0):
      for k in range(int(rng.integers(2, 7))):
        parts, _, _ = objects.bicycle(rng)
        wx, wy = p.xy(x + 0.7 * k, side * (lot - 1.2))
        objects.place(p.b, parts, BICYCLE, p.new_inst(), wx, wy, p.z(wx, wy),
                      p.yaw(x) + side * np.pi / 2)
  if rng.random() < 0.1:
    x = rng.uniform(x0, x1)
    if free(x, 3.0):
      p.shelter(x, side * (rh + 1.5), side)
  x = x0
  while x < x1:
    w = rng.uniform(10.0, 30.0)
    gap = rng.uniform(0.0, 2.0) if rng.random() < 0.7 else rng.uniform(6.0, 18.0)
    if free(x + w / 2, w / 2 + 1.0):
      p.facade(x + w / 2, w, lot + rng.uniform(0.0, 0.5), side, rng.uniform(8.0, 22.0))
    elif free(x + w / 2, 1.0):
      pass
    if gap > 5.0 and free(x + w + gap / 2, gap / 2):
      for k in range(int(rng.integers(1, 4))):
        xg, dg = x + w + rng.uniform(0.2, 0.8) * gap, side * (lot + rng.uniform(1.5, 8.0))
        if k == 0 or rng.random() < 0.5:
          p.tree(xg, dg, big=rng.random() < 0.4)
        else:
          p.bush(xg, dg)
    x += w + gap
  for x in _spots(rng, x0, x1, 15.0, 35.0):
    if free(x, 8.0):
      p.facade(x, rng.uniform(12.0, 30.0), lot + rng.uniform(18.0, 30.0), side,
               rng.uniform(12.0, 30.0))


def _free_runs(gmap: GroundMap, x0: float, x1: float, margin: float) -> list[tuple]:
  """Sub-intervals of [x0, x1] farther than margin from every crossing."""
  runs = [(x0, x1)]
  for xc in gmap.crossings:
    out = []
    for a, c in runs:
      if xc + margin <= a or xc - margin >= c:
        out.append((a, c))
        continue
      if xc - margin > a:
        out.append((a, xc - margin))
      if xc + margin < c:
        out.append((xc + margin, c))
    runs = out
  return [(a, c) for a, c in runs if c - a > 0.5]
