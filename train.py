"""Train StreamMOS: `python train.py --stage 1` (then `--stage 2`).

    python train.py --stage 1 [--config configs/small.py] [--workdir ckpt] [--config.train.epochs=4]

With no flags it trains the small CPU configuration on the simulator's data in data/synthetic
(generated first when absent) into ckpt/. The library does the work: streammos_jax.training.
"""
import sys

from absl import app, flags
from ml_collections import config_flags

from streammos_jax import cli

FLAGS = flags.FLAGS
config_flags.DEFINE_config_file("config", "configs/small.py", "Experiment config file.", lock_config=True)
flags.DEFINE_integer("stage", 1, "1: motion network; 2: movable head on the frozen stage-1 network.")
flags.DEFINE_string("workdir", "ckpt", "Checkpoints, metrics and the config are written here.")
flags.DEFINE_bool("progress", True, "Show a progress bar.")


def main(argv):
  del argv
  return cli.run_train(FLAGS.config, FLAGS.workdir, FLAGS.stage, FLAGS.progress)


if __name__ == "__main__":
  sys.exit(cli.run_absl(app.run, main))
