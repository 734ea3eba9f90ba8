"""Scans as a stream: the `Frame` every source yields, and the SemanticKITTI-folder source.

A source is a plain iterator of Frame, in time order, sequence after sequence. The Segmenter
(streammos_jax.segment) takes `frame.points_Nx4` and `frame.pose_4x4`; the sinks around it (scoring,
writing) read the rest. Other sources: `pipeline.source.folder_frames` (a folder of .bin / .pcd /
.ply scans), `synthetic.source.simulated_frames` (the simulator, nothing written to disk).
"""
from __future__ import annotations

import dataclasses
import functools
import os
from typing import Iterator, Sequence

import numpy as np

from streammos_jax.data import kitti_io, label_maps
from streammos_jax.data.kitti_io import DataError


@dataclasses.dataclass
class Frame:
  """One scan of a stream."""
  seq: str                      # sequence name: a new name starts a new sequence
  idx: int                      # frame number in its sequence
  points_Nx4: np.ndarray        # float32 x, y, z, remission in the LiDAR frame (may hold NaN rows)
  pose_4x4: np.ndarray          # float64 LiDAR pose in the sequence's world frame
  labels_N: np.ndarray | None   # raw SemanticKITTI uint32 labels (semantic | instance << 16), or None
  name: str = ""                # the scan's file stem, where it came from a file

  @functools.cached_property
  def truth_N(self) -> np.ndarray | None:
    """MOS ground truth (0 unknown, 1 static, 2 moving), None without labels."""
    return None if self.labels_N is None else label_maps.mos_lut(self.labels_N)

  @functools.cached_property
  def semantic_N(self) -> np.ndarray | None:
    """SemanticKITTI semantic ids (labels & 0xFFFF), None without labels."""
    return None if self.labels_N is None else label_maps.semantic(self.labels_N)


@dataclasses.dataclass
class SequenceInfo:
  """What a SemanticKITTI sequence folder holds."""
  name: str
  path: str
  indices: list[int]            # frame numbers with a scan, sorted
  poses_Sx4x4: np.ndarray       # LiDAR frame, indexed by frame number
  labelled: set[int]            # frame numbers with a .label file


def open_sequence(root: str, seq: str) -> SequenceInfo:
  """Lists `root/sequences/<seq>` and reads its poses; one-line DataError on bad input."""
  path = kitti_io.sequence_dir(root, seq)
  indices = kitti_io.list_scans(path)
  if not indices:
    raise DataError(f"{os.path.join(path, 'velodyne')}: no .bin scans")
  poses = kitti_io.read_poses(path)
  if poses.shape[0] < indices[-1] + 1:
    raise DataError(
        f"{os.path.join(path, 'poses.txt')}: has {poses.shape[0]} poses but velodyne/ has "
        f"{len(indices)} scans (up to {indices[-1]:06d}.bin); need one pose per scan")
  labelled = {i for i in indices if os.path.isfile(kitti_io.label_path(path, i))}
  return SequenceInfo(seq, path, indices, poses, labelled)


class KittiFrames:
  """The frames of `root/sequences/<seq>` for each sequence in turn; a plain iterable with a length.

  Every sequence is opened when this is made, so a bad folder is reported before the first scan;
  `max_frames` > 0 stops after that many frames in all.
  """

  def __init__(self, root: str, sequences: Sequence[str], max_frames: int = -1):
    self.root = root
    self.infos = [open_sequence(root, str(s)) for s in sequences]
    self.max_frames = int(max_frames)

  def __len__(self) -> int:
    n = sum(len(i.indices) for i in self.infos)
    return n if self.max_frames <= 0 else min(n, self.max_frames)

  def __iter__(self) -> Iterator[Frame]:
    count = 0
    for info in self.infos:
      for idx in info.indices:
        if 0 < self.max_frames <= count:
          return
        points = kitti_io.read_scan(kitti_io.scan_path(info.path, idx))
        labels = (kitti_io.read_labels(kitti_io.label_path(info.path, idx), points.shape[0])
                  if idx in info.labelled else None)
        yield Frame(info.name, idx, points, info.poses_Sx4x4[idx].copy(), labels, f"{idx:06d}")
        count += 1


def kitti_frames(root: str, sequences: Sequence[str], max_frames: int = -1) -> KittiFrames:
  """The SemanticKITTI source (see KittiFrames)."""
  return KittiFrames(root, sequences, max_frames)
