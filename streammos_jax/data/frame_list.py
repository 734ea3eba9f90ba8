"""The authors' list of stage-1 training frames (`train_split_dynamic_pointnumber.txt`).

Lines `SEQ FRAME COUNT` (COUNT, the frame's moving points, is not used); blank lines are
skipped. With `data.train_frame_list = "authors"` stage 1 on SemanticKITTI trains only on runs
whose newest frame is listed, as the released code does [code]. The past frames of a window stay
the true neighbours, listed or not, in theirs too (their history is built before the list is
applied: data_StreamMOS.py:96-153, 239-279 at b5c890ab).
The list names real KITTI frames, so it is not applied to simulated data.
"""
from __future__ import annotations

import os

from streammos_jax.config import resolve_path
from streammos_jax.data.kitti_io import DataError


def read_frame_list(path: str) -> dict[str, set[int]]:
  """{sequence: {frame index}} from a frame list file."""
  if not os.path.isfile(path):
    raise DataError(f"{path}: training frame list not found (set data.frame_list_file, "
                    "or data.train_frame_list='all')")
  out: dict[str, set[int]] = {}
  with open(path) as f:
    for n, line in enumerate(f, 1):
      parts = line.split()
      if not parts:
        continue
      if len(parts) < 2 or not parts[1].isdigit():
        raise DataError(f"{path}:{n}: expected 'SEQ FRAME [COUNT]', got {line.strip()!r}")
      out.setdefault(parts[0], set()).add(int(parts[1]))
  return out


def is_simulated(root: str) -> bool:
  """True for a folder written by the simulator (it leaves synthetic.json)."""
  return os.path.isfile(os.path.join(root, "synthetic.json"))


def train_frames(config) -> dict[str, set[int]] | None:
  """The frames stage 1 may end a run on, or None for all (`data.train_frame_list`)."""
  choice = str(config.data.train_frame_list)
  if choice == "all" or is_simulated(config.data.root):
    return None
  return read_frame_list(resolve_path(str(config.data.frame_list_file), "data.frame_list_file"))
