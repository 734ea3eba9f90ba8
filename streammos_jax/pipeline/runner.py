"""The pipeline's body: a recording in (a folder of scans or a ROS bag), labels (and static scans,
a Rerun recording, a labelled bag) out.

Poses from poses.txt or the bag's --poses-topic when given, else KISS-ICP (written to OUT/poses.txt
+ OUT/calib.txt); then the Segmenter over the recording's frames. Writes, per scan in time order:
OUT/predictions/<name>.label (SemanticKITTI ids 0 / 9 / 251; a bag's names are its header stamps,
listed in OUT/stamps.txt) and, with `write_static`, OUT/static/<name><ext>: the scan without its
moving points (non-finite points dropped); with `write_bag`, the bag's clouds with a label field.
"""
from __future__ import annotations

import json
import os
import time
from typing import Callable

import numpy as np

from streammos_jax.data import kitti_io
from streammos_jax.data.frames import Frame
from streammos_jax.evaluation.run import Scorer, final_variant
from streammos_jax.data import label_maps
from streammos_jax.pipeline import bag, formats, odometry, pointcloud2, sensor_fit, source
from streammos_jax.segment import Segmenter

POINTS_MULTIPLE = 1024   # eval_points is the largest scan rounded up to this


def fit_eval_points(config, folder) -> int:
  """Raises config.data.eval_points to hold the largest scan (rounded up) so that no scan is refused;
  a config value that already holds it is kept (one compiled shape per config)."""
  n = max(int(config.data.eval_points), -(-max(folder.num_points) // POINTS_MULTIPLE) * POINTS_MULTIPLE)
  with config.unlocked():
    config.data.eval_points = int(n)
  return int(n)


def resolve_poses(folder, out_dir: str, mode: str, progress: bool,
                  max_range: float, thin_ground: bool = False) -> tuple[np.ndarray, dict]:
  """(LiDAR poses [S, 4, 4], info). mode: 'auto' (file if present, else KISS-ICP), 'file', 'kiss-icp'."""
  if mode not in ("auto", "file", "kiss-icp"):
    raise ValueError(f"poses mode must be auto, file or kiss-icp, got {mode!r}")
  given = folder.given_poses()
  if mode == "file" and given is None:
    raise folder.missing_poses()
  if given is not None and mode != "kiss-icp":
    return given, {"source": folder.poses_origin}
  from tqdm import tqdm
  bar = tqdm(total=len(folder), desc="odometry (KISS-ICP)", unit="frame", disable=not progress,
             dynamic_ncols=True)
  t0 = time.perf_counter()
  scans = folder.scans()
  poses = odometry.kiss_icp_poses(scans, max_range=max_range, thin_ground_points=thin_ground,
                                  on_frame=lambda _: bar.update(1))
  bar.close()
  seconds = time.perf_counter() - t0
  tr = folder.tr_4x4()
  path = odometry.write_kitti_poses(out_dir, poses, tr)
  info = {"source": "kiss-icp", "written": path, "odometry_ms_per_frame": 1e3 * seconds / len(poses),
          "thin_ground": thin_ground}
  if given is not None:
    info["ate_m_vs_file"] = odometry.ate_rmse(poses, given)
  if not folder.calib_path:
    info["calib"] = "identity Tr (no calib.txt)"
  return poses, info


def run_pipeline(scans, config, variables, out_dir: str, *,
                 config_name: str = "config",
                 poses_mode: str = "auto", write_static: bool = False, rerun_path: str | None = None,
                 write_bag: str | None = None,
                 variant: str | None = None, tta: bool | None = None, progress: bool = True,
                 odometry_max_range: float = 100.0, odometry_thin_ground: bool = False,
                 warn: Callable[[str], None] = print) -> dict:
  """Runs the whole pipeline on SCANS (a folder path, a `source.ScanFolder` or a
  `bag.BagRecording`); returns a JSON-friendly summary (also OUT/summary.json).

  `tta` None follows the config's `eval.tta` (as evaluate.py does).
  """
  from tqdm import tqdm
  folder = source.open_folder(scans) if isinstance(scans, str) else scans
  is_bag = isinstance(folder, bag.BagRecording)
  check_write_bag(folder, write_bag)
  os.makedirs(out_dir, exist_ok=True)
  eval_points = fit_eval_points(config, folder)
  seg = Segmenter(config, variables, tta=tta)
  variant = variant or final_variant(seg.variants)
  if variant not in seg.variants:
    raise kitti_io.DataError(f"{folder.path}: variant '{variant}' needs a stage-2 checkpoint "
                             f"(this one gives {', '.join(seg.variants)})")
  warnings = []

  def note(msg: str) -> None:
    warnings.append(msg)
    warn(msg)

  if not folder.has_intensity:
    note(f"warning: {folder.scan_dir}: some scans have no intensity field "
         f"({' / '.join(formats.INTENSITY_NAMES)}); their remission is set to 0")
  picks = sorted({0, len(folder) // 2, len(folder) - 1})
  fit = sensor_fit.check([p[np.all(np.isfinite(p), axis=1), :3] for p in folder.sample(picks)],
                         folder.num_points, config.sensor, config_name)
  if fit:
    note(fit)
  poses, pose_info = resolve_poses(folder, out_dir, poses_mode, progress, odometry_max_range,
                                   odometry_thin_ground)
  if is_bag:
    np.savetxt(os.path.join(out_dir, "stamps.txt"), np.array(folder.stamps_ns, np.int64) * 1e-9, fmt="%.9f")
  recorder, writer, messages = None, None, None
  if write_bag:
    writer = bag.BagWriter(write_bag, "mcap" if folder.storage == "mcap" else "sqlite3")
    messages = {}
  if rerun_path:
    from streammos_jax.pipeline.recording import Recorder
    os.makedirs(os.path.dirname(os.path.abspath(rerun_path)), exist_ok=True)
    recorder = Recorder(rerun_path)
  scorer = Scorer(seg.variants)
  first_inv = np.linalg.inv(poses[0])
  frame_ms = []
  bar = tqdm(total=len(folder), desc="segment", unit="frame", disable=not progress,
             dynamic_ncols=True)
  t_start = t_prev = time.perf_counter()
  try:
    for frame, labels in seg.stream(folder.frames(poses, keep_messages=messages)):
      final = labels[variant]
      _write_frame(out_dir, folder, frame, final, write_static)
      if writer is not None:
        msg = messages.pop(frame.idx)
        writer.write(folder.topic, folder.log_ns[frame.idx],
                     pointcloud2.with_labels(msg, label_maps.inverse_mos(final), writer.typestore))
      scorer.add(frame, labels)
      now = time.perf_counter()
      frame_ms.append((now - t_prev) * 1e3)
      t_prev = now
      if recorder is not None:
        t = seg.last.timings
        recorder.log_frame(frame.idx, frame.points_Nx4[:, :3], final, frame.truth_N, first_inv @ frame.pose_4x4,
                           {"network": t["network_ms"], "voting": t["voting_ms"], "frame": frame_ms[-1]})
      bar.update(1)
      bar.set_postfix(fps=f"{len(frame_ms) / (now - t_start):.2f}")
  finally:
    bar.close()
    if recorder is not None:
      recorder.close()
    if writer is not None:
      writer.close()   # what was written stays readable when a later scan fails
  total_s = time.perf_counter() - t_start
  timing = seg.timing_ms()
  summary = {"scans": folder.path, "frames": len(frame_ms), "format": folder.format, "variant": variant,
             "eval_points": eval_points, "poses": pose_info, "warnings": warnings,
             "predictions": os.path.join(out_dir, "predictions"),
             "frames_per_s": len(frame_ms) / total_s if total_s > 0 else float("nan"),
             "timing_ms": {"network_median": timing["network_median"],
                           "voting_median": timing["voting_median"],
                           "frame_median": _median(frame_ms[1:])}}
  if write_static:
    summary["static"] = os.path.join(out_dir, "static")
  if rerun_path:
    summary["rerun"] = rerun_path
  if is_bag:
    summary.update(topic=folder.topic, stamps=os.path.join(out_dir, "stamps.txt"))
  if write_bag:
    summary["bag"] = write_bag
  if folder.label_files:
    summary["labelled_frames"] = len(folder.label_files)
    summary["moving_iou"] = scorer.result().get("moving_iou", {v: float("nan") for v in seg.variants})
  with open(os.path.join(out_dir, "summary.json"), "w") as f:
    json.dump(summary, f, indent=1, default=float)
  return summary


def check_write_bag(folder, write_bag: str | None) -> None:
  """A one-line DataError, before any work, when --write-bag cannot be done."""
  if not write_bag:
    return
  if not isinstance(folder, bag.BagRecording):
    raise kitti_io.DataError(f"{write_bag}: --write-bag needs a bag as input ({folder.path} is a folder)")
  if os.path.exists(write_bag):
    raise kitti_io.DataError(f"{write_bag}: exists already; the bag writer does not overwrite")


def _write_frame(out_dir: str, folder, frame: Frame, labels_N: np.ndarray,
                 write_static: bool) -> None:
  """OUT/predictions/<name>.label and, when asked, OUT/static/<name><ext> (finite, not moving)."""
  kitti_io.write_predictions(os.path.join(out_dir, "predictions", frame.name + ".label"), labels_N)
  if write_static:
    scan = frame.points_Nx4
    keep = (labels_N != 2) & np.all(np.isfinite(scan), axis=1)
    formats.write_points(os.path.join(out_dir, "static", frame.name + folder.static_ext), scan[keep])


def _median(xs: list[float]) -> float:
  return float(np.median(xs)) if xs else float("nan")
