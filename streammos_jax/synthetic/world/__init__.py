"""The street world of the small, small_memory, hdl64 and livox presets.

A procedural street: a gently curving main road along x with lanes, bike lanes, parking lanes
and sidewalks, buildings, trees, poles and signs beside it, perpendicular cross streets at the
intersections; cars, trucks, cyclists and pedestrians move in it (traffic lights stop the main
road now and then, so vehicles, and the ego, do stop-and-go). Everything is a primitive the
sensor can ray cast: yaw-oriented boxes, vertical cylinders, axis-aligned ellipsoids and the
ground height field.

One purpose per module, in the order `build.build_world` uses them:

- `layout`: ground height field, main road, lanes, crossings and the lateral bands' edges;
- `props`: static furniture (buildings and fences, trees and bushes, poles and signs);
- `vehicles`: vehicle shapes, instance ids and the parked rows;
- `traffic`: the agents (main-road vehicles and the ego, cyclists, cross traffic, pedestrians);
- `movers`: the mover profiles' hooks ("memory": `synthetic.memory.movers`);
- `motion`: the Intelligent Driver Model and the agents' tracks;
- `model`: `World`, what the sensors and the writer read per frame (`scene.SceneModel`);
- `build`: `build_world`.
"""
from streammos_jax.synthetic.world.build import build_world
from streammos_jax.synthetic.world.layout import (MOVING_SPEED, SENSOR_HEIGHT, Ground, Lane, Road,
                                                  StreetLayout)
from streammos_jax.synthetic.world.model import Agents, World
from streammos_jax.synthetic.world.motion import idm

__all__ = ["build_world", "MOVING_SPEED", "SENSOR_HEIGHT", "Ground", "Lane", "Road",
           "StreetLayout", "Agents", "World", "idm"]
