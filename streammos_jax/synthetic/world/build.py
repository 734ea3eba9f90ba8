"""`build_world`: one sequence's street world, built part by part in a fixed order.

The order is the order of the random draws, and the presets' bytes depend on it: layout
(`layout`), then per side the buildings, trees, poles and the parked row (`props`, `vehicles`),
the corner poles, the mover profile's static things (`movers`); then the agents (`traffic`:
main road with the ego and cyclists, cross streets, pedestrians, then the profile's own), and
last their motion (`motion`). A new part that draws from `rng` changes every preset that builds
this world (small, small_memory, hdl64, livox); give it a generator of its own, as the memory
profile has, to leave them as they are.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.synthetic.scene import DT
from streammos_jax.synthetic.primitives import PrimBuilder
from streammos_jax.synthetic.world import motion, props, traffic
from streammos_jax.synthetic.world import movers as movers_lib
from streammos_jax.synthetic.world.layout import StreetLayout, without_ego
from streammos_jax.synthetic.world.model import Agents, World
from streammos_jax.synthetic.world.traffic import AgentTable
from streammos_jax.synthetic.world.vehicles import InstanceIds, parked_row


def build_static(rng: np.random.Generator, lay: StreetLayout, ids: InstanceIds, density: float,
                 profile: movers_lib.DefaultMovers) -> PrimBuilder:
  """Furniture and parked vehicles of both sides, corner poles, the profile's static things."""
  sb = PrimBuilder()
  for side in (-1.0, 1.0):
    props.buildings_and_fences(sb, rng, lay, side)
    props.trees_and_bushes(sb, rng, lay, side)
    props.poles_and_signs(sb, rng, lay, side)
    parked_row(sb, rng, lay, ids, side, density)
  props.corner_poles(sb, lay)
  profile.add_static(sb, lay, ids)
  return sb


def build_agents(rng: np.random.Generator, lay: StreetLayout, ids: InstanceIds, frames: int,
                 warmup: int, density: float, profile: movers_lib.DefaultMovers
                 ) -> tuple[AgentTable, int, int]:
  """All agents: (table, ego index, number of IDM vehicles: they come first)."""
  t_total = (max(frames, 100) + warmup) * DT       # horizon for stop events (prefix-stable)
  table = AgentTable()
  ego = traffic.main_road(rng, lay, table, ids, t_total, density)
  traffic.cross_streets(rng, lay, table, ids, t_total, warmup * DT, density)
  n_veh = len(table)
  main_lanes = table.main_lanes()
  traffic.pedestrians(rng, lay, table, ids, t_total, density, profile.walk_line)
  profile.add_agents(table, ids, lay, main_lanes, ego, t_total, warmup * DT)
  return table, ego, n_veh


def build_world(rng: np.random.Generator, frames: int, warmup: int = 30,
                density: float = 1.0, movers: str = "default") -> World:
  """Builds one sequence's world and simulates `frames` frames of traffic (after `warmup`).

  movers "memory" adds slow, stop-and-go and occluded movers (`memory.movers`) from a generator
  of its own, so "default" draws, and builds, exactly what it always did."""
  profile = movers_lib.profile(movers, rng)
  lay = StreetLayout.random(rng, frames, warmup)
  ids = InstanceIds()
  static = build_static(rng, lay, ids, density, profile).build()
  table, ego, n_veh = build_agents(rng, lay, ids, frames, warmup, density, profile)
  hold = profile.hold_array(table.hold)
  tr = motion.simulate(rng, lay, table, n_veh, frames, warmup, hold, profile.ped_speed)

  # The ego is no agent of the world: the others are renumbered without it.
  A = len(table)
  others, remap = without_ego(A, ego)
  agent_prims = table.prims.build()
  for pr in agent_prims.values():
    pr.agent[:] = remap[pr.agent]
  sem = np.array(table.sem)
  agents = Agents(sem=sem[others], inst=np.array(table.inst), xy=tr.xy[:, others],
                  z=tr.z[:, others], yaw=tr.yaw[:, others], speed=tr.speed[:, others])
  return World(ground=lay.ground, road=lay.road, crossings=lay.crossings, static=static,
               agent_prims=agent_prims, agents=agents, ego_xy=tr.xy[:, ego],
               ego_yaw=tr.yaw[:, ego], ego_speed=tr.speed[:, ego])
