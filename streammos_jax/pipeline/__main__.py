"""Moving-object segmentation of your own scans or ROS bags, no poses needed.

    python -m streammos_jax.pipeline SCANS --checkpoint ckpt/ --out OUT [--write-static] [--rerun run.rrd]
    python -m streammos_jax.pipeline RECORDING.bag --topic /points --checkpoint ckpt/ --out OUT [--write-bag OUT.bag]
    streammos-pipeline SCANS --checkpoint ckpt/ --out OUT         (the same, after pip install)

SCANS: a folder of .bin (KITTI float32 x, y, z, remission), .pcd or .ply scans in time order
(natural sort of the names), or a SemanticKITTI sequence folder (velodyne/, poses.txt, calib.txt,
labels/). RECORDING: a ROS 1 .bag, a ROS 2 bag folder (metadata.yaml with .db3 or .mcap) or a file
in one; --topic names its sensor_msgs/PointCloud2 topic (the bag's topics are listed without it).
Poses come from SCANS/poses.txt (with calib.txt's Tr, identity without one) or the bag's
--poses-topic (nav_msgs/Odometry or tf) when given; otherwise KISS-ICP estimates them and writes
OUT/poses.txt and OUT/calib.txt (KITTI format). Writes OUT/predictions/<scan>.label (SemanticKITTI
ids: 0 unknown, 9 static, 251 moving; a bag's scans are named <sec>.<nanosec> by their header
stamps, listed in OUT/stamps.txt), with --write-static OUT/static/<scan> (the scan without moving
points; a bag's as .pcd), and OUT/summary.json (also printed as the last line). With labels/ the
moving IoU is reported.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

from streammos_jax.config import override_aliases


EPILOG = """examples:
  streammos-pipeline SCANS --checkpoint ckpt/ --out OUT --write-static --rerun run.rrd
  streammos-pipeline RECORDING.bag --topic /points --checkpoint ckpt/ --out OUT --write-bag OUT.bag
Writes OUT/predictions/<scan>.label (0 unknown, 9 static, 251 moving) and OUT/summary.json."""


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
  """The flags of argv (default sys.argv[1:]); `--config.KEY=VALUE` is read as `--set KEY=VALUE`."""
  prog = "streammos-pipeline" if os.path.basename(sys.argv[0]).startswith("streammos-pipeline") \
      else "python -m streammos_jax.pipeline"
  p = argparse.ArgumentParser(prog=prog, description=__doc__.splitlines()[0], epilog=EPILOG,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("scans", metavar="SCANS|RECORDING",
                 help="folder of .bin/.pcd/.ply scans, a SemanticKITTI sequence, a ROS 1/2 bag")
  p.add_argument("--topic", default=None, help="a bag's PointCloud2 topic (without: the topics are listed)")
  p.add_argument("--poses-topic", default=None, metavar="TOPIC",
                 help="a bag's nav_msgs/Odometry or tf topic for the poses (default: KISS-ICP)")
  p.add_argument("--write-bag", default=None, metavar="PATH",
                 help="labelled PointCloud2 out: PATH.bag ROS 1, else a ROS 2 bag folder")
  p.add_argument("--checkpoint", default="ckpt", metavar="DIR", help="workdir written by train.py (default: ckpt)")
  p.add_argument("--out", required=True, metavar="OUT", help="output folder")
  p.add_argument("--config", default=None, metavar="NAME|FILE",
                 help="config name or .py file instead of the checkpoint's own")
  p.add_argument("--stage", type=int, default=None, choices=(1, 2), help="default: the newest stage")
  p.add_argument("--poses", default="auto", choices=("auto", "file", "kiss-icp"), metavar="MODE",
                 help="auto (default): SCANS/poses.txt or --poses-topic, else KISS-ICP; file: require "
                      "them; kiss-icp: always estimate (and its ATE vs poses.txt)")
  p.add_argument("--odometry-max-range", type=float, default=100.0, metavar="M",
                 help="KISS-ICP max range in m (voxel: 1/100 of it; default 100)")
  p.add_argument("--odometry-thin-ground", action="store_true",
                 help="every 30th ground point only, for KISS-ICP on flat synthetic ground")
  p.add_argument("--write-static", action="store_true", help="write static-only scans to OUT/static/")
  p.add_argument("--rerun", default=None, metavar="FILE.rrd", help="write a Rerun recording (rerun FILE.rrd)")
  p.add_argument("--variant", default=None, choices=("raw", "V", "VI"),
                 help="labels to write (default: VI with a stage-2 checkpoint, else V)")
  p.add_argument("--tta", action="store_true", default=None,
                 help="4-flip test-time augmentation (default: the config's eval.tta)")
  p.add_argument("--realtime", action="store_true",
                 help="the sensor-rate preset (segment.segmenter.REALTIME; --set overrides it)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value, e.g. --set eval.vote_frames=4 (repeatable)")
  p.add_argument("--no-progress", action="store_true", help="no progress bars")
  argv = sys.argv[1:] if argv is None else list(argv)
  return p.parse_args(override_aliases(argv))


def main(argv: list[str] | None = None) -> int:
  """Console entry point (`streammos-pipeline`); returns the exit status."""
  args = parse_args(argv)
  from streammos_jax import config as config_lib, errors
  from streammos_jax.xla_options import enable_compilation_cache
  enable_compilation_cache()
  try:
    from streammos_jax.checkpoint.loading import load_model
    from streammos_jax.pipeline import bag
    from streammos_jax.pipeline.runner import check_write_bag, run_pipeline
    from streammos_jax.pipeline.source import open_folder
    warn = lambda msg: print(msg, file=sys.stderr, flush=True)
    # Bad input stops here, before the checkpoint is loaded.
    if bag.is_bag(args.scans):
      folder = bag.open_bag(args.scans, args.topic, args.poses_topic, warn=warn)
    else:
      if args.topic or args.poses_topic:
        raise errors.DataError(f"{args.scans}: --topic / --poses-topic are for ROS bags, and this is "
                               f"not one (.bag, .db3, .mcap or a folder with metadata.yaml)")
      folder = open_folder(args.scans)
    check_write_bag(folder, args.write_bag)
    config, variables, stage, step_dir = load_model(args.checkpoint, args.config, args.stage, args.set)
    if args.realtime:
      from streammos_jax.segment.segmenter import REALTIME
      config_lib.apply_overrides(config, [f"eval.{k}={v!r}" for k, v in REALTIME.items()], "--realtime")
      config_lib.apply_overrides(config, args.set)   # --set wins over the preset
    summary = run_pipeline(folder, config, variables, args.out,
                           config_name=str(config.name),
                           poses_mode=args.poses, write_static=args.write_static, rerun_path=args.rerun,
                           write_bag=args.write_bag,
                           variant=args.variant, tta=args.tta, progress=not args.no_progress,
                           odometry_max_range=args.odometry_max_range,
                           odometry_thin_ground=args.odometry_thin_ground,
                           warn=warn)
  except errors.USER_ERRORS as e:
    print(f"error: {e}", file=sys.stderr)
    return 1
  summary.update({"checkpoint": step_dir, "stage": stage})
  _print_summary(summary)
  return 0


def _print_summary(s: dict) -> None:
  poses = s["poses"]
  line = f"{s['frames']} scans from {s['scans']}: {s['frames_per_s']:.2f} frames/s; poses: {poses['source']}"
  if "written" in poses:
    line += f" (written to {poses['written']})"
  if "ate_m_vs_file" in poses:
    line += f", ATE {poses['ate_m_vs_file']:.3f} m against poses.txt"
  print(line)
  if "moving_iou" in s:
    print("moving IoU (%) over " + f"{s['labelled_frames']} labelled scans: "
          + ", ".join(f"{k} {100 * v:.2f}" for k, v in s["moving_iou"].items()))
  print(json.dumps(s, default=float, sort_keys=True))


if __name__ == "__main__":
  sys.exit(main())
