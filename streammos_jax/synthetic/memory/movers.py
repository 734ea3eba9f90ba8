"""The street world's "memory" mover profile (`world.build_world(..., movers="memory")`, hooked
in by `world.movers.MemoryMovers`).

It adds to the default world what a feature memory is for, all in a street setting:

- slow movers: extra pedestrians at 0.55-1.0 m/s (under 0.5 m over the 3 input frames), slow
  starts (pedestrians ramp their pace up over 1-2 s, vehicles accelerate gently) and congested
  main-road lanes whose vehicles creep at 1.5-4.5 m/s;
- stop-and-go: pedestrians and cyclists stop 2-4 times for 1-3 s, vehicles in the lanes other
  than the ego's stop 1-3 times on top of the traffic lights (IDM queues turn that into
  stop-and-go waves);
- movers hidden in recent frames: on the ego's side, no-parking stretches of the parking lane
  with groups of short planter hedges (1-1.8 m, 0.8-1.6 m apart) between bays of parked cars; on
  the other side, hedge segments and advertising pillars at the curb. Pedestrians walk on the
  sidewalk strip behind them; as the ego passes, the planters' shadows sweep over them, so a
  walker seen through one gap is hidden for 2-5 frames and seen again through the next.

Every draw of this profile comes from its own generator (`aux_rng`), so the default profile
draws, and builds, what it always did. The memory world is the default world (same road,
buildings, traffic and, outside the planter stretches, parked cars) with these changes; its
instance ids after the first planter row differ from the default world's.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from streammos_jax.synthetic.classes import BICYCLIST, BUILDING, CAR, PERSON, TRUCK, VEGETATION
from streammos_jax.synthetic.primitives import PrimBuilder

PROFILES = ("default", "memory")


@dataclasses.dataclass(frozen=True)
class MemoryProfile:
  """Parameters of the memory profile (ranges are uniform draws)."""
  # Occluder rows per side (right: the ego's side; left), row_len long, row_every apart.
  row_every: tuple = ((10.0, 30.0), (25.0, 60.0))
  row_len: tuple = (30.0, 60.0)
  first_row: tuple = (-35.0, -15.0)    # start of the first row on the ego's side
  occ_len: tuple = (1.0, 1.8)          # one planter / hedge segment along the road (m)
  occ_gap: tuple = (0.8, 1.6)          # gap between two occluders (m)
  occ_height: tuple = (1.9, 2.5)
  occ_inner: float = 11.05             # lateral |d| of the occluders' road-side face
  planter_p: tuple = (1.0, 0.0)        # per side: rows of planter hedges in the parking lane
  planter_inner: float = 9.0           # their road-side face (parking lane 8.5-11)
  group_len: tuple = (8.0, 16.0)       # planter rows: planter groups between parking bays
  bay_p: float = 0.25                  # chance of a bay of 1-2 parked cars before a group
  pillar_p: float = 0.25               # share of advertising pillars / booths (building)
  pillar_d: tuple = (1.0, 1.4)         # their diameter (m)
  # Pedestrians behind the rows.
  hidden_d: tuple = (13.0, 13.7)       # lateral |d| of their walking strip
  walk_band: tuple = (12.7, 13.7)      # default sidewalk walkers moved behind the furniture
  hidden_every: tuple = (1.8, 4.0)     # spacing along a row (m), each direction
  hidden_holds_n: tuple = (0, 1)       # they mostly walk
  # Extra slow pedestrians on the whole sidewalk.
  slow_every: tuple = (10.0, 25.0)
  slow_speed: tuple = (0.55, 1.0)
  slow_p_hidden: float = 0.6           # share of slow walkers among the hidden ones
  # Stop-and-go of pedestrians and cyclists: 2-4 holds of 1-3 s, 1.5-4 s apart.
  holds_n: tuple = (2, 4)
  hold_len: tuple = (1.0, 3.0)
  hold_gap: tuple = (1.5, 4.0)
  ped_multi_p: float = 0.5             # default pedestrians given repeated holds
  cyclist_multi_p: float = 0.8
  ramp_up: tuple = (1.0, 2.0)          # pedestrian slow start (s to full pace)
  ramp_down: tuple = (0.4, 1.0)
  # Main-road vehicles other than the ego's lane.
  congested_p: float = 0.35            # a lane is congested: its vehicles creep
  congested_v0: tuple = (1.5, 4.5)
  veh_hold_p: float = 0.5              # vehicles with 1-3 extra stops
  veh_holds_n: tuple = (1, 3)
  veh_hold_len: tuple = (1.5, 4.0)
  veh_hold_gap: tuple = (2.0, 5.0)
  veh_amax: tuple = (0.7, 1.2)         # gentle starts of cars (trucks x 0.7)


MEMORY = MemoryProfile()


def check_profile(movers: str) -> None:
  """ValueError on an unknown profile name."""
  if movers not in PROFILES:
    raise ValueError(f"unknown movers profile {movers!r}; choose one of {PROFILES}")


def aux_rng(rng: np.random.Generator) -> np.random.Generator:
  """The profile's own generator, seeded from `rng`'s seed (drawing from it leaves rng as is)."""
  ss = rng.bit_generator.seed_seq
  return np.random.default_rng(np.random.SeedSequence(ss.entropy,
                                                      spawn_key=tuple(ss.spawn_key) + (0x6D656D,)))


def multi_holds(rng: np.random.Generator, n: tuple, length: tuple, gap: tuple, t0: float,
                t1: float) -> list[tuple]:
  """n[0]..n[1] stop windows (s) of `length`, `gap` apart, the first starting in [t0, t1]."""
  k = int(rng.integers(n[0], n[1] + 1))
  t = rng.uniform(t0, t1)
  out = []
  for _ in range(k):
    d = rng.uniform(*length)
    out.append((t, t + d))
    t += d + rng.uniform(*gap)
  return out


def hold_array(holds: list) -> np.ndarray:
  """Per-agent lists of windows (or one (t0, t1) pair) -> [A, H, 2], padded with inf."""
  lists = [[tuple(h)] if len(h) and np.ndim(h[0]) == 0 else list(h) for h in holds]
  H = max(1, max(len(x) for x in lists))
  out = np.full((len(lists), H, 2), np.inf)
  for i, x in enumerate(lists):
    if x:
      out[i, :len(x)] = x
  return out


def ped_speed(tt: np.ndarray, v0: np.ndarray, hold: np.ndarray, ramp: np.ndarray) -> np.ndarray:
  """Pedestrian pace [T, P] at times tt [T]: v0 [P] outside the hold windows [P, H, 2], 0 in
  them, slowing down over ramp[:, 1] s before and picking up over ramp[:, 0] s after each."""
  t = tt[:, None, None]
  s, e = hold[None, :, :, 0], hold[None, :, :, 1]
  with np.errstate(invalid="ignore"):
    g = np.maximum((s - t) / ramp[None, :, 1, None], (t - e) / ramp[None, :, 0, None])
  g = np.nan_to_num(g, nan=1.0, posinf=1.0)
  return v0[None] * np.clip(g, 0.0, 1.0).min(axis=2)


def add_occluders(sb: PrimBuilder, rng: np.random.Generator, road, x_lo: float, x_hi: float,
                  near_cross: Callable, zg: Callable, vehicle_shape: Callable,
                  new_inst: Callable, p: MemoryProfile = MEMORY) -> list[tuple]:
  """Rows of occluders with gaps, per side: planter hedges in the parking lane (a no-parking
  stretch: the default world's parked vehicles there leave `sb`, and bays of 1-2 parked cars
  come back between the planter groups), or hedge segments and advertising pillars at the
  sidewalk's road edge. Returns the rows as (side, x start, x end)."""
  rows = []
  for k, side in enumerate((-1.0, 1.0)):
    # The ego's side starts with a row where the ego starts (x = 0), so that every sequence
    # passes some; the other side's rows start anywhere.
    x = rng.uniform(*p.first_row) if k == 0 else x_lo + rng.uniform(0.0, p.row_every[k][1])
    while x < x_hi:
      x_end = x + rng.uniform(*p.row_len)
      planters = rng.random() < p.planter_p[k]
      if planters:
        _clear_parking(sb, road, side, x - 1.0, x_end + 1.0)
      inner = p.planter_inner if planters else p.occ_inner
      xs = x
      while xs < x_end:
        if planters and rng.random() < p.bay_p:        # a parking bay of 1-2 cars
          for _ in range(int(rng.integers(1, 3))):
            if xs + 5.6 > x_end:
              break
            xs += 0.6
            if not near_cross(xs + 2.5, 5.5 + 3.5):
              _park(sb, rng, road, zg, xs + 2.5, side, vehicle_shape, new_inst)
            xs += 5.0
          xs += 0.6
        group_end = xs + (rng.uniform(*p.group_len) if planters else x_end - xs)
        while xs < min(group_end, x_end):
          ln = rng.uniform(*p.occ_len)
          xc = xs + ln / 2
          if not near_cross(xc, 8.0 + ln / 2 + 1.0):
            _occluder(sb, rng, road, zg, xc, ln, side, inner, pillar=not planters, p=p)
          xs += ln + rng.uniform(*p.occ_gap)
      rows.append((side, x, x_end))
      x = x_end + rng.uniform(*p.row_every[k])
  return rows


def _occluder(sb: PrimBuilder, rng: np.random.Generator, road, zg: Callable, xc: float,
              ln: float, side: float, inner: float, pillar: bool, p: MemoryProfile) -> None:
  """One tall occluder ln long at x xc, its road-side face at |d| = inner: a hedge segment /
  planter (vegetation box) or, where pillar, now and then an advertising pillar (building)."""
  h = rng.uniform(*p.occ_height)
  if pillar and rng.random() < p.pillar_p:
    r = rng.uniform(*p.pillar_d) / 2
    bx, by = road.to_world(xc, side * (inner + r))
    z0 = zg(bx, by)
    sb.add("cyl", (bx, by, z0 - 0.1, z0 + h + 0.4, r), BUILDING, 0, rng.uniform(0.2, 0.5))
  else:
    hw = rng.uniform(0.22, 0.3)
    bx, by = road.to_world(xc, side * (inner + hw))
    sb.add("box", (bx, by, zg(bx, by) + h / 2 - 0.1, ln / 2, hw, h / 2 + 0.1,
                   float(road.heading(xc))), VEGETATION, 0, rng.uniform(0.3, 0.5))


def _park(sb: PrimBuilder, rng: np.random.Generator, road, zg: Callable, xc: float,
          side: float, vehicle_shape: Callable, new_inst: Callable) -> None:
  """A parked car at x xc in the parking lane (as the default world parks them)."""
  parts, _ = vehicle_shape(rng, CAR)
  px, py = road.to_world(xc, side * rng.uniform(9.6, 9.9))
  yaw = float(road.heading(xc)) + (0.0 if side < 0 else np.pi) + rng.normal(0, 0.03)
  iid, refl = new_inst(), rng.uniform(0.05, 0.6)
  for dx, dz, hx, hy, hz in parts:
    cx, cy = px + dx * np.cos(yaw), py + dx * np.sin(yaw)
    sb.add("box", (cx, cy, zg(px, py) + dz, hx, hy, hz, yaw), CAR, iid, refl)


def _clear_parking(sb: PrimBuilder, road, side: float, x0: float, x1: float) -> None:
  """Takes the parked vehicles of one side's parking lane between x0 and x1 out of `sb`."""
  boxes = sb.rows["box"]
  drop = set()
  for geom, sem, inst, *_ in boxes:
    if inst > 0 and sem in (CAR, TRUCK):
      d = float(road.lateral(geom[0], geom[1]))
      if side * d > 8.0 and abs(d) < 11.5 and x0 - 5.0 < geom[0] < x1 + 5.0:
        drop.add(inst)
  sb.rows["box"] = [r for r in boxes if r[2] not in drop]


def add_pedestrians(rng: np.random.Generator, rows: list[tuple], x_lo: float, x_hi: float,
                    warm: float, add_ped: Callable,
                    p: MemoryProfile = MEMORY) -> None:
  """Extra pedestrians: walkers on the strip behind each occluder row, and slow walkers on
  every sidewalk. add_ped(side, sign, d, x, v0, holds, ramp) adds one (x along the road)."""
  def holds(n=p.holds_n):
    return multi_holds(rng, n, p.hold_len, p.hold_gap, 0.0, warm + 4.0)

  def ramp():
    return (rng.uniform(*p.ramp_up), rng.uniform(*p.ramp_down))

  for side, x0, x1 in rows:
    for sign in (1.0, -1.0):
      x = x0 - 6.0 + rng.uniform(0.0, p.hidden_every[1])
      while x < x1 + 6.0:
        slow = rng.random() < p.slow_p_hidden
        v = rng.uniform(*p.slow_speed) if slow else rng.uniform(1.0, 1.5)
        add_ped(side, sign, side * rng.uniform(*p.hidden_d), x, v, holds(p.hidden_holds_n),
                ramp())
        x += rng.uniform(*p.hidden_every)
  for side in (-1.0, 1.0):
    for sign in (1.0, -1.0):
      x = x_lo + rng.uniform(0.0, p.slow_every[1])
      while x < x_hi:
        add_ped(side, sign, side * rng.uniform(*p.walk_band), x, rng.uniform(*p.slow_speed),
                holds(), ramp())
        x += rng.uniform(*p.slow_every)


def ped_shape(ab: PrimBuilder, rng: np.random.Generator, iid: int, idx: int) -> None:
  """A pedestrian's body and head (as the default world draws them)."""
  h, r, refl = rng.uniform(1.5, 1.9), rng.uniform(0.17, 0.25), rng.uniform(0.2, 0.45)
  ab.add("cyl", (0.0, 0.0, 0.0, 0.82 * h, r), PERSON, iid, refl, idx)
  ab.add("ell", (0.0, 0.0, 0.9 * h, 0.1, 0.1, 0.12), PERSON, iid, refl, idx)


def walk_d(d: float, p: MemoryProfile = MEMORY) -> float:
  """A main sidewalk's walking line moved to the strip behind the occluders: the default
  world's |d| 11.6-13.6 -> walk_band."""
  lo, hi = p.walk_band
  return float(np.sign(d) * (lo + (abs(d) - 11.6) / 2.0 * (hi - lo)))


def restyle_agents(rng: np.random.Generator, kinds: list, sems: list, lane_of: list,
                   main_lanes: set, ego_lane: int, v0: list, amax: list, hold: list,
                   t_total: float, warm: float, p: MemoryProfile = MEMORY) -> list:
  """Repeated holds, gentle starts and congested lanes for the default world's agents (lists
  edited in place); the ego's lane keeps its default traffic. Returns each agent's pedestrian
  ramp (up, down) in s ((1, 1) for the others)."""
  congested = {li: rng.random() < p.congested_p for li in sorted(main_lanes - {ego_lane})}
  ramps = []
  for i, (kind, sem) in enumerate(zip(kinds, sems)):
    ramp = (1.0, 1.0)
    if kind == "ped":
      ramp = (rng.uniform(*p.ramp_up), rng.uniform(*p.ramp_down))
      if v0[i] > 0 and rng.random() < p.ped_multi_p:
        hold[i] = multi_holds(rng, p.holds_n, p.hold_len, p.hold_gap, 0.0, warm + 4.0)
    elif sem == BICYCLIST:
      if rng.random() < p.cyclist_multi_p:
        hold[i] = multi_holds(rng, p.holds_n, p.hold_len, p.hold_gap, 0.0, warm + 4.0)
      amax[i] = rng.uniform(0.5, 0.9)
    elif kind == "veh" and sem in (CAR, TRUCK) and lane_of[i] != ego_lane:
      amax[i] = rng.uniform(*p.veh_amax) * (0.7 if sem == TRUCK else 1.0)
      if congested.get(lane_of[i], False):
        v0[i] = rng.uniform(*p.congested_v0)
      if rng.random() < p.veh_hold_p:
        extra = multi_holds(rng, p.veh_holds_n, p.veh_hold_len, p.veh_hold_gap, 0.0,
                            t_total - 3.0)
        old = [hold[i]] if np.isfinite(hold[i][0]) else []
        hold[i] = old + extra
    ramps.append(ramp)
  return ramps
