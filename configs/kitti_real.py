"""StreamMOS-V fine-tuned on real SemanticKITTI scans, chosen on held-out real scans, on this 2-core CPU.

    export STREAMMOS_SHARED=../shared                                            # data/, reference/ (config/paths.py)
    python train.py --stage 1                                                    # the small model, ckpt/ (first)
    python train.py --stage 1 --config configs/kitti_real.py --workdir ckpt_real
    python train.py --stage 2 --config configs/kitti_real.py --workdir ckpt_real
    streammos-real-table --checkpoint ckpt_real                                  # mini 04, 05, 07 only

Deltas from configs/kitti_real_v1.py (the first recipe, which could collapse unseen):
- A real validation signal. Sequences 01 and 10 of $STREAMMOS_SHARED/data/semantickitti-train (the
  ones with the most real movers: 6 and 3 moving cars) are held out; training reads 00, 02, 03, 06
  (32 runs of T = 3) mixed half and half with the simulator's runs as before. Validation runs on
  the starting model (step 0) and every 20 steps on the held-out real scans, whose moving IoU
  selects the checkpoint (the starting model stays a candidate, so a fine-tune that collapses
  hands back its start), with simulated val 04 reported beside it (`data.watch_*`). A held-out
  sequence the folder lacks, or one also trained on, stops training in one line.
- Pastes a network cannot tell from real objects: turned about the sensor's axis, so each keeps
  the range, elevation, density and ring pattern it was scanned at (`paste_placement =
  "same_range"`), its base on the local ground; the scene behind it removed in a 64 x 2048 range
  image, an HDL-64E's rings and azimuth steps (`paste_shadow_rv`).
- Real pedestrians and cyclists: half the pastes come from $STREAMMOS_SHARED/data/kitti-instances
  (21 pedestrians, 12 cyclists, 30 cars from KITTI HDL-64E scans; a kind, then an object), with
  speeds of their class: |v| ~ U(2, 15) m/s for vehicles, U(2, 8) for two-wheelers, U(1, 3) for
  persons, and a fifth of all pastes parked or standing (|v| = 0, labelled static).
- Stage 2 leaves the moving head as stage 1 chose it: the frozen network's batch norm in
  inference mode (`stage2.frozen_mode`), so its running statistics no longer drift on the movable
  head's batches.
- The network's three frames are 3 scans apart (t, t-3, t-6; `data.frame_step = 3`; 0.6 s at
  10 Hz) instead of the authors' t, t-1, t-2, in training and at test time. The simulator model it
  starts from keeps its step-1 window; the fine-tune adapts it. Chosen on the held-out split: at
  test time only, with real KITTI pedestrians walking at 1.0-1.6 m/s pasted into 01 and 10, four
  models trained at step 1 gave a probe moving IoU of 23.8 / 36.2 / 37.1 at steps 1 / 2 / 3; then,
  trained at step 3, every one of ten runs had a higher held-out validation than its step-1 twin
  (26.95 against 22.78 on average). configs/kitti_real_step1.py is this recipe with the authors'
  window (what this file held before).
- At test time a point is moving when p(moving) / (p(static) + p(moving)) > 0.7
  (`eval.moving_threshold`; the in-training validation keeps the argmax, so training and the
  checkpoint chosen are those of the ten runs below). Chosen on the held-out split: over the ten
  runs' chosen checkpoints, held-out moving IoU is 26.95 / 27.88 / 28.38 / 27.99 / 24.25 at
  0.5 / 0.6 / 0.7 / 0.8 / 0.9, higher than the argmax's in 9 of 10 at 0.7 (`python -m
  streammos_jax.experiments.threshold_sweep runs/recipe/* --data-root
  $STREAMMOS_SHARED/data/semantickitti-train --sequences 01,10`).

Measured on this 2-core AMD EPYC (docs/RESULTS.md, "A longer window"), fine-tuning seeds 0-4 from
each of two simulator models (seed 0 and seed 1 of `python train.py --stage 1`), real mini, stage
2 (`python -m streammos_jax.experiments.recipe_seeds --config kitti_real --bases runs/base1,ckpt
--seeds 0-4 --out runs/recipe`; the runs were made under this recipe's earlier name,
kitti_real_step3, and labelled at 0.7 afterwards with `streammos-real-table --checkpoint W --set
eval.moving_threshold=0.7`, which is what this file gives): raw 40.81 +- 7.08 over the 10 runs
(worst 29.71, best 52.46; 44.28 +- 6.94 from seed 0, 37.35 +- 5.88 from seed 1), V 40.43 +-
6.83 (worst 29.99), VI 44.01 +- 7.61 (worst 31.32). With the argmax (0.5) the same checkpoints
gave raw 41.63 +- 7.74 (worst 28.53), V 41.55 +- 7.14, VI 43.68 +- 7.93 (worst 30.25): on mini
the threshold trades recall for precision and is a wash (mean -0.82 raw, worst +1.18). With the
authors' window (configs/kitti_real_step1.py) the same ten: raw 32.38 +- 5.58
(worst 22.60, argmax); at the argmax 9 of the 10 runs here beat their twin, at 0.7 eight. The
gain is precision, from fewer static points called moving. Moving-person recall is 0.0-1.6 % at
the argmax and 0.0 at 0.7, and 05 and 07 stay at 0.0-1.8: the longer window does not find mini's
walking persons. Stage 1: 98 steps, 644-889 s wall beside a second
run; stage 2: 147-207 s.
"""
from streammos_jax.configs import kitti_real_v1

REAL_TRAIN = kitti_real_v1.REAL_TRAIN


def get_config():
  c = kitti_real_v1.get_config()
  c.name = "kitti_real"
  c.data.train_sequences = ("00", "02", "03", "06")
  c.data.val_root = REAL_TRAIN
  c.data.val_sequences = ("01", "10")
  c.data.watch_root = "data/synthetic"
  c.data.watch_sequences = ("04",)
  c.data.missing_sequences = "error"
  a = c.data.augment
  a.paste_placement = "same_range"
  a.paste_shadow_rv = (64, 2048)
  a.instance_bank = "$STREAMMOS_SHARED/data/kitti-instances"
  a.instance_bank_share = 0.5
  a.copy_paste_min_speeds = (2.0, 2.0, 1.0)
  a.copy_paste_moving_p = 0.8
  c.train.validate_start = True
  c.train.eval_every_steps = 20
  c.stage2.frozen_mode = "inference"
  c.data.frame_step = 3
  c.eval.moving_threshold = 0.7
  return c
