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
of 23.8 / 36.2 / 37.1 (mean of the four), and step 3 was taken. Trained, its held-out validation
(01 + 10) is above its k = 1 twin's in all ten (simulator model, seed) pairs (26.95 against 22.78
on average), which is why it is the README's recipe.

Measured on real mini afterwards, stage 2, on this 2-core AMD EPYC (`python -m
streammos_jax.experiments.recipe_seeds --config kitti_real_step3 --bases runs/base1,ckpt --seeds
0-4 --out runs/step3`; five fine-tuning seeds on each of the seed-1 and seed-0 simulator models):
raw 41.63 +- 7.74 over the 10 runs (worst 28.53, best 54.30; 36.93 +- 6.33 from the seed-1 model,
46.34 +- 6.26 from the seed-0 one), V 41.55 +- 7.14 (worst 28.56), VI 43.68 +- 7.93 (worst
30.25). The held-out recipe (`configs/kitti_real.py`, k = 1) run the same way: 32.38 +- 5.58
(worst 22.60); 9 of the 10 runs here beat their twin there. The gain is precision, from fewer
static points called moving. Moving-person recall 0.0-1.6 %: the longer window does not find
mini's walking persons, and 05 and 07 stay at 0.0-1.8. Stage 1 took 644-889 s with a second run
beside it, stage 2 147-207 s.
"""
from streammos_jax.configs import kitti_real


def get_config():
  c = kitti_real.get_config()
  c.name = "kitti_real_step3"
  c.data.frame_step = 3
  return c
