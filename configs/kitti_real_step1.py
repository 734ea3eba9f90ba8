"""configs/kitti_real.py with the authors' window t, t-1, t-2 (`data.frame_step = 1`), on this 2-core CPU.

    export STREAMMOS_SHARED=../shared
    python train.py --stage 1                                                    # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_real_step1.py --workdir ckpt_real_step1
    python train.py --stage 2 --config configs/kitti_real_step1.py --workdir ckpt_real_step1
    streammos-real-table --checkpoint ckpt_real_step1                            # mini 04, 05, 07 only

The held-out recipe as it was before its window was chosen (this was configs/kitti_real.py then,
and the runs below were made under that name): everything of configs/kitti_real.py, with the
network's three frames consecutive scans, as the authors' code has them.

Measured on this 2-core AMD EPYC (docs/RESULTS.md, "The held-out recipe" and "A second simulator
model"), fine-tuning seeds 0-4 from each of two simulator models (seed 0 and seed 1 of `python
train.py --stage 1`), real mini, stage 2 (`python -m streammos_jax.experiments.recipe_seeds
--config kitti_real_step1 --bases runs/base1,ckpt --seeds 0-4 --out runs/step1`): raw 32.38 +-
5.58 over the 10 runs (worst 22.60, best 41.34; 34.23 +- 7.17 from seed 0, 30.53 +- 3.18 from seed
1), V 33.86 +- 5.51 and VI 34.60 +- 4.77 (worst 26.31) over 9. The first recipe
(configs/kitti_real_v1.py), 10 runs: raw 34.17 +- 7.93 (worst 21.71). No run finds a moving
person, and 05 and 07 stay at 0. Stage 1: 98 steps, 835-898 s wall beside a second run (1771 s
beside two others on a slower machine); stage 2: 158-178 s.
"""
from streammos_jax.configs import kitti_real


def get_config():
  c = kitti_real.get_config()
  c.name = "kitti_real_step1"
  c.data.frame_step = 1
  return c
