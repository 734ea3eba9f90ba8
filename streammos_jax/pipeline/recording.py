"""A Rerun recording (.rrd, `rerun-sdk`) of a pipeline run: open it with `rerun FILE.rrd`.

Entities, on the timeline `frame` (the scan's position in the stream):
  world/ego               Transform3D: the scan's pose in the first scan's frame
  world/ego/points        Points3D of the scan, class ids 0 unknown / 1 static / 2 moving
  world/ego/error         Points3D coloured TP / FP / FN / static (only frames with labels)
  world/trajectory        LineStrips3D of the sensor positions so far
  timing/{network,voting,frame}_ms   Scalars
"""
from __future__ import annotations

import numpy as np

from streammos_jax.evaluation.render import COLOURS

ENTITIES = ("world/ego", "world/ego/points", "world/trajectory", "timing/network_ms",
            "timing/voting_ms", "timing/frame_ms")
ERROR_ENTITY = "world/ego/error"
LABELS = ((0, "unknown", (120, 120, 220)), (1, "static", (170, 170, 170)), (2, "moving", (240, 60, 30)))


class Recorder:
  """Logs one pipeline frame at a time into an .rrd file."""

  def __init__(self, path: str, name: str = "streammos_pipeline"):
    import rerun as rr
    self._rr = rr
    self._rec = rr.RecordingStream(name)
    self._rec.save(path)
    self._positions: list[np.ndarray] = []
    self._rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    self._rec.log("world/ego/points", rr.AnnotationContext(
        [rr.AnnotationInfo(id=i, label=n, color=c) for i, n, c in LABELS]), static=True)

  def log_frame(self, k: int, xyz_Nx3: np.ndarray, labels_N: np.ndarray, truth_N: np.ndarray | None,
                pose_4x4: np.ndarray, timings_ms: dict[str, float]) -> None:
    """Frame k: points (LiDAR frame) with predicted MOS labels 0/1/2, ground truth or None, the
    LiDAR pose relative to the first scan, and {'network': ms, 'voting': ms, 'frame': ms}."""
    rr, rec = self._rr, self._rec
    rec.set_time("frame", sequence=int(k))
    finite = np.all(np.isfinite(xyz_Nx3), axis=1)
    xyz = np.asarray(xyz_Nx3, np.float32)[finite]
    pred = np.asarray(labels_N)[finite]
    pose = np.asarray(pose_4x4, np.float64)
    rec.log("world/ego", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
    rec.log("world/ego/points", rr.Points3D(xyz, class_ids=pred.astype(np.uint16), radii=0.03))
    if truth_N is not None:
      rec.log(ERROR_ENTITY, rr.Points3D(xyz, colors=error_colours(pred, np.asarray(truth_N)[finite]),
                                        radii=0.03))
    self._positions.append(pose[:3, 3].astype(np.float32))
    rec.log("world/trajectory", rr.LineStrips3D([np.stack(self._positions)], colors=[(30, 120, 255)]))
    for key, ms in timings_ms.items():
      rec.log(f"timing/{key}_ms", rr.Scalars(float(ms)))

  def close(self) -> None:
    self._rec.flush()
    self._rec.disconnect()


def error_colours(pred_N: np.ndarray, truth_N: np.ndarray) -> np.ndarray:
  """uint8 [N, 3]: true positive / false positive / false negative (moving class), else static."""
  out = np.tile(np.array(COLOURS["static"], np.uint8), (pred_N.size, 1))
  for name, m in (("fp", (pred_N == 2) & (truth_N == 1)), ("fn", (pred_N != 2) & (truth_N == 2)),
                  ("tp", (pred_N == 2) & (truth_N == 2))):
    out[m] = COLOURS[name]
  return out


def entity_paths(path: str) -> set[str]:
  """Entity paths of the first recording in an .rrd file (for tests and checks)."""
  from rerun.chunk import RrdReader
  return {c.entity_path.lstrip("/") for c in RrdReader(path).stream().to_chunks()}
