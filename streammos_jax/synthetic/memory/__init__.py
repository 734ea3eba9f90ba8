"""The memory study's data: the street world's "memory" mover profile and how often it happens.

- `movers`: slow, stop-and-go and briefly occluded movers (`world.build_world(movers="memory")`);
- `stats`: how often a written folder holds them (`python -m streammos_jax.synthetic.memory.stats`).
"""
