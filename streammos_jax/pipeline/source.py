"""A folder of scans as a sequence: its files in time order, poses when given, labels when present.

SCANS is either a SemanticKITTI sequence folder (velodyne/, and maybe poses.txt, calib.txt,
labels/) or a plain folder of .bin / .pcd / .ply files (one format; a poses.txt beside them is
used too). Files are ordered by natural sort of their names (scan_2 before scan_10).
`folder_frames` streams such a folder as Frames for the Segmenter.

A recording, as the pipeline's runner takes it, is a `ScanFolder` or a `pipeline.bag.BagRecording`:
both have `path`, `names`, `num_points`, `has_intensity`, `label_files`, `format`, `static_ext`,
`poses_origin`, `len()`, `scans()`, `sample(picks)`, `frames(poses)`, `given_poses()`,
`missing_poses()` and `tr_4x4()`.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import re
from typing import Iterator

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.data.frames import Frame
from streammos_jax.data.kitti_io import DataError
from streammos_jax.pipeline import formats

SEQ = "scans"  # the one sequence name of a folder


@dataclasses.dataclass
class ScanFolder:
  """What was found in SCANS."""
  path: str                       # SCANS
  scan_dir: str                   # folder holding the scan files (SCANS or SCANS/velodyne)
  files: list[str]                # scan paths, time order
  ext: str                        # '.bin', '.pcd' or '.ply'
  num_points: list[int]           # from the headers
  has_intensity: bool             # every file has an intensity field
  poses_path: str | None          # poses.txt when present
  calib_path: str | None          # calib.txt when present
  label_files: dict[int, str]     # frame position -> .label path (SemanticKITTI folders)

  @property
  def stems(self) -> list[str]:
    """File names without extension, time order (the output files' names)."""
    return [os.path.splitext(os.path.basename(f))[0] for f in self.files]

  names = stems

  @property
  def format(self) -> str:
    return self.ext

  @property
  def static_ext(self) -> str:
    """Format of the --write-static scans: the folder's own."""
    return self.ext

  @property
  def poses_origin(self) -> str | None:
    return self.poses_path

  def missing_poses(self) -> DataError:
    return DataError(f"{os.path.join(self.path, 'poses.txt')}: missing (needed by --poses file)")

  def __len__(self) -> int:
    return len(self.files)

  def scans(self) -> Iterator[np.ndarray]:
    """float32 [N, 4] of every scan, in time order."""
    return (formats.read_points(f)[0] for f in self.files)

  def sample(self, picks: list[int]) -> list[np.ndarray]:
    return [formats.read_points(self.files[k])[0] for k in picks]

  def frames(self, poses_Sx4x4: np.ndarray, keep_messages: dict | None = None) -> Iterator[Frame]:
    return folder_frames(self, poses_Sx4x4)

  def tr_4x4(self) -> np.ndarray:
    """LiDAR-to-camera Tr of calib.txt, identity without one."""
    return kitti_io.read_calib(self.calib_path)["Tr"] if self.calib_path else np.eye(4)

  def given_poses(self) -> np.ndarray | None:
    """LiDAR-frame poses [S, 4, 4] from poses.txt (camera frame, with Tr), or None."""
    if not self.poses_path:
      return None
    cam = kitti_io.read_camera_poses(self.poses_path)
    if cam.shape[0] < len(self.files):
      raise DataError(f"{self.poses_path}: has {cam.shape[0]} poses for {len(self.files)} scans in "
                      f"{self.scan_dir}; need one pose per scan (or remove it to estimate poses)")
    tr = self.tr_4x4()
    return np.einsum("ij,sjk,kl->sil", np.linalg.inv(tr), cam[:len(self.files)], tr)


def _natural_key(name: str):
  return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def open_folder(path: str) -> ScanFolder:
  """Finds and checks (headers and sizes) every scan of SCANS; one-line DataError on bad input."""
  if not os.path.isdir(path):
    raise DataError(f"{path}: not a folder of scans")
  kitti = os.path.isdir(os.path.join(path, "velodyne"))
  scan_dir = os.path.join(path, "velodyne") if kitti else path
  names = sorted((n for n in os.listdir(scan_dir) if os.path.isfile(os.path.join(scan_dir, n))
                  and not n.startswith(".")), key=_natural_key)
  scans = [n for n in names if os.path.splitext(n)[1].lower() in formats.EXTENSIONS]
  if not scans:
    hint = (f"; this is a SemanticKITTI root, give one sequence: {os.path.join(path, 'sequences', 'XX')}"
            if os.path.isdir(os.path.join(path, "sequences")) else "")
    raise DataError(f"{scan_dir}: no scans (.bin, .pcd or .ply files) found{hint}")
  exts = collections.Counter(os.path.splitext(n)[1].lower() for n in scans)
  if len(exts) > 1:
    main = exts.most_common(1)[0][0]
    odd = next(n for n in scans if os.path.splitext(n)[1].lower() != main)
    raise DataError(f"{os.path.join(scan_dir, odd)}: mixed scan formats in {scan_dir} "
                    f"({', '.join(f'{c} {e}' for e, c in exts.items())}); use one format per folder")
  files = [os.path.join(scan_dir, n) for n in scans]
  infos = [formats.read_header(f) for f in files]
  for f, info in zip(files, infos):
    if info.num_points == 0:
      raise DataError(f"{f}: holds no points")
  poses = os.path.join(path, "poses.txt")
  calib = os.path.join(path, "calib.txt")
  labels = {}
  if kitti:
    for k, f in enumerate(files):
      lp = os.path.join(path, "labels", os.path.splitext(os.path.basename(f))[0] + ".label")
      if os.path.isfile(lp):
        labels[k] = lp
  return ScanFolder(path, scan_dir, files, next(iter(exts)), [i.num_points for i in infos],
                    all(i.has_intensity for i in infos), poses if os.path.isfile(poses) else None,
                    calib if os.path.isfile(calib) else None, labels)


def folder_frames(folder: ScanFolder, poses_Sx4x4: np.ndarray) -> Iterator[Frame]:
  """The folder's scans as one sequence (SEQ), frame numbers 0..S-1 in time order, with labels
  where a .label file exists; a file found unreadable mid-run is a one-line DataError."""
  poses = np.asarray(poses_Sx4x4, np.float64)
  if poses.shape != (len(folder.files), 4, 4):   # checked now, not at the first scan
    raise DataError(f"{folder.path}: {poses.shape[0]} poses for {len(folder.files)} scans")

  def frames() -> Iterator[Frame]:
    for k, (path, stem) in enumerate(zip(folder.files, folder.stems)):
      points, _ = formats.read_points(path)
      label_path = folder.label_files.get(k)
      labels = kitti_io.read_labels(label_path, folder.num_points[k]) if label_path else None
      yield Frame(SEQ, k, points, poses[k].copy(), labels, stem)
  return frames()
