"""The real-only row of the real-data table: configs/kitti_real_v1.py from scratch, no simulated windows.

    python train.py --stage 1 --config configs/kitti_real_only.py --workdir ckpt_real_only
    python train.py --stage 2 --config configs/kitti_real_only.py --workdir ckpt_real_only
    python -m streammos_jax.evaluation.real_table --checkpoint ckpt_real_only

Deltas from configs/kitti_real_v1.py (the first real-scan recipe): no simulator mix (an epoch is the 48 real runs, 12 steps), no
warm start (fresh weights), at the small model's learning rate, and the same number of steps:
8.17 epochs = 98 stage-1 steps, decayed after 6.5 epochs (step 78), as kitti_real's 0.5 / 0.4 of
its 196-step epoch; stage 2 3.25 epochs = 39 steps. Measured: docs/RESULTS.md, "Training on real
scans": stage 1 1186 s and stage 2 163 s wall with a second training sharing the 2 cores; no
point of real mini called moving (raw / V / VI 0.00) and simulated val 0.00: in this budget the
real scans alone teach no motion.
"""
from streammos_jax.configs import kitti_real_v1


def get_config():
  c = kitti_real_v1.get_config()
  c.name = "kitti_real_only"
  c.data.mix_fraction = 0.0
  c.train.init_from = ""
  c.train.lr = 0.02
  c.train.epochs = 8.17
  c.train.decay_every_epochs = 6.5
  c.train.eval_every_epochs = 100       # validation only at the last step, as kitti_real
  c.stage2.epochs = 3.25
  c.stage2.decay_every_epochs = 2.7
  return c
