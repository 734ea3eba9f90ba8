"""Evaluate StreamMOS as the SemanticKITTI-MOS benchmark does: `python evaluate.py --checkpoint ckpt/`.

    python evaluate.py --checkpoint ckpt/                        # the checkpoint's config, data and val split
    python evaluate.py --checkpoint ckpt/ --split test --out predictions/
    python evaluate.py --checkpoint ckpt/ --data-root /data/kitti --sequences 08 --out preds/ --render renders/

Prints the moving-IoU table (raw network, StreamMOS-V, StreamMOS-VI when head 2 exists) with
precision and recall, timings, and one JSON line with the numbers. Without labels it writes
predictions and timings only; frames without a .label file stream through (they feed the memories)
but are not scored.

Scans of any size are taken: each window is padded to a bucket of points, `data.eval_points` (the
smallest bucket) or else the next 2^k or 1.5 * 2^k (a real HDL-64E scan: ~119k points in a 64 m
crop -> 131,072); the network compiles once per bucket. For the real-data table over the sample
and mini folders see `python -m streammos_jax.evaluation.real_table`.
"""
import argparse
import sys

from streammos_jax import cli


def parse_args(argv=None) -> argparse.Namespace:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
  p.add_argument("--checkpoint", default="ckpt", help="workdir written by train.py (default: ckpt)")
  p.add_argument("--config", default=None, help="config file to use instead of the checkpoint's own")
  p.add_argument("--stage", type=int, default=None, choices=(1, 2), help="default: the newest stage")
  p.add_argument("--data-root", default=None, help="folder in SemanticKITTI layout (default: the config's)")
  p.add_argument("--sequences", default=None, help="comma-separated sequence ids (default: the split's)")
  p.add_argument("--split", default=None, choices=("train", "val", "test"), help="default: config.eval.split")
  p.add_argument("--out", default=None, help="write predictions as DIR/sequences/XX/predictions/NNNNNN.label")
  p.add_argument("--render", default=None, help="write BEV pictures and IoU-over-time plots here")
  p.add_argument("--tta", action=argparse.BooleanOptionalAction, default=None,
                 help="4-flip test-time augmentation, --no-tta to turn it off (default: the config's eval.tta)")
  p.add_argument("--max-frames", type=int, default=-1, help="stop after this many frames (smoke runs)")
  p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                 help="override a config value, e.g. --set eval.vote_frames=4 (repeatable)")
  p.add_argument("--no-progress", action="store_true")
  return p.parse_args(argv)


if __name__ == "__main__":
  sys.exit(cli.run_evaluate(parse_args()))
