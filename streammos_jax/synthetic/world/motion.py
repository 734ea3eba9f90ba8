"""How the street world's agents move: the Intelligent Driver Model and one sequence's tracks.

Vehicles (cars, trucks, cyclists, the ego) follow the Intelligent Driver Model (`idm`): they keep
their distance to the vehicle ahead in their lane, so they never overlap, stop at red traffic
lights on the main road (one light cycle per intersection) and at the cross streets' stop lines,
and stand still in their hold windows. Pedestrians walk at their own pace except while they
pause. `idm` is shared with the kitti preset's world.
"""
from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from streammos_jax.synthetic.scene import DT
from streammos_jax.synthetic.world.layout import (CROSS_LEN, STOP_LINE_CROSS, STOP_LINE_MAIN,
                                                  StreetLayout)
from streammos_jax.synthetic.world.traffic import AgentTable

STEPS_PER_FRAME = 2


def lane_leaders(lane_of_A: np.ndarray, u_A: np.ndarray, vehicle_A: np.ndarray) -> np.ndarray:
  """Each vehicle's leader: the next vehicle ahead (larger u) in its lane, -1 for none."""
  leader = np.full(lane_of_A.shape[0], -1)
  for li in np.unique(lane_of_A[vehicle_A]):
    ids = np.where(vehicle_A & (lane_of_A == li))[0]
    ids = ids[np.argsort(u_A[ids])]
    leader[ids[:-1]] = ids[1:]
  return leader


def idm(u: np.ndarray, v: np.ndarray, v0: np.ndarray, length: np.ndarray, leader: np.ndarray,
        amax: np.ndarray, stops_u: np.ndarray, red: Callable[[int], np.ndarray], hold: np.ndarray,
        steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
  """Intelligent Driver Model for all vehicles at once; returns u, v histories [steps+1, A].

  leader[i]: index of the vehicle ahead in the same lane (-1 none; order never changes).
  stops_u [A, K]: stop-line positions of the front bumper (inf: none); red(step) -> [A, K] bool.
  hold [A, 2] or [A, H, 2]: time windows (s) in which the vehicle wants to stand still.
  """
  b, s0, th, bmax = 2.0, 2.0, 1.2, 5.0
  us, vs = [u.copy()], [v.copy()]
  has = leader >= 0
  li = np.where(has, leader, 0)
  hold = hold if hold.ndim == 3 else hold[:, None]
  for k in range(steps):
    t = k * dt
    holding = ((t >= hold[..., 0]) & (t < hold[..., 1])).any(axis=-1)
    want = np.where(holding, 1.0, v0)
    free = 1.0 - (v / want) ** 4
    gap = np.where(has, u[li] - length[li] / 2 - (u + length / 2), np.inf)
    dv = np.where(has, v - v[li], 0.0)
    dist = stops_u - (u + length / 2)[:, None]
    active = red(k) & (dist > -0.5) & (dist >= (v ** 2 / (2 * bmax))[:, None] - 0.5)
    dist = np.where(active, np.maximum(dist, 0.05), np.inf).min(axis=1)
    acc = free
    for g, rel in ((gap, dv), (dist, v)):
      sstar = s0 + np.maximum(0.0, v * th + v * rel / (2 * np.sqrt(amax * b)))
      acc = np.minimum(acc, free - (sstar / np.maximum(g, 0.05)) ** 2)
    acc = np.clip(amax * acc, -8.0, amax)
    v = np.maximum(v + acc * dt, 0.0)
    v = np.where(holding, np.maximum(np.minimum(v, v - 3.0 * dt), 0.0), v)   # brake to a stop
    u = u + v * dt
    us.append(u.copy())
    vs.append(v.copy())
  return np.stack(us), np.stack(vs)


def paused_speed(tt: np.ndarray, v0: np.ndarray, hold: np.ndarray) -> np.ndarray:
  """Pedestrian pace [T, P] at times tt [T]: v0 [P], 0 inside each one's hold window [P, 2]."""
  return np.where((tt[:, None] >= hold[None, :, 0]) & (tt[:, None] < hold[None, :, 1]),
                  0.0, v0[None, :])


@dataclasses.dataclass
class Tracks:
  """Every agent's (the ego's included) path over the frames: xy [T, A, 2], z, yaw, speed [T, A]."""
  xy: np.ndarray
  z: np.ndarray
  yaw: np.ndarray
  speed: np.ndarray


def simulate(rng: np.random.Generator, lay: StreetLayout, table: AgentTable, n_veh: int,
             frames: int, warmup: int, hold: np.ndarray,
             ped_speed: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
             ) -> Tracks:
  """Runs `warmup` + `frames` frames of traffic (2 steps per frame) and returns the last
  `frames`. Agents [0, n_veh) are IDM vehicles, the rest pedestrians; hold: the table's hold
  windows as an array ([A, 2] or [A, H, 2]); ped_speed(tt, v0, hold, ped_mask) -> pace [T, P].
  Draws the traffic lights, then the vehicles' initial speeds."""
  lanes = table.lanes
  lane_of = np.array(table.lane)
  u0 = np.array(table.u, np.float64)
  v0 = np.array(table.v0, np.float64)
  length = np.array(table.length, np.float64)
  amax = np.array(table.amax, np.float64)
  kinds = np.array(table.kind)
  A = len(table)
  dt = DT / STEPS_PER_FRAME
  n_steps = (frames + warmup) * STEPS_PER_FRAME
  veh = np.arange(A) < n_veh
  leader = lane_leaders(lane_of, u0, veh)
  # Stop lines: main-road traffic lights (cycle per crossing), cross-street inbound stop line.
  crossings = lay.crossings
  K = max(len(crossings), 1)
  stops = np.full((A, K), np.inf)
  light = np.zeros((K, 3))                 # period, red duration, offset
  light[:, 0] = rng.uniform(18.0, 35.0, K)
  light[:, 1] = rng.uniform(4.0, 10.0, K)
  light[:, 2] = rng.uniform(0.0, 40.0, K)
  always = np.zeros((A, K), bool)
  for i in range(n_veh):
    lane = lanes[lane_of[i]]
    if lane.kind == "main":
      stops[i, :len(crossings)] = lane.sign * crossings - STOP_LINE_MAIN
    elif kinds[i] == "cross_in":
      stops[i, 0] = CROSS_LEN - STOP_LINE_CROSS
      always[i, 0] = True

  def red(k):
    t = k * dt
    r = np.mod(t + light[:, 2], light[:, 0]) < light[:, 1]
    return always | r[None, :]

  vu, _ = idm(u0[veh], v0[veh] * rng.uniform(0.3, 1.0, n_veh), v0[veh], length[veh],
              leader[veh], np.maximum(amax[veh], 0.1), stops[veh], lambda k: red(k)[veh],
              hold[veh], n_steps, dt)
  U = np.zeros((n_steps + 1, A))
  U[:, veh] = vu
  # Pedestrians walk at their pace except in their pause windows.
  tt = np.arange(n_steps + 1) * dt
  ped = ~veh
  pv = ped_speed(tt, v0[ped], hold[ped], ped)
  U[:, ped] = u0[ped] + np.concatenate([np.zeros((1, ped.sum())), np.cumsum(pv[1:] * dt, 0)])
  U = U[warmup * STEPS_PER_FRAME::STEPS_PER_FRAME][:frames]          # [T, A]

  xy = np.zeros((frames, A, 2))
  yaw = np.zeros((frames, A))
  for li in np.unique(lane_of):
    ids = lane_of == li
    x, y, w = lanes[li].pose(lay.road, U[:, ids])
    xy[:, ids, 0], xy[:, ids, 1], yaw[:, ids] = x, y, w
  z = lay.ground.height(xy[..., 0], xy[..., 1])
  disp = np.linalg.norm(np.diff(xy, axis=0), axis=-1) / DT
  speed = np.concatenate([disp[:1], disp], axis=0) if frames > 1 else np.zeros((1, A))
  return Tracks(xy, z, yaw, speed)
