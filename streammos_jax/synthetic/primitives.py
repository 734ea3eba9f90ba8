"""Primitive tables the ray caster (`raycast.cast`) intersects, with their material rules.

Geometry columns per kind (`NCOLS`): box: cx, cy, cz, hx, hy, hz, yaw (yaw-oriented box);
cyl: cx, cy, z0, z1, r (vertical cylinder, side surface); ell: cx, cy, cz, ax, ay, az
(axis-aligned ellipsoid). Two table types share them:

- `Prims` (small, hdl64, livox presets): sem, inst, remission `refl`, `noisy` ellipsoid crowns.
- `Parts` (kitti preset): sem, inst and materials: `porosity` (a ray passes through),
  `scatter` (mean extra depth, m, exponential), `drop` (a hit returns nothing), `albedo` (input
  of the HDL-64E remission model), `agent`, `swing` (gait offsets of agents' parts).

Each table type carries its own `perturb` (how hits are let through or scattered): both draw
from the frame's generator in their own order, which fixes every preset's output bits.
"""
from __future__ import annotations

import dataclasses

import numpy as np

NCOLS = {"box": 7, "cyl": 5, "ell": 6}


@dataclasses.dataclass
class Prims:
  """A table of one primitive kind. `p` holds the geometry columns:

  box: cx, cy, cz, hx, hy, hz, yaw; cyl: cx, cy, z0, z1, r; ell: cx, cy, cz, ax, ay, az.
  Per-primitive attributes: sem (static id), inst (instance id, 0 for stuff), refl (remission),
  agent (index into the agent table, -1 for static), noisy (ellipsoid crowns).
  """
  kind: str
  p: np.ndarray
  sem: np.ndarray
  inst: np.ndarray
  refl: np.ndarray
  agent: np.ndarray
  noisy: np.ndarray

  @staticmethod
  def empty(kind: str) -> "Prims":
    n = NCOLS[kind]
    return Prims(kind, np.zeros((0, n)), np.zeros(0, np.int64), np.zeros(0, np.int64),
                 np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool))

  def __len__(self) -> int:
    return self.p.shape[0]

  def perturb(self, k: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Material rule of `raycast.cast` for hits t of rows k: noisy crowns let some rays
    through (30 %) and scatter the rest inside the volume (|N(0, 0.3)| m)."""
    if self.kind != "ell" or not self.noisy.any():
      return t
    noisy = self.noisy[k]
    through = noisy & (rng.random(t.size) < 0.3)
    return np.where(through, np.inf, t + noisy * np.abs(rng.normal(0.0, 0.3, t.size)))


class PrimBuilder:
  """Collects primitives row by row, then freezes them into `Prims` tables."""

  def __init__(self):
    self.rows = {"box": [], "cyl": [], "ell": []}

  def add(self, kind, geom, sem, inst=0, refl=0.3, agent=-1, noisy=False):
    self.rows[kind].append((list(geom), sem, inst, refl, agent, noisy))

  def build(self) -> dict[str, Prims]:
    out = {}
    for kind, rows in self.rows.items():
      if not rows:
        out[kind] = Prims.empty(kind)
        continue
      g, s, i, r, a, n = zip(*rows)
      out[kind] = Prims(kind, np.array(g, np.float64), np.array(s, np.int64),
                        np.array(i, np.int64), np.array(r, np.float64),
                        np.array(a, np.int64), np.array(n, bool))
    return out


@dataclasses.dataclass
class Parts:
  """A table of one primitive kind (geometry columns as in `Prims`) with materials.

  swing [n, 3]: gait amplitude along the agent's heading (m), vertical amplitude (m) and phase
  (rad); zero for rigid parts."""
  kind: str
  p: np.ndarray
  sem: np.ndarray
  inst: np.ndarray
  albedo: np.ndarray
  porosity: np.ndarray
  scatter: np.ndarray
  drop: np.ndarray
  agent: np.ndarray
  swing: np.ndarray

  def __len__(self) -> int:
    return self.p.shape[0]

  def replace(self, **kw) -> "Parts":
    return dataclasses.replace(self, **kw)

  def perturb(self, k: np.ndarray, t: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Material rule of `raycast.cast` for hits t of rows k: porous rows let rays through,
    scattering rows add an exponential depth."""
    por, sca = self.porosity[k], self.scatter[k]
    if (por > 0).any():
      t = np.where(rng.random(t.size) < por, np.inf, t)
    if (sca > 0).any():
      t = t + rng.exponential(1.0, t.size) * sca
    return t


_FIELDS = ("sem", "inst", "albedo", "porosity", "scatter", "drop", "agent")
_DTYPES = (np.int64, np.int64, np.float64, np.float64, np.float64, np.float64, np.int64)


class PartBuilder:
  """Collects primitives row by row; `build()` freezes them into one `Parts` per kind."""

  def __init__(self):
    self.rows = {k: [] for k in NCOLS}

  def add(self, kind: str, geom, sem: int, inst: int = 0, albedo: float = 0.3,
          porosity: float = 0.0, scatter: float = 0.0, drop: float = 0.0, agent: int = -1,
          swing=(0.0, 0.0, 0.0)) -> None:
    assert len(geom) == NCOLS[kind], (kind, geom)
    self.rows[kind].append((tuple(float(g) for g in geom), sem, inst, albedo, porosity,
                            scatter, drop, agent, tuple(swing)))

  def __len__(self) -> int:
    return sum(len(r) for r in self.rows.values())

  def build(self) -> dict[str, Parts]:
    out = {}
    for kind, rows in self.rows.items():
      n = len(rows)
      cols = list(zip(*rows)) if rows else [()] * 9
      geom = np.array(cols[0], np.float64).reshape(n, NCOLS[kind])
      attrs = {f: np.array(cols[i + 1], dt).reshape(n) for i, (f, dt) in
               enumerate(zip(_FIELDS, _DTYPES))}
      swing = np.array(cols[8], np.float64).reshape(n, 3)
      out[kind] = Parts(kind, geom, swing=swing, **attrs)
    return out


def concat(parts: list[Parts]) -> dict[str, np.ndarray]:
  """Per-primitive attributes of a list of tables, concatenated in list order."""
  return {f: np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS}
