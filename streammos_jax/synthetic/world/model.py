"""The street world as the sensors see it: per-frame primitive tables, ground classes, ego poses.

`World` implements `scene.SceneModel` for the small, hdl64 and livox presets; `build.build_world`
makes one. Moving rule: an object is *moving* in frame t when its speed, |p_t - p_{t-1}| / dt
(forward difference at t = 0), is at least `MOVING_SPEED` = 0.5 m/s; it then carries the moving
id (252 car, 253 bicyclist, 254 person, 258 truck), otherwise its static id (10, 31, 30, 18).
Parked vehicles never move; a stopped vehicle is static.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from streammos_jax.synthetic.classes import PARKING, ROAD, SIDEWALK, TERRAIN, moving_id
from streammos_jax.synthetic.primitives import Prims
from streammos_jax.synthetic.world.layout import (BIKE_EDGE, CROSS_HALF, CROSS_WALK, LANE,
                                                  MOVING_SPEED, PARK_EDGE, SENSOR_HEIGHT,
                                                  WALK_EDGE, Ground, Road, path_frame)


@dataclasses.dataclass
class Agents:
  """Trajectories of the dynamic objects: xy [T, A, 2], z [T, A], yaw [T, A], speed [T, A]."""
  sem: np.ndarray
  inst: np.ndarray
  xy: np.ndarray
  z: np.ndarray
  yaw: np.ndarray
  speed: np.ndarray

  def moving(self, t: int) -> np.ndarray:
    """[A] bool: which agents move in frame t."""
    return self.speed[t] >= MOVING_SPEED


@dataclasses.dataclass
class World:
  """One sequence's world: ground, road, intersections, static primitives, agents, ego path."""
  ground: Ground
  road: Road
  crossings: np.ndarray                 # [K] x of the intersections
  static: dict[str, Prims]
  agent_prims: dict[str, Prims]         # geometry in the agent's local frame (cx, cy = offsets)
  agents: Agents
  ego_xy: np.ndarray                    # [T, 2]
  ego_yaw: np.ndarray                   # [T]
  ego_speed: np.ndarray                 # [T]

  def ground_class(self, x, y):
    """Semantic id and remission of ground points."""
    d = self.road.lateral(x, y)
    ad = np.abs(d)
    sem = np.where(ad < BIKE_EDGE, ROAD,
                   np.where(ad < PARK_EDGE, PARKING, np.where(ad < WALK_EDGE, SIDEWALK, TERRAIN)))
    refl = np.select([sem == ROAD, sem == PARKING, sem == SIDEWALK], [0.12, 0.16, 0.26], 0.33)
    if len(self.crossings):
      xc = self.crossings
      th = self.road.heading(xc)
      along = (np.subtract.outer(x, xc) * np.cos(th)
               + np.subtract.outer(y, self.road.center(xc)) * np.sin(th))
      near = np.min(np.abs(along), axis=-1)
      beside = ad >= BIKE_EDGE
      cross_road = beside & (near < CROSS_HALF)
      cross_walk = (ad >= WALK_EDGE) & (near >= CROSS_HALF) & (near < CROSS_WALK)
      sem = np.where(cross_road, ROAD, np.where(cross_walk, SIDEWALK, sem))
      refl = np.where(cross_road, 0.12, np.where(cross_walk, 0.26, refl))
    else:
      cross_road = np.zeros_like(ad, bool)
    # Lane markings: centre line, lane dividers (dashed) and the bike-lane edges.
    mark = (ad < 0.15) | ((np.abs(ad - LANE) < 0.08) & (np.mod(x, 9.0) < 3.0))
    mark |= np.abs(ad - BIKE_EDGE) < 0.08
    refl = np.where(mark & (ad < BIKE_EDGE + 0.2) & ~cross_road, 0.6, refl)
    return sem, refl

  def tables(self, t: int) -> list[Prims]:
    """Static then frame-t agent tables, box, cyl, ell each (`scene.SceneModel`)."""
    dyn = self.dynamic_prims(t)
    kinds = ("box", "cyl", "ell")
    return [self.static[k] for k in kinds] + [dyn[k] for k in kinds]

  @property
  def cast_ground(self) -> Ground:
    """The height field the ray caster intersects."""
    return self.ground

  def summary_fields(self) -> tuple[dict, dict]:
    """No fields of its own in synthetic.json."""
    return {}, {}

  def dynamic_prims(self, t: int) -> dict[str, Prims]:
    """Agent primitives placed at frame t, with moving ids where the agent moves."""
    ag = self.agents
    mov = ag.moving(t)
    out = {}
    for kind, pr in self.agent_prims.items():
      a = pr.agent
      x0, y0 = ag.xy[t, a, 0], ag.xy[t, a, 1]
      c, s = np.cos(ag.yaw[t, a]), np.sin(ag.yaw[t, a])
      p = pr.p.copy()
      p[:, 0] = x0 + c * pr.p[:, 0] - s * pr.p[:, 1]
      p[:, 1] = y0 + s * pr.p[:, 0] + c * pr.p[:, 1]
      if kind == "box":
        p[:, 2] += ag.z[t, a]
        p[:, 6] += ag.yaw[t, a]
      elif kind == "cyl":
        p[:, 2:4] += ag.z[t, a][:, None]
      else:
        p[:, 2] += ag.z[t, a]
      sem = np.where(mov[a], moving_id(pr.sem), pr.sem)
      out[kind] = dataclasses.replace(pr, p=p, sem=sem)
    return out

  def ego_poses(self) -> np.ndarray:
    """[T, 4, 4] LiDAR-to-world poses (heading from the path, pitch/roll from the ground)."""
    xy = self.ego_xy
    T = xy.shape[0]
    yaw = self.ego_yaw
    gx, gy = self.ground.grad(xy[:, 0], xy[:, 1])
    poses = np.tile(np.eye(4), (T, 1, 1))
    for t in range(T):
      poses[t, :3, :3] = path_frame(yaw[t], gx[t], gy[t])
      poses[t, :3, 3] = (xy[t, 0], xy[t, 1],
                         self.ground.height(xy[t, 0], xy[t, 1]) + SENSOR_HEIGHT)
    return poses
