"""SemanticKITTI data layer: file I/O, learning maps, features, dataset, augmentation, loader."""
from streammos_jax.data.kitti_io import DataError  # noqa: F401
