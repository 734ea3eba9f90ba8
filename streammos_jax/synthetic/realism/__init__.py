"""How close the simulator comes to real KITTI scans.

- `report`: whole scans, real and simulated statistics side by side
  (`python -m streammos_jax.synthetic.realism`, the same as `... .realism.report`);
- `stats`: per-scan statistics and the distances between data sets;
- `plot`: the report's figure;
- `instances`: simulated persons and cyclists against real KITTI instances at equal range
  (`python -m streammos_jax.synthetic.realism.instances`).
"""
