"""The street world's layout: ground height field, main road, lanes and where the crossings are.

The main road follows x with a gentle sinusoidal curve; its lateral coordinate d (left of +x is
positive) decides the ground class (`model.World.ground_class`):

  |d| <  8.5   road (40): 4 lanes of 3.5 m (right-hand traffic) + 1.5 m bike lanes
  |d| < 11.0   parking (44), where parked vehicles stand
  |d| < 14.0   sidewalk (48), pedestrians, poles and signs at its road edge
  beyond       terrain (72) with trees, fences and buildings (set back 16-22 m)

Perpendicular cross streets at the intersections (`StreetLayout.crossings`) reach CROSS_LEN m
from the main road. `Ground` and `Road` are shared with the kitti preset's scenes.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.scene import DT

MOVING_SPEED = 0.5            # m/s, the moving-label threshold
SENSOR_HEIGHT = 1.73          # m above ground (KITTI)

LANE = 3.5
BIKE_EDGE, PARK_EDGE, WALK_EDGE = 8.5, 11.0, 14.0
CROSS_HALF, CROSS_WALK = 5.5, 8.0        # cross street half width, its sidewalk edge
STOP_LINE_MAIN = 9.5                     # main-road stop line, distance before the crossing
STOP_LINE_CROSS = 15.5                   # cross-street stop line, |d| from the main road axis
CROSS_LEN = 110.0                        # cross streets extend this far from the main road


@dataclasses.dataclass
class Ground:
  """Smooth height field h(x, y) = sum of gentle sinusoids (grades of a few per cent)."""
  amp: np.ndarray      # [K]
  kx: np.ndarray       # [K] rad/m
  ky: np.ndarray
  phase: np.ndarray

  @staticmethod
  def random(rng: np.random.Generator) -> "Ground":
    """Three sinusoids of 150-400 m wavelength, amplitudes 0.3-1.5 m (scaled down per term)."""
    k = 3
    wl = rng.uniform(150.0, 400.0, k)
    ang = rng.uniform(-0.6, 0.6, k) + np.array([0.0, 0.0, np.pi / 2])
    return Ground(amp=rng.uniform(0.3, 1.5, k) * np.array([1.0, 0.7, 0.4]),
                  kx=2 * np.pi / wl * np.cos(ang), ky=2 * np.pi / wl * np.sin(ang),
                  phase=rng.uniform(0, 2 * np.pi, k))

  def height(self, x, y):
    """h(x, y), for arrays of any (matching) shape."""
    arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
    return np.sin(arg) @ self.amp

  def height_grad(self, x, y):
    """h, dh/dx, dh/dy in one pass."""
    arg = np.multiply.outer(x, self.kx) + np.multiply.outer(y, self.ky) + self.phase
    c = np.cos(arg) * self.amp
    return np.sin(arg) @ self.amp, c @ self.kx, c @ self.ky

  def grad(self, x, y):
    """dh/dx, dh/dy."""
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
    """y of the centre line at x."""
    return self.amp * np.sin(2 * np.pi * x / self.wavelength + self.phase)

  def heading(self, x):
    """Direction (rad) of the centre line at x."""
    k = 2 * np.pi / self.wavelength
    return np.arctan(self.amp * k * np.cos(k * x + self.phase))

  def to_world(self, x, d):
    """(x along, lateral d) -> world (X, Y)."""
    th = self.heading(x)
    return x - d * np.sin(th), self.center(x) + d * np.cos(th)

  def lateral(self, x, y):
    """Approximate signed lateral offset of world points from the centre line."""
    return (y - self.center(x)) * np.cos(self.heading(x))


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


@dataclasses.dataclass
class StreetLayout:
  """One sequence's ground, road, the stretch of road x in [x_lo, x_hi] that gets furniture and
  traffic, and the x of the intersections."""
  ground: Ground
  road: Road
  x_lo: float
  x_hi: float
  crossings: np.ndarray                 # [K]

  @staticmethod
  def random(rng: np.random.Generator, frames: int, warmup: int) -> "StreetLayout":
    """Draws ground, road and crossings. The extent does not depend on `frames` (up to 200),
    so a shorter sequence is a prefix of a longer one with the same seed."""
    ground = Ground.random(rng)
    road = Road(amp=rng.uniform(0.0, 10.0), wavelength=rng.uniform(350.0, 700.0),
                phase=rng.uniform(0, 2 * np.pi))
    travel = 15.0 * (max(frames, 200) + warmup) * DT
    x_lo, x_hi = -200.0, travel + 300.0
    crossings = []
    x = rng.uniform(-40.0, 60.0)
    while x < x_hi - 40:
      crossings.append(x)
      x += rng.uniform(70.0, 140.0)
    return StreetLayout(ground, road, x_lo, x_hi, np.array(crossings))

  def near_cross(self, x: float, margin: float):
    """Truthy when road x lies within `margin` of an intersection."""
    return len(self.crossings) and np.min(np.abs(self.crossings - x)) < margin

  def zg(self, x: float, y: float) -> float:
    """Ground height at world (x, y)."""
    return float(self.ground.height(x, y))

  def main_span(self, sign: float) -> tuple[float, float]:
    """(u_lo, u_hi) of a main-road lane driving in direction `sign` (u = sign * x)."""
    return (self.x_lo, self.x_hi) if sign > 0 else (-self.x_hi, -self.x_lo)

  def crossing_frame(self, xc: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """At the intersection xc: road heading, unit vectors along and across the main road, and
    the centre point (world xy)."""
    th = float(self.road.heading(xc))
    t_vec = np.array([np.cos(th), np.sin(th)])
    n_vec = np.array([-np.sin(th), np.cos(th)])
    return th, t_vec, n_vec, np.array(self.road.to_world(xc, 0.0))


def path_frame(yaw: float, gx: float, gy: float) -> np.ndarray:
  """The ego's [3, 3] rotation (forward, left, up columns) on a ground of gradient (gx, gy)."""
  f = np.array([np.cos(yaw), np.sin(yaw), 0.0])
  f[2] = gx * f[0] + gy * f[1]
  f /= np.linalg.norm(f)
  n = np.array([-gx, -gy, 1.0])
  n /= np.linalg.norm(n)
  left = np.cross(n, f)
  left /= np.linalg.norm(left)
  up = np.cross(f, left)
  return np.stack([f, left, up], axis=1)


def without_ego(num_agents: int, ego: int) -> tuple[np.ndarray, np.ndarray]:
  """The agents other than the ego (mask [A]) and their new ids (-1 for the ego)."""
  others = np.arange(num_agents) != ego
  remap = -np.ones(num_agents, np.int64)
  remap[others] = np.arange(num_agents - 1)
  return others, remap
