"""Part models of the `kitti` preset's things: cars, vans, trucks, buses, persons, cyclists.

Each model is a list of `Part` rows in the object's local frame (x forward, y left, z up from
the ground under its centre). Cars have a body, a glass cabin that loses or passes returns, an
interior, a roof and four dark wheels; persons have legs, arms, torso and head, with gait offsets
(`swing`) that `kitti.world` animates from the distance walked; cyclists pedal.
Sizes are drawn per object (KITTI-like ranges), so parked and driving cars share one generator.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.classes import BUS, CAR, OTHER_VEHICLE, TRUCK
from streammos_jax.synthetic.primitives import PartBuilder



@dataclasses.dataclass
class Part:
  """One primitive of a thing, local frame; geometry columns as in `primitives.Parts`."""
  kind: str
  geom: tuple
  albedo: float
  porosity: float = 0.0
  scatter: float = 0.0
  drop: float = 0.0
  swing: tuple = (0.0, 0.0, 0.0)


def paint(rng: np.random.Generator) -> float:
  """Car paint albedo: dark, mid and bright paints (KITTI cars read 0 on about half their
  points: dark paint, glass, range)."""
  u = rng.random()
  if u < 0.5:
    return float(rng.uniform(0.0, 0.05))
  if u < 0.85:
    return float(rng.uniform(0.05, 0.3))
  return float(rng.uniform(0.3, 0.6))


def light_paint(rng: np.random.Generator) -> float:
  """Vans, trucks and buses: mostly light commercial paint (KITTI median remission ~0.3)."""
  return float(rng.uniform(0.25, 0.65))


def _box(dx, dy, z0, z1, hx, hy, albedo, **kw) -> Part:
  return Part("box", (dx, dy, (z0 + z1) / 2, hx, hy, (z1 - z0) / 2, 0.0), albedo, **kw)


def _wheels(xs, half_w, r, width=0.11) -> list[Part]:
  return [_box(x, s * (half_w - width), 0.0, 2 * r, 0.95 * r, width, 0.03)
          for x in xs for s in (-1.0, 1.0)]


def car(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """Sedan, hatchback or SUV: (parts, length, width)."""
  suv = rng.random() < 0.25
  L, W = rng.uniform(3.7, 4.9), rng.uniform(1.62, 1.92)
  H = rng.uniform(1.62, 1.95) if suv else rng.uniform(1.38, 1.55)
  cl, rw = rng.uniform(0.22, 0.34), rng.uniform(0.29, 0.36)
  top = cl + (rng.uniform(0.62, 0.8) if suv else rng.uniform(0.5, 0.65))
  alb = paint(rng)
  cab = (rng.uniform(0.62, 0.75) if suv else rng.uniform(0.5, 0.6)) * L
  back = -rng.uniform(0.02, 0.1) * L if not suv else -(L - cab) / 2 + 0.15
  parts = _wheels((L / 2 - 0.8, -L / 2 + 0.8), W / 2, rw)
  parts.append(_box(0.0, 0.0, cl, top, L / 2, W / 2, alb))
  roof_z = H - 0.07
  parts.append(_box(back, 0.0, top, roof_z, cab / 2, 0.45 * W, 0.05, porosity=0.35, drop=0.35))
  parts.append(_box(back, 0.0, top, top + 0.35, cab / 2 - 0.1, 0.38 * W, 0.12))
  parts.append(_box(back - 0.02 * L, 0.0, roof_z, H, cab / 2 - 0.2, 0.43 * W, alb))
  return parts, L, W


def van(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """Delivery van or camper (other-vehicle): one tall box with a glass cab band."""
  L, W, H = rng.uniform(4.8, 6.2), rng.uniform(1.9, 2.2), rng.uniform(2.1, 2.8)
  alb = light_paint(rng)
  parts = _wheels((L / 2 - 0.9, -L / 2 + 1.0), W / 2, 0.36)
  parts.append(_box(0.0, 0.0, 0.35, H, L / 2, W / 2, alb))
  parts.append(_box(L / 2 - 0.2, 0.0, 1.0, H - 0.5, 0.25, W / 2 - 0.05, 0.05, porosity=0.3,
                    drop=0.4))
  return parts, L, W


def truck(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """Cab and cargo box on six wheels."""
  cab, cargo, W = rng.uniform(1.8, 2.4), rng.uniform(4.5, 8.0), rng.uniform(2.3, 2.55)
  L = cab + cargo + 0.3
  hc, hg = rng.uniform(2.6, 3.1), rng.uniform(3.0, 3.8)
  alb, alb2 = light_paint(rng), light_paint(rng)
  parts = _wheels((L / 2 - 1.0, -L / 2 + 1.2, -L / 2 + 2.5), W / 2, 0.5, 0.14)
  parts.append(_box(L / 2 - cab / 2, 0.0, 0.5, hc, cab / 2, W / 2, alb))
  parts.append(_box(L / 2 - cab / 2 + 0.1, 0.0, 1.6, hc - 0.3, cab / 2 - 0.05, W / 2 + 0.01,
                    0.05, porosity=0.3, drop=0.4))
  parts.append(_box(-L / 2 + cargo / 2, 0.0, 0.7, hg, cargo / 2, W / 2, alb2))
  return parts, L, W


def bus(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """City bus: long box with a window band."""
  L, W, H = rng.uniform(10.0, 12.5), 2.5, rng.uniform(2.9, 3.3)
  alb = float(rng.uniform(0.2, 0.6))
  parts = _wheels((L / 2 - 2.5, -L / 2 + 3.0), W / 2, 0.5, 0.14)
  parts.append(_box(0.0, 0.0, 0.35, 1.1, L / 2, W / 2, alb))
  parts.append(_box(0.0, 0.0, 1.1, H - 0.35, L / 2, W / 2, 0.05, porosity=0.2, drop=0.45))
  parts.append(_box(0.0, 0.0, 1.1, H - 0.35, L / 2 - 0.3, W / 2 - 0.15, alb))
  parts.append(_box(0.0, 0.0, H - 0.35, H, L / 2, W / 2, alb))
  return parts, L, W


def vehicle(rng: np.random.Generator, kind: int) -> tuple[list[Part], float, float]:
  return {CAR: car, OTHER_VEHICLE: van, TRUCK: truck, BUS: bus}[kind](rng)


def person(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """Legs (shank and thigh), arms, torso and head; legs and arms swing in opposite phase.

  Clothed proportions (0.61-0.73 m across the arms, torso 0.28 m deep, thighs 0.18 m) and
  clothing albedo as measured on the real KITTI pedestrians of kitti-instances at equal range
  (`realism.instances`: about 0.6 m wide at 20-30 m, remission ~0.4 within 20 m); 1.58-1.95 m
  tall (mean 1.76 m, KITTI's mean pedestrian box height)."""
  h = rng.uniform(1.58, 1.95)
  sw = rng.uniform(0.19, 0.25)
  a = float(rng.uniform(0.23, 0.56))
  stride = 0.25 * h
  parts = []
  for s, ph in ((1.0, 0.0), (-1.0, np.pi)):
    parts.append(Part("cyl", (0.0, s * 0.1, 0.0, 0.27 * h, 0.075), a, swing=(stride, 0.0, ph)))
    parts.append(Part("cyl", (0.0, s * 0.1, 0.27 * h, 0.49 * h, 0.09), a,
                      swing=(0.5 * stride, 0.0, ph)))
    parts.append(Part("cyl", (0.0, s * (sw + 0.06), 0.47 * h, 0.81 * h, 0.055), a,
                      swing=(0.4 * stride, 0.0, ph + np.pi)))
  parts.append(_box(0.0, 0.0, 0.48 * h, 0.83 * h, 0.14, sw, a))
  r = 0.055 * h
  parts.append(Part("ell", (0.02, 0.0, 0.92 * h, r, r, 1.15 * r), float(rng.uniform(0.23, 0.52))))
  return parts, 0.5, 2 * sw


def cyclist(rng: np.random.Generator, motor: bool = False) -> tuple[list[Part], float, float]:
  """Bicycle (spoked wheels let rays through) or motorcycle, with a pedalling rider."""
  a = float(rng.uniform(0.25, 0.6))
  frame = paint(rng)
  rw = 0.32 if motor else 0.34
  por = 0.0 if motor else 0.6
  wb = 0.7 if motor else 0.53
  parts = [_box(x, 0.0, 0.0, 2 * rw, rw, 0.04 if not motor else 0.07, 0.04, porosity=por)
           for x in (wb, -wb)]
  if motor:
    parts.append(_box(0.0, 0.0, 0.35, 0.95, 0.6, 0.2, frame))
  else:
    parts.append(_box(0.0, 0.0, 0.45, 0.8, 0.45, 0.03, frame, porosity=0.5))
  parts.append(_box(wb - 0.1, 0.0, 0.95, 1.05, 0.04, 0.3, 0.1))
  seat = 0.95 if motor else 1.0
  parts.append(_box(-0.05, 0.0, seat, seat + 0.55, 0.15, 0.19, a))
  parts.append(_box(0.15, 0.0, seat + 0.3, seat + 0.55, 0.2, 0.19, a))
  for s, ph in ((1.0, 0.0), (-1.0, np.pi)):
    pedal = (0.0, 0.0 if motor else 0.1, ph)
    parts.append(Part("cyl", (0.05, s * 0.13, 0.25, seat, 0.07), a, swing=pedal))
    parts.append(_box(0.3, s * 0.2, seat + 0.35, seat + 0.45, 0.25, 0.04, a))
  r = 0.12 if motor else 0.1
  parts.append(Part("ell", (0.2, 0.0, seat + 0.7, r, r, 1.1 * r), 0.3 if motor else a))
  return parts, 1.8 if not motor else 2.1, 0.6


def bicycle(rng: np.random.Generator) -> tuple[list[Part], float, float]:
  """A parked bicycle (bicycle id, no rider)."""
  frame = float(rng.uniform(0.15, 0.55))
  parts = [_box(x, 0.0, 0.0, 0.68, 0.34, 0.03, 0.2, porosity=0.6) for x in (0.53, -0.53)]
  parts.append(_box(0.0, 0.0, 0.45, 0.85, 0.45, 0.03, frame, porosity=0.5))
  parts.append(_box(0.45, 0.0, 0.95, 1.02, 0.04, 0.28, 0.1))
  return parts, 1.8, 0.6


def place(builder: PartBuilder, parts: list[Part], sem: int, inst: int, x: float,
          y: float, z: float, yaw: float, agent: int = -1) -> None:
  """Adds a thing's parts: in world coordinates at (x, y, z, yaw) when static (agent < 0),
  else in the local frame for `kitti.world` to move."""
  c, s = np.cos(yaw), np.sin(yaw)
  for pt in parts:
    g = list(pt.geom)
    if agent < 0:
      lx, ly = g[0], g[1]
      g[0], g[1] = x + c * lx - s * ly, y + s * lx + c * ly
      if pt.kind == "box":
        g[2] += z
        g[6] += yaw
      elif pt.kind == "cyl":
        g[2] += z
        g[3] += z
      else:
        g[2] += z
    builder.add(pt.kind, g, sem, inst, pt.albedo, pt.porosity, pt.scatter, pt.drop, agent,
                pt.swing if agent >= 0 else (0.0, 0.0, 0.0))
