"""SemanticKITTI class ids of the simulator: every module names them from here.

Labels are written as semantic id (low 16 bits) | instance id << 16. A thing that moves in a
frame carries its class's moving id (`MOVING_ID`, SemanticKITTI's convention, the inverse of
`data.label_maps.MOVING_TO_STATIC`); the learning maps themselves live in `data.label_maps`.
"""
from __future__ import annotations

import numpy as np

from streammos_jax.data import label_maps

UNLABELED, OUTLIER = 0, 1
# things
CAR, BICYCLE, BUS, MOTORCYCLE, ON_RAILS, TRUCK, OTHER_VEHICLE = 10, 11, 13, 15, 16, 18, 20
PERSON, BICYCLIST, MOTORCYCLIST = 30, 31, 32
# ground
ROAD, PARKING, SIDEWALK, OTHER_GROUND, LANE_MARKING = 40, 44, 48, 49, 60
# structures, nature, objects
BUILDING, FENCE, OTHER_STRUCTURE = 50, 51, 52
VEGETATION, TRUNK, TERRAIN, POLE, SIGN, OTHER_OBJECT = 70, 71, 72, 80, 81, 99
# moving things
MOVING, MOVING_CAR = 251, 252

VEHICLES = (CAR, BUS, TRUCK, OTHER_VEHICLE)
MOVING_ID = {s: m for m, s in sorted(label_maps.MOVING_TO_STATIC.items())}
FIRST_MOVING = min(label_maps.MOS_MOVING_IDS)          # ids >= this are moving
FIRST_BACKGROUND = ROAD                                 # ground, structures, nature, objects

NAMES = {UNLABELED: "unlabeled", OUTLIER: "outlier", CAR: "car", BICYCLE: "bicycle",
         BUS: "bus", MOTORCYCLE: "motorcycle", ON_RAILS: "on-rails", TRUCK: "truck",
         OTHER_VEHICLE: "other-vehicle", PERSON: "person", BICYCLIST: "bicyclist",
         MOTORCYCLIST: "motorcyclist", ROAD: "road", PARKING: "parking", SIDEWALK: "sidewalk",
         OTHER_GROUND: "other-ground", BUILDING: "building", FENCE: "fence",
         OTHER_STRUCTURE: "other-structure", LANE_MARKING: "lane-marking",
         VEGETATION: "vegetation", TRUNK: "trunk", TERRAIN: "terrain", POLE: "pole",
         SIGN: "traffic-sign", OTHER_OBJECT: "other-object", MOVING_CAR: "moving-car",
         253: "moving-bicyclist", 254: "moving-person", 255: "moving-motorcyclist",
         256: "moving-on-rails", 257: "moving-bus", 258: "moving-truck",
         259: "moving-other-vehicle"}


def moving_lut(size: int = 260) -> np.ndarray:
  """Static id -> moving id lookup over 0..size-1 (identity for classes that cannot move)."""
  lut = np.arange(size)
  for s, m in MOVING_ID.items():
    lut[s] = m
  return lut


def moving_id(sem: np.ndarray) -> np.ndarray:
  """Static semantic ids -> moving ids (identity for classes that cannot move)."""
  out = np.asarray(sem).copy()
  for s, m in MOVING_ID.items():
    out[sem == s] = m
  return out


def frame_stats(sem: np.ndarray) -> dict[str, int]:
  """Point counts of one frame's semantic ids for synthetic.json: all, moving, static
  vehicles (`VEHICLES`), background (ground, structures, nature, objects)."""
  moving = int((sem >= FIRST_MOVING).sum())
  return {"points": int(sem.size), "moving": moving,
          "vehicle_static": int(np.isin(sem, VEHICLES).sum()),
          "background": int((sem >= FIRST_BACKGROUND).sum()) - moving}
