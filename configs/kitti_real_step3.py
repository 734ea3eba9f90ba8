"""configs/kitti_real.py with a window of t, t-3, t-6 (`data.frame_step = 3`), on this 2-core CPU.

    export STREAMMOS_SHARED=../shared
    python train.py --stage 1                                                    # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_real_step3.py --workdir ckpt_real_step3
    python train.py --stage 2 --config configs/kitti_real_step3.py --workdir ckpt_real_step3
    streammos-real-table --checkpoint ckpt_real_step3                            # mini 04, 05, 07 only

The one delta: the network's three frames are 3 scans apart (0.6 s at 10 Hz) instead of 1 (the
authors' t, t-1, t-2), in training and at test time, so that a walking person (1.1-1.5 m/s; mini's
moving persons move 0.45-0.64 of a 0.5 m BEV cell in the authors' 0.2 s window) moves 1.3-1.9
cells. The simulator model it starts from keeps its step-1 window; the fine-tune adapts it.

Chosen on held-out training scans only (docs/RESULTS.md, "A longer window"): the same four
held-out-recipe models at test-time steps 1 / 2 / 3, with real KITTI pedestrians walking at
1.0-1.6 m/s pasted into 01 and 10 (`paste_probe --set data.frame_step=K`), gave a probe moving IoU
of 23.8 / 36.2 / 37.1 (mean of the four), and step 3 was taken. Measured on real mini afterwards,
stage 2, on this 2-core CPU (`python -m streammos_jax.experiments.recipe_seeds --config
kitti_real_step3 --bases runs/base1,ckpt --seeds 0-4 --out runs/step3`; 3 of its 10 runs made:
seeds 1 and 2 from the seed-1 simulator model, seed 0 from the seed-0 one): raw 42.37 +- 2.52
(worst 39.84; 44.89 / 39.84 / 42.38), V 42.71 +- 2.48, VI 45.58 +- 6.46 (worst 39.68), each
run 7.6-11.9 points above its twin trained with the authors' window, from fewer static points
called moving.
Moving-person recall 0.0-0.1 %: the longer window does not find mini's walking persons. A run
(stage 1, stage 2, the mini table) took 37-41 min with three or four other runs beside it.
"""
from streammos_jax.configs import kitti_real


def get_config():
  c = kitti_real.get_config()
  c.name = "kitti_real_step3"
  c.data.frame_step = 3
  return c
