"""SemanticKITTI learning maps (SPEC 1) as data, and their lookup tables.

Semantic id = label & 0xFFFF, instance id = label >> 16. Every map sends ids it does not
name to 0 (unknown / ignored).
"""
from __future__ import annotations

import numpy as np

NUM_CLASSES = 3
LUT_SIZE = 1 << 16  # covers every possible semantic id (v & 0xFFFF)

# MOS 3-class map: 0 unknown, 1 static, 2 moving.
MOS_STATIC_IDS = (9, 10, 11, 13, 15, 16, 18, 20, 30, 31, 32, 40, 44, 48, 49, 50, 51, 52, 60,
                  70, 71, 72, 80, 81, 99)
MOS_MOVING_IDS = tuple(range(251, 260))
MOS_UNKNOWN_IDS = (0, 1)

# Movable 3-class map (stage-2 head): 0 otherwise, 1 background, 2 movable.
MOVABLE_IDS = (10, 11, 13, 15, 16, 18, 20, 30, 31, 32) + tuple(range(252, 260))
BACKGROUND_IDS = (40, 44, 48, 49, 50, 51, 52, 60, 70, 71, 72, 80, 81, 99)

# Inverse map for written predictions: MOS class -> SemanticKITTI id.
MOS_INVERSE = {0: 0, 1: 9, 2: 251}

# Object classes for copy-paste augmentation: vehicles, two-wheelers, persons, static + moving.
COPY_PASTE_IDS = (10, 11, 15, 18, 20, 30, 31, 32) + tuple(range(252, 260))
# Moving id -> static id (SemanticKITTI convention), used to relabel pasted objects.
MOVING_TO_STATIC = {252: 10, 253: 31, 254: 30, 255: 32, 256: 16, 257: 13, 258: 18, 259: 20}


def _lut(pairs: dict[int, int], size: int = LUT_SIZE) -> np.ndarray:
  lut = np.zeros(size, np.uint8)
  for k, v in pairs.items():
    lut[k] = v
  return lut


MOS_LUT = _lut({**{k: 1 for k in MOS_STATIC_IDS}, **{k: 2 for k in MOS_MOVING_IDS}})
MOVABLE_LUT = _lut({**{k: 1 for k in BACKGROUND_IDS}, **{k: 2 for k in MOVABLE_IDS}})
INVERSE_LUT = np.array([MOS_INVERSE[i] for i in range(NUM_CLASSES)], np.uint32)
COPY_PASTE_LUT = _lut({k: 1 for k in COPY_PASTE_IDS}).astype(bool)


def semantic(labels_N: np.ndarray) -> np.ndarray:
  """Semantic id (lower 16 bits) of raw uint32 labels."""
  return (np.asarray(labels_N, np.uint32) & np.uint32(0xFFFF)).astype(np.int64)


def instance(labels_N: np.ndarray) -> np.ndarray:
  """Instance id (upper 16 bits) of raw uint32 labels."""
  return (np.asarray(labels_N, np.uint32) >> np.uint32(16)).astype(np.int64)


def mos_lut(labels_N: np.ndarray) -> np.ndarray:
  """Raw labels -> MOS classes (0 unknown, 1 static, 2 moving), int32."""
  return MOS_LUT[semantic(labels_N)].astype(np.int32)


def movable_lut(labels_N: np.ndarray) -> np.ndarray:
  """Raw labels -> movable classes (0 other, 1 background, 2 movable), int32."""
  return MOVABLE_LUT[semantic(labels_N)].astype(np.int32)


def inverse_mos(mos_N: np.ndarray) -> np.ndarray:
  """MOS classes 0/1/2 -> SemanticKITTI ids {0: 0, 1: 9, 2: 251}, uint32."""
  mos_N = np.asarray(mos_N)
  if mos_N.size and (mos_N.min() < 0 or mos_N.max() >= NUM_CLASSES):
    raise ValueError(f"MOS predictions must be in 0..{NUM_CLASSES - 1}, "
                     f"got range [{mos_N.min()}, {mos_N.max()}]")
  return INVERSE_LUT[mos_N.astype(np.int64)]
