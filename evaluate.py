"""Evaluate StreamMOS as the SemanticKITTI-MOS benchmark does: `python evaluate.py --checkpoint ckpt/`.

`--help` lists the flags; the library does the work: streammos_jax.cli.evaluate. For the real-data
table over the sample and mini folders see `streammos-real-table`.
"""
import sys

from streammos_jax.cli import evaluate

if __name__ == "__main__":
  sys.exit(evaluate.main())
