"""Train StreamMOS: `python train.py --stage 1` (then `--stage 2`); `--help` lists the flags.

With no flags it trains the small CPU configuration on the simulator's data in data/synthetic
(generated first when absent) into ckpt/. The library does the work: streammos_jax.cli.train.
"""
import sys

from streammos_jax.cli import train

if __name__ == "__main__":
  sys.exit(train.main())
