"""LiDAR simulator writing SemanticKITTI layout: the project's default data set.

    python -m streammos_jax.synthetic --out data/synthetic --preset small

`generate(out, preset, seed)` is the library entry point; presets: small, hdl64, livox and
kitti (KITTI's HDL-64E on KITTI-like residential, city and highway scenes, `kitti/sim.py`).
`python -m streammos_jax.synthetic.realism` compares simulated with real scans.
"""
from streammos_jax.synthetic.simulate import DATASETS, PRESETS, generate, kitti_calib
from streammos_jax.synthetic.world import MOVING_SPEED

__all__ = ["DATASETS", "PRESETS", "generate", "kitti_calib", "MOVING_SPEED"]
