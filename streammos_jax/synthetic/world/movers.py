"""Mover profiles of the street world: the hooks `build.build_world` calls at fixed points.

`DefaultMovers` changes nothing (the default profile builds what the street world always
built). `MemoryMovers` is the memory study's profile (`memory.movers`: slow, stop-and-go and
briefly occluded movers); every draw it makes comes from a generator of its own, so the world's
own draws, and with them the default profile's bytes, stay as they are.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.classes import PERSON
from streammos_jax.synthetic.memory import movers as memory_movers
from streammos_jax.synthetic.primitives import PrimBuilder
from streammos_jax.synthetic.world import motion
from streammos_jax.synthetic.world.layout import Lane, StreetLayout
from streammos_jax.synthetic.world.traffic import AgentTable
from streammos_jax.synthetic.world.vehicles import InstanceIds, vehicle_shape


class DefaultMovers:
  """The default profile: no extra things, one hold window per agent, plain pauses."""

  def add_static(self, sb: PrimBuilder, lay: StreetLayout, ids: InstanceIds) -> None:
    """Adds the profile's static things (after the default furniture)."""

  def walk_line(self, lane: Lane) -> None:
    """May move a pedestrian walking line before it is used."""

  def add_agents(self, table: AgentTable, ids: InstanceIds, lay: StreetLayout,
                 main_lanes: set[int], ego: int, t_total: float, warm_s: float) -> None:
    """Edits the default agents and adds the profile's own (after the default pedestrians)."""

  def hold_array(self, holds: list) -> np.ndarray:
    """The table's hold windows as an array [A, 2]."""
    return np.array(holds, np.float64)

  def ped_speed(self, tt: np.ndarray, v0: np.ndarray, hold: np.ndarray,
                ped: np.ndarray) -> np.ndarray:
    """Pedestrian pace [T, P]: v0, 0 inside the hold window."""
    return motion.paused_speed(tt, v0, hold)


class MemoryMovers(DefaultMovers):
  """The memory profile (`memory.movers`); draws from `memory_movers.aux_rng(rng)` only."""

  def __init__(self, rng: np.random.Generator) -> None:
    self.rng = memory_movers.aux_rng(rng)
    self.rows: list[tuple] = []       # occluder rows (side, x start, x end)
    self.ramps: list[tuple] = []      # per agent: pedestrian ramp (up, down) s

  def add_static(self, sb: PrimBuilder, lay: StreetLayout, ids: InstanceIds) -> None:
    """Rows of planters, hedges and pillars with gaps (parked cars cleared behind them)."""
    self.rows = memory_movers.add_occluders(sb, self.rng, lay.road, lay.x_lo, lay.x_hi,
                                            lay.near_cross, lay.zg, vehicle_shape, ids.new)

  def walk_line(self, lane: Lane) -> None:
    """Main sidewalks: the walking line moves to the strip behind the occluders."""
    if lane.kind == "main":
      lane.d = memory_movers.walk_d(lane.d)

  def add_agents(self, table: AgentTable, ids: InstanceIds, lay: StreetLayout,
                 main_lanes: set[int], ego: int, t_total: float, warm_s: float) -> None:
    """Repeated holds, gentle starts and congested lanes for the default agents; then walkers
    behind the occluder rows and slow walkers on every sidewalk."""
    self.ramps = memory_movers.restyle_agents(self.rng, table.kind, table.sem, table.lane,
                                              main_lanes, table.lane[ego], table.v0,
                                              table.amax, table.hold, t_total, warm_s)

    def add_ped(side, sign, d, x, v, holds, ramp):
      idx = table.add(PERSON, table.add_lane(Lane("main", d=d, sign=sign)), sign * x, v, 0.5,
                      0.0, holds, kind="ped")
      iid = ids.new()
      memory_movers.ped_shape(table.prims, self.rng, iid, idx)
      table.inst.append(iid)
      self.ramps.append(ramp)

    memory_movers.add_pedestrians(self.rng, self.rows, lay.x_lo, lay.x_hi, warm_s, add_ped)

  def hold_array(self, holds: list) -> np.ndarray:
    """[A, H, 2]: agents may hold several times."""
    return memory_movers.hold_array(holds)

  def ped_speed(self, tt: np.ndarray, v0: np.ndarray, hold: np.ndarray,
                ped: np.ndarray) -> np.ndarray:
    """Pace with slow starts and stops around each hold window."""
    return memory_movers.ped_speed(tt, v0, hold, np.array(self.ramps, np.float64)[ped])


def profile(movers: str, rng: np.random.Generator) -> DefaultMovers:
  """The hooks of profile `movers` ("default" or "memory"); ValueError on another name."""
  memory_movers.check_profile(movers)
  return MemoryMovers(rng) if movers == "memory" else DefaultMovers()
