"""Online segmentation: `Segmenter` (segmenter.py) over a predictor (network.py)."""
from streammos_jax.segment.segmenter import FrameOutput, Segmenter  # noqa: F401
