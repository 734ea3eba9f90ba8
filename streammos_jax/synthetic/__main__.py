"""CLI: streammos-simulate (python -m streammos_jax.synthetic) --out data/synthetic --preset small [--seed 0].

Presets (simulate.DATASETS): small (configs/small.py), small_memory (small's sensor and
sequences with the "memory" movers: slow, stop-and-go and briefly occluded; write it to
data/synthetic_memory), hdl64, livox, kitti.
"""
from __future__ import annotations

import argparse
import os
import sys

from streammos_jax.synthetic import simulate


def main(argv: list[str] | None = None) -> int:
  """Console entry point (`streammos-simulate`); returns the exit status."""
  prog = "streammos-simulate" if os.path.basename(sys.argv[0]).startswith("streammos-simulate") \
      else "python -m streammos_jax.synthetic"
  ap = argparse.ArgumentParser(prog=prog,
                               description="Write simulated LiDAR sequences in SemanticKITTI layout.")
  ap.add_argument("--out", default="data/synthetic", help="output root (gets sequences/XX/...)")
  ap.add_argument("--preset", default="small", choices=simulate.PRESETS,
                  help="small (configs/small.py); small_memory: small with slow, stop-and-go "
                       "and briefly occluded movers (--out data/synthetic_memory); hdl64; "
                       "livox; kitti")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--frames", type=int, default=None, help="frames per sequence (preset default)")
  ap.add_argument("--sequences", default=None,
                  help="comma-separated subset of the preset's sequence ids, e.g. 00,04")
  ap.add_argument("--pose-noise", type=float, default=0.0,
                  help="drift added to the written poses, m per frame (0: exact poses)")
  ap.add_argument("--workers", type=int, default=None, help="processes (default: CPU count)")
  args = ap.parse_args(argv)
  seqs = [s.strip() for s in args.sequences.split(",")] if args.sequences else None
  if args.frames is not None and args.frames < 1:
    ap.error("--frames must be >= 1")
  try:
    summary = simulate.generate(args.out, args.preset, args.seed, frames=args.frames,
                                sequences=seqs, pose_noise=args.pose_noise,
                                workers=args.workers, verbose=True)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  n = sum(s["frames"] for s in summary["sequences"].values())
  print(f"wrote {len(summary['sequences'])} sequences, {n} frames to {args.out} "
        f"in {summary['seconds']:.1f} s (splits: {summary['splits']})")
  return 0


if __name__ == "__main__":
  sys.exit(main())
