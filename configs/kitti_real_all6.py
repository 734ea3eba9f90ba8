"""configs/kitti_real.py trained on all six real training sequences, keeping the last step.

    export STREAMMOS_SHARED=../shared
    python train.py --stage 1                                                    # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_real_all6.py --workdir ckpt_real_all6
    python train.py --stage 2 --config configs/kitti_real_all6.py --workdir ckpt_real_all6
    streammos-real-table --checkpoint ckpt_real_all6                             # mini 04, 05, 07 only

The recipe chosen on the held-out split, then trained on every real training scan (issue 30,
point 1: "the final model may then train on all six"): sequences 01 and 10, held out while the
recipe was chosen, hold the most real movers of the folder (6 and 3 moving cars, against 3 cars
and a cyclist in 00, 02, 03, 06). With nothing held out, no set can choose a checkpoint, so the
last step is the one used (`train.select_checkpoint = "last"`): over the recipe's ten runs the
mean held-out IoU was flat from step 20 on (23.55 / 21.89 / 22.30 / 23.90 / 23.70 at steps 20 /
40 / 60 / 80 / 98), so the last step is as good a choice as any fixed one. 01 and 10 are still
validated (now training scans, reported only) so that the collapse warning keeps watching real
moving recall.

Measured on this 2-core AMD EPYC (docs/RESULTS.md, "All six sequences"), fine-tuning seeds 0-4
from each of two simulator models (seed 0 and seed 1 of `python train.py --stage 1`), real mini,
stage 2, moving above 0.7 (`python -m streammos_jax.experiments.recipe_seeds --config
kitti_real_all6 --bases runs/base1,ckpt --seeds 0-4 --out runs/all6`): raw 44.37 +- 8.22 over the
10 runs (worst 24.73, best 54.57; 48.80 +- 3.33 from seed 0, 39.94 +- 9.58 from seed 1), V 44.99
+- 6.48 (worst 30.05), VI 47.80 +- 5.93 (worst 34.13); 9 of the 10 runs above their
configs/kitti_real.py twin (40.81 +- 7.08, worst 29.71), one 9.18 below it. Moving-person recall
3.5 % on average (0.0 in six runs, 14.2 % at best). It is a measured variant, not the recipe: only
mini could choose between it and kitti_real, and mini is for measuring. Stage 1: 98 steps, 561-671 s
wall beside a second run; stage 2: 145-166 s.
"""
from streammos_jax.configs import kitti_real


def get_config():
  c = kitti_real.get_config()
  c.name = "kitti_real_all6"
  c.data.train_sequences = ("00", "01", "02", "03", "06", "10")
  c.train.select_checkpoint = "last"
  return c
